"""Risk-visual fusion (paper sec. III-B, eq:visual_risk_residual and eq:risk_visual_fusion).

RiskExpert's features live on the feature grid (the risk extent); visual BEV features on the visual
grid. The risk features are resampled onto the visual grid by the frame transform (each visual cell
centre is located in the risk grid in metres and sampled bilinearly), the visual features are
projected to the same width, and a residual predicted from both updates the risk representation:

    Delta = f_Delta([V, R, |V - R|, V * R, M]),        W0 = R + G * Delta,   G = g M + (1 - M),

with M the risk-grid coverage of each visual cell. With ``visual = "none"`` fusion is the identity
(W0 = R on the feature grid, M = 1).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from riskworld_model.config import RiskWorldConfig
from riskworld_model.grid import resample
from riskworld_model.layers import ConvBlock


def risk_visual_fusion(risk: Tensor, delta: Tensor, coverage: Tensor, gain: float) -> Tensor:
    """eq:risk_visual_fusion: W0 = R + G * Delta with G = g M + (1 - M), broadcast over channels.

    Args:
        risk: R, (B, D, H_v, W_v) risk features on the visual grid.
        delta: Delta, (B, D, H_v, W_v) the fusion residual.
        coverage: M, (1 or B, 1, H_v, W_v) risk-grid coverage in {0, 1}.
        gain: g in (0, 1).
    """
    return risk + (gain * coverage + (1.0 - coverage)) * delta


class RiskVisualFusion(nn.Module):
    """Risk features (B, D, H_f, W_f) and optional visual features -> W0 on the world grid."""

    def __init__(self, config: RiskWorldConfig) -> None:
        super().__init__()
        self.config = config
        d = config.world_width
        if config.visual != "none":
            self.visual_proj = nn.Conv2d(config.visual_channels, d, 1)
            self.residual = nn.Sequential(ConvBlock(4 * d + 1, d), nn.Conv2d(d, d, 3, padding=1))

    def visual_risk_residual(self, visual: Tensor, risk: Tensor, coverage: Tensor) -> Tensor:
        """eq:visual_risk_residual: Delta = f_Delta([V, R, |V - R|, V * R, M]).

        Args:
            visual: V, (B, D, H_v, W_v) projected visual features.
            risk: R, (B, D, H_v, W_v) risk features on the visual grid.
            coverage: M, (1 or B, 1, H_v, W_v).

        Returns:
            (B, D, H_v, W_v).
        """
        m = coverage.expand(visual.shape[0], -1, -1, -1)
        return self.residual(
            torch.cat([visual, risk, (visual - risk).abs(), visual * risk, m], dim=1)
        )

    def forward(self, risk: Tensor, visual: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
        """Fuse.

        Args:
            risk: (B, world_width, H_f, W_f) RiskExpert features on the feature grid.
            visual: (B, C_v, H_v, W_v) BEV features on the visual grid (precomputed, or the camera
                encoder's), or None with ``visual = "none"``.

        Returns:
            W0 (B, world_width, H_w, W_w), R on the world grid (same shape) and the coverage M
            (1, 1, H_w, W_w).
        """
        cfg = self.config
        if cfg.visual == "none":
            if visual is not None:
                raise ValueError("inputs['visual'] given but the config has visual='none'")
            return risk, risk, risk.new_ones(1, 1, *risk.shape[2:])
        if visual is None:
            raise ValueError(f"the config has visual={cfg.visual!r} but no visual features")
        expected = (cfg.visual_channels, *cfg.visual_shape)
        if tuple(visual.shape[1:]) != expected:
            raise ValueError(
                f"inputs['visual'] has shape {tuple(visual.shape)}, "
                f"expected (B, {', '.join(map(str, expected))})"
            )
        r, coverage = resample(risk, cfg.feature_grid, cfg.world_grid)
        v = self.visual_proj(visual.to(r.dtype))
        delta = self.visual_risk_residual(v, r, coverage)
        return risk_visual_fusion(r, delta, coverage, cfg.fusion_gain), r, coverage
