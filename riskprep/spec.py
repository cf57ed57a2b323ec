"""Cache specification: every setting that changes the content of a risk cache.

A spec is a tree of frozen dataclasses loaded from a TOML file (`load_spec`). One spec file is
one cache: the cache directory is named ``<name>-<hash12>`` where ``hash12``
(`riskprep.versions.cache_key`) digests the sha256 of the canonical JSON of the resolved spec plus
the schema version (`spec_hash`) together with the content and extractor versions. A changed
parameter or a content-changing code change therefore gives a new cache, never a silently reused
one.

Loading is strict: an unknown key or a missing key is an error naming the key and the file.
A spec may start from another with ``inherit = "other.toml"`` (a path relative to the file);
its tables then override the inherited values key by key, and the merged result must be
complete. The dataclass defaults below are the paper defaults and equal
``cache_specs/nuscenes_drf.toml`` (a test checks this).

Validation is strict too: every float must be finite (TOML allows ``nan`` and ``inf``) and every
field with a documented range declares it (``_field(ge=..., gt=..., le=..., lt=...)``, checked for
all fields by `_check_ranges`); the ``validate`` methods add the cross-field rules. Each error is a
`SpecError` naming the file and the dotted key.

Units: metres, seconds, radians, metres per second. Frames and the raster convention are those of
the Frames section of docs/cache.md (planning frame = current LIDAR_TOP frame, x right, y forward).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import operator
import re
import tomllib
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from riskprep.errors import SpecError
from riskprep.versions import SCHEMA_VERSION, cache_key

RiskChannel = Literal[
    "static_map",
    "occupancy",
    "motion_vehicle",
    "motion_vru",
    "interaction",
    "ttc",
    "aggregate",
]
"""A DRF channel name (a spec loads only these: `_convert` checks every `Literal`)."""

RISK_CHANNELS: tuple[str, ...] = typing.get_args(RiskChannel)
"""Every DRF channel the rasterizer can produce, in canonical order (docs/cache.md's DRF
channels section)."""

MapLayer = Literal[
    "drivable_area",
    "lane",
    "ped_crossing",
    "walkway",
    "stop_line",
    "carpark_area",
    "road_divider",
    "lane_divider",
    "road_edge",
]
"""A map layer name."""

MAP_LAYERS: tuple[str, ...] = typing.get_args(MapLayer)
"""The nine binary map layers, in canonical order: six polygon layers, then three line layers."""

POLYGON_LAYERS = MAP_LAYERS[:6]
LINE_LAYERS = MAP_LAYERS[6:]

_BOUNDS = (
    ("ge", ">=", operator.ge),
    ("gt", ">", operator.gt),
    ("le", "<=", operator.le),
    ("lt", "<", operator.lt),
)
"""The bounds a `_field` may declare: keyword, symbol in messages, test that must hold."""


def _field(default: Any = dataclasses.MISSING, *, why: str = "", **bounds: float) -> Any:
    """A dataclass field with a documented range, e.g. ``_field(0.5, gt=0)``; for a tuple field the
    bounds apply to each item. `_check_ranges` checks them; ``why`` is added to the message.
    Metadata only: defaults, equality and hashes are those of a plain field."""
    assert set(bounds) <= {name for name, _, _ in _BOUNDS}, bounds
    return dataclasses.field(default=default, metadata={"bounds": bounds, "why": why})


@dataclass(frozen=True, kw_only=True)
class GridSpec:
    """The BEV risk grid in the planning frame.

    Attributes:
        resolution: cell size in metres. Default 0.5.
        x_min: left edge (lateral, +x = right) in metres. Default -32.0.
        x_max: right edge in metres (exclusive). Default 32.0.
        y_min: rear edge (longitudinal, +y = forward) in metres. Default -24.0.
        y_max: forward edge in metres (exclusive). Default 40.0; forward-biased because a 3 s
            plan at 13 m/s reaches 39 m.
    """

    resolution: float = _field(0.5, gt=0)
    x_min: float = -32.0
    x_max: float = 32.0
    y_min: float = -24.0
    y_max: float = 40.0

    @property
    def width(self) -> int:
        """W, number of columns (along x)."""
        return int(round((self.x_max - self.x_min) / self.resolution))

    @property
    def height(self) -> int:
        """H, number of rows (along y; row 0 is the far-forward edge)."""
        return int(round((self.y_max - self.y_min) / self.resolution))

    def validate(self, where: str) -> None:
        for lo, hi, axis in ((self.x_min, self.x_max, "x"), (self.y_min, self.y_max, "y")):
            extent = (hi - lo) / self.resolution
            if not (
                math.isfinite(extent) and extent >= 0.5 and abs(extent - round(extent)) <= 1e-9
            ):
                raise SpecError(
                    f"{where}: grid.{axis}_max - grid.{axis}_min must be a positive multiple "
                    f"of grid.resolution, got [{lo}, {hi}) at {self.resolution}"
                )


@dataclass(frozen=True, kw_only=True)
class TimeSpec:
    """History and future lengths in keyframes (nuScenes keyframes at ~2 Hz; nothing is
    interpolated).

    Attributes:
        history: T_h, observed keyframes including the current one (oldest first). Default 4
            (t-1.5 s .. t).
        future: T, future keyframes (0.5 s .. 3 s). Default 6.
        keyframe_interval: nominal keyframe spacing in seconds, used only to convert horizons
            (1/2/3 s) to step counts. Default 0.5.
    """

    history: int = _field(4, ge=2, why="velocity needs two frames")
    future: int = _field(6, ge=2, why="the tail summary uses T-1, T")
    keyframe_interval: float = _field(0.5, gt=0)


@dataclass(frozen=True, kw_only=True)
class ChannelSpec:
    """Which channels the cache stores, in order.

    Attributes:
        risk: DRF channels of ``risk_hist``, a subsequence of `RISK_CHANNELS` (canonical order).
            Default all seven.
        map: map layers of ``map_layers``, a subsequence of `MAP_LAYERS`. Default all nine.
        risk_future: channels of the future risk targets ``risk_fut`` used for RiskExpert
            pretraining, a subsequence of ``risk``. Default occupancy and both motion channels:
            the static map does not change, and the pair and aggregate fields would need every
            raw potential at every future step (about 3x the rasterization time of a sample).
    """

    risk: tuple[RiskChannel, ...] = RISK_CHANNELS
    map: tuple[MapLayer, ...] = MAP_LAYERS
    risk_future: tuple[RiskChannel, ...] = ("occupancy", "motion_vehicle", "motion_vru")

    def validate(self, where: str) -> None:
        _check_subsequence(self.risk, RISK_CHANNELS, f"{where}: channels.risk", "RISK_CHANNELS")
        _check_subsequence(self.map, MAP_LAYERS, f"{where}: channels.map", "MAP_LAYERS")
        _check_subsequence(
            self.risk_future, self.risk, f"{where}: channels.risk_future", "channels.risk"
        )


@dataclass(frozen=True, kw_only=True)
class MapSpec:
    """Map-layer rasterization.

    Attributes:
        line_half_width: half thickness in metres of rasterized line layers (road_divider,
            lane_divider, road_edge): a cell is set when its centre lies within this distance of
            the line. Default 0.5 (1 m thick, the devkit's 2 px at 0.5 m/px).
        query_margin: extra margin in metres around the grid's bounding box when querying map
            geometry, so that proximity potentials near the border see lines just outside.
            Default 4.0 (>= the largest static truncation radius).
    """

    line_half_width: float = _field(0.5, gt=0)
    query_margin: float = _field(4.0, ge=0)


@dataclass(frozen=True, kw_only=True)
class ProximitySpec:
    """A truncated Gaussian proximity potential around one kind of map line.

    The potential at distance d (metres, exact point-to-segment distance) is
    ``amplitude * exp(-d^2 / (2 sigma^2))`` for d < truncation and 0 beyond.

    Attributes:
        amplitude: peak value on the line (dimensionless).
        sigma: Gaussian width in metres.
        truncation: cut-off radius in metres.

    No defaults of its own: each use names its values, keyword by keyword (the defaults are
    documented where it is used).
    """

    amplitude: float = _field(ge=0)
    sigma: float = _field(gt=0)
    truncation: float = _field(gt=0)


@dataclass(frozen=True, kw_only=True)
class StaticSpec:
    """Static-map risk (paper sec. III-B): non-drivable penalty plus proximity potentials.

    ``static_map = nondrivable * (1 - drivable_area) + static_object * static_boxes
    + sum over {road_edge, road_divider, lane_divider, ped_crossing} of their potentials``,
    where the ped_crossing potential is measured from the crossing polygon's outline and equals the
    amplitude inside the crossing.

    Attributes:
        nondrivable: penalty of a cell outside the drivable area. Default 1.0.
        static_object: penalty inside the footprint of a static object (barrier, cone, debris,
            bicycle rack: the ``static`` group). Default 1.0. Not named in the paper; 0 disables it.
        road_edge: potential of the drivable-area boundary. Default amplitude 1.0, sigma 0.75 m,
            truncation 3.0 m.
        road_divider: potential of road dividers. Default 0.8, 0.5 m, 2.0 m (same order).
        lane_divider: potential of lane dividers. Default 0.3, 0.4 m, 1.5 m.
        ped_crossing: potential of pedestrian crossings. Default 0.5, 1.0 m, 3.0 m.
    """

    nondrivable: float = _field(1.0, ge=0)
    static_object: float = _field(1.0, ge=0)
    road_edge: ProximitySpec = ProximitySpec(amplitude=1.0, sigma=0.75, truncation=3.0)
    road_divider: ProximitySpec = ProximitySpec(amplitude=0.8, sigma=0.5, truncation=2.0)
    lane_divider: ProximitySpec = ProximitySpec(amplitude=0.3, sigma=0.4, truncation=1.5)
    ped_crossing: ProximitySpec = ProximitySpec(amplitude=0.5, sigma=1.0, truncation=3.0)


@dataclass(frozen=True, kw_only=True)
class KernelClassSpec:
    """Per-class constants of the motion kernel ``eq:drf_motion_kernel``.

    For an actor of length l, width w and longitudinal speed v (m/s, signed along its heading):
    ``s_x = length_factor * l + speed_gain * |v|`` and ``s_y = width_factor * w + lateral_margin``;
    the potential is multiplied by ``offroad_weight`` at cells outside the drivable area.

    Attributes:
        amplitude: class amplitude A_i.
        length_factor: s_x per metre of actor length.
        width_factor: s_y per metre of actor width.
        speed_gain: growth of s_x with speed, in seconds (metres of extent per m/s).
        lateral_margin: added lateral extent in metres.
        offroad_weight: drivable-area weighting outside the drivable area, in [0, 1].

    No defaults of its own: each use names its values, keyword by keyword (the defaults are
    documented where it is used).
    """

    amplitude: float = _field(ge=0)
    length_factor: float = _field(ge=0)
    width_factor: float = _field(ge=0)
    speed_gain: float = _field(ge=0)
    lateral_margin: float = _field(ge=0)
    offroad_weight: float = _field(ge=0, le=1)


@dataclass(frozen=True, kw_only=True)
class MotionSpec:
    """Motion-induced risk ``phi_i = A_i * omega_i * exp(-u^2/(s_x^2+eps) - v^2/(s_y^2+eps))``.

    u, v are the offsets from the actor centre in its heading frame (u forward, v left).
    The directional weight is ``omega_i = 1 + a(|v|) * sign(v_long) * u / sqrt(u^2 + s_x^2)`` with
    ``a(|v|) = directional_gain * (1 - exp(-|v| / directional_speed))``: symmetric for a standing
    actor, weighted ahead of a moving one, always in [1 - directional_gain, 1 + directional_gain].
    An actor with unknown (NaN) velocity is treated as standing (v = 0).

    Attributes:
        eps: epsilon_ker in m^2, numerical floor of the squared extents. Default 1e-3.
        truncation: spatial truncation in units of the extents: phi = 0 where
            u^2/s_x^2 + v^2/s_y^2 > truncation^2. Default 3.0.
        directional_gain: maximal directional asymmetry in [0, 1). Default 0.6.
        directional_speed: speed scale of the asymmetry in m/s. Default 3.0.
        vehicle: constants of the vehicle group (cars, trucks, buses, motorcycles, ...). Default
            amplitude 1.0, length_factor 0.5, width_factor 0.5, speed_gain 0.4 s, lateral_margin
            0.5 m, offroad_weight 0.3.
        pedestrian: constants of pedestrians. Default 0.8, 0.5, 0.5, 0.6 s, 0.6 m, 1.0 (same
            order).
        cyclist: constants of bicycles. Default 0.9, 0.5, 0.5, 0.5 s, 0.5 m, 1.0. Pedestrians and
            cyclists form the VRU channel.
    """

    eps: float = _field(1e-3, gt=0)
    truncation: float = _field(3.0, gt=0)
    directional_gain: float = _field(0.6, ge=0, lt=1)
    directional_speed: float = _field(3.0, gt=0)
    vehicle: KernelClassSpec = KernelClassSpec(
        amplitude=1.0,
        length_factor=0.5,
        width_factor=0.5,
        speed_gain=0.4,
        lateral_margin=0.5,
        offroad_weight=0.3,
    )
    pedestrian: KernelClassSpec = KernelClassSpec(
        amplitude=0.8,
        length_factor=0.5,
        width_factor=0.5,
        speed_gain=0.6,
        lateral_margin=0.6,
        offroad_weight=1.0,
    )
    cyclist: KernelClassSpec = KernelClassSpec(
        amplitude=0.9,
        length_factor=0.5,
        width_factor=0.5,
        speed_gain=0.5,
        lateral_margin=0.5,
        offroad_weight=1.0,
    )


@dataclass(frozen=True, kw_only=True)
class PairSpec:
    """Constant-velocity closest-approach potentials (interaction: actor-actor; ttc: ego-actor).

    For a pair (i, j) with relative position p and relative velocity w, the time of closest
    approach is ``t* = clip(-p.w / |w|^2, 0, horizon)`` and the clearance is
    ``c = max(|p + w t*| - r_i - r_j, 0)`` with r the half width of each footprint. Pairs with
    ``c > max_clearance`` or farther apart than ``max_distance`` now are ignored. The potential is a
    Gaussian tube of width ``sigma`` around the segment between the two extrapolated positions at
    t*, cut at ``truncation * sigma``, with peak
    ``sqrt(A_i A_j) * exp(-c^2 / (2 clearance_scale^2)) * exp(-t* / time_scale)``
    ``* (1 - exp(-|w| / speed_scale))``.
    The last factor (not spelled out in the paper) gives a pair without relative motion, such as
    two parked cars, no interaction potential; their presence is in the occupancy channel.

    Attributes:
        horizon: look-ahead in seconds.
        max_distance: pairs farther apart than this now (metres) are skipped.
        max_clearance: pairs whose closest-approach clearance exceeds this (metres) are skipped.
        clearance_scale: metres; clearance weighting.
        time_scale: seconds; time weighting.
        sigma: tube width in metres.
        truncation: tube cut-off in units of sigma.
        speed_scale: relative speed scale in m/s.
        vehicle: class weight A of vehicles.
        pedestrian: class weight A of pedestrians.
        cyclist: class weight A of cyclists.

    No defaults of its own: each use names its values, keyword by keyword (the defaults are
    documented where it is used).
    """

    horizon: float = _field(ge=0)
    max_distance: float = _field(ge=0)
    max_clearance: float = _field(ge=0)
    clearance_scale: float = _field(gt=0)
    time_scale: float = _field(gt=0)
    sigma: float = _field(gt=0)
    truncation: float = _field(gt=0)
    speed_scale: float = _field(gt=0)
    vehicle: float = _field(ge=0)
    pedestrian: float = _field(ge=0)
    cyclist: float = _field(ge=0)


@dataclass(frozen=True, kw_only=True)
class AggregateSpec:
    """Weights of the raw potentials summed into the ``aggregate`` channel before normalization.

    Attributes:
        static_map: weight of the raw static-map risk. Default 1.0.
        occupancy: weight of the group-mask sum (0..3). Default 1.0.
        motion: weight of the vehicle + VRU motion potentials. Default 1.0.
        interaction: weight of the actor-actor potential. Default 1.0.
        ttc: weight of the ego-actor potential. Default 1.0.
    """

    static_map: float = _field(1.0, ge=0)
    occupancy: float = _field(1.0, ge=0)
    motion: float = _field(1.0, ge=0)
    interaction: float = _field(1.0, ge=0)
    ttc: float = _field(1.0, ge=0)


@dataclass(frozen=True, kw_only=True)
class NormalizeSpec:
    """Normalization N of composite fields (paper sec. III-B) to [0, 1].

    ``g = log1p(f / log_scale)``; ``p_lo, p_hi`` = spatial percentiles of g (numpy's linear
    interpolation) over the field's support (cells with g > 0) or over all cells; result
    ``clip((g - p_lo) / (p_hi - p_lo), 0, 1)``. If ``p_hi - p_lo <= degenerate`` the result is
    ``g / max(g)``; an all-zero field stays zero. ``occupancy`` is not composite: it is divided by
    ``occupancy_max`` instead.

    The paper does not say over which cells the percentiles run. Over all cells, a sparse field
    (a few actors on a 128 x 128 grid) has p_lo = 0 and a small p_hi, so most of its support clips
    to 1 and the kernel shape is lost; over the support, the shape survives. Hence the default.

    Attributes:
        percentile_low: lower spatial percentile. Default 5.0.
        percentile_high: upper spatial percentile. Default 95.0.
        log_scale: scale of the log compression (units of the raw field). Default 1.0.
        degenerate: a percentile range at or below this falls back to max scaling. Default 1e-6.
        support_only: percentiles over the nonzero cells (true) or all cells (false). Default true.
        occupancy_max: divisor of the occupancy channel (number of groups). Default 3.0.
    """

    percentile_low: float = _field(5.0, ge=0, le=100)
    percentile_high: float = _field(95.0, ge=0, le=100)
    log_scale: float = _field(1.0, gt=0)
    degenerate: float = _field(1e-6, ge=0)
    support_only: bool = True
    occupancy_max: float = _field(3.0, gt=0)

    def validate(self, where: str) -> None:
        if self.percentile_low >= self.percentile_high:
            raise SpecError(
                f"{where}: normalize.percentile_low must be < normalize.percentile_high, got "
                f"{self.percentile_low} >= {self.percentile_high}"
            )


@dataclass(frozen=True, kw_only=True)
class EgoSpec:
    """The ego vehicle.

    Attributes:
        length: footprint length in metres along the heading. Default 4.084 (VAD/ST-P3).
        width: footprint width in metres. Default 1.85.
        lidar_offset: footprint centre ahead of the lidar origin in metres. Default 0.5.

    The ego history comes from pose differences only; no CAN-bus ego status enters a cache (it
    leaks the answer in open-loop nuScenes).
    """

    length: float = _field(4.084, gt=0)
    width: float = _field(1.85, gt=0)
    lidar_offset: float = 0.5


@dataclass(frozen=True, kw_only=True)
class CodebookSpec:
    """The trajectory codebook, learned from the train split only.

    Attributes:
        speed_bins: ascending bin edges of the current ego speed in m/s; the last bin is open.
            Default (0, 2, 5, 8, 11, 14).
        prototypes: residual prototypes per (speed bin, command) group. Default 10.
        seed: k-means seed. Default 0.
        min_group: a group with fewer training futures is merged with its neighbouring speed
            bin. Default 30.
    """

    speed_bins: tuple[float, ...] = (0.0, 2.0, 5.0, 8.0, 11.0, 14.0)
    prototypes: int = _field(10, ge=1)
    seed: int = _field(0, ge=0, le=2**32 - 1, why="a k-means random_state")
    min_group: int = _field(30, ge=1)

    def validate(self, where: str) -> None:
        edges = self.speed_bins
        if (
            len(edges) < 1
            or any(b <= a for a, b in zip(edges, edges[1:], strict=False))
            or edges[0] != 0.0
        ):
            raise SpecError(f"{where}: codebook.speed_bins must start at 0 and ascend, got {edges}")
        if self.min_group < self.prototypes:
            raise SpecError(
                f"{where}: codebook.min_group must be >= codebook.prototypes, got "
                f"{self.min_group} < {self.prototypes}"
            )


@dataclass(frozen=True, kw_only=True)
class CandidateSpec:
    """Candidate trajectories per sample: codebook prototypes plus kinematic fallbacks.

    Attributes:
        count: K, candidates per sample; equals codebook.prototypes + len(slow_factors).
            Default 12.
        slow_factors: the deterministic lower-speed kinematic candidates, as fractions of the
            current speed held along the current heading. Default (0.5, 0.0): half speed and a
            stop.
    """

    count: int = _field(12, ge=1)
    slow_factors: tuple[float, ...] = _field((0.5, 0.0), ge=0, le=1)


@dataclass(frozen=True, kw_only=True)
class ActorSpec:
    """Actor tokens (network input) and object boxes (evaluation and collision labels).

    Attributes:
        max_actors: A_max, the nearest dynamic actors (vehicles, pedestrians, cyclists) annotated
            now whose histories enter the network. Default 48.
        radius: only actors within this distance (metres) of the lidar origin now. Default 60.
        max_boxes: object slots of ``fut_boxes``: every annotated object (static ones included)
            within ``box_radius`` at any keyframe t..t+T, nearest first; more are dropped and
            counted in the index. Default 160.
        box_radius: metres from the current lidar origin. Default 60 (a 3 s plan reaches ~40 m;
            the VAD raster spans +-50 m).
    """

    max_actors: int = _field(48, ge=1)
    radius: float = _field(60.0, gt=0)
    max_boxes: int = _field(160, ge=1)
    box_radius: float = _field(60.0, gt=0)


@dataclass(frozen=True, kw_only=True)
class StoreSpec:
    """On-disk layout.

    Attributes:
        shard_size: samples per zarr shard (and per build work unit). Default 64.
        zstd_level: zstd compression level, 1 (fastest) .. 22 (smallest). Default 3.
    """

    shard_size: int = _field(64, ge=1)
    zstd_level: int = _field(3, ge=1, le=22)


@dataclass(frozen=True, kw_only=True)
class CameraSpec:
    """Camera images (`riskprep.cameras`). A cache always records each sample's camera images
    (file, size, intrinsics, camera -> planning transform) when the dataroot has them.

    Attributes:
        store_images: also store every image in the cache as JPEG bytes at ``stored_size``
            (`riskprep.images.fit_geometry`: scaled to the width, cropped from the top), one
            parquet file per shard: a self-contained store whose images load without the
            dataroot and decode fast. Default false (docs/cameras.md gives the bytes per sample).
        stored_size: (width, height) of stored images, pixels. Default (704, 256), BEVDet's
            input size.
        jpeg_quality: JPEG quality of stored images, 1..100 (4:4:4). Default 90.
    """

    store_images: bool = False
    stored_size: tuple[int, ...] = _field((704, 256), ge=16, le=4096)
    jpeg_quality: int = _field(90, ge=1, le=100)

    def validate(self, where: str) -> None:
        if len(self.stored_size) != 2:
            raise SpecError(
                f"{where}: cameras.stored_size must be [width, height], got {self.stored_size}"
            )


_INTERACTION = PairSpec(
    horizon=3.0,
    max_distance=30.0,
    max_clearance=4.0,
    clearance_scale=1.5,
    time_scale=1.5,
    sigma=1.0,
    truncation=3.0,
    speed_scale=1.0,
    vehicle=1.0,
    pedestrian=0.8,
    cyclist=0.9,
)
"""The default actor-actor pair potential; the ego-actor one differs in reach and class weights."""


@dataclass(frozen=True, kw_only=True)
class CacheSpec:
    """A complete cache specification. See the module docstring for loading and hashing.

    Attributes:
        name: cache name, the prefix of the cache directory. Default "nuscenes_drf".
        interaction: the actor-actor pair potential (`PairSpec`). Default horizon 3.0 s,
            max_distance 30.0 m, max_clearance 4.0 m, clearance_scale 1.5 m, time_scale 1.5 s,
            sigma 1.0 m, truncation 3.0, speed_scale 1.0 m/s, class weights vehicle 1.0,
            pedestrian 0.8, cyclist 0.9.
        ttc: the ego-actor pair potential (`PairSpec`). Default as ``interaction`` except
            max_distance 40.0 m and the class weights 1.0, 1.0, 1.0.
        grid, time, channels, map, static, motion, aggregate, normalize, ego, codebook,
        candidates, actors, store, cameras: the sections documented on their classes.
    """

    name: str = "nuscenes_drf"
    grid: GridSpec = GridSpec()
    time: TimeSpec = TimeSpec()
    channels: ChannelSpec = ChannelSpec()
    map: MapSpec = MapSpec()
    static: StaticSpec = StaticSpec()
    motion: MotionSpec = MotionSpec()
    interaction: PairSpec = _INTERACTION
    ttc: PairSpec = dataclasses.replace(
        _INTERACTION, max_distance=40.0, pedestrian=1.0, cyclist=1.0
    )
    aggregate: AggregateSpec = AggregateSpec()
    normalize: NormalizeSpec = NormalizeSpec()
    ego: EgoSpec = EgoSpec()
    codebook: CodebookSpec = CodebookSpec()
    candidates: CandidateSpec = CandidateSpec()
    actors: ActorSpec = ActorSpec()
    store: StoreSpec = StoreSpec()
    cameras: CameraSpec = CameraSpec()

    def validate(self, where: str = "<spec>") -> None:
        """Check every field's range (`_check_ranges`), then the cross-field constraints; raise
        `SpecError` naming ``where`` and the dotted key."""
        if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]*", self.name):
            raise SpecError(
                f"{where}: name must be letters, digits, '.', '_' or '-' (a directory name), "
                f"got {self.name!r}"
            )
        _check_ranges(self, where, "")
        self.grid.validate(where)
        self.channels.validate(where)
        self.normalize.validate(where)
        self.codebook.validate(where)
        self.cameras.validate(where)
        expected = self.codebook.prototypes + len(self.candidates.slow_factors)
        if self.candidates.count != expected:
            raise SpecError(
                f"{where}: candidates.count = {self.candidates.count} but codebook.prototypes + "
                f"len(candidates.slow_factors) = {expected}"
            )

    def to_dict(self) -> dict[str, Any]:
        """The resolved spec as plain JSON-compatible data (tuples become lists)."""
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @property
    def hash12(self) -> str:
        """The cache key: `riskprep.versions.cache_key` of `spec_hash` and the current content
        and extractor versions."""
        return cache_key(spec_hash(self))

    @property
    def cache_dirname(self) -> str:
        """``<name>-<hash12>``, the cache directory name under an output root."""
        return f"{self.name}-{self.hash12}"


def canonical_json(data: Any) -> str:
    """Canonical JSON: sorted keys, no whitespace, floats in repr form."""
    return json.dumps(data, sort_keys=True, separators=(",", ":"), allow_nan=False)


def spec_hash(spec: CacheSpec) -> str:
    """sha256 (hex) of the canonical JSON of the resolved spec and `SCHEMA_VERSION`."""
    payload = canonical_json({"schema_version": SCHEMA_VERSION, "spec": spec.to_dict()})
    return hashlib.sha256(payload.encode()).hexdigest()


def load_spec(path: str | Path) -> CacheSpec:
    """Load, resolve (``inherit``) and validate a spec TOML file.

    Raises:
        SpecError: naming the file and the key for an unknown key, a missing key, a wrong type or
            an invalid value; FileNotFoundError for a missing file.
    """
    path = Path(path)
    data = _read_resolved(path, seen=())
    spec = _build(CacheSpec, data, str(path), "")
    spec.validate(str(path))
    return spec


def spec_from_dict(data: dict[str, Any], where: str = "<dict>") -> CacheSpec:
    """Build and validate a spec from plain data, as strictly as `load_spec` (e.g. a manifest)."""
    spec = _build(CacheSpec, data, where, "")
    spec.validate(where)
    return spec


def _read_resolved(path: Path, seen: tuple[Path, ...]) -> dict[str, Any]:
    resolved = path.resolve()
    if resolved in seen:
        raise SpecError(f"{path}: inherit cycle through {' -> '.join(map(str, seen))}")
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise SpecError(f"{path}: not valid TOML: {exc}") from None
    except IsADirectoryError:
        raise SpecError(f"{path}: a folder, not a spec file") from None
    base = data.pop("inherit", None)
    if base is None:
        return data
    if not isinstance(base, str):
        raise SpecError(f"{path}: 'inherit' must be a path string")
    parent = _read_resolved(path.parent / base, seen + (resolved,))
    return _merge(parent, data)


def _merge(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def _build(cls: type, data: Any, where: str, prefix: str) -> Any:
    if not isinstance(data, dict):
        raise SpecError(f"{where}: [{prefix.rstrip('.') or 'top level'}] must be a table")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise SpecError(f"{where}: unknown key '{prefix}{unknown[0]}'")
    missing = [n for n in names if n not in data]
    if missing:
        raise SpecError(f"{where}: missing key '{prefix}{missing[0]}'")
    values = {n: _convert(hints[n], data[n], where, f"{prefix}{n}") for n in names}
    return cls(**values)


def _convert(tp: Any, value: Any, where: str, key: str) -> Any:
    if dataclasses.is_dataclass(tp):
        return _build(tp, value, where, key + ".")
    origin = typing.get_origin(tp)
    if origin is Literal:
        allowed = typing.get_args(tp)
        if value not in allowed or type(value) is not type(allowed[0]):
            raise SpecError(
                f"{where}: key '{key}' must be one of {', '.join(map(str, allowed))}, got {value!r}"
            )
        return value
    if origin is tuple:
        (item_tp, _ellipsis) = typing.get_args(tp)
        if not isinstance(value, list):
            raise SpecError(f"{where}: key '{key}' must be an array")
        return tuple(_convert(item_tp, v, where, f"{key}[{i}]") for i, v in enumerate(value))
    if tp in (float, int):
        kind, accepted = ("a number", (int, float)) if tp is float else ("an integer", int)
        if isinstance(value, bool) or not isinstance(value, accepted):
            raise SpecError(f"{where}: key '{key}' must be {kind}, got {value!r}")
        # TOML integers are 64-bit (tomllib reads any); floats are exact to 2**53
        bits = 63 if tp is int else 53
        if isinstance(value, int) and not -(2**bits) <= value < 2**bits:
            raise SpecError(f"{where}: key '{key}' must be {kind} within +-2**{bits}, got {value}")
        return tp(value)
    if tp is bool:
        if not isinstance(value, bool):
            raise SpecError(f"{where}: key '{key}' must be true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise SpecError(f"{where}: key '{key}' must be a string, got {value!r}")
        return value
    raise TypeError(f"unsupported spec field type {tp!r} for {key}")


def _check_ranges(obj: Any, where: str, prefix: str) -> None:
    """Raise `SpecError` for the first non-finite float or out-of-range value (`_field` bounds) of
    the dataclass tree ``obj``, naming the dotted key."""
    for f in dataclasses.fields(obj):
        value, key = getattr(obj, f.name), prefix + f.name
        if dataclasses.is_dataclass(value):
            _check_ranges(value, where, key + ".")
            continue
        items = enumerate(value) if isinstance(value, tuple) else [(None, value)]
        for i, v in items:
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                continue
            at = key if i is None else f"{key}[{i}]"
            if not math.isfinite(v):
                raise SpecError(f"{where}: {at} must be finite, got {v}")
            for name, op, holds in _BOUNDS:
                bound = f.metadata.get("bounds", {}).get(name)
                if bound is not None and not holds(v, bound):
                    why = f" ({f.metadata['why']})" if f.metadata.get("why") else ""
                    raise SpecError(f"{where}: {at} must be {op} {bound}{why}, got {v}")


def _check_subsequence(
    items: tuple[str, ...], allowed: tuple[str, ...], what: str, allowed_name: str
) -> None:
    unknown = [c for c in items if c not in allowed]
    if unknown:
        raise SpecError(
            f"{what}: unknown channel '{unknown[0]}' (allowed, from {allowed_name}: "
            f"{', '.join(allowed) or 'none'})"
        )
    order = [allowed.index(c) for c in items]
    if order != sorted(set(order)):
        raise SpecError(f"{what}: channels must be unique and in the order {', '.join(allowed)}")
