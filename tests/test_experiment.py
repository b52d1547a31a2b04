"""Experiment sweeps end to end: run folders, resume, and the report drawn from them."""
import contextlib
import json
import os
import pathlib
import pickle
import shutil
import signal
import subprocess
import sys
import threading
import time
import tomllib

import pytest

from helpers import latest_checkpoint, running
from reswm_client import experiment, plots


def sweep_args(root):
    return ["--name", "t", "--root", str(root), "--env", "dmc/cartpole-swingup",
            "--env-arg", "obs_type=state", "--env-arg", "action_repeat=8",  # 125-step episodes
            "--variants", "full,absolute", "--seeds", "0", "--preset", "tiny",
            "--steps", "250", "--eval-every", "125", "--eval-episodes", "1", "--random-episodes", "1"]


def test_sweep_writes_run_folders_resumes_and_reports(tmp_path, capsys):
    # Both runs side by side, each in a process of its own.
    assert experiment.main(sweep_args(tmp_path) + ["--parallel", "2"]) == 0
    summaries = sorted(tmp_path.rglob("summary.json"))
    assert [p.parent.parent.name for p in summaries] == ["absolute", "full"]
    for path in summaries:
        folder = path.parent
        variant = folder.parent.name
        config = tomllib.loads((folder / "config.toml").read_text())
        assert config["model"]["variant"] == variant
        # Longer than the runner ever waits for the trainer with its session open.
        assert config["act"]["session_idle_s"] > experiment.TRAINER_WAIT_S
        rows = [json.loads(line) for line in (folder / "metrics.jsonl").read_text().splitlines()]
        evals = [r for r in rows if r["type"] == "eval"]
        assert [e["agent_steps"] for e in evals] == [0, 125, 250]
        for e in evals:
            (ep,) = e["episodes"]
            assert ep["length"] == 125 == len(e["trace"])
            assert ep["smoothness"] >= 0 and ep["energy"] >= 0 and ep["mean_abs_change"] >= 0
        assert evals[-1]["gradient_steps"] > 0
        assert (folder / "ckpt" / "latest").exists()
        assert list((folder / "tb").glob("events.out.tfevents.*"))  # the server's TensorBoard events
        assert sorted(p.name for p in (folder / "openl").glob("*.png")) == [
            "step0000000.png", "step0000125.png", "step0000250.png"]

    # A second call repeats nothing; a run without its summary is done again, alone.
    stamps = {p: p.stat().st_mtime_ns for p in summaries}
    capsys.readouterr()
    assert experiment.main(sweep_args(tmp_path)) == 0
    assert "2 already done, 0 to go" in capsys.readouterr().out
    assert all(p.stat().st_mtime_ns == t for p, t in stamps.items())
    summaries[0].unlink()
    # --threads is the machine's, not the run's: the run goes on with it, and run.json does not change.
    run_json = (summaries[0].parent / "run.json").read_text()
    assert experiment.main(sweep_args(tmp_path) + ["--threads", "2"]) == 0
    assert summaries[0].exists() and summaries[1].stat().st_mtime_ns == stamps[summaries[1]]
    assert tomllib.loads((summaries[0].parent / "config.toml").read_text())["train"]["threads"] == 2
    assert (summaries[0].parent / "run.json").read_text() == run_json
    # One whose ckpt/ is gone too is run again from zero, not gone on with a new model.
    folder = summaries[0].parent
    summaries[0].unlink()
    shutil.rmtree(folder / "ckpt")
    capsys.readouterr()
    assert experiment.main(sweep_args(tmp_path)) == 0
    assert "fewer than its last evaluation's 250" in capsys.readouterr().out
    rows = [json.loads(line) for line in (folder / "metrics.jsonl").read_text().splitlines()]
    assert [r["type"] for r in rows].count("resume") == 0
    assert [r["agent_steps"] for r in rows if r["type"] == "eval"] == [0, 125, 250]
    assert json.loads(summaries[0].read_text())["steps_ingested"] == 250

    assert plots.main([str(tmp_path / "t"), "--budgets", "1000,2000,3000"]) == 0
    report = tmp_path / "t" / "report"
    pngs = sorted(p.name for p in report.glob("*.png"))
    assert len(pngs) == 2 and all(p.stat().st_size > 1000 for p in report.glob("*.png"))
    table = (report / "table.md").read_text()
    assert "V1 absolute" in table and "V4 full (ResWM)" in table and "random policy" in table
    # Returns at each budget the runs reached (evaluations at 0, 1000 and 2000 env steps).
    full = json.loads((summaries[1].parent / "metrics.jsonl").read_text().splitlines()[-1])
    row = next(line for line in table.splitlines() if line.startswith("| dmc/") and "V4 full" in line)
    assert row.endswith(f"| {full['return_mean']:.1f} | – | – |"), row


def test_a_run_closes_every_env_it_makes(tmp_path, monkeypatch):
    """Including the first attempt of a run whose ckpt/ is gone, which ends in _StateGone."""
    made, closed = [], []

    def make_env(*args, **kwargs):
        env = real_make_env(*args, **kwargs)
        made.append(env)
        real_close = env.close
        env.close = lambda: (closed.append(env), real_close())
        return env

    real_make_env = experiment.make_env
    monkeypatch.setattr(experiment, "make_env", make_env)
    args = sweep_args(tmp_path) + ["--variants", "full", "--steps", "125"]
    assert experiment.main(args) == 0
    assert len(made) == 2 and closed == made
    (summary,) = tmp_path.rglob("summary.json")
    summary.unlink()
    shutil.rmtree(summary.parent / "ckpt")
    assert experiment.main(args) == 0
    assert len(made) == 6 and sorted(map(id, closed)) == sorted(map(id, made))


def test_a_sweep_of_a_plug_in_agent_runs_and_reports_it(tmp_path):
    args = ["--name", "p", "--root", str(tmp_path), "--env", "dmc/cartpole-swingup", "--agent", "rad",
            "--env-arg", "action_repeat=8", "--env-arg", "size=(20,20)", "--variants", "absolute,full",
            "--seeds", "0", "--preset", "tiny", "--steps", "250", "--eval-every", "125", "--eval-episodes", "1",
            "--random-episodes", "1", "--set", "train.prefill_steps=100"]
    assert experiment.main(args) == 0
    folders = sorted(p.parent for p in tmp_path.rglob("summary.json"))
    assert [f.parent.name for f in folders] == ["rad-absolute", "rad-full"]
    for folder in folders:
        config = tomllib.loads((folder / "config.toml").read_text())
        assert config["agent"] == "rad" and config["model"]["variant"] == folder.parent.name.split("-")[1]
        assert json.loads((folder / "summary.json").read_text())["gradient_steps"] > 0
    assert plots.main([str(tmp_path / "p")]) == 0
    table = (tmp_path / "p" / "report" / "table.md").read_text()
    assert "| RAD |" in table and "| RAD + ResWM |" in table and "694 ± 28" in table


@pytest.mark.parametrize("killed", ["group", "runner"])
def test_a_killed_run_resumes_where_its_server_left_off(tmp_path, killed):
    """A sweep's process (and its server) is killed with SIGKILL mid-run, after a checkpoint
    that counts steps past the last evaluation; the same sweep called again goes on from
    those steps, with the server resuming from the run's checkpoint and replay, no
    evaluation point missing or twice, and no env step counted twice (which would train the
    run past its train ratio). With the runner alone killed, its server shuts down by
    itself (--exit-with-parent) and the resumed sweep's server waits for it to let go of
    the run folder."""
    args = sweep_args(tmp_path) + ["--variants", "full", "--steps", "375", "--set", "train.checkpoint_every=5"]
    proc = subprocess.Popen([sys.executable, "-m", "reswm_client.experiment", *args], start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    metrics = tmp_path / "t" / "dmc-cartpole-swingup-action_repeat=8-obs_type=state" / "full" / "seed0" / "metrics.jsonl"
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and proc.poll() is None:
        rows = [json.loads(line) for line in metrics.read_text().splitlines()] if metrics.exists() else []
        if any(r["type"] == "eval" and r["agent_steps"] == 125 for r in rows) and _checkpointed(metrics.parent) > 125:
            break
        time.sleep(0.2)
    assert proc.poll() is None, "the sweep ended before it was killed"
    if killed == "group":
        os.killpg(proc.pid, signal.SIGKILL)  # the runner and its server, as a preemption would
    else:
        os.kill(proc.pid, signal.SIGKILL)  # the runner alone (an OOM kill, a kill -9 of its pid)
    proc.wait()
    folder = metrics.parent
    assert not (folder / "summary.json").exists()

    assert experiment.main(args) == 0
    rows = [json.loads(line) for line in metrics.read_text().splitlines()]
    evals = [r["agent_steps"] for r in rows if r["type"] == "eval"]
    assert evals == [0, 125, 250, 375]
    assert [r["type"] for r in rows].count("random") == 1
    (resumed,) = [r["agent_steps"] for r in rows if r["type"] == "resume"]
    assert 125 < resumed < 375
    # The runner's step count and the server's agree all along: each env step counted once.
    assert all(r["steps_ingested"] == r["agent_steps"] for r in rows if r["type"] == "eval")
    assert json.loads((folder / "summary.json").read_text())["steps_ingested"] == 375
    walls = [r["wall_s"] for r in rows if r["type"] == "eval"]
    assert walls == sorted(walls)
    log = (folder / "server.log").read_text()
    assert "resuming from" in log and "replay log" in log
    if killed == "runner":  # what its server logged after the runner was gone is kept too
        assert "is gone: shutting down" in log
    assert json.loads((folder / "summary.json").read_text())["final"]["return_mean"] >= 0
    assert not _servers_on(folder), "a server of the killed sweep is still running"


def test_a_sweep_stopped_with_sigterm_leaves_no_run_going_on(tmp_path):
    """SIGTERM to a sweep's own pid (not its group, as `kill PID` does it): its pool workers
    and their servers go too, rather than going on with their runs unwatched and holding
    the run folders the next sweep needs."""
    args = sweep_args(tmp_path) + ["--steps", "20000", "--parallel", "2"]
    proc = subprocess.Popen([sys.executable, "-m", "reswm_client.experiment", *args], start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and len(_servers_in_group(proc.pid)) < 2:
            assert proc.poll() is None, "the sweep ended by itself"
            time.sleep(0.2)
        assert len(_servers_in_group(proc.pid)) == 2, "the two runs' servers did not start"
        os.kill(proc.pid, signal.SIGTERM)
        proc.wait()
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and _group(proc.pid):
            time.sleep(0.2)
        left = [pathlib.Path(f"/proc/{pid}/cmdline").read_bytes()[:120] for pid in _group(proc.pid)]
        assert not left, f"processes of the stopped sweep go on: {left}"
    finally:
        for pid in _group(proc.pid):
            with contextlib.suppress(ProcessLookupError):  # gone since the listing
                os.kill(pid, signal.SIGKILL)


def _group(pgid):
    """Running processes of process group ``pgid``."""
    found = []
    for stat in pathlib.Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if fields[0] != "Z" and int(fields[2]) == pgid:
            found.append(int(stat.parent.name))
    return found


def _servers_in_group(pgid):
    return [pid for pid in _group(pgid) if pathlib.Path(f"/proc/{pid}/exe").resolve().name == "agent-server"]


def _checkpointed(folder):
    """Env steps the run's latest checkpoint counts (0 before its first)."""
    try:
        _, state = latest_checkpoint(folder / "ckpt")
    except (OSError, ValueError):
        return 0
    return state["counters"]["steps_ingested"]


def _servers_on(folder):
    """Running agent-server processes whose command line names ``folder``."""
    found = []
    for proc in pathlib.Path("/proc").glob("[0-9]*"):
        try:
            cmd = (proc / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if cmd[0].endswith(b"agent-server") and any(str(folder).encode() in c for c in cmd) and running(proc.name):
            found.append(int(proc.name))
    return found


def test_a_larger_steps_takes_finished_runs_on_and_a_different_run_is_never_overwritten(tmp_path, capsys):
    args = sweep_args(tmp_path) + ["--variants", "full", "--env-arg", "size=(20,20)"]  # a tuple in run.json
    assert experiment.main(args) == 0
    (folder,) = [p.parent for p in tmp_path.rglob("summary.json")]
    before = json.loads((folder / "summary.json").read_text())
    metrics = (folder / "metrics.jsonl").read_text()

    # Asked differently: refused, and nothing in the folder changes.
    for other in (["--eval-episodes", "2"], ["--steps", "125"], ["--set", "train.lr_model=1e-4"]):
        with pytest.raises(SystemExit) as stop:
            experiment.main(args + other)
        assert stop.value.code == 2 and "holds another run" in capsys.readouterr().err
        assert (folder / "metrics.jsonl").read_text() == metrics and (folder / "summary.json").exists()

    # More steps: the run goes on from its last evaluation and checkpoint.
    assert experiment.main(args + ["--steps", "375"]) == 0
    assert "1 of them go on to --steps 375" in capsys.readouterr().out
    rows = [json.loads(line) for line in (folder / "metrics.jsonl").read_text().splitlines()]
    assert [r["agent_steps"] for r in rows if r["type"] == "eval"] == [0, 125, 250, 375]
    assert [r["agent_steps"] for r in rows if r["type"] == "resume"] == [250]
    after = json.loads((folder / "summary.json").read_text())
    assert after["steps"] == 375 and after["gradient_steps"] > before["gradient_steps"]
    assert "resuming from" in (folder / "server.log").read_text()

    # Without its checkpoint (a run restored from results/) it cannot go on: said, not redone.
    shutil.rmtree(folder / "ckpt")
    with pytest.raises(SystemExit) as stop:
        experiment.main(args + ["--steps", "500"])
    assert stop.value.code == 2 and "its checkpoint is not there" in capsys.readouterr().err
    assert json.loads((folder / "summary.json").read_text())["steps"] == 375


def test_a_run_asked_under_older_defaults_is_read_as_it_ran(tmp_path):
    # Before DEFAULTS 2, `rad` built SAC-AE's head (tanh after the LayerNorm) when nothing said:
    # such a run is the run that now asks for that head, and not the run that asks for none.
    def folder_of(agent, overrides):
        folder = tmp_path / agent / str(len(overrides))
        folder.mkdir(parents=True)
        old = experiment.RunSpec("dmc/cartpole-swingup", {"action_repeat": 8}, "full", 0, "cpu", 100, 50, 5,
                                 overrides=overrides, agent=agent)
        recorded = experiment._as_recorded(old)
        del recorded["defaults"]  # as run.json was written before the field
        (folder / "run.json").write_text(json.dumps(recorded))
        (folder / "summary.json").write_text("{}")
        return folder, old

    folder, old = folder_of("rad", ["sac.init=torch"])
    tanh = experiment.RunSpec(**{**experiment._as_recorded(old), "overrides": ["sac.init=torch", "sac.head_tanh=true"]})
    assert experiment.plan(tanh, folder) == "done"
    with pytest.raises(ValueError, match="holds another run: overrides .*sac.head_tanh=true"):
        experiment.plan(old, folder)  # today that asks for RAD's head
    # One that said its head, and the other agents, mean what they meant.
    said, spec = folder_of("rad", ["sac.init=torch", "sac.head_tanh=false"])
    assert experiment.plan(spec, said) == "done"
    sac, spec = folder_of("sac", [])
    assert experiment.plan(spec, sac) == "done"
    # A run.json of today's defaults is taken as written.
    (folder / "run.json").write_text(json.dumps(experiment._as_recorded(old)))
    assert experiment.plan(old, folder) == "done"
    with pytest.raises(ValueError, match="holds another run"):
        experiment.plan(tanh, folder)


class DeadServer(Exception):
    def __init__(self):
        super().__init__("StatusCode.UNAVAILABLE: Socket closed")
        self.lock = threading.RLock()


def test_a_failed_side_by_side_run_reports_its_own_error(monkeypatch, capsys):
    # A process pool pickles what its worker raises; a gRPC error holds a lock and does not
    # pickle, so before, a run whose server died was reported as "cannot pickle RLock".
    def run_one(*_, **__):
        raise DeadServer()

    monkeypatch.setattr(experiment, "run_one", run_one)
    with pytest.raises(TypeError):
        pickle.dumps(DeadServer())
    spec = experiment.RunSpec("dmc/cartpole-swingup", {}, "full", 3, "tiny", 10, 5, 1)
    with pytest.raises(experiment.RunFailed) as failed:
        experiment._run_in_worker(spec, None, None)
    again = pickle.loads(pickle.dumps(failed.value))
    assert str(again) == "DeadServer: StatusCode.UNAVAILABLE: Socket closed"
    assert "full seed 3:" in capsys.readouterr().out  # with the traceback, from the worker


def test_a_resumed_run_goes_on_at_the_steps_its_server_counts():
    rows = [{"type": "random", "returns": [0.0]}, {"type": "eval", "agent_steps": 0},
            {"type": "train", "agent_steps": 150, "wall_s": 1.0}, {"type": "eval", "agent_steps": 200},
            {"type": "train", "agent_steps": 260, "wall_s": 2.0}]
    kept, at = experiment._cut(rows, 230)
    assert at == 230 and kept == rows[:4]  # the episode that ended after 230 steps is done again
    kept, at = experiment._cut(rows, 260)
    assert at == 260 and kept == rows
    assert experiment._cut(rows, 200) == (rows[:4], 200)
    # A server that counts fewer steps than the last evaluation (its files are gone) cannot go on.
    with pytest.raises(experiment._StateGone, match="counts 199 env steps, fewer than its last evaluation's 200"):
        experiment._cut(rows, 199)
