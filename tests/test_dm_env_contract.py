"""The dm_env contract of both environments of every task, at horizons 1, 5 and full:
dm_env's own EnvironmentTestMixin, plus the episode length from a fresh step() and
a reward equal to the negative stage cost of the task's objective."""

from __future__ import annotations

import dm_env
import numpy as np
import pytest
from absl.testing import absltest
from dm_env import test_utils

from mjadapt.scenarios import ENVIRONMENTS, make_env
from mjadapt.scenarios.base import stage_cost
from mjadapt.tasks import load_task, task_ids

CASES = [(t, e, h) for t in task_ids() for e in ENVIRONMENTS for h in (1, 5, None)]


def _mixin_case(task_id: str, env: str, horizon: int | None) -> type:
    task = load_task(task_id)
    steps = horizon or task.episode.steps

    class Case(test_utils.EnvironmentTestMixin, absltest.TestCase):
        def make_object_under_test(self):
            return make_env(task, env, seed=0, steps=horizon)

        calls = 0

        def make_action_sequence(self):
            """First episode: past its end, so LAST -> FIRST is checked; the mixin's second: short."""
            rng = np.random.default_rng(Case.calls)
            low, high = np.asarray(task.episode.action_low), np.asarray(task.episode.action_high)
            n = steps + 2 if Case.calls % 2 == 0 else min(steps + 2, 7)
            Case.calls += 1
            for _ in range(n):
                yield rng.uniform(low, high)

    Case.__name__ = f"Mixin_{task_id}_{env}_{horizon or 'full'}"
    return Case


@pytest.mark.parametrize("task_id,env,horizon", CASES)
def test_dm_env_mixin(task_id, env, horizon):
    case = _mixin_case(task_id, env, horizon)
    suite = absltest.TestLoader().loadTestsFromTestCase(case)
    result = suite.run(__import__("unittest").TestResult())
    problems = [f"{t.id()}: {tb.strip().splitlines()[-1]}" for t, tb in result.failures + result.errors]
    assert result.testsRun >= 4 and not problems, "\n".join(problems)


@pytest.mark.parametrize("task_id,env", [(t, e) for t in task_ids() for e in ENVIRONMENTS])
def test_fresh_step_episode_has_exactly_the_horizon_and_negative_stage_cost_rewards(task_id, env):
    task = load_task(task_id)
    environment = make_env(task, env, seed=1, steps=7)
    spec_before = environment.observation_spec()
    ts = environment.step(np.asarray(task.episode.action_high))  # fresh: starts the episode
    assert ts.first()
    assert environment.observation_spec() == spec_before
    a = (np.asarray(task.episode.action_low) + np.asarray(task.episode.action_high)) / 2
    transitions, s = 0, ts.observation["state"]
    while True:
        ts = environment.step(a)
        transitions += 1
        assert ts.reward == pytest.approx(-stage_cost(task, s, a, ts.observation["state"], ts.last()))
        s = ts.observation["state"]
        if ts.last():
            break
    assert transitions == 7
    assert ts.step_type == dm_env.StepType.LAST and ts.discount == 1.0  # a time limit, not a terminal state
    assert environment.step(a).first()


def test_observation_spec_does_not_reset_a_training_env_mid_episode():
    task = load_task("linear-car")
    environment = make_env(task, "training", seed=0, steps=10)
    environment.reset()
    for _ in range(3):
        environment.step(np.asarray(task.episode.action_high))
    before = environment.time
    environment.observation_spec()
    assert environment.time == before
