"""PNG figures of an evaluation (paper Fig. 2), drawn with matplotlib (Agg) in the planning frame.

Every panel shows the planning frame of its sample (x right, y forward, forward up; the README's
Frames section) with the ego footprint at the lidar origin:

* ``risk_<token>.png``: the current-frame DRF channels and map layers of one sample
  (`riskprep.render.render_channels`);
* ``plans.png``: per sample, the map (drivable area, light) and the GT occupancy at t = 0 (dark),
  the K candidates (grey), the selected one (blue solid), the CSR anchor (orange dashed) and the
  GT path (green dash-dot);
* ``evolution_<token>.png``: the predicted occupancy O_t, t = 1..T, on the world grid, one panel
  per step, with the GT occupancy at t outlined (red), the planned (selected) path and its
  waypoint at t.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from riskprep.render import axes_grid, draw_ego, render_channels
from riskprep.spec import CacheSpec
from riskworld_model.grid import Grid

SELECTED = dict(color="tab:blue", ls="-", lw=2.0, marker=".", ms=5, label="RiskWorld (selected)")
ANCHOR = dict(color="tab:orange", ls="--", lw=2.0, marker=".", ms=5, label="CSR (anchor)")
GROUND_TRUTH = dict(color="tab:green", ls="-.", lw=2.0, label="GT")
CANDIDATE = dict(color="0.55", ls="-", lw=0.8)


@dataclass(frozen=True)
class FigureSample:
    """What the figures show of one sample (planning frame, metres).

    Attributes:
        token: sample token.
        risk: (C, H, W) current-frame DRF channels in [0, 1] on the risk grid.
        layers: (M, H, W) binary map layers on the risk grid.
        occupancy: (T + 1, H, W) GT occupancy at t = 0..T on the risk grid.
        candidates: (K, T, 2) candidate waypoints x, y.
        selected: index of the selected candidate.
        anchor: index of the CSR anchor.
        gt: (T, 2) GT path; gt_mask: (T,) where the future keyframe exists.
        predicted: (T + 1, H_w, W_w) predicted occupancy O_0..O_T on the world grid.
    """

    token: str
    risk: np.ndarray
    layers: np.ndarray
    occupancy: np.ndarray
    candidates: np.ndarray
    selected: int
    anchor: int
    gt: np.ndarray
    gt_mask: np.ndarray
    predicted: np.ndarray


def _extent(g: Grid | CacheSpec) -> tuple[float, float, float, float]:
    grid = g.grid if isinstance(g, CacheSpec) else g
    return grid.x_min, grid.x_max, grid.y_min, grid.y_max


def _frame(ax, spec: CacheSpec) -> None:
    draw_ego(ax, spec, color="tab:blue")
    x0, x1, y0, y1 = _extent(spec)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("x right (m)", fontsize=7)
    ax.set_ylabel("y forward (m)", fontsize=7)
    ax.tick_params(labelsize=6)


def _save(plt, fig, out: Path) -> Path:
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


def plan_figure(samples: list[FigureSample], spec: CacheSpec, out: str | Path) -> Path:
    """Candidates, the selected one, the CSR anchor and GT over map and occupancy, one panel per
    sample."""
    plt, fig, axes = axes_grid(len(samples), cols=min(3, len(samples)), size=4.2)
    drivable = (
        spec.channels.map.index("drivable_area") if "drivable_area" in spec.channels.map else None
    )
    for ax, s in zip(axes, samples, strict=True):
        occupied = s.occupancy[0] > 0
        background = (
            0.25 * s.layers[drivable].astype(np.float32)
            if drivable is not None
            else np.zeros(occupied.shape)
        )
        background = np.maximum(background, 0.8 * occupied)
        ax.imshow(
            background,
            extent=_extent(spec),
            origin="upper",
            cmap="Greys",
            vmin=0.0,
            vmax=1.0,
            interpolation="nearest",
        )
        for cand in s.candidates:
            ax.plot(cand[:, 0], cand[:, 1], **CANDIDATE)
        gt = s.gt[s.gt_mask.astype(bool)]
        ax.plot(gt[:, 0], gt[:, 1], **GROUND_TRUTH)
        ax.plot(s.candidates[s.anchor, :, 0], s.candidates[s.anchor, :, 1], **ANCHOR)
        ax.plot(s.candidates[s.selected, :, 0], s.candidates[s.selected, :, 1], **SELECTED)
        _frame(ax, spec)
        ax.set_title(f"{s.token}\nselected {s.selected}, CSR {s.anchor}", fontsize=7)
    axes[0].legend(fontsize=6, loc="lower right")
    fig.tight_layout()
    return _save(plt, fig, Path(out))


def evolution_figure(sample: FigureSample, world: Grid, spec: CacheSpec, out: str | Path) -> Path:
    """The predicted occupancy O_1..O_T on the world grid with the GT outlined and the planned path,
    one panel per step."""
    steps = sample.predicted.shape[0] - 1
    plt, fig, axes = axes_grid(steps, cols=min(3, steps), size=3.4)
    path = sample.candidates[sample.selected]
    mappable = None
    for t, ax in enumerate(axes, start=1):
        mappable = ax.imshow(
            sample.predicted[t],
            extent=_extent(world),
            origin="upper",
            cmap="viridis",
            vmin=0.0,
            vmax=1.0,
            interpolation="nearest",
        )
        if sample.occupancy[t].any():
            ax.contour(
                sample.occupancy[t].astype(np.float32),
                levels=[0.5],
                extent=_extent(spec),
                origin="upper",
                colors="tab:red",
                linewidths=1.0,
            )
        ax.plot(path[:, 0], path[:, 1], color="white", lw=1.5)
        ax.plot(path[t - 1, 0], path[t - 1, 1], marker="o", color="tab:red", ms=5)
        _frame(ax, spec)
        ax.set_title(f"O_{t} (t = {t * spec.time.keyframe_interval:.1f} s)", fontsize=9)
    fig.suptitle(
        f"predicted occupancy (GT outlined red), planned path: {sample.token}", fontsize=10
    )
    fig.tight_layout(rect=(0, 0, 0.92, 0.96))
    fig.colorbar(
        mappable, cax=fig.add_axes((0.93, 0.15, 0.015, 0.7)), label="occupancy probability"
    )
    return _save(plt, fig, Path(out))


def write_figures(
    samples: list[FigureSample], world: Grid, spec: CacheSpec, out_dir: str | Path
) -> list[Path]:
    """The risk channels and the occupancy evolution of the first sample, the plans of all of
    them."""
    out_dir = Path(out_dir)
    first = samples[0]
    return [
        render_channels(
            first.risk,
            first.layers,
            spec,
            out_dir / f"risk_{first.token}.png",
            title=f"current-frame risk channels and map layers: {first.token}",
        ),
        plan_figure(samples, spec, out_dir / "plans.png"),
        evolution_figure(first, world, spec, out_dir / f"evolution_{first.token}.png"),
    ]
