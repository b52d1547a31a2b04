"""Attention maps of checkpoints' encoders, drawn over the frames they saw (the paper's
figure): one row per checkpoint, the map upsampled and laid over each frame.

    python -m reswm_client.attention RUN_A/ckpt RUN_B/ckpt [--count 6] [--out attention.png]

Each checkpoint's maps come from ``attention-maps`` (the channel-wise mean of the absolute
activations of the encoder's last conv layer, for the ODL of the difference its FC reads,
through a spatial softmax), over the newest episode of that run's replay log.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import subprocess
import tempfile

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from reswm_client.server import default_binary  # noqa: E402

LABELS = {("rad", "absolute"): "RAD (plain encoder)", ("rad", "full"): "RAD + ResWM (ODL)",
          ("sac", "absolute"): "pixel SAC", ("sac", "full"): "pixel SAC + ResWM (ODL)",
          ("dreamer", "full"): "ResWM (ODL)", ("dreamer", "no-odl"): "no-odl (plain encoder)"}


def maps_of(checkpoint: str, count: int, episode: int = 0) -> dict:
    """Runs ``attention-maps`` on one checkpoint; its maps [n, h, w] and frames [n, H, W, C]."""
    binary = default_binary().with_name("attention-maps")
    with tempfile.TemporaryDirectory() as tmp:
        out = pathlib.Path(tmp) / "maps.json"
        subprocess.run([str(binary), "--checkpoint", checkpoint, "--count", str(count), "--episode", str(episode),
                        "--out", str(out)], check=True, capture_output=True, text=True)
        meta = json.loads(out.read_text())
        frames = np.fromfile(meta["frames_file"], np.uint8).reshape(meta["count"], *meta["frame"])
    meta["maps"] = np.asarray(meta["maps"], np.float32).reshape(meta["count"], *meta["map"])
    meta["frames"] = frames
    return meta


def overlay(frame: np.ndarray, amap: np.ndarray, origin: int = 0, cell: int | None = None) -> np.ndarray:
    """The frame with the map (scaled to [0, 1]) over it as a heat map, each cell drawn
    over the pixels at its receptive field's centre: ``origin + cell·i`` on."""
    h, w = frame.shape[:2]
    cell = cell or h // amap.shape[0]
    m = np.full((h, w), amap.min(), np.float32)
    block = np.kron(amap, np.ones((cell, cell), np.float32))[: h - origin, : w - origin]
    m[origin:origin + block.shape[0], origin:origin + block.shape[1]] = block
    m = (m - m.min()) / max(float(np.ptp(m)), 1e-12)
    rgb = frame[..., :3].astype(np.float32) / 255.0 if frame.shape[-1] >= 3 else np.repeat(frame / 255.0, 3, -1)
    heat = plt.get_cmap("jet")(m)[..., :3]
    return 0.55 * rgb + 0.45 * heat


def draw(runs: list[dict], path: pathlib.Path) -> None:
    count = min(r["count"] for r in runs)
    fig, axes = plt.subplots(len(runs), count, figsize=(1.6 * count, 1.8 * len(runs)), squeeze=False)
    for row, r in zip(axes, runs, strict=True):
        for t, ax in enumerate(row):
            ax.imshow(overlay(r["frames"][t], r["maps"][t], r.get("map_origin", 0), r.get("map_cell")))
            ax.set_xticks([])
            ax.set_yticks([])
        label = LABELS.get((r["agent"], r["variant"]), f"{r['agent']} {r['variant']}")
        row[0].set_ylabel(f"{label}\n{r['gradient_steps']} updates", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m reswm_client.attention", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoints", nargs="+", help="checkpoint folders (ckpt-N) or --checkpoint-dirs")
    p.add_argument("--count", type=int, default=6, help="frames per row")
    p.add_argument("--episode", type=int, default=0, help="which stored episode, from the newest")
    p.add_argument("--out", default="attention.png")
    args = p.parse_args(argv)
    runs = [maps_of(c, args.count, args.episode) for c in args.checkpoints]
    draw(runs, pathlib.Path(args.out))
    print(f"{len(runs)} rows of {min(r['count'] for r in runs)} maps in {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
