"""The report's tables, from run folders written by hand (no server)."""
import json
import statistics

import pytest

from reswm_client import plots


def write_run(root, env, variant, seed, evals, random=0.0):
    folder = root / env.replace("/", "-") / variant / f"seed{seed}"
    folder.mkdir(parents=True)
    (folder / "run.json").write_text(json.dumps({"env": env, "variant": variant, "seed": seed}))
    rows = [{"type": "random", "mean": random}]
    for i, (steps, ret) in enumerate(evals):
        rows.append({"type": "eval", "agent_steps": steps, "env_steps": steps, "return_mean": ret,
                     "wall_s": 60.0 * i, "trace": [0, 1, 2], "mean_abs_change_mean": 1.0,
                     "smoothness_mean": 0.5, "energy_mean": 3.0})
    (folder / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (folder / "summary.json").write_text("{}")


def test_the_paper_atari_constants_give_its_normalised_mean_and_median():
    scores = [plots.human_normalised(g, paper) for g, (_, _, paper) in plots.ATARI.items()]
    assert len(scores) == 10
    assert round(statistics.mean(scores), 2) == 0.96 and round(statistics.median(scores), 2) == 0.46
    assert plots.human_normalised("atari/assault", 742.0) == pytest.approx(1.0)
    assert plots.human_normalised("atari/carnival", 0.0) == 0.0


def test_atari_runs_are_reported_human_normalised_at_each_budget(tmp_path):
    # Two seeds of assault, one of carnival; carnival never reached 100K.
    write_run(tmp_path, "atari/assault", "full", 0, [(0, 222.4), (50_000, 482.2), (100_000, 742.0)])
    write_run(tmp_path, "atari/assault", "full", 1, [(0, 222.4), (50_000, 222.4), (100_000, 222.4)])
    write_run(tmp_path, "atari/carnival", "full", 0, [(0, 0.0), (40_000, 1710.0), (60_000, 2660.0)])
    assert plots.main([str(tmp_path), "--budgets", "50000,100000"]) == 0
    text = (tmp_path / "report" / "table.md").read_text()
    section = text.split("### Atari")[1].split("###")[0]
    rows = {tuple(c.strip() for c in line.split("|")[1:3]): line for line in section.splitlines()
            if line.startswith("| ")}
    assault = rows[("atari/assault", "V4 full (ResWM)")]
    # Seed means: 352.3 at 50K (0.25 normalised), 482.2 at 100K (0.50); the paper's 2408 is 4.21.
    assert "| 0.25 (352) | 0.50 (482) | 0.50 (482) at 100K | 4.21 (2408) |" in assault
    carnival = rows[("atari/carnival", "V4 full (ResWM)")]
    assert "| 0.45 (1710) | – | 0.70 (2660) at 60K | 1.25 (4752) |" in carnival
    # Over the games each budget has: both at 50K, assault alone at 100K.
    assert "| 0.35 (2 games) | 0.50 (1 games) | 0.60 (2 games) | 0.96 (10 games) |" in rows[("mean", "V4 full (ResWM)")]
    assert "| 0.46 (10 games) |" in rows[("median", "V4 full (ResWM)")]
