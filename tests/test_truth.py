"""State sets and certificates checked against the truth (issues #12, #19).

Hand-made traces for the counting, synthetic Gaussians for the calibration, and
short real closed-loop runs of every task for end-to-end soundness and tightness.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mjadapt.episode import CERT_OK, Trace, metrics, run_method, truth_metrics
from mjadapt.methods import parse_spec
from mjadapt.sdp.certificate import CertResult, ReachCertifier
from mjadapt.sdp.ellipsoids import min_volume_ellipsoid, sample_surface, volume_ratio
from mjadapt.surrogates import conformal_scales
from mjadapt.tasks import load_task

# Stated tightness bounds of the shipped certificate on closed-loop steps (issue #19):
VOLUME_RATIO_MEDIAN_MAX = 1.2
VOLUME_RATIO_MAX = 2.0


def _trace(**checks) -> Trace:
    T = len(checks["in_state_set"])
    return Trace("m", np.zeros((T + 1, 2)), np.zeros((T, 1)), np.arange(T + 1.0), [None] * T, [None] * T,
                 0, {}, [1.0] * sum(c == CERT_OK for c in checks["cert_status"]), {}, 0.0,
                 state_set_kind="calibrated", **checks)


def test_coverage_and_failures_are_counted_on_a_hand_made_trace():
    tr = _trace(in_state_set=[True, False, True, True], in_other_state_set=[False, False, True, False],
                cert_status=[CERT_OK, "solver_error: solver status solver_error", None, CERT_OK],
                in_reach_set=[True, None, None, False], soundness_outside=[0, None, None, 0],
                volume_ratio=[1.1, None, None, 1.3])
    m = truth_metrics(tr)
    assert m["state_set_coverage"] == 0.75 == m["state_set_coverage_calibrated"]
    assert m["state_set_coverage_uncalibrated"] == 0.25
    assert m["reach_coverage"] == 0.5                  # of the certified ok steps only
    assert m["certified_steps"] == 3 and m["certificate_failures"] == 1
    assert m["certificate_failure_reasons"] == {"solver_error": 1}
    assert m["certificate_volume_ratio"] == pytest.approx(1.2)
    assert m["certificate_volume_ratio_max"] == pytest.approx(1.3)
    assert m["certificate_soundness_outside"] == 0 and m["certificate_self_check"] == 1.0


def test_fields_are_null_not_nan_without_surrogates():
    tr = Trace("none", np.zeros((3, 2)), np.zeros((2, 1)), np.ones(3), [None] * 2, [None] * 2, 0, {}, [],
               {}, 0.0, in_state_set=[None, None], in_other_state_set=[None, None],
               cert_status=[None, None], in_reach_set=[None, None], soundness_outside=[None, None],
               volume_ratio=[None, None])
    m = metrics(load_task("linear-car"), tr)
    for key in ("state_set_coverage", "state_set_coverage_uncalibrated", "reach_coverage",
                "certificate_self_check", "certificate_failures", "certificate_volume_ratio",
                "tracking_error_normalized"):
        assert m[key] is None, key


@pytest.mark.parametrize("seed", [0, 1])
def test_split_conformal_calibration_fixes_a_wrong_covariance(seed):
    """Truth N(0, C), model says a covariance 10x too small in one axis and wrongly correlated."""
    rng = np.random.default_rng(seed)
    n, N, p = 4, 4000, 0.9
    A = rng.normal(size=(n, n))
    C = A @ A.T + 0.5 * np.eye(n)
    wrong = np.diag(np.diag(C)) * np.array([0.1, 1.0, 3.0, 1.0])
    e = rng.multivariate_normal(np.zeros(n), C, size=N)
    covs = np.broadcast_to(wrong, (N, n, n)).copy()
    fold = rng.random(N) < 0.5
    out = conformal_scales(e, covs, p, fold)
    assert abs(out["coverage_before"] - p) > 0.1           # the wrong set really is wrong
    assert out["coverage_after"] == pytest.approx(p, abs=0.05)
    # and on fresh data from the same distribution
    fresh = rng.multivariate_normal(np.zeros(n), C, size=4000)
    D = np.asarray(out["dimension_scale"])
    cal = out["kappa"] * wrong * np.outer(D, D)
    d2 = np.einsum("ki,ij,kj->k", fresh, np.linalg.inv(cal), fresh)
    assert np.mean(d2 <= out["rho"]) == pytest.approx(p, abs=0.05)


def test_min_volume_ellipsoid_recovers_a_known_ellipsoid():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(4, 4))
    shape = A @ A.T + 0.1 * np.eye(4)
    c = rng.normal(size=4) * 100.0                       # far from the origin, badly scaled
    pts = sample_surface(c, shape, 1.0, 4000, rng)
    centre, E = min_volume_ellipsoid(pts)
    assert np.all(np.einsum("bi,ij,bj->b", pts - centre, E, pts - centre) <= 1 + 1e-9)
    np.testing.assert_allclose(centre, c, atol=0.05 * np.sqrt(np.diag(shape)).max())
    # its volume is the true one within a few per cent: vol ratio of the truth over it
    assert volume_ratio(np.linalg.inv(shape), pts) == pytest.approx(1.0, abs=0.05)
    assert min_volume_ellipsoid(np.zeros((10, 3))) is None   # degenerate: no volume


class _FailingCertifier:
    """A certifier whose SDP fails on every other step."""

    def __init__(self, net):
        self.real, self.calls = ReachCertifier(net), 0

    def certify(self, *args):
        self.calls += 1
        if self.calls % 2 == 0:
            return CertResult(None, "solver_error", False, 1.0, 1.0, "forced failure")
        return self.real.certify(*args)


def _context(task_id: str, samples: int = 256):
    from mjadapt import policy as policy_mod
    from mjadapt import surrogates as sur_mod
    from mjadapt.adapters import Context

    task = load_task(task_id)
    task = dataclasses.replace(task, adapter=dataclasses.replace(task.adapter, coverage_samples=samples,
                                                                 certify_every=1))   # every step here
    pi = policy_mod.load_or_train(task, progress=False)
    sur = sur_mod.load_or_train(task, "deploy", pi, progress=False)
    return task, Context(task=task, policy=pi, surrogates=sur, seed=0)


@pytest.mark.slow
def test_a_certificate_failure_is_counted_not_dropped():
    from mjadapt.scenarios import make_env

    task, ctx = _context("linear-car", samples=64)
    trace = run_method(ctx, parse_spec("none"), make_env(task, "deployment", seed=0, steps=10), 10,
                       certifier=_FailingCertifier(ctx.surrogates.relu_net))
    m = metrics(task, trace)
    assert m["certified_steps"] == 10 and m["certificate_failures"] == 5
    assert m["certificate_failure_reasons"] == {"solver_error": 5}
    assert [s == CERT_OK for s in trace.cert_status] == [True, False] * 5   # per-step flags
    assert sum(v is not None for v in trace.in_reach_set) == 5


@pytest.mark.parametrize("task_id, steps", [("car", 20), ("linear-car", 20), ("cruise", 20)])
@pytest.mark.slow
def test_true_state_set_through_the_full_pipeline_stays_in_the_certificate(task_id, steps):
    """Samples of the TRUE state set E(mu, rho Sigma) (surface and interior), pushed through
    the embedder and mu_NN in torch, never leave the certified Omega; the certificate is
    tight (volume over the samples' minimum-volume ellipsoid) and never fails."""
    from mjadapt.scenarios import make_env

    task, ctx = _context(task_id, samples=500)
    trace = run_method(ctx, parse_spec("none"), make_env(task, "deployment", seed=0, steps=steps), steps,
                       certifier=ReachCertifier(ctx.surrogates.relu_net))
    m = metrics(task, trace)
    assert m["certified_steps"] == steps and m["certificate_failures"] == 0, m["certificate_failure_reasons"]
    assert m["certificate_soundness_outside"] == 0
    assert m["certificate_self_check"] == 1.0
    assert m["certificate_volume_ratio"] <= VOLUME_RATIO_MEDIAN_MAX, m["certificate_volume_ratio"]
    assert m["certificate_volume_ratio_max"] <= VOLUME_RATIO_MAX, m["certificate_volume_ratio_max"]


def test_branched_certificate_holds_where_a_neuron_is_constant_on_its_bound():
    """Regression (linear car, sim-oracle@10, step 74): on the piece where both branched
    neurons are inactive, the second one is constant and equals its lower bound, so its
    bound function y − l rounded to −10⁻²¹; normalised to O(1) that product became a false
    constraint and the certificate missed 99.9 % of its own set. It must hold every
    residual of the set (interior and surface) and still be split into pieces."""
    import json
    from pathlib import Path

    from mjadapt.sdp.ellipsoids import ellipsoid_form, sample_ellipsoid

    case = json.loads((Path(__file__).parent / "data" / "linear_car_branch_case.json").read_text())
    mean, cov, action, target = (np.asarray(case[k], float) for k in ("mean", "cov", "action", "target"))
    rho = case["rho"]
    net = _context("linear-car")[1].surrogates.relu_net
    res = ReachCertifier(net, branch=10, lp_bounds=False).certify(mean, cov, rho, action, target)
    assert res.ok and res.pieces > 1, (res.reason, res.pieces)
    rng = np.random.default_rng(0)
    s = np.vstack([sample_ellipsoid(mean, cov, rho, 5000, rng), sample_surface(mean, cov, rho, 5000, rng)])
    r = target - net.forward(s, np.broadcast_to(action, (len(s), action.size)))
    assert ellipsoid_form(r, res.omega, res.centre).max() <= 1 + 1e-6
