"""Training data of the surrogates: transitions and covariance samples from MuJoCo.

Collected in the variant's deployment environment, driven by a given pi*:
rollouts of pi* with Gaussian exploration noise, rollouts that greedily track
tau_opt (one-step search on a noise-free copy of the physics, plus noise:
adapted runs drift towards tau_opt, so its neighbourhood must be in the data),
rollouts of pi* that take uniformly random actions with some probability, and
uniformly random actions (i.i.d. or held for a while) in segments of up to 5 s
between stretches of pi* with exploration noise. Held out: chunks of
consecutive steps, and whole rollouts of pi* as deployed (the calibration data).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import numpy as np
from dm_control.rl.control import PhysicsError
from tqdm.auto import tqdm

from mjadapt.cache import one_line
from mjadapt.policy import Policy, TrainingError
from mjadapt.scenarios import make_deployment_env
from mjadapt.tasks import Variant

POLICY_KINDS = ("explore", "track", "epsilon", "policy")    # cycled over policy_rollouts
RANDOM_KINDS = ("random", "random-hold")                    # cycled over random_rollouts
ALL_KINDS = ("explore", "track", "epsilon", "random", "random-hold", "policy")
TRACK_CANDIDATES = 9          # random candidates of the tau_opt tracker for m > 1 (plus pi*'s action)
TRACK_FINE = 65               # m = 1: grid on the tracker's quadratic interpolant
TRACK_NOISE = 0.5             # tracker's action noise, as a fraction of exploration_std
EPSILON_RANGE = (0.1, 0.5)    # probability of a random action in "epsilon" rollouts
HOLD_SECONDS = 1.0            # "random-hold": each random action is held up to this long
RANDOM_SEGMENT_SECONDS = 5.0  # random rollouts: random and pi* segments of up to this long
CHUNK_STEPS = 10              # held-out split by chunks of consecutive steps


@dataclass
class Dataset:
    """Transitions and covariance samples from one deployment variant."""

    states: np.ndarray        # (N, n)
    actions: np.ndarray       # (N, m)
    next_states: np.ndarray   # (N, n)
    kind: np.ndarray          # (N,) index into ALL_KINDS
    rollout: np.ndarray       # (N,)
    step: np.ndarray          # (N,)
    heldout: np.ndarray       # (N,) bool
    cov_states: np.ndarray    # (K, n)
    cov_actions: np.ndarray   # (K, m)
    cov_means: np.ndarray     # (K, n) sample mean of s_{t+1}
    covs: np.ndarray          # (K, n, n) sample covariance of s_{t+1}
    cov_heldout: np.ndarray   # (K,) bool
    info: dict = field(default_factory=dict)

    @property
    def train(self) -> np.ndarray:
        return ~self.heldout

    def counts(self) -> dict:
        return {
            "transitions": int(len(self.states)),
            "train": int(self.train.sum()),
            "heldout": int(self.heldout.sum()),
            "by_kind": {k: int((self.kind == i).sum()) for i, k in enumerate(ALL_KINDS)},
            "covariance_states": int(len(self.covs)),
            "covariance_train": int((~self.cov_heldout).sum()),
            "covariance_heldout": int(self.cov_heldout.sum()),
        }


def resolve_variant(task, variant: str | Variant | None) -> Variant:
    """The variant whose MuJoCo data the surrogates learn: its physics without its run settings
    (``deploy+tracking=path`` -> ``deploy``), a scheduled variant's start setting
    (Task.start_variant: a user trains before deployment, not knowing what will change), and
    without its events (Task.dynamics_variant)."""
    v = variant if isinstance(variant, Variant) else task.variant(variant)
    v = v if v.physics == v.name else Variant(v.physics, v.deployment)
    return task.dynamics_variant(task.start_variant(v))


def action_bounds(task) -> tuple[np.ndarray, np.ndarray]:
    return (np.asarray(task.episode.action_low, dtype=np.float64),
            np.asarray(task.episode.action_high, dtype=np.float64))


def _one_step(env, snap, actions: np.ndarray) -> np.ndarray:
    """Noise-free next states from the snapshot for each action (leaves env at the snapshot)."""
    out = []
    with env.noise_free():
        for a in actions:
            env.restore(snap)
            out.append(env.step(a).observation["state"].copy())
    env.restore(snap)
    return np.asarray(out)


def track_action(env, target: np.ndarray, low: np.ndarray, high: np.ndarray,
                  rng: np.random.Generator, extra: np.ndarray) -> tuple[np.ndarray, int]:
    """Greedy one-step tracker of tau_opt on a noise-free copy of the physics.

    One action: the next state is evaluated at the bounds and the midpoint, interpolated
    quadratically per component, and the interpolant's closest point to ``target`` on a
    fine grid is taken (3 physics steps per control step). Several actions: the best of
    ``TRACK_CANDIDATES`` random actions and ``extra`` (pi*'s action).
    Returns the action and the number of physics steps spent.
    """
    snap = env.snapshot()
    if len(low) == 1:
        nodes = np.array([low, (low + high) / 2, high])
        s1 = _one_step(env, snap, nodes)
        if not np.all(np.isfinite(s1)):
            return extra, len(nodes)
        u = np.linspace(-1.0, 1.0, TRACK_FINE)[:, None]               # a = mid + u * half
        pred = s1[1] + u * (s1[2] - s1[0]) / 2 + u ** 2 * (s1[2] + s1[0] - 2 * s1[1]) / 2
        best = int(np.argmin(np.linalg.norm(pred - target, axis=1)))
        return nodes[1] + u[best] * (high - low) / 2, len(nodes)
    cand = np.vstack([rng.uniform(low, high, size=(TRACK_CANDIDATES, len(low))), extra[None]])
    s1 = _one_step(env, snap, cand)
    err = np.where(np.all(np.isfinite(s1), axis=1), np.linalg.norm(s1 - target, axis=1), np.inf)
    return cand[int(np.argmin(err))], len(cand)


def _covariance_sample(env, action: np.ndarray, seeds: np.ndarray) -> np.ndarray:
    """Next states from the same physics state with fresh process noise (restores env)."""
    snap = env.snapshot()
    out = []
    for sd in seeds:
        env.restore(snap)
        env.task.random = np.random.RandomState(int(sd))
        out.append(env.step(action).observation["state"].copy())
    env.restore(snap)   # puts the rollout's own noise stream back as well
    return np.asarray(out)


def collect(task, variant: str | Variant | None, policy: Policy, seed: int = 0,
            progress: bool = True) -> Dataset:
    """Transitions and covariance samples from the variant's MuJoCo deployment env, driven by pi*.

    MuJoCo diverging on the way (dm_control's PhysicsError: the variant's parameters are not
    physically feasible together) is a one-line TrainingError naming the variant's settings."""
    v = resolve_variant(task, variant)
    try:
        return _collect(task, v, policy, seed, progress)
    except PhysicsError as err:
        raise TrainingError(f"surrogates {task.id}/{v.name}: MuJoCo diverged while collecting data "
                            f"({one_line(err)}) with {_settings(task, v)}; choose feasible values") from None


def _settings(task, v: Variant) -> str:
    """The variant's deployment values that differ from the task file's ``[deployment]`` table."""
    changed = {f.name: getattr(v.deployment, f.name) for f in dataclasses.fields(v.deployment)
               if getattr(v.deployment, f.name) != getattr(task.deployment, f.name)}
    if not changed:
        return "the task file's [deployment] values"
    return "[deployment] " + ", ".join(f"{k} = {val!r}" for k, val in changed.items())


def _collect(task, v: Variant, policy: Policy, seed: int, progress: bool) -> Dataset:
    spec, ep = task.surrogate, task.episode
    T, n, m = ep.steps, len(ep.state_names), len(ep.action_names)
    low, high = action_bounds(task)
    span = high - low
    rng = np.random.default_rng([seed, 20231])
    kinds = ([POLICY_KINDS[i % len(POLICY_KINDS)] for i in range(spec.policy_rollouts)]
             + [RANDOM_KINDS[i % len(RANDOM_KINDS)] for i in range(spec.random_rollouts)])
    if not kinds:
        raise ValueError(f"{task.id}: [surrogate] needs policy_rollouts + random_rollouts > 0")
    total = len(kinds) * T
    cov_at = set(rng.choice(total, size=min(spec.covariance_states, total), replace=False).tolist())
    hold_max = max(1, int(round(HOLD_SECONDS / ep.dt)))
    seg_max = max(1, int(round(RANDOM_SEGMENT_SECONDS / ep.dt)))
    tau = np.asarray(policy.tau_opt)

    env = make_deployment_env(task, params=v.deployment, seed=seed)
    policy = policy.for_environment(task, env.params)
    S, A, S1, K, R, J = [], [], [], [], [], []
    cS, cA, cM, cC = [], [], [], []
    env_steps, t0 = 0, time.perf_counter()
    bar = tqdm(list(enumerate(kinds)), desc=f"data {task.id}/{v.name}", disable=not progress,
               leave=False, mininterval=1.0)
    for r, kind in bar:
        env.task.random = np.random.RandomState(int(rng.integers(2**31)))
        s = env.reset().observation["state"].copy()
        eps = rng.uniform(*EPSILON_RANGE)
        held, hold_left = None, 0
        # random rollouts alternate random segments with pi* (explore) segments, so that the
        # random excursions start all along the trajectory and do not run away for the
        # whole episode (the cruise horizon is 2000 steps); the first segment is pi*'s
        random_phase, phase_left = False, int(rng.integers(0, seg_max + 1))
        for t in range(T):
            if kind in RANDOM_KINDS:
                while phase_left <= 0:
                    random_phase, phase_left = not random_phase, int(rng.integers(1, seg_max + 1))
                phase_left -= 1
            if kind == "explore":
                a = policy(s) + rng.normal(size=m) * spec.exploration_std * span
            elif kind == "policy":   # pi* as deployed (only the process noise varies)
                a = policy(s)
            elif kind == "epsilon":
                a = rng.uniform(low, high) if rng.random() < eps else policy(s)
            elif kind == "track":
                a, used = track_action(env, tau[min(t + 1, len(tau) - 1)], low, high, rng,
                                        np.clip(policy(s), low, high))
                env_steps += used
                a = a + rng.normal(size=m) * TRACK_NOISE * spec.exploration_std * span
            elif not random_phase:   # random kinds between their random segments
                a = policy(s) + rng.normal(size=m) * spec.exploration_std * span
            elif kind == "random":
                a = rng.uniform(low, high)
            else:  # random-hold
                if hold_left <= 0:
                    held, hold_left = rng.uniform(low, high), int(rng.integers(1, hold_max + 1))
                a, hold_left = held, hold_left - 1
            a = np.clip(np.asarray(a, dtype=np.float64).reshape(m), low, high)
            if r * T + t in cov_at:
                seeds = rng.integers(2**31, size=spec.covariance_samples)
                nxt = _covariance_sample(env, a, seeds)
                env_steps += len(seeds)
                if np.all(np.isfinite(nxt)):
                    cS.append(s.copy()); cA.append(a.copy())
                    cM.append(nxt.mean(0)); cC.append(np.cov(nxt, rowvar=False, ddof=1).reshape(n, n))
            s1 = env.step(a).observation["state"].copy()
            env_steps += 1
            if not (np.all(np.isfinite(s1)) and np.all(np.isfinite(s))):
                break
            S.append(s); A.append(a); S1.append(s1)
            K.append(ALL_KINDS.index(kind)); R.append(r); J.append(t)
            s = s1

    rollout, step = np.asarray(R), np.asarray(J)
    n_chunks_per = math.ceil(T / CHUNK_STEPS)
    chunk = rollout * n_chunks_per + step // CHUNK_STEPS
    held_chunk = rng.random(len(kinds) * n_chunks_per) < spec.heldout_fraction
    present = np.unique(chunk)
    if not held_chunk[present].any():
        held_chunk[rng.choice(present)] = True
    if held_chunk[present].all():
        held_chunk[rng.choice(present)] = False
    heldout = held_chunk[chunk]
    # pi*'s closed loop as deployed, held out whole: the calibration data of Sigma_NN.
    # The held-out chunks of the 'policy' kind alone (~4 rollouts x 20 %) left the
    # conformal quantile noisy (car2: 0.905 on its test fold, 0.84-0.87 closed loop).
    # Own random stream, after the rest: the training data are unchanged by it.
    n_train_part = len(S)
    crng = np.random.default_rng([seed, 20231, 1])
    for c in range(spec.calibration_rollouts):
        env.task.random = np.random.RandomState(int(crng.integers(2**31)))
        s = env.reset().observation["state"].copy()
        for t in range(T):
            a = np.clip(np.asarray(policy(s), dtype=np.float64).reshape(m), low, high)
            s1 = env.step(a).observation["state"].copy()
            env_steps += 1
            if not (np.all(np.isfinite(s1)) and np.all(np.isfinite(s))):
                break
            S.append(s); A.append(a); S1.append(s1)
            K.append(ALL_KINDS.index("policy")); R.append(len(kinds) + c); J.append(t)
            s = s1
    rollout, step = np.asarray(R), np.asarray(J)
    heldout = np.concatenate([heldout, np.ones(len(S) - n_train_part, bool)])
    seconds = time.perf_counter() - t0
    cov_held = rng.random(len(cC)) < spec.heldout_fraction
    if len(cC) >= 2 and not cov_held.any():
        cov_held[rng.integers(len(cC))] = True
    if len(cC) >= 2 and cov_held.all():
        cov_held[rng.integers(len(cC))] = False

    info = {"seed": seed, "variant": v.name, "rollouts": {k: kinds.count(k) for k in ALL_KINDS},
            "calibration_rollouts": spec.calibration_rollouts,
            "env_steps": env_steps, "collect_seconds": seconds,
            "covariance_samples": spec.covariance_samples}
    empty = np.zeros((0, n))
    return Dataset(np.asarray(S), np.asarray(A).reshape(-1, m), np.asarray(S1), np.asarray(K),
                   rollout, step, heldout,
                   np.asarray(cS) if cS else empty, np.asarray(cA).reshape(-1, m),
                   np.asarray(cM) if cM else empty,
                   np.asarray(cC) if cC else np.zeros((0, n, n)), cov_held, info)
