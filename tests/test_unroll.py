"""mu_NN unrolled over H steps: exact as a ReLU net, and the programs on it stay sound."""

from __future__ import annotations

import numpy as np
import pytest

from mjadapt.sdp.certificate import ReachCertifier, coverage
from mjadapt.sdp.lifted import LiftedSDP
from mjadapt.sdp.network import ReluNet, random_relu_net
from mjadapt.sdp.unroll import affine_embedding, iterate, recentre, unroll


@pytest.mark.parametrize("form", ["hold", "sequence"])
@pytest.mark.parametrize("outputs", ["terminal", "all"])
def test_unrolled_net_equals_h_applications(form, outputs):
    rng = np.random.default_rng(1)
    net = random_relu_net(rng, (6, 8, 7, 4), n_state=4)   # m = 2, two hidden layers
    H, B = 4, 50
    s = rng.normal(size=(B, 4))
    acts = rng.uniform(-1, 1, size=(B, H, 2))
    if form == "hold":
        acts[:] = acts[:, :1]
    u = unroll(net, H, form, outputs, action_low=[-1, -1])
    ref = iterate(net, s, acts)
    out = u.forward(s, acts[:, 0] if form == "hold" else acts.reshape(B, -1))
    expect = ref[:, -1] if outputs == "terminal" else ref.reshape(B, -1)
    np.testing.assert_allclose(out, expect, atol=1e-9)
    # the pass-through units are exact outside the offsets' ranges as well
    out2 = u.forward(s, 5 * (acts[:, 0] if form == "hold" else acts.reshape(B, -1)))
    ref2 = iterate(net, s, 5 * acts)
    np.testing.assert_allclose(out2, ref2[:, -1] if outputs == "terminal" else ref2.reshape(B, -1),
                               atol=1e-8)


def test_unroll_through_an_affine_embedding_and_recentre():
    rng = np.random.default_rng(2)
    n, ne = 3, 4   # the net reads a 4-dim embedding of a 3-dim state
    ws = (rng.normal(size=(8, ne + 1)), rng.normal(size=(n, 8)))
    net = ReluNet(ws, (rng.normal(size=8), rng.normal(size=n)), n_state=ne, n_action=1)
    A, b = rng.normal(size=(ne, n)), rng.normal(size=ne)
    s = rng.normal(size=(20, ne))
    a = rng.uniform(-1, 1, size=(20, 3, 1))
    a[:] = a[:, :1]
    u = unroll(net, 3, "hold", embed=(A, b), action_low=[-1])
    np.testing.assert_allclose(u.forward(s, a[:, 0]), iterate(net, s, a, (A, b))[:, -1], atol=1e-9)
    c, d = np.array([0.2]), np.array([0.3])
    r = recentre(u, 1, d)
    at = rng.uniform(-1, 1, size=(20, 1))
    np.testing.assert_allclose(r.forward(np.hstack([s, np.repeat(c[None], 20, 0)]), at),
                               u.forward(s, c + d * at), atol=1e-12)
    with pytest.raises(ValueError, match="embed"):
        unroll(net, 2)
    fitted = affine_embedding(lambda x: x @ A.T + b, rng.normal(size=(30, n)))
    np.testing.assert_allclose(fitted[0], A, atol=1e-9)


def test_h_step_certificate_covers_samples_through_the_unrolled_net():
    rng = np.random.default_rng(3)
    net = random_relu_net(rng, (5, 8, 4), n_state=4, scale=0.7)
    u = unroll(net, 3, "hold", action_low=[-1])
    mean, cov, rho = rng.normal(size=4), 0.01 * np.eye(4), 4.0
    action, target = np.array([0.3]), rng.normal(size=4)
    res = ReachCertifier(u).certify(mean, cov, rho, action, target)
    assert res.ok, res.reason
    assert coverage(u, mean, cov, rho, action, target, res.omega, 3000, rng, centre=res.centre) == 1.0


def test_lifted_sdp_on_the_unrolled_net_brackets_and_matches_the_grid():
    """Lower bound <= grid minimum <= objective at the extracted action; and the action is close
    on a box of the adapter's size (over the whole box the relaxation is looser)."""
    rng = np.random.default_rng(4)
    net = random_relu_net(rng, (5, 8, 4), n_state=4, scale=0.6)
    H = 3
    u = unroll(net, H, "hold", action_low=[-1])
    s = rng.normal(size=4)
    target = u.forward(s[None], np.array([[0.35]]))[0] + 0.01 * rng.normal(size=4)
    lo, hi = 0.1, 0.6
    res = LiftedSDP(u, [lo], [hi], state_mode="observed").solve(s, None, 1.0, target)
    assert res.ok, res.reason
    grid = np.linspace(lo, hi, 4001)[:, None]
    f = ((u.forward(np.repeat(s[None], len(grid), 0), grid) - target) ** 2).sum(1)
    a_grid, f_min = grid[np.argmin(f), 0], f.min()
    f_sdp = float(((u.forward(s[None], res.action[None])[0] - target) ** 2).sum())
    assert res.extra["relaxed_objective"] <= f_min + 1e-6
    assert f_min <= f_sdp + 1e-8   # up to the grid resolution
    assert abs(res.action[0] - a_grid) < 0.02


def test_union_pattern_reuse_is_sound_and_compiles_less():
    """A covering program (max_union) gives a valid (lower or equal) bound with fewer compilations."""
    rng = np.random.default_rng(5)
    net = random_relu_net(rng, (5, 8, 4), n_state=4, scale=0.6)
    u = unroll(net, 2, "hold", action_low=[-1])
    exact = LiftedSDP(u, [-0.3], [0.3], state_mode="observed")
    union = LiftedSDP(u, [-0.3], [0.3], state_mode="observed", max_union=40)
    s0, target = rng.normal(size=4), rng.normal(size=4)
    for k in range(6):
        s = s0 + 0.3 * k * np.ones(4)
        e, v = exact.solve(s, None, 1.0, target), union.solve(s, None, 1.0, target)
        assert e.ok and v.ok
        assert v.extra["relaxed_objective"] <= e.extra["relaxed_objective"] + 1e-6
        f = float(((u.forward(s[None], v.action[None])[0] - target) ** 2).sum())
        assert v.extra["relaxed_objective"] <= f + 1e-6
    assert len(union.programs) <= len(exact.programs)


@pytest.mark.parametrize("m", [1, 2])
@pytest.mark.slow
def test_direct_lifted_program_equals_the_cvxpy_program(m):
    """The program assembled straight into Clarabel has the cvxpy program's optimum and action
    (same bounds, pattern and objective incl. an action form), on an unrolled net and a box."""
    rng = np.random.default_rng(6)
    net = random_relu_net(rng, (4 + m, 8, 4), n_state=4, scale=0.6)
    u = unroll(net, 3, "hold", action_low=-np.ones(m))
    low, high = -0.4 * np.ones(m), 0.5 * np.ones(m)
    ref = LiftedSDP(u, low, high, state_mode="observed")
    fast = LiftedSDP(u, low, high, state_mode="observed", direct=True, symbolic=False)
    Q = 0.3 * np.eye(m) + 0.1
    n_unstable = []
    for k in range(4):
        s = rng.normal(size=4)
        target = u.forward(s[None], rng.uniform(low, high)[None])[0] + 0.05 * rng.normal(size=4)
        q = 0.2 * rng.normal(size=m)
        a, b = ref.solve(s, None, 1.0, target, action_form=(Q, q)), fast.solve(s, None, 1.0, target, action_form=(Q, q))
        assert a.ok and b.ok, (a.reason, b.reason)
        n_unstable.append(fast.last.lift.H)
        np.testing.assert_allclose(b.extra["relaxed_objective"], a.extra["relaxed_objective"], rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(b.action, a.action, atol=1e-4)
        f = float(((u.forward(s[None], b.action[None])[0] - target) ** 2).sum() + b.action @ Q @ b.action - 2 * q @ b.action)
        assert b.extra["relaxed_objective"] <= f + 1e-6   # still a lower bound
    assert max(n_unstable) > 0   # the ReLU families were exercised
    with pytest.raises(ValueError, match="observed"):
        LiftedSDP(u, low, high, state_mode="set", direct=True)


def test_pieces_of_the_box_give_a_valid_tighter_bound():
    """min over the pieces' relaxations lies between the whole box's relaxation and the true
    minimum (grid), and the chosen action's objective is the reported one."""
    from mjadapt.sdp.lifted import box_pieces, solve_pieces
    rng = np.random.default_rng(7)
    net = random_relu_net(rng, (6, 10, 4), n_state=4, scale=0.7)
    u = unroll(net, 3, "hold", action_low=[-1, -1])
    prog = LiftedSDP(u, [-1.0, -1.0], [1.0, 1.0], state_mode="observed", direct=True)
    Q, q = 0.05 * np.eye(2), np.array([0.01, -0.02])
    g = np.linspace(-1, 1, 161)
    grid = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    for k in range(3):
        s = rng.normal(size=4)
        target = u.forward(s[None], rng.uniform(-1, 1, size=(1, 2)))[0] + 0.1 * rng.normal(size=4)
        parts = box_pieces(u, s, prog.low, prog.high, 2, 8)
        assert 1 < len(parts) <= 8
        np.testing.assert_allclose(sum(np.prod(hi - lo) for lo, hi, _, _ in parts), 4.0)   # a partition
        assert max(n for _, _, n, _ in parts) <= 2 or len(parts) == 8
        whole = prog.solve(s, None, 1.0, target, action_form=(Q, q))
        split = solve_pieces(prog, s, target, (Q, q), max_unstable=2, max_pieces=8)
        assert whole.ok and split.ok and split.extra["pieces"] == len(parts)
        f = ((u.forward(np.repeat(s[None], len(grid), 0), grid) - target) ** 2).sum(1) \
            + np.einsum("bi,ij,bj->b", grid, Q, grid) - 2 * grid @ q
        a = split.action
        f_a = float(((u.forward(s[None], a[None])[0] - target) ** 2).sum() + a @ Q @ a - 2 * q @ a)
        assert whole.extra["relaxed_objective"] <= split.extra["relaxed_objective"] + 1e-6
        assert split.extra["relaxed_objective"] <= f.min() + 1e-6
        np.testing.assert_allclose(split.extra["objective_at_action"], f_a, rtol=1e-9)


@pytest.mark.slow
def test_direct_program_on_real_car_states_matches_cvxpy():
    """The car's 10-step hold program (shipped surrogate, held-out car states, the adapter's box):
    the direct Clarabel program has the cvxpy construction's optimum; the pieces' bound is
    valid and at least as tight."""
    from mjadapt import policy, surrogates
    from mjadapt.adapters.lifted_sdp import MAX_PIECES, SPLIT_UNSTABLE
    from mjadapt.sdp.lifted import box_pieces, solve_pieces
    from mjadapt.sdp.unroll import HorizonNets
    from mjadapt.tasks import load_task

    task = load_task("car")
    pi = policy.load_or_train(task, progress=False)
    sur = surrogates.load_or_train(task, "deploy", pi, progress=False)
    low, high = np.asarray(task.episode.action_low, float), np.asarray(task.episode.action_high, float)
    half = np.minimum(0.1 * (high - low), (high - low) / 2)   # a box of pi* +- 10 % of the range
    nets = HorizonNets(sur, low, high)
    net = nets.box_net(10, "hold", "terminal", half)
    box = (-np.ones(net.n_action), np.ones(net.n_action))
    ref = LiftedSDP(net, *box, state_mode="observed")
    fast = LiftedSDP(net, *box, state_mode="observed", direct=True, symbolic=False)   # same bounds
    tight = LiftedSDP(net, *box, state_mode="observed", direct=True)
    states = sur.heldout["states"]
    rng = np.random.default_rng(0)
    Q, q = 0.01 * np.eye(net.n_action), 0.003 * np.ones(net.n_action)
    unstable = []
    for i in rng.choice(len(states), 3, replace=False):
        s = states[i]
        c = nets.centre(np.asarray(pi(s), float).reshape(-1), half)
        state = np.concatenate([sur.embed(s[None])[0], c])
        target = net.forward(state[None], rng.uniform(-1, 1, (1, net.n_action)))[0] + 0.05
        a, b = ref.solve(state, None, 1.0, target, action_form=(Q, q)), fast.solve(state, None, 1.0, target, action_form=(Q, q))
        assert a.ok and b.ok, (a.reason, b.reason)
        unstable.append(fast.last.lift.H)
        np.testing.assert_allclose(b.extra["relaxed_objective"], a.extra["relaxed_objective"], rtol=1e-4)
        np.testing.assert_allclose(b.action, a.action, atol=2e-3)
        split = solve_pieces(tight, state, target, (Q, q), SPLIT_UNSTABLE, MAX_PIECES)
        assert b.extra["relaxed_objective"] <= split.extra["relaxed_objective"] + 1e-6
        assert split.extra["relaxed_objective"] <= split.extra["objective_at_action"] + 1e-6
    n = box_pieces(tight.net, state, tight.low, tight.high, 0, 1)[0][2]
    refused = solve_pieces(tight, state, target, (Q, q), SPLIT_UNSTABLE, 1, refuse_above=n - 1)
    assert not refused.ok and refused.status == "too_large"
    assert max(unstable) >= 5, unstable   # real ReLU constraints in play


def test_symbolic_bounds_are_sound_and_tighter_than_intervals():
    from mjadapt.sdp.bounds import interval_bounds, symbolic_bounds
    rng = np.random.default_rng(8)
    net = random_relu_net(rng, (6, 10, 10, 4), n_state=4, scale=0.8)
    u = unroll(net, 6, "hold", action_low=[-1, -1])
    s = rng.normal(size=4)
    lo, hi = np.r_[s, -0.5, -0.5], np.r_[s, 0.5, 0.5]
    ib, sb = interval_bounds(u, lo, hi), symbolic_bounds(u, lo, hi)
    pre = u.preactivations(np.repeat(s[None], 20000, 0), rng.uniform(-0.5, 0.5, size=(20000, 2)))
    for (l1, h1), (l2, h2), p in zip(ib, sb, pre):
        assert np.all(p >= l2 - 1e-9) and np.all(p <= h2 + 1e-9)       # sound
        assert np.all(l2 >= l1 - 1e-9) and np.all(h2 <= h1 + 1e-9)     # never looser
    unstable = lambda b: sum(int(((l < 0) & (h > 0)).sum()) for l, h in b)
    assert unstable(sb) < unstable(ib)
