"""The RiskWorld network configuration: one frozen dataclass plus named sizes in a plain dict.

`RiskWorldConfig` holds three kinds of settings:

* **data geometry**, which must match the cache the model reads (grid extent and size, T_h, T, K,
  channel counts, the ego footprint); `RiskWorldConfig.from_spec` takes them from a
  `riskprep.spec.CacheSpec`;
* **widths** of the modules, chosen by a named size in `SIZES` (``tiny`` for CPU tests, ``paper``
  at the paper's input scale);
* **method constants** of the paper's equations (eta, tau_j, delta_mean, delta_prefix, w_max,
  w_avg, beta, alpha, s_F, eps, g), with the defaults documented below. The paper does not publish
  their values; the defaults are starting points, to be tuned (if at all) on held-out data, never
  on val. Only the two error slacks were set by measurement (on a development town of another
  seed, issue 25: `error_mean_slack`); ``make repro`` uses the defaults (`riskworld_model.repro`).

Grids (all in the planning frame, x right, y forward, metres; the Frames section of docs/cache.md):

* the **risk grid** ``H x W`` of ``risk_hist``, ``map_layers`` and the targets;
* the **token grid** of RiskExpert, the risk extent at stride
  ``token_stride = 2**(len(encoder_widths)-1)``;
* the **feature grid**, the risk extent at stride ``feature_stride``, where RiskExpert emits its
  features;
* the **world grid** of W0, the forecast and the occupancy / flow / source / sink outputs: the
  feature grid with ``visual = "none"``, the visual grid (``visual_extent``, ``visual_shape``) with
  ``visual = "precomputed"`` or ``"camera"`` (by default the risk extent at the feature stride).
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass
from typing import Any, Literal

from riskprep.choices import check_choices
from riskprep.errors import InputError
from riskprep.spec import CacheSpec
from riskworld_model.grid import Footprint, Grid

Visual = Literal["none", "precomputed", "camera"]
VISUAL_MODES: tuple[str, ...] = typing.get_args(Visual)
"""Visual frontends: ``none`` (risk only, fusion is the identity), ``precomputed`` BEV features
(`riskworld_model.visual`), or ``camera``: the built-in camera-to-BEV encoder on the six images
(`riskworld_model.camera`)."""
EvidenceMode = Literal["shared", "random"]
EVIDENCE_MODES: tuple[str, ...] = typing.get_args(EvidenceMode)
"""The evidence encoder (`riskworld_model.evidence`): ``shared``, CSR reads E^C and trains the
encoder in the scorer stage, PRI reuses it frozen (the default); ``random``, the encoder keeps its
seeded initialization and CSR does not read it (the ablation: the reading before issue 25)."""


@dataclass(frozen=True)
class RiskWorldConfig:
    """Every setting of the RiskWorld network.

    The module widths and the data geometry have no defaults: `from_spec` takes the widths from a
    named size (`SIZES`) and the geometry from the cache spec, so neither can drift from its source.

    Attributes:
        encoder_widths: widths of RiskExpert's convolutional encoder: a stride-1 stem, then one
            stride-2 stage per further entry; the last entry is the token width.
        attention_heads: heads of every attention layer (divides the token and candidate widths).
        temporal_layers: temporal self-attention layers per token location.
        mixer_blocks: blocks of the spatial residual mixer.
        feature_stride: stride of the feature grid relative to the risk grid (a power of two,
            at most the token stride).
        world_width: channels of R, V and W0.
        scene_width: channels of the scene features S_t and the motion state m_t.
        candidate_width: width of the per-candidate, per-step scorer embeddings.
        evidence_width: d, width of the PRI evidence E^F, E^C.
        bridge_width: hidden width of the incoming-risk bridge's temporal encoder.
        footprint_lattice: (n_long, n_lat) points of the regular lattice inside the ego footprint
            at which the scorers sample fields (cell centres of an n_long x n_lat subdivision).
        query_patch: n, side of PRI's square query patch in points (odd).
        query_spacing: spacing of the query patch points, metres; the patch must cover the
            footprint's half diagonal (2.24 m at the default footprint).
        grid_height: H, rows of the risk grid.
        grid_width: W, columns of the risk grid.
        x_min: left edge of the risk grid, metres.
        x_max: right edge, metres.
        y_min: rear edge, metres.
        y_max: forward edge, metres.
        history: T_h, history frames of ``risk_hist``, ``actors`` and ``ego_hist`` (oldest first).
        future: T, future steps of the candidates and the forecast.
        keyframe_interval: seconds per step; converts the 1/2/3 s prefixes to step counts.
        candidates: K of the cache (the model accepts any K >= 1 at inference).
        risk_channels: C, channels of ``risk_hist``.
        future_risk_channels: C_f, channels of the ``risk_fut`` reconstruction target.
        map_channels: M, layers of ``map_layers``.
        occupancy_channel: index of the ``occupancy`` channel in ``risk_hist`` (current-state
            evidence of CSR), or None when the cache has none.
        ego_length: ego footprint length along the heading, metres (the spec's ``ego.length``).
        ego_width: ego footprint width, metres.
        ego_lidar_offset: footprint centre ahead of the lidar origin along the heading, metres.
        visual: visual frontend, one of `VISUAL_MODES`. Default ``none``.
        visual_channels: C_v of the BEV features (precomputed, or the camera encoder's output; 0
            with ``none``).
        visual_extent: (x_min, x_max, y_min, y_max) of the visual grid in the planning frame,
            metres (None with ``none``).
        visual_shape: (H_v, W_v) of the visual grid (None with ``none``).
        camera_backbone: the camera encoder's image backbone (`riskworld_model.camera.BACKBONES`):
            ``resnet18`` for ``tiny``, ``resnet50`` (the paper's) for ``paper``.
        camera_size: (width, height) of the camera images the encoder reads. Default (352, 128)
            (``tiny``); ``paper`` 704 x 256.
        camera_depth_bins: D, depth bins of the lift-splat view transform over 1-60 m. Default
            32 (``tiny``); ``paper`` 48.
        fusion_gain: g in (0, 1), the residual gain inside risk coverage (eq:risk_visual_fusion).
            Default 0.5.
        flow_scale: s_F, the bound of the per-step displacement in metres (eq:shared_transport);
            default 8.0 (16 m/s at 0.5 s steps).
        correction_scale: alpha, the bound of the signed occupancy correction
            (eq:occupancy_correction). Default 0.5.
        occupancy_eps: eps of the clipping Pi_eps to [eps, 1 - eps]. Default 1e-3.
        evidence: the evidence encoder's mode, one of `EVIDENCE_MODES`. Default ``shared``.
        csr_state_gradient: whether CSR's losses reach the current state (O_0, S_0) they read
            (directly and through the evidence encoder); False stops their gradient there, so
            that O_0 is fitted to ``occ[0]`` alone and the persistence reference is not bent
            toward collision labels. Default False (chosen by measurement on a development town:
            `riskworld_model.stages`). CSR's losses never reach the BCS trunk (its step
            embedding is read detached), so BCS stays the base scorer.
        bridge_scale: beta >= 0, scale of the collision-logit correction
            (eq:incoming_risk_calibration). Default 2.0.
        prefix_horizons: the risk and error prefixes in seconds. Default (1, 2, 3).
        risk_margin: eta, the margin of the trigger rule and of strict improvement
            (eq:replacement_constraints). Default 0.02.
        risk_thresholds: tau_j of the trigger rule, one per risk component (the prefixes, then
            the tail). Default (0.1, 0.15, 0.2, 0.25).
        error_mean_slack: delta_mean, metres of allowed increase of the mean predicted error.
            Default 0.3 (was 0.15: on the development town of issue 25, 3 seeds, 0.3 / 0.6 gave
            Full - CSR CR avg -0.072 pp against -0.053 at 0.15 / 0.3, every seed at least as good
            and L2 0.003 m lower; 0.5 / 1.0 hurt one seed; never measured on a val split).
        error_prefix_slack: delta_prefix, metres of allowed increase of each prefix error.
            Default 0.6 (see ``error_mean_slack``).
        objective_max_weight: w_max of eq:selection_objective. Default 1.0.
        objective_mean_weight: w_avg of eq:selection_objective. Default 1.0.
        risk_prefix_weights: weights of the weighted prefix risk r-bar. Default equal.
        error_prefix_weights: weights of the normalized weighted mean error l-bar. Default equal.
    """

    encoder_widths: tuple[int, ...]
    attention_heads: int
    temporal_layers: int
    mixer_blocks: int
    feature_stride: int
    world_width: int
    scene_width: int
    candidate_width: int
    evidence_width: int
    bridge_width: int
    footprint_lattice: tuple[int, int]
    query_patch: int
    query_spacing: float

    grid_height: int
    grid_width: int
    x_min: float
    x_max: float
    y_min: float
    y_max: float
    history: int
    future: int
    keyframe_interval: float
    candidates: int
    risk_channels: int
    future_risk_channels: int
    map_channels: int
    occupancy_channel: int | None
    ego_length: float
    ego_width: float
    ego_lidar_offset: float

    visual: Visual = "none"
    visual_channels: int = 0
    visual_extent: tuple[float, float, float, float] | None = None
    visual_shape: tuple[int, int] | None = None
    camera_backbone: str = "resnet18"
    camera_size: tuple[int, int] = (352, 128)
    camera_depth_bins: int = 32

    evidence: EvidenceMode = "shared"
    csr_state_gradient: bool = False

    fusion_gain: float = 0.5
    flow_scale: float = 8.0
    correction_scale: float = 0.5
    occupancy_eps: float = 1e-3
    bridge_scale: float = 2.0
    prefix_horizons: tuple[float, ...] = (1.0, 2.0, 3.0)
    risk_margin: float = 0.02
    risk_thresholds: tuple[float, ...] = (0.1, 0.15, 0.2, 0.25)
    error_mean_slack: float = 0.3
    error_prefix_slack: float = 0.6
    objective_max_weight: float = 1.0
    objective_mean_weight: float = 1.0
    risk_prefix_weights: tuple[float, ...] = (1.0, 1.0, 1.0)
    error_prefix_weights: tuple[float, ...] = (1.0, 1.0, 1.0)

    def __post_init__(self) -> None:
        """Check the closed sets (`check_choices`) and the cross-field constraints; raise
        `InputError` naming the field."""
        check_choices(self)
        stride = self.token_stride
        if self.grid_height % stride or self.grid_width % stride:
            raise InputError(
                f"grid {self.grid_height}x{self.grid_width} is not divisible by the token stride "
                f"{stride}"
            )
        if (
            self.feature_stride < 1
            or self.feature_stride & (self.feature_stride - 1)
            or self.feature_stride > stride
        ):
            raise InputError(
                f"feature_stride must be a power of two <= token stride {stride}, "
                f"got {self.feature_stride}"
            )
        for name, width in (
            ("encoder_widths[-1]", self.token_width),
            ("candidate_width", self.candidate_width),
        ):
            if width % self.attention_heads:
                raise InputError(
                    f"{name} ({width}) must be divisible by attention_heads "
                    f"({self.attention_heads})"
                )
        if self.visual != "none" and (
            self.visual_extent is None or self.visual_shape is None or self.visual_channels < 1
        ):
            raise InputError(
                f"visual={self.visual!r} needs visual_channels, visual_extent and visual_shape"
            )
        if not 0.0 < self.fusion_gain < 1.0:
            raise InputError(f"fusion_gain g must lie in (0, 1), got {self.fusion_gain}")
        if not 0.0 < self.occupancy_eps < 0.5:
            raise InputError(f"occupancy_eps must lie in (0, 0.5), got {self.occupancy_eps}")
        if self.bridge_scale < 0 or self.flow_scale <= 0 or self.correction_scale <= 0:
            raise InputError("bridge_scale must be >= 0, flow_scale and correction_scale > 0")
        if max(self.prefix_steps) > self.future or min(self.prefix_steps) < 1:
            raise InputError(
                f"prefix_horizons {self.prefix_horizons} do not fit {self.future} steps of "
                f"{self.keyframe_interval} s"
            )
        n = len(self.prefix_horizons)
        if (
            len(self.risk_thresholds) != n + 1
            or len(self.risk_prefix_weights) != n
            or len(self.error_prefix_weights) != n
        ):
            raise InputError(
                "risk_thresholds needs one value per prefix plus the tail; "
                "the prefix weights one per prefix"
            )
        if self.query_patch % 2 == 0:
            raise InputError(f"query_patch must be odd, got {self.query_patch}")
        if (self.query_patch // 2) * self.query_spacing < self.footprint.half_diagonal:
            raise InputError(
                "the query patch does not cover the ego footprint; "
                "raise query_patch or query_spacing"
            )

    @classmethod
    def from_spec(cls, spec: CacheSpec, size: str = "tiny", **overrides: Any) -> RiskWorldConfig:
        """A config whose data geometry is that of a cache spec, widths of a named size in `SIZES`.

        Args:
            spec: the cache spec (grid, time, channels, candidates, ego).
            size: a key of `SIZES`.
            **overrides: any field, applied last (for example the ``visual_*`` fields of
                `riskworld_model.visual.PrecomputedBEV.config_overrides`).
        """
        if size not in SIZES:
            raise InputError(f"unknown size {size!r} (known: {', '.join(SIZES)})")
        fields = {**SIZES[size], **spec_geometry(spec), **overrides}
        if fields.get("visual") == "camera":  # default visual grid: the risk extent, feature stride
            s = fields["feature_stride"]
            g = spec.grid
            fields.setdefault("visual_channels", CAMERA_CHANNELS)
            fields.setdefault("visual_extent", (g.x_min, g.x_max, g.y_min, g.y_max))
            fields.setdefault("visual_shape", (g.height // s, g.width // s))
        return cls(**fields)

    def replace(self, **changes: Any) -> RiskWorldConfig:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def mismatch(self, spec: CacheSpec) -> str | None:
        """The first data-geometry field on which this config and a cache spec disagree, as
        ``"field: config X, cache Y"``; None when a model of this config reads that cache."""
        for name, value in spec_geometry(spec).items():
            if getattr(self, name) != value:
                return f"{name}: model {getattr(self, name)}, cache {value}"
        return None

    @property
    def token_stride(self) -> int:
        """Stride of RiskExpert's token grid relative to the risk grid."""
        return 2 ** (len(self.encoder_widths) - 1)

    @property
    def token_width(self) -> int:
        """Width of RiskExpert's tokens (the last encoder width)."""
        return self.encoder_widths[-1]

    @property
    def risk_grid(self) -> Grid:
        """The H x W grid of the risk inputs and targets."""
        return Grid(
            self.x_min, self.x_max, self.y_min, self.y_max, self.grid_height, self.grid_width
        )

    @property
    def token_grid(self) -> Grid:
        """RiskExpert's token grid."""
        return self.risk_grid.strided(self.token_stride)

    @property
    def feature_grid(self) -> Grid:
        """The grid of RiskExpert's output features."""
        return self.risk_grid.strided(self.feature_stride)

    @property
    def world_grid(self) -> Grid:
        """The grid of W0 and the forecast: the visual grid, or the feature grid without one."""
        if self.visual == "none":
            return self.feature_grid
        x0, x1, y0, y1 = self.visual_extent
        return Grid(x0, x1, y0, y1, *self.visual_shape)

    @property
    def footprint(self) -> Footprint:
        """The ego footprint."""
        return Footprint(self.ego_length, self.ego_width, self.ego_lidar_offset)

    @property
    def prefix_steps(self) -> tuple[int, ...]:
        """n_h, the step counts of the prefixes (2, 4, 6 at the defaults)."""
        return tuple(int(round(h / self.keyframe_interval)) for h in self.prefix_horizons)

    @property
    def risk_components(self) -> int:
        """J, risk components per candidate: the prefixes plus the tail."""
        return len(self.prefix_horizons) + 1


SIZES: dict[str, dict[str, Any]] = {
    "tiny": dict(
        encoder_widths=(8, 16, 32),
        attention_heads=2,
        temporal_layers=1,
        mixer_blocks=1,
        feature_stride=2,
        world_width=16,
        scene_width=16,
        candidate_width=32,
        evidence_width=16,
        bridge_width=16,
        footprint_lattice=(3, 3),
        query_patch=7,
        query_spacing=0.8,
    ),
    # The paper's input scale (128 x 128 risk grid, T_h = 4, T = 6, K = 12); it does not publish
    # module widths, so these are ours. The camera frontend uses the paper's ResNet-50 backbone
    # (its GeoBEV view transform is replaced by lift-splat: riskworld_model.camera).
    "paper": dict(
        camera_backbone="resnet50",
        camera_size=(704, 256),
        camera_depth_bins=48,
        encoder_widths=(96, 192, 384),
        attention_heads=8,
        temporal_layers=2,
        mixer_blocks=6,
        feature_stride=2,
        world_width=192,
        scene_width=192,
        candidate_width=192,
        evidence_width=96,
        bridge_width=96,
        footprint_lattice=(5, 3),
        query_patch=9,
        query_spacing=0.6,
    ),
}
"""Named module widths (nanoGPT style). `RiskWorldConfig.from_spec` adds the data geometry."""

CAMERA_CHANNELS = 32
"""Default C_v of the camera encoder's BEV features (``visual = "camera"``)."""


def spec_geometry(spec: CacheSpec) -> dict[str, Any]:
    """The `RiskWorldConfig` fields that a cache spec fixes (grid, time, channels, candidates,
    ego)."""
    risk = spec.channels.risk
    return dict(
        grid_height=spec.grid.height,
        grid_width=spec.grid.width,
        x_min=spec.grid.x_min,
        x_max=spec.grid.x_max,
        y_min=spec.grid.y_min,
        y_max=spec.grid.y_max,
        history=spec.time.history,
        future=spec.time.future,
        keyframe_interval=spec.time.keyframe_interval,
        candidates=spec.candidates.count,
        risk_channels=len(risk),
        future_risk_channels=len(spec.channels.risk_future),
        map_channels=len(spec.channels.map),
        occupancy_channel=risk.index("occupancy") if "occupancy" in risk else None,
        ego_length=spec.ego.length,
        ego_width=spec.ego.width,
        ego_lidar_offset=spec.ego.lidar_offset,
    )
