"""docker-less-scripts/queue.sh: a plan's commands one at a time; a stop reaches the one running."""
import pathlib
import shlex
import shutil
import signal
import subprocess
import sys
import time

SCRIPT = pathlib.Path(__file__).resolve().parent.parent / "docker-less-scripts" / "queue.sh"

# A stand-in for a sweep: it logs its start, and on SIGTERM logs that it checkpointed and exits.
SWEEP = """
import pathlib, signal, sys, time
log = pathlib.Path(sys.argv[1])
def stop(*_):
    log.write_text(log.read_text() + "checkpointed\\n")
    sys.exit(0)
signal.signal(signal.SIGTERM, stop)
log.write_text(log.read_text() + "sweep\\n")
time.sleep(60)
"""


def _queue(tmp_path: pathlib.Path, plan: str) -> tuple[pathlib.Path, list[str]]:
    scripts = tmp_path / "docker-less-scripts"
    scripts.mkdir()
    shutil.copy(SCRIPT, scripts)
    shutil.copy(SCRIPT.parent / "keep-results.sh", scripts)
    (scripts / "plan.txt").write_text(plan)
    (tmp_path / "sweep.py").write_text(SWEEP)
    (tmp_path / "log").write_text("")
    return tmp_path / "log", ["bash", str(scripts / "queue.sh")]


def test_the_plan_runs_in_order_skipping_comments_and_a_failure_ends_it(tmp_path):
    log, cmd = _queue(tmp_path, "# a comment\necho one >> log\n\n   # indented\necho 'two words' >> log\n"
                                "false\necho never >> log\n")
    done = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=30)
    assert log.read_text() == "one\ntwo words\n"
    assert done.returncode == 1
    assert "exit status 1; the lines after it are not run" in done.stderr


def test_sigterm_reaches_the_sweep_running_and_starts_nothing_after_it(tmp_path):
    log, cmd = _queue(tmp_path, f"echo first >> log\n{sys.executable} sweep.py log\necho after >> log\n")
    queue = subprocess.Popen(cmd, cwd=tmp_path, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 20
    while "sweep" not in log.read_text():
        assert time.monotonic() < deadline, "the sweep never started"
        time.sleep(0.05)
    queue.send_signal(signal.SIGTERM)
    _, err = queue.communicate(timeout=20)
    assert queue.returncode == 143
    assert log.read_text() == "first\nsweep\ncheckpointed\n"
    assert "queue: stopping" in err


def test_a_missing_plan_is_an_error(tmp_path):
    _, cmd = _queue(tmp_path, "")
    done = subprocess.run([*cmd, "nowhere.txt"], cwd=tmp_path, capture_output=True, text=True, timeout=30)
    assert done.returncode == 2 and "no plan nowhere.txt" in done.stderr


def test_a_sweep_s_finished_runs_kept_in_results_are_restored_before_its_line_runs(tmp_path):
    check = "sh -c 'test -f runs/{0}/e/seed0/summary.json && echo {0} restored >> log || echo {0} not >> log'"
    log, cmd = _queue(tmp_path, f"{check.format('x')} --name x\n{check.format('y')} --name=y --root elsewhere\n")
    for name in ("x", "y"):
        kept = tmp_path / "docker-less-scripts" / "results" / name / "e" / "seed0"
        kept.mkdir(parents=True)
        for f in ("run.json", "metrics.jsonl", "summary.json"):
            (kept / f).write_text("{}")
    subprocess.run(cmd, cwd=tmp_path, check=True, capture_output=True, timeout=30)
    # A sweep with its own --root is left to its caller.
    assert log.read_text() == "x restored\ny not\n"


def test_each_sweep_in_the_plan_takes_the_runs_kept_for_it_as_its_own(tmp_path, monkeypatch):
    # A line that asks for its kept runs differently stops the queue at that line, on a fresh
    # machine, minutes into a session (as the rad lines did once `rad` changed its default head).
    from reswm_client import experiment

    monkeypatch.setattr(experiment, "run_one", lambda *_, **__: None)
    results = SCRIPT.parent / "results"
    lines = [shlex.split(line) for line in (SCRIPT.parent / "plan.txt").read_text().splitlines()
             if "reswm_client.experiment" in line and not line.lstrip().startswith("#")]
    assert lines
    checked = 0
    for argv in lines:
        args = argv[argv.index("reswm_client.experiment") + 1:]
        name = args[args.index("--name") + 1]
        for summary in (results / name).rglob("summary.json"):  # what queue.sh restores
            folder = tmp_path / name / summary.parent.relative_to(results / name)
            folder.mkdir(parents=True, exist_ok=True)
            for f in ("run.json", "summary.json"):
                shutil.copy(summary.parent / f, folder / f)
        assert experiment.main([*args, "--root", str(tmp_path)]) == 0, argv
        checked += (tmp_path / name).exists()
    assert checked
