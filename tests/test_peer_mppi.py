"""The planner peer of issue #35: pytorch-mppi's MPPI set up as mjadapt's ``mppi@10`` minimises
the same objective through the same surrogate in the same box, and both planners improve on
pi* held (the car's shipped pi* and deploy mu_NN, a tiny [8]-unit ReLU net)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

pytest.importorskip("pytorch_mppi")

from mjadapt import policy as policy_mod  # noqa: E402
from mjadapt import surrogates as sur_mod  # noqa: E402
from mjadapt.adapters import Context, StepInput  # noqa: E402
from mjadapt.adapters.base import step_box  # noqa: E402
from mjadapt.methods import Method, parse_spec  # noqa: E402
from mjadapt.profile_peer import PLANNERS, PeerMppi, make_peers, plan_all  # noqa: E402
from mjadapt.tasks import load_task  # noqa: E402

H = 10


@pytest.fixture(scope="module")
def car():
    task = load_task("car")
    pi = policy_mod.load_or_train(task, progress=False)
    sur = sur_mod.load_or_train(task, "deploy", pi, progress=False)
    return Context(task=task, policy=pi, surrogates=sur, seed=0)


def _step(ctx, k: int, offset: float) -> StepInput:
    """A state of tau_opt moved ``offset`` m sideways, so pi* held is not already the optimum."""
    tau = np.asarray(ctx.policy.tau_opt, float)
    s = tau[k].copy()
    s[1] += offset
    step = StepInput(k=k, state=s, policy_action=np.asarray(ctx.policy(s), float), target=tau[k + 1],
                     state_set=None, future=tau[k + 1: k + 1 + H])
    return dataclasses.replace(step, box=step_box(ctx, step))


def test_the_peer_minimises_our_objective_through_our_surrogate(car):
    """What pytorch-mppi scores (its rollout of mu_NN's torch module, our sequence cost wrapped
    as its terminal cost) equals Objective.sequence through mu_NN's numpy forward."""
    step = _step(car, 40, 0.2)
    method = Method(car, parse_spec(f"mppi@{H}"))
    objective = method.objective(step)
    peer = PeerMppi(car, H)
    ctrl = peer._controller(step.box)
    peer.objective = objective
    rng = np.random.default_rng(0)
    plans = step.box.clip_plans(rng.uniform(step.box.plan_low, step.box.plan_high, (8, H, 1)))
    with torch.no_grad():
        states = np.stack([ctrl.get_rollouts(torch.as_tensor(step.state), U=torch.from_numpy(p))[0].numpy()
                           for p in plans])
    peer_cost = peer._sequence_cost(torch.from_numpy(states)[None], torch.from_numpy(plans)[None]).numpy()
    ours = objective.sequence(car.surrogates.mu, plans)
    np.testing.assert_allclose(peer_cost, ours, rtol=1e-9)
    assert np.ptp(ours) > 1e-6          # the plans differ in cost: the check has teeth


def _reachable(ctx, k: int, shift: float) -> StepInput:
    """tau_opt(k) with targets mu_NN reaches from it under a* = pi*(s) + shift held H steps:
    the objective's known minimiser is a* held (cost 0), inside the +-0.1 rad box around pi*."""
    s = np.asarray(ctx.policy.tau_opt, float)[k]
    pa = np.asarray(ctx.policy(s), float)
    x, future = s[None], []
    for _ in range(H):
        x = ctx.surrogates.mu(x, (pa + shift)[None])
        future.append(x[0])
    step = StepInput(k=k, state=s, policy_action=pa, target=future[0], state_set=None, future=np.array(future))
    return dataclasses.replace(step, box=step_box(ctx, step))


def test_both_planners_beat_pi_star_held_on_the_same_states_and_box(car):
    """On a known minimiser both cut the objective well below pi* held's, from the same warm
    start, in the same box, with the same noise and budget. Without the action-rate term: on
    the car over 0.1 s the tracking term is ~1e-6 and the rate term of white-noise samples
    ~1e-4, so with it no sampler can beat a held action (what the profile reports)."""
    task = car.task
    ctx = dataclasses.replace(car, task=dataclasses.replace(
        task, adapter=dataclasses.replace(task.adapter, action_rate_weight=0.0)))
    for k, shift in ((20, 0.05), (100, -0.08), (250, 0.08)):
        step = _reachable(ctx, k, shift)
        method = Method(ctx, parse_spec(f"mppi@{H}"))
        ours, peers = method.optimiser, make_peers(ctx, H)
        ours.reset()
        objective = method.objective(step)
        for peer in peers.values():     # the same warm start: pi*(s_t) held
            np.testing.assert_array_equal(peer.nominal(step), ours.nominal(step))
        r = plan_all(ours, peers, step, objective, k)
        box, spec = step.box, ctx.task.adapter
        width = box.plan_high - box.plan_low
        for name, peer in peers.items():
            ctrl = peer.ctrl            # the same box, noise and budget as ours
            np.testing.assert_array_equal(ctrl.u_min.numpy(), box.plan_low)
            np.testing.assert_array_equal(ctrl.u_max.numpy(), box.plan_high)
            np.testing.assert_allclose(torch.diag(ctrl.noise_sigma).numpy(), (spec.mppi_noise_std * width) ** 2)
            assert ctrl.K == spec.mppi_samples and ctrl.T == H and peer.iterations == spec.mppi_iterations
        for name in PLANNERS:
            plan = r[name]["plan"]
            assert plan.shape == (H, 1)
            assert np.all(plan >= box.plan_low - 1e-12) and np.all(plan <= box.plan_high + 1e-12)
        # on our exact objective both planners improve on pi* held (the published peer's control
        # cost pulls its plan towards u = 0, so it need not: reported, not asserted)
        for name in (PLANNERS[0], "pytorch-mppi-matched", "pytorch-mppi-matched-np"):
            assert r[name]["cost"] < 0.8 * r["hold"], (name, k, r[name]["cost"], r["hold"])
        # the same seeded noise through mu_NN's torch module or its numpy forward: the same plan
        np.testing.assert_allclose(r["pytorch-mppi-matched-np"]["plan"], r["pytorch-mppi-matched"]["plan"],
                                   atol=1e-9)
        # the peer is seeded per step: the same step gives the same plan
        again = PeerMppi(ctx, H, control_cost=False).propose(step, objective, box)
        np.testing.assert_array_equal(again, r["pytorch-mppi-matched"]["plan"])
