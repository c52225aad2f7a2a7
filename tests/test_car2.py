"""car2: the car with a speed command. The command is the training model's speed, and the
MuJoCo drive reaches command x deployment speed / training speed (the 4.9 -> 5.1 shift)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mjadapt.scenarios import make_deployment_env, training_model
from mjadapt.tasks import load_task
from test_car import fit_circle


@pytest.fixture(scope="module")
def task():
    return load_task("car2")


def test_two_actions_and_drive_gain(task):
    assert tuple(task.episode.action_names) == ("steering", "speed")
    assert task.variant("deploy").deployment.speed / task.training.speed == pytest.approx(5.1 / 4.9)
    assert task.objective.speed_weight > 0 and task.objective.reference_speed == 4.9


def test_training_model_drives_at_the_commanded_speed(task):
    model = training_model(task)
    full = model.initial(2)
    a = torch.tensor([[0.0, 4.0], [0.2, 6.0]], dtype=torch.float64)
    for k in range(100):
        full = model.step(full, a, k, None)
    assert float(full[0, 0]) == pytest.approx(4.0 * 1.0, abs=1e-9)     # straight, 1 s at 4 m/s
    R = task.training.wheelbase / math.tan(0.2)                          # arc length 6 m on radius R
    assert math.atan2(float(full[1, 2]), float(full[1, 3])) == pytest.approx(6.0 / R, abs=1e-9)


@pytest.mark.parametrize("variant, command, phi", [("deploy", 4.5, 0.0), ("deploy", 5.5, 0.2),
                                                    ("nominal", 4.5, -0.2)])
def test_mujoco_speed_follows_the_command_with_the_drive_gain(task, variant, command, phi):
    p = task.variant(variant).deployment
    env = make_deployment_env(task, variant, steps=300)
    ts = env.reset()
    states, speeds = [ts.observation["state"]], []
    with env.noise_free():
        for _ in range(300):
            ts = env.step([phi, command])
            states.append(ts.observation["state"])
            speeds.append(env.physics.speed())
    expected = command * p.speed / task.training.speed
    assert np.mean(speeds[150:]) == pytest.approx(expected, rel=0.03)
    if phi:
        radius, _ = fit_circle(np.array(states)[150:, :2])
        assert radius == pytest.approx(p.wheelbase / math.tan(abs(phi)), rel=0.15)
