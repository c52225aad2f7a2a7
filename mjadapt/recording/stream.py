"""The recorder: one Rerun stream per run, buffered per method, finalised atomically.

The stream writes into a hidden temp file next to ``path`` that ``close()`` moves
onto ``path`` (Ctrl-C is held back meanwhile), so a file at ``path`` always has its
footer. Per-step data is buffered per method and sent with ``send_columns`` in
blocks (the paths once, at close), so ``log_step`` costs a few µs. What the world
looks like is the scene's (:mod:`mjadapt.scenarios.scene`); this module draws the
series, the state-space view and the events, which every task has.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import threading
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

import mjadapt.recording.series as series
import mjadapt.recording.sets as sets
import mjadapt.recording.state_space as state_space
from mjadapt.geometry import quat_wxyz_to_xyzw
from mjadapt.recording.blueprint import blueprint
from mjadapt.recording.buffers import SET_KINDS, StepRows, outside, valid_set
from mjadapt.recording.conventions import (EVENT_KINDS, FORMAT_VERSION, RecordingError, application_id, json_default,
                                           method_entity, property_values, rgba)
from mjadapt.scenarios.scene import Scene

_FLUSH_ROWS = 512          # send a method's buffered rows once it holds this many steps


class Recorder:
    """Record one run (all methods of one task/variant/seed) into one ``.rrd`` file.

    ``scene`` draws the world (:func:`mjadapt.scenarios.scene.scene_of`; default: no world
    view) and names the state-space projection unless ``planar_indices`` does.
    ``components`` maps a method spec to its components (``{"optimiser", "model",
    "horizon", "compare", "safe"}``), stored as properties of ``methods/<m>``; methods without an
    entry carry only their spec. ``constraints``: the task's declared safety constraints
    (mjadapt.safety.constraints), drawn in both state-space views; ``tube_shapes``: the
    calibrated Q_k (H, n, n) of the world tubes (mjadapt.recording.sets).

    Scenes draw through ``rr`` (the rerun module), :meth:`send`, :meth:`log_static`,
    :meth:`entity`, :meth:`rgba`, ``methods`` and ``state_names``.
    """

    def __init__(self, path: Path, *, task: str, variant: str, env: str, seed: int,
                 methods: list[str], state_names: list[str], action_names: list[str],
                 dt: float, scene: Scene | None = None, planar_indices: tuple[int, int] | None = None,
                 components: dict[str, dict] | None = None, constraints=(), tube_shapes=None):
        import rerun as rr  # heavy (~0.5 s) and optional: loaded only when a run records

        self.rr = rr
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
        if scene is not None and not isinstance(scene, Scene):
            raise TypeError(f"scene must be a mjadapt.scenarios.scene.Scene (scene_of(task)), got {scene!r}")
        self.scene = scene if scene is not None else Scene()
        if planar_indices is None:
            planar_indices = self.scene.planar_indices(self.state_names)
        self.planar = tuple(int(i) for i in planar_indices) if planar_indices is not None else None
        if self.planar is not None and (len(self.planar) != 2 or not all(0 <= i < self.n for i in self.planar)):
            raise ValueError(f"planar_indices must be 2 state indices in [0, {self.n}), got {self.planar}")
        self.triple = self.scene.space_indices(self.state_names)
        self.constraints = list(constraints or ())
        self.tube_shapes = None if tube_shapes is None else np.asarray(tube_shapes, float)
        self._closed = False
        self._complete: bool | None = None        # None: decided at close (metrics logged?)
        self._metrics_logged = False
        self._bufs: dict[str, StepRows] = {}
        self._event_keys: set[tuple[str, int, str]] = set()
        self._event_counts: dict[str, dict[str, int]] = {}
        self.reference: np.ndarray | None = None   # τ_opt once logged (the path error's path)

        self.application_id = application_id(task)
        self.recording_id = f"{task}-{variant}-{env}-s{self.seed}-{uuid.uuid4().hex[:8]}"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.path.with_name(f".{self.path.name}.{uuid.uuid4().hex[:8]}.tmp")
        self.rec = rr.RecordingStream(application_id=self.application_id, recording_id=self.recording_id)
        if not self.rec.is_enabled():
            raise RecordingError(f"{self.path}: Rerun logging is disabled (RERUN=off); run with --no-record")
        try:
            self.rec.save(self._tmp, default_blueprint=blueprint(self.scene, self.state_names, self.action_names,
                                                                 self.planar, self.triple))
            self.rec.send_recording_name(f"{task}/{variant} {env} seed {self.seed}")
            self.rec.send_property("run", rr.AnyValues(task=task, variant=variant, env=env, seed=self.seed,
                                                       scene=self.scene.name, methods=json.dumps(self.methods)))
            for mth in self.methods:
                self.log_static(f"methods/{self._ent[mth]}",
                                rr.AnyValues(spec=mth, **property_values(self.components[mth])))
            series.log_styles(self)
            if self.tube_shapes is not None:
                sets.log_tube_shapes(self, self.tube_shapes)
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
        rr = self.rr
        X = np.asarray(states, dtype=float)
        if X.ndim != 2 or X.shape[1] != self.n:
            raise ValueError(f"reference must have shape (T+1, {self.n}), got {X.shape}")
        self.reference = X
        steps = np.arange(X.shape[0])
        for i in range(self.n):
            self.send(f"series/state/{i}/reference", steps, rr.Scalars.columns(scalars=X[:, i]))
        if self.planar is not None:
            state_space.log_reference(self, X)
        sets.log_reference_3d(self, X)
        sets.log_constraints(self, self.constraints, X)
        self.scene.log_world_reference(self, X)

    def log_step(self, method: str, step: int, state: np.ndarray, action: np.ndarray | None,
                 error: float, solve_ms: float | None = None,
                 state_set: tuple[np.ndarray, np.ndarray] | None = None,
                 reach_set: tuple[np.ndarray, np.ndarray] | None = None,
                 body_pose: tuple[np.ndarray, np.ndarray] | None = None,
                 extras: dict[str, float] | None = None,
                 policy_action: np.ndarray | None = None, world: dict | None = None) -> None:
        """Buffer one step of one method (sent in blocks; see the module doc).

        ``body_pose`` is (position (3,), quaternion wxyz as MuJoCo gives it). ``state_set``
        is the set predicted for ``state``; a state outside it is marked with an
        ``outside_state_set`` event here, so callers need not check. ``world``: the world
        sets of the action that led to ``state`` (mjadapt.safety.world.WorldSets.last:
        ``reach``, ``certified_world``, ``tube`` = (centres (H, n), radii (H,))).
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
        world = world or {}
        for buf, pair in ((b.state_set, state_set), (b.reach_set, reach_set), (b.world_set, world.get("reach")),
                          (b.certified_world, world.get("certified_world"))):
            v = valid_set(pair, self.n)
            buf.steps.append(step)
            buf.centers.append(None if v is None else v[0])
            buf.shapes.append(None if v is None else v[1])
            if buf is b.state_set and v is not None and np.all(np.isfinite(s)):
                q = outside(s, v)
                if q is not None:
                    self.log_event(method, step, "outside_state_set",
                                   f"real state outside the predicted set E(μ, ρΣ): (s−μ)ᵀ(ρΣ)⁻¹(s−μ) = {q:.3g} > 1")
        if world.get("tube") is not None and self.tube_shapes is not None:
            b.tube_steps.append(step)
            b.tube_centres.append(np.asarray(world["tube"][0], float))
            b.tube_radii.append(np.asarray(world["tube"][1], float))
        if body_pose is not None:
            pos = np.asarray(body_pose[0], dtype=float).reshape(3)
            b.pose_steps.append(step)
            b.pose_pos.append(pos)
            b.pose_quat.append(quat_wxyz_to_xyzw(body_pose[1]))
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
        rr = self.rr
        text = json.dumps(metrics, indent=2, default=json_default)
        self.log_static("metrics", rr.TextDocument(text, media_type=rr.MediaType.TEXT))
        for run in metrics.get("runs", []) if isinstance(metrics, dict) else []:
            mth = run.get("method")
            if mth in self._ent and isinstance(run.get("components"), dict) and not self.components[mth]:
                self.components[mth] = dict(run["components"])      # specs carried by the metrics rows
                self.log_static(f"methods/{self._ent[mth]}", rr.AnyValues(**property_values(run["components"])))
            if mth in self._ent:
                fields = property_values({k: v for k, v in run.items() if k not in ("method", "components")})
                self.log_static(f"methods/{self._ent[mth]}", rr.AnyValues(**fields))
        self._metrics_logged = True

    def mark_incomplete(self) -> None:
        """The run was interrupted: the recording will say ``complete: false``."""
        self._complete = False

    def close(self, complete: bool | None = None, path: Path | None = None) -> None:
        """Send buffered data, finalise the file and move it onto ``path`` (default: the
        recorder's own; the runner names another when an unfinished rerun must not replace a
        finished recording). Idempotent.

        complete: None (default) means complete if ``log_metrics`` was called and
        ``mark_incomplete`` was not; False marks the recording incomplete.
        """
        if self._closed:
            return
        if path is not None:
            self.path = Path(path)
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
                    self.log_static("events/run", self.rr.TextLog("run interrupted: this recording is incomplete",
                                                                  level="ERROR"))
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

    # ---------------------------------------------------------------- for scenes and views

    def entity(self, method: str) -> str:
        """The escaped entity path part of a method spec."""
        return self._ent[method]

    @staticmethod
    def rgba(method: str, alpha: int = 255) -> list[int]:
        """A method's colour (``"reference"``: τ_opt's) with an alpha."""
        return rgba(method, alpha)

    def send(self, entity: str, steps, columns) -> None:
        """Columns of per-step rows on the ``step`` and ``sim_time`` (``step * dt``) timelines."""
        self.rec.send_columns(entity, indexes=self._times(np.asarray(steps)), columns=columns, strict=True)

    def log_static(self, entity: str, archetype: Any) -> None:
        """A static (timeless) archetype."""
        self.rec.log(entity, archetype, static=True, strict=True)

    # ---------------------------------------------------------------- internals

    def _buf(self, method: str) -> StepRows:
        if method not in self._ent:
            raise ValueError(f"unknown method {method!r}; the recorder was built for {self.methods}")
        b = self._bufs.get(method)
        if b is None:
            b = self._bufs[method] = StepRows()
        return b

    def _times(self, steps: np.ndarray) -> list:
        rr = self.rr
        steps = np.asarray(steps, dtype=np.int64)
        nanos = np.round(steps * (self.dt * 1e9)).astype(np.int64).astype("timedelta64[ns]")
        return [rr.TimeColumn("step", sequence=steps), rr.TimeColumn("sim_time", duration=nanos)]

    def _send_method(self, method: str) -> None:
        b = self._bufs[method]
        if b.steps:
            steps = np.asarray(b.steps, dtype=np.int64)
            S = np.asarray(b.states)
            series.send_block(self, method, b, steps, S)
            if self.planar is not None:
                state_space.send_states(self, method, steps, S)
            sets.send_states_3d(self, method, steps, S)
            for kind in SET_KINDS:   # whole and in 3-D first: the planar one updates the presence flag
                sets.send_sets(self, method, kind, getattr(b, kind))
                state_space.send_sets(self, method, kind, getattr(b, kind), alpha=sets.WHOLE_SETS[kind])
            sets.send_tubes(self, method, b.tube_steps, b.tube_centres, b.tube_radii)
            self.scene.send_world(self, method, b)
        if b.events:
            series.send_events(self, method, b)
        self._bufs[method] = b.next_block()

    def _log_paths(self) -> None:
        for method, b in self._bufs.items():
            if self.planar is not None:
                state_space.log_path(self, method, b.path)
            self.scene.log_paths(self, method, b)

    def _log_meta(self, steps: dict[str, int] | None, complete: bool = False) -> None:
        rr = self.rr
        meta = {
            "format": FORMAT_VERSION, "task": self.task, "variant": self.variant, "env": self.env,
            "seed": self.seed, "methods": self.methods, "components": self.components,
            "state_names": self.state_names, "action_names": self.action_names, "dt": self.dt,
            "scene": self.scene.name, "planar_indices": self.planar, "application_id": self.application_id,
            "complete": bool(complete), "steps": steps,
            "events": {m: dict(sorted(c.items())) for m, c in self._event_counts.items()},
        }
        self.log_static("meta", rr.TextDocument(json.dumps(meta, indent=2), media_type=rr.MediaType.TEXT))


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
