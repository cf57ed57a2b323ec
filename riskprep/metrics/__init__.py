"""Open-loop planning metrics from a risk cache: the VAD / ST-P3, SparseDrive and UniAD protocols,
their named combinations and the curb rate.

Predictions of any planner are scored against the cache's GT (``ego_fut`` in float64, the object
boxes ``fut_boxes``). All trajectories are in the planning frame (current LIDAR_TOP: x right, y
forward, metres), 6 waypoints at the future keyframes. A predictions file is a parquet table with
columns ``sample_token`` (string) and ``traj`` (list of 12 float64: x1, y1, ..., x6, y6; integer
values, large or fixed-size lists are accepted; other columns are ignored): each token at most once,
no nulls, NaN, inf or coordinate beyond +-1e5 m (read and checked by `riskprep.predictions`). It
must cover exactly the samples the protocol scores in the evaluated split (`scored_rows`: those with
a complete future for ``vad`` and ``sparsedrive``, all for ``uniad``). Predictions for the split's
other samples are ignored (``n_ignored``); a token outside the split is an error, and so is a scored
sample without a prediction, unless ``allow_missing`` (``--allow-missing``) scores the covered ones
only, reported as ``n_samples`` of ``n_protocol``. Each violation is a `PredictionError` naming the
column, why the file is not parquet, or the first offending tokens and their count.

``vad`` (the protocol behind the VAD / SparseDrive / DiffusionDrive tables), ported to its integer
arithmetic: obstacles are the *current* keyframe's boxes with lidar points > 0, centre strictly
inside x in (-15, 15), y in (-30, 30), and a category among the human and vehicle classes that VAD
keeps (chosen by category **name**: VAD's indices assume the 32-class lidarseg table), moved along
their GT future (size of the current box), filled with ``cv2.fillPoly`` on a 200 x 200, 0.5 m raster
at ``col = round((x + 50) / 0.5)``, ``row = round((50 - y) / 0.5)`` (numpy's round-half-even); the
ego is VAD's 32-cell axis-aligned footprint at ``row = int(200 - (y / 0.5 + r))``,
``col = int(x / 0.5 + c)``, clipped to the grid; a step counts if the prediction hits and the GT
does not (``obj_box_col``); per sample the mean over steps up to 1 / 2 / 3 s, then the mean over
samples with a complete future. L2 is the mean over steps up to each horizon.

``sparsedrive``: obstacles are every box annotated at each future keyframe with lidar points > 0
(no class or range filter); exact polygon intersection (shapely) with the ego rectangle
4.084 x 1.85 m centred 0.5 m ahead along the heading estimated from the trajectory (central
differences with the origin prepended, backward at the last step, pi/2 throughout if the
trajectory moves less than 0.5 m); the same masking and aggregation as ``vad``.

``uniad``: obstacles are the vehicle boxes (car, truck, construction, bus, trailer, motorcycle,
bicycle) annotated at each future keyframe, no lidar-point filter, rasterized on UniAD's grid
(``col = round((x + 50) / 0.5)``, ``row = round((y + 50) / 0.5)``); the ego footprint at
``row = int(y / 0.5 + r)``, ``col = int(x / 0.5 + c)``; the value *at* 1 / 2 / 3 s (steps 2, 4, 6),
averaged over *all* samples with the GT mask (missing future steps count 0 for L2 and never
collide).

Each protocol is a `ProtocolChoice`: one named choice per axis (aggregation, obstacles, collision,
GT-collision mask, samples); `PROTOCOL_CHOICES` registers the three above as aliases of their
exact combinations, and further combinations under descriptive names (`ProtocolChoice.name`).

The curb rate (BEV-Planner's idea), next to CR: the share of future steps at which the ego
rectangle (4.084 x 1.85 m, 0.5 m ahead along the `sparsedrive_headings` heading) leaves the road:
a point of a lattice over it (edge to edge, at most half a cell apart) lies in a cell of the
cache's current-frame map raster (planning frame) outside ``drivable_area`` (`offroad_cells`).
Points outside the raster are unknown and never count. It is aggregated like CR under each
protocol (no GT mask; ``curb_gt``, the GT's own rate, is the reference).

Differences from the original code bases, all immaterial on nuScenes: keyframe-aligned future
boxes (VAD walks annotation ``next`` links, which skip a keyframe where an instance has a gap);
objects are those within ``actors.box_radius`` of the lidar origin (a trajectory reaching beyond
that could miss obstacles); float64 throughout (VAD runs the GT through float32).

The package, one job per module (imported in this order, each only from the ones above it):

- `riskprep.metrics.protocols`: the choices of every axis, `ProtocolChoice` and the registry
  `PROTOCOL_CHOICES` (the aliases and the named combinations), the shared constants;
- `riskprep.metrics.evalset`: the `EvalSet` of a split, the samples a protocol scores, predictions
  aligned with them;
- `riskprep.metrics.rasters`: VAD's and UniAD's collision rasters and the 32-cell ego footprint;
- `riskprep.metrics.polygons`: SparseDrive's polygon collision;
- `riskprep.metrics.collisions`: a protocol's obstacles and collisions of a sample, per-step L2 and
  counted collisions;
- `riskprep.metrics.curb`: the curb rate;
- `riskprep.metrics.aggregate`: per-step values to per-sample and per-split metrics (`score`);
- `riskprep.metrics.motion`: the ego along a plan and the agents along their boxes at 10 Hz;
- `riskprep.metrics.pdms`: the NAVSIM-style PDM score (``pdms``) and its sub-scores;
- `riskprep.metrics.tables`: many planners and protocols in one evaluation, its tables.

**A next protocol** that is no L2 / CR variant goes in a module of its own beside these (as the
PDM score did), scoring the predictions aligned by `riskprep.metrics.evalset.align_predictions`,
registered in `riskprep.metrics.protocols.PLAN_PROTOCOLS` and joining `riskprep.metrics.tables`
as a column group; an open-loop variant of L2 / CR is a new `ProtocolChoice` axis value instead.
"""

from __future__ import annotations

from riskprep.errors import PredictionError  # what every rule of the predictions raises
from riskprep.metrics.aggregate import (
    StepScores,
    aggregate,
    horizon_values,
    sample_scores,
    score,
    step_scores,
    with_avg,
)
from riskprep.metrics.collisions import (
    collisions,
    obstacles,
    per_step,
)
from riskprep.metrics.curb import (
    CURB_LATTICE,
    curb_flags,
    footprint_points,
)
from riskprep.metrics.evalset import (
    MAP_CHUNK,
    EvalSet,
    align_predictions,
    load_eval_set,
    offroad_cells,
    scored_rows,
)
from riskprep.metrics.motion import AgentTracks, EgoMotion, agent_tracks, ego_motion
from riskprep.metrics.pdms import (
    DEVIATIONS,
    SUBSCORES,
    PdmsSet,
    load_pdms_set,
    pdms_summary,
    pdms_table,
    reference_progress,
    sample_pdms,
)
from riskprep.metrics.polygons import (
    box_corners,
    polygon_hits,
    sparsedrive_headings,
)
from riskprep.metrics.protocols import (
    ALIASES,
    EGO_LENGTH,
    EGO_OFFSET,
    EGO_WIDTH,
    HORIZONS,
    NAME_PARTS,
    PDMS,
    PLAN_PROTOCOLS,
    PROTOCOL_CHOICES,
    PROTOCOLS,
    UNIAD_CLASSES,
    VAD_CLASSES,
    Aggregation,
    Collision,
    Obstacles,
    Protocol,
    ProtocolChoice,
    Samples,
    check_protocol,
    protocol_choice,
    samples_rule,
)
from riskprep.metrics.rasters import (
    FIRST_BIN,
    GRID,
    RES,
    fill_obstacles,
    footprint_cells,
    raster_hits,
)
from riskprep.metrics.tables import (
    H4,
    JSON_KEYS,
    MARKDOWN_HEADER,
    PER_SAMPLE_COLUMNS,
    Evaluation,
    evaluate_many,
    evaluate_predictions,
    format_markdown,
    format_privileged,
    format_result,
    json_rows,
    per_sample_table,
    planner_names,
)

__all__ = [
    "PredictionError",
    "AgentTracks",
    "EgoMotion",
    "agent_tracks",
    "ego_motion",
    "DEVIATIONS",
    "SUBSCORES",
    "PdmsSet",
    "load_pdms_set",
    "pdms_summary",
    "pdms_table",
    "reference_progress",
    "sample_pdms",
    "PDMS",
    "PLAN_PROTOCOLS",
    "check_protocol",
    "samples_rule",
    "HORIZONS",
    "EGO_LENGTH",
    "EGO_WIDTH",
    "EGO_OFFSET",
    "VAD_CLASSES",
    "UNIAD_CLASSES",
    "Aggregation",
    "Obstacles",
    "Collision",
    "Samples",
    "ProtocolChoice",
    "NAME_PARTS",
    "ALIASES",
    "PROTOCOL_CHOICES",
    "Protocol",
    "PROTOCOLS",
    "protocol_choice",
    "EvalSet",
    "offroad_cells",
    "MAP_CHUNK",
    "load_eval_set",
    "scored_rows",
    "align_predictions",
    "GRID",
    "RES",
    "FIRST_BIN",
    "footprint_cells",
    "fill_obstacles",
    "raster_hits",
    "box_corners",
    "sparsedrive_headings",
    "polygon_hits",
    "obstacles",
    "collisions",
    "per_step",
    "CURB_LATTICE",
    "footprint_points",
    "curb_flags",
    "with_avg",
    "aggregate",
    "StepScores",
    "step_scores",
    "sample_scores",
    "horizon_values",
    "score",
    "planner_names",
    "PER_SAMPLE_COLUMNS",
    "per_sample_table",
    "Evaluation",
    "evaluate_many",
    "evaluate_predictions",
    "H4",
    "format_result",
    "MARKDOWN_HEADER",
    "format_privileged",
    "format_markdown",
    "JSON_KEYS",
    "json_rows",
]
