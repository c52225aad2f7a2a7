"""pi* cache behaviour (reuse, invalidation, corrupt files) and metrics on a
hand-checkable trajectory."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mjadapt import cache, policy
from mjadapt.episode import Trace, metrics
from mjadapt.tasks import load_task


@pytest.fixture
def tmp_cache(tmp_path, monkeypatch):
    monkeypatch.setattr(cache, "CACHE_DIR", tmp_path / "cache")
    monkeypatch.setattr(cache, "SHIPPED_DIR", tmp_path / "shipped")
    return tmp_path / "cache"


def tiny(task, **changes):
    return dataclasses.replace(task, policy=dataclasses.replace(task.policy, iterations=3, **changes))


def test_policy_cache_reuse_invalidation_and_corruption(tmp_cache):
    task = tiny(load_task("linear-car"))
    first = policy.load_or_train(task, progress=False)
    assert first.report["cached"] is False
    again = policy.load_or_train(task, progress=False)
    assert again.report["cached"] is True
    np.testing.assert_array_equal(first.tau_opt, again.tau_opt)

    changed = dataclasses.replace(task, training=dataclasses.replace(task.training, noise_std=0.02))
    assert policy.policy_key(changed) != policy.policy_key(task)
    assert policy.load_or_train(changed, progress=False).report["cached"] is False

    path = cache.artifact_path("policy", task.id, "training", policy.policy_key(task))
    path.write_bytes(path.read_bytes()[:100])           # truncated: must be rebuilt, with a warning
    with pytest.warns(UserWarning, match="corrupt cache file"):
        rebuilt = policy.load_or_train(task, progress=False)
    assert rebuilt.report["cached"] is False
    np.testing.assert_allclose(rebuilt.tau_opt, first.tau_opt)   # same seed, same result


def test_policy_training_is_deterministic(tmp_cache):
    task = tiny(load_task("linear-car"))
    a, _ = policy.train_policy(task, progress=False)
    b, _ = policy.train_policy(task, progress=False)
    for pa, pb in zip(a.parameters(), b.parameters()):
        assert torch_equal(pa, pb)


def torch_equal(x, y) -> bool:
    return bool((x == y).all())


@pytest.mark.slow
def test_policy_respects_action_bounds(tmp_cache):
    task = tiny(load_task("cruise"))
    pi = policy.load_or_train(task, progress=False)
    states = np.random.default_rng(0).normal(0, 100, size=(500, len(task.episode.state_names)))
    a = pi(states)
    assert a.min() >= -3.0 and a.max() <= 2.0


def test_metrics_on_a_hand_checkable_trajectory():
    task = load_task("cruise")
    errors = np.array([0.0, 1.0, 2.0, 3.0])   # errors at t = 0..3; metrics use t = 1..3
    gap = np.array([40.0, 20.0, -1.0, 5.0])
    safe = np.array([38.0, 38.0, 38.0, 1.0])
    trace = Trace("none", np.zeros((4, 6)), np.zeros((3, 1)), errors, [None] * 3, [None] * 3, 1,
                  {"x": 1}, [1.0, 0.5], {"gap": gap, "safe_gap": safe}, 0.1)
    m = metrics(task, trace)
    assert m["tracking_error_mean"] == pytest.approx(2.0)
    assert m["tracking_error_max"] == 3.0 and m["tracking_error_final"] == 3.0
    assert m["solve_ms_median"] is None and m["fallback_steps"] == 1
    assert m["certificate_self_check"] == pytest.approx(0.75)
    assert m["min_gap_m"] == -1.0 and m["collided"] is True
    assert m["safe_gap_violation_s"] == pytest.approx(2 * task.episode.dt)   # steps 1 and 2


def test_tau_opt_tracks_the_training_model_and_the_shift_shows():
    """pi* in its own training model stays near tau_opt; in MuJoCo deployment it drifts (>= 5x)."""
    from mjadapt.adapters import Context
    from mjadapt.episode import run_method
    from mjadapt.methods import parse_spec
    from mjadapt.scenarios import make_env

    for task_id in ("car", "linear-car"):
        task = load_task(task_id)
        pi = policy.load_or_train(task, progress=False)
        ctx = Context(task, pi)
        err = {env: metrics(task, run_method(ctx, parse_spec("none"), make_env(task, env, seed=0),
                                             task.episode.steps))["tracking_error_mean"]
               for env in ("training", "deployment")}
        assert err["deployment"] >= 5 * err["training"], (task_id, err)


def test_numpy_policy_equals_the_torch_net():
    """pi*'s numpy forward (used every step) is the trained torch net, to rounding."""
    import torch

    from mjadapt import policy as policy_mod
    from mjadapt.tasks import load_task

    for tid in ("car", "cruise", "linear-car"):
        pi = policy_mod.load_or_train(load_task(tid), progress=False)
        rng = np.random.default_rng(0)
        s = pi.tau_opt[rng.integers(0, len(pi.tau_opt), 64)] + rng.normal(0, 0.1, (64, pi.tau_opt.shape[1]))
        with torch.no_grad():
            ref = pi.net(torch.as_tensor(pi.observe(s))).numpy()
        np.testing.assert_allclose(pi(s), ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(pi(s[0]), ref[0], rtol=0, atol=1e-12)
