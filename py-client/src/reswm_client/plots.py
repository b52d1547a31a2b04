"""Figures and tables from experiment run folders alone (no retraining).

    python -m reswm_client.plots runs/NAME [--out runs/NAME/report]

Writes curves-<env>.png (eval return against env steps and against wall-clock, mean
and spread over seeds, every variant), traces-<env>.png (the action trace of each
variant's last evaluation episode, first seed), and table.md (final returns and
control metrics, mean ± std over seeds).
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

# The paper's order: V1 … V4.
ORDER = {"absolute": "V1 absolute", "no-odl": "V2 no-odl", "no-reg": "V3 no-reg", "full": "V4 full (ResWM)"}


def load_runs(root: pathlib.Path) -> dict:
    """{env: {variant: [run, ...]}} for every finished run folder below ``root``."""
    runs = defaultdict(lambda: defaultdict(list))
    for summary_path in sorted(root.rglob("summary.json")):
        folder = summary_path.parent
        summary = json.loads(summary_path.read_text())
        rows = [json.loads(line) for line in (folder / "metrics.jsonl").read_text().splitlines() if line]
        evals = [r for r in rows if r["type"] == "eval"]
        random = next((r["mean"] for r in rows if r["type"] == "random"), float("nan"))
        resumes = [r["env_steps"] for r in rows if r["type"] == "resume"]
        env = summary["env"] + "".join(f" {k}={v}" for k, v in sorted(summary.get("env_args", {}).items()))
        runs[env][summary["variant"]].append({"summary": summary, "evals": evals, "random": random, "resumes": resumes})
    return runs


def _variants(variants) -> list[str]:
    """In the paper's order, unknown names last."""
    return sorted(variants, key=lambda v: list(ORDER).index(v) if v in ORDER else len(ORDER))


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


def table(runs: dict) -> str:
    envs = sorted(runs)
    variants = _variants({v for e in envs for v in runs[e]})
    lines = ["### Final evaluation return (mean ± std over seeds)", "",
             "| variant | " + " | ".join(envs) + " |", "|---|" + "---:|" * len(envs)]
    for v in variants:
        cells = [_stat([r["evals"][-1]["return_mean"] for r in runs[e][v]]) if v in runs[e] else "–" for e in envs]
        lines.append(f"| {ORDER.get(v, v)} | " + " | ".join(cells) + " |")
    random = [_stat([r["random"] for seeds in runs[e].values() for r in seeds]) for e in envs]
    lines.append("| random policy | " + " | ".join(random) + " |")
    lines += ["", "### Control metrics at the final evaluation (mean ± std over seeds; lower is smoother / cheaper)", "",
              "| task | variant | seeds | env steps | mean abs(a_t − a_t−1) | smoothness (FFT) | energy Σ‖a_t‖² |",
              "|---|---|---:|---:|---:|---:|---:|"]
    for e in envs:
        for v in _variants(runs[e]):
            seeds = runs[e][v]
            last = [r["evals"][-1] for r in seeds]
            lines.append(f"| {e} | {ORDER.get(v, v)} | {len(seeds)} | {last[0]['env_steps']} | "
                         f"{_stat([x['mean_abs_change_mean'] for x in last], 3)} | "
                         f"{_stat([x['smoothness_mean'] for x in last], 3)} | {_stat([x['energy_mean'] for x in last])} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m reswm_client.plots", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("root", help="an experiment folder (runs/NAME)")
    p.add_argument("--out", help="where to write (default: ROOT/report)")
    args = p.parse_args(argv)
    root = pathlib.Path(args.root)
    out = pathlib.Path(args.out) if args.out else root / "report"
    runs = load_runs(root)
    if not runs:
        raise SystemExit(f"no finished run (summary.json) below {root}")
    out.mkdir(parents=True, exist_ok=True)
    for env, by_variant in runs.items():
        slug = env.replace("/", "-").replace(" ", "_")
        curves(env, by_variant, out / f"curves-{slug}.png")
        traces(env, by_variant, out / f"traces-{slug}.png")
    text = table(runs)
    (out / "table.md").write_text(text)
    print(text)
    print(f"figures and table in {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
