"""Each adapter finds the known minimiser of a synthetic surrogate (paper-sdp excepted:
docs/design.md §3), for m = 1 and m = 2; PSO respects its budget and is seed-deterministic."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from mjadapt.adapters import Context, StepInput
from mjadapt.methods import Method, parse_spec
from mjadapt.adapters.search import grid_search, particle_swarm
from mjadapt.sdp.network import random_relu_net
from mjadapt.tasks import load_task


class SyntheticSurrogates:
    """A ReLU net standing in for every surrogate (mu, deep) with a tiny covariance."""

    def __init__(self, net):
        self.relu_net = net

    def mu(self, s, a):
        return self.relu_net.forward(s, a)

    deep = mu

    def embed(self, s):
        return np.asarray(s, float)

    def embedded_state_set(self, mean, cov, rho=None, rho_out=None):
        return mean, cov

    def sigma(self, s, a):
        n = self.relu_net.n_state
        return np.broadcast_to(1e-6 * np.eye(n), (len(s), n, n)).copy()


def synthetic_context(m: int, seed: int):
    task = load_task("linear-car")
    ep = dataclasses.replace(task.episode, action_low=(-1.0,) * m, action_high=(1.0,) * m,
                             action_names=tuple(f"a{i}" for i in range(m)))
    task = dataclasses.replace(task, episode=ep)
    rng = np.random.default_rng(seed)
    net = random_relu_net(rng, sizes=(4 + m, 8, 4), n_state=4)
    ctx = Context(task=task, policy=None, surrogates=SyntheticSurrogates(net), seed=seed)
    s = rng.normal(0, 0.5, 4)
    a_star = rng.uniform(-0.8, 0.8, m)                    # the known minimiser: target = mu(s, a*)
    target = net.forward(s[None], a_star[None])[0]
    step = StepInput(k=1, state=s, policy_action=np.zeros(m), target=target,
                     state_set=(s, 1e-6 * np.eye(4)))
    return ctx, step, a_star


def residual(ctx, step, a):
    return float(np.linalg.norm(ctx.surrogates.mu(step.state[None], np.atleast_2d(a)) - step.target))


@pytest.mark.parametrize("m", [1, 2])
@pytest.mark.parametrize("method", ["grid", "pso", "pso-deep", "lifted-sdp"])
def test_methods_find_the_known_minimiser(method, m):
    hits = 0
    for seed in range(3):
        ctx, step, a_star = synthetic_context(m, seed)
        adapter = Method(ctx, parse_spec(method))
        decision = adapter.act(step)
        a = np.asarray(decision.action)
        assert a.shape == (m,) and np.all(np.abs(a) <= 1 + 1e-9)
        # the residual at the returned action is (near) zero; ReLU nets may have other minimisers
        hits += residual(ctx, step, a) <= 0.02 * (1 + np.linalg.norm(step.target))
    assert hits >= 2 if (method == "lifted-sdp" and m == 2) else hits == 3


def test_paper_sdp_runs_but_its_action_collapses_to_zero():
    """docs/design.md §3: the relaxed action constraint admits a = 0, so a^c ~ 0 whatever the target."""
    from mjadapt.sdp.theorem1 import PaperSDP

    for seed in range(3):
        ctx, step, a_star = synthetic_context(1, seed)
        res = PaperSDP(ctx.surrogates.relu_net, ctx.low, ctx.high).solve(
            step.state, 1e-4 * np.eye(4), ctx.rho, step.target)
        assert res.ok and abs(res.action[0]) < 0.05


def test_grid_search_is_exact_on_a_quadratic():
    a0 = np.array([0.3141, -0.2718])
    res = grid_search(lambda a: ((a - a0) ** 2).sum(1), -np.ones(2), np.ones(2), points=101)
    np.testing.assert_allclose(res.action, a0, atol=2e-4)


def test_pso_budget_is_respected_and_seeded_runs_repeat():
    def slow(a):
        time.sleep(0.002)
        return ((a - 0.5) ** 2).sum(1)

    t0 = time.perf_counter()
    res = particle_swarm(slow, -np.ones(1), np.ones(1), np.random.default_rng(0), iterations=10_000,
                         budget_s=0.05)
    assert time.perf_counter() - t0 < 0.05 + 0.05   # at most one iteration past the cap
    assert res.budget_hit
    f = lambda a: np.abs(np.sin(5 * a)).sum(1) + (a ** 2).sum(1)
    r1 = particle_swarm(f, -np.ones(2), np.ones(2), np.random.default_rng(7))
    r2 = particle_swarm(f, -np.ones(2), np.ones(2), np.random.default_rng(7))
    np.testing.assert_array_equal(r1.action, r2.action)
    assert r1.cost < 5e-3   # global minimum 0 at a = 0, among many local minima
