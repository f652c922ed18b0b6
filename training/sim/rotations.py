"""Vectorized quaternion helpers (w, x, y, z), MuJoCo's convention."""

from __future__ import annotations

import numpy as np


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def quat_from_axis_angle(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    half = 0.5 * np.asarray(angle, dtype=np.float64)[..., None]
    return np.concatenate([np.cos(half), np.sin(half) * axis], axis=-1)


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors v (..., 3) by unit quaternions q (..., 4)."""
    w, xyz = q[..., :1], q[..., 1:]
    t = 2.0 * np.cross(xyz, v)
    return v + w * t + np.cross(xyz, t)


def rotate_free_pose(qpos: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """Copy of free-joint poses (..., nq) rotated about the world origin by `rot` (..., 4): base position and
    orientation turn, joint angles stay. Ground planes pass through the origin, so this carries a pose onto a tilt."""
    out = np.array(qpos, dtype=np.float64)
    out[..., :3] = quat_rotate(rot, out[..., :3])
    out[..., 3:7] = quat_mul(rot, out[..., 3:7])
    return out


def random_quat(rng: np.random.Generator, n: int) -> np.ndarray:
    """Uniformly distributed unit quaternions."""
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def random_small_rotation(rng: np.random.Generator, n: int, max_angle: float) -> np.ndarray:
    axis = rng.normal(size=(n, 3))
    return quat_from_axis_angle(axis, rng.uniform(0, max_angle, n))


def slope_quat(slope_rad: np.ndarray, heading_rad: np.ndarray) -> np.ndarray:
    """Rotation that tilts the ground by `slope_rad` about a horizontal axis perpendicular to `heading_rad`,
    so the ground rises along the heading direction."""
    axis = np.stack([-np.sin(heading_rad), np.cos(heading_rad), np.zeros_like(heading_rad)], -1)
    return quat_from_axis_angle(axis, -np.asarray(slope_rad))
