"""Flow-guided occupancy evolution (paper sec. III-C: eq:shared_transport, eq:motion_recurrence,
eq:occupancy_correction).

From the current world representation W0 (world grid), `CurrentState` gives

    S_0 = f_scene(W0),   O_0 = sigmoid(f_O(S_0)),

the current-state evidence that CSR reads and PRI repeats as its persistence reference (it trains
with current-world scoring, `riskworld_model.stages`); `OccupancyEvolution` starts from
m_0 = C = S_0 + f_C(W0) and, for t = 1..T:


    F_t = s_F tanh(f_F(m_{t-1}))                                   (metres, (dx, dy))
    O~_t = Pi_eps(W(O_{t-1}, F_t)),  m~_t = W(m_{t-1}, F_t),  S_t = W(S_{t-1}, F_t)
    m_t = U(C + e_t + f_fb(O~_t - O_0), m~_t)                      (ConvGRU)
    O_t = Pi_eps(O~_t + alpha [tanh(B_t) - tanh(D_t)]),  B_t = f_src(m_t), D_t = f_snk(m_t).

**The warp convention** (`backward_warp`, unit-tested): F is a backward displacement in metres in
the planning frame; W(X, F) samples X bilinearly at x - F(x), so content at x - F moves to x. The
metric displacement is converted to grid_sample coordinates with ``align_corners=False`` by
`riskworld_model.grid.Grid.normalize_displacement` (dx -> +columns, dy -> -rows, since row 0 is the
far-forward edge). A zero flow is the identity; F = (res, 0) moves content one column to the right
(+x), F = (0, res) one row up (+y, forward). Outside the grid reads as zero (empty).

The rollout runs once per sample and is shared by all candidates. Occupancy is kept in float32
(1 - eps is not representable in bfloat16).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from riskworld_model.config import RiskWorldConfig
from riskworld_model.grid import Grid, sample_normalized
from riskworld_model.layers import ConvBlock, ResidualBlock


def backward_warp(x: Tensor, flow: Tensor, grid: Grid) -> Tensor:
    """W(X, F) of eq:shared_transport: X sampled bilinearly at x - F(x).

    Args:
        x: (B, C, H, W) fields on ``grid``.
        flow: (B, 2, H, W) backward displacement (dx, dy) in metres.
        grid: the grid of ``x`` and ``flow``.

    Returns:
        (B, C, H, W), zero where x - F(x) falls outside the grid.
    """
    uv = grid.normalized_centres(x.device) - grid.normalize_displacement(
        flow.permute(0, 2, 3, 1).float()
    )
    return sample_normalized(x, uv)


def clip_occupancy(occ: Tensor, eps: float) -> Tensor:
    """Pi_eps: occupancy clipped to [eps, 1 - eps]."""
    return occ.clamp(eps, 1.0 - eps)


class ConvGRU(nn.Module):
    """U of eq:motion_recurrence: a convolutional GRU cell, (x, h) each (B, C, H, W) -> h'."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.gates = nn.Conv2d(2 * channels, 2 * channels, 3, padding=1)
        self.candidate = nn.Conv2d(2 * channels, channels, 3, padding=1)

    def forward(self, x: Tensor, h: Tensor) -> Tensor:
        z, r = torch.sigmoid(self.gates(torch.cat([x, h], dim=1))).chunk(2, dim=1)
        n = torch.tanh(self.candidate(torch.cat([x, r * h], dim=1)))
        return (1 - z) * h + z * n


class CurrentState(nn.Module):
    """The current state from W0: S_0 = f_scene(W0) and the O_0 logits f_O(S_0)."""

    def __init__(self, config: RiskWorldConfig) -> None:
        super().__init__()
        d, s = config.world_width, config.scene_width
        self.scene = nn.Sequential(ConvBlock(d, s), ResidualBlock(s))
        self.occupancy = nn.Conv2d(s, 1, 3, padding=1)

    def forward(self, world: Tensor) -> tuple[Tensor, Tensor]:
        """W0 (B, world_width, H_w, W_w) -> S_0 (B, S, H_w, W_w) and the O_0 logits (B, H_w, W_w)
        float32."""
        scene = self.scene(world)
        return scene, self.occupancy(scene)[:, 0].float()


class OccupancyEvolution(nn.Module):
    """The shared rollout: W0 and the current state (S_0, O_0) -> {(O_t, S_t)}_{t=0..T}, F_t, B_t,
    D_t."""

    def __init__(self, config: RiskWorldConfig) -> None:
        super().__init__()
        d, s = config.world_width, config.scene_width
        self.config = config
        self.context = nn.Conv2d(d, s, 1)
        self.flow = nn.Sequential(ConvBlock(s, s), nn.Conv2d(s, 2, 3, padding=1))
        self.time = nn.Parameter(0.02 * torch.randn(config.future, s))
        self.feedback = nn.Conv2d(1, s, 3, padding=1)
        self.update = ConvGRU(s)
        self.source = nn.Conv2d(s, 1, 3, padding=1)
        self.sink = nn.Conv2d(s, 1, 3, padding=1)

    def displacement(self, motion: Tensor) -> Tensor:
        """F_t = s_F tanh(f_F(m_{t-1})): (B, 2, H_w, W_w) backward displacement (dx, dy) in
        metres."""
        return self.config.flow_scale * torch.tanh(self.flow(motion).float())

    def shared_transport(
        self, occ: Tensor, motion: Tensor, scene: Tensor, flow: Tensor
    ) -> tuple[Tensor, Tensor, Tensor]:
        """eq:shared_transport: one backward warp by F_t of O_{t-1}, m_{t-1} and S_{t-1} together.

        Args:
            occ: O_{t-1}, (B, H_w, W_w) float32.
            motion: m_{t-1}, (B, S, H_w, W_w).
            scene: S_{t-1}, (B, S, H_w, W_w).
            flow: F_t, (B, 2, H_w, W_w) metres.

        Returns:
            O~_t = Pi_eps(W(O_{t-1}, F_t)), m~_t = W(m_{t-1}, F_t), S_t = W(S_{t-1}, F_t).
        """
        s = motion.shape[1]
        warped = backward_warp(
            torch.cat([occ[:, None], motion.float(), scene.float()], dim=1),
            flow,
            self.config.world_grid,
        )
        return (
            clip_occupancy(warped[:, 0], self.config.occupancy_eps),
            warped[:, 1 : 1 + s],
            warped[:, 1 + s :],
        )

    def motion_recurrence(
        self, context: Tensor, occ_moved: Tensor, occ0: Tensor, motion_moved: Tensor, step: int
    ) -> Tensor:
        """eq:motion_recurrence: m_t = U(C + e_t + f_fb(O~_t - O_0), m~_t).

        Args:
            context: C, (B, S, H_w, W_w).
            occ_moved: O~_t, (B, H_w, W_w).
            occ0: O_0, (B, H_w, W_w).
            motion_moved: m~_t, (B, S, H_w, W_w).
            step: t in 1..T.
        """
        e_t = self.time[step - 1][None, :, None, None]
        return self.update(context + e_t + self.feedback((occ_moved - occ0)[:, None]), motion_moved)

    def occupancy_correction(
        self, occ_moved: Tensor, motion: Tensor
    ) -> tuple[Tensor, Tensor, Tensor]:
        """eq:occupancy_correction: O_t = Pi_eps(O~_t + alpha [tanh(B_t) - tanh(D_t)]).

        Returns:
            O_t (B, H_w, W_w) float32 and the source / sink logits B_t, D_t (B, H_w, W_w).
        """
        source, sink = self.source(motion)[:, 0].float(), self.sink(motion)[:, 0].float()
        delta = self.config.correction_scale * (torch.tanh(source) - torch.tanh(sink))
        return clip_occupancy(occ_moved + delta, self.config.occupancy_eps), source, sink

    def forward(
        self, world: Tensor, scene: Tensor, occ0_logits: Tensor, zero_flow: bool = False
    ) -> dict[str, Tensor]:
        """Roll out T steps.

        Args:
            world: W0, (B, world_width, H_w, W_w).
            scene: S_0, (B, S, H_w, W_w) from `CurrentState`.
            occ0_logits: the O_0 logits, (B, H_w, W_w) from `CurrentState`.
            zero_flow: force F_t = 0 (the No-Transport ablation).

        Returns:
            ``occ`` (B, T+1, H_w, W_w) O_0..O_T in [0, 1] (O_0 unclipped), ``scene``
            (B, T+1, S, H_w, W_w) S_0..S_T, ``flow`` (B, T, 2, H_w, W_w) F_1..F_T in metres,
            ``source_logits`` and ``sink_logits`` (B, T, H_w, W_w) B_1..B_T, D_1..D_T.
        """
        context = scene + self.context(world)  # C = m_0
        occ0 = torch.sigmoid(occ0_logits)
        occ, motion = occ0, context
        out: dict[str, list[Tensor]] = {
            "occ": [occ0],
            "scene": [scene],
            "flow": [],
            "source_logits": [],
            "sink_logits": [],
        }
        for step in range(1, self.config.future + 1):
            flow = (
                torch.zeros_like(occ)[:, None].expand(-1, 2, -1, -1)
                if zero_flow
                else self.displacement(motion)
            )
            occ_moved, motion_moved, scene = self.shared_transport(occ, motion, scene, flow)
            motion = self.motion_recurrence(context, occ_moved, occ0, motion_moved, step)
            occ, source, sink = self.occupancy_correction(occ_moved, motion)
            for key, value in zip(out, (occ, scene, flow, source, sink), strict=True):
                out[key].append(value)
        return {key: torch.stack(values, dim=1) for key, values in out.items()}
