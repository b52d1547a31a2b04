"""Figures and tables from experiment run folders alone (no retraining).

    python -m reswm_client.plots runs/NAME [--out runs/NAME/report] [--budgets 25000,50000,100000] [--partial]
        [--losses wm/reward,wm/reward_fit,actor/entropy]

Writes curves-<env>.png (eval return against env steps and against wall-clock, mean
and spread over seeds, every variant), traces-<env>.png (the action trace of each
variant's last evaluation episode, first seed), and table.md (returns at fixed env-step
budgets and at the end, beside the paper's where it gives them, and control metrics,
mean ± std over seeds, with how often the traced episode's action changes sign or saturates).
With --partial, runs still going count too, up to where they are. With --losses, table.md also
lists those Status loss terms at every evaluation of every run.
"""
from __future__ import annotations

import argparse
import json
import pathlib
from collections import defaultdict

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from reswm_client.metrics import saturation, sign_changes  # noqa: E402

# The conventional agent, then the paper's V1 … V4; the plug-in agents after, each baseline, then
# +ResWM, then +ResWM with a part dropped.
ORDER = {"plain": "plain Dreamer", "absolute": "V1 absolute", "no-odl": "V2 no-odl", "no-reg": "V3 no-reg",
         "full": "V4 full (ResWM)"}
ORDER |= {f"{agent} {variant}": name + suffix
          for agent, name in (("sac", "pixel SAC"), ("deepmdp", "DeepMDP"), ("rad", "RAD"))
          for variant, suffix in (("absolute", ""), ("full", " + ResWM"), ("no-odl", " + ResWM (no ODL)"),
                                  ("no-reg", " + ResWM (no regularisers)"))}

# The paper's headline table at 100K env steps (mean ± std over 5 seeds), by task.
PAPER_100K = {
    "dmc/cartpole-swingup": ("237 ± 49", "476 ± 42", "389 ± 44", "526 ± 59", "694 ± 28", "813 ± 36"),
    "dmc/reacher-easy": ("239 ± 183", "489 ± 152", "471 ± 173", "596 ± 132", "734 ± 87", "894 ± 32"),
    "dmc/cheetah-run": ("118 ± 13", "314 ± 17", "306 ± 25", "413 ± 29", "364 ± 38", "498 ± 49"),
    "dmc/walker-walk": ("95 ± 19", "386 ± 26", "384 ± 197", "572 ± 68", "552 ± 87", "714 ± 57"),
    "dmc/finger-spin": ("230 ± 194", "493 ± 112", "509 ± 72", "706 ± 113", "813 ± 65", "928 ± 86"),
    "dmc/ball_in_cup-catch": ("85 ± 130", "276 ± 68", "704 ± 24", "743 ± 9", "825 ± 49", "865 ± 57"),
}
PAPER_COLUMNS = ("sac absolute", "sac full", "deepmdp absolute", "deepmdp full", "rad absolute", "rad full")

# The paper's Atari games: (random, human, the paper's ResWM score). An Atari "env step" here is
# one agent step, 4 frames.
ATARI = {
    "atari/assault": (222.4, 742.0, 2408.0),
    "atari/beam_rider": (363.9, 16926.5, 3928.0),
    "atari/berzerk": (123.7, 2630.4, 674.0),
    "atari/carnival": (0.0, 3800.0, 4752.0),
    "atari/centipede": (2090.9, 12017.0, 5431.0),
    "atari/chopper_command": (811.0, 7387.8, 3528.0),
    "atari/name_this_game": (2292.3, 8049.0, 10486.0),
    "atari/phoenix": (761.4, 7242.6, 5426.0),
    "atari/space_invaders": (148.0, 1668.7, 927.0),
    "atari/time_pilot": (3568.0, 5229.2, 4076.0),
}


def human_normalised(env: str, score: float) -> float:
    """(score − random) / (human − random) with the paper's constants for ``env``."""
    random, human, _ = ATARI[env.split(" ")[0]]
    return (score - random) / (human - random)


def load_runs(root: pathlib.Path, partial: bool = False) -> dict:
    """{env: {label: [run, ...]}} for every finished run folder below ``root`` (with
    ``partial``, unfinished ones too). A label is the variant, with the agent before it
    for the plug-in agents ("rad full")."""
    runs = defaultdict(lambda: defaultdict(list))
    for spec_path in sorted(root.rglob("run.json")):
        folder = spec_path.parent
        done = (folder / "summary.json").exists()
        if not (done or partial) or not (folder / "metrics.jsonl").exists():
            continue
        spec = json.loads(spec_path.read_text())
        summary = json.loads((folder / "summary.json").read_text()) if done else None
        rows = []
        for line in (folder / "metrics.jsonl").read_text().splitlines():
            try:
                rows.append(json.loads(line))
            except ValueError:  # a line a running run is writing
                break
        evals = [r for r in rows if r["type"] == "eval"]
        if not evals:
            continue
        random = next((r["mean"] for r in rows if r["type"] == "random"), float("nan"))
        resumes = [r["env_steps"] for r in rows if r["type"] == "resume"]
        env = spec["env"] + "".join(f" {k}={v}" for k, v in sorted(spec.get("env_args", {}).items()))
        agent = spec.get("agent", "dreamer")
        label = spec["variant"] if agent == "dreamer" else f"{agent} {spec['variant']}"
        repeat = evals[-1]["env_steps"] / evals[-1]["agent_steps"] if evals[-1]["agent_steps"] else 1
        train = [(r["agent_steps"] * repeat, r["return"]) for r in rows if r["type"] == "train"]
        runs[env][label].append({"summary": summary, "spec": spec, "evals": evals, "random": random,
                                 "resumes": resumes, "train": train})
    return runs


def _variants(variants) -> list[str]:
    """In the paper's order, unknown names last."""
    return sorted(variants, key=lambda v: list(ORDER).index(v) if v in ORDER else len(ORDER))


def at_budget(run: dict, budget: int) -> float | None:
    """The eval return at ``budget`` env steps (the last eval at or before it), if the run got there."""
    evals = [e for e in run["evals"] if e["env_steps"] <= budget]
    return evals[-1]["return_mean"] if evals and _reached(run, budget) else None


def train_at_budget(run: dict, budget: int, last: int = 10) -> float | None:
    """The mean return of the last ``last`` training episodes (the sampled policy, as it
    acts while it trains) ended at or before ``budget`` env steps, if the run got there."""
    returns = [ret for steps, ret in run["train"] if steps <= budget][-last:]
    return float(np.mean(returns)) if returns and _reached(run, budget) else None


def _reached(run: dict, budget: int) -> bool:
    return run["evals"][-1]["env_steps"] >= budget


def _stat(values, digits: int = 1) -> str:
    values = np.asarray(values, dtype=float)
    mean = f"{values.mean():.{digits}f}"
    return f"{mean} ± {values.std():.{digits}f}" if len(values) > 1 else mean


def _save(fig, path: pathlib.Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def curves(env: str, by_variant: dict, path: pathlib.Path) -> None:
    fig, (ax_steps, ax_wall) = plt.subplots(1, 2, figsize=(11, 4))
    for variant in _variants(by_variant):
        seeds = by_variant[variant]
        n = min(len(r["evals"]) for r in seeds)
        ret = np.array([[e["return_mean"] for e in r["evals"][:n]] for r in seeds])
        steps = np.array([e["env_steps"] for e in seeds[0]["evals"][:n]])
        wall = np.array([[e["wall_s"] / 60 for e in r["evals"][:n]] for r in seeds]).mean(axis=0)
        mean, std = ret.mean(axis=0), ret.std(axis=0)
        label = f"{ORDER.get(variant, variant)} ({len(seeds)} seed{'s' if len(seeds) > 1 else ''})"
        for ax, x in ((ax_steps, steps), (ax_wall, wall)):
            ax.plot(x, mean, label=label)
            ax.fill_between(x, mean - std, mean + std, alpha=0.2)
    # Where a run went on in a new process (after a kill or a preemption).
    resumes = sorted({x for seeds in by_variant.values() for r in seeds for x in r.get("resumes", [])})
    for i, x in enumerate(resumes):
        ax_steps.axvline(x, color="black", linestyle="--", linewidth=0.8, label="resumed" if i == 0 else None)
    random = np.mean([r["random"] for seeds in by_variant.values() for r in seeds])
    for ax, xlabel in ((ax_steps, "env steps"), (ax_wall, "wall-clock (min)")):
        ax.axhline(random, color="grey", linestyle=":", label="random policy")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("eval return")
        ax.grid(alpha=0.3)
    ax_steps.legend(fontsize=8)
    fig.suptitle(env)
    _save(fig, path)


def traces(env: str, by_variant: dict, path: pathlib.Path) -> None:
    fig, ax = plt.subplots(figsize=(11, 3.5))
    for variant in _variants(by_variant):
        trace = np.asarray(by_variant[variant][0]["evals"][-1]["trace"])
        ax.plot(trace[:, 0] if trace.ndim > 1 else trace, label=ORDER.get(variant, variant), linewidth=0.9)
    ax.set_xlabel("agent step (last evaluation, first episode, first seed)")
    ax.set_ylabel("a_t (dimension 0)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(env)
    _save(fig, path)


def budget_table(runs: dict, budgets: list[int]) -> list[str]:
    """Per task and variant, the seeds' mean ± std at each budget, then each seed's own row."""
    lines = ["### Evaluation return at fixed budgets (the last evaluation at or before each; mean ± std over "
             "seeds, then each seed; – where no run got there)", "",
             "| task | agent | seeds | " + " | ".join(f"{b // 1000}K" for b in budgets) + " | paper, 100K |",
             "|---|---|---:|" + "---:|" * (len(budgets) + 1)]

    def cells(seeds: list) -> str:
        out = []
        for b in budgets:
            values = [x for x in (at_budget(r, b) for r in seeds) if x is not None]
            out.append(_stat(values) + (f" ({len(values)})" if len(values) < len(seeds) else "") if values else "–")
        return " | ".join(out)

    for e in sorted(runs):
        # The paper's table is of the plain tasks: a distracting background is another task.
        plain = "background=" not in e
        paper = dict(zip(PAPER_COLUMNS, PAPER_100K.get(e.split(" ")[0], ()) if plain else (), strict=False))
        for v in _variants(runs[e]):
            seeds = runs[e][v]
            lines.append(f"| {e} | {ORDER.get(v, v)} | {len(seeds)} | {cells(seeds)} | {paper.get(v, '–')} |")
            if len(seeds) > 1:
                for r in sorted(seeds, key=lambda r: r["spec"].get("seed", 0)):
                    lines.append(f"| | {ORDER.get(v, v)}, seed {r['spec'].get('seed', '?')} | 1 | {cells([r])} | |")
    return lines + [""]


def atari_table(runs: dict, budgets: list[int]) -> list[str]:
    """Human-normalised scores of the Atari runs at each budget and at the end, per game and
    as the mean and median over the games each variant was run on, beside the paper's; for
    the evaluation episodes and for the training episodes."""
    games = [e for e in sorted(runs) if e.split(" ")[0] in ATARI]
    if not games:
        return []
    lines = ["### Atari: human-normalised score, (score − random) / (human − random) with the paper's constants "
             "(mean over seeds; the raw score in brackets)", "",
             "eval: the evaluation episodes (see the run's config for model.discrete_eval_sample); train: the "
             "last 10 training episodes before each point.", "",
             "| game | agent | policy | seeds | " + " | ".join(f"{b // 1000}K" for b in budgets)
             + " | final | paper |", "|---|---|---|---:|" + "---:|" * (len(budgets) + 2)]
    per_row = defaultdict(lambda: defaultdict(list))  # (variant, policy) -> column -> one value per game
    policies = {"eval": at_budget, "train": train_at_budget}

    def cell(env: str, scores: list, column: str, row: tuple) -> str:
        scores = [x for x in scores if x is not None]
        if not scores:
            return "–"
        score = float(np.mean(scores))
        per_row[row][column].append(human_normalised(env, score))
        return f"{human_normalised(env, score):.2f} ({score:.0f})"

    for e in games:
        _, _, paper = ATARI[e.split(" ")[0]]
        for v in _variants(runs[e]):
            seeds = runs[e][v]
            steps = min(r["evals"][-1]["env_steps"] for r in seeds)
            for policy, score in policies.items():
                cells = [cell(e, [score(r, b) for r in seeds], str(b), (v, policy)) for b in budgets]
                final = cell(e, [score(r, r["evals"][-1]["env_steps"]) for r in seeds], "final", (v, policy))
                lines.append(f"| {e} | {ORDER.get(v, v)} | {policy} | {len(seeds)} | " + " | ".join(cells)
                             + f" | {final} at {steps // 1000}K | {human_normalised(e, paper):.2f} ({paper:.0f}) |")
    paper_hns = [human_normalised(g, s) for g, (_, _, s) in ATARI.items()]
    for name, fn in (("mean", np.mean), ("median", np.median)):
        for (v, policy), columns in per_row.items():
            cells = [f"{fn(columns[c]):.2f} ({len(columns[c])} games)" if columns[c] else "–"
                     for c in [str(b) for b in budgets] + ["final"]]
            lines.append(f"| {name} | {ORDER.get(v, v)} | {policy} | | " + " | ".join(cells)
                         + f" | {fn(paper_hns):.2f} (10 games) |")
    return lines + [""]


# RQ3 ("residual > ODL > regularisation"): dropping the residual (V1) costs the most, the ODL
# (V2) less, the regularisers (V3) least.
PAPER_ABLATION_ORDER = ("full", "no-reg", "no-odl", "absolute")


def _ranked(values: dict) -> tuple[str, bool]:
    """``values`` {variant: per-seed numbers} ranked by mean, "≈" between neighbours closer
    than the larger of their seed spreads (std); and whether that is the paper's order."""
    present = [v for v in PAPER_ABLATION_ORDER if v in values]
    ranked = sorted(present, key=lambda v: -values[v].mean())
    name = {v: f"{ORDER[v]} {values[v].mean():.1f} ({len(values[v])})" for v in present}
    text = name[ranked[0]]
    for hi, lo in zip(ranked, ranked[1:], strict=False):
        close = values[hi].mean() - values[lo].mean() < max(values[hi].std(), values[lo].std())
        text += f" {'≈' if close else '>'} {name[lo]}"
    return text, ranked == present


def ablation_order(runs: dict, last: int = 3) -> list[str]:
    """Per task with at least two of V1–V4: the variants ranked by the final evaluation, and
    by the mean of each run's last ``last`` evaluations (``last`` times the episodes, so
    less noisy than one evaluation), each against the paper's order."""
    lines = []
    for e in sorted(runs):
        present = [v for v in PAPER_ABLATION_ORDER if v in runs[e]]
        if len(present) < 2:
            continue
        final = {v: np.array([r["evals"][-1]["return_mean"] for r in runs[e][v]]) for v in present}
        late = {v: np.array([np.mean([x["return_mean"] for x in r["evals"][-last:]]) for r in runs[e][v]])
                for v in present}
        cells = [f"{text} | {'yes' if same else 'no'}" for text, same in (_ranked(final), _ranked(late))]
        lines.append(f"| {e} | " + " | ".join(cells) + " |")
    if not lines:
        return []
    return ["### Ablation order (evaluation return, mean over seeds (how many); ≈: closer than the seeds' spread)",
            "", "The paper's RQ3 order: " + " > ".join(ORDER[v] for v in PAPER_ABLATION_ORDER) + ".", "",
            f"| task | by the final evaluation | the paper's? | by the mean of the last {last} evaluations "
            "| the paper's? |", "|---|---|---|---|---|", *lines, ""]


def losses_table(runs: dict, keys: list[str]) -> list[str]:
    """The named loss terms as Status gave them at each evaluation (the latest gradient
    step's batch, so one batch's noise), per run: what a reader checks a diagnosis against."""
    lines = ["### Loss terms at each evaluation (Status at the evaluation: the latest gradient step's batch)",
             "", "| task | variant | seed | env steps | gradient steps | return | " + " | ".join(keys) + " |",
             "|---|---|---:|---:|---:|---:|" + "---:|" * len(keys)]
    for env in sorted(runs):
        for v in _variants(runs[env]):
            for run in sorted(runs[env][v], key=lambda r: r["spec"]["seed"]):
                for e in run["evals"]:
                    losses = e.get("losses", {})
                    cells = [f"{losses[k]:.3f}" if k in losses else "–" for k in keys]
                    lines.append(f"| {env} | {ORDER.get(v, v)} | {run['spec']['seed']} | {e['env_steps']} | "
                                 f"{e.get('gradient_steps', '–')} | {e['return_mean']:.1f} | " + " | ".join(cells) + " |")
    return lines + [""]


def table(runs: dict, budgets: list[int] = (), losses: list[str] = ()) -> str:
    envs = sorted(runs)
    variants = _variants({v for e in envs for v in runs[e]})
    lines = budget_table(runs, list(budgets)) if budgets else []
    lines += atari_table(runs, list(budgets))
    lines += ablation_order(runs)
    lines += ["### Final evaluation return (mean ± std over seeds)", "",
             "| variant | " + " | ".join(envs) + " |", "|---|" + "---:|" * len(envs)]
    for v in variants:
        cells = [_stat([r["evals"][-1]["return_mean"] for r in runs[e][v]]) if v in runs[e] else "–" for e in envs]
        lines.append(f"| {ORDER.get(v, v)} | " + " | ".join(cells) + " |")
    random = [_stat([r["random"] for seeds in runs[e].values() for r in seeds]) for e in envs]
    lines.append("| random policy | " + " | ".join(random) + " |")
    lines += ["", "### Control metrics at the final evaluation (mean ± std over seeds; lower is smoother / cheaper)", "",
              "The last two columns are of the traced episode alone (the first of the evaluation): the share of "
              "steps whose action changes sign, and of steps with |a_t| > 0.9 (near bang-bang when both are high).",
              "",
              "| task | variant | seeds | env steps | mean abs(a_t − a_t−1) | smoothness (FFT) | energy Σ‖a_t‖² "
              "| sign changes | abs(a_t) > 0.9 |",
              "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for e in envs:
        for v in _variants(runs[e]):
            seeds = runs[e][v]
            last = [r["evals"][-1] for r in seeds]
            lines.append(f"| {e} | {ORDER.get(v, v)} | {len(seeds)} | {last[0]['env_steps']} | "
                         f"{_stat([x['mean_abs_change_mean'] for x in last], 3)} | "
                         f"{_stat([x['smoothness_mean'] for x in last], 3)} | {_stat([x['energy_mean'] for x in last])} | "
                         f"{_stat([sign_changes(x['trace']) for x in last], 3)} | "
                         f"{_stat([saturation(x['trace']) for x in last], 3)} |")
    if losses:
        lines += ["", *losses_table(runs, list(losses))]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m reswm_client.plots", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("root", help="an experiment folder (runs/NAME)")
    p.add_argument("--out", help="where to write (default: ROOT/report)")
    p.add_argument("--budgets", default="25000,50000,100000", help="env steps, comma-separated")
    p.add_argument("--partial", action="store_true", help="runs still going count too, up to where they are")
    p.add_argument("--losses", default="", help="Status loss terms to list at each evaluation, comma-separated")
    args = p.parse_args(argv)
    root = pathlib.Path(args.root)
    out = pathlib.Path(args.out) if args.out else root / "report"
    runs = load_runs(root, args.partial)
    if not runs:
        raise SystemExit(f"no finished run (summary.json) below {root}")
    out.mkdir(parents=True, exist_ok=True)
    for env, by_variant in runs.items():
        slug = env.replace("/", "-").replace(" ", "_")
        curves(env, by_variant, out / f"curves-{slug}.png")
        traces(env, by_variant, out / f"traces-{slug}.png")
    text = table(runs, [int(b) for b in args.budgets.split(",") if b], [k for k in args.losses.split(",") if k])
    (out / "table.md").write_text(text)
    print(text)
    print(f"figures and table in {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
