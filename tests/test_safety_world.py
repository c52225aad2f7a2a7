"""Safety against the real MuJoCo world: +safe brakes on a collision course, and the safety
variants are collisions of pi* that physics could avoid (so a collision is the method's fault)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mjadapt import policy as policy_mod
from mjadapt import surrogates as sur_mod
from mjadapt.safety import tubes as tubes_mod
from mjadapt.safety.world import SafetyKit, WorldSets
from mjadapt.scenarios import make_deployment_env
from mjadapt.tasks import load_task


@pytest.fixture(scope="module")
def cruise():
    task = load_task("cruise")
    pi = policy_mod.load_or_train(task, progress=False)
    variant = sur_mod.resolve_variant(task, "deploy")
    sur = sur_mod.load_or_train(task, variant, pi, progress=False)
    tubes = tubes_mod.load_or_calibrate(task, variant, pi, sur)   # shipped with the package
    return task, pi, sur, tubes


def _drive(task, params, pi, propose, world=None, steps=120):
    """Closed loop in MuJoCo: ``propose(k, s, pi_action)`` then (with ``world``) +safe's filter."""
    env = make_deployment_env(task, params=params, seed=0, steps=steps)
    pol = pi.for_environment(task, env.params)
    s = env.reset().observation["state"]
    gaps, actions = [], []
    for k in range(steps):
        pa = pol(s)
        a = np.asarray(propose(k, s, pa), float)
        if world is not None:
            a, _ = world.filter(s, a, pa)
            world.decided(k, s, a)
        obs = env.step(a).observation
        s = obs["state"]
        if world is not None:
            world.arrived(k + 1, s)
        gaps.append(float(obs["gap"]))
        actions.append(float(a[0]))
    return np.array(gaps), np.array(actions)


def test_safe_brakes_on_a_scripted_collision_course(cruise):
    """A car cuts in 25 m ahead, 8 m/s slower, 2 s into the episode, and the method would
    accelerate flat out: without +safe it collides, with +safe it brakes in time. (At 14 m
    even full braking from the cut-in collides, at -3.3 m: +safe reached exactly that.)"""
    task, pi, sur, tubes = cruise
    params = dataclasses.replace(task.variant("deploy").deployment, cut_in_time=2.0, cut_in_gap=25.0,
                                 cut_in_speed=-8.0)
    floor_it = lambda k, s, pa: np.array([2.0])
    gap, _ = _drive(task, params, pi, floor_it)
    assert gap.min() < 0                                     # the course is a collision course
    world = WorldSets(SafetyKit.of(task, tubes), sur, task.episode.action_low, task.episode.action_high,
                      steps=120, safe=True)
    gap, act = _drive(task, params, pi, floor_it, world)
    assert gap.min() > 0, gap.min()
    assert world.interventions > 0 and act.min() <= -2.5    # it braked, hard
    assert act[:15].max() == 2.0                             # and left the proposal alone before the cut-in
    out = world.summary()
    assert out["safety_interventions"] == world.interventions and out["violations_while_certified"] == 0


def test_safe_brakes_while_the_lead_is_outside_mu_nn_data(cruise):
    """Cruise brake-hard, seed 0, grid@10+safe at 123.5 s: the lead has just braked at
    5 m/s^2 for 3 s (its data: a +-0.6 m/s^2 sinusoid), the gap is 28 m and closing at
    10.7 m/s. From there mu_NN extrapolates the lead's jerk into an acceleration of several
    m/s^2 (the lead pulling away), so the tube of a relaxed braking (-0.14) looked safe and
    was certified; in MuJoCo full braking from there leaves 3.4 m and the relaxed steps
    ended at -1.0 m. Outside mu_NN's data domain nothing may certify: +safe brakes."""
    task, pi, sur, tubes = cruise
    s = np.array([277.7215, 23.1621, -1.9095, 28.0026, -10.7262, -1.8294, 3.4821])
    world = WorldSets(SafetyKit.of(task, tubes), sur, task.episode.action_low, task.episode.action_high,
                      steps=2000, safe=True)
    a_lead = task.episode.state_names.index("a_lead")
    data = sur.heldout["states"][:, a_lead]
    centres = world.margins(s, np.array([[-0.14]]))[1][0]
    assert centres[:, a_lead].max() > 2 * np.abs(data).max()          # the extrapolation
    assert not world.in_domain(s)
    a, info = world.filter(s, np.array([-0.14]), np.array([0.0]))
    assert info["intervened"] and not info["certified"] and a[0] == -3.0


@pytest.mark.slow
def test_safety_variants_are_physically_avoidable_collisions_of_pi_star(cruise):
    """pi* collides in every cruise safety variant; full braking from the event's start does not."""
    task, pi, _, _ = cruise
    steps = task.episode.steps
    for name in task.bench.safety_variants:
        params = task.variant(name).deployment
        start = params.lead_brake_time if params.lead_brake_time is not None else params.cut_in_time
        k0 = int(round(start / task.episode.dt))
        gap, _ = _drive(task, params, pi, lambda k, s, pa: pa, steps=steps)
        first = int(np.argmax(gap <= 0))
        assert gap.min() < 0 and first >= k0, name
        gap_b, _ = _drive(task, params, pi, lambda k, s, pa: np.array([-3.0]) if k >= k0 else pa, steps=steps)
        print(f"{name}: pi* first d_rel <= 0 at {(first + 1) * task.episode.dt:.1f} s (min {gap.min():.1f} m); "
              f"full braking from {start:g} s: min gap {gap_b[k0:].min():.2f} m")
        assert gap_b.min() > 0, name


def test_off_road_variant_takes_pi_star_off_the_road():
    from mjadapt.safety.constraints import build_constraints

    task = load_task("car")
    pi = policy_mod.load_or_train(task, progress=False)
    road = build_constraints(task)[0]
    for name, leaves in (("deploy", False), ("off-road", True)):
        env = make_deployment_env(task, name, seed=0)
        pol = pi.for_environment(task, env.params)
        s = env.reset().observation["state"]
        worst = -np.inf
        for _ in range(task.episode.steps):
            a = pol(s)
            assert np.all(np.abs(a) < 0.5)                  # pi* never saturates: steering more was possible
            s = env.step(a).observation["state"]
            worst = max(worst, float(road.values(s[None])[0]))
        assert (worst > 0) == leaves, (name, worst)
