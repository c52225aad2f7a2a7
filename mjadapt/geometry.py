"""Rigid-body and polyline geometry on numpy arrays, shared by the physics and the drawings.

Quaternions come in two orders here, named in every function: ``wxyz`` is MuJoCo's
(``qpos`` of a free joint, ``xquat``), ``xyzw`` is Rerun's (``Boxes3D`` quaternions).
The scalar helpers use :mod:`math` on purpose: the car's physics state is built with
them, and numpy's vectorised ``sin``/``tan`` may differ from libm in the last bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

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


@dataclass(frozen=True)
class Projection:
    """Nearest points of a batch of points on a :class:`Polyline`."""

    segment: np.ndarray     # (N,) index i of the segment [v_i, v_{i+1}] holding the nearest point
    fraction: np.ndarray    # (N,) where on it, in [0, 1]
    nearest: np.ndarray     # (N, d) the nearest points
    arc: np.ndarray         # (N,) their arc length from the first vertex
    distance: np.ndarray    # (N,) Euclidean distance point -> nearest point


class Polyline:
    """A polyline through ``vertices`` (K, d) with its arc lengths: the nearest point of each
    of a batch of points, with its segment and arc length (the path objective's geometry).

    Exact, but searched only on the segments that can hold a nearest point: with c the
    batch's centroid, d_c its distance to the path and r = max_b |p_b - c|, every point's
    nearest point lies within d_c + 2r of c, so only segments with an end within
    d_c + 2r + (longest segment) of c are scored (tau_opt's 500 segments -> a few dozen for a
    batch of candidates of one step)."""

    def __init__(self, vertices: np.ndarray):
        v = np.asarray(vertices, dtype=float)
        if v.ndim != 2 or len(v) < 2:
            raise ValueError(f"a polyline needs (K >= 2, d) vertices, got shape {v.shape}")
        self.vertices = v
        self.start, self.step = v[:-1], np.diff(v, axis=0)
        self.length2 = (self.step ** 2).sum(1)
        self.length = np.sqrt(self.length2)
        self.arc = np.concatenate([[0.0], np.cumsum(self.length)])   # at each vertex
        self.longest = float(self.length.max())
        self.direction = self.step / np.maximum(self.length, 1e-300)[:, None]   # unit tangents
        self._den = np.maximum(self.length2, 1e-300)

    def _nearest_on(self, points: np.ndarray, segments: np.ndarray):
        """(segment, fraction, distance) of each point's nearest point among ``segments``."""
        a, ab, den = self.start[segments], self.step[segments], self._den[segments]
        diff = [points[:, j, None] - a[None, :, j] for j in range(points.shape[1])]   # (N, K) each
        t = sum(dj * ab[None, :, j] for j, dj in enumerate(diff)) / den[None]
        np.clip(t, 0.0, 1.0, out=t)
        d2 = sum((dj - t * ab[None, :, j]) ** 2 for j, dj in enumerate(diff))
        k = np.argmin(d2, axis=1)
        rows = np.arange(len(points))
        return segments[k], t[rows, k], np.sqrt(d2[rows, k])

    def project(self, points: np.ndarray) -> Projection:
        """The nearest point on the polyline of each point (N, d); see the class doc."""
        p = np.atleast_2d(np.asarray(points, dtype=float))
        c = p.mean(0, keepdims=True)
        _, _, (dc,) = self._nearest_on(c, np.arange(len(self.start)))
        spread = float(np.sqrt(((p - c) ** 2).sum(1).max()))
        radius = dc + 2.0 * spread + self.longest
        near = ((self.vertices - c) ** 2).sum(1) <= radius ** 2 * (1 + 1e-9) + 1e-300
        candidates = np.flatnonzero(near[:-1] | near[1:])
        seg, frac, dist = self._nearest_on(p, candidates)
        nearest = self.start[seg] + frac[:, None] * self.step[seg]
        return Projection(seg, frac, nearest, self.arc[seg] + frac * self.length[seg], dist)
