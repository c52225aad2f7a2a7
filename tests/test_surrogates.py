"""Surrogates: data from MuJoCo, mu_NN (+ embedder) and its folded ReluNet, Sigma_NN, mu*_NN, cache.

Fast: the linear-car task with tiny rollout counts, epochs and a small deep net, in a
temporary cache directory.
"""

from __future__ import annotations

import dataclasses
import os
import warnings

os.environ.setdefault("MUJOCO_GL", "disable")

import numpy as np
import pytest
import torch

from mjadapt import cache
from mjadapt import policy as policy_mod
from mjadapt import surrogates as sur_mod
from mjadapt.surrogates import fit as fit_mod
from mjadapt.sdp.network import ReluNet
from mjadapt.tasks import load_task


def _tiny(task, **surrogate):
    spec = dataclasses.replace(task.surrogate, **{
        "policy_rollouts": 4, "random_rollouts": 2, "covariance_states": 24, "covariance_samples": 6,
        "epochs": 60, "deep_epochs": 10, "deep_hidden": (32, 32), "sigma_hidden": (16,),
        **surrogate})
    pol = dataclasses.replace(task.policy, iterations=10)
    episode = dataclasses.replace(task.episode, steps=50)
    return dataclasses.replace(task, surrogate=spec, policy=pol, episode=episode)


@pytest.fixture(scope="module")
def tmp_cache(tmp_path_factory):
    root = tmp_path_factory.mktemp("cache")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(cache, "CACHE_DIR", root / "cache")
        mp.setattr(cache, "SHIPPED_DIR", root / "shipped")
        mp.setattr(fit_mod, "MU_LBFGS_ITERS", 100)   # the full budget polishes for longer
        yield root


@pytest.fixture(scope="module")
def task(tmp_cache):
    return _tiny(load_task("linear-car"))


@pytest.fixture(scope="module")
def policy(task):
    return policy_mod.load_or_train(task, progress=False)


@pytest.fixture(scope="module")
def data(task, policy):
    return sur_mod.collect(task, "deploy", policy, seed=0, progress=False)


@pytest.fixture(scope="module")
def sur(task, policy):
    return sur_mod.load_or_train(task, "deploy", policy, progress=False)


# -- data ---------------------------------------------------------------------------------
def test_collect_shapes_and_coverage(task, data):
    T, spec = task.episode.steps, task.surrogate
    n_roll = spec.policy_rollouts + spec.random_rollouts + spec.calibration_rollouts
    assert data.states.shape == (n_roll * T, 3)
    assert data.actions.shape == (n_roll * T, 1)
    assert data.next_states.shape == data.states.shape
    assert np.all(data.actions >= -3) and np.all(data.actions <= 3)
    counts = data.counts()
    assert set(k for k, c in counts["by_kind"].items() if c) == set(sur_mod.ALL_KINDS)
    assert 0 < counts["heldout"] < counts["transitions"]
    # the calibration rollouts (pi*'s own closed loop) are held out whole, never trained on
    calib = data.rollout >= spec.policy_rollouts + spec.random_rollouts
    assert calib.sum() == spec.calibration_rollouts * T > 0
    assert np.all(data.heldout[calib]) and np.all(data.kind[calib] == sur_mod.ALL_KINDS.index("policy"))
    # consecutive transitions of a rollout chain up
    same = data.rollout[1:] == data.rollout[:-1]
    assert np.allclose(data.states[1:][same], data.next_states[:-1][same])
    # covariance samples: symmetric PSD, of the order of the declared noise (e^-8 per component)
    assert data.covs.shape == (spec.covariance_states, 3, 3)
    assert np.allclose(data.covs, np.swapaxes(data.covs, 1, 2))
    assert np.linalg.eigvalsh(data.covs).min() > -1e-15
    mean_var = np.einsum("kii->i", data.covs) / len(data.covs)
    assert np.all(mean_var > 0.3 * np.exp(-8)) and np.all(mean_var < 3 * np.exp(-8))


def test_collect_is_seeded(task, policy, data):
    again = sur_mod.collect(task, "deploy", policy, seed=0, progress=False)
    assert np.array_equal(again.states, data.states)
    assert np.array_equal(again.covs, data.covs)
    other = sur_mod.collect(task, "deploy", policy, seed=1, progress=False)
    assert not np.allclose(other.states, data.states)


def test_tracking_rollouts_cover_tau_opt(task, policy, data):
    """Adapted runs drift towards tau_opt: the tracker's data must be nearer to it than pi*'s."""
    tau = policy.tau_opt

    def dist(kind):
        sel = data.kind == sur_mod.ALL_KINDS.index(kind)
        return np.mean(np.linalg.norm(data.next_states[sel] - tau[data.step[sel] + 1], axis=1))

    assert dist("track") < dist("explore")


# -- mu_NN and its export -------------------------------------------------------------------
def test_shapes(task, sur):
    s = np.zeros((7, 3))
    a = np.zeros((7, 1))
    assert sur.mu(s, a).shape == (7, 3)
    assert sur.deep(s, a).shape == (7, 3)
    assert sur.sigma(s, a).shape == (7, 3, 3)
    assert sur.mu(s[0], a[0]).shape == (3,)
    assert sur.embed(s).shape == (7, 3)
    assert isinstance(sur.relu_net, ReluNet)
    assert sur.relu_net.n_state == 3 and sur.relu_net.n_action == 1 and sur.relu_net.n_out == 3
    exported = sur.report["mu"]["exported_sizes"]
    assert [4, *sur.relu_net.hidden_sizes, 3] == exported
    mean, cov = sur.embedded_state_set(np.ones(3), np.eye(3) * 1e-4, 6.25)
    assert np.array_equal(mean, np.ones(3)) and np.array_equal(cov, np.eye(3) * 1e-4)


def _random_inputs(sur, task, k=500, seed=0):
    rng = np.random.default_rng(seed)
    lo = np.asarray(sur.report["data"]["state_low"])
    hi = np.asarray(sur.report["data"]["state_high"])
    s = rng.uniform(lo - 0.5 * (hi - lo), hi + 0.5 * (hi - lo), size=(k, len(lo)))
    a = rng.uniform(task.episode.action_low, task.episode.action_high, size=(k, 1))
    return s, a


def test_export_reproduces_torch(task, sur):
    s, a = _random_inputs(sur, task)
    torch_out = sur.mu(s, a)
    assert np.max(np.abs(sur.relu_net.forward(sur.embed(s), a) - torch_out)) < 1e-9
    again = sur_mod.export_relu_net(sur.mu_model)
    for w1, w2 in zip(again.weights, sur.relu_net.weights):
        assert np.array_equal(w1, w2)


def test_export_with_embedder(tmp_cache):
    """A car-like config: embedder M_p trained jointly, the export reads the embedded state."""
    task = _tiny(load_task("linear-car"), embed_dim=4, embed_hidden=(8,), mu_hidden=(6,),
                 policy_rollouts=2, random_rollouts=1, covariance_states=8, covariance_samples=3)
    pol = policy_mod.load_or_train(task, progress=False)
    data = sur_mod.collect(task, "deploy", pol, progress=False)
    mu, info = sur_mod.fit_mu(task, data, progress=False, epochs=20, lbfgs=20)
    net = sur_mod.export_relu_net(mu)
    assert net.n_state == 4 and net.n_action == 1 and net.n_out == 3
    rng = np.random.default_rng(1)
    s = data.states[rng.integers(len(data.states), size=300)] + rng.normal(size=(300, 3))
    a = rng.uniform(-3, 3, size=(300, 1))
    with torch.no_grad():
        ref = mu(torch.as_tensor(s), torch.as_tensor(a)).numpy()
        sp = mu.embed(torch.as_tensor(s)).numpy()
    assert np.max(np.abs(net.forward(sp, a) - ref)) < 1e-9
    # the embedded state set contains the true image of the state ellipsoid (surface and interior)
    deep, _ = sur_mod.fit_deep(task, data, progress=False, epochs=1)
    sigma, _ = sur_mod.fit_sigma(task, data, progress=False, epochs=1)
    bundle = sur_mod.Surrogates(task.id, "deploy", "", mu, deep, sigma, report={})
    from mjadapt.sdp.ellipsoids import ellipsoid_form, sample_ellipsoid, sample_surface
    rho, rho4 = 6.25, 7.78
    for scale in (1e-4, 1e-2, 1.0):   # tiny sets (closed loop) to sets where tanh bends a lot
        mean, cov = np.array([1.0, 0.5, 0.1]), scale * np.diag([1.0, 4.0, 1.0])
        m2, c2 = bundle.embedded_state_set(mean, cov, rho, rho4)
        assert m2.shape == (4,) and c2.shape == (4, 4)
        np.linalg.cholesky(c2)
        pts = np.vstack([sample_surface(mean, cov, rho, 20000, rng), sample_ellipsoid(mean, cov, rho, 5000, rng)])
        q = ellipsoid_form(bundle.embed(pts), np.linalg.inv(rho4 * c2), m2)
        assert q.max() <= 1.0, (scale, q.max())
        if scale == 1e-4:   # and tight where the embedder is nearly linear
            assert q.max() > 0.98


def test_mu_beats_persistence(task, sur):
    ev = sur_mod.train_report(task, "deploy", None, sur)["surrogates"]
    assert ev["mu"]["heldout_rmse"] <= 0.5 * ev["mu"]["persistence_rmse"]
    assert ev["deep"]["heldout_rmse"] < ev["deep"]["persistence_rmse"]


# -- Sigma_NN ------------------------------------------------------------------------------
def test_sigma_positive_definite(task, sur):
    s, a = _random_inputs(sur, task, k=2000, seed=3)
    s[:10] *= 1e3   # far outside the data as well
    cov = sur.sigma(s, a)
    assert np.allclose(cov, np.swapaxes(cov, 1, 2))
    np.linalg.cholesky(cov)
    assert np.linalg.eigvalsh(cov).min() > 0
    # and of the right order of magnitude (declared noise e^-8 per component)
    diag = np.einsum("kii->ki", cov[10:])
    assert np.all(diag > 0.1 * np.exp(-8)) and np.all(diag < 10 * np.exp(-8))


# -- report and cache ----------------------------------------------------------------------
def test_train_report_layout(task, policy, sur):
    rep = sur_mod.train_report(task, "deploy", policy, sur)
    assert set(rep["surrogates"]) == {"mu", "deep", "sigma"}
    for name in ("mu", "deep", "sigma"):
        r = rep["surrogates"][name]
        assert np.isfinite(r["heldout_rmse"]) and np.isfinite(r["persistence_rmse"])
        assert r["train_samples"] > 0 and r["heldout_samples"] > 0 and r["train_seconds"] >= 0
    assert rep["surrogates"]["sigma"]["positive_definite_random_inputs"]
    assert "iterations" in rep["policy"]
    import json
    json.dumps(rep)


def test_cache_key_depends_on_variant(task):
    k = sur_mod.surrogate_key(task, "deploy")
    assert k == sur_mod.surrogate_key(task, "deploy")
    assert k != sur_mod.surrogate_key(task, "sluggish")           # lag 0.7
    assert k != sur_mod.surrogate_key(task, task.sweep_variant("lag", 0.3))
    assert k == sur_mod.surrogate_key(task, task.sweep_variant("lag", 0.4))   # same params
    changed = dataclasses.replace(task, surrogate=dataclasses.replace(task.surrogate, epochs=61))
    assert k != sur_mod.surrogate_key(changed, "deploy")


@pytest.mark.slow
def test_cache_roundtrip_and_rebuild(task, policy, sur):
    key = sur_mod.surrogate_key(task, "deploy")
    path = cache.artifact_path("surrogates", task.id, "deploy", key)
    assert path.is_file() and not sur.report["cached"]
    s, a = _random_inputs(sur, task, k=50)
    loaded = sur_mod.load_or_train(task, "deploy", policy, progress=False)
    assert loaded.report["cached"]
    assert np.array_equal(loaded.mu(s, a), sur.mu(s, a))
    assert np.array_equal(loaded.deep(s, a), sur.deep(s, a))
    assert np.array_equal(loaded.sigma(s, a), sur.sigma(s, a))
    for w1, w2 in zip(loaded.relu_net.weights, sur.relu_net.weights):
        assert np.array_equal(w1, w2)

    path.write_bytes(b"not a zip file")                       # corrupt
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rebuilt = sur_mod.load_or_train(task, "deploy", policy, progress=False)
    assert not rebuilt.report["cached"]
    assert cache.load(path, key) is not None
    assert np.allclose(rebuilt.mu(s, a), sur.mu(s, a))          # seeded: the same model again

    arrays, meta = cache.load(path, key)                       # stale: another key in the header
    cache.save(path, "some-other-key", arrays, meta)
    assert not sur_mod.load_or_train(task, "deploy", policy, progress=False).report["cached"]

    arrays = {k: v for k, v in arrays.items() if not k.startswith("deep/")}   # valid header, bad body
    cache.save(path, key, arrays, meta)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert not sur_mod.load_or_train(task, "deploy", policy, progress=False).report["cached"]
    assert sur_mod.load_or_train(task, "deploy", policy, progress=False).report["cached"]
