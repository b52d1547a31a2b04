"""The README's main command: train.sh's defaults, in a short variant, train and report."""
import json
import pathlib
import subprocess

REPO = pathlib.Path(__file__).resolve().parents[1]


def test_train_sh_defaults_train_and_leave_a_curve_and_tensorboard(tmp_path):
    # Only the length and the network size differ from the default run (tiny, not cpu).
    done = subprocess.run(["bash", str(REPO / "docker-less-scripts" / "train.sh"), "--root", str(tmp_path),
                           "--steps", "600", "--eval-every", "300", "--preset", "tiny,dmc-proprio"],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    (summary,) = tmp_path.rglob("summary.json")
    folder = summary.parent
    assert folder.relative_to(tmp_path).parts[:3] == (
        "train", "dmc-cartpole-swingup-action_repeat=8-obs_type=state", "full")
    s = json.loads(summary.read_text())
    assert s["gradient_steps"] > 0 and s["preset"] == "tiny,dmc-proprio"
    evals = [json.loads(line) for line in (folder / "metrics.jsonl").read_text().splitlines()]
    evals = [r for r in evals if r["type"] == "eval"]
    # 125-step episodes at action repeat 8: training starts within the run.
    assert [e["agent_steps"] for e in evals] == [0, 300, 600] and evals[-1]["model_version"] > 0
    assert list((folder / "tb").glob("events.out.tfevents.*"))
    assert list((tmp_path / "train" / "report").glob("curves-*.png"))
    assert "train.sh: done" in done.stdout and "TensorBoard" in done.stdout
