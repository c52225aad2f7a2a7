"""``cem@H`` / ``mppi@H`` (and ``-deep``), ``icem@H`` / ``smppi@H``: the sampling planners of
model-based RL, the last two sampling smooth sequences.

Both plan an H-action sequence through a learned model with the sequence
objective of :class:`~mjadapt.adapters.base.Objective` and apply its first
action (receding horizon); the next step warm-starts from the plan shifted by
one (last action repeated), the first step from pi*(s_0) held. ``cem``/``mppi``
roll through mu_NN (the surrogate the SDPs use), ``cem-deep``/``mppi-deep``
through mu*_NN. Samples are drawn from ``default_rng((seed, step))``, so a run
repeats exactly; budgets (samples x iterations) are the task's ``[adapter]``
``cem_*`` / ``mppi_*`` settings. Written here (about 60 lines) rather than
taken from mbrl-lib, whose optimisers expect torch models and its own config
system; the update rules are the published ones:

* CEM as in PETS (Chua et al. 2018; mbrl-lib ``CEMOptimizer``): sample a
  Gaussian around the mean clipped to the box, refit mean and std to the
  ``cem_elites`` best, smoothed by ``cem_smoothing`` (new = a*old + (1-a)*fit);
  the std restarts at ``cem_init_std`` x box width every step. Returns the
  best sequence seen (the warm start is always a sample).
* MPPI (Williams et al. 2017): perturb the nominal plan with N(0, sigma^2),
  weight each sample by exp(-(J - J_min) / lambda) and move the plan to the
  weighted mean. lambda is ``mppi_temperature`` times the batch's cost spread
  (median - min), so one setting serves every task's units. The unperturbed
  plan is one of the samples.
* iCEM (Pinneri et al. 2020): CEM whose samples are coloured noise with power
  spectrum 1/f^beta along the horizon (``icem_beta`` = 2: a random-walk-like,
  smooth sequence) instead of white noise; a fraction ``icem_keep_elites`` of the
  elites is carried to the next iteration (not re-evaluated) and, shifted by one
  step, to the next time step; the mean is a sample of the first and the last
  iteration. Same budget as ``cem`` (at most population x iterations evaluations).
* Smooth MPPI (Kim et al. 2022): MPPI in action-rate space. The nominal is a
  sequence of action changes v_1..v_H from a_{t-1}; samples perturb it, the plan is
  a_{t-1} + cumsum(v) (clipped into the box, rates recomputed from the clipped
  plan), and the weighted mean moves the rates. Its per-step noise is
  ``mppi_noise_std`` x width / sqrt(H), so the end of the horizon spreads as far as
  MPPI's white noise. Same budget as ``mppi``.

Every planner searches the step's :class:`~mjadapt.adapters.base.SearchBox` (the
action box and the slew-rate limit, the same for every optimiser): samples are
projected into it with ``box.clip_plans``, noise scales are fractions of its width.
"""

from __future__ import annotations

import numpy as np

from mjadapt.adapters.base import Decision, Objective, Optimiser, SearchBox, StepInput


class SequencePlanner(Optimiser):
    """Shared part: the warm-started nominal plan and the receding-horizon step."""

    sequence = True
    model = "mu"

    def reset(self) -> None:
        self.plan = None

    def nominal(self, step: StepInput) -> np.ndarray:
        """(H, m): the previous plan shifted by one step, or pi*(s_t) held on the first step."""
        plan = getattr(self, "plan", None)
        if plan is None:
            return np.tile(np.asarray(step.policy_action, float), (self.horizon, 1))
        return np.concatenate([plan[1:], plan[-1:]])

    def propose(self, step: StepInput, objective: Objective) -> Decision:
        rng = np.random.default_rng([self.context.seed, step.k])
        predict, box = self.predictor(), self.box(step)
        plan, info = self.optimise(lambda plans: objective.sequence(predict, plans),
                                   box.clip_plans(self.nominal(step)[None])[0], box, rng, step)
        self.plan = plan
        return Decision(plan[0].copy(), info=info)

    def optimise(self, cost, mean: np.ndarray, box: SearchBox, rng: np.random.Generator,
                 step: StepInput) -> tuple[np.ndarray, dict]:
        raise NotImplementedError


def width(box: SearchBox) -> np.ndarray:
    """The action box's width, the unit of every planner's noise."""
    return box.plan_high - box.plan_low


class CemPlanner(SequencePlanner):
    id = "cem"

    def optimise(self, cost, mean, box, rng, step):
        spec = self.context.task.adapter
        return cross_entropy(cost, mean, box.plan_low, box.plan_high, rng, spec.cem_population,
                             spec.cem_elites, spec.cem_iterations, spec.cem_init_std * width(box),
                             spec.cem_smoothing, clip=box.clip_plans)


class CemDeepPlanner(CemPlanner):
    id = "cem-deep"
    model = "deep"


class MppiPlanner(SequencePlanner):
    id = "mppi"

    def optimise(self, cost, mean, box, rng, step):
        spec = self.context.task.adapter
        return mppi(cost, mean, box.plan_low, box.plan_high, rng, spec.mppi_samples, spec.mppi_iterations,
                    spec.mppi_noise_std * width(box), spec.mppi_temperature, clip=box.clip_plans)


class MppiDeepPlanner(MppiPlanner):
    id = "mppi-deep"
    model = "deep"


class IcemPlanner(SequencePlanner):
    """iCEM: coloured-noise CEM with elites kept across iterations and time steps."""

    id = "icem"

    def reset(self) -> None:
        super().reset()
        self.elites = None

    def optimise(self, cost, mean, box, rng, step):
        spec = self.context.task.adapter
        shifted = None
        if getattr(self, "elites", None) is not None:
            shifted = box.clip_plans(np.concatenate([self.elites[:, 1:], self.elites[:, -1:]], axis=1))
        plan, info, self.elites = icem(cost, mean, box.clip_plans, rng, spec.cem_population,
                                       spec.cem_elites, spec.cem_iterations, spec.cem_init_std * width(box),
                                       spec.cem_smoothing, spec.icem_beta, spec.icem_keep_elites, shifted)
        return plan, info


class SmoothMppiPlanner(SequencePlanner):
    """Smooth MPPI: MPPI on the action changes, integrated from a_{t-1}."""

    id = "smppi"

    def optimise(self, cost, mean, box, rng, step):
        spec = self.context.task.adapter
        start = mean[0] if step.prev_action is None else np.asarray(step.prev_action, float)
        noise = spec.mppi_noise_std * width(box) / np.sqrt(len(mean))
        return smooth_mppi(cost, mean, start, box.clip_plans, rng, spec.mppi_samples, spec.mppi_iterations,
                           noise, spec.mppi_temperature)


def _clipper(low, high, clip):
    return clip if clip is not None else (lambda plans: np.clip(plans, low, high))


def cross_entropy(cost, mean, low, high, rng, population: int, elites: int, iterations: int,
                  init_std, smoothing: float, clip=None) -> tuple[np.ndarray, dict]:
    """PETS-style CEM over (H, m) sequences in the box (``clip``: a SearchBox's clip_plans);
    returns (best sequence, info)."""
    clip = _clipper(low, high, clip)
    mean = clip(np.asarray(mean, float)[None])[0]
    std = np.broadcast_to(np.asarray(init_std, float), mean.shape).copy()
    best, best_cost = mean.copy(), float(cost(mean[None])[0])
    for _ in range(iterations):
        samples = clip(mean + std * rng.standard_normal((population,) + mean.shape))
        samples[0] = mean
        c = cost(samples)
        order = np.argsort(c, kind="stable")[:elites]
        if c[order[0]] < best_cost:
            best, best_cost = samples[order[0]].copy(), float(c[order[0]])
        elite = samples[order]
        mean = smoothing * mean + (1 - smoothing) * elite.mean(0)
        std = smoothing * std + (1 - smoothing) * elite.std(0)
    return best, {"cost": best_cost, "evaluations": 1 + population * iterations}


def mppi(cost, mean, low, high, rng, samples: int, iterations: int, noise_std,
         temperature: float, clip=None) -> tuple[np.ndarray, dict]:
    """MPPI update of the nominal (H, m) plan; returns (new plan, info)."""
    clip = _clipper(low, high, clip)
    plan = clip(np.asarray(mean, float)[None])[0]
    for _ in range(iterations):
        eps = noise_std * rng.standard_normal((samples,) + plan.shape)
        eps[0] = 0.0
        cand = clip(plan + eps)
        plan = clip(_mppi_mean(cand, cost(cand), temperature)[None])[0]
    return plan, {"cost": float(cost(plan[None])[0]), "evaluations": samples * iterations + 1}


def _mppi_mean(values: np.ndarray, c: np.ndarray, temperature: float) -> np.ndarray:
    """Weighted mean with exp(-(J - J_min) / lambda), lambda = temperature x (median - min)."""
    spread = float(np.median(c) - c.min())
    lam = temperature * spread if spread > 0 else 1.0
    w = np.exp(-(c - c.min()) / lam)
    return (w.reshape((-1,) + (1,) * (values.ndim - 1)) * values).sum(0) / w.sum()


def colored_noise(beta: float, shape: tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
    """Gaussian noise with power spectrum 1/f^beta along the last axis and unit variance: the
    spectral algorithm of the ``colorednoise`` package (Timmer & Koenig 1995) that iCEM uses,
    normalised by its exact variance (the package leaves the f = 0 term out of it). beta = 0
    is white noise, 2 brown (a random walk's spectrum)."""
    n = shape[-1]
    f = np.fft.rfftfreq(n)
    f[0] = 1.0 / n                              # f_min = 1/n: the lowest frequency kept
    scale = f ** (-beta / 2.0)
    re = rng.standard_normal(shape[:-1] + (len(f),)) * scale
    im = rng.standard_normal(shape[:-1] + (len(f),)) * scale
    weight = np.full(len(f), 4.0)               # var(x_t) = sum_k weight_k scale_k^2 / n^2
    im[..., 0], re[..., 0], weight[0] = 0.0, re[..., 0] * np.sqrt(2.0), 2.0
    if n % 2 == 0 and n > 1:                    # the Nyquist term is real
        im[..., -1], re[..., -1], weight[-1] = 0.0, re[..., -1] * np.sqrt(2.0), 2.0
    std = np.sqrt(np.sum(weight * scale ** 2)) / n
    return np.fft.irfft(re + 1j * im, n=n, axis=-1) / std


def icem(cost, mean, clip, rng, population: int, elites: int, iterations: int, init_std,
         smoothing: float, beta: float, keep_fraction: float, shifted=None):
    """iCEM over (H, m) sequences; returns (best sequence, info, the last elites)."""
    mean = clip(np.asarray(mean, float)[None])[0]
    H, m = mean.shape
    std = np.broadcast_to(np.asarray(init_std, float), mean.shape).copy()
    keep = max(1, int(round(keep_fraction * elites))) if keep_fraction > 0 else 0
    carried, carried_cost = np.zeros((0, H, m)), np.zeros(0)
    best, best_cost, evaluations, elite = mean.copy(), np.inf, 0, None
    for it in range(iterations):
        extra = shifted[:keep] if it == 0 and shifted is not None and keep else np.zeros((0, H, m))
        fresh = population - len(carried) - len(extra)
        noise = np.swapaxes(colored_noise(beta, (fresh, m, H), rng), 1, 2)
        samples = clip(mean + std * noise)
        if it in (0, iterations - 1):
            samples[0] = mean
        samples = np.concatenate([extra, samples])
        c = np.asarray(cost(samples), float)
        evaluations += len(samples)
        pool, pool_cost = np.concatenate([carried, samples]), np.concatenate([carried_cost, c])
        order = np.argsort(pool_cost, kind="stable")[:elites]
        if pool_cost[order[0]] < best_cost:
            best, best_cost = pool[order[0]].copy(), float(pool_cost[order[0]])
        elite = pool[order]
        mean = smoothing * mean + (1 - smoothing) * elite.mean(0)
        std = smoothing * std + (1 - smoothing) * elite.std(0)
        carried, carried_cost = elite[:keep], pool_cost[order][:keep]
    return best, {"cost": best_cost, "evaluations": evaluations}, elite


def rate_space_samples(start: np.ndarray, rates: np.ndarray, noise_std, rng: np.random.Generator,
                       samples: int, clip) -> np.ndarray:
    """Smooth MPPI's samples: start + cumsum(rates + N(0, noise_std^2)) per plan, clipped (the
    unperturbed rates are sample 0)."""
    eps = np.asarray(noise_std, float) * rng.standard_normal((samples,) + rates.shape)
    eps[0] = 0.0
    return clip(start + np.cumsum(rates + eps, axis=1))


def smooth_mppi(cost, mean, start, clip, rng, samples: int, iterations: int, noise_std,
                temperature: float) -> tuple[np.ndarray, dict]:
    """MPPI on the action changes of the (H, m) plan from ``start`` (a_{t-1}); returns (plan, info)."""
    start = np.asarray(start, float)
    plan = clip(np.asarray(mean, float)[None])[0]
    rates = np.diff(np.concatenate([start[None], plan]), axis=0)
    for _ in range(iterations):
        cand = rate_space_samples(start, rates, noise_std, rng, samples, clip)
        cand_rates = np.diff(np.concatenate([np.broadcast_to(start, (samples, 1) + start.shape), cand], 1), axis=1)
        rates = _mppi_mean(cand_rates, cost(cand), temperature)
    plan = clip((start + np.cumsum(rates, axis=0))[None])[0]
    return plan, {"cost": float(cost(plan[None])[0]), "evaluations": samples * iterations + 1}
