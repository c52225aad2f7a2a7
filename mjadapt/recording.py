"""Rerun recordings of episodes: one stream per run, one default blueprint, inspect.

Conventions (DESIGN.md §5, rerun-sdk 0.41):

* One ``rr.RecordingStream(application_id="mjadapt", recording_id=...)`` per run,
  never the global stream. It writes into a hidden temp file next to ``path``
  (``.<name>.<id>.tmp``) that ``close()`` moves atomically onto ``path``, so a
  file at ``path`` is always complete (footer + manifest written).
* Exactly one blueprint, passed as ``default_blueprint`` to ``save``.
* Timelines ``step`` (sequence) and ``sim_time`` (duration, ``step * dt`` s).
* Entities::

    meta                                  static TextDocument (JSON run config + step counts)
    metrics                               static TextDocument (JSON, the whole metrics.json)
    series/state/<i>/<method|reference>   Scalars
    series/action/<method>                Scalars (m values per row when m > 1)
    series/error/<method>                 Scalars, ‖τ_opt(t) − s_t‖₂
    series/solve_ms/<method>              Scalars (only steps that report a solve time)
    series/gap/<method>, series/gap/safe/<method>   cruise: gap and D_safe
    series/extra/<key>/<method>           any other ``extras`` key
    world/reference                       static LineStrips3D of τ_opt (3-D coordinates, below)
    world/<method>/state                  Points3D
    world/<method>/path                   static LineStrips3D, the full path (logged at close)
    world/<method>/state_set              Ellipsoids3D over ``ellipsoid_indices``
    world/<method>/reach_set              Ellipsoids3D over ``ellipsoid_indices``, centred on τ_opt(t+1)
    world/<method>/car                    Boxes3D, MuJoCo chassis pose (``body_pose``)
    plane/reference, plane/<method>/{state,path,state_set,reach_set}
                                          2-D counterparts over ``planar_indices``: LineStrips2D /
                                          Points2D; the ellipses are the exact projections (2×2
                                          sub-block of the shape matrix) drawn as closed strips.
                                          The second planar coordinate is stored NEGATED because
                                          Rerun's 2-D view has y pointing down (rerun issue #1387).
    road/<method>/{lead,ego,safe}         cruise: both cars as Boxes2D in the lead car's frame
                                          (lead at x = 0, one lane per method), D_safe marker.

  The 3-D coordinates are the state coordinates ``ellipsoid_indices``; without them
  the two ``planar_indices`` with z = 0.
* Per-step data is buffered and sent with ``send_columns`` in blocks (and the path
  strips once, at close), so logging costs a few µs per ``log_step`` call.
* Ellipsoid convention: ``(center, S)`` means ``{x : (x − c)ᵀ S⁻¹ (x − c) ≤ 1}``.
  A step of a method without a set after one with a set logs an empty batch so the
  viewer does not keep showing a stale ellipsoid.
"""

from __future__ import annotations

import colorsys
import contextlib
import hashlib
import json
import os
import signal
import threading
import uuid
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "METHOD_COLORS",
    "CAR_BOX_OFFSET",
    "CAR_HALF_SIZES",
    "Recorder",
    "RecordingError",
    "inspect_recording",
    "method_color",
    "read_scalar_series",
]

APPLICATION_ID = "mjadapt"
FORMAT_VERSION = 1

#: Fixed colours (RGB) per method id, shared by every view and every run.
METHOD_COLORS: dict[str, tuple[int, int, int]] = {
    "reference": (230, 230, 230),
    "none": (214, 39, 40),
    "paper-sdp": (31, 119, 180),
    "lifted-sdp": (44, 160, 44),
    "pso": (255, 127, 14),
    "pso-deep": (148, 103, 189),
    "grid": (140, 86, 75),
    "sim-oracle": (227, 119, 194),
}

#: Chassis box drawn at ``world/<method>/car``: half extents (m) and the box centre in the
#: chassis body frame (mjcf/car.xml deployment defaults: geom "body", size 1.85 0.7 0.25 at
#: pos 1.05 0 0.3; the body frame is the rear-axle midpoint). Purely visual; a Recorder
#: copies them into ``car_half_sizes`` / ``car_box_offset``, which callers may overwrite.
#: The cruise road view uses the x, y half extents for both cars.
CAR_HALF_SIZES: tuple[float, float, float] = (1.85, 0.7, 0.25)
CAR_BOX_OFFSET: tuple[float, float, float] = (1.05, 0.0, 0.3)

_FLUSH_ROWS = 512          # send a method's buffered rows once it holds this many steps
_ELLIPSE_POINTS = 49       # points of a closed planar ellipse strip (first == last)
_LANE_SPACING = 4.0        # m between cruise lanes in the road view


class RecordingError(Exception):
    """A recording is missing, truncated, not a Rerun file, or not an mjadapt recording."""


def method_color(method: str) -> tuple[int, int, int]:
    """RGB colour of a method id: fixed for known ids, a stable hash-based hue otherwise."""
    if method in METHOD_COLORS:
        return METHOD_COLORS[method]
    h = int.from_bytes(hashlib.sha1(method.encode()).digest()[:4], "big")
    hue = (h % 360) / 360.0
    r, g, b = colorsys.hsv_to_rgb(hue, 0.65, 0.9)
    return (int(r * 255), int(g * 255), int(b * 255))


def _rgba(method: str, alpha: int = 255) -> list[int]:
    return [*method_color(method), alpha]


# --------------------------------------------------------------------------- geometry


def _quat_xyzw_from_rotmats(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (x, y, z, w) of a batch of proper rotation matrices (k, 3, 3)."""
    R = np.asarray(R, dtype=float)
    k = R.shape[0]
    q = np.empty((k, 4))
    tr = np.trace(R, axis1=1, axis2=2)
    m00, m11, m22 = R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]
    # Pick the numerically best branch per matrix (Shepperd).
    c0 = tr > 0
    c1 = ~c0 & (m00 >= m11) & (m00 >= m22)
    c2 = ~c0 & ~c1 & (m11 >= m22)
    c3 = ~c0 & ~c1 & ~c2
    if c0.any():
        s = np.sqrt(tr[c0] + 1.0) * 2
        r = R[c0]
        q[c0] = np.stack([(r[:, 2, 1] - r[:, 1, 2]) / s, (r[:, 0, 2] - r[:, 2, 0]) / s,
                          (r[:, 1, 0] - r[:, 0, 1]) / s, 0.25 * s], axis=1)
    if c1.any():
        r = R[c1]
        s = np.sqrt(1.0 + r[:, 0, 0] - r[:, 1, 1] - r[:, 2, 2]) * 2
        q[c1] = np.stack([0.25 * s, (r[:, 0, 1] + r[:, 1, 0]) / s, (r[:, 0, 2] + r[:, 2, 0]) / s,
                          (r[:, 2, 1] - r[:, 1, 2]) / s], axis=1)
    if c2.any():
        r = R[c2]
        s = np.sqrt(1.0 + r[:, 1, 1] - r[:, 0, 0] - r[:, 2, 2]) * 2
        q[c2] = np.stack([(r[:, 0, 1] + r[:, 1, 0]) / s, 0.25 * s, (r[:, 1, 2] + r[:, 2, 1]) / s,
                          (r[:, 0, 2] - r[:, 2, 0]) / s], axis=1)
    if c3.any():
        r = R[c3]
        s = np.sqrt(1.0 + r[:, 2, 2] - r[:, 0, 0] - r[:, 1, 1]) * 2
        q[c3] = np.stack([(r[:, 0, 2] + r[:, 2, 0]) / s, (r[:, 1, 2] + r[:, 2, 1]) / s, 0.25 * s,
                          (r[:, 1, 0] - r[:, 0, 1]) / s], axis=1)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _rotate_xyzw(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate the vector v (3,) by each unit quaternion q (k, 4), xyzw."""
    u, w = q[:, :3], q[:, 3:4]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def ellipsoid_axes(S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Half sizes (k, 3) and xyzw quaternions (k, 4) of ellipsoids with shape matrices S (k, 3, 3)."""
    S = 0.5 * (S + np.swapaxes(S, 1, 2))
    lam, V = np.linalg.eigh(S)
    half = np.sqrt(np.clip(lam, 0.0, None))
    det = np.linalg.det(V)
    V[det < 0, :, 2] *= -1.0
    return half, _quat_xyzw_from_rotmats(V)


def ellipse_strips(centers: np.ndarray, S: np.ndarray, n_points: int = _ELLIPSE_POINTS) -> np.ndarray:
    """Closed boundary points (k, n_points, 2) of planar ellipses {x: (x-c)ᵀS⁻¹(x-c) ≤ 1}."""
    S = 0.5 * (S + np.swapaxes(S, 1, 2))
    lam, V = np.linalg.eigh(S)
    L = V * np.sqrt(np.clip(lam, 0.0, None))[:, None, :]          # (k, 2, 2): x = c + L u
    th = np.linspace(0.0, 2 * np.pi, n_points)
    u = np.stack([np.cos(th), np.sin(th)])                          # (2, P)
    return centers[:, None, :] + np.einsum("kij,jp->kpi", L, u)


# --------------------------------------------------------------------------- buffers


@dataclass
class _SetBuf:
    """Per-step optional (center, shape) pairs of one set kind of one method."""

    steps: list[int] = field(default_factory=list)
    centers: list[np.ndarray | None] = field(default_factory=list)
    shapes: list[np.ndarray | None] = field(default_factory=list)
    last_present: bool = False      # carried across flushes: was the last sent row non-empty?


@dataclass
class _MethodBuf:
    steps: list[int] = field(default_factory=list)
    states: list[np.ndarray] = field(default_factory=list)
    errors: list[float] = field(default_factory=list)
    action_steps: list[int] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)
    solve_steps: list[int] = field(default_factory=list)
    solve_ms: list[float] = field(default_factory=list)
    state_set: _SetBuf = field(default_factory=_SetBuf)
    reach_set: _SetBuf = field(default_factory=_SetBuf)
    pose_steps: list[int] = field(default_factory=list)
    pose_pos: list[np.ndarray] = field(default_factory=list)
    pose_quat: list[np.ndarray] = field(default_factory=list)   # xyzw
    extras: dict[str, tuple[list[int], list[float]]] = field(default_factory=dict)
    path: list[np.ndarray] = field(default_factory=list)        # every state, kept until close
    n_steps: int = 0

    def pending(self) -> int:
        return len(self.steps)


def _valid_set(pair: tuple[np.ndarray, np.ndarray] | None, n: int) -> tuple[np.ndarray, np.ndarray] | None:
    if pair is None:
        return None
    c = np.asarray(pair[0], dtype=float).reshape(-1)
    S = np.asarray(pair[1], dtype=float)
    if c.shape != (n,) or S.shape != (n, n):
        raise ValueError(f"ellipsoid must be (mean ({n},), shape ({n},{n})); got {c.shape}, {S.shape}")
    if not (np.all(np.isfinite(c)) and np.all(np.isfinite(S))):
        return None
    return c, S


@contextlib.contextmanager
def _sigint_deferred() -> Iterator[None]:
    """Hold back Ctrl-C while the file is finalised; re-raise it afterwards."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    got: list[Any] = []
    try:
        old = signal.signal(signal.SIGINT, lambda s, f: got.append((s, f)))
    except (ValueError, TypeError):  # no signal support in this context
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)
        if got and callable(old):
            old(*got[0])
        elif got:
            raise KeyboardInterrupt


def _jsonable(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


# --------------------------------------------------------------------------- recorder


class Recorder:
    """Record one run (all methods of one task/variant/seed) into one ``.rrd`` file."""

    def __init__(self, path: Path, *, task: str, variant: str, env: str, seed: int,
                 methods: list[str], state_names: list[str], action_names: list[str],
                 dt: float, scene: str,
                 planar_indices: tuple[int, int] | None = None,
                 ellipsoid_indices: tuple[int, int, int] | None = None):
        import rerun as rr

        self._rr = rr
        self.path = Path(path)
        self.task, self.variant, self.env, self.seed = task, variant, env, int(seed)
        self.methods = list(methods)
        if len(set(self.methods)) != len(self.methods):
            raise ValueError(f"duplicate method ids: {self.methods}")
        self.state_names = list(state_names)
        self.action_names = list(action_names)
        self.n, self.m = len(self.state_names), len(self.action_names)
        self.dt = float(dt)
        if scene not in ("car", "linear-car", "cruise"):
            raise ValueError(f"scene must be 'car', 'linear-car' or 'cruise', got {scene!r}")
        self.scene = scene
        self.planar = tuple(int(i) for i in planar_indices) if planar_indices is not None else None
        self.ell = tuple(int(i) for i in ellipsoid_indices) if ellipsoid_indices is not None else None
        for name, idx, k in (("planar_indices", self.planar, 2), ("ellipsoid_indices", self.ell, 3)):
            if idx is not None and (len(idx) != k or not all(0 <= i < self.n for i in idx)):
                raise ValueError(f"{name} must be {k} state indices in [0, {self.n}), got {idx}")
        self._idx3: tuple[int, ...] | None = self.ell or self.planar  # 3-D view coordinates
        self.car_half_sizes = np.asarray(CAR_HALF_SIZES, dtype=float)
        self.car_box_offset = np.asarray(CAR_BOX_OFFSET, dtype=float)
        self._closed = False
        self._bufs: dict[str, _MethodBuf] = {}
        self._reference_logged = False

        self.recording_id = f"{task}-{variant}-{env}-s{self.seed}-{uuid.uuid4().hex[:8]}"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.path.with_name(f".{self.path.name}.{uuid.uuid4().hex[:8]}.tmp")
        self.rec = rr.RecordingStream(application_id=APPLICATION_ID, recording_id=self.recording_id)
        if not self.rec.is_enabled():
            raise RecordingError(f"{self.path}: Rerun logging is disabled (RERUN=off); run with --no-record")
        try:
            self.rec.save(self._tmp, default_blueprint=self._blueprint())
            self.rec.send_recording_name(f"{task}/{variant} {env} seed {self.seed}")
            self._log_static_styles()
            self._log_meta(steps=None)
        except BaseException:
            self._closed = True
            with contextlib.suppress(Exception):
                self.rec.disconnect()
            with contextlib.suppress(OSError):
                self._tmp.unlink()
            raise

    # ---------------------------------------------------------------- public API

    def log_reference(self, states: np.ndarray) -> None:
        """τ_opt, shape (T+1, n): reference series per step plus static reference strips."""
        rr = self._rr
        X = np.asarray(states, dtype=float)
        if X.ndim != 2 or X.shape[1] != self.n:
            raise ValueError(f"reference must have shape (T+1, {self.n}), got {X.shape}")
        steps = np.arange(X.shape[0])
        idx = self._times(steps)
        for i in range(self.n):
            self.rec.send_columns(f"series/state/{i}/reference", indexes=idx,
                                  columns=rr.Scalars.columns(scalars=X[:, i]), strict=True)
        col = _rgba("reference")
        if self._idx3 is not None:
            self.rec.log("world/reference", rr.LineStrips3D([self._to3(X)], colors=[col], radii=[0.02]),
                         static=True, strict=True)
        if self.planar is not None:
            self.rec.log("plane/reference", rr.LineStrips2D([self._to2(X)], colors=[col], radii=[0.03],
                                                            draw_order=10.0),
                         static=True, strict=True)
        self._reference_logged = True

    def log_step(self, method: str, step: int, state: np.ndarray, action: np.ndarray | None,
                 error: float, solve_ms: float | None = None,
                 state_set: tuple[np.ndarray, np.ndarray] | None = None,
                 reach_set: tuple[np.ndarray, np.ndarray] | None = None,
                 body_pose: tuple[np.ndarray, np.ndarray] | None = None,
                 extras: dict[str, float] | None = None) -> None:
        """Buffer one step of one method (sent in blocks; see module docstring)."""
        if self._closed:
            raise RecordingError(f"{self.path}: log_step after close")
        if method not in self.methods:
            raise ValueError(f"unknown method {method!r}; the recorder was built for {self.methods}")
        b = self._bufs.get(method)
        if b is None:
            b = self._bufs[method] = _MethodBuf()
        step = int(step)
        s = np.asarray(state, dtype=float).reshape(-1)
        if s.shape != (self.n,):
            raise ValueError(f"state must have shape ({self.n},), got {s.shape}")
        b.steps.append(step)
        b.states.append(s)
        b.path.append(s)
        b.errors.append(float(error))
        b.n_steps += 1
        if action is not None:
            a = np.asarray(action, dtype=float).reshape(-1)
            if a.shape != (self.m,):
                raise ValueError(f"action must have shape ({self.m},), got {a.shape}")
            b.action_steps.append(step)
            b.actions.append(a)
        if solve_ms is not None:
            b.solve_steps.append(step)
            b.solve_ms.append(float(solve_ms))
        for buf, pair in ((b.state_set, state_set), (b.reach_set, reach_set)):
            v = _valid_set(pair, self.n)
            buf.steps.append(step)
            buf.centers.append(None if v is None else v[0])
            buf.shapes.append(None if v is None else v[1])
        if body_pose is not None:
            pos = np.asarray(body_pose[0], dtype=float).reshape(3)
            w, x, y, z = np.asarray(body_pose[1], dtype=float).reshape(4)
            b.pose_steps.append(step)
            b.pose_pos.append(pos)
            b.pose_quat.append(np.array([x, y, z, w]))
        if extras:
            for k, v in extras.items():
                if v is None:
                    continue
                ks, vs = b.extras.setdefault(k, ([], []))
                ks.append(step)
                vs.append(float(v))
        if b.pending() >= _FLUSH_ROWS:
            self._send_method(method)

    def log_event(self, method: str, step: int, kind: str, text: str) -> None:
        """Mark one step of one method (e.g. ``kind="diverged"``) as a text log at ``events/METHOD``."""
        rr = self._rr
        if self._closed:
            raise RecordingError(f"{self.path}: log_event after close")
        step = int(step)
        self.rec.set_time("step", sequence=step)
        self.rec.set_time("sim_time", duration=np.timedelta64(int(round(step * self.dt * 1e9)), "ns"))
        try:
            self.rec.log(f"events/{method}", rr.TextLog(f"{kind}: {text}", level=rr.TextLogLevel.WARN),
                         strict=True)
        finally:
            self.rec.reset_time()

    def log_metrics(self, metrics: dict) -> None:
        """Store the whole metrics dict (metrics.json content) as static JSON at ``metrics``."""
        rr = self._rr
        text = json.dumps(metrics, indent=2, default=_jsonable)
        self.rec.log("metrics", rr.TextDocument(text, media_type=rr.MediaType.TEXT), static=True, strict=True)

    def close(self) -> None:
        """Send buffered data, finalise the file and move it onto ``path``. Idempotent."""
        if self._closed:
            return
        self._closed = True
        with _sigint_deferred():
            error: Exception | None = None
            try:
                # One method's bad data must not cost the others theirs: send each, raise the first error.
                for step in [lambda m=m: self._send_method(m) for m in list(self._bufs)] + [self._log_paths]:
                    try:
                        step()
                    except Exception as e:
                        error = error or e
                self._log_meta(steps={m: b.n_steps for m, b in self._bufs.items()})
            finally:
                self.rec.flush()
                self.rec.disconnect()
                if self._tmp.exists():
                    os.replace(self._tmp, self.path)
            if error is not None:
                raise error

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is None:
            self.close()
        else:
            try:
                self.close()
            except Exception as e:  # keep the original exception; report ours on it
                if hasattr(exc, "add_note"):
                    exc.add_note(f"recording.close() also failed: {e}")
        return False

    def __del__(self) -> None:
        if getattr(self, "_closed", True):
            return
        with contextlib.suppress(Exception):
            self.close()

    # ---------------------------------------------------------------- internals

    def _times(self, steps: np.ndarray) -> list:
        rr = self._rr
        steps = np.asarray(steps, dtype=np.int64)
        nanos = np.round(steps * (self.dt * 1e9)).astype(np.int64).astype("timedelta64[ns]")
        return [rr.TimeColumn("step", sequence=steps), rr.TimeColumn("sim_time", duration=nanos)]

    def _to3(self, X: np.ndarray) -> np.ndarray:
        assert self._idx3 is not None
        if len(self._idx3) == 3:
            return X[..., list(self._idx3)]
        P = X[..., list(self._idx3)]
        return np.concatenate([P, np.zeros(P.shape[:-1] + (1,))], axis=-1)

    def _to2(self, X: np.ndarray) -> np.ndarray:
        """Planar coordinates with the second one negated (y up in Rerun's y-down 2-D view)."""
        assert self.planar is not None
        P = X[..., list(self.planar)].copy()
        P[..., 1] *= -1.0
        return P

    def _send(self, entity: str, steps, columns) -> None:
        self.rec.send_columns(entity, indexes=self._times(np.asarray(steps)), columns=columns, strict=True)

    def _send_method(self, method: str) -> None:
        rr = self._rr
        b = self._bufs[method]
        if not b.steps:
            return
        steps = np.asarray(b.steps, dtype=np.int64)
        S = np.asarray(b.states)
        for i in range(self.n):
            self._send(f"series/state/{i}/{method}", steps, rr.Scalars.columns(scalars=S[:, i]))
        self._send(f"series/error/{method}", steps, rr.Scalars.columns(scalars=np.asarray(b.errors)))
        if b.action_steps:
            A = np.asarray(b.actions)
            cols = rr.Scalars.columns(scalars=A.reshape(-1))
            if self.m > 1:
                cols = cols.partition([self.m] * len(b.action_steps))
            self._send(f"series/action/{method}", b.action_steps, cols)
        if b.solve_steps:
            self._send(f"series/solve_ms/{method}", b.solve_steps, rr.Scalars.columns(scalars=np.asarray(b.solve_ms)))
        for key, (ks, vs) in b.extras.items():
            self._send(self._extra_entity(key, method), ks, rr.Scalars.columns(scalars=np.asarray(vs)))
        if self.scene == "cruise":
            self._send_road(method, b)
        col = _rgba(method)
        if self._idx3 is not None:
            self._send(f"world/{method}/state", steps,
                       rr.Points3D.columns(positions=self._to3(S), colors=np.tile(col, (len(steps), 1))))
        if self.planar is not None:
            self._send(f"plane/{method}/state", steps,
                       rr.Points2D.columns(positions=self._to2(S), colors=np.tile(col, (len(steps), 1)),
                                           radii=np.full(len(steps), 0.08)))
        self._send_sets(method, "state_set", b.state_set, alpha=255)
        self._send_sets(method, "reach_set", b.reach_set, alpha=160)
        if b.pose_steps:
            k = len(b.pose_steps)
            Q = np.asarray(b.pose_quat)
            Qn = Q / np.linalg.norm(Q, axis=1, keepdims=True)
            centers = np.asarray(b.pose_pos) + _rotate_xyzw(Qn, self.car_box_offset)
            self._send(f"world/{method}/car", b.pose_steps,
                       rr.Boxes3D.columns(half_sizes=np.tile(self.car_half_sizes, (k, 1)),
                                          centers=centers, quaternions=Qn, colors=np.tile(col, (k, 1))))
        # Reset everything except the path and the set-presence flags.
        keep_path, n_steps = b.path, b.n_steps
        ss_last, rs_last = b.state_set.last_present, b.reach_set.last_present
        self._bufs[method] = nb = _MethodBuf(path=keep_path, n_steps=n_steps)
        nb.state_set.last_present, nb.reach_set.last_present = ss_last, rs_last

    @staticmethod
    def _extra_entity(key: str, method: str) -> str:
        if key == "gap":
            return f"series/gap/{method}"
        if key == "safe_gap":
            return f"series/gap/safe/{method}"
        return f"series/extra/{key}/{method}"

    def _send_sets(self, method: str, kind: str, buf: _SetBuf, alpha: int) -> None:
        """Ellipsoids3D (+ planar ellipse strips); empty rows where a set stops being given."""
        rr = self._rr
        rows: list[int] = []
        lengths: list[int] = []
        centers: list[np.ndarray] = []
        shapes: list[np.ndarray] = []
        last = buf.last_present
        for step, c, Sm in zip(buf.steps, buf.centers, buf.shapes):
            if c is not None:
                rows.append(step)
                lengths.append(1)
                centers.append(c)
                shapes.append(Sm)
                last = True
            elif last:
                rows.append(step)
                lengths.append(0)
                last = False
        buf.last_present = last
        if not rows:
            return
        C = np.asarray(centers).reshape(-1, self.n)
        Sh = np.asarray(shapes).reshape(-1, self.n, self.n)
        k = C.shape[0]
        col = np.tile(_rgba(method, alpha), (k, 1))
        if self.ell is not None:
            I = list(self.ell)
            half, quat = ellipsoid_axes(Sh[:, I][:, :, I]) if k else (np.zeros((0, 3)), np.zeros((0, 4)))
            fill = rr.components.FillMode.MajorWireframe if kind == "state_set" else rr.components.FillMode.DenseWireframe
            cols = rr.Ellipsoids3D.columns(half_sizes=half, centers=C[:, I], quaternions=quat, colors=col,
                                           fill_mode=[fill] * k, line_radii=np.full(k, 0.01))
            self._send(f"world/{method}/{kind}", rows, cols.partition(lengths))
        if self.planar is not None:
            P = list(self.planar)
            if k:
                pts = ellipse_strips(C[:, P], Sh[:, P][:, :, P])
                pts[..., 1] *= -1.0
                strips = list(pts)
            else:
                strips = []
            cols = rr.LineStrips2D.columns(strips=strips, colors=col, radii=np.full(k, 0.02))
            self._send(f"plane/{method}/{kind}", rows, cols.partition(lengths))

    def _send_road(self, method: str, b: _MethodBuf) -> None:
        """Cruise: lead and ego boxes in the lead's frame, one lane per method, D_safe marker."""
        rr = self._rr
        lane = -_LANE_SPACING * self.methods.index(method)   # negated: first lane on top
        ex = b.extras
        if "lead_x" in ex and "ego_x" in ex:
            lead = dict(zip(*ex["lead_x"]))
            rel = [(s, ego - lead[s]) for s, ego in zip(*ex["ego_x"]) if s in lead]
        elif "gap" in ex:
            rel = [(s, -g) for s, g in zip(*ex["gap"])]
        else:
            return
        if not rel:
            return
        steps = np.asarray([s for s, _ in rel])
        xs = np.asarray([x for _, x in rel])
        k = len(steps)
        hx, hy = float(self.car_half_sizes[0]), float(self.car_half_sizes[1])
        half = np.tile([hx, hy], (k, 1))
        self._send(f"road/{method}/ego", steps,
                   rr.Boxes2D.columns(centers=np.stack([xs, np.full(k, lane)], axis=1), half_sizes=half,
                                      colors=np.tile(_rgba(method), (k, 1))))
        self._send(f"road/{method}/lead", steps,
                   rr.Boxes2D.columns(centers=np.tile([0.0, lane], (k, 1)), half_sizes=half,
                                      colors=np.tile(_rgba("reference"), (k, 1))))
        if "safe_gap" in ex:
            ss, dv = ex["safe_gap"]
            strips = [np.array([[-d, lane - 1.5 * hy], [-d, lane + 1.5 * hy]]) for d in dv]
            self._send(f"road/{method}/safe", ss,
                       rr.LineStrips2D.columns(strips=strips, colors=np.tile([255, 60, 60, 255], (len(ss), 1)),
                                               radii=np.full(len(ss), 0.15)))

    def _log_paths(self) -> None:
        rr = self._rr
        for method, b in self._bufs.items():
            if len(b.path) < 2:
                continue
            X = np.asarray(b.path)
            col = [_rgba(method)]
            if self._idx3 is not None:
                self.rec.log(f"world/{method}/path", rr.LineStrips3D([self._to3(X)], colors=col, radii=[0.015]),
                             static=True, strict=True)
            if self.planar is not None:
                self.rec.log(f"plane/{method}/path", rr.LineStrips2D([self._to2(X)], colors=col, radii=[0.02]),
                             static=True, strict=True)

    def _log_meta(self, steps: dict[str, int] | None) -> None:
        rr = self._rr
        meta = {
            "format": FORMAT_VERSION, "task": self.task, "variant": self.variant, "env": self.env,
            "seed": self.seed, "methods": self.methods, "state_names": self.state_names,
            "action_names": self.action_names, "dt": self.dt, "scene": self.scene,
            "planar_indices": self.planar, "ellipsoid_indices": self.ell,
            "complete": steps is not None, "steps": steps,
        }
        self.rec.log("meta", rr.TextDocument(json.dumps(meta, indent=2), media_type=rr.MediaType.TEXT),
                     static=True, strict=True)

    def _log_static_styles(self) -> None:
        rr = self._rr
        lines = [("reference", f"series/state/{i}/reference", "τ_opt", 2.5) for i in range(self.n)]
        for mth in self.methods:
            lines += [(mth, f"series/state/{i}/{mth}", mth, 1.5) for i in range(self.n)]
            lines += [(mth, f"series/error/{mth}", mth, 1.5), (mth, f"series/solve_ms/{mth}", mth, 1.5)]
            if self.scene == "cruise":
                lines += [(mth, f"series/gap/{mth}", f"gap {mth}", 1.5),
                          (mth, f"series/gap/safe/{mth}", f"D_safe {mth}", 0.75)]
        for mth, ent, name, w in lines:
            self.rec.log(ent, rr.SeriesLines(colors=[_rgba(mth)], names=[name], widths=[w]), static=True, strict=True)
        for mth in self.methods:
            names = [mth] if self.m == 1 else [f"{mth} {a}" for a in self.action_names]
            self.rec.log(f"series/action/{mth}",
                         rr.SeriesLines(colors=[_rgba(mth)] * self.m, names=names, widths=[1.5] * self.m),
                         static=True, strict=True)

    def _blueprint(self):
        import rerun.blueprint as rrb

        spatial: list = []
        if self.planar is not None:
            a, b = (self.state_names[i] for i in self.planar)
            spatial.append(rrb.Spatial2DView(origin="plane", name=f"plane ({a}, {b}) (y up)"))
        if self.scene == "cruise":
            spatial.append(rrb.Spatial2DView(origin="road", name="road (lead frame)"))
        if self.scene == "linear-car":
            spatial.append(rrb.TimeSeriesView(origin="series/state/0", name=f"{self.state_names[0]} over time"))
        if self._idx3 is not None or self.scene == "car":
            axes = ", ".join(self.state_names[i] for i in self._idx3) if self._idx3 else "world"
            extra = " + chassis" if self.scene == "car" else ""
            spatial.append(rrb.Spatial3DView(origin="world", name=f"state space ({axes}){extra}"))
        spatial.append(rrb.TextDocumentView(origin="metrics", name="metrics"))

        series = [rrb.TimeSeriesView(origin=f"series/state/{i}", name=nm) for i, nm in enumerate(self.state_names)]
        series.append(rrb.TimeSeriesView(origin="series/action", name="action " + ", ".join(self.action_names)))
        series.append(rrb.TimeSeriesView(origin="series/error", name="tracking error ‖τ_opt − s‖₂"))
        series.append(rrb.TimeSeriesView(origin="series/solve_ms", name="solve time (ms)"))
        if self.scene == "cruise":
            series.append(rrb.TimeSeriesView(origin="series/gap", name="gap and D_safe (m)"))
        shares = [3.0] * (len(spatial) - 1) + [1.0]
        return rrb.Blueprint(
            rrb.Horizontal(
                rrb.Vertical(*spatial, row_shares=shares),
                rrb.Grid(*series, grid_columns=2),
                column_shares=[1.0, 1.2],
            ),
            rrb.TimePanel(timeline="step"),
            collapse_panels=False,
        )


# --------------------------------------------------------------------------- reading


def _open(path: Path):
    """Open an mjadapt recording with RrdReader; every failure becomes a one-line RecordingError."""
    from rerun.chunk import RrdReader

    path = Path(path)
    if not path.exists():
        raise RecordingError(f"{path}: no such file")
    if not path.is_file():
        raise RecordingError(f"{path}: not a file")
    if path.stat().st_size == 0:
        raise RecordingError(f"{path}: empty file, not a recording")

    def first_line(e: BaseException) -> str:
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        prefix = f"Failed to read RRD file at {path}: "
        return msg[len(prefix):] if msg.startswith(prefix) else msg

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            reader = RrdReader(path)
            recs = reader.recordings()
            bps = reader.blueprints()
            rec = next((r for r in recs if r.application_id == APPLICATION_ID), None)
            if rec is None:
                apps = sorted({r.application_id for r in recs})
                raise RecordingError(f"{path}: not an mjadapt recording (application ids: {apps or 'none'})")
            store = reader.store(store=rec)
    except RecordingError:
        raise
    except Exception as e:  # rerun raises RuntimeError / ValueError with multi-part messages
        msg = first_line(e)
        low = msg.lower()
        if "not an rrd" in low or "fourcc" in low:
            kind = "not a Rerun .rrd file"
        elif "footer" in low or "exceeds file size" in low or "too small" in low or "decode" in low:
            kind = "truncated or incomplete recording"
        else:
            kind = "unreadable recording"
        raise RecordingError(f"{path}: {kind} ({msg})") from None
    return reader, rec, bps, store


def _static_text(store, entity: str) -> str | None:
    text = None
    for c in store.stream().filter(content=f"/{entity}", is_static=True).to_chunks():
        if c.entity_path != f"/{entity}":
            continue
        rb = c.to_record_batch()
        if "TextDocument:text" not in rb.schema.names:
            continue
        for row in rb.column("TextDocument:text").to_pylist():
            if row:
                text = row[-1]
    return text


def _list_column(rb, name: str) -> tuple[np.ndarray, np.ndarray]:
    """(lengths per row, flat float values) of a list<float64> column; null rows have length 0."""
    import pyarrow as pa
    import pyarrow.compute as pc

    col = rb.column(name)
    if isinstance(col, pa.ChunkedArray):
        col = col.combine_chunks()
    lengths = pc.fill_null(pc.list_value_length(col), 0).to_numpy(zero_copy_only=False).astype(np.int64)
    values = pc.list_flatten(col).to_numpy(zero_copy_only=False).astype(float)
    return lengths, values


def inspect_recording(path: Path) -> dict:
    """Summary of an mjadapt recording.

    Returns ``{"application_id", "recording_id", "methods", "steps", "entities", "metrics",
    "blueprints", "meta"}``; ``entities`` maps entity path (no leading ``/``) to its sorted
    component identifiers (``"Archetype:field"``); ``steps`` is the largest number of steps
    logged for one method; ``metrics`` is ``None`` if ``log_metrics`` was never called.
    """
    path = Path(path)
    _, rec, bps, store = _open(path)
    try:
        schema = store.schema()
        entities: dict[str, list[str]] = {}
        for col in schema.component_columns():
            if getattr(col, "is_property", False):
                continue
            ent = col.entity_path.lstrip("/")
            entities.setdefault(ent, []).append(col.component)
        entities = {k: sorted(set(v)) for k, v in sorted(entities.items())}
        meta_text = _static_text(store, "meta")
        metrics_text = _static_text(store, "metrics")
        meta = json.loads(meta_text) if meta_text else {}
        metrics = json.loads(metrics_text) if metrics_text else None
        methods = meta.get("methods") or sorted(
            e.split("/", 2)[2] for e in entities if e.startswith("series/error/"))
        steps_meta = meta.get("steps")
        if isinstance(steps_meta, dict) and steps_meta:
            steps = max(steps_meta.values())
        else:
            steps = 0
            for c in store.stream().filter(content="/series/error/**", has_timeline="step").to_chunks():
                col = c.to_record_batch().column("step").to_numpy(zero_copy_only=False)
                steps = max(steps, len(np.unique(col)))
    except RecordingError:
        raise
    except Exception as e:
        raise RecordingError(f"{path}: unreadable recording ({str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__})") from None
    return {
        "application_id": rec.application_id,
        "recording_id": rec.recording_id,
        "methods": methods,
        "steps": int(steps),
        "entities": entities,
        "metrics": metrics,
        "blueprints": len(bps),
        "meta": meta,
    }


def read_scalar_series(path: Path, entity: str) -> tuple[np.ndarray, np.ndarray]:
    """(steps, values) of a Scalars entity, sorted by step; values (N,) or (N, k) for k per row."""
    path = Path(path)
    _, _, _, store = _open(path)
    ent = "/" + entity.lstrip("/")
    steps: list[int] = []
    vals: list[list[float]] = []
    for c in store.stream().filter(content=ent, has_timeline="step", components="Scalars:scalars").to_chunks():
        if c.entity_path != ent:
            continue
        rb = c.to_record_batch()
        lengths, flat = _list_column(rb, "Scalars:scalars")
        st = rb.column("step").to_numpy(zero_copy_only=False)
        off = np.concatenate([[0], np.cumsum(lengths)])
        for j in range(len(st)):
            if lengths[j] == 0:
                continue
            steps.append(int(st[j]))
            vals.append(flat[off[j]:off[j + 1]].tolist())
    if not steps:
        raise RecordingError(f"{path}: no scalar series at {entity!r}")
    order = np.argsort(np.asarray(steps), kind="stable")
    widths = {len(v) for v in vals}
    V = np.asarray([vals[i] for i in order], dtype=float)
    if widths == {1}:
        V = V[:, 0]
    return np.asarray(steps, dtype=np.int64)[order], V
