"""The base candidate scorer (BCS) and current-state rescoring (CSR) (paper sec. III-A, III-D).

Both read fields at a fixed lattice of points inside each candidate's ego footprint at each step
(`riskworld_model.grid.Footprint.lattice`): BCS samples the current world representation W0, CSR
adds current-state evidence: the shared evidence encoder's E^C of (O_0, S_0) at the candidate's
footprint query (`riskworld_model.evidence`, the very E^C PRI contrasts its forecast with), and
the lattice samples of the predicted O_0 and of the ``occupancy`` channel of the current risk
frame. Each candidate is scored on its own (no attention across candidates), so a score does not
depend on which other candidates are in the set and any K works.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from riskprep.schema import COMMANDS, EGO_FEATURES
from riskworld_model.config import RiskWorldConfig
from riskworld_model.grid import sample_points
from riskworld_model.layers import mlp, pose_features, state_scale


class BaseCandidateScorer(nn.Module):
    """BCS: per-candidate, per-step collision logits c^B and prefix errors from W0 at the
    footprints.

    A step token joins the W0 samples of the footprint lattice (kept in lattice order, so front and
    rear stay apart), the pose, a step embedding, and a per-sample context of the command and the
    ego history; a transformer layer mixes the T steps of each candidate.
    """

    def __init__(self, config: RiskWorldConfig) -> None:
        super().__init__()
        d = config.candidate_width
        points = config.footprint_lattice[0] * config.footprint_lattice[1]
        self.config = config
        self.register_buffer("ego_scale", state_scale(EGO_FEATURES), persistent=False)
        self.footprint = nn.Linear(points * config.world_width, d)
        self.pose = nn.Linear(4, d)
        self.step = nn.Parameter(0.02 * torch.randn(config.future, d))
        self.command = nn.Embedding(len(COMMANDS), d)
        self.ego = mlp(config.history * len(EGO_FEATURES), d, d)
        self.temporal = nn.TransformerEncoderLayer(
            d,
            config.attention_heads,
            2 * d,
            dropout=0.0,
            activation="gelu",
            batch_first=True,
            norm_first=True,
        )
        self.norm = nn.LayerNorm(d)
        self.collision = nn.Linear(d, 1)
        self.errors = nn.Linear(d, len(config.prefix_horizons))

    def forward(
        self, world: Tensor, lattice: Tensor, candidates: Tensor, command: Tensor, ego_hist: Tensor
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Score candidates against the current world.

        Args:
            world: W0, (B, world_width, H_w, W_w) on the world grid.
            lattice: (B, K, T, P, 2) footprint lattice points in metres.
            candidates: (B, K, T, 3) poses (x, y in metres, heading in radians).
            command: (B,) long, ``riskprep.schema.COMMANDS`` index.
            ego_hist: (B, T_h, 6) ego states.

        Returns:
            hidden (B, K, T, candidate_width), c^B logits (B, K, T), prefix errors (B, K, n_prefix)
            in metres (nonnegative).
        """
        b, k, t = candidates.shape[:3]
        feats = sample_points(world, self.config.world_grid, lattice)
        context = self.command(command) + self.ego((ego_hist * self.ego_scale).flatten(1))
        h = (
            self.footprint(feats.flatten(-2))
            + self.pose(pose_features(candidates))
            + self.step
            + context[:, None, None]
        )
        h = self.norm(self.temporal(h.flatten(0, 1))).unflatten(0, (b, k))
        return h, self.collision(h)[..., 0], F.softplus(self.errors(h.mean(2)))


class CurrentStateRescoring(nn.Module):
    """CSR: rescoring with current-state evidence -> c^C logits and predicted prefix errors l.

    The evidence of a step is E^C of the shared evidence encoder, and the lattice samples of O_0
    (world grid) and of the current occupancy channel (risk grid, full resolution), each with its
    maximum over the lattice; it updates the BCS step embedding residually. The BCS embedding is
    read detached: CSR's losses train CSR (and what it reads upstream, see
    `RiskWorldConfig.csr_state_gradient`), never the BCS trunk, so BCS stays the base scorer.
    """

    def __init__(self, config: RiskWorldConfig) -> None:
        super().__init__()
        d = config.candidate_width
        points = config.footprint_lattice[0] * config.footprint_lattice[1]
        fields = 1 if config.occupancy_channel is None else 2
        self.config = config
        self.read = mlp(fields * (points + 1) + config.evidence_width, d, d)
        self.update = mlp(2 * d, 2 * d, d)
        self.norm = nn.LayerNorm(d)
        self.collision = nn.Linear(d, 1)
        self.errors = nn.Linear(d, len(config.prefix_horizons))

    def forward(
        self, hidden: Tensor, lattice: Tensor, occ0: Tensor, risk_now: Tensor, evidence: Tensor
    ) -> tuple[Tensor, Tensor]:
        """Rescore.

        Args:
            hidden: (B, K, T, candidate_width) BCS step embeddings (read detached).
            lattice: (B, K, T, P, 2) footprint lattice points in metres.
            occ0: O_0, (B, H_w, W_w) predicted current occupancy on the world grid.
            risk_now: (B, C, H, W) the current risk frame (its ``occupancy`` channel is used).
            evidence: E^C, (B, K, T, evidence_width) (zeros with ``evidence = "random"``: CSR
                then reads no shared evidence).

        Returns:
            c^C logits (B, K, T) and predicted prefix errors l (B, K, n_prefix) in metres.
        """
        cfg = self.config
        hidden = hidden.detach()
        samples = [sample_points(occ0[:, None], cfg.world_grid, lattice)]
        if cfg.occupancy_channel is not None:
            now = risk_now[:, cfg.occupancy_channel : cfg.occupancy_channel + 1]
            samples.append(sample_points(now, cfg.risk_grid, lattice))
        values = torch.cat(samples, dim=-1).to(hidden.dtype)  # (B, K, T, P, fields)
        read = torch.cat([values.flatten(-2), values.amax(-2), evidence.to(hidden.dtype)], dim=-1)
        h = self.norm(hidden + self.update(torch.cat([hidden, self.read(read)], dim=-1)))
        return self.collision(h)[..., 0], F.softplus(self.errors(h.mean(2)))
