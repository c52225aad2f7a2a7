"""gymnasium.make_vec for every task x variant x environment: the vector API's contract
(spaces, seeding, determinism, NEXT_STEP autoreset as declared) and the cost signal in
``info`` (Safety-Gymnasium's convention), checked against the gap it is computed from."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import data_equivalence
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

import mjadapt  # noqa: F401 - registers the ids
from mjadapt.gym import registered_ids
from mjadapt.tasks import load_task

IDS = sorted(registered_ids())
HORIZON = 3   # short episodes, so that the autoreset is reached


def _steps(vec, actions):
    return [vec.step(a) for a in actions]


@pytest.mark.parametrize("gid", IDS)
def test_make_vec_follows_the_vector_api(gid):
    vec = gymnasium.make_vec(gid, num_envs=2, steps=HORIZON)
    try:
        assert isinstance(vec, VectorEnv) and vec.num_envs == 2
        assert vec.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
        single = vec.envs[0]
        assert vec.single_observation_space == single.observation_space
        assert vec.observation_space == batch_space(single.observation_space, 2)
        assert vec.single_action_space == single.action_space
        assert vec.action_space == batch_space(single.action_space, 2)

        vec.action_space.seed(0)
        actions = [vec.action_space.sample() for _ in range(HORIZON + 2)]
        obs, info = vec.reset(seed=7)
        assert vec.observation_space.contains(obs)
        assert info["cost"].shape == (2,) and info["_cost"].all()
        first = _steps(vec, actions)
        again, _ = vec.reset(seed=7)
        assert data_equivalence(obs, again)
        assert data_equivalence(first, _steps(vec, actions)), "same seed, same actions: same steps"
        # sub-environments get seeds 7 and 8: different process noise
        assert not np.array_equal(first[0][0]["state"][0], first[0][0]["state"][1])

        initial = np.asarray(load_task(registered_ids()[gid]["task"]).episode.initial_state)
        for k, (o, r, term, trunc, inf) in enumerate(first, 1):
            assert vec.observation_space.contains(o)
            assert r.shape == (2,) and r.dtype == np.float64 and term.dtype == trunc.dtype == np.bool_
            assert not term.any()
            assert inf["cost"].shape == (2,) and (inf["cost"] >= 0).all()
            if k <= HORIZON:
                assert np.isfinite(r).all() and (r <= 0).all()
                assert trunc.all() == (k == HORIZON) and trunc.any() == (k == HORIZON)
            elif k == HORIZON + 1:   # NEXT_STEP: the step after the truncation is the reset
                assert not trunc.any() and (r == 0).all()
                np.testing.assert_allclose(o["state"], np.broadcast_to(initial, o["state"].shape),
                                           atol=1e-9)
    finally:
        vec.close()


def test_cruise_cost_is_the_collision_and_safe_distance_of_the_gap():
    """Full throttle into the lead car: info's costs switch on exactly where the gap says."""
    vec = gymnasium.make_vec("mjadapt/cruise-deploy-v0", num_envs=2)
    try:
        obs, info = vec.reset(seed=0)
        full = np.full((2, 1), vec.single_action_space.high[0])
        collided = False
        for _ in range(300):
            obs, _, _, _, info = vec.step(full)
            gap, safe = obs["gap"].reshape(-1), obs["safe_gap"].reshape(-1)
            np.testing.assert_array_equal(info["costs"]["collision"], (gap <= 0).astype(float))
            np.testing.assert_array_equal(info["costs"]["safe_distance"], (gap < safe).astype(float))
            np.testing.assert_array_equal(info["cost"], (gap <= 0) + (gap < safe).astype(float))
            collided |= bool((gap <= 0).all())
            if collided:
                break
        assert collided, "full throttle for 30 s never reached the lead car"
    finally:
        vec.close()


def test_stepping_a_finished_episode_says_reset():
    env = gymnasium.make("mjadapt/linear-car-deploy-v0", steps=2).unwrapped
    env.reset(seed=0)
    env.step(np.zeros(1))
    env.step(np.zeros(1))
    with pytest.raises(gymnasium.error.ResetNeeded):
        env.step(np.zeros(1))


@pytest.mark.slow
def test_async_vector_env_matches_sync():
    kw = dict(num_envs=2, steps=HORIZON)
    sync = gymnasium.make_vec("mjadapt/car-deploy-v0", vectorization_mode="sync", **kw)
    asyn = gymnasium.make_vec("mjadapt/car-deploy-v0", vectorization_mode="async", **kw)
    try:
        actions = [np.full((2, 1), 0.1 * k) for k in range(HORIZON + 1)]
        assert data_equivalence(sync.reset(seed=3), asyn.reset(seed=3))
        assert data_equivalence(_steps(sync, actions), _steps(asyn, actions))
    finally:
        sync.close()
        asyn.close()
