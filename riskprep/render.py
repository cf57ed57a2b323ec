"""PNG pictures of a sample's DRF channels and map layers (forward up, ego marked, colour bar)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from riskprep.spec import CacheSpec


def axes_grid(n: int, cols: int, size: float):
    """(pyplot, figure, the first n axes) of a grid with ``cols`` columns, spare axes hidden
    (Agg backend)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(size * cols, size * rows + 0.6), squeeze=False)
    for ax in axes.flat[n:]:
        ax.axis("off")
    return plt, fig, axes.flat[:n]


def draw_ego(ax, spec: CacheSpec, color: str = "cyan") -> None:
    """The ego footprint at the lidar origin (heading +y), as a rectangle outline."""
    e = spec.ego
    x0, y0 = -e.width / 2, e.lidar_offset - e.length / 2
    ax.plot(
        [x0, x0 + e.width, x0 + e.width, x0, x0],
        [y0, y0, y0 + e.length, y0 + e.length, y0],
        color=color,
        lw=1.2,
    )
    ax.plot([0], [0], marker="+", color=color, ms=6)


def render_channels(
    risk: np.ndarray, layers: np.ndarray, spec: CacheSpec, out: str | Path, title: str = ""
) -> Path:
    """Write a labelled grid: every DRF channel of the current frame, then every map layer.

    Args:
        risk: (C, H, W) float in [0, 1], channels ``spec.channels.risk``.
        layers: (M, H, W) binary, layers ``spec.channels.map``.
    """
    g = spec.grid
    extent = (g.x_min, g.x_max, g.y_min, g.y_max)
    names = [f"risk: {c}" for c in spec.channels.risk] + [f"map: {m}" for m in spec.channels.map]
    images = list(risk) + list(layers.astype(np.float32))
    plt, fig, axes = axes_grid(len(images), cols=4, size=3.2)
    mappable = None
    for ax, name, img in zip(axes, names, images, strict=True):
        mappable = ax.imshow(
            img,
            extent=extent,
            origin="upper",
            vmin=0.0,
            vmax=1.0,
            cmap="magma",
            interpolation="nearest",
        )
        draw_ego(ax, spec)
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("x right (m)", fontsize=7)
        ax.set_ylabel("y forward (m)", fontsize=7)
        ax.tick_params(labelsize=6)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0, 0.92, 0.97))
    cax = fig.add_axes((0.93, 0.15, 0.015, 0.7))
    fig.colorbar(mappable, cax=cax, label="normalized value")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out
