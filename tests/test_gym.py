"""Gymnasium: every task x variant x environment is registered on `import mjadapt`
(without importing torch or MuJoCo) and passes gymnasium's own env checker."""

from __future__ import annotations

import subprocess
import sys
import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import mjadapt  # noqa: F401 - registers the ids
from mjadapt.gym import env_id, registered_ids
from mjadapt.tasks import load_task, task_ids

IDS = sorted(registered_ids())


def test_every_task_variant_and_environment_has_an_id():
    for tid in task_ids():
        task = load_task(tid)
        assert env_id(tid, None) in IDS
        for v in task.variant_names:
            assert env_id(tid, v) in gymnasium.registry
    assert "mjadapt/car-deploy-v0" in IDS


def test_registration_imports_neither_torch_nor_mujoco():
    code = ("import sys, mjadapt, gymnasium; assert 'mjadapt/car-deploy-v0' in gymnasium.registry; "
            "print(sorted(m for m in ('torch', 'mujoco', 'dm_control') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


@pytest.mark.parametrize("gid", IDS)
def test_check_env(gid):
    env = gymnasium.make(gid)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*(infinity|symmetric).*")  # honest bounds
        check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    action = env.action_space.sample()
    _, reward, terminated, truncated, _ = env.step(action)
    assert np.isfinite(reward) and reward <= 0.0 and not terminated and not truncated
    env.close()


def test_an_episode_truncates_at_the_horizon():
    env = gymnasium.make("mjadapt/linear-car-deploy-v0")
    env.reset(seed=1)
    horizon = load_task("linear-car").episode.steps
    for k in range(1, horizon + 1):
        *_, terminated, truncated, _ = env.step(np.zeros(1))
        assert truncated == (k == horizon) and not terminated


@pytest.mark.parametrize("gid", ["mjadapt/car-deploy-v0", "mjadapt/car-training-v0"])
def test_seeds_choose_the_noise_unseeded_episodes_differ(gid):
    env = gymnasium.make(gid)

    def episode(seed=None):
        env.reset(seed=seed)
        return np.array([env.step(np.zeros(1))[0]["state"] for _ in range(5)])

    first = episode(seed=3)
    np.testing.assert_array_equal(first, episode(seed=3))
    assert not np.array_equal(episode(), episode())
