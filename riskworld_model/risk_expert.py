"""RiskExpert (paper sec. III-B, "Spatiotemporal encoding and fusion"): risk history, map, actor and
ego histories -> risk features R on the feature grid, plus the future-risk reconstruction head used
to pretrain it.

Pipeline (token grid = risk grid at ``token_stride``):

1. a shared convolutional encoder maps each risk frame to a token grid;
2. temporal self-attention aggregates the T_h frames at each token location (the current frame's
   token is kept);
3. a residual MLP incorporates map tokens (a second encoder of the same kind over ``map_layers``);
4. separate GRUs encode actor and ego histories; they enter by cross-attention with the risk
   tokens as queries (actors without any annotated frame are masked);
5. a spatial residual mixer combines neighbouring tokens;
6. the tokens are upsampled to the feature grid, joined with the current frame's encoder features
   at that stride, and projected to ``world_width`` channels.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from riskprep.schema import ACTOR_FEATURES, EGO_FEATURES
from riskworld_model.config import RiskWorldConfig
from riskworld_model.grid import Grid
from riskworld_model.layers import ConvBlock, ResidualBlock, mlp, state_scale

POSITION_FREQUENCIES = 8
"""Fourier frequencies per axis of the token position embedding."""


class ConvEncoder(nn.Module):
    """A stride-1 stem and stride-2 stages: (N, c_in, H, W) -> feature pyramid.

    Level i of the pyramid is (N, widths[i], H / 2**i, W / 2**i).
    """

    def __init__(self, c_in: int, widths: tuple[int, ...]) -> None:
        super().__init__()
        self.stem = ConvBlock(c_in, widths[0])
        self.stages = nn.ModuleList(
            nn.Sequential(ConvBlock(a, b, stride=2), ResidualBlock(b))
            for a, b in zip(widths, widths[1:], strict=False)
        )

    def forward(self, x: Tensor) -> list[Tensor]:
        levels = [self.stem(x)]
        for stage in self.stages:
            levels.append(stage(levels[-1]))
        return levels


def fourier_positions(grid: Grid, frequencies: int) -> Tensor:
    """Sin/cos features of the normalized cell centres: (H * W, 4 * frequencies) float32, rows
    first.

    Computed in float64 with numpy: a constant buffer whose value does not depend on torch's CPU
    kernels (we saw torch's float32 sin of this buffer differ by 1e-4 between two builds in one
    process).
    """
    uv = grid.normalized_centres().double().numpy().reshape(-1, 1, 2)
    angles = np.pi * np.arange(1, frequencies + 1, dtype=np.float64)[:, None] * uv
    features = np.concatenate([np.sin(angles), np.cos(angles)], axis=1).reshape(uv.shape[0], -1)
    return torch.from_numpy(features).float()


class TemporalAttention(nn.Module):
    """Self-attention over the T_h frames at each location: (B * N, T_h, D) -> (B * N, D), the
    current frame."""

    def __init__(self, width: int, heads: int, layers: int, frames: int) -> None:
        super().__init__()
        self.frame = nn.Parameter(0.02 * torch.randn(frames, width))
        self.layers = nn.ModuleList(
            nn.TransformerEncoderLayer(
                width,
                heads,
                4 * width,
                dropout=0.0,
                activation="gelu",
                batch_first=True,
                norm_first=True,
            )
            for _ in range(layers)
        )
        self.norm = nn.LayerNorm(width)

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.frame
        for layer in self.layers:
            x = layer(x)
        return self.norm(x[:, -1])


class MapFusion(nn.Module):
    """Residual MLP incorporating map tokens: x + MLP(LN([x, map])); (B, N, D) x2 -> (B, N, D)."""

    def __init__(self, width: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(2 * width)
        self.mlp = mlp(2 * width, 2 * width, width)

    def forward(self, x: Tensor, map_tokens: Tensor) -> Tensor:
        return x + self.mlp(self.norm(torch.cat([x, map_tokens], dim=-1)))


class AgentContext(nn.Module):
    """Separate GRUs over actor and ego histories, entering the risk tokens by cross-attention.

    The risk tokens are the queries; the keys and values are one token per actor plus one ego token.
    Actors with no annotated history frame are masked; the ego token is always present.
    """

    def __init__(self, width: int, heads: int) -> None:
        super().__init__()
        self.register_buffer("actor_scale", state_scale(ACTOR_FEATURES), persistent=False)
        self.register_buffer("ego_scale", state_scale(EGO_FEATURES), persistent=False)
        self.actor_gru = nn.GRU(len(ACTOR_FEATURES) + 1, width, batch_first=True)
        self.ego_gru = nn.GRU(len(EGO_FEATURES), width, batch_first=True)
        self.kind = nn.Parameter(0.02 * torch.randn(2, width))
        self.norm_q = nn.LayerNorm(width)
        self.norm_kv = nn.LayerNorm(width)
        self.attention = nn.MultiheadAttention(width, heads, batch_first=True)

    def forward(
        self, tokens: Tensor, actors: Tensor, actors_mask: Tensor, ego_hist: Tensor
    ) -> Tensor:
        """Risk tokens (B, N, D); actors (B, A, T_h, F) and mask (B, A, T_h); ego (B, T_h, 6) ->
        (B, N, D)."""
        b, a, th, _ = actors.shape
        mask = actors_mask.to(actors.dtype)[..., None]
        actor_in = torch.cat([actors * self.actor_scale * mask, mask], dim=-1).reshape(
            b * a, th, -1
        )
        actor_tok = self.actor_gru(actor_in)[1][0].reshape(b, a, -1) + self.kind[0]
        ego_tok = self.ego_gru(ego_hist * self.ego_scale)[1][0][:, None] + self.kind[1]
        kv = self.norm_kv(torch.cat([actor_tok, ego_tok], dim=1))
        absent = torch.cat(
            [~actors_mask.bool().any(-1), actors_mask.new_zeros(b, 1, dtype=torch.bool)], dim=1
        )
        context = self.attention(
            self.norm_q(tokens), kv, kv, key_padding_mask=absent, need_weights=False
        )[0]
        return tokens + context


class RiskExpert(nn.Module):
    """Risk history and scene context -> risk features R (B, world_width, H_f, W_f) on the feature
    grid."""

    def __init__(self, config: RiskWorldConfig) -> None:
        super().__init__()
        d = config.token_width
        self.config = config
        self.feature_level = int(math.log2(config.feature_stride))
        self.risk_encoder = ConvEncoder(config.risk_channels, config.encoder_widths)
        self.map_encoder = ConvEncoder(config.map_channels, config.encoder_widths)
        self.temporal = TemporalAttention(
            d, config.attention_heads, config.temporal_layers, config.history
        )
        self.register_buffer(
            "positions",
            fourier_positions(config.token_grid, POSITION_FREQUENCIES),
            persistent=False,
        )
        self.position = nn.Linear(4 * POSITION_FREQUENCIES, d)
        self.map_fusion = MapFusion(d)
        self.agents = AgentContext(d, config.attention_heads)
        self.mixer = nn.Sequential(*(ResidualBlock(d) for _ in range(config.mixer_blocks)))
        self.token_proj = nn.Conv2d(d, config.world_width, 1)
        self.skip_proj = nn.Conv2d(config.encoder_widths[self.feature_level], config.world_width, 1)
        self.feature_block = ResidualBlock(config.world_width)
        s = config.feature_stride
        self.reconstruction = nn.Sequential(
            ConvBlock(config.world_width, config.world_width),
            nn.Conv2d(
                config.world_width,
                config.future * config.future_risk_channels * s * s,
                3,
                padding=1,
            ),
            nn.PixelShuffle(s),
        )

    def forward(
        self,
        risk_hist: Tensor,
        map_layers: Tensor,
        actors: Tensor,
        actors_mask: Tensor,
        ego_hist: Tensor,
    ) -> tuple[Tensor, Tensor]:
        """Encode one batch.

        Args:
            risk_hist: (B, T_h, C, H, W) DRF channels in [0, 1], oldest frame first.
            map_layers: (B, M, H, W) binary map layers.
            actors: (B, A, T_h, F) actor states (``riskprep.schema.ACTOR_FEATURES``).
            actors_mask: (B, A, T_h) 1 where the actor is annotated.
            ego_hist: (B, T_h, 6) ego states (``riskprep.schema.EGO_FEATURES``).

        Returns:
            R: (B, world_width, H_f, W_f) risk features on the feature grid.
            risk_fut_logits: (B, T, C_f, H, W) logits of the future risk fields ``risk_fut``
                (RiskExpert pretraining: sigmoid gives the [0, 1] field).
        """
        cfg = self.config
        b, th = risk_hist.shape[:2]
        levels = self.risk_encoder(risk_hist.flatten(0, 1))
        tok = levels[-1]
        d, ht, wt = tok.shape[1:]
        seq = tok.reshape(b, th, d, ht * wt).permute(0, 3, 1, 2).reshape(b * ht * wt, th, d)
        x = self.temporal(seq).reshape(b, ht * wt, d) + self.position(self.positions)
        map_tok = self.map_encoder(map_layers)[-1].flatten(2).transpose(1, 2)
        x = self.map_fusion(x, map_tok)
        x = self.agents(x, actors, actors_mask, ego_hist)
        x = self.mixer(x.transpose(1, 2).reshape(b, d, ht, wt))
        up = F.interpolate(
            x,
            scale_factor=cfg.token_stride // cfg.feature_stride,
            mode="bilinear",
            align_corners=False,
        )
        skip = levels[self.feature_level].unflatten(0, (b, th))[:, -1]
        features = self.feature_block(self.token_proj(up) + self.skip_proj(skip))
        logits = self.reconstruction(features).reshape(
            b, cfg.future, cfg.future_risk_channels, cfg.grid_height, cfg.grid_width
        )
        return features, logits
