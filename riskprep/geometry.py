"""Frames and rigid transforms, pure numpy.

Quaternions are nuScenes-ordered ``[w, x, y, z]``. A `Frame` maps global coordinates into a
sensor frame: ``p_sensor = R @ p_global + t``. The planning frame of a sample is its LIDAR_TOP
keyframe frame (x right, y forward, z up), built from the sample's own ego pose and calibration
exactly as nuscenes-devkit's ``get_sample_data`` does (translate by -t, rotate by the inverse).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices of unit quaternions ``[w, x, y, z]``: (..., 4) -> (..., 3, 3).

    Quaternions are normalized first, as pyquaternion does.
    """
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    r = np.empty(q.shape[:-1] + (3, 3), dtype=np.float64)
    r[..., 0, 0] = 1 - 2 * (y * y + z * z)
    r[..., 0, 1] = 2 * (x * y - w * z)
    r[..., 0, 2] = 2 * (x * z + w * y)
    r[..., 1, 0] = 2 * (x * y + w * z)
    r[..., 1, 1] = 1 - 2 * (x * x + z * z)
    r[..., 1, 2] = 2 * (y * z - w * x)
    r[..., 2, 0] = 2 * (x * z - w * y)
    r[..., 2, 1] = 2 * (y * z + w * x)
    r[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def yaw_of(r: np.ndarray) -> np.ndarray:
    """Yaw (rad, CCW from +x) of rotation matrices (..., 3, 3): heading of the rotated x axis."""
    return np.arctan2(r[..., 1, 0], r[..., 0, 0])


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


@dataclass(frozen=True)
class Frame:
    """A rigid transform from the global frame into a local frame: ``p_local = R @ p + t``.

    Attributes:
        rotation: (3, 3) float64.
        translation: (3,) float64 metres.
    """

    rotation: np.ndarray
    translation: np.ndarray

    def points(self, p: np.ndarray) -> np.ndarray:
        """Transform global points (..., 3) into this frame."""
        return np.asarray(p, dtype=np.float64) @ self.rotation.T + self.translation

    def points_xy(self, xy: np.ndarray, z: float = 0.0) -> np.ndarray:
        """Transform global ground points (..., 2) at height ``z`` and keep local (x, y)."""
        xy = np.asarray(xy, dtype=np.float64)
        r = self.rotation
        out = xy @ r[:2, :2].T + (r[:2, 2] * z + self.translation[:2])
        return out

    def vectors(self, v: np.ndarray) -> np.ndarray:
        """Rotate global free vectors (..., 3) (velocities) into this frame; no translation."""
        return np.asarray(v, dtype=np.float64) @ self.rotation.T

    def yaws(self, q: np.ndarray) -> np.ndarray:
        """Yaw in this frame of global orientations given as quaternions (..., 4)."""
        return yaw_of(self.rotation @ quat_to_matrix(q))

    def axis_yaws(self, axes: np.ndarray) -> np.ndarray:
        """Yaw in this frame of global heading axes (..., 3) (the first column of an orientation's
        rotation matrix): the same value as `yaws` of that orientation, without building
        matrices."""
        r = self.rotation
        return np.arctan2(axes @ r[1], axes @ r[0])

    def inverse(self) -> Frame:
        """The transform from this frame back to global."""
        rt = self.rotation.T
        return Frame(rt, -rt @ self.translation)


def sensor_frame(
    ego_t: np.ndarray, ego_q: np.ndarray, cal_t: np.ndarray, cal_q: np.ndarray
) -> Frame:
    """Global -> sensor frame from an ego pose (ego -> global) and a calibration (sensor -> ego).

    ``p_sensor = R_cal^T (R_ego^T (p - t_ego) - t_cal)``.
    """
    r_ego = quat_to_matrix(ego_q)
    r_cal = quat_to_matrix(cal_q)
    rot = r_cal.T @ r_ego.T
    trans = -r_cal.T @ (r_ego.T @ np.asarray(ego_t, np.float64) + np.asarray(cal_t, np.float64))
    return Frame(rot, trans)


def lidar_origin_global(ego_t: np.ndarray, ego_q: np.ndarray, cal_t: np.ndarray) -> np.ndarray:
    """Global position (..., 3) of the lidar origin: ``t_ego + R_ego @ t_cal`` (broadcasts)."""
    r = quat_to_matrix(ego_q)
    return np.asarray(ego_t, np.float64) + np.einsum(
        "...ij,...j->...i", r, np.asarray(cal_t, np.float64)
    )


def box_corners_xy(
    center: np.ndarray, length: np.ndarray, width: np.ndarray, yaw: np.ndarray
) -> np.ndarray:
    """Corners of oriented rectangles: (N, 2), (N,), (N,), (N,) -> (N, 4, 2).

    Length runs along the heading. Corner order: front-left, front-right, rear-right, rear-left
    (counter-clockwise when viewed with x right and y up is not guaranteed; the order is cyclic).
    """
    center = np.asarray(center, np.float64).reshape(-1, 2)
    hl = 0.5 * np.asarray(length, np.float64).reshape(-1)
    hw = 0.5 * np.asarray(width, np.float64).reshape(-1)
    c, s = np.cos(yaw).reshape(-1), np.sin(yaw).reshape(-1)
    local = np.stack(
        [
            np.stack([hl, hw], -1),
            np.stack([hl, -hw], -1),
            np.stack([-hl, -hw], -1),
            np.stack([-hl, hw], -1),
        ],
        axis=1,
    )  # (N, 4, 2) in the box frame (u forward, v left)
    x = local[..., 0] * c[:, None] - local[..., 1] * s[:, None]
    y = local[..., 0] * s[:, None] + local[..., 1] * c[:, None]
    return np.stack([x, y], -1) + center[:, None, :]
