"""Rerun recordings of episodes: one stream per run, one default blueprint per task, inspect.

Conventions (DESIGN.md §5, rerun-sdk 0.41):

* One ``rr.RecordingStream`` per run, never the global stream. Application id
  ``mjadapt-<task>`` (one per task, so a layout edited in the viewer for the car does not
  carry over into cruise; Rerun 0.41 rewrites ids containing ``/`` or ``.`` into hashed
  entry names, hence the dash), recording id ``<task>-<variant>-<env>-s<seed>-<hex>`` per
  run, recording property ``run`` (task, variant, env, seed, scene). The stream writes
  into a hidden temp file next to ``path`` that ``close()`` moves atomically onto ``path``,
  so a file at ``path`` always has its footer; ``meta.complete`` says whether the run
  finished (metrics logged, not marked incomplete).
* Exactly one blueprint, passed as ``default_blueprint`` to ``save``.
* Timelines ``step`` (sequence) and ``sim_time`` (duration, ``step * dt`` s). Row ``k``
  holds the state s_k, the action a_{k-1} that led to it, π*(s_{k-1}) beside it, the
  state set predicted for s_k and the reach set certified for it (centred on τ_opt(k)):
  a prediction and the real state it predicts share one row.
* One frame per view. Entities (``<m>`` is the method spec, escaped for entity paths
  with :func:`method_entity`)::

    world/...                     the physical scene, metres, no state-space coordinates:
      car (3-D):  world/road (static strip along τ_opt's rear-axle path), world/reference,
                  world/<m>/{chassis, wheels} (Boxes3D from the MuJoCo chassis pose and the
                  applied steering), world/<m>/path (static rear-axle path)
      cruise (2-D, the lead car's frame, one lane per method): world/road (lane lines),
                  world/<m>/{lead, ego} Boxes2D, world/<m>/safe (D_safe marker),
                  world/reference (ghost ego at τ_opt's d_rel)
      linear car (2-D, one lane per method): world/road (the rail), world/<m>/cart,
                  world/reference (ghost cart at τ_opt's position)
    state_space/...               the planar projection over ``planar_indices`` (first
                                  coordinate right, second up; stored negated because
                                  Rerun's 2-D view has y down, rerun issue #1387):
      state_space/reference (static τ_opt strip), state_space/reference/now (τ_opt(k)),
      state_space/<m>/{state, path, state_set, reach_set}; ellipses are the exact
      projections (2×2 sub-block of the shape matrix) drawn as closed LineStrips2D
    series/state/<i>/<m|reference>      Scalars
    series/action/<m>                   the applied action (m values per row when m > 1)
    series/action/<m>/pi_star           π*'s action at the same step
    series/error/<m>                    ‖τ_opt(k) − s_k‖₂
    series/error/<m>/events/<kind>      the decision events as markers on that curve
    series/path_error/<m>               distance of s_k to τ_opt's path in the state-space view
    series/solve_ms/<m>                 decision time (steps that report one)
    series/gap/<m>, series/gap/safe/<m> cruise: gap and D_safe;  series/extra/<key>/<m>: other extras
    events/<m>                          TextLog: one line per decision event (EVENT_KINDS)
    methods/<m>                         static AnyValues: spec, components, and the metrics
    meta, metrics                       static TextDocuments (JSON run config; metrics.json)

* Per-step data is buffered and sent with ``send_columns`` in blocks (and the paths once,
  at close), so logging costs a few µs per ``log_step`` call.
* Ellipsoid convention: ``(center, S)`` means ``{x : (x − c)ᵀ S⁻¹ (x − c) ≤ 1}``.
  A step of a method without a set after one with a set logs an empty batch so the
  viewer does not keep showing a stale ellipse.
"""

from __future__ import annotations

import colorsys
import contextlib
import hashlib
import json
import math
import os
import re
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
    "APPLICATION_PREFIX",
    "EVENT_KINDS",
    "METHOD_COLORS",
    "CAR_BOX_OFFSET",
    "CAR_HALF_SIZES",
    "Recorder",
    "RecordingError",
    "application_id",
    "compare_recordings",
    "compare_text",
    "inspect_recording",
    "method_color",
    "method_entity",
    "read_boxes",
    "read_events",
    "read_scalar_series",
    "read_strips",
    "summary_text",
]

from mjadapt.style import OPTIMISER_COLORS  # noqa: E402

APPLICATION_PREFIX = "mjadapt"
FORMAT_VERSION = 2

#: Decision events, one fixed set; the value is the TextLog level the viewer colours by.
EVENT_KINDS: dict[str, str] = {
    "kept_policy": "INFO",            # eq. (12) chose π* over the method's candidate (a decision)
    "fallback": "WARN",               # the method failed (solver status, exception, non-finite): π* used
    "certificate_failure": "ERROR",   # the reach SDP of this step failed
    "outside_state_set": "WARN",      # the real state lies outside the state set predicted for it
    "diverged": "CRITICAL",           # the episode diverged here
}

#: Marker of each kind on the tracking-error plot (``series/error/<m>/events/<kind>``).
_EVENT_MARKERS = {"kept_policy": "Circle", "fallback": "Cross", "certificate_failure": "Square",
                  "outside_state_set": "Down", "diverged": "Asterisk"}

#: Fixed colours (RGB) per optimiser (mjadapt.style, the same in every plot), shared by
#: every view and every run; the reference is light for the viewer's dark background.
METHOD_COLORS: dict[str, tuple[int, int, int]] = {"reference": (230, 230, 230), **OPTIMISER_COLORS}

#: Chassis box of the default car (mjcf/car.xml deployment defaults: geom "body", size
#: 1.85 0.7 0.25 at pos 1.05 0 0.3 in the chassis frame, whose origin is the rear-axle
#: midpoint). :func:`car_geometry` derives them for another wheelbase/track/wheel radius
#: the way ``scenarios.car.build_model`` does. Purely visual.
CAR_HALF_SIZES: tuple[float, float, float] = (1.85, 0.7, 0.25)
CAR_BOX_OFFSET: tuple[float, float, float] = (1.05, 0.0, 0.3)
_CAR_DEFAULTS = {"wheelbase": 2.1, "track": 1.5, "wheel_radius": 0.3}
_CRUISE_HALF = (2.2, 0.9)       # mjcf/cruise.xml: lead body ahead of its reference point, ego behind
_CART_HALF = (1.0, 0.5)         # mjcf/linear-car.xml chassis
_ROAD_HALF_WIDTH = 1.75         # m, the car's road strip around τ_opt

_FLUSH_ROWS = 512          # send a method's buffered rows once it holds this many steps
_ELLIPSE_POINTS = 49       # points of a closed planar ellipse strip (first == last)
_LANE_SPACING = 4.0        # m between lanes (cruise, linear car)
# state-space radii in UI points (negative = screen size in Rerun): its axes have any units and scale
_UI_POINT = -3.0
_UI_LINE = -1.0


class RecordingError(Exception):
    """A recording is missing, truncated, not a Rerun file, or not an mjadapt recording."""


def application_id(task: str) -> str:
    """``mjadapt-<task>``: one viewer layout per task (characters Rerun rejects become ``-``)."""
    return f"{APPLICATION_PREFIX}-{re.sub(r'[^A-Za-z0-9_-]', '-', task)}"


def method_entity(method: str) -> str:
    """The entity path part of a method spec (``grid@10+cmp`` -> ``grid\\@10\\+cmp``)."""
    import rerun as rr

    return rr.escape_entity_path_part(method)


def method_color(method: str) -> tuple[int, int, int]:
    """RGB colour of a method: fixed for the exact id, else for its optimiser with a shifted
    shade (``grid@10+cmp`` near ``grid``), else a stable hash-based hue."""
    if method in METHOD_COLORS:
        return METHOD_COLORS[method]
    h = int.from_bytes(hashlib.sha1(method.encode()).digest()[:4], "big")
    base = re.split(r"[@+]", method, maxsplit=1)[0]
    if base in METHOD_COLORS and base != method:
        hue, light, sat = colorsys.rgb_to_hls(*(c / 255 for c in METHOD_COLORS[base]))
        light = min(0.85, max(0.2, light + ((h % 5) - 2) * 0.08))
        r, g, b = colorsys.hls_to_rgb(hue, light, sat)
    else:
        r, g, b = colorsys.hsv_to_rgb((h % 360) / 360.0, 0.65, 0.9)
    return (int(r * 255), int(g * 255), int(b * 255))


def _rgba(method: str, alpha: int = 255) -> list[int]:
    return [*method_color(method), alpha]


def car_geometry(wheelbase: float, track: float, wheel_radius: float) -> dict[str, np.ndarray]:
    """Chassis box (half sizes, centre offset in the chassis frame) and wheel centres of the MJCF car."""
    L, half, r = float(wheelbase), float(track) / 2, float(wheel_radius)
    return {
        "half_sizes": np.array([L / 2 + 0.8, max(half - 0.05, 0.2), 0.25]),
        "offset": np.array([L / 2, 0.0, r]),
        "wheels": np.array([[0.0, half, 0.0], [0.0, -half, 0.0], [L, half, 0.0], [L, -half, 0.0]]),
        "wheel_half": np.array([r, 0.1, r]),
    }


# --------------------------------------------------------------------------- geometry


def _rotate_xyzw(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate the vector v (3,) by each unit quaternion q (k, 4), xyzw."""
    u, w = q[:, :3], q[:, 3:4]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def _quat_mul_xyzw(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton products a ⊗ b of quaternion batches (k, 4), xyzw."""
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz], axis=-1)


def ellipse_strips(centers: np.ndarray, S: np.ndarray, n_points: int = _ELLIPSE_POINTS) -> np.ndarray:
    """Closed boundary points (k, n_points, 2) of planar ellipses {x: (x-c)ᵀS⁻¹(x-c) ≤ 1}."""
    S = 0.5 * (S + np.swapaxes(S, 1, 2))
    lam, V = np.linalg.eigh(S)
    L = V * np.sqrt(np.clip(lam, 0.0, None))[:, None, :]          # (k, 2, 2): x = c + L u
    th = np.linspace(0.0, 2 * np.pi, n_points)
    u = np.stack([np.cos(th), np.sin(th)])                          # (2, P)
    return centers[:, None, :] + np.einsum("kij,jp->kpi", L, u)


def path_distance(points: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Distance of each point (k, d) to the polyline ``path`` (P, d): the path error."""
    P = np.asarray(path, dtype=float)
    X = np.asarray(points, dtype=float)
    if len(P) == 1:
        return np.linalg.norm(X - P[0], axis=1)
    a, ab = P[:-1], np.diff(P, axis=0)                              # (P-1, d)
    den = np.maximum(np.einsum("sd,sd->s", ab, ab), 1e-300)
    t = np.clip(np.einsum("ksd,sd->ks", X[:, None, :] - a, ab) / den, 0.0, 1.0)
    near = a + t[..., None] * ab                                    # (k, P-1, d)
    return np.sqrt(np.min(np.einsum("ksd,ksd->ks", X[:, None, :] - near, X[:, None, :] - near), axis=1))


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
    policy_steps: list[int] = field(default_factory=list)
    policy_actions: list[np.ndarray] = field(default_factory=list)
    solve_steps: list[int] = field(default_factory=list)
    solve_ms: list[float] = field(default_factory=list)
    state_set: _SetBuf = field(default_factory=_SetBuf)
    reach_set: _SetBuf = field(default_factory=_SetBuf)
    pose_steps: list[int] = field(default_factory=list)
    pose_pos: list[np.ndarray] = field(default_factory=list)
    pose_quat: list[np.ndarray] = field(default_factory=list)   # xyzw
    extras: dict[str, tuple[list[int], list[float]]] = field(default_factory=dict)
    events: list[tuple[int, str, str]] = field(default_factory=list)   # (step, kind, text)
    path: list[np.ndarray] = field(default_factory=list)        # every state, kept until close
    error_at: dict[int, float] = field(default_factory=dict)   # every tracking error, kept until close
    poses: list[np.ndarray] = field(default_factory=list)       # every chassis position, kept until close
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


def _outside(state: np.ndarray, pair: tuple[np.ndarray, np.ndarray]) -> float | None:
    """(s − c)ᵀ S⁻¹ (s − c) if it exceeds 1 (the state is outside the set), else None."""
    c, S = pair
    d = state - c
    try:
        q = float(d @ np.linalg.solve(0.5 * (S + S.T), d))
    except np.linalg.LinAlgError:
        return None
    return q if np.isfinite(q) and q > 1.0 else None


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


def _property_values(d: dict) -> dict[str, Any]:
    """Flat AnyValues fields of a dict: numbers, bools and strings as they are, the rest as JSON."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if v is None:
            continue
        if isinstance(v, np.generic):
            v = v.item()
        if isinstance(v, (bool, int, float, str)):
            out[k] = v
        else:
            out[k] = json.dumps(v, default=_jsonable, sort_keys=True)
    return out


# --------------------------------------------------------------------------- recorder


class Recorder:
    """Record one run (all methods of one task/variant/seed) into one ``.rrd`` file.

    ``components`` maps a method spec to its components (``{"optimiser", "model",
    "horizon", "compare"}``), stored as properties of ``methods/<m>``; methods without an
    entry carry only their spec. ``geometry`` sizes the car in the world view
    (``wheelbase``, ``track``, ``wheel_radius``; default the deployment car).
    """

    def __init__(self, path: Path, *, task: str, variant: str, env: str, seed: int,
                 methods: list[str], state_names: list[str], action_names: list[str],
                 dt: float, scene: str, planar_indices: tuple[int, int] | None = None,
                 components: dict[str, dict] | None = None, geometry: dict | None = None):
        import rerun as rr

        self._rr = rr
        self.path = Path(path)
        self.task, self.variant, self.env, self.seed = task, variant, env, int(seed)
        self.methods = list(methods)
        if len(set(self.methods)) != len(self.methods):
            raise ValueError(f"duplicate method ids: {self.methods}")
        self.components = {m: dict((components or {}).get(m) or {}) for m in self.methods}
        self._ent = {m: method_entity(m) for m in self.methods}
        self.state_names = list(state_names)
        self.action_names = list(action_names)
        self.n, self.m = len(self.state_names), len(self.action_names)
        self.dt = float(dt)
        if scene not in ("car", "linear-car", "cruise"):
            raise ValueError(f"scene must be 'car', 'linear-car' or 'cruise', got {scene!r}")
        self.scene = scene
        if planar_indices is None:
            planar_indices = (0, 1) if self.n >= 2 else None
        self.planar = tuple(int(i) for i in planar_indices) if planar_indices is not None else None
        if self.planar is not None and (len(self.planar) != 2 or not all(0 <= i < self.n for i in self.planar)):
            raise ValueError(f"planar_indices must be 2 state indices in [0, {self.n}), got {self.planar}")
        geo = {**_CAR_DEFAULTS, **{k: v for k, v in (geometry or {}).items() if k in _CAR_DEFAULTS}}
        self.car = car_geometry(**geo)
        self._closed = False
        self._complete: bool | None = None        # None: decided at close (metrics logged?)
        self._metrics_logged = False
        self._bufs: dict[str, _MethodBuf] = {}
        self._event_keys: set[tuple[str, int, str]] = set()
        self._event_counts: dict[str, dict[str, int]] = {}
        self._reference: np.ndarray | None = None

        self.application_id = application_id(task)
        self.recording_id = f"{task}-{variant}-{env}-s{self.seed}-{uuid.uuid4().hex[:8]}"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.path.with_name(f".{self.path.name}.{uuid.uuid4().hex[:8]}.tmp")
        self.rec = rr.RecordingStream(application_id=self.application_id, recording_id=self.recording_id)
        if not self.rec.is_enabled():
            raise RecordingError(f"{self.path}: Rerun logging is disabled (RERUN=off); run with --no-record")
        try:
            self.rec.save(self._tmp, default_blueprint=self._blueprint())
            self.rec.send_recording_name(f"{task}/{variant} {env} seed {self.seed}")
            self.rec.send_property("run", rr.AnyValues(task=task, variant=variant, env=env, seed=self.seed,
                                                       scene=scene, methods=json.dumps(self.methods)))
            for mth in self.methods:
                self.rec.log(f"methods/{self._ent[mth]}",
                             rr.AnyValues(spec=mth, **_property_values(self.components[mth])),
                             static=True, strict=True)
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
        """τ_opt, shape (T+1, n): reference series, the static paths and τ_opt(k) markers."""
        rr = self._rr
        X = np.asarray(states, dtype=float)
        if X.ndim != 2 or X.shape[1] != self.n:
            raise ValueError(f"reference must have shape (T+1, {self.n}), got {X.shape}")
        self._reference = X
        steps = np.arange(X.shape[0])
        for i in range(self.n):
            self._send(f"series/state/{i}/reference", steps, rr.Scalars.columns(scalars=X[:, i]))
        grey = _rgba("reference")
        if self.planar is not None:
            self.rec.log("state_space/reference", rr.LineStrips2D([self._to2(X)], colors=[grey], radii=[_UI_LINE * 1.6],
                                                                   draw_order=10.0), static=True, strict=True)
            self._send("state_space/reference/now", steps,
                       rr.Points2D.columns(positions=self._to2(X), colors=np.tile([255, 255, 255, 255], (len(steps), 1)),
                                           radii=np.full(len(steps), _UI_POINT * 1.3)))
        self._log_world_reference(X)

    def log_step(self, method: str, step: int, state: np.ndarray, action: np.ndarray | None,
                 error: float, solve_ms: float | None = None,
                 state_set: tuple[np.ndarray, np.ndarray] | None = None,
                 reach_set: tuple[np.ndarray, np.ndarray] | None = None,
                 body_pose: tuple[np.ndarray, np.ndarray] | None = None,
                 extras: dict[str, float] | None = None,
                 policy_action: np.ndarray | None = None) -> None:
        """Buffer one step of one method (sent in blocks; see module docstring).

        ``state_set`` is the set predicted for ``state``; a state outside it is marked
        with an ``outside_state_set`` event here, so callers need not check.
        """
        if self._closed:
            raise RecordingError(f"{self.path}: log_step after close")
        b = self._buf(method)
        step = int(step)
        s = np.asarray(state, dtype=float).reshape(-1)
        if s.shape != (self.n,):
            raise ValueError(f"state must have shape ({self.n},), got {s.shape}")
        b.steps.append(step)
        b.states.append(s)
        b.path.append(s)
        b.errors.append(float(error))
        b.error_at[step] = float(error)
        b.n_steps += 1
        for steps_l, vals_l, a in ((b.action_steps, b.actions, action), (b.policy_steps, b.policy_actions, policy_action)):
            if a is None:
                continue
            a = np.asarray(a, dtype=float).reshape(-1)
            if a.shape != (self.m,):
                raise ValueError(f"action must have shape ({self.m},), got {a.shape}")
            steps_l.append(step)
            vals_l.append(a)
        if solve_ms is not None:
            b.solve_steps.append(step)
            b.solve_ms.append(float(solve_ms))
        for buf, pair in ((b.state_set, state_set), (b.reach_set, reach_set)):
            v = _valid_set(pair, self.n)
            buf.steps.append(step)
            buf.centers.append(None if v is None else v[0])
            buf.shapes.append(None if v is None else v[1])
            if buf is b.state_set and v is not None and np.all(np.isfinite(s)):
                q = _outside(s, v)
                if q is not None:
                    self.log_event(method, step, "outside_state_set",
                                   f"real state outside the predicted set E(μ, ρΣ): (s−μ)ᵀ(ρΣ)⁻¹(s−μ) = {q:.3g} > 1")
        if body_pose is not None:
            pos = np.asarray(body_pose[0], dtype=float).reshape(3)
            w, x, y, z = np.asarray(body_pose[1], dtype=float).reshape(4)
            b.pose_steps.append(step)
            b.pose_pos.append(pos)
            b.pose_quat.append(np.array([x, y, z, w]))
            b.poses.append(pos)
        if extras:
            for k, v in extras.items():
                if v is None:
                    continue
                ks, vs = b.extras.setdefault(k, ([], []))
                ks.append(step)
                vs.append(float(v))
        if b.pending() >= _FLUSH_ROWS:
            self._send_method(method)

    def log_event(self, method: str, step: int, kind: str, text: str = "") -> None:
        """Mark a decision of ``method`` at timeline ``step`` (the row showing the action it
        decided, i.e. k + 1 for the decision taken at s_k). ``kind`` is one of EVENT_KINDS;
        the same (method, step, kind) is recorded once."""
        if self._closed:
            raise RecordingError(f"{self.path}: log_event after close")
        if kind not in EVENT_KINDS:
            raise ValueError(f"unknown event kind {kind!r} (known: {', '.join(EVENT_KINDS)})")
        key = (method, int(step), kind)
        if key in self._event_keys:
            return
        self._event_keys.add(key)
        b = self._buf(method)
        b.events.append((int(step), kind, text))
        counts = self._event_counts.setdefault(method, {})
        counts[kind] = counts.get(kind, 0) + 1     # sent with the next block of log_step rows

    def log_metrics(self, metrics: dict) -> None:
        """Store the whole metrics dict (metrics.json content) as static JSON at ``metrics``,
        and each run's fields as properties of its ``methods/<m>`` entity."""
        rr = self._rr
        text = json.dumps(metrics, indent=2, default=_jsonable)
        self.rec.log("metrics", rr.TextDocument(text, media_type=rr.MediaType.TEXT), static=True, strict=True)
        for run in metrics.get("runs", []) if isinstance(metrics, dict) else []:
            mth = run.get("method")
            if mth in self._ent and isinstance(run.get("components"), dict) and not self.components[mth]:
                self.components[mth] = dict(run["components"])      # specs carried by the metrics rows
                self.rec.log(f"methods/{self._ent[mth]}", rr.AnyValues(**_property_values(run["components"])),
                             static=True, strict=True)
            if mth in self._ent:
                fields = _property_values({k: v for k, v in run.items() if k not in ("method", "components")})
                self.rec.log(f"methods/{self._ent[mth]}", rr.AnyValues(**fields), static=True, strict=True)
        self._metrics_logged = True

    def mark_incomplete(self) -> None:
        """The run was interrupted: the recording will say ``complete: false``."""
        self._complete = False

    def close(self, complete: bool | None = None) -> None:
        """Send buffered data, finalise the file and move it onto ``path``. Idempotent.

        complete: None (default) means complete if ``log_metrics`` was called and
        ``mark_incomplete`` was not; False marks the recording incomplete.
        """
        if self._closed:
            return
        if complete is False:
            self._complete = False
        elif complete is True and self._complete is None:
            self._complete = True
        done = self._metrics_logged if self._complete is None else self._complete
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
                if not done:
                    self.rec.log("events/run", self._rr.TextLog("run interrupted: this recording is incomplete",
                                                                level="ERROR"), static=True, strict=True)
                self._log_meta(steps={m: b.n_steps for m, b in self._bufs.items()}, complete=done)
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
                self.close(complete=False)
            except Exception as e:  # keep the original exception; report ours on it
                if hasattr(exc, "add_note"):
                    exc.add_note(f"recording.close() also failed: {e}")
        return False

    def __del__(self) -> None:
        if getattr(self, "_closed", True):
            return
        with contextlib.suppress(Exception):
            self.close(complete=False)

    # ---------------------------------------------------------------- internals

    def _buf(self, method: str) -> _MethodBuf:
        if method not in self._ent:
            raise ValueError(f"unknown method {method!r}; the recorder was built for {self.methods}")
        b = self._bufs.get(method)
        if b is None:
            b = self._bufs[method] = _MethodBuf()
        return b

    def _times(self, steps: np.ndarray) -> list:
        rr = self._rr
        steps = np.asarray(steps, dtype=np.int64)
        nanos = np.round(steps * (self.dt * 1e9)).astype(np.int64).astype("timedelta64[ns]")
        return [rr.TimeColumn("step", sequence=steps), rr.TimeColumn("sim_time", duration=nanos)]

    def _to2(self, X: np.ndarray) -> np.ndarray:
        """Planar coordinates with the second one negated (y up in Rerun's y-down 2-D view)."""
        assert self.planar is not None
        P = X[..., list(self.planar)].copy()
        P[..., 1] *= -1.0
        return P

    def _lane(self, method: str) -> float:
        return _LANE_SPACING * self.methods.index(method)

    def _send(self, entity: str, steps, columns) -> None:
        self.rec.send_columns(entity, indexes=self._times(np.asarray(steps)), columns=columns, strict=True)

    def _send_method(self, method: str) -> None:
        rr = self._rr
        b = self._bufs[method]
        e = self._ent[method]
        if b.steps:
            steps = np.asarray(b.steps, dtype=np.int64)
            S = np.asarray(b.states)
            for i in range(self.n):
                self._send(f"series/state/{i}/{e}", steps, rr.Scalars.columns(scalars=S[:, i]))
            self._send(f"series/error/{e}", steps, rr.Scalars.columns(scalars=np.asarray(b.errors)))
            if self._reference is not None and self.planar is not None:
                P = list(self.planar)
                ok = np.all(np.isfinite(S[:, P]), axis=1)
                if ok.any():
                    d = path_distance(S[ok][:, P], self._reference[:, P])
                    self._send(f"series/path_error/{e}", steps[ok], rr.Scalars.columns(scalars=d))
            for ent, st, vals in ((f"series/action/{e}", b.action_steps, b.actions),
                                  (f"series/action/{e}/pi_star", b.policy_steps, b.policy_actions)):
                if st:
                    cols = rr.Scalars.columns(scalars=np.asarray(vals).reshape(-1))
                    if self.m > 1:
                        cols = cols.partition([self.m] * len(st))
                    self._send(ent, st, cols)
            if b.solve_steps:
                self._send(f"series/solve_ms/{e}", b.solve_steps, rr.Scalars.columns(scalars=np.asarray(b.solve_ms)))
            for key, (ks, vs) in b.extras.items():
                self._send(self._extra_entity(key, e), ks, rr.Scalars.columns(scalars=np.asarray(vs)))
            if self.planar is not None:
                self._send(f"state_space/{e}/state", steps,
                           rr.Points2D.columns(positions=self._to2(S), colors=np.tile(_rgba(method), (len(steps), 1)),
                                               radii=np.full(len(steps), _UI_POINT)))
            self._send_sets(method, "state_set", b.state_set, alpha=255)
            self._send_sets(method, "reach_set", b.reach_set, alpha=150)
            self._send_world(method, b, S, steps)
        if b.events:
            ev_steps = [s for s, _, _ in b.events]
            texts = [f"[{kind}] {text}".rstrip() for _, kind, text in b.events]
            levels = [EVENT_KINDS[kind] for _, kind, _ in b.events]
            self._send(f"events/{e}", ev_steps, rr.TextLog.columns(text=texts, level=levels))
            # the same events as markers on the tracking-error curve (steps whose error is known)
            for kind in EVENT_KINDS:
                at = [s for s, k, _ in b.events if k == kind and s in b.error_at]
                if at:
                    self._send(f"series/error/{e}/events/{kind}", at,
                               rr.Scalars.columns(scalars=[b.error_at[s] for s in at]))
        # Reset everything except the paths and the set-presence flags.
        nb = _MethodBuf(path=b.path, poses=b.poses, error_at=b.error_at, n_steps=b.n_steps)
        nb.state_set.last_present, nb.reach_set.last_present = b.state_set.last_present, b.reach_set.last_present
        self._bufs[method] = nb

    @staticmethod
    def _extra_entity(key: str, e: str) -> str:
        if key == "gap":
            return f"series/gap/{e}"
        if key == "safe_gap":
            return f"series/gap/safe/{e}"
        return f"series/extra/{key}/{e}"

    def _send_sets(self, method: str, kind: str, buf: _SetBuf, alpha: int) -> None:
        """Planar ellipse strips (exact projections); empty rows where a set stops being given."""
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
        if not rows or self.planar is None:
            return
        P = list(self.planar)
        C = np.asarray(centers).reshape(-1, self.n)
        Sh = np.asarray(shapes).reshape(-1, self.n, self.n)
        k = C.shape[0]
        if k:
            pts = ellipse_strips(C[:, P], Sh[:, P][:, :, P])
            pts[..., 1] *= -1.0
            strips = list(pts)
        else:
            strips = []
        cols = rr.LineStrips2D.columns(strips=strips, colors=np.tile(_rgba(method, alpha), (k, 1)),
                                       radii=np.full(k, _UI_LINE if kind == "state_set" else _UI_LINE * 1.6))
        self._send(f"state_space/{self._ent[method]}/{kind}", rows, cols.partition(lengths))

    # ---- the physical scene

    def _log_world_reference(self, X: np.ndarray) -> None:
        rr = self._rr
        grey = _rgba("reference")
        steps = np.arange(X.shape[0])
        k = len(self.methods)
        if self.scene == "car":
            xy = np.concatenate([X[:, :2], np.zeros((len(X), 1))], axis=1)
            self.rec.log("world/road", rr.LineStrips3D([xy - [0, 0, 0.01]], colors=[[90, 90, 90, 255]],
                                                       radii=[_ROAD_HALF_WIDTH]), static=True, strict=True)
            self.rec.log("world/reference", rr.LineStrips3D([xy], colors=[grey], radii=[0.05]),
                         static=True, strict=True)
            return
        if self.scene == "cruise":
            if "d_rel" not in self.state_names:
                return
            d = X[:, self.state_names.index("d_rel")]
            x_far = -(1.5 * float(np.nanmax(d)) + 20.0) if np.isfinite(d).any() else -150.0
            lanes = [self._lane(mth) for mth in self.methods]
            hy = _CRUISE_HALF[1]
            ego_c = np.stack([np.repeat(-d - _CRUISE_HALF[0], k), np.tile(lanes, len(d))], axis=1)
        else:  # linear car: the rail and a ghost cart at τ_opt's position
            pos = X[:, 0]
            lo, hi = float(np.nanmin(pos)), float(np.nanmax(pos))
            lanes = [self._lane(mth) for mth in self.methods]
            hy = _CART_HALF[1]
            ego_c = np.stack([np.repeat(pos, k), np.tile(lanes, len(pos))], axis=1)
        half = _CRUISE_HALF if self.scene == "cruise" else _CART_HALF
        if self.scene == "cruise":
            x0, x1 = x_far, 5.0 * _CRUISE_HALF[0]
            strips = [np.array([[x0, y + s * 2 * hy], [x1, y + s * 2 * hy]]) for y in lanes for s in (-1, 1)]
        else:
            x0, x1 = lo - 5.0, hi + 5.0
            strips = [np.array([[x0, y + 1.2 * hy], [x1, y + 1.2 * hy]]) for y in lanes]
        self.rec.log("world/road", rr.LineStrips2D(strips, colors=[[120, 120, 120, 255]] * len(strips),
                                                   radii=[0.08] * len(strips), draw_order=1.0),
                     static=True, strict=True)
        cols = rr.Boxes2D.columns(centers=ego_c, half_sizes=np.tile(half, (len(ego_c), 1)),
                                  colors=np.tile([230, 230, 230, 110], (len(ego_c), 1)),
                                  labels=["τ_opt"] * len(ego_c), draw_order=np.full(len(ego_c), 2.0))
        self._send("world/reference", steps, cols.partition([k] * len(steps)))

    def _send_world(self, method: str, b: _MethodBuf, S: np.ndarray, steps: np.ndarray) -> None:
        rr = self._rr
        e = self._ent[method]
        col = _rgba(method)
        if self.scene == "car" and b.pose_steps:
            k = len(b.pose_steps)
            Q = np.asarray(b.pose_quat)
            Q = Q / np.linalg.norm(Q, axis=1, keepdims=True)
            pos = np.asarray(b.pose_pos)
            self._send(f"world/{e}/chassis", b.pose_steps,
                       rr.Boxes3D.columns(half_sizes=np.tile(self.car["half_sizes"], (k, 1)),
                                          centers=pos + _rotate_xyzw(Q, self.car["offset"]), quaternions=Q,
                                          colors=np.tile(col, (k, 1))))
            # wheels: rear with the chassis, front turned by the applied steering of that row
            steer = dict(zip(b.action_steps, (float(a[0]) for a in b.actions)))
            phi = np.array([steer.get(s, 0.0) for s in b.pose_steps])
            Lw, half = self.car["wheels"][2, 0], self.car["wheels"][0, 1]
            t = np.tan(np.clip(phi, -1.4, 1.4))
            left = np.arctan2(Lw * t, Lw - half * t)
            right = np.arctan2(Lw * t, Lw + half * t)
            centers, quats = [], []
            for j, ang in enumerate((np.zeros(k), np.zeros(k), left, right)):
                qz = np.stack([np.zeros(k), np.zeros(k), np.sin(ang / 2), np.cos(ang / 2)], axis=1)
                quats.append(_quat_mul_xyzw(Q, qz))
                centers.append(pos + _rotate_xyzw(Q, self.car["wheels"][j]))
            C = np.stack(centers, axis=1).reshape(-1, 3)
            W = np.stack(quats, axis=1).reshape(-1, 4)
            self._send(f"world/{e}/wheels", b.pose_steps,
                       rr.Boxes3D.columns(half_sizes=np.tile(self.car["wheel_half"], (4 * k, 1)), centers=C,
                                          quaternions=W, colors=np.tile([25, 25, 25, 255], (4 * k, 1))
                                          ).partition([4] * k))
        elif self.scene == "cruise":
            self._send_road(method, b)
        elif self.scene == "linear-car":
            ok = np.isfinite(S[:, 0])
            if ok.any():
                n_ok = int(ok.sum())
                self._send(f"world/{e}/cart", steps[ok],
                           rr.Boxes2D.columns(centers=np.stack([S[ok, 0], np.full(n_ok, self._lane(method))], axis=1),
                                              half_sizes=np.tile(_CART_HALF, (n_ok, 1)),
                                              colors=np.tile(col, (n_ok, 1)), labels=[method] * n_ok,
                                              draw_order=np.full(n_ok, 3.0)))

    def _send_road(self, method: str, b: _MethodBuf) -> None:
        """Cruise: lead and ego boxes in the lead's frame (lead's rear bumper at x = 0), D_safe marker."""
        rr = self._rr
        e = self._ent[method]
        lane = self._lane(method)
        ex = b.extras
        if "lead_x" in ex and "ego_x" in ex:
            lead = dict(zip(*ex["lead_x"]))
            rel = [(s, ego - lead[s]) for s, ego in zip(*ex["ego_x"]) if s in lead]
        elif "gap" in ex:
            rel = [(s, -g) for s, g in zip(*ex["gap"])]
        else:
            return
        rel = [(s, x) for s, x in rel if np.isfinite(x)]
        if not rel:
            return
        steps = np.asarray([s for s, _ in rel])
        xs = np.asarray([x for _, x in rel])
        k = len(steps)
        hx, hy = _CRUISE_HALF
        half = np.tile([hx, hy], (k, 1))
        self._send(f"world/{e}/ego", steps,
                   rr.Boxes2D.columns(centers=np.stack([xs - hx, np.full(k, lane)], axis=1), half_sizes=half,
                                      colors=np.tile(_rgba(method), (k, 1)), labels=[method] * k,
                                      draw_order=np.full(k, 3.0)))
        self._send(f"world/{e}/lead", steps,
                   rr.Boxes2D.columns(centers=np.tile([hx, lane], (k, 1)), half_sizes=half,
                                      colors=np.tile([200, 200, 200, 255], (k, 1)), labels=["lead"] * k,
                                      draw_order=np.full(k, 3.0)))
        if "safe_gap" in ex:
            ss, dv = ex["safe_gap"]
            strips = [np.array([[-d, lane - 1.5 * hy], [-d, lane + 1.5 * hy]]) for d in dv]
            self._send(f"world/{e}/safe", ss,
                       rr.LineStrips2D.columns(strips=strips, colors=np.tile([255, 60, 60, 255], (len(ss), 1)),
                                               radii=np.full(len(ss), 0.15), labels=["D_safe"] * len(ss)))

    def _log_paths(self) -> None:
        rr = self._rr
        for method, b in self._bufs.items():
            e = self._ent[method]
            col = [_rgba(method)]
            if self.planar is not None and len(b.path) >= 2:
                X = np.asarray(b.path)
                self.rec.log(f"state_space/{e}/path", rr.LineStrips2D([self._to2(X)], colors=col, radii=[_UI_LINE]),
                             static=True, strict=True)
            if self.scene == "car" and len(b.poses) >= 2:
                P = np.asarray(b.poses).copy()
                P[:, 2] = 0.02
                self.rec.log(f"world/{e}/path", rr.LineStrips3D([P], colors=col, radii=[0.04]),
                             static=True, strict=True)

    def _log_meta(self, steps: dict[str, int] | None, complete: bool = False) -> None:
        rr = self._rr
        meta = {
            "format": FORMAT_VERSION, "task": self.task, "variant": self.variant, "env": self.env,
            "seed": self.seed, "methods": self.methods, "components": self.components,
            "state_names": self.state_names, "action_names": self.action_names, "dt": self.dt,
            "scene": self.scene, "planar_indices": self.planar, "application_id": self.application_id,
            "complete": bool(complete), "steps": steps,
            "events": {m: dict(sorted(c.items())) for m, c in self._event_counts.items()},
        }
        self.rec.log("meta", rr.TextDocument(json.dumps(meta, indent=2), media_type=rr.MediaType.TEXT),
                     static=True, strict=True)

    def _log_static_styles(self) -> None:
        rr = self._rr
        lines = [("reference", f"series/state/{i}/reference", "τ_opt", 2.5, 255) for i in range(self.n)]
        for mth in self.methods:
            e = self._ent[mth]
            lines += [(mth, f"series/state/{i}/{e}", mth, 1.5, 255) for i in range(self.n)]
            lines += [(mth, f"series/error/{e}", mth, 1.5, 255), (mth, f"series/path_error/{e}", mth, 1.5, 255),
                      (mth, f"series/solve_ms/{e}", mth, 1.5, 255)]
            if self.scene == "cruise":
                lines += [(mth, f"series/gap/{e}", f"gap {mth}", 1.5, 255),
                          (mth, f"series/gap/safe/{e}", f"D_safe {mth}", 0.75, 255)]
        for mth in self.methods:
            for kind, marker in _EVENT_MARKERS.items():
                self.rec.log(f"series/error/{self._ent[mth]}/events/{kind}",
                             rr.SeriesPoints(colors=[_rgba(mth)], markers=[marker], names=[f"{mth}: {kind}"],
                                             marker_sizes=[2.5]), static=True, strict=True)
        for mth, ent, name, w, alpha in lines:
            self.rec.log(ent, rr.SeriesLines(colors=[_rgba(mth, alpha)], names=[name], widths=[w]),
                         static=True, strict=True)
        for mth in self.methods:
            e = self._ent[mth]
            for ent, label, w, alpha in ((f"series/action/{e}", f"{mth} applied", 1.8, 255),
                                         (f"series/action/{e}/pi_star", f"{mth} π*", 1.0, 130)):
                names = [label] if self.m == 1 else [f"{label} {a}" for a in self.action_names]
                self.rec.log(ent, rr.SeriesLines(colors=[_rgba(mth, alpha)] * self.m, names=names,
                                                 widths=[w] * self.m), static=True, strict=True)

    def _blueprint(self):
        import rerun.blueprint as rrb

        if self.scene == "car":
            world = rrb.Spatial3DView(origin="world", name="world (m): road, chassis, wheels")
        elif self.scene == "cruise":
            world = rrb.Spatial2DView(origin="world", name="world (m): road in the lead car's frame, a lane per method")
        else:
            world = rrb.Spatial2DView(origin="world", name="world (m): cart on its rail, a lane per method")
        spatial = [world]
        if self.planar is not None:
            a, b = (self.state_names[i] for i in self.planar)
            spatial.append(rrb.Spatial2DView(
                origin="state_space", name=f"state space: {a} → right, {b} ↑ up (τ_opt, states, sets)"))
        series = [rrb.TimeSeriesView(origin=f"series/state/{i}", name=nm) for i, nm in enumerate(self.state_names)]
        series.append(rrb.TimeSeriesView(origin="series/action",
                                         name="action: applied and π* (" + ", ".join(self.action_names) + ")"))
        series.append(rrb.TimeSeriesView(origin="series/error", name="tracking error ‖τ_opt − s‖₂"))
        if self.planar is not None:
            series.append(rrb.TimeSeriesView(origin="series/path_error", name="path error (state-space view)"))
        series.append(rrb.TimeSeriesView(origin="series/solve_ms", name="decision time (ms)"))
        if self.scene == "cruise":
            series.append(rrb.TimeSeriesView(origin="series/gap", name="gap and D_safe (m)"))
        return rrb.Blueprint(
            rrb.Horizontal(
                rrb.Vertical(*spatial),
                rrb.Vertical(
                    rrb.Grid(*series, grid_columns=2),
                    rrb.Horizontal(rrb.TextLogView(origin="events", name="decisions (events)"),
                                   rrb.TextDocumentView(origin="metrics", name="metrics"),
                                   column_shares=[1.4, 1.0]),
                    row_shares=[3.0, 1.0]),
                column_shares=[1.0, 1.3],
            ),
            rrb.TimePanel(timeline="step"),
            collapse_panels=False,
        )


# --------------------------------------------------------------------------- reading


def _is_ours(app_id: str) -> bool:
    return app_id == APPLICATION_PREFIX or app_id.startswith(APPLICATION_PREFIX + "-")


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
            rec = next((r for r in recs if _is_ours(r.application_id)), None)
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


def _entity(entity: str) -> str:
    return "/" + entity.lstrip("/")


def _rows(store, entity: str, component: str, *, static: bool | None = None) -> list[tuple[int | None, Any]]:
    """(step or None for static, value) rows of one component of one entity, in stored order."""
    ent = _entity(entity)
    out: list[tuple[int | None, Any]] = []
    for c in store.stream().filter(content=ent).to_chunks():
        if c.entity_path != ent or (static is not None and c.is_static != static):
            continue
        rb = c.to_record_batch()
        if component not in rb.schema.names:
            continue
        vals = rb.column(component).to_pylist()
        steps = rb.column("step").to_pylist() if "step" in rb.schema.names else [None] * len(vals)
        out += [(None if c.is_static else s, v) for s, v in zip(steps, vals)]
    return out


def _static_text(store, entity: str) -> str | None:
    rows = [v for _, v in _rows(store, entity, "TextDocument:text", static=True) if v]
    return rows[-1][-1] if rows else None


def _properties(store, entity: str) -> dict[str, Any]:
    """The static AnyValues of an entity, field -> value (the latest write wins)."""
    ent = _entity(entity)
    out: dict[str, Any] = {}
    for c in store.stream().filter(content=ent, is_static=True).to_chunks():
        if c.entity_path != ent:
            continue
        rb = c.to_record_batch()
        for name in rb.schema.names:
            if name.startswith("rerun.") or ":" in name:
                continue
            vals = [v for v in rb.column(name).to_pylist() if v]
            if vals:
                out[name] = vals[-1][0]
    return out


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

    Returns ``{"application_id", "recording_id", "task", "variant", "complete", "methods",
    "components", "steps", "events", "entities", "metrics", "blueprints", "meta"}``;
    ``entities`` maps entity path (no leading ``/``) to its sorted component identifiers;
    ``steps`` is the largest number of steps logged for one method; ``events`` counts the
    decision events per method and kind; ``metrics`` is ``None`` if ``log_metrics`` was
    never called (an interrupted run); ``complete`` is False for an interrupted run.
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
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise RecordingError(f"{path}: unreadable recording ({msg})") from None
    return {
        "application_id": rec.application_id,
        "recording_id": rec.recording_id,
        "task": meta.get("task"),
        "variant": meta.get("variant"),
        "complete": bool(meta.get("complete")),
        "methods": methods,
        "components": meta.get("components") or {},
        "steps": int(steps),
        "events": meta.get("events") or {},
        "entities": entities,
        "metrics": metrics,
        "blueprints": len(bps),
        "meta": meta,
    }


def read_scalar_series(path: Path, entity: str) -> tuple[np.ndarray, np.ndarray]:
    """(steps, values) of a Scalars entity, sorted by step; values (N,) or (N, k) for k per row."""
    path = Path(path)
    _, _, _, store = _open(path)
    ent = _entity(entity)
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


def read_events(path: Path) -> list[dict]:
    """Every decision event: ``{"method", "step", "kind", "level", "text"}``, by method then step."""
    _, _, _, store = _open(Path(path))
    meta = json.loads(_static_text(store, "meta") or "{}")
    out = []
    for mth in meta.get("methods", []):
        ent = f"events/{method_entity(mth)}"
        levels = [v for _, v in _rows(store, ent, "TextLog:level")]
        for (step, text), lv in zip(_rows(store, ent, "TextLog:text"), levels):
            t = text[0] if text else ""
            kind = t[1:t.index("]")] if t.startswith("[") and "]" in t else ""
            out.append({"method": mth, "step": step, "kind": kind, "level": lv[0] if lv else None, "text": t})
    return sorted(out, key=lambda e: (meta["methods"].index(e["method"]), e["step"]))


def read_strips(path: Path, entity: str) -> dict[int | None, list[np.ndarray]]:
    """LineStrips2D/3D of an entity: {step (None when static): [strip (P, d), ...]}."""
    _, _, _, store = _open(Path(path))
    out: dict[int | None, list[np.ndarray]] = {}
    for comp in ("LineStrips2D:strips", "LineStrips3D:strips"):
        for step, v in _rows(store, entity, comp):
            out[step] = [np.asarray(s, dtype=float) for s in (v or [])]
    return out


def read_boxes(path: Path, entity: str) -> dict[int, dict[str, np.ndarray]]:
    """Boxes2D/3D of an entity: {step: {"centers", "half_sizes"[, "quaternions"]}}."""
    _, _, _, store = _open(Path(path))
    out: dict[int, dict[str, np.ndarray]] = {}
    for arch in ("Boxes2D", "Boxes3D"):
        for key in ("centers", "half_sizes", "quaternions"):
            for step, v in _rows(store, entity, f"{arch}:{key}", static=False):
                if v is not None:
                    out.setdefault(step, {})[key] = np.asarray(v, dtype=float)
    return out


# --------------------------------------------------------------------------- summaries


def _fmt(v: Any) -> str:
    from mjadapt.style import number

    if isinstance(v, dict):
        return ", ".join(f"{k}: {_fmt(x)}" for k, x in v.items()) or "-"
    return number(v, none="-")


def _metric_rows(runs: list[dict], dicts: bool = False) -> list[str]:
    """Metric names of a list of runs in first-seen order: the scalar ones, or the dict ones."""
    keys: list[str] = []
    for r in runs:
        for k, v in r.items():
            if k in ("method", "components") or k in keys:
                continue
            if isinstance(v, dict) if dicts else (v is None or isinstance(v, (bool, int, float, str))):
                keys.append(k)
    scalar_somewhere = {k for r in runs for k, v in r.items() if v is not None and not isinstance(v, dict)}
    return [k for k in keys if k not in scalar_somewhere] if dicts else keys


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    fmt = lambda r: "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))
    return [fmt(header), *(fmt(r) for r in rows)]


def summary_text(info: dict, path: Path | str | None = None) -> str:
    """A short human summary of :func:`inspect_recording`'s result: run, methods, events, metrics."""
    meta = info.get("meta") or {}
    head = f"{path}: " if path is not None else ""
    lines = [f"{head}task {info.get('task')}, variant {info.get('variant')}, env {meta.get('env')}, "
             f"seed {meta.get('seed')}  ({info['application_id']}, recording {info['recording_id']})"]
    lines.append("complete: yes" if info.get("complete") else
                 "complete: NO - the run was interrupted; metrics and later steps are missing")
    steps = meta.get("steps") or {}
    lines.append(f"steps: {info['steps']}" + ("" if len(set(steps.values())) <= 1 else
                                                "  (" + ", ".join(f"{m} {n}" for m, n in steps.items()) + ")"))
    lines.append("methods:")
    for m in info["methods"]:
        comp = info.get("components", {}).get(m) or {}
        ev = info.get("events", {}).get(m) or {}
        desc = ", ".join(f"{k} {_fmt(v)}" for k, v in comp.items())
        evs = ", ".join(f"{k} {n}" for k, n in ev.items()) or "none"
        lines.append(f"  {m}" + (f"  [{desc}]" if desc else "") + f"  events: {evs}")
    runs = (info.get("metrics") or {}).get("runs") or []
    if runs:
        names = [r.get("method", "?") for r in runs]
        lines.append("metrics:")
        lines += ["  " + s for s in _table(["metric", *names],
                                           [[k, *(_fmt(r.get(k)) for r in runs)] for k in _metric_rows(runs)])]
        for k in _metric_rows(runs, dicts=True):
            lines.append(f"  {k}:")
            lines += [f"    {n}: {_fmt(r.get(k))}" for n, r in zip(names, runs) if r.get(k)]
    else:
        lines.append("metrics: none stored")
    return "\n".join(lines)


def compare_recordings(a: Path, b: Path) -> dict:
    """Two recordings' metrics side by side; a RecordingError unless task and variant match.

    Returns ``{"task", "variant", "a": info, "b": info, "methods": {m: {metric: [a, b]}}}``.
    """
    ia, ib = inspect_recording(Path(a)), inspect_recording(Path(b))
    if (ia["task"], ia["variant"]) != (ib["task"], ib["variant"]):
        raise RecordingError(f"{b}: cannot compare: task/variant {ib['task']}/{ib['variant']} "
                             f"differs from {a}: {ia['task']}/{ia['variant']}")
    ra = {r["method"]: r for r in (ia["metrics"] or {}).get("runs", [])}
    rb = {r["method"]: r for r in (ib["metrics"] or {}).get("runs", [])}
    methods: dict[str, dict[str, list]] = {}
    for m in list(dict.fromkeys([*ia["methods"], *ib["methods"]])):
        x, y = ra.get(m, {}), rb.get(m, {})
        methods[m] = {k: [x.get(k), y.get(k)] for k in _metric_rows([x, y]) + _metric_rows([x, y], dicts=True)}
    return {"task": ia["task"], "variant": ia["variant"], "a": ia, "b": ib, "methods": methods}


def compare_text(cmp: dict, a: Path | str = "A", b: Path | str = "B") -> str:
    """The metrics of :func:`compare_recordings`, one table per method: A, B and B − A."""
    lines = [f"task {cmp['task']}, variant {cmp['variant']}",
             f"  A = {a} ({cmp['a']['recording_id']}, {cmp['a']['steps']} steps"
             f"{'' if cmp['a']['complete'] else ', INCOMPLETE'})",
             f"  B = {b} ({cmp['b']['recording_id']}, {cmp['b']['steps']} steps"
             f"{'' if cmp['b']['complete'] else ', INCOMPLETE'})"]
    for m, rows in cmp["methods"].items():
        lines.append(f"{m}:")
        if not rows:
            lines.append("  no metrics in either recording")
            continue
        table, dicts = [], []
        for k, (x, y) in rows.items():
            if isinstance(x, dict) or isinstance(y, dict):
                dicts += [f"  {k}:", f"    A: {_fmt(x)}", f"    B: {_fmt(y)}"]
                continue
            num = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (x, y))
            table.append([k, _fmt(x), _fmt(y), f"{y - x:+.4g}" if num else ""])
        lines += ["  " + s for s in _table(["metric", "A", "B", "B - A"], table)] + dicts
    return "\n".join(lines)
