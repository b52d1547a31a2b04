"""The report's tables, from run folders written by hand (no server)."""
import json
import statistics

import pytest

from reswm_client import plots


def write_run(root, env, variant, seed, evals, random=0.0, train=(), trace=(0, 1, 2), agent=None, env_args=None,
              losses=None):
    folder = root / env.replace("/", "-") / (f"{agent}-{variant}" if agent else variant) / f"seed{seed}"
    folder.mkdir(parents=True)
    spec = {"env": env, "variant": variant, "seed": seed, "env_args": env_args or {}} | ({"agent": agent} if agent else {})
    (folder / "run.json").write_text(json.dumps(spec))
    rows = [{"type": "random", "mean": random}]
    rows += [{"type": "train", "agent_steps": steps, "return": ret, "wall_s": 0.0} for steps, ret in train]
    for i, (steps, ret) in enumerate(evals):
        rows.append({"type": "eval", "agent_steps": steps, "env_steps": steps, "return_mean": ret,
                     "wall_s": 60.0 * i, "trace": list(trace), "mean_abs_change_mean": 1.0,
                     "smoothness_mean": 0.5, "energy_mean": 3.0}
                    | ({"losses": losses[i], "gradient_steps": 10 * i} if losses else {}))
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
    # Training episodes: the last 10 before 50K average 482.2; before 100K (and at the end), 742.
    train = [(1000 * i, 0.0) for i in range(5)] + [(40_000 + i, 482.2) for i in range(10)]
    train += [(60_000 + i, 742.0) for i in range(10)] + [(200_000, 9999.0)]  # after the end: not counted
    write_run(tmp_path, "atari/assault", "full", 0, [(0, 222.4), (50_000, 482.2), (100_000, 742.0)], train=train)
    write_run(tmp_path, "atari/assault", "full", 1, [(0, 222.4), (50_000, 222.4), (100_000, 222.4)])
    write_run(tmp_path, "atari/carnival", "full", 0, [(0, 0.0), (40_000, 1710.0), (60_000, 2660.0)])
    assert plots.main([str(tmp_path), "--budgets", "50000,100000"]) == 0
    text = (tmp_path / "report" / "table.md").read_text()
    section = text.split("### Atari")[1].split("###")[0]
    rows = {tuple(c.strip() for c in line.split("|")[1:4]): line for line in section.splitlines()
            if line.startswith("| ")}
    assault = rows[("atari/assault", "V4 full (ResWM)", "eval")]
    # Seed means: 352.3 at 50K (0.25 normalised), 482.2 at 100K (0.50); the paper's 2408 is 4.21.
    assert "| 0.25 (352) | 0.50 (482) | 0.50 (482) at 100K | 4.21 (2408) |" in assault
    # Seed 0's training episodes alone (seed 1 logged none).
    assert "| 0.50 (482) | 1.00 (742) | 1.00 (742) at 100K |" in rows[("atari/assault", "V4 full (ResWM)", "train")]
    carnival = rows[("atari/carnival", "V4 full (ResWM)", "eval")]
    assert "| 0.45 (1710) | – | 0.70 (2660) at 60K | 1.25 (4752) |" in carnival
    # Over the games each budget has: both at 50K, assault alone at 100K.
    assert "| 0.35 (2 games) | 0.50 (1 games) | 0.60 (2 games) | 0.96 (10 games) |" in rows[("mean", "V4 full (ResWM)", "eval")]
    assert "| 0.46 (10 games) |" in rows[("median", "V4 full (ResWM)", "eval")]


def test_the_ablation_order_is_ranked_by_final_return_and_checked_against_the_papers(tmp_path):
    finals = {"full": [500, 520], "no-reg": [300, 310], "no-odl": [295, 320], "absolute": [400, 380]}
    for variant, values in finals.items():
        for seed, value in enumerate(values):
            # The mean of the last 3 evaluations is value / 3, except for V1's seed 0, which was
            # better before its end: (1200 + 600 + 400) / 3 = 733.3.
            early = [1200.0, 600.0] if (variant, seed) == ("absolute", 0) else [0.0, 0.0]
            write_run(tmp_path / "a", "dmc/walker-walk", variant, seed,
                      [(0, 0.0), (500, early[0]), (750, early[1]), (1000, value)])
    for value, variant in enumerate(["absolute", "no-odl", "no-reg", "full"]):
        write_run(tmp_path / "a", "dmc/finger-spin", variant, 0, [(0, 0.0), (1000, 100.0 * value)])
    write_run(tmp_path / "a", "dmc/hopper-hop", "full", 0, [(0, 0.0), (1000, 9.0)])  # one variant: no row
    assert plots.main([str(tmp_path / "a")]) == 0
    section = (tmp_path / "a" / "report" / "table.md").read_text().split("### Ablation order")[1].split("###")[0]
    finger, row = [line for line in section.splitlines() if line.startswith("| dmc/")]
    assert finger.startswith("| dmc/finger-spin | V4 full (ResWM) 300.0 (1) > V3 no-reg 200.0 (1) >")
    assert finger.endswith("| yes | V4 full (ResWM) 150.0 (1) > V3 no-reg 100.0 (1) > V2 no-odl 50.0 (1) > "
                           "V1 absolute 0.0 (1) | yes |")
    by_final, paper, by_late, paper_late = (c.strip() for c in row.split("|")[2:6])
    # V1 beats V2 and V3 here, so not the paper's order; V3 and V2 are within their spread.
    assert by_final == ("V4 full (ResWM) 510.0 (2) > V1 absolute 390.0 (2) > V2 no-odl 307.5 (2) "
                        "≈ V3 no-reg 305.0 (2)")
    assert paper == "no"
    # By the late means V1 leads, (733.3 + 126.7) / 2 = 430.0, but its seeds spread 303.3, more
    # than its lead over V4 (170.0 ± 3.3); V4's lead over V2 (102.5 ± 4.2) is more than either spread.
    assert by_late.startswith("V1 absolute 430.0 (2) ≈ V4 full (ResWM) 170.0 (2) > V2 no-odl 102.5 (2)")
    assert paper_late == "no"


def test_the_budget_table_gives_the_seeds_mean_and_each_seed(tmp_path):
    write_run(tmp_path, "dmc/cartpole-swingup", "full", 1, [(0, 10.0), (40_000, 300.0), (100_000, 500.0)])
    write_run(tmp_path, "dmc/cartpole-swingup", "full", 0, [(0, 10.0), (50_000, 100.0), (90_000, 200.0)])
    assert plots.main([str(tmp_path), "--budgets", "50000,100000"]) == 0
    section = (tmp_path / "report" / "table.md").read_text().split("### Evaluation return at fixed budgets")[1]
    rows = [line for line in section.split("###")[0].splitlines() if line.startswith("| ")][1:]
    # The last evaluation at or before each budget; seed 0 never got to 100K.
    assert rows == ["| dmc/cartpole-swingup | V4 full (ResWM) | 2 | 200.0 ± 100.0 | 500.0 (1) | – |",
                    "| | V4 full (ResWM), seed 0 | 1 | 100.0 | – | |",
                    "| | V4 full (ResWM), seed 1 | 1 | 300.0 | 500.0 | |"]


def test_plug_in_variants_are_named_for_their_agent_and_ordered_after_its_baseline(tmp_path):
    for variant in ("no-odl", "full", "absolute"):
        write_run(tmp_path, "dmc/cartpole-swingup", variant, 0, [(0, 1.0), (100_000, 2.0)], agent="rad")
    assert plots.main([str(tmp_path), "--budgets", "100000"]) == 0
    section = (tmp_path / "report" / "table.md").read_text().split("### Evaluation return at fixed budgets")[1]
    names = [line.split(" | ")[1] for line in section.split("###")[0].splitlines() if line.startswith("| dmc/")]
    # The paper has no column for the ablated plug-in agent.
    assert names == ["RAD", "RAD + ResWM", "RAD + ResWM (no ODL)"]
    assert "| RAD + ResWM (no ODL) | 1 | 2.0 | – |" in section
    assert "| RAD + ResWM | 1 | 2.0 | 813 ± 36 |" in section


def test_a_distracting_background_gets_no_paper_column(tmp_path):
    write_run(tmp_path, "dmc/cartpole-swingup", "full", 0, [(0, 1.0), (100_000, 2.0)], agent="rad",
              env_args={"background": "images", "action_repeat": 8})
    assert plots.main([str(tmp_path), "--budgets", "100000"]) == 0
    table = (tmp_path / "report" / "table.md").read_text()
    assert "| dmc/cartpole-swingup action_repeat=8 background=images | RAD + ResWM | 1 | 2.0 | – |" in table


def test_the_control_table_counts_sign_changes_and_saturation_of_the_final_traced_episode(tmp_path):
    # Seed 0 alternates at the box's edge (3 sign changes in 3 steps, all saturated); seed 1
    # stays positive and saturates half the time.
    write_run(tmp_path, "dmc/cartpole-swingup", "full", 0, [(0, 1.0), (100, 2.0)], trace=[1.0, -1.0, 1.0, -1.0])
    write_run(tmp_path, "dmc/cartpole-swingup", "full", 1, [(0, 1.0), (100, 2.0)], trace=[0.95, 0.5, 0.99, 0.1])
    assert plots.main([str(tmp_path), "--budgets", ""]) == 0
    section = (tmp_path / "report" / "table.md").read_text().split("### Control metrics")[1]
    row, = [line for line in section.splitlines() if line.startswith("| dmc/")]
    assert row.endswith("| 0.500 ± 0.500 | 0.750 ± 0.250 |")


def test_the_losses_table_lists_the_named_terms_at_every_evaluation(tmp_path):
    write_run(tmp_path, "atari/assault", "full", 1, [(0, 200.0), (1000, 250.0)],
              losses=[{"wm/reward": 3.5}, {"wm/reward": 1.25, "wm/reward_fit": 0.125}])
    write_run(tmp_path, "atari/assault", "full", 0, [(0, 100.0)], losses=[{"wm/reward": 4.0, "actor/entropy": 1.8}])
    assert plots.main([str(tmp_path), "--losses", "wm/reward_fit,wm/reward"]) == 0
    section = (tmp_path / "report" / "table.md").read_text().split("### Loss terms at each evaluation")[1]
    rows = [line for line in section.splitlines() if line.startswith("| atari/")]
    # Seeds in order, evaluations in order, the named terms alone, – where a row lacks one.
    assert rows == ["| atari/assault | V4 full (ResWM) | 0 | 0 | 0 | 100.0 | – | 4.000 |",
                    "| atari/assault | V4 full (ResWM) | 1 | 0 | 0 | 200.0 | – | 3.500 |",
                    "| atari/assault | V4 full (ResWM) | 1 | 1000 | 10 | 250.0 | 0.125 | 1.250 |"]
    assert plots.main([str(tmp_path)]) == 0
    assert "### Loss terms" not in (tmp_path / "report" / "table.md").read_text()
