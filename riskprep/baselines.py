"""Reference planners from cache arrays only: ``riskprep baselines``.

Every baseline maps the samples of a split to (N, 6, 2) float64 trajectories in the planning frame
(current LIDAR_TOP: x right, y forward, metres; waypoints at the 6 future keyframes, 0.5 s apart,
the current lidar origin at (0, 0)), written as an eval-plan predictions file
(`riskprep.predictions.write_predictions`) ``DIR/<name>.parquet`` covering every sample of the
split.

Kinematic baselines read ``ego_hist`` (`riskprep.schema.EGO_FEATURES`) only: past poses, no CAN
bus. Its velocity ``(vx, vy)`` at the current frame is the last pose difference (the lidar origin's
displacement from the previous keyframe divided by their timestamp difference).

=====================  ===========================================================================
name                   trajectory
=====================  ===========================================================================
``go_straight``        along +y at the current speed ``|(vx, vy)|`` of the last history frame:
                       waypoint k at ``(0, v * 0.5 k)``.
``constant_velocity``  the last history frame's velocity vector held: ``(vx t, vy t)``.
``ctrv``               constant turn rate and velocity: yaw rate ``omega`` = wrapped heading
                       difference (cos/sin) of the last two history frames / 0.5 s; the last
                       velocity is the chord of an arc turning by ``omega dt``, so the speed along
                       the arc is ``|v| (omega dt / 2) / sin(omega dt / 2)`` and the current
                       direction of motion the chord's rotated by ``omega dt / 2`` (exact for any
                       point of a body on a circle: the lidar origin need not move along the
                       vehicle heading); integrated exactly along the circle from the origin;
                       ``constant_velocity`` where ``|omega| < 1e-3`` rad/s.
``ego_mlp``            scikit-learn ``MLPRegressor`` (standardized inputs and targets, fixed
                       ``random_state=seed``, L-BFGS, one thread) on the flattened ego history
                       (positions, cos/sin, velocities of every history frame), trained on the
                       train split's samples with a complete future to predict the 12 future
                       coordinates as ``constant_velocity`` plus a learned residual (fitting the
                       coordinates themselves extrapolates badly from a few hundred samples).
                       ``use_command`` adds the one-hot command, which is computed from the GT
                       future (privileged).
``gt``                 ``ego_fut[:, :2]`` as stored (the last valid step repeated where the mask is
                       0): the zero reference (privileged).
``oracle_candidate``   the cache candidate with the lowest 3 s error (argmin of ``cand_err[:, 2]``,
                       the first on ties): the best the candidate set allows (privileged).
=====================  ===========================================================================
"""

from __future__ import annotations

import sys
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from riskprep.errors import InputError
from riskprep.geometry import wrap_angle
from riskprep.predictions import STEPS, write_predictions
from riskprep.store.reader import RiskCache

DT = 0.5
"""Keyframe interval (s) of nuScenes and of the predictions format."""
MIN_YAW_RATE = 1e-3
"""|omega| (rad/s) below which ``ctrv`` is ``constant_velocity``."""
FIELDS = ("ego_hist", "ego_fut", "ego_fut_mask", "command", "candidates", "cand_err")
"""The cache arrays any baseline reads."""


def future_times(steps: int = STEPS, dt: float = DT) -> np.ndarray:
    """(steps,) times of the future waypoints: dt, 2 dt, ..."""
    return dt * np.arange(1, steps + 1, dtype=np.float64)


def _check_hist(ego_hist: np.ndarray, frames: int = 1) -> np.ndarray:
    h = np.asarray(ego_hist, dtype=np.float64)
    if h.ndim != 3 or h.shape[2] != 6 or h.shape[1] < frames:
        raise InputError(
            f"ego_hist must be (N, T_h >= {frames}, 6) x, y, cos, sin, vx, vy; got {h.shape}"
        )
    return h


def go_straight_paths(ego_hist: np.ndarray, steps: int = STEPS, dt: float = DT) -> np.ndarray:
    """(N, steps, 2): along +y at the speed of the last history frame's velocity."""
    h = _check_hist(ego_hist)
    speed = np.hypot(h[:, -1, 4], h[:, -1, 5])
    out = np.zeros((len(h), steps, 2))
    out[..., 1] = speed[:, None] * future_times(steps, dt)
    return out


def constant_velocity_paths(ego_hist: np.ndarray, steps: int = STEPS, dt: float = DT) -> np.ndarray:
    """(N, steps, 2): the last history frame's velocity vector held."""
    h = _check_hist(ego_hist)
    return h[:, -1, None, 4:6] * future_times(steps, dt)[None, :, None]


def ctrv_paths(
    ego_hist: np.ndarray,
    steps: int = STEPS,
    dt: float = DT,
    min_yaw_rate: float = MIN_YAW_RATE,
) -> np.ndarray:
    """(N, steps, 2): constant turn rate and velocity from the last two history frames (see the
    module docstring)."""
    h = _check_hist(ego_hist, frames=2)
    yaw = np.arctan2(h[:, -2:, 3], h[:, -2:, 2])
    turn = wrap_angle(yaw[:, 1] - yaw[:, 0])  # heading change over the last interval
    omega = turn / dt
    v = h[:, -1, 4:6]
    chord_speed = np.hypot(v[:, 0], v[:, 1])
    turning = np.abs(omega) >= min_yaw_rate
    half = np.where(turning, turn / 2, 1.0)  # 1.0: any nonzero value where not turning
    speed = chord_speed * half / np.sin(half)
    phi0 = np.arctan2(v[:, 1], v[:, 0]) + np.where(turning, turn / 2, 0.0)
    w = np.where(turning, omega, 1.0)
    t = future_times(steps, dt)[None, :]
    radius = (speed / w)[:, None]
    p0 = phi0[:, None]
    arc = np.stack(
        [
            radius * (np.sin(p0 + w[:, None] * t) - np.sin(p0)),
            radius * (np.cos(p0) - np.cos(p0 + w[:, None] * t)),
        ],
        axis=-1,
    )
    return np.where(turning[:, None, None], arc, constant_velocity_paths(h, steps, dt))


# ------------------------------------------------------------------------------------ registry


@dataclass
class BaselineContext:
    """What a baseline may read: the cache, the evaluated rows, the training rows, options.

    Attributes:
        cache: the opened cache.
        rows: (N,) ascending cache rows to predict.
        train_rows: (M,) ascending cache rows a learned baseline may train on.
        seed: random seed of learned baselines.
        use_command: whether ``ego_mlp`` reads the (GT-derived) command.
        dt: keyframe interval (s).
    """

    cache: RiskCache
    rows: np.ndarray
    train_rows: np.ndarray
    seed: int = 0
    use_command: bool = False
    dt: float = DT
    _read: dict[tuple[str, str], np.ndarray] = field(default_factory=dict, repr=False)

    def array(self, name: str, which: str = "eval") -> np.ndarray:
        """Cache array ``name`` of the evaluated rows (``which="eval"``) or of the training rows
        (``"train"``), read once."""
        key = (name, which)
        if key not in self._read:
            rows = self.rows if which == "eval" else self.train_rows
            self._read[key] = self.cache.read_rows(rows, (name,))[name]
        return self._read[key]


def go_straight(ctx: BaselineContext) -> np.ndarray:
    return go_straight_paths(ctx.array("ego_hist"), dt=ctx.dt)


def constant_velocity(ctx: BaselineContext) -> np.ndarray:
    return constant_velocity_paths(ctx.array("ego_hist"), dt=ctx.dt)


def ctrv(ctx: BaselineContext) -> np.ndarray:
    return ctrv_paths(ctx.array("ego_hist"), dt=ctx.dt)


MLP_HIDDEN = (16,)
"""Hidden layer sizes of ``ego_mlp``."""
MLP_ALPHA = 10.0
"""L2 penalty of ``ego_mlp`` (on standardized inputs and targets: a strong prior towards the
constant-velocity residual's mean)."""


def ego_features(ego_hist: np.ndarray, command: np.ndarray | None = None) -> np.ndarray:
    """(N, T_h * 6 [+ 3]) float64: the flattened ego history [and the one-hot command]."""
    h = _check_hist(ego_hist)
    x = h.reshape(len(h), -1)
    if command is not None:
        x = np.concatenate([x, np.eye(3)[np.asarray(command, dtype=np.int64)]], axis=1)
    return x


def ego_mlp(ctx: BaselineContext) -> np.ndarray:
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.neural_network import MLPRegressor
    from sklearn.preprocessing import StandardScaler
    from threadpoolctl import threadpool_limits

    full = ctx.array("ego_fut_mask", "train").astype(bool).all(axis=1)
    if not full.any():
        raise InputError(
            f"ego_mlp: none of the {len(ctx.train_rows)} training samples has a complete future"
        )
    cmd = ctx.use_command
    x_train = ego_features(
        ctx.array("ego_hist", "train"), ctx.array("command", "train") if cmd else None
    )[full]
    n = int(full.sum())
    # the target: the GT future minus the constant-velocity extrapolation
    base_train = constant_velocity_paths(ctx.array("ego_hist", "train")[full], dt=ctx.dt)
    y_train = ctx.array("ego_fut", "train")[full, :, :2].reshape(n, -1) - base_train.reshape(n, -1)
    x_eval = ego_features(ctx.array("ego_hist"), ctx.array("command") if cmd else None)
    base_eval = constant_velocity_paths(ctx.array("ego_hist"), dt=ctx.dt).reshape(len(x_eval), -1)
    y_mean, y_std = y_train.mean(axis=0), y_train.std(axis=0)
    y_std = np.where(y_std > 1e-6, y_std, 1.0)
    # One thread: a multi-threaded BLAS need not add up in the same order twice, and two runs must
    # write byte-identical predictions.
    with warnings.catch_warnings(), threadpool_limits(1):
        warnings.simplefilter("ignore", ConvergenceWarning)
        scaler = StandardScaler().fit(x_train)
        mlp = MLPRegressor(
            hidden_layer_sizes=MLP_HIDDEN,
            solver="lbfgs",
            alpha=MLP_ALPHA,
            max_iter=2000,
            random_state=ctx.seed,
        ).fit(scaler.transform(x_train), (y_train - y_mean) / y_std)
        residual = mlp.predict(scaler.transform(x_eval)).reshape(len(x_eval), -1)
    pred = base_eval + residual * y_std + y_mean
    return pred.reshape(len(x_eval), STEPS, 2)


def gt(ctx: BaselineContext) -> np.ndarray:
    return ctx.array("ego_fut")[:, :, :2].astype(np.float64)


def oracle_candidate(ctx: BaselineContext) -> np.ndarray:
    best = np.argmin(ctx.array("cand_err")[:, :, 2], axis=1)
    cand = ctx.array("candidates")
    return cand[np.arange(len(cand)), best, :, :2].astype(np.float64)


BASELINES: dict[str, Callable[[BaselineContext], np.ndarray]] = {
    "go_straight": go_straight,
    "constant_velocity": constant_velocity,
    "ctrv": ctrv,
    "ego_mlp": ego_mlp,
    "gt": gt,
    "oracle_candidate": oracle_candidate,
}
"""Name -> function of a `BaselineContext` returning (N, 6, 2) float64 trajectories."""


def baseline_inputs(name: str, use_command: bool = False) -> tuple[list[str], bool]:
    """(the inputs ``name`` reads, whether any of them is privileged: derived from the GT)."""
    inputs = {
        "go_straight": ["ego_hist[-1] vx, vy (speed)"],
        "constant_velocity": ["ego_hist[-1] vx, vy"],
        "ctrv": ["ego_hist[-2:] cos, sin (yaw rate)", "ego_hist[-1] vx, vy"],
        "ego_mlp": ["ego_hist (every frame and feature)", "train split ego_fut, ego_fut_mask"]
        + (["command (from the GT future)"] if use_command else []),
        "gt": ["ego_fut (GT)"],
        "oracle_candidate": ["candidates", "cand_err (distance to the GT)"],
    }[name]
    privileged = name in ("gt", "oracle_candidate") or (name == "ego_mlp" and use_command)
    return inputs, privileged


def _rows(cache: RiskCache, split: str, what: str) -> np.ndarray:
    rows = cache.select(split=None if split == "all" else split)
    if len(rows) == 0:
        splits = sorted(set(cache.columns["split"].tolist()))
        raise InputError(
            f"{cache.url}: no samples in {what} {split!r} (splits: {', '.join(splits)}, all)"
        )
    return rows


def _names(names: Sequence[str] | None) -> list[str]:
    names = list(BASELINES) if names is None else list(names)
    unknown = [n for n in names if n not in BASELINES]
    if unknown or not names:
        raise InputError(
            f"unknown baseline(s) {', '.join(map(repr, unknown)) or '(none given)'}; "
            f"known: {', '.join(BASELINES)}"
        )
    return names


def baseline_context(
    cache: str | Path | RiskCache,
    split: str = "val",
    train_split: str | None = "train",
    seed: int = 0,
    use_command: bool = False,
) -> BaselineContext:
    """The `BaselineContext` of every sample of ``split`` (``"all"``: every sample), training
    learned baselines on ``train_split`` (None: no learned baseline will run).

    Raises:
        InputError: an empty split (naming it), a cache whose future is not the predictions
            format's 6 steps.
    """
    if not isinstance(cache, RiskCache):
        cache = RiskCache(cache, fields=FIELDS)
    steps = cache.spec.time.future
    if steps != STEPS:
        raise InputError(f"{cache.url}: {steps} future steps; the predictions format has {STEPS}")
    rows = _rows(cache, split, "split")
    train_rows = rows[:0] if train_split is None else _rows(cache, train_split, "train split")
    return BaselineContext(
        cache,
        rows,
        train_rows,
        seed=seed,
        use_command=use_command,
        dt=float(cache.spec.time.keyframe_interval),
    )


def baseline_paths(ctx: BaselineContext, name: str) -> np.ndarray:
    """(N, 6, 2) float64 trajectories of baseline ``name`` for the rows of ``ctx``, checked."""
    paths = np.asarray(BASELINES[_names([name])[0]](ctx), dtype=np.float64)
    if paths.shape != (len(ctx.rows), STEPS, 2) or not np.isfinite(paths).all():
        raise RuntimeError(f"baseline {name}: {paths.shape} trajectories or non-finite values")
    return paths


def run_baselines(
    cache: str | Path | RiskCache,
    out: str | Path,
    split: str = "val",
    train_split: str = "train",
    seed: int = 0,
    names: Sequence[str] | None = None,
    use_command: bool = False,
    progress: bool = True,
) -> dict[str, Any]:
    """Write ``out/<name>.parquet`` for each baseline of ``names`` (default all of `BASELINES`)
    over every sample of ``split`` (``"all"``: every sample).

    Returns:
        a JSON-ready summary: cache, split, train_split, seed, use_command, n_samples, and per
        baseline its file, count, inputs and whether it uses privileged (GT-derived) inputs.

    Raises:
        InputError: an unknown baseline name, an empty split (naming it), or no training sample
            with a complete future for ``ego_mlp``.
    """
    names = _names(names)
    ctx = baseline_context(
        cache, split, train_split if "ego_mlp" in names else None, seed, use_command
    )
    rows = ctx.rows
    tokens = ctx.cache.columns["token"][rows].tolist()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    summary: dict[str, Any] = {
        "cache": ctx.cache.url,
        "split": split,
        "train_split": train_split if "ego_mlp" in names else None,
        "seed": seed,
        "use_command": use_command,
        "n_samples": len(rows),
        "baselines": {},
    }
    for name in names:
        start = time.perf_counter()
        paths = baseline_paths(ctx, name)
        path = write_predictions(out / f"{name}.parquet", dict(zip(tokens, paths, strict=True)))
        inputs, privileged = baseline_inputs(name, use_command)
        summary["baselines"][name] = {
            "file": str(path),
            "n": len(tokens),
            "inputs": inputs,
            "privileged": privileged,
        }
        if progress:
            print(
                f"baselines: {name}: {len(tokens)} samples of {split} -> {path} "
                f"({time.perf_counter() - start:.1f} s)",
                file=sys.stderr,
            )
    return summary
