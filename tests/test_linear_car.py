"""Linear car: the MuJoCo filter actuator reproduces the paper's deployment matrices."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mjadapt.scenarios import make_deployment_env, training_model
from mjadapt.scenarios.base import zoh_matrices
from mjadapt.tasks import load_task

PAPER_A_DEPLOY = np.array([[1, 0.1, 0.0046], [0, 1, 0.0885], [0, 0, 0.7788]])
PAPER_B_DEPLOY = np.array([0.004, 0.0115, 0.2212])


def one_step_response(env, x0: np.ndarray, u: float) -> np.ndarray:
    with env.noise_free():
        env.reset()
        phys = env.physics
        with phys.reset_context():
            phys.named.data.qpos["slide"] = x0[0]
            phys.named.data.qvel["slide"] = x0[1]
            phys.data.act[0] = x0[2]
        return env.step(np.array([u])).observation["state"]


def test_mujoco_one_step_matches_paper_deployment_matrices():
    """Columns of A and B measured from MuJoCo, against the paper (0.4 s lag).

    Tolerance 2% relative (+1e-4): MuJoCo integrates the filter with 1 ms Euler
    steps. B[0] is checked against the exact ZOH value 0.00039, since the
    paper's 0.004 is ten times it (docs/design.md §4)."""
    task = load_task("linear-car")
    env = make_deployment_env(task, "deploy", seed=0)
    A = np.stack([one_step_response(env, e, 0.0) for e in np.eye(3)], axis=1)
    B = one_step_response(env, np.zeros(3), 1.0)
    np.testing.assert_allclose(A, PAPER_A_DEPLOY, rtol=0.02, atol=1e-4)
    np.testing.assert_allclose(B[1:], PAPER_B_DEPLOY[1:], rtol=0.02, atol=1e-4)
    _, B_exact = zoh_matrices(0.4, 0.1)
    assert B[0] == pytest.approx(B_exact[0], rel=0.05)
    assert PAPER_B_DEPLOY[0] == pytest.approx(10 * B_exact[0], rel=0.05)


def test_variant_lag_is_in_the_compiled_model():
    task = load_task("linear-car")
    for name, lag in (("deploy", 0.4), ("nominal", 0.5), ("sluggish", 0.7)):
        env = make_deployment_env(task, name)
        assert env.physics.model.actuator_dynprm[0, 0] == pytest.approx(lag)
        # one-step acceleration response to a unit command is 1 - exp(-dt/lag)
        a1 = one_step_response(env, np.zeros(3), 1.0)[2]
        assert a1 == pytest.approx(1 - math.exp(-0.1 / lag), rel=0.01)


def test_training_model_is_the_paper_matrices_with_noise_bias():
    import torch

    task = load_task("linear-car")
    model = training_model(task)
    x = torch.tensor([[1.0, 2.0, 3.0]], dtype=torch.float64)
    nxt = model.step(x, torch.tensor([[0.5]], dtype=torch.float64), 0, None)
    A = np.array(task.training.a_matrix).reshape(3, 3)
    expect = A @ x[0].numpy() + 0.5 * np.array(task.training.b_vector) + np.array([0, 0, 0.2])
    np.testing.assert_allclose(nxt[0].numpy(), expect, atol=1e-12)
