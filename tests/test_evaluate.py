"""A run's checkpoint evaluated again: greedy and sampled episodes, the run's folder untouched."""
import json
import shutil

import numpy as np
import pytest

from reswm_client import evaluate, experiment


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    args = ["--name", "e", "--root", str(root), "--env", "dmc/cartpole-swingup", "--agent", "rad",
            "--env-arg", "action_repeat=8", "--env-arg", "size=(20,20)", "--variants", "full",
            "--seeds", "0", "--preset", "tiny", "--steps", "250", "--eval-every", "250", "--eval-episodes", "1",
            "--random-episodes", "1", "--set", "train.prefill_steps=100"]
    assert experiment.main(args) == 0
    (summary,) = root.rglob("summary.json")
    return summary.parent


def files(folder):
    return {p: (p.stat().st_size, p.stat().st_mtime_ns) for p in folder.rglob("*") if p.is_file()}


def test_greedy_repeats_sampled_differs_and_the_run_is_only_read(run, tmp_path):
    before = files(run)
    first = evaluate.evaluate_checkpoint(run, episodes=2)
    again = evaluate.evaluate_checkpoint(run, episodes=2, modes=("greedy",))
    assert files(run) == before
    checkpoint = (run / "ckpt" / "latest").read_text().strip()
    assert first["checkpoint"] == checkpoint
    assert first["gradient_steps"] == int(checkpoint.split("-")[1]) > 0
    greedy, sampled = first["modes"]["greedy"], first["modes"]["sampled"]
    assert [e["length"] for e in greedy + sampled] == [125] * 4
    for a, b in zip(greedy, again["modes"]["greedy"], strict=True):
        np.testing.assert_array_equal(a["actions"], b["actions"])
    # The same env seed, the same first observation: only the sampling tells them apart.
    assert not np.allclose(greedy[0]["actions"], sampled[0]["actions"], atol=1e-3)

    out = tmp_path / "eval.json"
    assert evaluate.main([str(run), "--episodes", "1", "--modes", "greedy", "--out", str(out)]) == 0
    written = json.loads(out.read_text())
    np.testing.assert_allclose(written["modes"]["greedy"][0]["actions"], greedy[0]["actions"], rtol=1e-6)


def test_what_is_not_a_run_or_a_mode_is_refused(run, tmp_path, capsys):
    assert evaluate.main([str(tmp_path)]) == 2
    assert "not a run folder" in capsys.readouterr().err
    assert evaluate.main([str(run), "--modes", "greedy,noisy"]) == 2
    assert "unknown modes ['noisy']" in capsys.readouterr().err
    assert evaluate.main([str(run), "--checkpoint", "ckpt-999"]) == 2
    assert "is not a checkpoint" in capsys.readouterr().err
    kept = tmp_path / "kept"  # a run as results/ keeps it
    kept.mkdir()
    shutil.copy(run / "run.json", kept)
    assert evaluate.main([str(kept)]) == 2
    assert "holds no checkpoint" in capsys.readouterr().err


def test_a_checkpoint_pruned_while_being_copied(run, tmp_path, monkeypatch, capsys):
    run = shutil.copytree(run, tmp_path / "run")
    old = (run / "ckpt" / "latest").read_text().strip()
    copytree = shutil.copytree

    def prune_first(src, dst, **kw):
        # What the run's next checkpoint does: write a newer one, point latest at it, prune this.
        if src.name == old and src.exists():
            copytree(src, src.parent / "ckpt-999999999")
            (src.parent / "latest").write_text("ckpt-999999999")
            shutil.rmtree(src)
        return copytree(src, dst, **kw)

    monkeypatch.setattr(evaluate.shutil, "copytree", prune_first)
    assert evaluate.evaluate_checkpoint(run, episodes=1, modes=("greedy",))["checkpoint"] == "ckpt-999999999"

    (run / "ckpt" / "ckpt-999999999").rename(run / "ckpt" / old)
    (run / "ckpt" / "latest").write_text(old)
    assert evaluate.main([str(run), "--checkpoint", old, "--episodes", "1"]) == 2
    assert "was pruned by its run while being copied" in capsys.readouterr().err
