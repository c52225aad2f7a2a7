"""The programs assembled straight into Clarabel (mjadapt.sdp.direct) give their cvxpy
references' answers, and an episode compiles no cvxpy program."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "disable")

import cvxpy as cp
import numpy as np
import pytest

from mjadapt.sdp import direct, pieces
from mjadapt.sdp.bounds import ellipsoid_bounds
from mjadapt.sdp.certificate import ReachCertifier, coverage
from mjadapt.sdp.lifted import LiftedSDP
from mjadapt.sdp.network import random_relu_net
from mjadapt.sdp.quadratic import chi2_radius
from mjadapt.sdp.theorem1 import PaperSDP

RHO = chi2_radius(0.95, 4)


def _case(seed, hidden=(8,), sigma=0.05):
    rng = np.random.default_rng(seed)
    net = random_relu_net(rng, (5, *hidden, 4), 4)
    mean, cov = rng.normal(size=4), sigma ** 2 * np.eye(4)
    a = np.array([0.3])
    target = net.forward(mean[None], a[None])[0] + 0.02 * rng.normal(size=4)
    return net, mean, cov, a, target


@pytest.mark.parametrize("seed", [0, 1])
def test_theorem1_direct_equals_the_compiled_program(seed):
    net, mean, cov, _, target = _case(seed, (6, 6), sigma=0.03)
    res = [PaperSDP(net, [-1.0], [1.0], delta=1e-4, direct=d).solve(mean, cov, RHO, target) for d in (True, False)]
    assert all(r.ok for r in res), [r.reason for r in res]
    fast, ref = res
    # Theorem 1's log det is flat near its optimum (its solves are often "optimal_inaccurate"):
    # the direct solve is never worse than the compiled one beyond ~1e-3 of it (here the
    # undecomposed LMI gets 0.2 further up), and not implausibly far
    ld, fast_ld = ref.extra["log_det_omega"], fast.extra["log_det_omega"]
    assert ld - 3e-3 * (1 + abs(ld)) <= fast_ld <= ld + 2e-2 * (1 + abs(ld))
    # a^c barely moves log det (it collapses towards 0 either way): equal to ~1e-3 of the range
    assert abs(fast.action[0] - ref.action[0]) < 1e-2 and abs(fast.action[0]) < 0.05
    assert fast.extra["tau2"] >= 0 and np.linalg.eigvalsh(fast.omega)[0] > 0


@pytest.mark.parametrize("seed,hidden,sigma", [(0, (8,), 0.05), (1, (6, 6), 0.2), pytest.param(2, (5, 5, 5), 0.04, marks=pytest.mark.slow)])
def test_certificate_direct_equals_the_compiled_programs_and_is_sound(seed, hidden, sigma):
    """Whole, branched and free-centre programs alike (the nets above leave neurons unstable)."""
    net, mean, cov, a, target = _case(seed, hidden, sigma)
    fast = ReachCertifier(net).certify(mean, cov, RHO, a, target)
    ref = ReachCertifier(net, direct=False).certify(mean, cov, RHO, a, target)
    assert fast.ok and ref.ok, (fast.reason, ref.reason)
    ld = lambda r: np.linalg.slogdet(r.omega)[1]
    assert abs(ld(fast) - ld(ref)) < 1e-4 * (1 + abs(ld(ref)))
    rng = np.random.default_rng(seed)
    assert coverage(net, mean, cov, RHO, a, target, fast.omega, 3000, rng, centre=fast.centre) == 1.0


def test_linear_pieces_direct_equals_cvxpy_and_is_sound():
    """(A net whose image is full rank: where it is flat, log det is unbounded and both
    formulations stall at arbitrary, sound, points.)"""
    net, mean, cov, a, target = _case(9, (10, 10), 0.1)
    bounds = ellipsoid_bounds(net, mean, cov, RHO, a)
    fast = pieces.certify_pieces(net, bounds, mean, cov, RHO, a, target)
    ref = pieces.certify_pieces(net, bounds, mean, cov, RHO, a, target, direct=False)
    assert fast is not None and ref is not None and fast[3] == ref[3] > 1
    assert abs(np.linalg.slogdet(fast[0])[1] - np.linalg.slogdet(ref[0])[1]) < 1e-4
    rng = np.random.default_rng(0)
    assert coverage(net, mean, cov, RHO, a, target, fast[0], 3000, rng, centre=fast[1]) == 1.0


def test_lifted_direct_equals_the_compiled_program():
    for seed in range(3):
        net, mean, _, _, target = _case(seed, (8,))
        res = [LiftedSDP(net, [-1.0], [1.0], direct=d, symbolic=False).solve(
            mean, None, 1.0, target, anchor=[0.1], trust_weight=0.05) for d in (True, False)]
        assert all(r.ok for r in res)
        assert abs(res[0].action[0] - res[1].action[0]) < 1e-4
        assert abs(res[0].extra["relaxed_objective"] - res[1].extra["relaxed_objective"]) < 1e-6


def test_log_det_has_cvxpys_maximiser():
    """ConeProgram's log det against cvxpy on max log det X, X ⪯ S, tr X ≤ 1.5."""
    rng = np.random.default_rng(0)
    k = 3
    G = rng.normal(size=(k, k))
    S = G @ G.T + 0.1 * np.eye(k)
    X = cp.Variable((k, k), symmetric=True)
    cp.Problem(cp.Maximize(cp.log_det(X)), [S - X >> 0, cp.trace(X) <= 1.5]).solve(solver=cp.CLARABEL)
    B = direct.sym_basis(k)
    prog = direct.ConeProgram()
    x = prog.var(len(B))
    prog.lmi([(x, -B)], S)
    prog.linear("nonneg", [(x, -np.einsum("paa->p", B)[:, None])], 1.5, 1)
    prog.log_det(x, k)
    sol = prog.solve(direct.settings())
    assert sol.ok
    np.testing.assert_allclose(direct.sym_value(sol.x[x], k), X.value, atol=1e-4)


def test_cached_blocks_are_read_only_and_programs_built_twice_are_identical():
    """svec indices, sym_basis and the log-det blocks are shared by every program of every
    step: a caller that wrote into one would corrupt all later programs, so writing raises,
    and two builds of the same program give the same data."""
    with pytest.raises(ValueError):
        direct.sym_basis(3)[0, 0, 0] = 2.0
    with pytest.raises(ValueError):
        direct.svec_indices(4)[2][0] = 0.0

    def build():
        prog = direct.ConeProgram()
        x = prog.var(6)
        prog.lmi([(x, -direct.sym_basis(3))], np.eye(3))
        prog.log_det(x, 3)
        return prog.data()

    (_, q1, A1, b1, _, k1), (_, q2, A2, b2, _, k2) = build(), build()
    assert k1 == k2 and np.array_equal(q1, q2) and np.array_equal(b1, b2)
    assert (A1 != A2).nnz == 0


def test_solver_cache_updates_in_place_and_matches_a_fresh_solve():
    """Same pattern, new values: Clarabel's update path (presolve and chordal decomposition
    off) gives the fresh solver's answer."""
    st = direct.settings(presolve_enable=False, chordal_decomposition_enable=False)
    cache, out = direct.SolverCache(), []
    for shift in (0.0, 0.3):
        prog = direct.ConeProgram()
        x = prog.var(2)
        prog.linear("nonneg", [(x, np.array([[1.0, 0.0, -1.0], [0.0, 1.0, -1.0]]))],
                    np.array([0.0, 0.0, 2.0 + shift]), 3)
        prog.minimise(x, [1.0, 2.0 - shift])
        out.append((prog.solve(st, cache).x, prog.solve(st).x))
    assert cache.reused == 1 and cache.built == 1
    for cached, fresh in out:
        np.testing.assert_allclose(cached, fresh, atol=1e-8)


@pytest.mark.slow
@pytest.mark.parametrize("task_id,methods,steps", [
    ("car", ["none", "paper-sdp+cmp", "lifted-sdp+cmp", "lifted-sdp@10"], 12),
    ("car2", ["paper-sdp+cmp", "lifted-sdp@10"], 12),
    ("linear-car", ["paper-sdp+cmp", "lifted-sdp+cmp"], 8),
    ("cruise", ["paper-sdp+cmp", "lifted-sdp+cmp"], 3),
])
def test_an_episode_compiles_no_cvxpy_program(task_id, methods, steps, monkeypatch, tmp_path):
    """Every program of an episode (the adapters', every certificate, the H-step one) is
    assembled straight into Clarabel: cvxpy's compiler is never reached."""
    from mjadapt import run as run_mod

    calls = []
    for name in ("get_problem_data", "solve"):
        orig = getattr(cp.Problem, name)
        monkeypatch.setattr(cp.Problem, name,
                            lambda self, *a, _orig=orig, _name=name, **k: calls.append(_name) or _orig(self, *a, **k))
    _, result = run_mod.execute(task_id, methods=methods, steps=steps, seed=0, out=tmp_path,
                                record=False, progress=False)
    certified = sum(r.get("certified_steps") or 0 for r in result["runs"])
    assert certified >= len(methods)   # the certificates ran
    assert calls == []
