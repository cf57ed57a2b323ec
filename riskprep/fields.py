"""DRF channel composition and normalization N (paper sec. III-B, docs/cache.md's DRF channels).

Per history frame tau, in the *current* sample's planning frame:

- ``static_map``: ``nondrivable * (1 - drivable) + static_object * [static boxes]`` plus truncated
  Gaussian proximity potentials of road edges, road dividers, lane dividers and pedestrian
  crossings (the crossing potential is its amplitude inside the crossing, decaying from its
  outline outside).
- ``occupancy``: oriented footprints, union within the vehicle, pedestrian and cyclist groups, the
  three group masks summed (0..3).
- ``motion_vehicle`` / ``motion_vru``: the kernel ``eq:drf_motion_kernel`` per actor (see
  `riskprep.spec.MotionSpec`), drivable-area weighted, summed per group (VRU = pedestrians and
  cyclists).
- ``interaction`` (actor-actor) / ``ttc`` (ego-actor): constant-velocity closest approach; a
  Gaussian tube between the extrapolated positions at t*, weighted by clearance, time, relative
  speed and class (`riskprep.spec.PairSpec`).
- ``aggregate``: the weighted sum of the raw static, occupancy, motion, interaction and ttc
  potentials, before normalization.

Composite channels are normalized by N (`riskprep.raster.normalize.normalize_field`); occupancy is
divided by ``normalize.occupancy_max``. Unknown (NaN) velocities are treated as zero: the actor is
standing for the motion kernel and the pair fields (never a NaN in any channel). Missing history
frames at the start of a scene repeat the earliest available keyframe.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from riskprep.context import MapContext, SampleContext
from riskprep.geometry import Frame
from riskprep.maps import MapIndex, MapRaster, rasterize_map
from riskprep.raster.boxes import fill_boxes
from riskprep.raster.compose import weighted_sum
from riskprep.raster.grid import RasterGrid
from riskprep.raster.lines import accumulate_tubes
from riskprep.raster.motion import accumulate_motion
from riskprep.raster.normalize import Scratch, normalize_field, normalize_into
from riskprep.raster.pairs import closest_approach
from riskprep.sources.base import (
    CYCLIST,
    DYNAMIC,
    GROUPS,
    PEDESTRIAN,
    STATIC,
    VEHICLE,
    CanonicalLogs,
    in_groups,
)
from riskprep.spec import MAP_LAYERS, CacheSpec, MotionSpec, NormalizeSpec, PairSpec
from riskprep.states import ActorStates, EgoStates, ego_states, history_rows


@dataclass(frozen=True)
class EgoPose:
    """The ego at one keyframe for the TTC field: lidar-origin position, heading, velocity
    (m, rad, m/s)."""

    xy: np.ndarray
    yaw: float
    velocity: np.ndarray


def _class_values(spec_by_group: dict[int, float], groups: np.ndarray) -> np.ndarray:
    return np.array([spec_by_group[int(g)] for g in groups], dtype=np.float64)


def _clean_velocity(v: np.ndarray) -> np.ndarray:
    return np.where(np.isfinite(v), v, 0.0)


def _fresh(grid: RasterGrid, out: np.ndarray | None) -> np.ndarray:
    """``out`` zeroed, or new (H, W) float64 zeros when it is None."""
    if out is None:
        return np.zeros((grid.height, grid.width))
    out.fill(0.0)
    return out


def footprints(actors: ActorStates, grid: RasterGrid, out: np.ndarray | None = None) -> np.ndarray:
    """(H, W) float64 mask of the union of the boxes of ``actors`` (`fill_boxes` with value 1),
    in ``out`` when given."""
    mask = _fresh(grid, out)
    fill_boxes(
        mask,
        actors.xy[:, 0],
        actors.xy[:, 1],
        actors.length,
        actors.width,
        actors.yaw,
        np.ones(len(actors.rows)),
        grid.x_min,
        grid.y_max,
        grid.res,
    )
    return mask


def static_map_raw(maps: MapRaster, spec: CacheSpec) -> np.ndarray:
    """Raw static-map risk of the map alone (H, W) float64: non-drivable penalty + proximity
    potentials."""
    st = spec.static
    out = st.nondrivable * (1.0 - maps.layer("drivable_area").astype(np.float64))
    for layer in ("road_edge", "road_divider", "lane_divider", "ped_crossing"):
        prox = getattr(st, layer)
        d = maps.distance[layer]
        if layer == "ped_crossing":
            d = np.where(maps.layer("ped_crossing") > 0, 0.0, d)  # full amplitude inside a crossing
        near = d < prox.truncation
        out[near] += prox.amplitude * np.exp(-(d[near] ** 2) / (2 * prox.sigma**2))
    return out


def static_raw(
    static_map: np.ndarray,
    actors: ActorStates,
    grid: RasterGrid,
    spec: CacheSpec,
    buffers: FrameBuffers | None = None,
) -> np.ndarray:
    """Raw static-map risk of one frame (H, W): the map part plus static-object footprints
    (``static_map`` itself when there are none; else in ``buffers`` when given)."""
    static = actors.select(actors.group == STATIC)
    if not len(static.rows) or spec.static.static_object <= 0:
        return static_map
    out, mask = (None, None) if buffers is None else (buffers.raw["static_map"], buffers.mask)
    fp = footprints(static, grid, mask)
    out = np.multiply(fp, spec.static.static_object, out=out)
    return np.add(static_map, out, out=out)


def occupancy_raw(
    actors: ActorStates, grid: RasterGrid, buffers: FrameBuffers | None = None
) -> np.ndarray:
    """Group-mask sum (H, W) float64 in 0..3: union of footprints within each dynamic group."""
    out = _fresh(grid, None if buffers is None else buffers.raw["occupancy"])
    mask = None if buffers is None else buffers.mask
    for g in DYNAMIC:
        a = actors.select(actors.group == g)
        if len(a.rows):
            out += footprints(a, grid, mask)
    return out


KERNEL_COLUMNS = (
    "amplitude",
    "length_factor",
    "width_factor",
    "speed_gain",
    "lateral_margin",
    "offroad_weight",
)


@lru_cache(maxsize=8)
def _kernel_table(motion: MotionSpec) -> np.ndarray:
    """(len(GROUPS), 6) per-group kernel constants (`KERNEL_COLUMNS`); the static row is unused."""
    table = np.zeros((len(GROUPS), len(KERNEL_COLUMNS)))
    for code, cls in (
        (VEHICLE, motion.vehicle),
        (PEDESTRIAN, motion.pedestrian),
        (CYCLIST, motion.cyclist),
    ):
        table[code] = [getattr(cls, c) for c in KERNEL_COLUMNS]
    return table


def motion_raw(
    actors: ActorStates,
    groups: tuple[int, ...],
    drivable: np.ndarray,
    grid: RasterGrid,
    spec: CacheSpec,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Sum of motion kernels ``eq:drf_motion_kernel`` over actors of ``groups`` (H, W) float64,
    in ``out`` when given."""
    out = _fresh(grid, out)
    a = actors.select(in_groups(actors.group, groups))
    if not len(a.rows):
        return out
    ms = spec.motion
    amp, lf, wf, gain, margin, offroad = _kernel_table(ms)[a.group].T
    heading = np.stack([np.cos(a.yaw), np.sin(a.yaw)], 1)
    v_long = np.sum(_clean_velocity(a.velocity) * heading, axis=1)
    speed = np.abs(v_long)
    sx = lf * a.length + gain * speed
    sy = wf * a.width + margin
    direction = (
        ms.directional_gain * (1.0 - np.exp(-speed / ms.directional_speed)) * np.sign(v_long)
    )
    accumulate_motion(
        out,
        a.xy[:, 0].copy(),
        a.xy[:, 1].copy(),
        a.yaw,
        sx,
        sy,
        amp.copy(),
        direction,
        offroad.copy(),
        drivable,
        ms.truncation,
        ms.eps,
        grid.x_min,
        grid.y_max,
        grid.res,
    )
    return out


def _pair_field(
    seg_peak: tuple[np.ndarray, np.ndarray],
    ps: PairSpec,
    grid: RasterGrid,
    out: np.ndarray | None,
) -> np.ndarray:
    out = _fresh(grid, out)
    seg, peak = seg_peak
    if len(peak):
        accumulate_tubes(out, seg, peak, ps.sigma, ps.truncation, grid.x_min, grid.y_max, grid.res)
    return out


def _pair_weights(ps: PairSpec) -> dict[int, float]:
    return {VEHICLE: ps.vehicle, PEDESTRIAN: ps.pedestrian, CYCLIST: ps.cyclist}


def interaction_raw(
    actors: ActorStates, grid: RasterGrid, spec: CacheSpec, out: np.ndarray | None = None
) -> np.ndarray:
    """Actor-actor closest-approach potential (H, W) float64 (in ``out`` when given)."""
    ps = spec.interaction
    a = actors.select(in_groups(actors.group, DYNAMIC))
    p, v = a.xy, _clean_velocity(a.velocity)
    r, w = 0.5 * a.width, _class_values(_pair_weights(ps), a.group)
    pairs = closest_approach(
        p,
        v,
        r,
        w,
        p,
        v,
        r,
        w,
        True,
        ps.horizon,
        ps.max_distance,
        ps.max_clearance,
        ps.clearance_scale,
        ps.time_scale,
        ps.speed_scale,
    )
    return _pair_field(pairs, ps, grid, out)


def ttc_raw(
    actors: ActorStates,
    ego: EgoPose,
    grid: RasterGrid,
    spec: CacheSpec,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Ego-actor closest-approach potential (H, W) float64; the ego is its footprint centre (in
    ``out`` when given)."""
    ps = spec.ttc
    a = actors.select(in_groups(actors.group, DYNAMIC))
    centre = ego.xy + spec.ego.lidar_offset * np.array([np.cos(ego.yaw), np.sin(ego.yaw)])
    pe, ve = centre[None, :], _clean_velocity(ego.velocity)[None, :]
    re, we = np.array([0.5 * spec.ego.width]), np.ones(1)
    r, w = 0.5 * a.width, _class_values(_pair_weights(ps), a.group)
    pairs = closest_approach(
        pe,
        ve,
        re,
        we,
        a.xy,
        _clean_velocity(a.velocity),
        r,
        w,
        False,
        ps.horizon,
        ps.max_distance,
        ps.max_clearance,
        ps.clearance_scale,
        ps.time_scale,
        ps.speed_scale,
    )
    return _pair_field(pairs, ps, grid, out)


def normalized(raw: np.ndarray, nm: NormalizeSpec) -> np.ndarray:
    """N(raw) with the parameters of ``nm`` (`normalize_field`): (H, W) float32 in [0, 1]."""
    return normalize_field(
        raw, nm.percentile_low, nm.percentile_high, nm.log_scale, nm.degenerate, nm.support_only
    )


RAW_CHANNELS = ("static_map", "occupancy", "motion_vehicle", "motion_vru", "interaction", "ttc")
"""The raw potentials; ``aggregate`` is their weighted sum."""


@dataclass(frozen=True)
class FrameBuffers:
    """Work arrays for composing frames on one grid, reused frame after frame so that a frame
    allocates (and page-faults) nothing: one (H, W) float64 array per raw channel and for the
    aggregate, a footprint mask, and the normalization scratch. One set per thread and grid shape
    (`thread_buffers`)."""

    raw: dict[str, np.ndarray]
    mask: np.ndarray
    scratch: Scratch

    @classmethod
    def for_grid(cls, grid: RasterGrid) -> FrameBuffers:
        shape = (grid.height, grid.width)
        raw = {name: np.zeros(shape) for name in (*RAW_CHANNELS, "aggregate")}
        return cls(raw, np.zeros(shape), Scratch.of_size(grid.height * grid.width))


_LOCAL = threading.local()


def thread_buffers(grid: RasterGrid) -> FrameBuffers:
    """This thread's `FrameBuffers` for the shape of ``grid`` (made on first use)."""
    if not hasattr(_LOCAL, "buffers"):
        _LOCAL.buffers = {}
    key = (grid.height, grid.width)
    if key not in _LOCAL.buffers:
        _LOCAL.buffers[key] = FrameBuffers.for_grid(grid)
    return _LOCAL.buffers[key]


def frame_channels(
    ctx: MapContext,
    actors: ActorStates,
    ego: EgoPose,
    grid: RasterGrid,
    spec: CacheSpec,
    channels: tuple[str, ...],
    out: np.ndarray | None = None,
) -> np.ndarray:
    """The requested DRF channels of one frame, normalized: (len(channels), H, W) float32, written
    into ``out`` when given; the work arrays are this thread's (`thread_buffers`)."""
    buffers = thread_buffers(grid)
    buf = buffers.raw
    drivable = ctx.raster.layer("drivable_area")
    raw: dict[str, np.ndarray] = {}
    needed = set(channels) | (set(RAW_CHANNELS) if "aggregate" in channels else set())
    if "static_map" in needed:
        raw["static_map"] = static_raw(ctx.static_map, actors, grid, spec, buffers)
    if "occupancy" in needed:
        raw["occupancy"] = occupancy_raw(actors, grid, buffers)
    if "motion_vehicle" in needed:
        raw["motion_vehicle"] = motion_raw(
            actors, (VEHICLE,), drivable, grid, spec, buf["motion_vehicle"]
        )
    if "motion_vru" in needed:
        raw["motion_vru"] = motion_raw(
            actors, (PEDESTRIAN, CYCLIST), drivable, grid, spec, buf["motion_vru"]
        )
    if "interaction" in needed:
        raw["interaction"] = interaction_raw(actors, grid, spec, buf["interaction"])
    if "ttc" in needed:
        raw["ttc"] = ttc_raw(actors, ego, grid, spec, buf["ttc"])
    if "aggregate" in needed:
        ag = spec.aggregate
        weights = np.array([ag.static_map, ag.occupancy, ag.motion, ag.interaction, ag.ttc])
        raw["aggregate"] = buf["aggregate"]
        weighted_sum(raw["aggregate"], *(raw[name] for name in RAW_CHANNELS), weights)
    nm = spec.normalize
    if out is None:
        out = np.empty((len(channels), grid.height, grid.width), dtype=np.float32)
    for k, name in enumerate(channels):
        if name == "occupancy":
            np.divide(raw[name], nm.occupancy_max, out=out[k])
        elif raw[name] is ctx.static_map:  # static_raw without static objects: the map alone
            out[k] = normalized_static_map(ctx, nm)
        else:
            normalize_into(
                out[k].reshape(-1),
                raw[name].reshape(-1),
                nm.percentile_low,
                nm.percentile_high,
                nm.log_scale,
                nm.degenerate,
                nm.support_only,
                buffers.scratch,
            )
    return out


def map_context(raster: MapRaster, spec: CacheSpec) -> MapContext:
    """The `MapContext` of a sample's map raster: the raster and its raw static-map risk."""
    return MapContext(raster, static_map_raw(raster, spec))


def normalized_static_map(maps: MapContext, nm: NormalizeSpec) -> np.ndarray:
    """N(static_map) of a sample, computed once per sample (memo in ``maps``)."""
    if nm not in maps.normalized:
        maps.normalized[nm] = normalized(maps.static_map, nm)
    return maps.normalized[nm]


class FieldRasterizer:
    """Rasterizes DRF tensors and map layers of samples of one canonical-logs folder.

    Map indices are built once per location and reused; ``maps`` (location -> index) shares them
    with other rasterizers of the same logs folder (the build's workers open one window of it per
    work unit).
    """

    def __init__(
        self, logs: CanonicalLogs, spec: CacheSpec, maps: dict[str, MapIndex] | None = None
    ) -> None:
        self.logs = logs
        self.spec = spec
        self.grid = RasterGrid.from_spec(spec.grid)
        self._maps: dict[str, MapIndex] = {} if maps is None else maps  # shared when given

    def map_index(self, location: str) -> MapIndex:
        if location not in self._maps:
            self._maps[location] = MapIndex(self.logs.map_table(location))
        return self._maps[location]

    def map_raster(self, row: int, frame: Frame) -> MapRaster:
        return rasterize_map(
            self.map_index(self.logs.sample_location(row)), frame, self.grid, self.spec
        )

    def frames(
        self, rows: np.ndarray, ego: EgoStates, channels: tuple[str, ...], ctx: SampleContext
    ) -> np.ndarray:
        """Channels for keyframes ``rows`` in the planning frame of ``ctx``:
        (len(rows), C, H, W) float32."""
        out = np.empty(
            (len(rows), len(channels), self.grid.height, self.grid.width), dtype=np.float32
        )
        for k, r in enumerate(rows):
            pose = EgoPose(ego.xy[k], float(ego.yaw[k]), ego.velocity[k])
            actors = ctx.actors(self.logs, int(r))
            frame_channels(ctx.maps, actors, pose, self.grid, self.spec, channels, out[k])
        return out

    def sample(self, ctx: SampleContext) -> dict[str, np.ndarray]:
        """``risk_hist`` (T_h, C, H, W) float32 and ``map_layers`` (M, H, W) uint8 of the sample
        of ``ctx`` (`riskprep.sample.SamplePipeline.context`)."""
        rows = history_rows(self.logs, ctx.row, self.spec.time.history)
        ego = ego_states(self.logs, rows, ctx.frame)
        risk = self.frames(rows, ego, self.spec.channels.risk, ctx)
        keep = [MAP_LAYERS.index(m) for m in self.spec.channels.map]
        return {"risk_hist": risk, "map_layers": ctx.maps.raster.layers[keep]}
