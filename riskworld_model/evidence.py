"""The shared evidence encoder (paper sec. III-D) and the footprint queries it reads.

The paper: "Each candidate queries (O_t, S_t) and a persistence reference that repeats (O_0, S_0)
at matched locations. Query patches and footprint masks remain aligned with the current ego frame.
A shared evidence encoder with matched candidate conditioning produces E^F_{k,t} and E^C_{k,t}";
"CSR updates this evaluation using current-state evidence"; "During final calibration, the
representation, evolution module, evidence encoders, and current-world scorer are frozen".

**Our reading (issue 25): the evidence encoder is CSR's encoder of current-state evidence.** It
reads a query patch of [O_0, S_0, footprint mask] around each candidate's footprint at each step,
with the candidate conditioning, and gives E^C_{k,t}; CSR rescores the BCS step embedding with it
and trains it with CSR's losses in the scorer stage; it is frozen afterwards, and PRI applies the
very same module to the forecast (O_t, S_t) for E^F and reuses E^C, so that E^C is exactly what
CSR read. That makes all three sentences true: one shared encoder, trained before calibration (the
paper names no loss of its own for it), frozen in calibration. Before issue 25 the encoder had no
loss at all and kept its seeded initialization (a fixed random projection, which gated PRI's
correction by near-constant contrasts); that reading stays selectable as the ablation
``evidence = "random"`` (`riskworld_model.config.EVIDENCE_MODES`): the encoder keeps its
initialization and CSR does not read it (its evidence input is zero), the earlier behaviour.

A query (`FootprintQueries`): a square patch of points centred on the footprint centre and aligned
with the current ego frame (`riskworld_model.grid.query_patch`), and the footprint mask of the
candidate's oriented ego rectangle (points inside it and inside the world grid are the *valid
footprint cells*); rho, the maximum occupancy over the valid footprint cells, comes with every E.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from riskworld_model.config import RiskWorldConfig
from riskworld_model.grid import query_patch, sample_points
from riskworld_model.layers import pose_features


@dataclass(frozen=True)
class FootprintQueries:
    """The query points of every candidate and step.

    Attributes:
        points: (B, K, T, n * n, 2) metric patch points (raster order, forward row first).
        mask: (B, K, T, n * n) bool, the valid footprint cells.
    """

    points: Tensor
    mask: Tensor

    @classmethod
    def of(cls, config: RiskWorldConfig, candidates: Tensor) -> FootprintQueries:
        """The queries of candidate poses (B, K, T, 3)."""
        centres = config.footprint.centres(candidates)
        points = query_patch(centres, config.query_patch, config.query_spacing)
        mask = config.footprint.contains(points, candidates.float())
        return cls(points, mask & config.world_grid.contains(points))

    def rho(self, values: Tensor) -> Tensor:
        """rho: the maximum occupancy (channel 0 of ``values`` (..., n * n, 1 + S)) over the valid
        footprint cells, (...) float32."""
        return torch.where(self.mask, values[..., 0], 0.0).amax(-1).float()


def sample_state(fields: Tensor, queries: FootprintQueries, config: RiskWorldConfig) -> Tensor:
    """[O, S] of one time at every query: (B, 1 + S, H_w, W_w) -> (B, K, T, n * n, 1 + S)."""
    return sample_points(fields, config.world_grid, queries.points)


def sample_steps(fields: Tensor, queries: FootprintQueries, config: RiskWorldConfig) -> Tensor:
    """[O_t, S_t] of step t at the queries of step t: (B, T, 1 + S, H_w, W_w) ->
    (B, K, T, n * n, 1 + S)."""
    b, t = fields.shape[:2]
    points = queries.points.transpose(1, 2).flatten(0, 1)  # (B T, K, n n, 2)
    out = sample_points(fields.flatten(0, 1), config.world_grid, points)
    return out.unflatten(0, (b, t)).transpose(1, 2)


class EvidenceEncoder(nn.Module):
    """The shared evidence encoder: a query patch of [O, S, footprint mask] plus the candidate's
    pose and step -> E (d). The same conditioning is used for every query of a candidate and step.

    Each patch point is embedded on its own, then the patch is flattened in raster order (so the
    layout relative to the footprint is kept) and projected: two matrix products per query, which
    keeps the per-candidate cost small next to the shared rollout.
    """

    def __init__(self, config: RiskWorldConfig) -> None:
        super().__init__()
        e, n = config.evidence_width, config.query_patch
        self.point = nn.Linear(config.scene_width + 2, e)
        self.patch = nn.Linear(n * n * e, e)
        self.pose = nn.Linear(4, e)
        self.step = nn.Parameter(0.02 * torch.randn(config.future, e))
        self.out = nn.Sequential(nn.GELU(), nn.Linear(e, e))

    def condition(self, candidates: Tensor) -> Tensor:
        """Candidate conditioning (B, K, T, e) from poses (B, K, T, 3)."""
        return self.pose(pose_features(candidates)) + self.step

    def forward(self, values: Tensor, mask: Tensor, condition: Tensor) -> Tensor:
        """Encode queries.

        Args:
            values: (..., n * n, 1 + S) sampled [O, S] at the patch points (raster order).
            mask: (..., n * n) valid footprint cells.
            condition: (..., e) from `condition`.

        Returns:
            (..., e).
        """
        points = F.gelu(self.point(torch.cat([values, mask[..., None].to(values.dtype)], dim=-1)))
        return self.out(self.patch(points.flatten(-2)) + condition)
