"""``mppi@H`` against a peer, pytorch-mppi's ``MPPI``, on the same states, surrogate, horizon,
sample budget, action box, noise and cost (issue #35).

    python -m mjadapt.profile TASK --mppi-peer [--steps N] [--seed S] [--horizon H]

Runs one ``mppi@H`` episode (the task's deploy surrogates) and, at every step, plans three times
on the same live state, in rotating order (so a shared machine's load falls on all alike):

* ``mjadapt``: our planner's decision as ``MppiPlanner.propose`` makes it (numpy, the
  surrogate's numpy forward);
* ``pytorch-mppi``: ``pytorch_mppi.MPPI`` with mu_NN's torch module as its dynamics (under
  ``torch.no_grad``), ``mppi_samples`` samples, horizon H, ``mppi_iterations`` calls of
  ``command(state, shift_nominal_trajectory=False)`` per decision, noise
  N(0, diag(mppi_noise_std x box width)^2), controls clamped to the step's action box, and
  our :meth:`Objective.sequence` as its cost (see :class:`PeerMppi`), as published: its
  control cost on each sample;
* ``pytorch-mppi-matched``: the same with that control cost off, so that each sample's cost
  is exactly our objective;
* ``pytorch-mppi-matched-np``: as ``-matched``, its dynamics mu_NN's numpy forward (the one
  ours rolls; torch tensors in and out), which separates the library's own overhead from
  torch's per-call cost on batches of 64 (docs/design.md: why the project has numpy forwards).

Both warm-start alike: the own previous plan shifted by one (last action repeated), pi*(s_0)
held on the first step. The episode applies ours, so both are judged on the states our MPPI
visited. What cannot match exactly (said in the report too): the peer adds its control cost
lambda sum u' Sigma^-1 eps (Williams et al. 2017) to every sample's cost (computed before the
rollout, so with the previous iteration's lambda; ``-matched`` turns it off), does not keep the
unperturbed plan among its samples, clamps to the box element-wise (a declared slew-rate
limit is applied to its final plan only) and skips our final cost evaluation. Its
temperature follows our rule (``mppi_temperature`` x the batch's cost spread, median - min)
rather than a fixed lambda, so one setting serves every state, as ours does.

The objective each reaches is our sequence cost of its plan through mu_NN, beside that of pi*
held H steps (the planners' common starting candidate on the first step).
"""
from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from mjadapt import run as run_mod
from mjadapt.adapters import planners
from mjadapt.adapters.base import Objective, SearchBox, StepInput

#: ours; the peer as published (its control cost on); the peer on exactly our cost (control cost
#: off); the same rolling mu_NN's numpy forward (the one ours uses) instead of its torch module
PLANNERS = ("mjadapt", "pytorch-mppi", "pytorch-mppi-matched", "pytorch-mppi-matched-np")


def _peer_class():
    """pytorch_mppi.MPPI with our temperature rule (imported here: an optional dependency,
    the ``peer`` extra)."""
    try:
        from pytorch_mppi import MPPI
    except ImportError as err:
        raise ImportError(f"--mppi-peer needs pytorch-mppi ({err}): pip install 'mjadapt[peer]'") from err

    class SpreadTemperatureMPPI(MPPI):
        """lambda = temperature x (median - min) of the batch's objective values, as
        ``planners._mppi_mean`` (``cost_spread`` is set by the cost; not the spread of the
        library's total, whose control cost scales with lambda: lambda would feed on itself
        and overflow within a few steps, as a first version did on car2)."""

        temperature, cost_spread = 0.5, 0.0

        def _compute_weighting(self, cost_total):
            spread = self.cost_spread
            self.lambda_ = self.temperature * spread if spread > 0 else 1.0
            return super()._compute_weighting(cost_total)

    return SpreadTemperatureMPPI


def replay(states: np.ndarray):
    """A 'model' that returns the rolled-out states (B, H, n) one step after another, so
    :meth:`Objective.sequence` scores a rollout made elsewhere with the one cost code."""
    steps = iter(np.swapaxes(states, 0, 1))
    return lambda s, a: next(steps)


class PeerMppi:
    """pytorch-mppi's MPPI set up as mjadapt's ``mppi@H`` on one task (``context``)."""

    def __init__(self, context, horizon: int, torch_mu=None, control_cost: bool = True,
                 numpy_dynamics: bool = False):
        spec = context.task.adapter
        self.context, self.horizon, self.control_cost = context, horizon, control_cost
        self.numpy_mu = context.surrogates.mu if numpy_dynamics else None
        self.samples, self.iterations = spec.mppi_samples, spec.mppi_iterations
        self.noise_std, self.temperature = spec.mppi_noise_std, spec.mppi_temperature
        self.torch_mu = torch_mu if torch_mu is not None else context.surrogates.mu_model
        self.cls, self.ctrl, self._width = _peer_class(), None, None
        self.objective: Objective | None = None
        self.plan: np.ndarray | None = None

    def reset(self) -> None:
        self.plan = None

    def _controller(self, box: SearchBox):
        """One controller per noise scale (the box width; constant on a task's fixed box)."""
        width = planners.width(box)
        if self.ctrl is None or not np.array_equal(width, self._width):
            n = len(self.context.low)
            sigma = torch.diag(torch.as_tensor((self.noise_std * width) ** 2, dtype=torch.float64))
            self.ctrl = self.cls(self._dynamics, self._running_cost, self.torch_mu.n, sigma.reshape(n, n),
                                 num_samples=self.samples, horizon=self.horizon,
                                 terminal_state_cost=self._sequence_cost)
            self.ctrl.temperature, self._width = self.temperature, width
            if not self.control_cost:   # the sample's cost is then exactly our objective
                self.ctrl._compute_action_cost = torch.zeros_like
        return self.ctrl

    def _dynamics(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        if self.numpy_mu is not None:
            return torch.from_numpy(self.numpy_mu(s.numpy(), a.numpy()))
        return self.torch_mu(s, a)

    def _running_cost(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return torch.zeros(len(s), dtype=s.dtype)   # the whole cost is the sequence cost below

    def _sequence_cost(self, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Our Objective.sequence of the peer's rollout ((1, K, H, n) states, (1, K, H, m) actions)."""
        s, a = states[0].numpy(), actions[0].numpy()
        c = self.objective.sequence(replay(s), a)
        self.ctrl.cost_spread = float(np.median(c) - c.min())
        return torch.from_numpy(c)

    def nominal(self, step: StepInput) -> np.ndarray:
        """The warm start, by the rule of ``SequencePlanner.nominal``."""
        if self.plan is None:
            return np.tile(np.asarray(step.policy_action, float), (self.horizon, 1))
        return np.concatenate([self.plan[1:], self.plan[-1:]])

    def propose(self, step: StepInput, objective: Objective, box: SearchBox) -> np.ndarray:
        """The peer's (H, m) plan for this step (its first action is the decision)."""
        torch.manual_seed(int(self.context.seed) * 1_000_003 + int(step.k))
        ctrl = self._controller(box)
        self.objective = objective
        ctrl.u_min = torch.as_tensor(box.plan_low, dtype=torch.float64)
        ctrl.u_max = torch.as_tensor(box.plan_high, dtype=torch.float64)
        ctrl.U = torch.from_numpy(box.clip_plans(self.nominal(step)[None])[0])
        state = torch.as_tensor(np.asarray(step.state, float))
        with torch.no_grad():
            for _ in range(self.iterations):
                ctrl.command(state, shift_nominal_trajectory=False)
        self.plan = box.clip_plans(ctrl.U.numpy()[None])[0]
        return self.plan


def make_peers(context, horizon: int) -> dict[str, PeerMppi]:
    """The peers of PLANNERS[1:]: as published, with its control cost off, and that on the numpy mu_NN."""
    return {PLANNERS[1]: PeerMppi(context, horizon), PLANNERS[2]: PeerMppi(context, horizon, control_cost=False),
            PLANNERS[3]: PeerMppi(context, horizon, control_cost=False, numpy_dynamics=True)}


def plan_all(ours: planners.MppiPlanner, peers: dict[str, PeerMppi], step: StepInput, objective: Objective,
             rotate: int = 0) -> dict:
    """Every planner's decision on one step, in PLANNERS order rotated by ``rotate`` (so load
    falls on all alike): {name: {plan, wall, cpu, cost}} plus ``hold``, the sequence cost of
    pi*(s_t) held H steps (in the box)."""
    box, predict = step.box, ours.predictor()
    order = PLANNERS[rotate % len(PLANNERS):] + PLANNERS[:rotate % len(PLANNERS)]
    out = {}
    for name in order:
        t0, c0 = time.perf_counter(), time.process_time()
        if name == PLANNERS[0]:
            ours.propose(step, objective)
            plan = ours.plan                        # propose keeps its (H, m) plan
        else:
            plan = peers[name].propose(step, objective, box)
        wall, cpu = 1e3 * (time.perf_counter() - t0), 1e3 * (time.process_time() - c0)
        out[name] = {"plan": np.array(plan), "wall": wall, "cpu": cpu,
                     "cost": float(objective.sequence(predict, plan[None])[0])}
    hold = box.clip_plans(np.tile(np.asarray(step.policy_action, float), (ours.horizon, 1))[None])
    out["hold"] = float(objective.sequence(predict, hold)[0])
    return out


def mppi_against_peer(task_id: str = "car", steps: int = 100, seed: int = 0, horizon: int = 10) -> dict:
    """{planner: {wall, cpu, cost: {median, p95}, ratios to ours, steps with a lower objective
    than ours and than pi* held}}, plus pi* held's objective, the budget and the steps timed:
    one ``mppi@H`` episode, every planner on each of its states."""
    torch.set_num_threads(1)
    _peer_class()                       # fail here, before the episode, if pytorch-mppi is absent
    rec = {name: {"wall": [], "cpu": [], "cost": []} for name in PLANNERS}
    hold, budget = [], {}
    orig = planners.MppiPlanner.propose
    peers: dict[int, dict] = {}

    def propose(self, step, objective):
        if self.model != "mu":
            return orig(self, step, objective)
        if id(self) not in peers or step.k == 0:
            peers[id(self)] = make_peers(self.context, self.horizon)
        planners.MppiPlanner.propose = orig         # ours as it is, inside the timer
        try:
            r = plan_all(self, peers[id(self)], step, objective, step.k)
        finally:
            planners.MppiPlanner.propose = propose
        for name in PLANNERS:
            for key in ("wall", "cpu", "cost"):
                rec[name][key].append(r[name][key])
        hold.append(r["hold"])
        spec = self.context.task.adapter
        budget["text"] = (f"H = {self.horizon}, {spec.mppi_samples} samples x {spec.mppi_iterations} "
                          f"iterations, noise {spec.mppi_noise_std} x box width, temperature "
                          f"{spec.mppi_temperature} x cost spread, action_box = {spec.action_box}")
        self.plan = r[PLANNERS[0]]["plan"]
        return planners.Decision(self.plan[0].copy(), info={"cost": r[PLANNERS[0]]["cost"]})

    planners.MppiPlanner.propose = propose
    try:
        with tempfile.TemporaryDirectory() as tmp:
            run_mod.execute(task_id, methods=[f"mppi@{horizon}"], steps=steps, seed=seed, out=Path(tmp),
                            record=False, progress=False)
    finally:
        planners.MppiPlanner.propose = orig
    skip = min(3, len(hold) // 4)      # the first decisions warm up torch and numpy
    stat = lambda v: {"median": float(np.median(v[skip:])), "p95": float(np.percentile(v[skip:], 95))}
    h, ours = np.asarray(hold[skip:]), np.asarray(rec[PLANNERS[0]]["cost"][skip:])
    res = {}
    for name, r in rec.items():
        c = np.asarray(r["cost"][skip:])
        res[name] = {"wall": stat(r["wall"]), "cpu": stat(r["cpu"]), "cost": stat(r["cost"]),
                     "below_hold": int((c < h).sum()), "below_ours": int((c < ours).sum()),
                     "nonfinite": int((~np.isfinite(c)).sum()),
                     "cost_ratio_median": float(np.median(c / np.maximum(ours, 1e-300))),
                     "minus_ours_median": float(np.median(c - ours)), "gain_median": float(np.median(h - c))}
        for key in ("wall", "cpu"):
            res[name][f"ratio_{key}"] = res[name][key]["median"] / float(np.median(rec[PLANNERS[0]][key][skip:]))
    res["hold"] = stat(hold)
    res["steps_timed"], res["budget"] = len(h), budget.get("text", "")
    return res


def markdown(command: str, task_id: str, r: dict, load: float) -> str:
    n = r["steps_timed"]
    lines = [f"`{command}` (load {load:.1f}, {n} decisions timed; {r['budget']})", "",
             "| planner | wall ms median (p95) | CPU ms median (p95) | wall x ours | CPU x ours | "
             "objective median (p95) | J - J_ours median | J_hold - J median | lower than ours | "
             "lower than pi* held |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name in PLANNERS:
        v = r[name]
        lines.append(f"| {name} | {v['wall']['median']:.2f} ({v['wall']['p95']:.2f}) | "
                     f"{v['cpu']['median']:.2f} ({v['cpu']['p95']:.2f}) | {v['ratio_wall']:.2f} | "
                     f"{v['ratio_cpu']:.2f} | {v['cost']['median']:.4g} ({v['cost']['p95']:.4g}) | "
                     f"{v['minus_ours_median']:.2e} | {v['gain_median']:.2e} | {v['below_ours']}/{n} | "
                     f"{v['below_hold']}/{n} |" + (f" ({v['nonfinite']} non-finite)" if v["nonfinite"] else ""))
    lines.append(f"| pi* held H steps | | | | | {r['hold']['median']:.4g} ({r['hold']['p95']:.4g}) | | | | |")
    lines += ["", "`pytorch-mppi`: the library as published (its control cost lambda u' Sigma^-1 eps on each "
              "sample); `-matched`: the same with that term off, so it minimises exactly our objective; "
              "`-np`: that rolling mu_NN's numpy forward instead of its torch module."]
    return "\n".join(lines) + "\n"
