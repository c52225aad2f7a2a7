"""Surrogates of the deployment dynamics, learned from MuJoCo data (paper §2, §4.1).

Three networks per (task, variant), trained on transitions (s_t, a_t, s_{t+1})
collected in the variant's MuJoCo deployment environment:

* ``mu_NN``: a small ReLU MLP predicting s_{t+1} (the network the convex
  programs see). With ``embed_dim > 0`` (the car) an embedder M_p is trained
  jointly and mu_NN reads [M_p(s); a]. To reach the accuracy the adapters need
  (the per-step change is tiny next to the state itself), mu_NN has a linear
  skip from its normalised input to its output, initialised by least squares;
  Adam on minibatches, then full-batch L-BFGS (which is what sharpens the
  cruise v_ref switch). Without the skip the car's held-out RMSE was 0.36x
  persistence, with it 0.05x; on the linear car both sit at the noise floor.
  ``export_relu_net`` turns the skip into 2n pass-through ReLU units per hidden
  layer (v = relu(v - c) - relu(c - v) + c, with c below the data range so both
  units are interval-stable), so the exported :class:`ReluNet` is a plain ReLU
  MLP on [s'; a] that equals the torch model exactly.
* ``Sigma_NN``: an MLP on [s; a] giving a Cholesky factor (softplus diagonal +
  floor), Sigma = D L L^T D + floor I, trained on sample covariances of s_{t+1}
  from repeated one-step draws at visited states (the paper's L_Sigma, a
  Frobenius loss, on per-dimension normalised covariances).
* ``mu*_NN``: the deep tanh MLP of the comparison step (eq. 12), predicting the
  normalised change s_{t+1} - s_t on top of a fixed least-squares linear part.

Data: rollouts of pi* with Gaussian exploration noise, rollouts that greedily
track tau_opt (one-step search on a noise-free copy of the physics, plus
noise: adapted runs drift towards tau_opt, so its neighbourhood must be in the
data), rollouts of pi* that take uniformly random actions with some
probability, and uniformly random actions (i.i.d. or held for a while) in
segments of up to 5 s between stretches of pi* with exploration noise.

Everything is cached per variant as one ``.npz`` via :mod:`mjadapt.cache`.
"""

from __future__ import annotations

import contextlib
import math
import os
import time
import warnings
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn
from tqdm.auto import tqdm

from mjadapt import cache
from mjadapt.scenarios import make_deployment_env
from mjadapt.sdp.network import ReluNet
from mjadapt.tasks import Variant

SURROGATE_CODE_VERSION = "surrogates-4"   # not bumped by the calibration (see calibrate: old artifacts still load)
KIND = "surrogates"

POLICY_KINDS = ("explore", "track", "epsilon", "policy")    # cycled over policy_rollouts
RANDOM_KINDS = ("random", "random-hold")                    # cycled over random_rollouts
ALL_KINDS = ("explore", "track", "epsilon", "random", "random-hold", "policy")
CALIBRATION_KINDS = ("policy",)   # held-out rollouts of pi* itself: the closed loop of Algorithm 1
CALIBRATION_MIN = 40              # fewer held-out rows of those kinds: calibrate on all kinds
TRACK_CANDIDATES = 9          # random candidates of the tau_opt tracker for m > 1 (plus pi*'s action)
TRACK_FINE = 65               # m = 1: grid on the tracker's quadratic interpolant
TRACK_NOISE = 0.5             # tracker's action noise, as a fraction of exploration_std
EPSILON_RANGE = (0.1, 0.5)    # probability of a random action in "epsilon" rollouts
HOLD_SECONDS = 1.0            # "random-hold": each random action is held up to this long
RANDOM_SEGMENT_SECONDS = 5.0  # random rollouts: random and pi* segments of up to this long
CHUNK_STEPS = 10              # held-out split by chunks of consecutive steps
DEEP_EPOCH_SAMPLES = 8192     # one deep epoch = one pass over at most this many samples
DEEP_MAX_LR = 1e-3            # the deep tanh net is trained with min(learning_rate, this)
SIGMA_DIAG_FLOOR = 1e-3       # on the normalised Cholesky diagonal
SIGMA_VAR_FLOOR_REL = 1e-4    # variance floor (all directions), relative to the largest mean variance
MU_LBFGS_ITERS = 1500         # full-batch L-BFGS iterations after Adam for mu_NN (stops early)
# torch threads while training. Measured on the 2-core box while other jobs ran: 2 threads
# made a training step ~10x slower than 1 (oversubscription), and the nets here are small.
THREADS = int(os.environ.get("MJADAPT_TORCH_THREADS", "1"))


# ------------------------------------------------------------------------------------------
# data
# ------------------------------------------------------------------------------------------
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
    return variant if isinstance(variant, Variant) else task.variant(variant)


def _bounds(task) -> tuple[np.ndarray, np.ndarray]:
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


def _track_action(env, target: np.ndarray, low: np.ndarray, high: np.ndarray,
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


def collect(task, variant: str | Variant | None = None, policy=None, seed: int = 0,
            progress: bool = True) -> Dataset:
    """Transitions and covariance samples from the variant's MuJoCo deployment env."""
    if policy is None:
        from mjadapt import policy as policy_mod
        policy = policy_mod.load_or_train(task, progress=progress)
    v = resolve_variant(task, variant)
    spec, ep = task.surrogate, task.episode
    T, n, m = ep.steps, len(ep.state_names), len(ep.action_names)
    low, high = _bounds(task)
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
                a, used = _track_action(env, tau[min(t + 1, len(tau) - 1)], low, high, rng,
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


# ------------------------------------------------------------------------------------------
# networks
# ------------------------------------------------------------------------------------------
def _t(x) -> torch.Tensor:
    return torch.as_tensor(np.array(x, dtype=np.float64))  # a copy: inputs may be read-only views


class Embedder(nn.Module):
    """M_p(s) = P z + tanh-MLP(z), z = (s - mean)/std; starts as the identity on z."""

    def __init__(self, n: int, dim: int, hidden: tuple[int, ...]):
        super().__init__()
        self.register_buffer("s_mean", torch.zeros(n, dtype=torch.float64))
        self.register_buffer("s_std", torch.ones(n, dtype=torch.float64))
        self.linear = nn.Linear(n, dim, bias=True).double()
        layers, width = [], n
        for h in hidden:
            layers += [nn.Linear(width, h).double(), nn.Tanh()]
            width = h
        layers.append(nn.Linear(width, dim).double())
        self.mlp = nn.Sequential(*layers)
        with torch.no_grad():
            k = min(n, dim)
            self.linear.weight.zero_()
            self.linear.weight[:k, :k] = torch.eye(k, dtype=torch.float64)
            self.linear.bias.zero_()
            self.mlp[-1].weight.mul_(0.01)
            self.mlp[-1].bias.zero_()

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        z = (s - self.s_mean) / self.s_std
        return self.linear(z) + self.mlp(z)


class MuNet(nn.Module):
    """mu_NN: ReLU MLP (+ linear skip) on normalised [s'; a], affine output -> s_{t+1}."""

    def __init__(self, n: int, m: int, hidden: tuple[int, ...], embed_dim: int = 0,
                 embed_hidden: tuple[int, ...] = (32,), skip: bool = True):
        super().__init__()
        self.n, self.m, self.embed_dim = n, m, embed_dim
        self.embedder = Embedder(n, embed_dim, tuple(embed_hidden)) if embed_dim > 0 else None
        n_in = (embed_dim or n) + m
        self.n_in = n_in
        for name, size in (("in_mean", n_in), ("in_std", n_in), ("out_mean", n), ("out_scale", n),
                           ("pass_offset", n)):
            init = torch.ones if name in ("in_std", "out_scale") else torch.zeros
            self.register_buffer(name, init(size, dtype=torch.float64))
        layers, width = [], n_in
        for h in hidden:
            layers.append(nn.Linear(width, h).double())
            width = h
        self.hidden = nn.ModuleList(layers)
        self.out = nn.Linear(width, n).double()
        self.skip = nn.Linear(n_in, n, bias=False).double() if skip else None

    @property
    def sizes(self) -> list[int]:
        return [self.n_in] + [lin.out_features for lin in self.hidden] + [self.n]

    def embed(self, s: torch.Tensor) -> torch.Tensor:
        return self.embedder(s) if self.embedder is not None else s

    def normalised_input(self, sp: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return (torch.cat([sp, a], dim=-1) - self.in_mean) / self.in_std

    def normalised_from_embedded(self, sp: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        x = self.normalised_input(sp, a)
        h = x
        for lin in self.hidden:
            h = torch.relu(lin(h))
        y = self.out(h)
        return y + self.skip(x) if self.skip is not None else y

    def from_embedded(self, sp: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return self.out_mean + self.out_scale * self.normalised_from_embedded(sp, a)

    def forward(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return self.from_embedded(self.embed(s), a)


class DeepNet(nn.Module):
    """mu*_NN: s + d_mean + d_std * (linear(x) + deep tanh MLP(x)), x = normalised [s; a].

    The linear part is the least-squares fit of the normalised change s_{t+1} - s_t (fixed);
    the tanh MLP (float32) learns what is left.
    """

    def __init__(self, n: int, m: int, hidden: tuple[int, ...]):
        super().__init__()
        self.n, self.m = n, m
        for name, size in (("in_mean", n + m), ("in_std", n + m), ("d_mean", n), ("d_std", n)):
            init = torch.ones if name.endswith("std") else torch.zeros
            self.register_buffer(name, init(size, dtype=torch.float64))
        self.register_buffer("linear", torch.zeros(n + m + 1, n, dtype=torch.float64))
        layers, width = [], n + m
        for h in hidden:
            lin = nn.Linear(width, h)
            nn.init.xavier_normal_(lin.weight, gain=nn.init.calculate_gain("tanh"))
            nn.init.zeros_(lin.bias)
            layers += [lin, nn.Tanh()]
            width = h
        last = nn.Linear(width, n)
        nn.init.xavier_normal_(last.weight, gain=0.1)
        nn.init.zeros_(last.bias)
        layers.append(last)
        self.net = nn.Sequential(*layers)   # float32

    @property
    def sizes(self) -> list[int]:
        return [self.n + self.m] + [l.out_features for l in self.net if isinstance(l, nn.Linear)]

    def features(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return (torch.cat([s, a], dim=-1) - self.in_mean) / self.in_std

    def linear_part(self, x: torch.Tensor) -> torch.Tensor:
        return x @ self.linear[:-1] + self.linear[-1]

    def normalised(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        x = self.features(s, a)
        return self.linear_part(x) + self.net(x.float()).double()

    def forward(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return s + self.d_mean + self.d_std * self.normalised(s, a)


class SigmaNet(nn.Module):
    """Sigma_NN: Sigma = D L L^T D + floor I, L lower triangular with a softplus diagonal."""

    def __init__(self, n: int, m: int, hidden: tuple[int, ...]):
        super().__init__()
        self.n, self.m = n, m
        for name, size in (("in_mean", n + m), ("in_std", n + m), ("scale", n), ("var_floor", 1)):
            init = torch.ones if name in ("in_std", "scale") else torch.zeros
            self.register_buffer(name, init(size, dtype=torch.float64))
        layers, width = [], n + m
        for h in hidden:
            layers += [nn.Linear(width, h).double(), nn.Tanh()]
            width = h
        n_tri = n * (n + 1) // 2
        last = nn.Linear(width, n_tri).double()
        rows, cols = torch.tril_indices(n, n)
        self.register_buffer("rows", rows, persistent=False)
        self.register_buffer("cols", cols, persistent=False)
        with torch.no_grad():   # start at L = I (unit normalised variances, no correlation)
            last.weight.mul_(0.01)
            last.bias.zero_()
            diag = rows == cols
            last.bias[diag] = math.log(math.expm1(1.0 - SIGMA_DIAG_FLOOR))
        layers.append(last)
        self.net = nn.Sequential(*layers)

    @property
    def sizes(self) -> list[int]:
        return [self.n + self.m] + [l.out_features for l in self.net if isinstance(l, nn.Linear)]

    def cholesky_normalised(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        x = (torch.cat([s, a], dim=-1) - self.in_mean) / self.in_std
        raw = self.net(x)
        diag = self.rows == self.cols
        vals = torch.where(diag, nn.functional.softplus(raw) + SIGMA_DIAG_FLOOR, raw)
        L = torch.zeros(*raw.shape[:-1], self.n, self.n, dtype=raw.dtype)
        L[..., self.rows, self.cols] = vals
        return L

    def normalised(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        L = self.cholesky_normalised(s, a)
        return L @ L.transpose(-1, -2)

    def forward(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        D = self.scale
        eye = torch.eye(self.n, dtype=torch.float64)
        return self.normalised(s, a) * D[:, None] * D[None, :] + self.var_floor * eye


# ------------------------------------------------------------------------------------------
# training
# ------------------------------------------------------------------------------------------
@contextlib.contextmanager
def _torch_session(seed: int):
    old = torch.get_num_threads()
    torch.set_num_threads(THREADS)
    try:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            yield
    finally:
        torch.set_num_threads(old)


def _batch_size(n_samples: int, lo: int = 64, hi: int = 1024, per_epoch: int = 40) -> int:
    return int(np.clip(n_samples // per_epoch, lo, hi))


def _std(x: np.ndarray, floor: np.ndarray | float) -> np.ndarray:
    return np.maximum(x.std(0), floor)


def _adam_loop(params, loss_fn, n_samples: int, epochs: int, lr: float, batch: int,
               gen: torch.Generator, desc: str, progress: bool, epoch_samples: int | None = None,
               on_epoch=None):
    opt = torch.optim.Adam(params, lr=lr)
    per_epoch = min(n_samples, epoch_samples or n_samples)
    steps = max(1, math.ceil(per_epoch / batch))
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, epochs * steps, eta_min=lr * 0.01)
    bar = tqdm(range(epochs), desc=desc, disable=not progress, leave=False, mininterval=1.0)
    last = float("nan")
    for _ in bar:
        perm = torch.randperm(n_samples, generator=gen)[:per_epoch]
        total = 0.0
        for k in range(steps):
            idx = perm[k * batch:(k + 1) * batch]
            if len(idx) == 0:
                continue
            loss = loss_fn(idx)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            total += loss.item() * len(idx)
        last = total / per_epoch
        bar.set_postfix(loss=f"{last:.3g}")
        if on_epoch is not None:
            on_epoch()
    return last


def _lbfgs_polish(model: nn.Module, loss_fn, n_samples: int, iterations: int) -> tuple[float, int]:
    """Full-batch L-BFGS after Adam (small nets only): sharpens e.g. the cruise v_ref switch."""
    everything = torch.arange(n_samples)
    if iterations <= 0:
        with torch.no_grad():
            return loss_fn(everything).item(), 0
    opt = torch.optim.LBFGS(model.parameters(), lr=1.0, max_iter=iterations, history_size=50,
                            line_search_fn="strong_wolfe", tolerance_grad=1e-12, tolerance_change=1e-15)

    def closure():
        opt.zero_grad()
        loss = loss_fn(everything)
        loss.backward()
        return loss

    opt.step(closure)
    with torch.no_grad():
        return loss_fn(everything).item(), int(opt.state[opt._params[0]].get("n_iter", 0))


def fit_mu(task, data: Dataset, seed: int = 0, progress: bool = True, skip: bool = True,
           epochs: int | None = None, lbfgs: int | None = None) -> tuple[MuNet, dict]:
    """mu_NN (and the embedder, jointly): Adam on minibatches, then full-batch L-BFGS."""
    spec = task.surrogate
    n, m = data.states.shape[1], data.actions.shape[1]
    tr = data.train
    S, A, S1 = _t(data.states[tr]), _t(data.actions[tr]), _t(data.next_states[tr])
    t0 = time.perf_counter()
    with _torch_session(seed):
        model = MuNet(n, m, spec.mu_hidden, spec.embed_dim, spec.embed_hidden, skip=skip)
        s_np, a_np, s1_np = S.numpy(), A.numpy(), S1.numpy()
        s_std = _std(s_np, 1e-6)
        with torch.no_grad():
            if model.embedder is not None:
                model.embedder.s_mean.copy_(_t(s_np.mean(0)))
                model.embedder.s_std.copy_(_t(s_std))
                in_mean = np.concatenate([np.zeros(spec.embed_dim), a_np.mean(0)])
                in_std = np.concatenate([np.ones(spec.embed_dim), _std(a_np, 1e-6)])
            else:
                in_mean = np.concatenate([s_np.mean(0), a_np.mean(0)])
                in_std = np.concatenate([s_std, _std(a_np, 1e-6)])
            model.in_mean.copy_(_t(in_mean))
            model.in_std.copy_(_t(in_std))
            d = s1_np - s_np
            if skip:   # outputs in units of the per-step change; linear part by least squares
                out_scale = np.maximum(d.std(0), np.maximum(1e-6 * s_std, 1e-12))
                out_mean = s1_np.mean(0)
            else:
                out_scale = _std(s1_np, 1e-6)
                out_mean = s1_np.mean(0)
            model.out_mean.copy_(_t(out_mean))
            model.out_scale.copy_(_t(out_scale))
            Y = (S1 - model.out_mean) / model.out_scale
            if skip:
                X = model.normalised_input(model.embed(S), A)
                X1 = torch.cat([X, torch.ones(len(X), 1, dtype=torch.float64)], 1)
                beta = torch.linalg.lstsq(X1, Y).solution
                model.skip.weight.copy_(beta[:-1].T)
                model.out.bias.copy_(beta[-1])
                model.out.weight.mul_(0.1)
        gen = torch.Generator().manual_seed(seed)
        mse = lambda idx: ((model.normalised_from_embedded(model.embed(S[idx]), A[idx]) - Y[idx]) ** 2).mean()
        with torch.no_grad():
            first = mse(torch.arange(len(S))).item()
        adam_loss = _adam_loop(model.parameters(), mse, len(S), epochs or spec.epochs, spec.learning_rate,
                               _batch_size(len(S)), gen, f"mu_NN {task.id}", progress)
        t_adam = time.perf_counter() - t0
        last, lbfgs_iters = _lbfgs_polish(model, mse, len(S), MU_LBFGS_ITERS if lbfgs is None else lbfgs)
        model.eval()
        with torch.no_grad():   # pass-through offsets: below the data range of the skip term
            if skip:
                X = model.normalised_input(model.embed(S), A)
                v = (model.skip(X) * model.out_scale).numpy()
                lo, hi = v.min(0), v.max(0)
                model.pass_offset.copy_(_t(lo - (hi - lo) - 1.0))
    info = {"train_seconds": time.perf_counter() - t0, "adam_seconds": t_adam, "first_loss": first,
            "adam_loss": adam_loss, "final_loss": last, "epochs": epochs or spec.epochs,
            "batch": _batch_size(len(S)), "lbfgs_iterations": lbfgs_iters, "skip": skip}
    return model, info


def fit_deep(task, data: Dataset, seed: int = 0, progress: bool = True,
             epochs: int | None = None) -> tuple[DeepNet, dict]:
    spec = task.surrogate
    n, m = data.states.shape[1], data.actions.shape[1]
    tr = data.train
    s_np, a_np, s1_np = data.states[tr], data.actions[tr], data.next_states[tr]
    t0 = time.perf_counter()
    with _torch_session(seed + 1):
        model = DeepNet(n, m, spec.deep_hidden)
        x = np.concatenate([s_np, a_np], 1)
        d = s1_np - s_np
        with torch.no_grad():
            model.in_mean.copy_(_t(x.mean(0)))
            model.in_std.copy_(_t(_std(x, 1e-6)))
            model.d_mean.copy_(_t(d.mean(0)))
            model.d_std.copy_(_t(np.maximum(d.std(0), 1e-12)))
            X64 = model.features(_t(s_np), _t(a_np))
            Y64 = (_t(d) - model.d_mean) / model.d_std
            X1 = torch.cat([X64, torch.ones(len(X64), 1, dtype=torch.float64)], 1)
            model.linear.copy_(torch.linalg.lstsq(X1, Y64).solution)
        X = X64.float()
        Y = (Y64 - model.linear_part(X64)).float()
        gen = torch.Generator().manual_seed(seed + 1)
        mse = lambda idx: ((model.net(X[idx]) - Y[idx]) ** 2).mean()
        with torch.no_grad():
            first = mse(torch.arange(len(X))).item()
        batch = 256
        last = _adam_loop(model.parameters(), mse, len(X), epochs or spec.deep_epochs,
                          min(spec.learning_rate, DEEP_MAX_LR), batch, gen, f"mu*_NN {task.id}",
                          progress, epoch_samples=DEEP_EPOCH_SAMPLES)
        model.eval()
    info = {"train_seconds": time.perf_counter() - t0, "first_loss": first, "final_loss": last,
            "epochs": epochs or spec.deep_epochs, "batch": batch,
            "epoch_samples": min(len(X), DEEP_EPOCH_SAMPLES),
            "learning_rate": min(spec.learning_rate, DEEP_MAX_LR)}
    return model, info


def fit_sigma(task, data: Dataset, seed: int = 0, progress: bool = True,
              epochs: int | None = None) -> tuple[SigmaNet, dict]:
    spec = task.surrogate
    n, m = data.states.shape[1], data.actions.shape[1]
    tr = ~data.cov_heldout
    if tr.sum() == 0:
        raise ValueError(f"{task.id}: no covariance samples to train Sigma_NN "
                         f"(covariance_states = {spec.covariance_states})")
    s_np, a_np, C = data.cov_states[tr], data.cov_actions[tr], data.covs[tr]
    t0 = time.perf_counter()
    with _torch_session(seed + 2):
        model = SigmaNet(n, m, spec.sigma_hidden)
        x = np.concatenate([s_np, a_np], 1)
        var = np.maximum(np.einsum("kii->ki", C).mean(0), 0.0)
        floor = max(SIGMA_VAR_FLOOR_REL * var.max(), 1e-14)
        D = np.sqrt(np.maximum(var, floor))
        with torch.no_grad():
            model.in_mean.copy_(_t(x.mean(0)))
            model.in_std.copy_(_t(_std(x, 1e-6)))
            model.scale.copy_(_t(D))
            model.var_floor.fill_(floor)
        Sx, Ax = _t(s_np), _t(a_np)
        target = _t(C / (D[:, None] * D[None, :]))
        gen = torch.Generator().manual_seed(seed + 2)
        # the sample covariances are noisy (k draws each): keep the epoch that does best on a
        # validation fifth of the training points (300 epochs overfit the cruise noise)
        order = torch.randperm(len(Sx), generator=gen)
        n_val = len(Sx) // 5 if len(Sx) >= 10 else 0
        val, fit = order[:n_val], order[n_val:]
        frob = lambda idx: ((model.normalised(Sx[idx], Ax[idx]) - target[idx]) ** 2).sum((-1, -2)).mean()
        with torch.no_grad():
            first = frob(fit).item()
        best = {"loss": math.inf, "epoch": 0, "state": None, "epoch_now": 0}

        def keep_best():
            best["epoch_now"] += 1
            if n_val == 0:
                return
            with torch.no_grad():
                v = frob(val).item()
            if v < best["loss"]:
                best.update(loss=v, epoch=best["epoch_now"],
                            state={k: t.clone() for k, t in model.state_dict().items()})

        batch = _batch_size(len(fit), lo=32, hi=256, per_epoch=4)
        last = _adam_loop(model.parameters(), lambda idx: frob(fit[idx]), len(fit), epochs or spec.epochs,
                          spec.learning_rate, batch, gen, f"Sigma_NN {task.id}", progress, on_epoch=keep_best)
        if best["state"] is not None:
            model.load_state_dict(best["state"])
        model.eval()
    info = {"train_seconds": time.perf_counter() - t0, "first_loss": first, "final_loss": last,
            "epochs": epochs or spec.epochs, "best_epoch": best["epoch"] if n_val else None,
            "validation_points": n_val, "validation_loss": best["loss"] if n_val else None,
            "batch": batch, "var_floor": floor,
            "loss": "mean squared Frobenius norm of (L L^T - S / (d d^T)), d_i = sqrt(mean S_ii)"}
    return model, info


# ------------------------------------------------------------------------------------------
# export and the Surrogates bundle
# ------------------------------------------------------------------------------------------
def export_relu_net(mu: "MuNet | Surrogates") -> ReluNet:
    """mu_NN as a plain ReLU MLP on [s'; a] with the normalisations folded in.

    The linear skip is carried by 2n pass-through units per hidden layer:
    v = G x + g0 (the skip term in raw output units), first layer
    p = relu(v - c), q = relu(c - v), later layers identity, output += p - q + c.
    """
    if isinstance(mu, Surrogates):
        mu = mu.mu_model
    f = lambda t: t.detach().numpy().astype(np.float64)
    in_mean, in_std = f(mu.in_mean), f(mu.in_std)
    out_mean, out_scale = f(mu.out_mean), f(mu.out_scale)
    Ws = [f(l.weight) for l in mu.hidden] + [f(mu.out.weight)]
    bs = [f(l.bias) for l in mu.hidden] + [f(mu.out.bias)]
    W0 = Ws[0] / in_std[None, :]
    bs[0] = bs[0] - W0 @ in_mean
    Ws[0] = W0
    Ws[-1] = out_scale[:, None] * Ws[-1]
    bs[-1] = out_mean + out_scale * bs[-1]
    if mu.skip is not None:
        n = mu.n
        c = f(mu.pass_offset)
        G = out_scale[:, None] * f(mu.skip.weight) / in_std[None, :]
        g0 = -G @ in_mean
        eye = np.eye(n)
        Ws[0] = np.vstack([Ws[0], G, -G])
        bs[0] = np.concatenate([bs[0], g0 - c, c - g0])
        for k in range(1, len(Ws) - 1):
            h_out, h_in = Ws[k].shape
            W = np.zeros((h_out + 2 * n, h_in + 2 * n))
            W[:h_out, :h_in] = Ws[k]
            W[h_out:, h_in:] = np.eye(2 * n)
            Ws[k] = W
            bs[k] = np.concatenate([bs[k], np.zeros(2 * n)])
        Ws[-1] = np.hstack([Ws[-1], eye, -eye])
        bs[-1] = bs[-1] + c
    return ReluNet(tuple(Ws), tuple(bs), n_state=mu.n_in - mu.m, n_action=mu.m)


def _batched(fn):
    """Numpy in/out; 1-D inputs give an unbatched result."""
    def wrapper(self, s, a):
        s, a = np.asarray(s, dtype=np.float64), np.asarray(a, dtype=np.float64)
        single = s.ndim == 1
        s2 = np.atleast_2d(s)
        a2 = a.reshape(s2.shape[0], -1)
        out = fn(self, s2, a2)
        return out[0] if single else out
    wrapper.__doc__ = fn.__doc__
    wrapper.__name__ = fn.__name__
    return wrapper


# Numpy forwards of the small nets. The per-step searches call them with batches of 1–500,
# where torch's per-call overhead (and nn.Module attribute access, ~5 µs a tensor) dominated.
# `_views` holds zero-copy numpy views of a module's tensors, so in-place updates (copy_,
# load_state_dict, optimiser steps) are seen; replacing a tensor object needs
# Surrogates.refresh(). Tested equal to the torch forward in tests/test_speed.py.
def _v(t: torch.Tensor) -> np.ndarray:
    return t.detach().numpy()


def _mlp_views(seq) -> list:
    """nn.Sequential of Linear / Tanh / ReLU as [(W^T, b) | 'tanh' | 'relu']."""
    ops = []
    for layer in seq:
        if isinstance(layer, nn.Linear):
            ops.append((_v(layer.weight).T, _v(layer.bias)))
        elif isinstance(layer, (nn.Tanh, nn.ReLU)):
            ops.append("tanh" if isinstance(layer, nn.Tanh) else "relu")
        else:  # an architecture this mirror does not know: fail loudly, never silently differ
            raise TypeError(f"no numpy forward for {type(layer).__name__}")
    return ops


def _mlp_np(ops, x: np.ndarray) -> np.ndarray:
    for op in ops:
        if op == "tanh":
            x = np.tanh(x)
        elif op == "relu":
            x = np.maximum(x, 0.0)
        else:
            x = x @ op[0] + op[1]
    return x


def _views(model) -> dict:
    """Numpy views of one surrogate module's tensors, laid out for the forwards below."""
    if isinstance(model, Embedder):
        return {"mean": _v(model.s_mean), "std": _v(model.s_std), "lin": (_v(model.linear.weight).T,
                _v(model.linear.bias)), "mlp": _mlp_views(model.mlp)}
    names = [k for k in ("in_mean", "in_std", "out_mean", "out_scale", "d_mean", "d_std", "linear",
                         "scale", "var_floor", "rows", "cols") if k in model._buffers]
    out = {k: _v(model._buffers[k]) for k in names}
    if isinstance(model, MuNet):
        out["embed"] = _views(model.embedder) if model.embedder is not None else None
        out["hidden"] = [(_v(l.weight).T, _v(l.bias)) for l in model.hidden]
        out["out"] = (_v(model.out.weight).T, _v(model.out.bias))
        out["skip"] = _v(model.skip.weight).T if model.skip is not None else None
    else:
        out["mlp"] = _mlp_views(model.net)
        if isinstance(model, SigmaNet):
            out["diag"] = out["rows"] == out["cols"]
            out["eye"] = np.eye(model.n)
    return out


def _embed_np(v: dict, s: np.ndarray) -> np.ndarray:
    z = (s - v["mean"]) / v["std"]
    return z @ v["lin"][0] + v["lin"][1] + _mlp_np(v["mlp"], z)


def _mu_np(v: dict, s: np.ndarray, a: np.ndarray) -> np.ndarray:
    sp = _embed_np(v["embed"], s) if v["embed"] is not None else s
    x = (np.concatenate([sp, a], axis=-1) - v["in_mean"]) / v["in_std"]
    h = x
    for w, b in v["hidden"]:
        h = np.maximum(h @ w + b, 0.0)
    y = h @ v["out"][0] + v["out"][1]
    if v["skip"] is not None:
        y = y + x @ v["skip"]
    return v["out_mean"] + v["out_scale"] * y


def _deep_np(v: dict, s: np.ndarray, a: np.ndarray) -> np.ndarray:
    x = (np.concatenate([s, a], axis=-1) - v["in_mean"]) / v["in_std"]
    lin = v["linear"]
    net = _mlp_np(v["mlp"], x.astype(np.float32)).astype(np.float64)  # float32, as in torch
    return s + v["d_mean"] + v["d_std"] * (x @ lin[:-1] + lin[-1] + net)


def _sigma_np(v: dict, s: np.ndarray, a: np.ndarray) -> np.ndarray:
    x = (np.concatenate([s, a], axis=-1) - v["in_mean"]) / v["in_std"]
    raw = _mlp_np(v["mlp"], x)
    soft = np.where(raw > 20.0, raw, np.log1p(np.exp(np.minimum(raw, 20.0))))  # torch softplus
    vals = np.where(v["diag"], soft + SIGMA_DIAG_FLOOR, raw)
    eye = v["eye"]
    L = np.zeros(raw.shape[:-1] + eye.shape)
    L[..., v["rows"], v["cols"]] = vals
    D = v["scale"]
    return (L @ np.swapaxes(L, -1, -2)) * D[:, None] * D[None, :] + v["var_floor"] * eye


@dataclass
class Surrogates:
    """mu_NN (+ embedder), its folded ReluNet, Sigma_NN and the deep mu*_NN of one variant."""

    task_id: str
    variant: str
    key: str
    mu_model: MuNet
    deep_model: DeepNet
    sigma_model: SigmaNet
    report: dict
    heldout: dict[str, np.ndarray] = field(repr=False, default_factory=dict)
    relu_net: ReluNet = field(init=False, repr=False)
    _np: dict = field(init=False, repr=False, compare=False, default_factory=dict)

    def __post_init__(self):
        self.relu_net = export_relu_net(self.mu_model)

    def refresh(self) -> None:
        """Re-read the modules' tensors for the numpy forwards (after replacing a tensor object;
        in-place updates are seen without it)."""
        self._np.clear()

    def _view(self, name: str) -> dict:
        v = self._np.get(name)
        if v is None:
            v = self._np[name] = _views(getattr(self, f"{name}_model"))
        return v

    @property
    def calibration(self) -> dict:
        """Split-conformal scales of Sigma_NN (see `calibrate`); computed once, kept in the report."""
        if "calibration" not in self.report:
            self.report["calibration"] = calibrate(self)
        return self.report["calibration"]

    def state_set(self, s, a, kind: str = "calibrated") -> tuple[np.ndarray, np.ndarray]:
        """Algorithm 1's set for s_{t+1}: (mu*_NN(s, a), Sigma) with Sigma_NN, or calibrated.

        kind "paper": Sigma_NN as trained (the paper); "calibrated": kappa D Sigma_NN D,
        so that E(mu*_NN, rho Sigma) holds the real next state with probability ~p.
        """
        mean, covs = self.state_sets(s, a)
        if kind not in covs:
            raise ValueError(f"state set kind {kind!r}: must be 'calibrated' or 'paper'")
        return mean, covs[kind]

    def state_sets(self, s, a) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Both kinds from one mu*_NN and one Sigma_NN evaluation: the per-step loop checks
        the real state against both, and the deep net is the costliest call of a step."""
        mean = self.deep(s, a)
        cov = self.sigma(s, a)
        cal = self.calibration
        D = np.asarray(cal["dimension_scale"])
        return mean, {"paper": cov, "calibrated": cal["kappa"] * cov * D[:, None] * D[None, :]}

    @property
    def n_state(self) -> int:
        return self.mu_model.n

    @property
    def embed_dim(self) -> int:
        return self.mu_model.embed_dim

    @_batched
    def mu(self, s, a):
        """mu_NN(s, a) -> s_{t+1} (original state space, through the embedder if any)."""
        return _mu_np(self._view("mu"), s, a)

    @_batched
    def deep(self, s, a):
        """mu*_NN(s, a) -> s_{t+1}."""
        return _deep_np(self._view("deep"), s, a)

    @_batched
    def sigma(self, s, a):
        """Sigma_NN(s, a) -> (B, n, n) covariance of s_{t+1}, positive definite."""
        return _sigma_np(self._view("sigma"), s, a)

    def embed(self, s) -> np.ndarray:
        """s' = M_p(s), the input state of relu_net (identity without an embedder)."""
        s = np.asarray(s, dtype=np.float64)
        if self.mu_model.embedder is None:
            return s.copy()
        out = _embed_np(self._view("mu")["embed"], np.atleast_2d(s))
        return out[0] if s.ndim == 1 else out

    def embedded_state_set(self, mean, cov, rho: float, rho_out: float | None = None
                           ) -> tuple[np.ndarray, np.ndarray]:
        """(mean', cov') with E(mean', rho_out cov') ⊇ M_p(E(mean, rho cov)), by construction.

        Without an embedder this is (mean, cov) itself. With one (a single tanh
        hidden layer, M_p(s) = P z + W2 tanh(W1 z + b1) + b2, z = (s - m)/d), the
        image is the first-order image E(M_p(mean), rho J cov Jᵀ) plus the Lagrange
        remainder, bounded per tanh unit j by
            |tanh(y) - tanh(y0) - tanh'(y0)(y - y0)| <= min(c r_j², |Δtanh|_max + tanh'(y0) r_j),
        c = max|tanh''|/2 = 2/(3√3), r_j = sqrt(rho w_jᵀ cov_z w_j) the exact half-range
        of the unit's pre-activation y over the ellipsoid; the remainder box
        (half-widths |W2| b) lies in the ellipsoid with semi-axes √k·h, and the
        Minkowski sum of two ellipsoids is outer-bounded by the min-trace
        (1 + 1/β)Q1 + (1 + β)Q2. The paper's Gaussian fit to pushed samples is not
        a bound (up to 20 % of the true image fell outside it).
        """
        mean, cov = np.asarray(mean, dtype=np.float64), np.asarray(cov, dtype=np.float64)
        emb = self.mu_model.embedder
        if emb is None:
            return mean.copy(), cov.copy()
        rho_out = rho if rho_out is None else rho_out
        f = lambda t: t.detach().numpy().astype(np.float64)
        lins = [l for l in emb.mlp if isinstance(l, nn.Linear)]
        if len(lins) != 2:
            raise ValueError("the embedder bound covers one tanh hidden layer (embed_hidden = [h])")
        d, m0 = f(emb.s_std), f(emb.s_mean)
        P, bP = f(emb.linear.weight), f(emb.linear.bias)
        W1, b1, W2, b2 = f(lins[0].weight), f(lins[0].bias), f(lins[1].weight), f(lins[1].bias)
        z0 = (mean - m0) / d
        cov_z = 0.5 * (cov + cov.T) / np.outer(d, d)
        y0 = W1 @ z0 + b1
        t0 = np.tanh(y0)
        slope = 1.0 - t0 ** 2
        r = np.sqrt(rho * np.einsum("ij,jk,ik->i", W1, cov_z, W1).clip(0.0))
        dt = np.maximum(np.abs(np.tanh(y0 + r) - t0), np.abs(np.tanh(y0 - r) - t0))
        rem = np.minimum(2.0 / (3.0 * np.sqrt(3.0)) * r ** 2, dt + slope * r)
        h = np.abs(W2) @ rem
        J = P + W2 @ (slope[:, None] * W1)
        centre = P @ z0 + bP + W2 @ t0 + b2
        Q1 = rho * J @ cov_z @ J.T
        Q1 = 0.5 * (Q1 + Q1.T)
        k = len(centre)
        Q2 = k * np.diag(h ** 2)
        if np.trace(Q2) > 0:
            beta = np.sqrt(max(np.trace(Q1), 1e-300) / np.trace(Q2))
            Q = (1.0 + 1.0 / beta) * Q1 + (1.0 + beta) * Q2
        else:
            Q = Q1
        Q = Q * (1.0 + 1e-9) + 1e-15 * max(np.trace(Q) / k, 1e-300) * np.eye(k)  # rounding margin
        return centre, Q / rho_out

    # -- (de)serialisation -------------------------------------------------------------
    def to_arrays(self) -> dict[str, np.ndarray]:
        out = {}
        for prefix, model in (("mu", self.mu_model), ("deep", self.deep_model), ("sigma", self.sigma_model)):
            for k, v in model.state_dict().items():
                out[f"{prefix}/{k}"] = v.detach().numpy()
        for k, v in self.heldout.items():
            out[f"heldout/{k}"] = np.asarray(v)
        return out


def _architecture(task, n: int, m: int, skip: bool) -> dict:
    sp = task.surrogate
    return {"n": n, "m": m, "mu_hidden": list(sp.mu_hidden), "embed_dim": sp.embed_dim,
            "embed_hidden": list(sp.embed_hidden), "skip": skip, "deep_hidden": list(sp.deep_hidden),
            "sigma_hidden": list(sp.sigma_hidden)}


def _build_models(arch: dict) -> tuple[MuNet, DeepNet, SigmaNet]:
    n, m = arch["n"], arch["m"]
    mu = MuNet(n, m, tuple(arch["mu_hidden"]), arch["embed_dim"], tuple(arch["embed_hidden"]),
               skip=arch["skip"])
    return mu, DeepNet(n, m, tuple(arch["deep_hidden"])), SigmaNet(n, m, tuple(arch["sigma_hidden"]))


def _from_arrays(task, variant: str, key: str, arrays: dict, meta: dict) -> Surrogates:
    bad = cache.all_finite({k: v for k, v in arrays.items() if not k.startswith("heldout/")})
    if bad is not None:
        raise ValueError(f"non-finite values in {bad}")
    arch = meta["arch"]
    if arch != _architecture(task, arch["n"], arch["m"], arch["skip"]):
        raise ValueError("architecture differs from the task's surrogate spec")
    models = _build_models(arch)
    for prefix, model in zip(("mu", "deep", "sigma"), models):
        state = {k[len(prefix) + 1:]: torch.as_tensor(v) for k, v in arrays.items()
                 if k.startswith(prefix + "/")}
        model.load_state_dict(state, strict=True)
        model.eval()
    heldout = {k[len("heldout/"):]: v for k, v in arrays.items() if k.startswith("heldout/")}
    sur = Surrogates(task.id, variant, key, *models, report={**meta["report"], "cached": True},
                     heldout=heldout)
    p = task.adapter.probability
    if sur.report.get("calibration", {}).get("probability") != p:   # older artifact or other p
        sur.report["calibration"] = calibrate(sur, p)
    return sur


# ------------------------------------------------------------------------------------------
# evaluation, training entry points and cache
# ------------------------------------------------------------------------------------------
def _rmse(err: np.ndarray) -> float:
    return float(np.sqrt(np.mean(err ** 2))) if err.size else float("nan")


def _per_state(names, err: np.ndarray) -> dict:
    return {name: float(np.sqrt(np.mean(err[:, i] ** 2))) for i, name in enumerate(names)} if len(err) else {}


def evaluate(task, sur: Surrogates, samples: int = 1000, seed: int = 0) -> dict:
    """Held-out accuracy of the three surrogates (DESIGN §2 fields)."""
    names = list(task.episode.state_names)
    h = sur.heldout
    S, A, S1 = h["states"], h["actions"], h["next_states"]
    persist = S1 - S
    cS, cA, C, cM = h["cov_states"], h["cov_actions"], h["covs"], h["cov_means"]
    K = int(sur.report.get("data", {}).get("covariance_samples", 0) or 0)
    out = {}
    for name, fn in (("mu", sur.mu), ("deep", sur.deep)):
        err = fn(S, A) - S1 if len(S) else np.zeros((0, len(names)))
        out[name] = {"heldout_rmse": _rmse(err), "persistence_rmse": _rmse(persist),
                     "ratio": _rmse(err) / max(_rmse(persist), 1e-300),
                     "heldout_rmse_per_state": _per_state(names, err),
                     "persistence_rmse_per_state": _per_state(names, persist),
                     "heldout_samples": int(len(S))}
        if len(cM) and K > 1:
            # against the mean of k noisy draws from the same state: mostly the model's own error
            out[name]["mean_rmse"] = _rmse(fn(cS, cA) - cM)
            out[name]["mean_persistence_rmse"] = _rmse(cM - cS)
            out[name]["mean_noise_rmse"] = float(np.sqrt(np.einsum("kii->", C) / (len(C) * C.shape[1]) / K))
    # Sigma: error of the covariance entries; the baseline is the mean training covariance.
    base = h["cov_train_mean"]
    if len(C):
        pred = sur.sigma(cS, cA)
        rel = np.linalg.norm(pred - C, axis=(1, 2)) / np.maximum(np.linalg.norm(C, axis=(1, 2)), 1e-300)
        rel_b = np.linalg.norm(base - C, axis=(1, 2)) / np.maximum(np.linalg.norm(C, axis=(1, 2)), 1e-300)
        d = np.einsum("kii->ki", pred)
        noise = (pred ** 2 + d[:, :, None] * d[:, None, :]) / max(K - 1, 1)
        sig = {"heldout_rmse": _rmse(pred - C), "persistence_rmse": _rmse(base - C),
               "heldout_rel_frobenius": float(rel.mean()), "baseline_rel_frobenius": float(rel_b.mean()),
               "sampling_noise_rmse": float(np.sqrt(noise.mean())) if K > 1 else None,
               "heldout_samples": int(len(C))}
    else:
        sig = {"heldout_rmse": None, "persistence_rmse": None, "heldout_samples": 0}
    sig["note"] = ("heldout_rmse: RMSE of the entries of Sigma_NN minus the held-out sample "
                   "covariances; persistence_rmse: the same for the constant mean training "
                   "covariance; sampling_noise_rmse: the RMSE a perfect model would show, from the "
                   "sample-covariance variance (S_ij^2 + S_ii S_jj)/(k-1) with Sigma_NN as truth")
    # positive definiteness on random inputs in the data box
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(sur.report["data"]["state_low"]), np.asarray(sur.report["data"]["state_high"])
    alow, ahigh = _bounds(task)
    pad = 0.1 * (hi - lo)
    rs = rng.uniform(lo - pad, hi + pad, size=(samples, len(lo)))
    ra = rng.uniform(alow, ahigh, size=(samples, len(alow)))
    eig = np.linalg.eigvalsh(sur.sigma(rs, ra))
    sig["min_eigenvalue_random_inputs"] = float(eig.min())
    sig["max_eigenvalue_random_inputs"] = float(eig.max())
    sig["positive_definite_random_inputs"] = bool(eig.min() > 0)
    out["sigma"] = sig
    return out


CALIBRATION_PROBABILITY = 0.9   # the tasks' [adapter] probability; recomputed if a task differs


def conformal_scales(errors: np.ndarray, covs: np.ndarray, p: float, fold: np.ndarray) -> dict:
    """Split-conformal calibration of Gaussian sets E(0, rho_p Sigma) for the errors e.

    On the calibration rows (``fold``): per state dimension D_i = RMS of e_i / sqrt(Sigma_ii)
    (the model error is very different per component, and a single scalar would inflate
    the well-predicted ones to cover the worst), then one scalar kappa = the
    ceil((N+1)p)/N empirical quantile of the Mahalanobis radius e'(D Sigma D)^-1 e over rho_p.
    Split conformal: for exchangeable data the other rows' coverage of
    E(0, rho_p kappa D Sigma D) is >= p (and < p + 1/(N+1)). Coverage before and after
    is measured on the rows outside ``fold``.
    """
    from scipy import stats as sps

    e, C = np.asarray(errors, float), np.asarray(covs, float)
    n = e.shape[1]
    rho = float(sps.chi2.ppf(p, n))
    cal, test = np.asarray(fold, bool), ~np.asarray(fold, bool)
    diag = np.einsum("kii->ki", C)
    D = np.sqrt(np.mean(e[cal] ** 2 / diag[cal], axis=0))
    D = np.where(np.isfinite(D) & (D > 0), D, 1.0)
    Cd = C * D[None, :, None] * D[None, None, :]
    d2 = np.einsum("ki,ki->k", e, np.linalg.solve(Cd, e[..., None])[..., 0])
    d2_paper = np.einsum("ki,ki->k", e, np.linalg.solve(C, e[..., None])[..., 0])
    N = int(cal.sum())
    level = min(1.0, np.ceil((N + 1) * p) / N)
    kappa = float(np.quantile(d2[cal], level, method="higher") / rho)
    return {"probability": p, "rho": rho, "dimension_scale": D.tolist(), "kappa": kappa,
            "calibration_samples": N, "test_samples": int(test.sum()),
            "coverage_before": float(np.mean(d2_paper[test] <= rho)) if test.any() else None,
            "coverage_after": float(np.mean(d2[test] <= kappa * rho)) if test.any() else None,
            "method": "split conformal on held-out deployment transitions: errors s_{t+1} - "
                      "mu*_NN(s_t, a_t), per-dimension RMS scale D then one Mahalanobis "
                      "quantile kappa; Sigma = kappa D Sigma_NN D"}


def calibrate(sur: "Surrogates", p: float = CALIBRATION_PROBABILITY) -> dict:
    """Calibrate Sigma_NN around mu*_NN on held-out transitions (alternate 10-step chunks).

    The errors are against the real next MuJoCo state, so the calibrated set covers
    mu*_NN's own error as well as the process noise. Conformal coverage holds for
    data like the calibration data, so it uses the held-out rollouts of pi* itself
    (CALIBRATION_KINDS), the closed loop Algorithm 1 starts from; the coverage of the
    other data kinds (exploration noise, tau_opt tracking, random actions) is reported
    beside it, per kind, and it differs: the set is calibrated, not universal.
    """
    h = sur.heldout
    S, A, S1 = h["states"], h["actions"], h["next_states"]
    kind = np.asarray(h.get("kind", np.full(len(S), -1)))
    use = np.isin(kind, [ALL_KINDS.index(k) for k in CALIBRATION_KINDS])
    on = list(CALIBRATION_KINDS)
    if use.sum() < CALIBRATION_MIN:
        use, on = np.ones(len(S), bool), "all held-out kinds"
    if use.sum() < 20:
        raise ValueError(f"{sur.task_id}: too few held-out transitions ({len(S)}) to calibrate Sigma_NN")
    err, cov = S1 - sur.deep(S, A), sur.sigma(S, A)
    idx = np.flatnonzero(use)
    fold = (np.arange(len(idx)) // CHUNK_STEPS) % 2 == 0
    out = conformal_scales(err[idx], cov[idx], p, fold)
    out["calibrated_on"] = on
    D = np.asarray(out["dimension_scale"])
    cal = out["kappa"] * cov * D[None, :, None] * D[None, None, :]
    d2 = np.einsum("ki,ki->k", err, np.linalg.solve(cal, err[..., None])[..., 0])
    d2p = np.einsum("ki,ki->k", err, np.linalg.solve(cov, err[..., None])[..., 0])
    out["coverage_by_kind"] = {
        k: {"rows": int((kind == i).sum()), "before": float(np.mean(d2p[kind == i] <= out["rho"])),
            "after": float(np.mean(d2[kind == i] <= out["rho"]))}
        for i, k in enumerate(ALL_KINDS) if (kind == i).any()}
    return out


def surrogate_key(task, variant: str | Variant | None = None, seed: int = 0) -> str:
    from mjadapt.policy import policy_key

    v = resolve_variant(task, variant)
    return task.fingerprint(SURROGATE_CODE_VERSION, v.deployment, task.surrogate, task.episode,
                            policy_key(task), seed)


def train(task, data: Dataset, variant: str, key: str = "", seed: int = 0, progress: bool = True,
          skip: bool = True) -> Surrogates:
    """Fit the three networks on a dataset and evaluate them on its held-out part."""
    n, m = data.states.shape[1], data.actions.shape[1]
    mu, mu_info = fit_mu(task, data, seed, progress, skip=skip)
    deep, deep_info = fit_deep(task, data, seed, progress)
    sigma, sigma_info = fit_sigma(task, data, seed, progress)
    ho, cho = data.heldout, data.cov_heldout
    heldout = {"states": data.states[ho], "actions": data.actions[ho], "next_states": data.next_states[ho],
               "kind": data.kind[ho],
               "cov_states": data.cov_states[cho], "cov_actions": data.cov_actions[cho],
               "covs": data.covs[cho], "cov_means": data.cov_means[cho],
               "cov_train_mean": data.covs[~cho].mean(0)}
    all_s = np.vstack([data.states, data.next_states])
    report = {
        "data": {**data.counts(), **data.info, "state_low": all_s.min(0).tolist(),
                 "state_high": all_s.max(0).tolist()},
        "mu": {**mu_info, "sizes": mu.sizes,
               "embedder_sizes": ([n] + list(task.surrogate.embed_hidden) + [task.surrogate.embed_dim]
                                  if mu.embedder is not None else None),
               "pass_through_units_per_layer": 2 * n if skip else 0,
               "exported_sizes": [mu.n_in] + [h + (2 * n if skip else 0) for h in mu.sizes[1:-1]] + [n]},
        "deep": {**deep_info, "sizes": deep.sizes},
        "sigma": {**sigma_info, "sizes": sigma.sizes},
        "arch": _architecture(task, n, m, skip),
        "seed": seed,
    }
    sur = Surrogates(task.id, variant, key, mu, deep, sigma, report=report, heldout=heldout)
    if list(sur.relu_net.hidden_sizes) != report["mu"]["exported_sizes"][1:-1]:
        raise AssertionError("exported ReluNet sizes disagree with the report")
    report["evaluation"] = evaluate(task, sur)
    report["calibration"] = calibrate(sur, task.adapter.probability)
    report["cached"] = False
    return sur


def load_or_train(task, variant: str | Variant | None = None, policy=None, progress: bool = True,
                  force: bool = False, seed: int = 0) -> Surrogates:
    """The variant's surrogates from the cache (or shipped artifact); rebuilt if missing or stale."""
    v = resolve_variant(task, variant)
    key = surrogate_key(task, v, seed)
    found = None if force else cache.load_any(KIND, task.id, v.name, key)
    if found is not None:
        arrays, meta = found
        try:
            return _from_arrays(task, v.name, key, arrays, meta)
        except Exception as err:   # unreadable content under a valid header: rebuild
            warnings.warn(f"surrogates {task.id}/{v.name}: unusable cache ({cache.one_line(err)}); rebuilding",
                          stacklevel=2)
    if policy is None:
        from mjadapt import policy as policy_mod
        policy = policy_mod.load_or_train(task, progress=progress)
    t0 = time.perf_counter()
    data = collect(task, v, policy, seed=seed, progress=progress)
    sur = train(task, data, v.name, key, seed=seed, progress=progress)
    sur.report["total_seconds"] = time.perf_counter() - t0
    bad = cache.all_finite({k: val for k, val in sur.to_arrays().items() if not k.startswith("heldout/")})
    if bad is not None:
        from mjadapt.policy import TrainingError
        raise TrainingError(f"surrogates {task.id}/{v.name}: training diverged (non-finite {bad}); "
                            f"lower [surrogate] learning_rate or check the [deployment] table")
    meta = {"report": {k: val for k, val in sur.report.items() if k != "cached"},
            "arch": sur.report["arch"]}
    cache.save(cache.artifact_path(KIND, task.id, v.name, key), key, sur.to_arrays(), meta)
    if progress:
        ev = sur.report["evaluation"]
        print(f"surrogates {task.id}/{v.name}: mu_NN rmse {ev['mu']['heldout_rmse']:.3g} "
              f"(persistence {ev['mu']['persistence_rmse']:.3g}), mu*_NN {ev['deep']['heldout_rmse']:.3g}, "
              f"{sur.report['data']['transitions']} transitions, {sur.report['total_seconds']:.0f} s")
    return sur


def train_report(task, variant: str | Variant | None, policy, surrogates: Surrogates) -> dict:
    """DESIGN §2: {"surrogates": {"mu", "deep", "sigma"}, "policy"} for train_report.json."""
    v = resolve_variant(task, variant)
    ev = evaluate(task, surrogates)
    rep, data = surrogates.report, surrogates.report["data"]
    sur = {}
    for name in ("mu", "deep", "sigma"):
        info = {k: val for k, val in rep[name].items()}
        train_n = data["covariance_train"] if name == "sigma" else data["train"]
        sur[name] = {**ev[name], **info, "train_samples": train_n}
    sur["sigma"]["calibration"] = surrogates.calibration
    sur["mu"]["embedder"] = surrogates.embed_dim > 0
    pol = {k: (val if isinstance(val, (int, float, str, bool, type(None))) else str(val))
           for k, val in getattr(policy, "report", {}).items()}
    from mjadapt.policy import policy_key
    pol["key"] = policy_key(task)
    return {"task": task.id, "variant": v.name, "key": surrogates.key, "cached": rep.get("cached", False),
            "data": {k: val for k, val in data.items() if k not in ("state_low", "state_high")},
            "surrogates": sur, "policy": pol}
