"""Who may connect: loopback by default, a shared token when configured, a size limit on requests."""
import os
import subprocess

import grpc
import numpy as np
import pytest
from gymnasium import spaces

from reswm_client import AgentClient
from reswm_client.server import default_binary

TOKEN = "s3cret-token-for-tests-0123"
OBS = spaces.Box(-1.0, 1.0, (3,), np.float32)
ACT = spaces.Box(-1.0, 1.0, (1,), np.float32)


def test_with_a_token_every_agent_call_needs_it(server_factory, monkeypatch):
    monkeypatch.setenv("RESWM_TOKEN", TOKEN)
    server = server_factory()
    monkeypatch.delenv("RESWM_TOKEN")
    for token, message in [("", "needs a token"), ("not-the-token-at-all", "wrong token")]:
        with AgentClient(server.address, timeout=10, token=token) as c:
            for call in (c.status, lambda: c.open_session(OBS, ACT)):
                with pytest.raises(grpc.RpcError) as err:
                    call()
                assert err.value.code() == grpc.StatusCode.UNAUTHENTICATED
                assert message in err.value.details()
            assert c.health() == "SERVING"  # probes need no token
    with AgentClient(server.address, timeout=10, token=TOKEN) as c:
        agent = c.open_session(OBS, ACT)
        agent.act(np.zeros(3, np.float32))
        assert agent.observe(np.zeros(3, np.float32), 0.0, False, False) == 1


def _start(args, env):
    """Runs the binary until it listens (then SIGTERMs it) or exits; returns (exit code, or
    None if it listened and then stopped cleanly, and its stderr)."""
    proc = subprocess.Popen([str(default_binary()), "--preset", "tiny", *args], stderr=subprocess.PIPE,
                            text=True, env=env)
    lines = []
    for line in proc.stderr:
        lines.append(line)
        if "listening on" in line and "error" not in line:
            proc.terminate()
            lines.extend(proc.stderr)  # keep draining until it exits
            assert proc.wait(30) == 0, "".join(lines)
            return None, "".join(lines)
    return proc.wait(30), "".join(lines)


def test_a_remote_address_needs_the_flag_and_a_token(tmp_path, monkeypatch):
    monkeypatch.delenv("RESWM_TOKEN", raising=False)
    env = dict(os.environ)
    code, err = _start(["--addr", "0.0.0.0:0"], env)
    assert code == 1 and "without --allow-remote" in err
    code, err = _start(["--addr", "0.0.0.0:0", "--allow-remote"], env)
    assert code == 1 and "needs a shared token" in err
    short = tmp_path / "short"
    short.write_text("abc\n")
    code, err = _start(["--addr", "0.0.0.0:0", "--allow-remote", "--token-file", str(short)], env)
    assert code == 1 and "at least 16 characters" in err
    good = tmp_path / "token"
    good.write_text(TOKEN + "\n")
    code, err = _start(["--addr", "0.0.0.0:0", "--allow-remote", "--token-file", str(good)], env)
    assert code is None, err  # it listened
    assert TOKEN not in err  # and never logs the token


def test_an_oversized_request_is_refused_and_the_session_survives(server_factory):
    server = server_factory(args=["--max-message-bytes", "100000"])
    big = spaces.Box(0, 255, (320, 320, 3), np.uint8)  # 307 KB per observation
    with AgentClient(server.address, timeout=10) as c:
        agent = c.open_session(big, ACT)
        with pytest.raises(grpc.RpcError) as err:
            agent.act(np.zeros(big.shape, np.uint8))
        assert err.value.code() == grpc.StatusCode.OUT_OF_RANGE, err.value
        assert "100000" in err.value.details()
        assert c.status().steps_ingested == 0
