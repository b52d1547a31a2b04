"""Distracting backgrounds for dm-control frames: what the paper's non-stationary scenes
test the ODL with. The usual recipes replace the sky and floor with video frames; no
video set can be fetched here, so the backgrounds are generated, or cut from the natural
images matplotlib ships, and they change at every step and from episode to episode:

- ``shapes``: coloured discs drifting and bouncing over a dark field;
- ``noise``: smooth colour noise that morphs from one random field to the next;
- ``colors``: the whole background in one colour whose hue turns;
- ``images``: a window panning across a natural image (a photograph, two colour-mapped
  elevation maps), a new image and path each episode.

Which pixels are background comes from MuJoCo's segmentation render (the skybox and the
floor), so the agent's body is never painted over.
"""
from __future__ import annotations

import colorsys

import numpy as np

KINDS = ("shapes", "noise", "colors", "images")


def _natural_images() -> list[np.ndarray]:
    """RGB uint8 images shipped with matplotlib's sample data."""
    import matplotlib
    import matplotlib.pyplot as plt
    from matplotlib import cbook

    images = [np.asarray(plt.imread(cbook.get_sample_data("grace_hopper.jpg")))[..., :3]]
    for name, cmap in (("jacksboro_fault_dem.npz", "terrain"), ("topobathy.npz", "gist_earth")):
        data = cbook.get_sample_data(name)  # a loaded .npz
        field = np.asarray(data[data.files[0]], dtype=np.float64)
        field = (field - field.min()) / max(np.ptp(field), 1e-9)
        images.append((matplotlib.colormaps[cmap](field)[..., :3] * 255).astype(np.uint8))
    return [np.ascontiguousarray(img, dtype=np.uint8) for img in images]


class Background:
    """One kind of moving background at ``size`` (height, width); ``frame()`` gives the
    next step's picture, ``reset(rng)`` starts a new episode's."""

    def __init__(self, kind: str, size: tuple[int, int]):
        if kind not in KINDS:
            raise ValueError(f"background must be one of {KINDS}, got {kind!r}")
        self.kind, (self.h, self.w) = kind, size
        self._images = _natural_images() if kind == "images" else None
        self.reset(np.random.default_rng(0))

    def reset(self, rng: np.random.Generator) -> None:
        self.rng, self.t = rng, 0
        h, w = self.h, self.w
        if self.kind == "shapes":
            n = 6
            self.pos = rng.uniform(0, 1, (n, 2)) * (h, w)
            self.vel = rng.normal(0, 0.04, (n, 2)) * (h, w)
            self.radius = rng.uniform(0.08, 0.2, n) * min(h, w)
            self.colours = rng.integers(40, 256, (n, 3))
            self.field = rng.integers(0, 60, 3)
        elif self.kind == "noise":
            self.grids = [rng.uniform(0, 255, (6, 6, 3)) for _ in range(2)]
            self.period = int(rng.integers(10, 30))
        elif self.kind == "colors":
            self.hue, self.speed = rng.uniform(0, 1), rng.uniform(0.01, 0.05) * rng.choice([-1, 1])
        else:
            self.image = self._images[int(rng.integers(len(self._images)))]
            ih, iw = self.image.shape[:2]
            # A window a third of the image's side, panning along a random straight path.
            self.win = max(8, min(ih, iw) // 3)
            self.start = rng.uniform(0, 1, 2) * (ih - self.win, iw - self.win)
            self.step_px = rng.normal(0, 1.5, 2)

    def frame(self) -> np.ndarray:
        h, w = self.h, self.w
        if self.kind == "shapes":
            out = np.empty((h, w, 3), np.uint8)
            out[:] = self.field
            yy, xx = np.mgrid[0:h, 0:w]
            for (y, x), r, c in zip(self.pos, self.radius, self.colours, strict=True):
                out[(yy - y) ** 2 + (xx - x) ** 2 <= r * r] = c
            self.pos += self.vel
            for axis, side in ((0, h), (1, w)):  # bounce off the edges
                out_of = (self.pos[:, axis] < 0) | (self.pos[:, axis] > side)
                self.vel[out_of, axis] *= -1
                self.pos[:, axis] = np.clip(self.pos[:, axis], 0, side)
        elif self.kind == "noise":
            a = (self.t % self.period) / self.period
            if self.t and self.t % self.period == 0:
                self.grids = [self.grids[1], self.rng.uniform(0, 255, (6, 6, 3))]
            grid = (1 - a) * self.grids[0] + a * self.grids[1]
            out = _upsample(grid, h, w).astype(np.uint8)
        elif self.kind == "colors":
            rgb = colorsys.hsv_to_rgb(self.hue % 1.0, 0.8, 0.9)
            out = np.empty((h, w, 3), np.uint8)
            out[:] = (np.array(rgb) * 255).astype(np.uint8)
            self.hue += self.speed
        else:
            ih, iw = self.image.shape[:2]
            y, x = self.start + self.t * self.step_px
            # Reflect the path at the image's edges, so that it never runs out.
            y, x = _reflect(y, ih - self.win), _reflect(x, iw - self.win)
            crop = self.image[int(y):int(y) + self.win, int(x):int(x) + self.win]
            out = _resize_nearest(crop, h, w)
        self.t += 1
        return out


def _reflect(v: float, hi: float) -> float:
    period = 2 * max(hi, 1)
    v = v % period
    return v if v <= hi else period - v


def _upsample(grid: np.ndarray, h: int, w: int) -> np.ndarray:
    """Bilinear upsampling of a small [gh, gw, 3] grid to [h, w, 3]."""
    gh, gw = grid.shape[:2]
    ys, xs = np.linspace(0, gh - 1, h), np.linspace(0, gw - 1, w)
    y0, x0 = np.floor(ys).astype(int), np.floor(xs).astype(int)
    y1, x1 = np.minimum(y0 + 1, gh - 1), np.minimum(x0 + 1, gw - 1)
    fy, fx = (ys - y0)[:, None, None], (xs - x0)[None, :, None]
    top = grid[y0][:, x0] * (1 - fx) + grid[y0][:, x1] * fx
    bottom = grid[y1][:, x0] * (1 - fx) + grid[y1][:, x1] * fx
    return top * (1 - fy) + bottom * fy


def _resize_nearest(img: np.ndarray, h: int, w: int) -> np.ndarray:
    ys = (np.arange(h) * img.shape[0] / h).astype(int)
    xs = (np.arange(w) * img.shape[1] / w).astype(int)
    return np.ascontiguousarray(img[ys][:, xs])


def background_mask(physics, size: tuple[int, int], camera: int) -> np.ndarray:
    """True where the frame shows the sky or the floor, from MuJoCo's segmentation."""
    seg = physics.render(*size, camera_id=camera, segmentation=True)
    geom = seg[..., 0]
    floor = [i for i in range(physics.model.ngeom) if physics.model.id2name(i, "geom") in ("floor", "ground")]
    return (geom == -1) | np.isin(geom, floor)


