"""``cem@H`` / ``mppi@H`` (and ``-deep``): the sampling planners of model-based RL.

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
"""

from __future__ import annotations

import numpy as np

from mjadapt.adapters.base import Decision, Objective, Optimiser, StepInput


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
        predict = self.predictor()
        plan, info = self.optimise(lambda plans: objective.sequence(predict, plans),
                                   self.nominal(step), rng)
        self.plan = plan
        return Decision(plan[0].copy(), info=info)

    def optimise(self, cost, mean: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, dict]:
        raise NotImplementedError


class CemPlanner(SequencePlanner):
    id = "cem"

    def optimise(self, cost, mean, rng):
        spec = self.context.task.adapter
        low, high = self.context.low, self.context.high
        return cross_entropy(cost, mean, low, high, rng, spec.cem_population, spec.cem_elites,
                             spec.cem_iterations, spec.cem_init_std * (high - low),
                             spec.cem_smoothing)


class CemDeepPlanner(CemPlanner):
    id = "cem-deep"
    model = "deep"


class MppiPlanner(SequencePlanner):
    id = "mppi"

    def optimise(self, cost, mean, rng):
        spec = self.context.task.adapter
        low, high = self.context.low, self.context.high
        return mppi(cost, mean, low, high, rng, spec.mppi_samples, spec.mppi_iterations,
                    spec.mppi_noise_std * (high - low), spec.mppi_temperature)


class MppiDeepPlanner(MppiPlanner):
    id = "mppi-deep"
    model = "deep"


def cross_entropy(cost, mean, low, high, rng, population: int, elites: int, iterations: int,
                  init_std, smoothing: float) -> tuple[np.ndarray, dict]:
    """PETS-style CEM over (H, m) sequences in the box; returns (best sequence, info)."""
    mean = np.clip(np.asarray(mean, float), low, high)
    std = np.broadcast_to(np.asarray(init_std, float), mean.shape).copy()
    best, best_cost = mean.copy(), float(cost(mean[None])[0])
    for _ in range(iterations):
        samples = np.clip(mean + std * rng.standard_normal((population,) + mean.shape), low, high)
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
         temperature: float) -> tuple[np.ndarray, dict]:
    """MPPI update of the nominal (H, m) plan; returns (new plan, info)."""
    plan = np.clip(np.asarray(mean, float), low, high)
    for _ in range(iterations):
        eps = noise_std * rng.standard_normal((samples,) + plan.shape)
        eps[0] = 0.0
        cand = np.clip(plan + eps, low, high)
        c = cost(cand)
        spread = float(np.median(c) - c.min())
        lam = temperature * spread if spread > 0 else 1.0
        w = np.exp(-(c - c.min()) / lam)
        plan = np.clip((w[:, None, None] * cand).sum(0) / w.sum(), low, high)
    return plan, {"cost": float(cost(plan[None])[0]), "evaluations": samples * iterations + 1}
