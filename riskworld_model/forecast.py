"""The forecast table of an evaluation: the evolution module's occupancy O_t at 1 / 2 / 3 s against
the cache's ``occ[t]``, next to the two reference forecasts computed from the same cache
(`riskprep.forecast`: persistence, ``occ[0]`` repeated, and constant-velocity extrapolation of the
current actors). A world model that does not beat persistence is reported as such.

Everything is compared on the model's world grid: the GT and both references are rasterized on the
risk grid and pooled onto it as occupied shares (`riskworld_model.losses.to_world` with ``mean``,
the soft occupancy O_t is trained on), a world cell counting as occupied where the share is at least
0.5 (`riskprep.forecast.forecast_scores`). Samples count at a horizon when its keyframe exists.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from riskprep.forecast import constant_velocity_occupancy, forecast_scores
from riskprep.raster.grid import RasterGrid
from riskworld_model.config import RiskWorldConfig
from riskworld_model.data import RiskCacheDataset, collate
from riskworld_model.losses import to_world

HORIZONS = {"1s": 0, "2s": 1, "3s": 2}
"""Labels of the prefix steps (`RiskWorldConfig.prefix_steps`) in the forecast arrays."""


@dataclass(frozen=True)
class ForecastReferences:
    """The GT and the reference forecasts of a split on the world grid, at the prefix steps.

    Attributes:
        now: (N, H_w, W_w) float32 occupied share of each world cell at t = 0 (``occ[0]``).
        gt: (N, n, H_w, W_w) float32 occupied share of each world cell.
        persistence: (N, n, H_w, W_w) float32 ``occ[0]`` pooled the same way.
        constant_velocity: (N, n, H_w, W_w) float32 the constant-velocity forecast pooled.
        valid: (N, n) bool, the future keyframe exists.
    """

    now: np.ndarray
    gt: np.ndarray
    persistence: np.ndarray
    constant_velocity: np.ndarray
    valid: np.ndarray


def forecast_references(
    dataset: RiskCacheDataset, config: RiskWorldConfig, batch: int = 32
) -> ForecastReferences:
    """`ForecastReferences` of every sample of ``dataset`` (reading ``occ``, ``actors``,
    ``actors_mask``, ``ego_fut_mask``), in dataset order."""
    steps = list(config.prefix_steps)
    times = np.asarray(steps, dtype=np.float64) * config.keyframe_interval
    grid = RasterGrid(
        config.x_min, config.y_max, config.risk_grid.res_x, config.grid_height, config.grid_width
    )
    parts: dict[str, list[np.ndarray]] = {f: [] for f in ForecastReferences.__dataclass_fields__}
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch, collate_fn=collate)
    for b in loader:
        occ = b["occ"].float()
        cv = np.stack(
            [
                constant_velocity_occupancy(o, a, m, times, grid)
                for o, a, m in zip(
                    b["occ"][:, 0].numpy(),
                    b["actors"].numpy(),
                    b["actors_mask"].numpy(),
                    strict=True,
                )
            ]
        )
        parts["gt"].append(to_world(occ[:, steps], config, "mean").numpy())
        now = to_world(occ[:, 0], config, "mean")
        parts["now"].append(now.numpy())
        parts["persistence"].append(now[:, None].expand(-1, len(steps), -1, -1).numpy())
        cv_world = to_world(torch.from_numpy(cv).float(), config, "mean")
        parts["constant_velocity"].append(cv_world.numpy())
        parts["valid"].append(b["ego_fut_mask"][:, [s - 1 for s in steps]].bool().numpy())
    return ForecastReferences(**{k: np.concatenate(v) for k, v in parts.items()})


def forecast_table(
    references: ForecastReferences, forecasts: dict[str, np.ndarray], occ0: np.ndarray
) -> dict[str, Any]:
    """IoU at 0.5 and AUPRC per horizon of each model forecast (name -> (N, n, H_w, W_w), e.g.
    the main pass's ``model`` and No-Transport's) and of the two references; ``current``: the
    model's current occupancy ``occ0`` O_0 (N, H_w, W_w), the persistence reference PRI reads,
    against ``occ[0]``: IoU at 0.5, AUPRC and its BCE against the occupied shares (the scorer
    stage's O_0 loss, without the logits' clipping)."""
    every = {
        **forecasts,
        "persistence": references.persistence,
        "constant_velocity": references.constant_velocity,
    }
    out = forecast_scores(every, references.gt, references.valid, HORIZONS)
    now = forecast_scores(
        {"model": occ0[:, None]}, references.now[:, None], np.ones((len(occ0), 1), bool), {"0s": 0}
    )
    p = np.clip(occ0.astype(np.float64), 1e-6, 1 - 1e-6)
    bce = -(references.now * np.log(p) + (1 - references.now) * np.log1p(-p))
    out["current"] = {**now["model"]["0s"], "bce": float(bce.mean())}
    return out
