"""The car's scene: a 3-D world with the road, τ_opt and each method's chassis and wheels.

Built by :func:`mjadapt.scenarios.car.scene` from the same chassis geometry and
Ackermann rule the MuJoCo model uses, so the drawn car is the simulated one. The
chassis pose (``body_pose``, MuJoCo's wxyz) arrives per step; the front wheels turn
by the applied steering of that row.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from mjadapt.geometry import quat_mul_xyzw, quat_rotate_xyzw, quat_yaw_xyzw, yaw_of_quat_xyzw
from mjadapt.scenarios.scene import Scene

ROAD_HALF_WIDTH = 1.75          # m, the road strip drawn around τ_opt's rear-axle path
STEER_DRAW_LIMIT = 1.4          # rad: a drawn steering angle is clipped here (tan stays finite)


class CarScene(Scene):
    """``chassis``: a :class:`mjadapt.scenarios.car.ChassisGeometry`; ``wheel_angles(phi)``:
    the (left, right) front-wheel angles for bicycle steering angles ``phi`` (arrays)."""

    world_view = "3D"
    world_name = "world (m): road, chassis, wheels"
    trajectory_plane = ("x", "y")
    projection_3d = ("x", "y", "sin_theta")

    def __init__(self, chassis: Any, wheel_angles: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]):
        super().__init__("car")
        self.chassis = chassis
        self.wheel_angles = wheel_angles

    def log_world_reference(self, rec, reference: np.ndarray) -> None:
        rr, X = rec.rr, reference
        xy = np.concatenate([X[:, :2], np.zeros((len(X), 1))], axis=1)
        rec.log_static("world/road", rr.LineStrips3D([xy - [0, 0, 0.01]], colors=[[90, 90, 90, 255]],
                                                     radii=[ROAD_HALF_WIDTH]))
        rec.log_static("world/reference", rr.LineStrips3D([xy], colors=[rec.rgba("reference")], radii=[0.05]))

    def send_world(self, rec, method: str, rows) -> None:
        if not rows.pose_steps:
            return
        rr, e, ch = rec.rr, rec.entity(method), self.chassis
        k = len(rows.pose_steps)
        Q = np.asarray(rows.pose_quat)
        Q = Q / np.linalg.norm(Q, axis=1, keepdims=True)
        pos = np.asarray(rows.pose_pos)
        rec.send(f"world/{e}/chassis", rows.pose_steps,
                 rr.Boxes3D.columns(half_sizes=np.tile(ch.half_sizes, (k, 1)),
                                    centers=pos + quat_rotate_xyzw(Q, ch.offset), quaternions=Q,
                                    colors=np.tile(rec.rgba(method), (k, 1))))
        # wheels: rear with the chassis, front turned by the applied steering of that row
        steer = dict(zip(rows.action_steps, (float(a[0]) for a in rows.actions)))
        phi = np.array([steer.get(s, 0.0) for s in rows.pose_steps])
        left, right = self.wheel_angles(np.clip(phi, -STEER_DRAW_LIMIT, STEER_DRAW_LIMIT))
        centers, quats = [], []
        for j, ang in enumerate((np.zeros(k), np.zeros(k), left, right)):
            quats.append(quat_mul_xyzw(Q, quat_yaw_xyzw(ang)))
            centers.append(pos + quat_rotate_xyzw(Q, ch.wheels[j]))
        C = np.stack(centers, axis=1).reshape(-1, 3)
        W = np.stack(quats, axis=1).reshape(-1, 4)
        rec.send(f"world/{e}/wheels", rows.pose_steps,
                 rr.Boxes3D.columns(half_sizes=np.tile(ch.wheel_half, (4 * k, 1)), centers=C,
                                    quaternions=W, colors=np.tile([25, 25, 25, 255], (4 * k, 1))
                                    ).partition([4] * k))

    def log_paths(self, rec, method: str, rows) -> None:
        if len(rows.poses) < 2:
            return
        P = np.asarray(rows.poses).copy()
        P[:, 2] = 0.02
        rec.log_static(f"world/{rec.entity(method)}/path",
                       rec.rr.LineStrips3D([P], colors=[rec.rgba(method)], radii=[0.04]))

    def draw_world(self, ax, view) -> None:
        road = view.strips("world/road").get(None)
        if road and len(road[0]) >= 2:   # the strip's radius is the road's half width
            c = road[0][:, :2]
            tang = np.gradient(c, axis=0)
            nrm = np.stack([-tang[:, 1], tang[:, 0]], axis=1) / np.maximum(np.linalg.norm(tang, axis=1), 1e-12)[:, None]
            outline = np.concatenate([c + ROAD_HALF_WIDTH * nrm, (c - ROAD_HALF_WIDTH * nrm)[::-1]])
            ax.fill(outline[:, 0], outline[:, 1], fc="0.85", ec="0.6", lw=0.8, zorder=0, label="road")
        ref = view.strips("world/reference").get(None)
        if ref:
            ax.plot(ref[0][:, 0], ref[0][:, 1], **{**view.reference_style, "zorder": 2})
        for m in view.methods:
            e = view.entity[m]
            p = view.strips(f"world/{e}/path").get(None)
            if p:
                ax.plot(p[0][:, 0], p[0][:, 1], color=view.color(m), lw=view.width[m], label=m, zorder=3)
            boxes = view.boxes(f"world/{e}/chassis")
            for t in view.snapshots:
                b = boxes.get(t)
                if b is None or "quaternions" not in b:
                    continue
                (cx, cy, _), (hx, hy, _) = b["centers"][0], b["half_sizes"][0]
                yaw = float(yaw_of_quat_xyzw(b["quaternions"][0]))
                R = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
                corners = np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy]]) @ R.T + [cx, cy]
                ax.fill(corners[:, 0], corners[:, 1], fc=(*view.color(m), 0.08), ec=view.color(m), lw=0.8, zorder=4)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title("world (m): road, τ_opt, rear-axle paths, chassis at " +
                     ", ".join(map(str, view.snapshots)), fontsize=9)
