"""Starts and stops a local agent-server process (for the runner, scripts and tests)."""
from __future__ import annotations

import fcntl
import os
import pathlib
import re
import signal
import subprocess
import threading
import time

_REPO = pathlib.Path(__file__).resolve().parents[3]
_LISTENING = re.compile(r"listening on (\S+:\d+)")


def wait_until_free(folder: pathlib.Path, timeout: float = 60.0) -> None:
    """Returns once no agent-server holds ``folder`` (its ``LOCK``; folder_lock.rs), so that
    it may be removed: a killed runner's server may still be writing its final checkpoint
    there, and removing the folder under it would let it and the next server both run."""
    try:
        f = open(pathlib.Path(folder) / "LOCK", "rb")
    except FileNotFoundError:
        return
    with f:
        deadline = time.monotonic() + timeout
        while True:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)  # released when f closes
                return
            except BlockingIOError:
                if time.monotonic() > deadline:
                    holder = f.read().decode(errors="replace").strip() or "?"
                    raise RuntimeError(f"{folder} is still in use by an agent-server (pid {holder})") from None
                time.sleep(0.1)


def _follow(path: pathlib.Path, offset: int, proc: subprocess.Popen):
    """The lines written to ``path`` from ``offset`` on, as they come, until ``proc`` has
    exited and its last ones are read."""
    with open(path, "rb") as f:
        f.seek(offset)
        pending = b""
        while True:
            exited = proc.poll() is not None  # before the read: what it wrote before exiting is in it
            chunk = f.read()
            *whole, pending = (pending + chunk).split(b"\n")
            for line in whole:
                yield line.decode(errors="replace") + "\n"
            if exited:
                if pending:
                    yield pending.decode(errors="replace")
                return
            if not chunk:
                time.sleep(0.02)


def default_binary() -> pathlib.Path:
    """``$RESWM_SERVER_BIN``, else the release build of this checkout."""
    env = os.environ.get("RESWM_SERVER_BIN")
    return pathlib.Path(env) if env else _REPO / "target" / "release" / "agent-server"


class LocalServer:
    """An agent-server on a free loopback port (or ``addr``), stopped with SIGTERM, and
    gone with this process however it ends (``--parent-pid``: a SIGKILLed runner leaves no
    server behind to hold its run folder, even one killed while its server was starting).
    ``launcher`` goes before the command, for one that execs it (``nsenter``, ``taskset``):
    one that forked would be the server's parent, and the server would stop at once.

        with LocalServer(preset="tiny") as server:
            client = AgentClient(server.address)
    """

    def __init__(self, preset: str = "cpu", args: tuple[str, ...] = (), binary=None, log_path=None,
                 addr: str = "127.0.0.1:0", launcher: tuple[str, ...] = ()):
        self.binary = pathlib.Path(binary) if binary else default_binary()
        if not self.binary.exists():
            raise FileNotFoundError(f"{self.binary} does not exist: run docker-less-scripts/setup.sh")
        self.cmd = [*launcher, str(self.binary), "--addr", addr, "--preset", preset,
                    "--parent-pid", str(os.getpid()), *args]
        self.log_path = log_path
        self.log: list[str] = []
        self.address: str | None = None
        self.proc: subprocess.Popen | None = None
        self._drain: threading.Thread | None = None

    def start(self, timeout: float = 60.0) -> LocalServer:
        if self.log_path:
            # The server writes its log file itself, and this process follows it: what the
            # server logs after this process is gone (its shutdown, the final checkpoint) is
            # kept, and a log file it cannot write to costs it log lines, not a stalled pipe.
            with open(self.log_path, "ab") as sink:
                offset = os.fstat(sink.fileno()).st_size
                self.proc = subprocess.Popen(self.cmd, stdout=subprocess.DEVNULL, stderr=sink)
            lines = _follow(self.log_path, offset, self.proc)
        else:
            self.proc = subprocess.Popen(
                self.cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, bufsize=1
            )
            lines = self.proc.stderr
        found = threading.Event()

        def drain():
            for line in lines:
                self.log.append(line)
                m = _LISTENING.search(line)
                if m and not found.is_set():
                    self.address = m.group(1)
                    found.set()
            found.set()

        self._drain = threading.Thread(target=drain, daemon=True)
        self._drain.start()
        if not found.wait(timeout) or self.address is None:
            self.stop()
            raise RuntimeError("agent-server did not start:\n" + "".join(self.log[-30:]))
        return self

    def stop(self, timeout: float = 15.0) -> int:
        """SIGTERM, then wait; returns the exit code (SIGKILL only past ``timeout``)."""
        if self.proc is None:
            return 0
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self._drain:
            self._drain.join(5)
        return self.proc.returncode

    def wait_for(self, pattern: str, timeout: float = 10.0) -> bool:
        """True once a log line matches ``pattern``."""
        deadline = time.monotonic() + timeout
        rx = re.compile(pattern)
        while time.monotonic() < deadline:
            if any(rx.search(line) for line in list(self.log)):
                return True
            time.sleep(0.05)
        return False

    def __enter__(self) -> LocalServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
