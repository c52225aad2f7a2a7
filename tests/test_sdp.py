"""Convex programs of mjadapt.sdp on small random ReLU nets (fast: a few seconds)."""
import numpy as np
import pytest

from mjadapt.sdp import (LiftedSDP, PaperSDP, ReachCertifier, chi2_radius, convex_concave_iterations,
                         coverage, preactivation_bounds, random_relu_net, sample_ellipsoid)
from mjadapt.sdp.bounds import ellipsoid_bounds
from mjadapt.sdp.scaling import scaling_table

RHO = chi2_radius(0.95, 4)


def _case(seed, hidden=(8,), m=1, sigma=0.05, noise=0.05):
    """Random net, state ellipsoid, action and a reachable-ish target."""
    rng = np.random.default_rng(seed)
    net = random_relu_net(rng, [4 + m, *hidden, 4], n_state=4)
    mean = rng.normal(size=4)
    A = rng.normal(size=(4, 4))
    cov = sigma ** 2 * (A @ A.T / 4 + 0.2 * np.eye(4))
    action = rng.uniform(-1, 1, size=m)
    target = net.forward(mean[None], action[None])[0] + noise * rng.normal(size=4)
    return rng, net, mean, cov, action, target


def _grid_argmin(net, state, target, m, k=401):
    g = np.linspace(-1, 1, k)
    grid = np.stack(np.meshgrid(*([g] * m), indexing="ij"), -1).reshape(-1, m)
    res = np.linalg.norm(target - net.forward(np.repeat(state[None], len(grid), 0), grid), axis=1)
    return grid[res.argmin()], res.min()


def test_chi2_radius():
    assert chi2_radius(0.95, 4) == pytest.approx(9.4877, abs=1e-3)


@pytest.mark.parametrize("hidden", [(8,), (6, 6), (5, 5, 5)])
def test_interval_bounds_contain_sampled_preactivations(hidden):
    rng, net, mean, cov, _, _ = _case(3, hidden, sigma=0.3)
    lo_a, hi_a = np.array([-1.0]), np.array([0.5])
    bounds = preactivation_bounds(net, mean, cov, RHO, lo_a, hi_a)
    s = sample_ellipsoid(mean, cov, RHO, 5000, rng)
    a = rng.uniform(lo_a, hi_a, size=(5000, 1))
    for (lo, hi), y in zip(bounds, net.preactivations(s, a)):
        assert np.all(y >= lo - 1e-9) and np.all(y <= hi + 1e-9)


@pytest.mark.parametrize("hidden", [(6, 6), (5, 5, 5)])
def test_lp_bounds_contain_sampled_preactivations_and_tighten(hidden):
    """The LP relaxation's bounds hold every sampled pre-activation, are never looser than
    the interval/symbolic ones they start from, and are tighter somewhere."""
    from mjadapt.sdp.ellipsoids import sample_surface
    from mjadapt.sdp.relaxation import lp_bounds

    rng, net, mean, cov, action, _ = _case(3, hidden, sigma=0.3)
    start = ellipsoid_bounds(net, mean, cov, RHO, action)
    tight = lp_bounds(net, start, mean, cov, RHO, action)
    s = np.vstack([sample_ellipsoid(mean, cov, RHO, 5000, rng), sample_surface(mean, cov, RHO, 5000, rng)])
    gain = 0.0
    for (l0, u0), (lo, hi), y in zip(start, tight, net.preactivations(s, np.broadcast_to(action, (len(s), 1)))):
        assert np.all(y >= lo - 1e-9) and np.all(y <= hi + 1e-9)
        assert np.all(lo >= l0) and np.all(hi <= u0)
        gain += float(np.sum((u0 - l0) - (hi - lo)))
    assert gain > 1e-3


def test_lp_dual_bound_is_valid_from_any_dual_point():
    """The bound is weak duality with the residual paid for, so even a perturbed dual point
    (an unconverged solve) gives a valid lower bound on the true values. The perturbation
    along −b raises −bᵀz past the true minimum: without the residual term it would fail."""
    from mjadapt.sdp.quadratic import stability
    from mjadapt.sdp.relaxation import _dual_bound, _relaxation, _solver

    rng, net, mean, cov, action, _ = _case(4, (6, 6), sigma=0.3)
    bounds = ellipsoid_bounds(net, mean, cov, RHO, action)
    lo = np.concatenate([b[0] for b in bounds])
    hi = np.concatenate([b[1] for b in bounds])
    rel = _relaxation(net, stability(bounds), lo, hi, mean, cov, RHO, action)
    s = sample_ellipsoid(mean, cov, RHO, 5000, rng)
    ys = net.preactivations(s, np.broadcast_to(action, (len(s), 1)))
    v = np.hstack([s] + [np.maximum(y, 0.0) for y in ys])   # the true [s; x_1; x_2]
    for _ in range(10):
        q = rng.normal(size=v.shape[1])
        z_opt = np.array(_solver(rel, q).solve().z)
        gaps = [_dual_bound(rel, q, z_opt - t * rel.b / np.linalg.norm(rel.b)) - (v @ q).min()
                for t in (0.0, 0.01, 0.1)]
        assert max(gaps) <= 1e-9
        assert gaps[0] > -1.0   # not vacuous: the converged point's bound is close


@pytest.mark.parametrize("hidden", [(8,), (6, 6), (5, 5, 5)])
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.slow
def test_certificate_contains_sampled_residuals(hidden, seed):
    rng, net, mean, cov, action, target = _case(seed, hidden, sigma=[0.2, 0.05, 0.01][seed])
    cert = ReachCertifier(net)
    res = cert.certify(mean, cov, RHO, action, target)
    assert res.ok, res.reason
    assert coverage(net, mean, cov, RHO, action, target, res.omega, 3000, rng, centre=res.centre) == 1.0
    # not vacuous: some sampled residual uses a fair part of the certified set
    s = sample_ellipsoid(mean, cov, RHO, 3000, rng)
    r = target - net.forward(s, np.broadcast_to(action, (3000, 1))) - res.centre
    assert np.einsum("bi,ij,bj->b", r, res.omega, r).max() > 0.05
    assert res.solve_ms >= res.solver_ms > 0


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.slow
def test_branching_on_neuron_phases_is_sound_and_never_looser(seed, monkeypatch):
    """A state set wide enough that neurons straddle 0: the certificate that splits the
    set by their phases still holds every sampled residual, and is no larger than the
    single relaxed program's (branch=0), usually much smaller. (The retries of a loose
    certificate are off: they would compare other programs.)"""
    from mjadapt.sdp import certificate as C
    from mjadapt.sdp.ellipsoids import min_volume_ellipsoid, sample_surface

    monkeypatch.setattr(C, "RETRY_LOOSER", np.inf)
    rng, net, mean, cov, action, target = _case(seed, (6, 6), sigma=0.3)
    whole = ReachCertifier(net, branch=0).certify(mean, cov, RHO, action, target)
    split = ReachCertifier(net, branch=10).certify(mean, cov, RHO, action, target)
    assert whole.ok and split.ok, (whole.reason, split.reason)
    assert split.pieces > 1                                  # it did branch
    assert coverage(net, mean, cov, RHO, action, target, split.omega, 4000, rng, centre=split.centre) == 1.0
    surface = sample_surface(mean, cov, RHO, 4000, rng)
    r = target - net.forward(surface, np.broadcast_to(action, (4000, 1)))
    assert np.all(np.einsum("bi,ij,bj->b", r - split.centre, split.omega, r - split.centre) <= 1 + 1e-6)
    assert np.linalg.slogdet(split.omega)[1] >= np.linalg.slogdet(whole.omega)[1] - 1e-9
    assert min_volume_ellipsoid(r) is not None


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.slow
def test_loose_certificate_retried_with_interval_bounds_is_sound_and_never_looser(seed, monkeypatch):
    """Where the LP-bound certificate is loose against the sampled image, the certifier
    also solves with the interval/symbolic bounds and keeps the smaller: the result still
    holds every sampled residual and is never larger than the LP-bound one alone."""
    from mjadapt.sdp import certificate as C

    rng, net, mean, cov, action, target = _case(seed, (6, 6), sigma=0.3)
    monkeypatch.setattr(C, "RETRY_LOOSER", np.inf)
    alone = ReachCertifier(net).certify(mean, cov, RHO, action, target)
    monkeypatch.setattr(C, "RETRY_LOOSER", 1.0)          # every certificate counts as loose
    calls = []
    attempt = C.ReachCertifier._attempt_bounds
    monkeypatch.setattr(C.ReachCertifier, "_attempt_bounds", lambda self, *a: calls.append(1) or attempt(self, *a))
    both = ReachCertifier(net).certify(mean, cov, RHO, action, target)
    assert alone.ok and both.ok, (alone.reason, both.reason)
    assert len(calls) == 2                                 # the LP bounds' program, then the other
    assert coverage(net, mean, cov, RHO, action, target, both.omega, 4000, rng, centre=both.centre) == 1.0
    assert np.linalg.slogdet(both.omega)[1] >= np.linalg.slogdet(alone.omega)[1] - 1e-9


@pytest.mark.parametrize("seed", [0, 1])
def test_linear_pieces_certificate_is_sound_and_tighter_than_the_relaxed_one(seed, monkeypatch):
    """Every unstable neuron branched, each piece affine: the one ellipsoid over all pieces
    holds every sampled residual (interior and surface) and is no larger than the relaxed
    program's certificate, within a few times the residuals' minimum-volume ellipsoid."""
    from mjadapt.sdp import pieces
    from mjadapt.sdp.ellipsoids import sample_surface, volume_ratio
    from mjadapt.sdp.quadratic import UNSTABLE, stability
    from mjadapt.sdp.relaxation import lp_bounds

    rng, net, mean, cov, action, target = _case(seed, (6, 6), sigma=0.3)
    bounds = lp_bounds(net, ellipsoid_bounds(net, mean, cov, RHO, action), mean, cov, RHO, action)
    assert np.any(stability(bounds) == UNSTABLE)          # a case with pieces to enumerate
    omega, centre, eta, n_pieces, _ = pieces.certify_pieces(net, bounds, mean, cov, RHO, action, target)
    assert n_pieces > 1 and 0.0 <= eta <= 1.0
    assert coverage(net, mean, cov, RHO, action, target, omega, 4000, rng, centre=centre) == 1.0
    from mjadapt.sdp import certificate as C

    monkeypatch.setattr(C, "RETRY_LOOSER", np.inf)         # the relaxed program alone
    relaxed = ReachCertifier(net, branch=0).certify(mean, cov, RHO, action, target)
    assert np.linalg.slogdet(omega)[1] >= np.linalg.slogdet(relaxed.omega)[1] - 1e-6
    s = sample_surface(mean, cov, RHO, 4000, rng)
    assert volume_ratio(omega, target - net.forward(s, np.broadcast_to(action, (len(s), 1)))) < 3.0


@pytest.mark.parametrize("seed", range(4))
def test_a_pieces_own_ellipsoid_holds_the_piece_and_shrinks_slivers(seed):
    """The deep-cut ellipsoid that a piece is written in must hold every point of the ball
    on the piece's side of its halfspaces (else the certificate would miss that part), and
    be much smaller than the ball for a sliver."""
    from mjadapt.sdp.pieces import _piece_frame

    rng = np.random.default_rng(seed)
    n = 5
    H = rng.normal(size=(3, n))
    H /= np.linalg.norm(H, axis=1, keepdims=True)
    e = np.array([-0.6, 0.3, 0.9])                  # one deep cut (a sliver), two shallow ones
    c, R = _piece_frame(H, e)
    u = rng.normal(size=(400_000, n))
    u *= (rng.uniform(size=(len(u), 1)) ** (1 / n)) / np.linalg.norm(u, axis=1, keepdims=True)
    inside = u[np.all(u @ H.T + e >= 0, axis=1)]
    assert len(inside) > 100
    z = np.linalg.solve(R, (inside - c).T).T
    assert np.linalg.norm(z, axis=1).max() <= 1.0
    assert abs(np.linalg.det(R)) < 0.2                 # the sliver's ellipsoid, not the ball


@pytest.mark.slow
def test_a_one_layer_nets_loose_certificate_goes_to_the_pieces(monkeypatch):
    """The LP bounds change nothing for one hidden layer, but a loose certificate there
    must still reach the linear pieces (a stalled branched program left 2.8× on cruise)."""
    from mjadapt.sdp import certificate as C
    from mjadapt.sdp.quadratic import UNSTABLE, stability

    rng, net, mean, cov, action, target = _case(2, (8,), sigma=0.3)
    assert np.any(stability(ellipsoid_bounds(net, mean, cov, RHO, action)) == UNSTABLE)
    before = ReachCertifier(net).certify(mean, cov, RHO, action, target)
    calls = []
    found = C.certify_pieces
    monkeypatch.setattr(C, "certify_pieces", lambda *a: calls.append(1) or found(*a))
    monkeypatch.setattr(C, "RETRY_LOOSER", 1e-9)       # every certificate counts as loose
    after = ReachCertifier(net).certify(mean, cov, RHO, action, target)
    assert calls and before.ok and after.ok
    assert coverage(net, mean, cov, RHO, action, target, after.omega, 4000, rng, centre=after.centre) == 1.0
    assert np.linalg.slogdet(after.omega)[1] >= np.linalg.slogdet(before.omega)[1] - 1e-9


def test_too_many_pieces_leave_the_certificate_to_the_other_programs(monkeypatch):
    from mjadapt.sdp import pieces

    _, net, mean, cov, action, target = _case(0, (6, 6), sigma=0.3)
    monkeypatch.setattr(pieces, "MAX_PIECES", 1)
    bounds = ellipsoid_bounds(net, mean, cov, RHO, action)
    assert pieces.certify_pieces(net, bounds, mean, cov, RHO, action, target) is None


def test_certificate_reuses_compiled_program_and_handles_singular_cov():
    rng, net, mean, cov, action, target = _case(5, sigma=1e-3)
    cert = ReachCertifier(net)
    first = cert.certify(mean, cov, RHO, action, target)
    cert.certify(mean + 1e-6, cov, RHO, action, target)
    built = cert.programs.builds   # the whole set's programs (+ the pieces' and the free centre's)
    again = cert.certify(mean + 2e-6, cov, RHO, action, target)
    assert first.ok and again.ok and 1 <= built <= 5 and cert.programs.builds == built
    singular = np.diag([1e-4, 1e-4, 1e-4, 0.0])  # regularised before inverting
    res = cert.certify(mean, singular, RHO, action, target)
    assert res.ok, res.reason
    assert coverage(net, mean, singular, RHO, action, target, res.omega, 2000, rng,
                    centre=res.centre) == 1.0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_paper_sdp_feasible_and_collapses_to_zero(seed):
    """The documented property (docs/design.md §3): a = 0 is always in the certified action set."""
    _, net, mean, cov, action, target = _case(seed, sigma=0.03, noise=0.0)
    sdp = PaperSDP(net, [-1.0], [1.0], delta=1e-4)
    res = sdp.solve(mean, cov, RHO, target)
    assert res.ok, res.reason
    U, V, tau2 = res.extra["U"], res.extra["V"], res.extra["tau2"]
    zero = np.zeros(1)
    assert -zero @ U @ zero + 2 * zero @ V + tau2 >= 0  # a = 0 satisfies the relaxed action QC
    assert abs(res.action[0]) < 0.05  # collapsed, although the residual minimiser is elsewhere
    assert np.linalg.eigvalsh(res.omega)[0] > 0


def test_convex_concave_iterations_move_slowly():
    _, net, mean, cov, action, target = _case(1, sigma=0.03, noise=0.0)
    its = convex_concave_iterations(net, [-1.0], [1.0], 1e-4, mean, cov, RHO, target, k=2)
    assert all(r.ok for r in its)
    steps = np.abs(np.diff([r.action[0] for r in its]))
    assert np.all(steps < 0.05)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_lifted_sdp_matches_grid_minimiser_m1(seed):
    _, net, mean, _, _, target = _case(seed, noise=0.02)
    sdp = LiftedSDP(net, [-1.0], [1.0], state_mode="observed")
    res = sdp.solve(mean, None, 1.0, target)
    assert res.ok, res.reason
    assert sdp.problem.is_dpp()
    best, _ = _grid_argmin(net, mean, target, 1)
    assert abs(res.action[0] - best[0]) <= 0.1


def test_lifted_sdp_m2():
    """m = 2 works; the relaxation is a lower bound and usually tight (rank one)."""
    close = 0
    for seed in range(4):
        _, net, mean, _, _, target = _case(seed, m=2, noise=0.02)
        res = LiftedSDP(net, [-1.0, -1.0], [1.0, 1.0]).solve(mean, None, 1.0, target)
        assert res.ok, res.reason
        assert np.all(np.abs(res.action) <= 1.0)
        best, best_res = _grid_argmin(net, mean, target, 2, k=201)
        assert res.extra["relaxed_residual2"] <= best_res ** 2 + 1e-6
        close += np.max(np.abs(res.action - best)) <= 0.1
    assert close >= 3


def test_lifted_sdp_set_mode_and_trust_region():
    _, net, mean, cov, _, target = _case(2, noise=0.02)
    sdp = LiftedSDP(net, [-1.0], [1.0], state_mode="set")
    res = sdp.solve(mean, cov, RHO, target)
    assert res.ok, res.reason and sdp.problem.is_dpp()
    d = res.extra["relaxed_state"] - mean
    assert d @ np.linalg.solve(cov, d) <= RHO * (1 + 1e-4)  # relaxed state stays in the set
    anchored = sdp.solve(mean, cov, RHO, target, anchor=[0.7], trust_weight=1e6)
    assert anchored.ok and abs(anchored.action[0] - 0.7) < 1e-2


def test_fast_path_equals_cvxpy_solve():
    """Compiled.run (cone program + Clarabel) gives what problem.solve gives."""
    _, net, mean, cov, action, target = _case(1, sigma=0.03)
    cert = ReachCertifier(net, direct=False)
    fast = cert.certify(mean, cov, RHO, action, target)
    assert cert.last.compiled.fast
    cert.last.compiled.fast = False
    slow = cert.certify(mean, cov, RHO, action, target)
    assert fast.ok and slow.ok
    np.testing.assert_allclose(fast.omega, slow.omega, rtol=1e-6, atol=1e-9)


def test_failures_are_reported_not_raised():
    _, net, mean, cov, action, target = _case(0)
    forced = {"max_iter": 1}
    results = [ReachCertifier(net, solver_opts=forced).certify(mean, cov, RHO, action, target),
               PaperSDP(net, [-1.0], [1.0], solver_opts=forced).solve(mean, cov, RHO, target),
               LiftedSDP(net, [-1.0], [1.0], solver_opts=forced).solve(mean, None, 1.0, target),
               ReachCertifier(net).certify(mean * np.nan, cov, RHO, action, target),
               LiftedSDP(net, [-1.0], [1.0]).solve(mean, None, 1.0, target[:2])]  # bad shape
    for res in results:
        assert not res.ok and res.reason
    with pytest.raises(ValueError):
        LiftedSDP(net, [-1.0], [1.0], state_mode="nope")


def test_scaling_table_smoke():
    rows = scaling_table(repeats=1, widths=(8,), depths=(1,), seed=0)
    assert {r["method"] for r in rows} == {"certificate", "paper-sdp", "lifted-sdp"}
    assert all(r["ok_rate"] == 1.0 for r in rows)
