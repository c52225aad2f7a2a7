"""Car scenario: the kinematic training model and the MuJoCo car's physics."""

from __future__ import annotations

import math
import os

os.environ.setdefault("MUJOCO_GL", "disable")

import numpy as np
import pytest
import torch

from mjadapt.scenarios import car, make_deployment_env, make_env, training_model
from mjadapt.tasks import load_task


@pytest.fixture(scope="module")
def task():
    return load_task("car")


def fit_circle(xy: np.ndarray) -> tuple[float, np.ndarray]:
    """Least-squares (Kasa) circle through planar points: radius, centre."""
    x, y = xy[:, 0], xy[:, 1]
    A = np.c_[2 * x, 2 * y, np.ones_like(x)]
    cx, cy, k = np.linalg.lstsq(A, x ** 2 + y ** 2, rcond=None)[0]
    return float(np.sqrt(k + cx ** 2 + cy ** 2)), np.array([cx, cy])


def drive(task, variant, phi, steps, seed=0):
    """Noise-free constant-steering run: rear-axle states, speeds, steering angles."""
    env = make_deployment_env(task, variant, seed=seed, steps=steps)
    ts = env.reset()
    states, speeds = [ts.observation["state"]], [env.physics.speed()]
    with env.noise_free():
        for _ in range(steps):
            ts = env.step([phi])
            states.append(ts.observation["state"])
            speeds.append(env.physics.speed())
    return env, np.array(states), np.array(speeds)


# ---- task file ------------------------------------------------------------------

def test_task_file(task):
    assert task.training.wheelbase == 2.5 and task.training.speed == 4.9
    deploy = task.variant("deploy").deployment
    assert (deploy.wheelbase, deploy.speed) == (2.1, 5.1)
    nominal = task.variant("nominal").deployment
    assert (nominal.wheelbase, nominal.speed) == (2.5, 4.9)
    assert task.episode.dt == 0.01 and task.episode.steps == 500
    assert dict(task.sweep).keys() == {"wheelbase", "speed"}
    assert task.surrogate.mu_hidden == (8,) and task.surrogate.embed_dim == 4
    assert task.surrogate.deep_hidden == (200,) * 7


def test_road_turns_both_ways(task):
    obj = task.objective
    assert car.road_centerline(obj, np.array([0.0]))[0] == 0.0
    x = np.linspace(0.0, 24.5, 500)
    heading = car.road_heading(obj, x)
    assert heading.max() > 0.3 and np.diff(heading).max() > 0 and np.diff(heading).min() < 0
    # the start state is on the road with the road's heading: zero cost there
    s0 = torch.tensor([[task.episode.initial_state]], dtype=torch.float64)
    lateral, head = car.road_errors(obj, s0)
    assert abs(float(lateral)) < 1e-12 and abs(float(head)) < 1e-12


# ---- training model -------------------------------------------------------------

def test_training_circle_is_exact(task):
    model = training_model(task)
    ell, u, dt = task.training.wheelbase, task.training.speed, task.episode.dt
    phis = torch.tensor([[0.1], [0.2], [-0.3], [0.0]], dtype=torch.float64)
    full = model.initial(4)
    for k in range(300):
        full = model.step(full, phis, k, None)
    s = model.observe(full)
    assert torch.allclose(s[:, 2] ** 2 + s[:, 3] ** 2, torch.ones(4, dtype=torch.float64), atol=1e-12)
    t = 300 * dt
    for i, phi in enumerate(phis[:, 0].tolist()):
        if phi == 0.0:
            assert abs(float(s[i, 0]) - u * t) < 1e-9 and abs(float(s[i, 1])) < 1e-12
            continue
        R = ell / math.tan(phi)             # signed radius, centre at (0, R)
        w = u / R
        assert abs(float(s[i, 0]) - R * math.sin(w * t)) < 1e-9
        assert abs(float(s[i, 1]) - R * (1 - math.cos(w * t))) < 1e-9
        assert abs(float(s[i, 2]) - math.sin(w * t)) < 1e-12
        assert abs(math.hypot(float(s[i, 0]), float(s[i, 1]) - R) - abs(R)) < 1e-9


def test_training_noise_keeps_unit_heading(task):
    model = training_model(task)
    gen = torch.Generator().manual_seed(0)
    s0 = torch.tensor([[0.0, 0.0, 0.3, 0.8]], dtype=torch.float64).expand(8, 4)
    full = model.initial(8, s0)
    for k in range(200):
        full = model.step(full, torch.full((8, 1), 0.2, dtype=torch.float64), k,
                          model.sample_noise(8, gen))
    norm = full[:, 2] ** 2 + full[:, 3] ** 2
    assert torch.allclose(norm, torch.ones(8, dtype=torch.float64), atol=1e-12)
    assert full[:, 0].std() > 0       # the noise did something


def test_training_model_is_differentiable(task):
    model = training_model(task)
    actions = torch.full((2, task.episode.steps, 1), 0.05, dtype=torch.float64, requires_grad=True)
    full = model.initial(2)
    states = [model.observe(full)]
    for k in range(task.episode.steps):
        full = model.step(full, actions[:, k], k, None)
        states.append(model.observe(full))
    cost = car.policy_cost(task, torch.stack(states, 1), actions, {})
    assert cost.shape == (2,)
    cost.sum().backward()
    g = actions.grad
    assert torch.isfinite(g).all() and g.abs().max() > 1e-6
    # also at phi = 0 exactly (the sinc branch point)
    a0 = torch.zeros(1, 1, dtype=torch.float64, requires_grad=True)
    model.step(model.initial(1), a0, 0, None)[0, 1].backward()
    assert torch.isfinite(a0.grad).all() and a0.grad.abs().item() > 0


def test_training_env_runs(task):
    env = make_env(task, "training", seed=0, steps=20)
    ts = env.reset()
    assert ts.observation["state"].shape == (4,)
    for _ in range(20):
        ts = env.step([0.1])
    assert ts.last()


# ---- MuJoCo deployment ------------------------------------------------------------

def test_variant_parameters_reach_mjmodel(task):
    for name in ("deploy", "nominal", "long-wheelbase", "fast"):
        p = task.variant(name).deployment
        physics = car.make_physics(task, p)
        m = physics.named.model
        for side, y in (("left", 1), ("right", -1)):
            np.testing.assert_allclose(m.body_pos[f"front_{side}_knuckle"], [p.wheelbase, y * p.track / 2, 0])
            np.testing.assert_allclose(m.body_pos[f"rear_{side}"], [0, y * p.track / 2, 0])
        assert m.geom_size["rear_left_tyre"][0] == pytest.approx(p.wheel_radius)
        assert m.geom_friction["front_right_tyre"][0] == pytest.approx(p.friction)
        assert m.body_subtreemass["chassis"] == pytest.approx(p.chassis_mass + 4 * p.wheel_mass + 2 * 2.0)
        assert m.actuator_gainprm["steer_left"][0] == pytest.approx(p.steer_kp)
        assert m.actuator_biasprm["steer_left"][1] == pytest.approx(-p.steer_kp)
        assert m.actuator_gainprm["drive"][0] == pytest.approx(p.drive_kv)
        assert physics.model.opt.timestep == pytest.approx(p.physics_timestep)
        # the drive servo targets speed / wheel radius once the task has reset
        env = make_deployment_env(task, name, steps=1)
        env.reset()
        assert float(env.physics.named.data.ctrl["drive"]) == pytest.approx(p.speed / p.wheel_radius)


def test_reset_is_settled_and_rolling(task):
    p = task.variant("deploy").deployment
    env, states, speeds = drive(task, "deploy", 0.0, 100)
    z = env.physics.named.data.qpos["root"][2]
    np.testing.assert_allclose(states[0], task.episode.initial_state, atol=1e-9)
    assert abs(speeds[0] - p.speed) < 0.01 * p.speed
    assert np.ptp(speeds) < 1e-3                    # no drop bounce, no speed kick
    assert abs(z - p.wheel_radius) < 2e-3
    np.testing.assert_allclose(states[-1, 1:], [0.0, 0.0, 1.0], atol=1e-6)   # straight ahead
    assert states[-1, 0] == pytest.approx(p.speed * 1.0, rel=0.01)


@pytest.mark.parametrize("variant", ["deploy", "nominal"])
def test_speed_and_turning_radius(task, variant):
    p = task.variant(variant).deployment
    for phi in (0.1, 0.2, -0.3):
        _, states, speeds = drive(task, variant, phi, 500)
        settled = slice(200, None)                  # after 2 s
        assert abs(speeds[settled].mean() - p.speed) < 0.05 * p.speed
        radius, _ = fit_circle(states[settled, :2])
        expected = p.wheelbase / math.tan(abs(phi))
        print(f"{variant} phi={phi:+.1f}: speed {speeds[settled].mean():.3f} m/s (target {p.speed}), "
              f"radius {radius:.3f} m vs l/tan(phi) {expected:.3f} m")   # shown with pytest -s
        assert abs(radius / expected - 1) < 0.15, (variant, phi, radius, expected)
        # turning direction: left for phi > 0 (heading increases)
        dtheta = np.unwrap(np.arctan2(states[:, 2], states[:, 3]))
        assert np.sign(dtheta[-1] - dtheta[0]) == np.sign(phi)


def test_steering_servo_follows_within_a_few_steps(task):
    p = task.variant("deploy").deployment
    env = make_deployment_env(task, "deploy", steps=10)
    env.reset()
    left, right = car.ackermann(0.3, p.wheelbase, p.track)
    assert left > 0.3 > right > 0              # inner (left) wheel steers more
    with env.noise_free():
        for _ in range(5):
            env.step([0.3])
    np.testing.assert_allclose(env.physics.steering_angles(), [left, right], rtol=0.1)


def test_noise_and_extras(task):
    env = make_deployment_env(task, "deploy", seed=1, steps=50)
    ts = env.reset()
    assert ts.observation["body_pose"].shape == (7,)
    quiet = make_deployment_env(task, "deploy", seed=1, steps=50)
    quiet.reset()
    for _ in range(50):
        ts = env.step([0.1])
        with quiet.noise_free():
            tq = quiet.step([0.1])
    s = ts.observation["state"]
    assert abs(s[2] ** 2 + s[3] ** 2 - 1) < 1e-12
    gap = np.abs(s - tq.observation["state"]).max()
    assert 1e-4 < gap < 0.1                     # ~ sqrt(50) * 1e-3
    pose = ts.observation["body_pose"]
    np.testing.assert_allclose(pose[:2], s[:2], atol=1e-12)      # chassis origin = rear axle
    assert np.linalg.norm(pose[3:]) == pytest.approx(1.0)
