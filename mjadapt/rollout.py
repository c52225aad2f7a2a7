"""Noise-free candidate rollouts of a deployment env through ``mujoco.rollout``.

The oracles score candidate action sequences on the real MuJoCo model from
the env's current state. Stepping copies of the physics one by one from
Python cost ~0.15 ms a control step (dm_control's step plus named-index
writes); ``mujoco.rollout`` steps a whole batch in C, multi-threaded.

Exactly what ``DeploymentEnvironment.step`` does with noise off, per control
step: the task's ``before_step`` writes the controls (clipped action -> ctrl,
which may depend on the control-step index, e.g. the cruise lead car), the
physics takes ``n_sub_steps`` substeps with that ctrl, and the task's
``after_step`` / ``update`` / ``state`` map MuJoCo to the task state. The
MuJoCo state is ``mjSTATE_FULLPHYSICS`` (qpos, qvel, actuator activations of
the filter actuators, time), with the live data's constraint warm start.
Task-side bookkeeping (the cruise ∫v_err) is replayed on a scratch copy of the
physics; tasks without an ``update`` hook only map the requested steps.

The controls of a whole sequence are computed before the rollout, so they may
depend on the action, the step index and task-side variables but not on the
MuJoCo state (true of every scenario here). `Rollout` checks that once on two
different states and refuses a task that reads the state in ``apply_action``
(an inner feedback loop); callers then step the env instead.
"""
from __future__ import annotations

import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from mjadapt import envvars
from mjadapt.scenarios.base import DeploymentTask

FULL = mujoco.mjtState.mjSTATE_FULLPHYSICS


class StateDependentControls(ValueError):
    """The task's controls read the MuJoCo state: they cannot be precomputed for a rollout."""


class Rollout:
    """Batched noise-free rollouts of one deployment env (build once per env, reuse per step).

    threads: default ``MJADAPT_ROLLOUT_THREADS`` (:func:`mjadapt.envvars.rollout_threads`: the
    cores, at most 2; a scheduler running several jobs per machine sets 1), read here, not
    on import, and an EnvVarError if invalid.
    """

    def __init__(self, env, threads: int | None = None):
        threads = envvars.rollout_threads() if threads is None else threads
        self.env = env
        physics = env.physics
        self.model = physics.model.ptr
        self.n_sub = int(env._n_sub_steps)  # dm_control: substeps per control step
        self.scratch = physics.copy(share_model=True)  # task-side maps, never the live physics
        self.threads = threads
        self.datas = [mujoco.MjData(self.model) for _ in range(max(threads, 1))]
        self.pool = mj_rollout.Rollout(nthread=threads if threads > 1 else 0)
        self.nstate = mujoco.mj_stateSize(self.model, FULL)
        task = env.task
        self.replay = type(task).update is not DeploymentTask.update  # per-step task state
        self.step_dependent = bool(getattr(task, "step_dependent_controls", True))
        if self._controls_read_state(task):
            self.close()
            raise StateDependentControls(f"{type(task).__name__}.apply_action reads the MuJoCo state: "
                                         "its controls cannot be precomputed for mujoco.rollout")
        if not self.step_dependent and self._controls_read_step(task):
            self.close()
            raise ValueError(f"{type(task).__name__} declares step_dependent_controls = False, but its "
                             "controls for one action differ between two control steps")

    def close(self) -> None:
        pool, self.pool = getattr(self, "pool", None), None
        if pool is not None:
            pool.close()

    def __del__(self):
        try:
            self.close()
        except Exception:  # interpreter shutdown: nothing to release any more
            pass


    def _controls_read_step(self, task) -> bool:
        """Do the controls for one action differ between two control steps (a declaration's check)?"""
        k = getattr(task, "k", 0)
        return self._controls_differ(task, [lambda: setattr(task, "k", k), lambda: setattr(task, "k", k + 17)])

    def _controls_read_state(self, task) -> bool:
        """Do the controls for one action differ between two different MuJoCo states?"""
        x = np.empty(self.nstate)
        mujoco.mj_getState(self.model, self.env.physics.data.ptr, x, FULL)
        shifted = lambda shift: lambda: self._set(x + shift * (1.0 + np.abs(x)) * (np.arange(len(x)) > 0))  # not time
        return self._controls_differ(task, [shifted(0.0), shifted(0.1)])

    def _controls_differ(self, task, setups) -> bool:
        """The scratch controls of the mid-box action after each setup differ; the task's
        own state is restored whatever happens."""
        a = 0.5 * (np.asarray(task.task.episode.action_low, float) + np.asarray(task.task.episode.action_high, float))
        saved = dict(vars(task))
        out = []
        try:
            for setup in setups:
                setup()
                task.before_step(a, self.scratch)
                out.append(np.array(self.scratch.data.ctrl))
        finally:
            vars(task).clear()
            vars(task).update(saved)
        return not np.array_equal(out[0], out[1])

    def _set(self, state: np.ndarray) -> None:
        m, d = self.model, self.scratch.data.ptr
        mujoco.mj_setState(m, d, state, FULL)
        mujoco.mj_forward(m, d)

    def next_states(self, actions: np.ndarray, steps: np.ndarray | None = None) -> np.ndarray:
        """Task states after each control step, (B, H, n), for task actions (B, H, m).

        steps: control-step indices (0-based, < H) to return (default all); the
        rest are not mapped (cheaper). The live env is left exactly as it was.
        """
        actions = np.asarray(actions, dtype=np.float64)
        if actions.ndim != 3:
            raise ValueError(f"actions must be (B, H, m), got shape {actions.shape}")
        B, H, _ = actions.shape
        steps = np.arange(H) if steps is None else np.asarray(steps, int)
        env, task = self.env, self.env.task
        live = env.physics.data.ptr
        x0 = np.empty(self.nstate)
        mujoco.mj_getState(self.model, live, x0, FULL)
        warm = np.array(env.physics.data.qacc_warmstart)
        saved = dict(vars(task))
        try:
            ctrl = self._controls(task, actions, saved["k"])
            out = np.empty((B, H * self.n_sub, self.nstate))
            self.pool.rollout(self.model, self.datas, np.broadcast_to(x0, (B, self.nstate)), ctrl,
                              initial_warmstart=np.broadcast_to(warm, (B, warm.size)), state=out)
            after = out[:, self.n_sub - 1::self.n_sub]  # (B, H, nstate): end of each control step
            return self._task_states(task, saved, actions, x0, after, steps)
        finally:
            vars(task).clear()
            vars(task).update(saved)

    def _controls(self, task, actions: np.ndarray, k0: int) -> np.ndarray:
        """MuJoCo ctrl per substep, (B, H·n_sub, nu), written by the task's own before_step.

        A task whose controls do not depend on the control-step index
        (``step_dependent_controls = False``) writes them once per distinct action: a held
        candidate's H steps share one write (a Python call each, ~10 µs, was a fifth of the
        oracle's decision on the car)."""
        B, H, m = actions.shape
        sd = self.scratch.data
        task.noise_enabled = False  # a probe: before_step then skips the noise bookkeeping
        if not self.step_dependent:
            task.k = k0
            flat = np.ascontiguousarray(actions.reshape(-1, m))
            _, first, inverse = np.unique(flat.view(np.dtype((np.void, flat.itemsize * m))),
                                          return_index=True, return_inverse=True)   # bit patterns
            written = np.empty((len(first), self.model.nu))
            for i, row in enumerate(first):
                task.before_step(flat[row], self.scratch)
                written[i] = sd.ctrl
            ctrl = written[inverse.reshape(-1)].reshape(B, H, -1)
        else:
            ctrl = np.empty((B, H, self.model.nu))
            for j in range(H):
                task.k = k0 + j
                for b in range(B):
                    task.before_step(actions[b, j], self.scratch)
                    ctrl[b, j] = sd.ctrl
        return np.repeat(ctrl, self.n_sub, axis=1)

    def _task_states(self, task, saved, actions, x0, after, steps) -> np.ndarray:
        B, H, _ = actions.shape
        wanted = frozenset(int(j) for j in steps)
        result = None
        for b in range(B):
            if self.replay:  # replay before_step/after_step on the scratch physics, step by step
                vars(task).update(saved)
                task.noise_enabled = False
                self._set(x0)
                rows = {}
                for j in range(H):
                    task.before_step(actions[b, j], self.scratch)
                    self._set(after[b, j])
                    task.after_step(self.scratch)
                    if j in wanted:
                        rows[j] = task.state(self.scratch)
                vals = [rows[j] for j in steps]
            else:
                vals = []
                for j in steps:
                    self._set(after[b, j])
                    vals.append(task.state(self.scratch))
            if result is None:
                result = np.full((B, H, len(vals[0])), np.nan)
            result[b, steps] = vals
        return result

