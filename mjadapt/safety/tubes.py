"""World tubes: where the REAL state will be, k = 1..H_s steps ahead, calibrated on MuJoCo.

The real state s_t is observed exactly, so the one-step world reach set is

    W_1 = E(mu_NN(s_t, a_t), lambda^2 Q_1)

and the tube of an action sequence a_t..a_{t+H-1} is W_k = E(mu_NN^k(s_t, a_t..), (lambda c_k)^2 Q_k),
k = 1..H: mu_NN rolled k steps, Q_k the shape of its k-step error against MuJoCo, c_k a
per-k normaliser and lambda one radius. Calibration (``fit``), split by rollout into three
folds: on fold A, Q_k = D_k (R_k + eps I) D_k (per-dimension std D_k, correlation R_k of
the k-step errors e_k) and c_k = the p-quantile of the Mahalanobis radius
m_k = sqrt(e_k' Q_k^-1 e_k); on fold B, split-conformal quantiles at level ceil((N+1)p)/N of

    reach:  m_1                      -> lambda_reach (W_1 holds s_{t+1} with probability ~p)
    tube:   max_k m_k / c_k          -> lambda_tube  (the whole future stays inside with ~p)

so one quantile covers all k jointly; fold C measures the coverage (``info``).

The safety check needs less than the whole state: a hard constraint reads a few states
(cruise's collision d_rel, the car's road band (x, y)), and ``sup`` over an ellipsoid reads
only that block of its shape. So each distinct index set I of the hard constraints gets
its own marginal tube E(., (lambda_I c_{k,I})^2 Q_k) with c_{k,I} and lambda_I fitted in the
same folds to the marginal radius m_{k,I} = sqrt(e_I' (Q_k)_II^-1 e_I): the real x_I lies in
the tube's projection with ~p, hence g(x) <= sup. One scalar radius for all n states lets an
error the constraint does not read (cruise's a_ego under a shifted lag, 255x its calibrated
size) widen the collision tube as much as one it does (d_rel: 3x). Windows of
one rollout overlap, so exchangeability holds between rollouts, not windows: the
guarantee is approximate, and the episode's online radius (online.py) corrects drift.

The data must be like what the sets are used for: a guarantee calibrated on pi*'s own
closed loop does not hold for an adapter. ``collect`` therefore drives the deployment
with pi* segments (H_s to 3 H_s steps) alternating with perturbation segments (1 to H_s
steps) of uniformly random actions, a random action held, the declared backup action,
pi* with exploration noise, or greedy one-step tracking of tau_opt on a noise-free copy
of the physics (adapters drift towards tau_opt, as in the surrogates' data); none of it
is used to train anything. The calibration is
cached as its own artifact kind, keyed on the surrogates' key (and the safety horizon,
the backup and p), and shipped for the default variants.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from mjadapt import cache
from mjadapt.safety.constraints import build_constraints, constraint_groups
from mjadapt.scenarios import make_deployment_env
from mjadapt.surrogates.data import track_action
from mjadapt.surrogates.model import Surrogates, _embed_np

TUBE_CODE_VERSION = "tubes-2"
KIND = "tubes"
#: Transitions per calibration (rollouts = ceil of this over the horizon, at least 6).
CALIBRATION_TRANSITIONS = 12_000
PERTURBATIONS = ("random", "hold", "backup", "explore", "track")
EXPLORATION = 0.1        # explore segments: pi* + N(0, (0.1 x action range)^2)
RIDGE = 1e-6             # eps of Q_k = D (R + eps I) D: the correlation is never singular
#: The online radius may move by up to this factor from its static value over an episode
#: (measured: an adapter on the car needs ~3x the static one-step radius, pi* 1x).
ONLINE_RANGE = 5.0
#: ... while the long-run miss rate stays within this of 1 - p (see online_rate).
ONLINE_TOLERANCE = 0.05
#: The plain rule spends this share of the tolerance (the dead band: up to 5^0.8 = 3.6x) ...
ONLINE_BAND = 0.8
#: ... and the faster step beyond it keeps the tolerance up to this factor (online_far).
ONLINE_FAR_RANGE = 100.0


def online_rate(steps: int) -> float:
    """eta of the online radius for an episode of ``steps`` steps (the rule).

    The update log lambda_{t+1} = log lambda_t + eta (miss_t - (1 - p)) telescopes:
    mean(miss) - (1 - p) = (log lambda_{T+1} - log lambda_1) / (eta T). If the radius needs
    to move by at most a factor ONLINE_RANGE, |mean(miss) - (1 - p)| <= ONLINE_TOLERANCE
    holds with eta = ln(ONLINE_RANGE) / (ONLINE_TOLERANCE T): cruise (T = 2000) 0.016,
    car (500) 0.064, linear car (100) 0.32."""
    return math.log(ONLINE_RANGE) / (ONLINE_TOLERANCE * max(int(steps), 1))


def online_far(rate: float) -> tuple[float, float]:
    """(B, G) of the online radius's far range for the step ``rate`` (safety.online).

    The radius is the plain rule's while the excess miss count |S| <= B = ONLINE_BAND
    ln(ONLINE_RANGE) / eta (the radius within 3.6x of its static value); beyond it the step
    is (1 + G) eta, with G chosen so that a radius that must move by ONLINE_FAR_RANGE
    still ends within ONLINE_TOLERANCE of 1 - p: ln(FAR) = eta B + (1 + G) eta (S_max - B),
    S_max = ln(ONLINE_RANGE) / eta. Cruise's pso-deep needs ~23x (the plain rule's 5x left
    it 0.10 short); the price is a coarser step out there (x1.16 per miss at T = 2000)."""
    ratio = math.log(ONLINE_FAR_RANGE) / math.log(ONLINE_RANGE)
    band = ONLINE_BAND * math.log(ONLINE_RANGE) / rate
    return band, (ratio - ONLINE_BAND) / (1.0 - ONLINE_BAND) - 1.0


@dataclass
class TubeModel:
    """Calibrated shapes and radii of the world sets of one variant's mu_NN."""

    shapes: np.ndarray          # (H, n, n) Q_k
    scale: np.ndarray           # (H,) c_k
    reach_radius: float         # lambda_reach
    tube_radius: float          # lambda_tube
    probability: float
    info: dict = field(default_factory=dict)
    groups: tuple[tuple[int, ...], ...] = ()    # the hard constraints' index sets I
    group_scale: np.ndarray | None = None       # (G, H) c_{k,I}
    group_radius: np.ndarray | None = None      # (G,) lambda_I

    @property
    def horizon(self) -> int:
        return len(self.scale)

    def group_shapes(self, g: int, radius: float) -> np.ndarray:
        """(H, n, n) shapes of group g's marginal tube at radius lambda: (lambda c_{k,I})^2 Q_k
        (only the I block is meant: a constraint on I reads no other entry)."""
        r = radius * self.group_scale[g]
        return (r * r)[:, None, None] * self.shapes

    def reach_shape(self, radius: float) -> np.ndarray:
        """Shape of W_1 at radius lambda: lambda^2 Q_1."""
        return radius * radius * self.shapes[0]

    def tube_shapes(self, radius: float) -> np.ndarray:
        """(H, n, n) shapes of W_1..W_H at radius lambda: (lambda c_k)^2 Q_k."""
        r = radius * self.scale
        return (r * r)[:, None, None] * self.shapes

    def to_arrays(self) -> dict:
        G, H = len(self.groups), self.horizon
        return {"shapes": self.shapes, "scale": self.scale,
                "radii": np.array([self.reach_radius, self.tube_radius, self.probability]),
                "group_sizes": np.array([len(g) for g in self.groups], int),
                "group_indices": np.array([i for g in self.groups for i in g], int),
                "group_scale": np.zeros((0, H)) if not G else np.asarray(self.group_scale, float),
                "group_radius": np.zeros(0) if not G else np.asarray(self.group_radius, float)}

    @classmethod
    def from_arrays(cls, arrays: dict, info: dict) -> "TubeModel":
        r = np.asarray(arrays["radii"], float)
        sizes, flat = np.asarray(arrays["group_sizes"], int), np.asarray(arrays["group_indices"], int)
        cuts = np.concatenate([[0], np.cumsum(sizes)])
        groups = tuple(tuple(int(i) for i in flat[a:b]) for a, b in zip(cuts[:-1], cuts[1:]))
        return cls(np.asarray(arrays["shapes"], float), np.asarray(arrays["scale"], float),
                   float(r[0]), float(r[1]), float(r[2]), info, groups,
                   np.asarray(arrays["group_scale"], float), np.asarray(arrays["group_radius"], float))


def rollout_centres(mu, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """mu_NN rolled along action sequences: (B, n) starts, (B, H, m) -> (B, H, n) centres."""
    x = np.asarray(states, float)
    out = np.empty(actions.shape[:2] + x.shape[-1:])
    for k in range(actions.shape[1]):
        x = mu(x, actions[:, k])
        out[:, k] = x
    return out


def centre_roller(surrogates):
    """``rollout_centres`` of ``surrogates.mu`` as ``roll(states, actions, groups=None)``.

    +safe rolls mu_NN H_s steps every step (twice where it intervenes: the proposal, then
    the backup search's candidates): with batches of 1-25 the cost is numpy's per-call
    overhead, not arithmetic. For the plain Surrogates' mu (not a subclass that redefines
    it, e.g. the online ones) the rollout runs the same operations in the same order on
    preallocated buffers. ``groups`` (row boundaries, e.g. (1,): row 0 and rows 1:)
    rolls several batches in one loop -- the elementwise operations shared, each group's
    matrix products its own BLAS call, so every group gets bit for bit the values of its
    own ``rollout_centres`` call (BLAS rounds a batch of 1 differently from a batch of 24;
    tests/test_safety_speed.py checks the equality).
    """
    if getattr(type(surrogates), "mu", None) is not Surrogates.mu:
        def roll(states, actions, groups=None):
            cuts = [0, *(groups or ()), len(actions)]
            return np.concatenate([rollout_centres(surrogates.mu, states[i:j], actions[i:j])
                                   for i, j in zip(cuts[:-1], cuts[1:])])
        return roll
    return lambda states, actions, groups=None: _fast_rollout(surrogates._view("mu"), states, actions, groups)


def _fast_rollout(v: dict, states: np.ndarray, actions: np.ndarray, groups=None) -> np.ndarray:
    """surrogates.model._mu_np step by step with out= buffers (see ``centre_roller``)."""
    s = np.asarray(states, float)
    A = np.asarray(actions, float)
    B, H, m = A.shape
    n = s.shape[-1]
    cuts = [0, *(groups or ()), B]
    rows = [slice(i, j) for i, j in zip(cuts[:-1], cuts[1:]) if j > i]
    out = np.empty((B, H, n))
    embed = v["embed"]
    d = embed["lin"][0].shape[1] if embed is not None else n     # mu_NN's input state width
    mean, std = v["in_mean"], v["in_std"]
    xa = (A - mean[d:]) / std[d:]                                # the action columns, all k at once
    x = np.empty((B, d + m))
    xs = x[:, :d]
    hs = [np.empty((B, w.shape[1])) for w, _ in v["hidden"]]
    (wo, bo), skip = v["out"], v["skip"]
    y = np.empty((B, wo.shape[1]))
    z = np.empty_like(y) if skip is not None else None

    def matmul(a, w, dest):    # np.dot: the same BLAS product as ``@`` (tested), less dispatch
        for r in rows:
            np.dot(a[r], w, out=dest[r])

    for k in range(H):
        if embed is not None:
            s = np.concatenate([_embed_np(embed, s[r]) for r in rows])
        np.subtract(s, mean[:d], out=xs)
        np.divide(xs, std[:d], out=xs)
        x[:, d:] = xa[:, k]
        h = x
        for (w, b), buf in zip(v["hidden"], hs):
            matmul(h, w, buf)
            np.add(buf, b, out=buf)
            np.maximum(buf, 0.0, out=buf)
            h = buf
        matmul(h, wo, y)
        np.add(y, bo, out=y)
        if skip is not None:
            matmul(x, skip, z)
            np.add(y, z, out=y)
        np.multiply(v["out_scale"], y, out=y)
        s = out[:, k]
        np.add(v["out_mean"], y, out=s)
    return out


def collect(task, variant, policy, horizon: int, seed: int = 0, progress: bool = False) -> list:
    """Calibration rollouts [(states (T+1, n), actions (T, m))] in the variant's MuJoCo deployment."""
    ep, spec = task.episode, task.safety
    T, m = ep.steps, len(ep.action_names)
    low, high = np.asarray(ep.action_low, float), np.asarray(ep.action_high, float)
    backup = None if spec.backup_action is None else np.asarray(spec.backup_action, float)
    rollouts = max(6, math.ceil(CALIBRATION_TRANSITIONS / T))
    rng = np.random.default_rng([seed, 30])
    env = make_deployment_env(task, params=variant.deployment, seed=seed)
    pol = policy.for_environment(task, env.params)
    tau = np.asarray(policy.tau_opt)
    out = []
    for r in range(rollouts):
        env.task.random = np.random.RandomState(int(rng.integers(2**31)))
        s = env.reset().observation["state"].copy()
        S, A = [s], []
        kind, left, held = "policy", int(rng.integers(0, 3 * horizon + 1)), None
        for t in range(T):
            while left <= 0:
                if kind == "policy":
                    kind, left = PERTURBATIONS[int(rng.integers(len(PERTURBATIONS)))], int(rng.integers(1, horizon + 1))
                    held = rng.uniform(low, high)
                    if kind == "backup":   # the declared backup, or "hold": pi*'s action held
                        held = backup if backup is not None else np.clip(pol(s), low, high)
                else:
                    kind, left = "policy", int(rng.integers(horizon, 3 * horizon + 1))
            left -= 1
            if kind == "policy":
                a = pol(s)
            elif kind == "explore":
                a = pol(s) + rng.normal(size=m) * EXPLORATION * (high - low)
            elif kind == "random":
                a = rng.uniform(low, high)
            elif kind == "track":
                a, _ = track_action(env, tau[min(t + 1, len(tau) - 1)], low, high, rng,
                                     np.clip(pol(s), low, high))
            else:
                a = held
            a = np.clip(np.asarray(a, float).reshape(m), low, high)
            s = env.step(a).observation["state"].copy()
            if not np.all(np.isfinite(s)):
                break
            S.append(s)
            A.append(a)
        out.append((np.asarray(S), np.asarray(A).reshape(-1, m)))
    return out


def _conformal(scores: np.ndarray, p: float) -> float:
    n = len(scores)
    level = min(1.0, math.ceil((n + 1) * p) / n)
    return float(np.quantile(scores, level, method="higher"))


def marginal_radius(errors: np.ndarray, inverse: np.ndarray, index) -> np.ndarray:
    """m_{k,I} = sqrt(e_I' inverse e_I) of (..., n) errors, inverse = ((Q_k)_II)^-1 (..., |I|, |I|)."""
    e = np.asarray(errors, float)[..., list(index)]
    return np.sqrt(np.maximum(np.einsum("...i,...ij,...j->...", e, inverse, e), 0.0))


def block_inverses(shapes: np.ndarray, index) -> np.ndarray:
    """((Q_k)_II)^-1 for every k: (H, |I|, |I|)."""
    i = list(index)
    return np.linalg.inv(shapes[:, i][:, :, i])


def fit(mu, rollouts: list, horizon: int, p: float, groups=()) -> TubeModel:
    """Q_k, c_k and the conformal radii from calibration rollouts, and the marginal tube of
    each index set in ``groups`` (module doc)."""
    errors, fold = [[] for _ in range(horizon)], []
    for r, (S, A) in enumerate(rollouts):
        N = len(A) - horizon + 1
        if N <= 0:
            continue
        idx = np.arange(N)[:, None] + np.arange(horizon)[None]
        centres = rollout_centres(mu, S[:N], A[idx])
        for k in range(horizon):
            errors[k].append(S[k + 1: k + 1 + N] - centres[:, k])
        fold.append(np.full(N, r % 3))
    if not fold:
        raise ValueError(f"no calibration window of {horizon} steps (episodes too short)")
    E = np.stack([np.vstack(e) for e in errors], 1)          # (N, H, n)
    fold = np.concatenate(fold)
    a, b, c = fold == 0, fold == 1, fold == 2
    n = E.shape[-1]
    std = E[a].std(0)                                          # (H, n)
    std = np.maximum(std, 1e-9 * np.maximum(std.max(1, keepdims=True), 1e-300))
    shapes = np.empty((horizon, n, n))
    for k in range(horizon):
        z = E[a, k] / std[k]
        R = np.corrcoef(z, rowvar=False).reshape(n, n)
        R = np.where(np.isfinite(R), R, np.eye(n))
        shapes[k] = (R + RIDGE * np.eye(n)) * std[k][:, None] * std[k][None, :]
    inv = np.linalg.inv(shapes)
    radius = np.sqrt(np.einsum("bki,kij,bkj->bk", E, inv, E))   # (N, H) Mahalanobis m_k
    scale = np.quantile(radius[a], p, axis=0)
    scale = np.maximum(scale, 1e-12)
    joint = (radius / scale).max(1)
    reach, tube = _conformal(radius[b, 0], p), _conformal(joint[b], p)
    per_k = (radius[c] <= tube * scale).mean(0)
    g_scale, g_radius, g_cov = [], [], {}
    for index in groups:
        m = marginal_radius(E, block_inverses(shapes, index)[None], index)     # (N, H)
        sc = np.maximum(np.quantile(m[a], p, axis=0), 1e-12)
        joint_i = (m / sc).max(1)
        g_scale.append(sc)
        g_radius.append(_conformal(joint_i[b], p))
        g_cov[",".join(map(str, index))] = float(np.mean(joint_i[c] <= g_radius[-1]))
    info = {"probability": p, "horizon": horizon, "windows": {"shape": int(a.sum()), "quantile": int(b.sum()),
                                                              "test": int(c.sum())},
            "rollouts": len(rollouts),
            "test_coverage": {"reach": float(np.mean(radius[c, 0] <= reach)),
                              "tube_all": float(np.mean(joint[c] <= tube)),
                              "tube_per_k_min": float(per_k.min()),
                              "constraint_tubes": g_cov},
            "method": "split conformal by rollout: Q_k, c_k on fold A, quantiles on fold B, "
                      "coverage on fold C (docs/design.md §3.12)"}
    G = len(groups)
    return TubeModel(shapes, scale, reach, tube, p, info, tuple(tuple(g) for g in groups),
                     np.array(g_scale).reshape(G, horizon), np.array(g_radius, float))


def tube_key(task, surrogate_key: str) -> str:
    """The cache key of a tube calibration: the surrogates' key and what the calibration reads."""
    s = task.safety
    return task.fingerprint(TUBE_CODE_VERSION, surrogate_key, s.horizon, s.backup_action,
                            task.adapter.probability, CALIBRATION_TRANSITIONS, PERTURBATIONS, EXPLORATION,
                            hard_groups(task))


def hard_groups(task) -> tuple[tuple[int, ...], ...]:
    """The index sets of the task's hard constraints (constraints.constraint_groups)."""
    return constraint_groups(build_constraints(task))


def load_or_calibrate(task, variant, policy, surrogates, progress: bool = False, seed: int = 0,
                      force: bool = False) -> TubeModel:
    """The variant's tube calibration from the cache (or the shipped artifact), else collected
    in its MuJoCo deployment and cached (cruise ~30 s, car ~20-30 s, linear car ~7-20 s on 2
    cores); ``force``: recalibrate (the surrogates were retrained under the same key)."""
    key = tube_key(task, surrogates.key)
    found = None if force else cache.load_any(KIND, task.id, variant.name, key)
    if found is not None:
        try:
            return TubeModel.from_arrays(found[0], found[1].get("info", {}))
        except (KeyError, ValueError, IndexError):
            pass   # unusable content under a valid header: recalibrate
    t0 = time.perf_counter()
    rollouts = collect(task, variant, policy, task.safety.horizon, seed, progress)
    model = fit(surrogates.mu, rollouts, task.safety.horizon, task.adapter.probability, hard_groups(task))
    model.info["collect_seconds"] = time.perf_counter() - t0
    model.info["variant"] = variant.name
    cache.save(cache.artifact_path(KIND, task.id, variant.name, key), key, model.to_arrays(),
               {"info": model.info})
    if progress:
        t = model.info["test_coverage"]
        print(f"tubes {task.id}/{variant.name}: H_s = {model.horizon}, test coverage reach {t['reach']:.3f}, "
              f"tube {t['tube_all']:.3f} (nominal {model.probability}), {model.info['collect_seconds']:.0f} s")
    return model
