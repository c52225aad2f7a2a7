"""Rigid-body and polyline geometry on numpy arrays, shared by the physics and the drawings.

Quaternions come in two orders here, named in every function: ``wxyz`` is MuJoCo's
(``qpos`` of a free joint, ``xquat``), ``xyzw`` is Rerun's (``Boxes3D`` quaternions).
The scalar helpers use :mod:`math` on purpose: the car's physics state is built with
them, and numpy's vectorised ``sin``/``tan`` may differ from libm in the last bit.
"""

from __future__ import annotations

import math

import numpy as np


def quat_yaw_wxyz(theta: float) -> np.ndarray:
    """The unit quaternion, wxyz (MuJoCo), of a rotation by ``theta`` rad about z."""
    return np.array([math.cos(theta / 2), 0.0, 0.0, math.sin(theta / 2)])


def rotate_z(v: np.ndarray, theta: float) -> np.ndarray:
    """The 3-vector ``v`` rotated by ``theta`` rad about z."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])


def quat_wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    """A quaternion (4,) from MuJoCo's wxyz order into Rerun's xyzw order."""
    w, x, y, z = np.asarray(q, dtype=float).reshape(4)
    return np.array([x, y, z, w])


def quat_yaw_xyzw(angles: np.ndarray) -> np.ndarray:
    """Unit quaternions (k, 4), xyzw (Rerun), of rotations by ``angles`` (k,) rad about z."""
    angles = np.asarray(angles, dtype=float)
    zero = np.zeros(len(angles))
    return np.stack([zero, zero, np.sin(angles / 2), np.cos(angles / 2)], axis=1)


def quat_mul_xyzw(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton products a ⊗ b of quaternion batches (k, 4), xyzw (Rerun)."""
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz], axis=-1)


def quat_rotate_xyzw(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The vector ``v`` (3,) rotated by each unit quaternion of ``q`` (k, 4), xyzw (Rerun)."""
    u, w = q[:, :3], q[:, 3:4]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def yaw_of_quat_xyzw(q: np.ndarray) -> np.ndarray:
    """Heading (rad) about z of unit quaternions (..., 4), xyzw (Rerun)."""
    x, y, z, w = np.moveaxis(np.asarray(q, dtype=float), -1, 0)
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def distance_to_polyline(points: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """Euclidean distance of each point (N, d) to the polyline through ``vertices`` (K, d):
    the path error, which ignores where along the path a point is (unlike time-indexed tracking)."""
    points = np.asarray(points, dtype=float)
    vertices = np.asarray(vertices, dtype=float)
    if len(vertices) == 1:
        return np.linalg.norm(points - vertices[0], axis=1)
    a, b = vertices[:-1], vertices[1:]
    ab = b - a
    den = np.maximum((ab ** 2).sum(1), 1e-300)
    t = np.clip(((points[:, None, :] - a[None]) * ab[None]).sum(2) / den[None], 0.0, 1.0)
    nearest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(points[:, None, :] - nearest, axis=2).min(1)
