"""docker-less-scripts/keep-results.sh: a sweep's small files kept in results/, and back."""
import pathlib
import shutil
import subprocess

SCRIPT = pathlib.Path(__file__).resolve().parent.parent / "docker-less-scripts" / "keep-results.sh"


def _run_folder(folder: pathlib.Path, metrics: str, finished: bool) -> None:
    folder.mkdir(parents=True)
    (folder / "run.json").write_text("{}")
    (folder / "metrics.jsonl").write_text(metrics)
    (folder / "ckpt").mkdir()
    (folder / "ckpt" / "weights.ot").write_text("big")
    if finished:
        (folder / "summary.json").write_text("{}")


def test_keeps_small_files_never_replaces_a_finished_or_further_run_and_restores_finished_ones(tmp_path):
    scripts = tmp_path / "docker-less-scripts"
    scripts.mkdir()
    shutil.copy(SCRIPT, scripts)

    def keep(*args):
        return subprocess.run(["bash", str(scripts / "keep-results.sh"), *args], check=True, capture_output=True,
                              text=True)

    runs, results = tmp_path / "runs" / "x", scripts / "results" / "x"
    _run_folder(runs / "env" / "full" / "seed0", "done\n", finished=True)
    _run_folder(runs / "env" / "full" / "seed1", "half\nway\n", finished=False)
    keep("x")
    assert sorted(p.name for p in (results / "env" / "full" / "seed0").iterdir()) == [
        "metrics.jsonl", "run.json", "summary.json"]
    assert (results / "env" / "full" / "seed1" / "metrics.jsonl").read_text() == "half\nway\n"

    # seed0 is being done again: its new, unfinished folder does not replace the finished one kept.
    shutil.rmtree(runs / "env" / "full" / "seed0")
    _run_folder(runs / "env" / "full" / "seed0", "again\n", finished=False)
    out = keep("x")
    assert "seed0 is unfinished; keeping the finished run" in out.stderr
    assert (results / "env" / "full" / "seed0" / "metrics.jsonl").read_text() == "done\n"

    # A finished run extended to more --steps goes on from its kept lines: it replaces the kept
    # one, which is no longer finished (restoring it would make a sweep think it done).
    _run_folder(runs / "env" / "full" / "seed2", "r\ne\n", finished=True)
    keep("x")
    (runs / "env" / "full" / "seed2" / "summary.json").unlink()
    (runs / "env" / "full" / "seed2" / "metrics.jsonl").write_text("r\ne\nmore\n")
    out = keep("x")
    assert "seed2 goes on from the finished run kept" in out.stderr
    assert (results / "env" / "full" / "seed2" / "metrics.jsonl").read_text() == "r\ne\nmore\n"
    assert not (results / "env" / "full" / "seed2" / "summary.json").exists()

    # seed1 started again from zero (a fresh machine) does not replace the further run kept, until it passes it.
    shutil.rmtree(runs / "env" / "full" / "seed1")
    _run_folder(runs / "env" / "full" / "seed1", "a\n", finished=False)
    out = keep("x")
    assert "seed1 is behind the unfinished run kept" in out.stderr
    assert (results / "env" / "full" / "seed1" / "metrics.jsonl").read_text() == "half\nway\n"
    (runs / "env" / "full" / "seed1" / "metrics.jsonl").write_text("a\nb\nc\n")
    keep("x")
    assert (results / "env" / "full" / "seed1" / "metrics.jsonl").read_text() == "a\nb\nc\n"

    # Restored: finished runs only, where runs/ lacks them.
    shutil.rmtree(tmp_path / "runs")
    keep("--restore", "x")
    assert (runs / "env" / "full" / "seed0" / "summary.json").exists()
    assert not (runs / "env" / "full" / "seed1").exists()
