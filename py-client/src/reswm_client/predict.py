"""The world model's open-loop predictions next to the truth (DreamerV3's "openl").

    python -m reswm_client.predict --server 127.0.0.1:50051 --env dmc/cartpole-swingup \\
        --context 5 --steps 50 --out openl.png

Plays one deterministic episode in an eval session (nothing is stored) for ``--steps``
agent steps, sends its observations and the actions Act gave back to ``Predict``, and draws
what came back: for frames, rows of truth, model and error (the model reconstructs the
first ``--context`` frames and imagines the rest from the actions alone); for vector
observations, true against predicted curves per dimension. The experiment harness saves
one per evaluation of the world model (``openl/`` in its run folder).
"""
from __future__ import annotations

import argparse
import pathlib

import numpy as np

from reswm_client.client import Action, AgentClient

CONTEXT, STEPS = 5, 50  # DreamerV3's openl shows 5 observed frames, then the model alone


def record(client: AgentClient, env, steps: int, seed: int) -> tuple[list[np.ndarray], list[Action]]:
    """Observations o_0 … and the actions Act gave at each (one fewer), from one
    deterministic episode's start; ends early with the episode."""
    agent = client.open_session(env.observation_space, env.action_space, eval=True)
    obs, _ = env.reset(seed=seed)
    seen, taken = [obs], []
    try:
        for _ in range(steps - 1):
            action = agent.act(obs)
            taken.append(agent.last)
            obs, reward, terminated, truncated, _ = env.step(action)
            agent.observe(obs, reward, terminated, truncated)
            seen.append(obs)
            if terminated or truncated:
                break
    finally:
        agent.close()
    return seen, taken


def draw(truth: np.ndarray, model: np.ndarray, errors: np.ndarray, context: int, out, title: str = "") -> None:
    """A PNG: truth / model / error strips for frames, or curves for vectors."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = len(truth)
    if truth.ndim == 4:  # [T, H, W, C] uint8
        cols = np.unique(np.linspace(0, steps - 1, min(steps, 16)).round().astype(int))
        fig, axes = plt.subplots(3, len(cols), figsize=(1.1 * len(cols), 3.8), squeeze=False)
        diff = np.abs(truth.astype(np.float32) - model.astype(np.float32)).mean(-1) / 255.0
        for j, t in enumerate(cols):
            for i, (img, cmap) in enumerate([(truth[t], None), (model[t], None), (diff[t], "magma")]):
                ax = axes[i, j]
                ax.imshow(img.squeeze() if img.ndim == 3 and img.shape[-1] == 1 else img,
                          cmap=cmap if img.ndim == 2 or img.shape[-1] == 1 else None,
                          vmin=0 if cmap else None, vmax=1 if cmap else None)
                ax.set_xticks([])
                ax.set_yticks([])
            axes[0, j].set_title(f"t={t}" + (" obs" if t < context else ""), fontsize=7)
            axes[2, j].set_xlabel(f"{errors[t]:.4f}", fontsize=6)
        for i, name in enumerate(["truth", "model", "error"]):
            axes[i, 0].set_ylabel(name, fontsize=8)
    else:  # [T, D] vectors
        dims = min(truth.shape[1], 12)
        cols = min(dims, 4)
        rows = -(-dims // cols)
        fig, axes = plt.subplots(rows, cols, figsize=(3 * cols, 2.2 * rows), squeeze=False)
        for d in range(dims):
            ax = axes[d // cols, d % cols]
            ax.plot(truth[:, d], label="true", color="k", lw=1.2)
            ax.plot(model[:, d], label="model", color="tab:red", lw=1.2, ls="--")
            ax.axvline(context - 0.5, color="grey", lw=0.8, ls=":")
            ax.set_title(f"dim {d}", fontsize=8)
        for d in range(dims, rows * cols):
            axes[d // cols, d % cols].axis("off")
        axes[0, 0].legend(fontsize=7)
    fig.suptitle(title + f"  (observed: t < {context}; mean squared error observed "
                 f"{errors[:context].mean():.4f}, imagined {errors[context:].mean() if steps > context else 0:.4f})",
                 fontsize=8)
    fig.tight_layout()
    pathlib.Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


def predict_episode(client: AgentClient, observations, actions, out, context: int = CONTEXT, title: str = ""):
    """Asks the server for the prediction of this episode and draws it; returns the errors."""
    context = min(context, len(observations))
    model, errors, version = client.predict(observations, actions, context)
    draw(np.stack(observations), model, errors, context, out, title or f"model version {version}")
    return errors


def main(argv: list[str] | None = None) -> int:
    from reswm_client.runner import env_kwargs
    from reswm_envs import make_env

    p = argparse.ArgumentParser(prog="python -m reswm_client.predict", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--server", default="127.0.0.1:50051")
    p.add_argument("--env", default="dmc/cartpole-swingup")
    p.add_argument("--env-arg", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--context", type=int, default=CONTEXT, help="observations the model sees")
    p.add_argument("--steps", type=int, default=STEPS, help="observations in all")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="openl.png")
    args = p.parse_args(argv)
    env = make_env(args.env, **env_kwargs(args.env_arg))
    with AgentClient(args.server) as client:
        observations, actions = record(client, env, args.steps, args.seed)
        errors = predict_episode(client, observations, actions, args.out, args.context, title=args.env)
    print(f"{args.out}: {len(observations)} steps, mean squared error {errors[:args.context].mean():.4f} "
          f"observed, {errors[args.context:].mean() if len(errors) > args.context else 0:.4f} imagined")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
