"""Compensation a driver accepts (#31): the path objective, one objective and one action box for
every optimiser and eq. (12), the smooth planners, the declared slew-rate limit and the car's
physical steering-rate limit."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mjadapt import cache
from mjadapt import policy as policy_mod
from mjadapt import surrogates as sur_mod
from mjadapt.adapters import OPTIMISERS, Context, StepInput
from mjadapt.adapters.base import Objective, PathReference, compare_with_policy, step_box
from mjadapt.adapters.planners import colored_noise, rate_space_samples
from mjadapt.episode import run_method
from mjadapt.geometry import Polyline, distance_to_polyline
from mjadapt.methods import Method, default_roster, parse_spec
from mjadapt.scenarios import make_deployment_env, make_env
from mjadapt.scenarios.car import build_model
from mjadapt.schema import TaskError
from mjadapt.surrogates import surrogate_key
from mjadapt.policy import policy_key
from mjadapt.tasks import load_task
from test_adapters import synthetic_context


def _road(n=501, noise=1e-3, seed=0):
    """A tau_opt-like path: the car's road y = 2 (1 - cos(2 pi x / 25)), with position noise."""
    rng = np.random.default_rng(seed)
    x = np.linspace(0.0, 25.0, n)
    pos = np.c_[x, 2 * (1 - np.cos(2 * np.pi * x / 25))] + rng.normal(0, noise, (n, 2))
    theta = np.arctan(2 * (2 * np.pi / 25) * np.sin(2 * np.pi * x / 25))
    return np.c_[pos, np.sin(theta), np.cos(theta)]


# ---- the path objective ------------------------------------------------------------------

@pytest.mark.parametrize("spread, offset", [(0.02, 0.0), (0.05, 0.8), (3.0, 0.0)])
def test_path_distance_equals_a_brute_force_nearest_point(spread, offset):
    tau = _road()
    line = Polyline(tau[:, :2])
    rng = np.random.default_rng(1)
    for centre in (10, 250, 499):      # a batch of candidates near one point, far and near the ends
        pts = tau[centre, :2] + [0.0, offset] + rng.normal(0, spread, (300, 2))
        proj = line.project(pts)
        np.testing.assert_allclose(proj.distance, distance_to_polyline(pts, tau[:, :2]), atol=1e-12)
        np.testing.assert_allclose(np.linalg.norm(pts - proj.nearest, axis=1), proj.distance, atol=1e-12)
        # the arc length is that of the nearest point: start of its segment + the part walked on it
        seg = proj.segment
        walked = np.linalg.norm(proj.nearest - tau[seg, :2], axis=1)
        np.testing.assert_allclose(proj.arc, line.arc[seg] + walked, atol=1e-9)
    # the objective's stage cost: the squared distance when heading and progress weigh nothing
    ref = PathReference(line, tau[:, 2:], (0, 1), (), 0.0)
    states = np.c_[pts, np.zeros((len(pts), 2))]
    cost = ref.terms(1, 1).cost(states, 0)
    np.testing.assert_allclose(cost, distance_to_polyline(pts, tau[:, :2]) ** 2, atol=1e-12)


def test_path_objective_ignores_the_time_index_and_scores_heading_and_progress():
    tau = _road()
    ref = PathReference.of(tau, (0, 1), (2, 3), 0.1)
    terms = ref.terms(101, 1)                      # targets tau_opt(101)
    on_path_ahead = tau[140]                       # on the path, 39 points ahead of tau_opt(101)
    obj_time = Objective(tau[100], tau[101:102])
    obj_path = Objective(tau[100], tau[101:102], path=terms)
    assert obj_time.stage(on_path_ahead[None], 0)[0] > 0.5 ** 2
    lag = ref.line.arc[140] - ref.line.arc[101]
    assert obj_path.stage(on_path_ahead[None], 0)[0] == pytest.approx(0.1 * lag ** 2, rel=1e-6)
    turned = on_path_ahead.copy()
    turned[2:] = [np.sin(np.arctan2(*tau[140, 2:]) + 0.2), np.cos(np.arctan2(*tau[140, 2:]) + 0.2)]
    assert obj_path.stage(turned[None], 0)[0] == pytest.approx(0.1 * lag ** 2 + 2 - 2 * np.cos(0.2),
                                                               rel=1e-3)


def test_the_local_quadratic_model_agrees_with_the_path_cost_near_its_expansion_point():
    tau = _road()
    ref = PathReference.of(tau, (0, 1), (2, 3), 0.1)
    obj = Objective(tau[200], tau[211:212], path=ref.terms(211, 1))
    s0 = tau[205] + [0.0, 0.3, 0.0, 0.0]           # off the path, behind tau_opt(211)
    (target,), (W,) = obj.local_model(s0[None])
    rng = np.random.default_rng(2)
    for d in rng.normal(0, 0.01, (20, 4)):
        s = s0 + d
        model = (s - target) @ W @ (s - target)
        exact = obj.stage(s[None], 0)[0]
        assert model == pytest.approx(exact, rel=0.02, abs=1e-4)
    eig = np.linalg.eigvalsh(W[:2, :2])     # 1 on the normal, w_p on the tangent
    np.testing.assert_allclose(eig, [0.1, 1.0], rtol=1e-9)


def test_tracking_is_a_task_setting_that_names_a_variant_and_retrains_nothing():
    car = load_task("car")
    v = car.derive(None, ["objective.tracking=path"])
    assert v.name == "deploy+tracking=path" and v.physics == "deploy" and v.tracking == "path"
    assert car.variant(v.name) == v
    assert car.with_variant(v).tracking.tracking == "path" and car.tracking.tracking == "time"
    assert policy_key(car.with_variant(v)) == policy_key(car)
    assert surrogate_key(car, v) == surrogate_key(car, "deploy")
    assert sur_mod.data.resolve_variant(car, v).name == "deploy"       # deploy's surrogates
    both = car.derive(None, ["deployment.wheelbase=1.9", "objective.tracking=path"])
    assert both.name == "deploy+tracking=path+wheelbase=1.9" and both.physics == "deploy+wheelbase=1.9"
    for bad, says in (("cruise", "has no path to follow"), ("linear-car", "has no path to follow")):
        with pytest.raises(TaskError, match=says):
            load_task(bad).derive(None, ["objective.tracking=path"])
    with pytest.raises(TaskError, match="objective.tracking = 'road': must be one of 'time', 'path'"):
        car.derive(None, ["objective.tracking=road"])
    box = car.derive(None, ["adapter.action_box=full"])           # the other box: a run setting too
    assert box.name == "deploy+action_box=full" and box.physics == "deploy"
    assert car.with_variant(box).adapter.action_box == "full"
    with pytest.raises(TaskError, match="action_box = 0.9"):
        car.derive(None, ["adapter.action_box=0.9"])
    with pytest.raises(TaskError, match="only deployment parameters"):
        car.derive(None, ["adapter.pso_particles=3"])


def test_a_path_task_file_is_validated_at_load(tmp_path):
    text = (load_task("cruise").path).read_text().replace("[objective]", '[objective]\ntracking = "path"', 1)
    (tmp_path / "cruise.toml").write_text(text)
    with pytest.raises(TaskError) as err:
        load_task(tmp_path / "cruise.toml")
    assert "tracking = 'path'" in str(err.value) and "\n" not in str(err.value)


# ---- one objective: eq. (12) with the rate term ---------------------------------------------

def test_eq12_scores_with_the_optimisers_own_rate_term():
    """The candidate tracks better one step ahead but jumps far from a_{t-1}; pi* stays there.
    With the rate term eq. (12) keeps pi*; without it (the paper's score) the candidate."""
    kept = []
    for seed in range(6):
        ctx, step, a_star = synthetic_context(1, seed)
        prev = -np.sign(a_star) * 0.9
        step = dataclasses.replace(step, policy_action=prev, prev_action=prev)
        residual = lambda a: float(np.sum((ctx.surrogates.deep(step.state[None], a[None])[0] - step.target) ** 2))
        if not residual(a_star) < residual(prev) - 1e-3:
            continue
        # a rate weight at which the jump costs twice what it gains in tracking
        w = 2 * (residual(prev) - residual(a_star)) / float(np.sum((a_star - prev) ** 2))
        heavy = Objective(step.state, step.target[None], prev, rate_weight=w)
        a, used = compare_with_policy(ctx, step, a_star, heavy)
        plain, used_plain = compare_with_policy(ctx, step, a_star)
        assert used_plain and not used and np.array_equal(a, prev)
        kept.append(seed)
        # and through Method.act: +cmp of an optimiser with a heavy rate weight keeps pi* here
        task = dataclasses.replace(ctx.task, adapter=dataclasses.replace(ctx.task.adapter,
                                                                         action_rate_weight=w))
        d = Method(dataclasses.replace(ctx, task=task), parse_spec("grid+cmp")).act(step)
        assert abs(d.action[0] - prev[0]) < abs(a_star[0] - prev[0])
    assert kept


# ---- one action box --------------------------------------------------------------------------

def test_step_box_is_the_action_box_intersected_with_the_slew_rate_box():
    ctx, step, _ = synthetic_context(1, 0)           # bounds [-1, 1], dt = 0.1 (linear car)
    full = step_box(ctx, step)
    assert full.low[0] == -1 and full.high[0] == 1 and full.rate is None
    task = dataclasses.replace(ctx.task, adapter=dataclasses.replace(ctx.task.adapter, action_box=0.1),
                               episode=dataclasses.replace(ctx.task.episode, action_rate_limit=(0.5,)))
    c2 = dataclasses.replace(ctx, task=task)
    near = step_box(c2, dataclasses.replace(step, policy_action=np.array([0.95]), prev_action=np.array([0.97])))
    np.testing.assert_allclose([near.plan_low[0], near.plan_high[0]], [0.6, 1.0])   # shifted inside
    np.testing.assert_allclose([near.low[0], near.high[0]], [0.92, 1.0])            # prev +- 0.05
    far = step_box(c2, dataclasses.replace(step, policy_action=np.array([0.0]), prev_action=np.array([0.9])))
    np.testing.assert_allclose([far.low[0], far.high[0]], [0.85, 0.95])   # the physical limit wins
    plans = far.clip_plans(np.array([[[0.0], [1.0], [-1.0]]]))     # each step within 0.05 of the last
    np.testing.assert_allclose(plans[0, :, 0], [0.85, 0.8, 0.75])


@pytest.mark.slow
def test_the_slew_rate_limit_is_honoured_by_every_optimiser():
    """A declared [episode] action_rate_limit: every optimiser's applied actions change by at
    most r dt per step (the real car task, its shipped pi* and surrogates, a few steps each)."""
    shipped = load_task("car")
    limit = 2.0                                         # rad/s: 0.02 rad per 0.01 s step
    # pi* and the surrogates of the task as shipped (a declared limit changes the task's
    # fingerprint, and loading with it would train both anew: minutes)
    pi = policy_mod.load_or_train(shipped, progress=False)
    sur = sur_mod.load_or_train(shipped, "deploy", pi, progress=False)
    task = dataclasses.replace(shipped, episode=dataclasses.replace(shipped.episode, action_rate_limit=(limit,)))
    ctx = Context(task=task, policy=pi, surrogates=sur, seed=0)
    specs = [f"{o}+cmp" if o not in ("none",) else o for o in OPTIMISERS] + \
        ["grid@3", "lifted-sdp@3", "cem@3", "icem@3", "smppi@3", "mppi@3", "sim-oracle@3"]
    for text in specs:
        spec = parse_spec(text)
        trace = run_method(ctx, spec, make_env(task, "deployment", "deploy", seed=0, steps=6), 6)
        steps = np.abs(np.diff(trace.actions[:, 0]))
        if text == "none":
            continue
        assert steps.max() <= limit * task.episode.dt + 1e-9, (text, steps.max())
        assert trace.fallbacks == 0 or text.startswith("paper-sdp"), text


# ---- smooth planners -------------------------------------------------------------------------

def _mean_squared_difference(x: np.ndarray) -> float:
    return float(np.mean(np.diff(x, axis=1) ** 2))


@pytest.mark.parametrize("H", [10, 30])
def test_smooth_planners_sample_smoother_sequences_than_white_noise_at_equal_variance(H):
    rng = np.random.default_rng(0)
    white = rng.standard_normal((4000, H))
    coloured = colored_noise(2.0, (4000, H), rng)
    rates = rate_space_samples(np.zeros(1), np.zeros((H, 1)), 1.0, rng, 4000, lambda p: p)[..., 0]
    assert np.var(colored_noise(0.0, (4000, H), rng)) == pytest.approx(1.0, rel=0.1)   # unit variance
    for smooth in (coloured, rates[1:]):
        scaled = white * np.sqrt(np.var(smooth) / np.var(white))    # equal variance
        assert _mean_squared_difference(smooth) < 0.5 * _mean_squared_difference(scaled)


def test_smooth_planners_are_registered_in_the_default_roster_with_cems_and_mppis_budget():
    roster = default_roster(load_task("car"))
    for name in ("icem", "smppi"):
        assert name in OPTIMISERS and {f"{name}@10", f"{name}@10+cmp"} <= set(roster)
    ctx, step, _ = synthetic_context(1, 0)
    step = dataclasses.replace(step, future=np.tile(step.target, (4, 1)))
    spec = ctx.task.adapter
    for name, budget in (("icem", spec.cem_population * spec.cem_iterations),
                         ("smppi", spec.mppi_samples * spec.mppi_iterations + 1)):
        d = Method(ctx, parse_spec(f"{name}@4")).act(step)
        assert d.info["evaluations"] <= budget and np.all(np.abs(d.action) <= 1)


# ---- the physical steering-rate limit ---------------------------------------------------------

def _steer(task, params, steps=120):
    env = make_deployment_env(task, seed=0, steps=steps, params=params)
    env.reset()
    angles, states = [], []
    for k in range(steps):
        ts = env.step(np.array([0.45 if (k // 30) % 2 == 0 else -0.45]))   # bang-bang steering
        angles.append(env.physics.steering_angles())
        states.append(ts.observation["state"])
    return np.array(angles), np.array(states)


def test_the_slew_limited_car_steers_no_faster_than_its_rack_in_mujoco():
    task = load_task("car")
    limited = task.variant("slew-limited").deployment
    r = limited.steer_rate_limit
    angles, _ = _steer(task, dataclasses.replace(limited, noise_std=0.0))
    rate = np.abs(np.diff(angles, axis=0)) / task.episode.dt
    assert rate.max() <= 1.05 * r                      # the wheels' angles, measured in MuJoCo
    assert rate.max() >= 0.9 * r                       # and the limit binds under bang-bang steering
    free, _ = _steer(task, dataclasses.replace(limited, steer_rate_limit=0.0, noise_std=0.0))
    assert (np.abs(np.diff(free, axis=0)) / task.episode.dt).max() > 10 * r


def test_without_a_limit_the_car_model_is_unchanged():
    task = load_task("car")
    deploy = task.variant("deploy").deployment
    xml = build_model(task, deploy).to_xml_string()
    assert "dyntype" not in xml and xml.count("<position") == 2
    # the new (default-off) parameter leaves the keys of the shipped artifacts as they were
    assert cache.load(cache.shipped_path("surrogates", "car", "deploy"), surrogate_key(task, "deploy"))
    assert 'dyntype="integrator"' in build_model(task, task.variant("slew-limited").deployment).to_xml_string()


# ---- the convex programs: the weighted residual and the per-step box --------------------------

def test_the_lifted_programs_minimise_the_weighted_residual_in_the_steps_box():
    """cvxpy (compiled, the weight and the box as parameters) and direct programs agree on the
    weighted residual's relaxation; the action lies in the step's box; W = I is the plain program."""
    from mjadapt.sdp.lifted import LiftedSDP
    from mjadapt.sdp.network import random_relu_net

    rng = np.random.default_rng(3)
    net = random_relu_net(rng, (5, 8, 4), n_state=4, scale=0.6)
    ref = LiftedSDP(net, [-1.0], [1.0], state_mode="observed")
    fast = LiftedSDP(net, [-1.0], [1.0], state_mode="observed", direct=True, symbolic=False)
    for k in range(3):
        s = rng.normal(size=4)
        target = net.forward(s[None], rng.uniform(-1, 1, (1, 1)))[0] + 0.05 * rng.normal(size=4)
        L = rng.normal(size=(4, 4))
        W = L @ L.T / 4
        box = (np.array([-0.3 + 0.2 * k]), np.array([0.1 + 0.2 * k]))
        a = ref.solve(s, None, 1.0, target, weight=W, box=box)
        b = fast.solve(s, None, 1.0, target, weight=W, box=box)
        assert a.ok and b.ok
        np.testing.assert_allclose(b.extra["relaxed_objective"], a.extra["relaxed_objective"], rtol=1e-5, atol=1e-7)
        for res in (a, b):
            assert box[0][0] - 1e-9 <= res.action[0] <= box[1][0] + 1e-9
            r = net.forward(s[None], res.action[None])[0] - target
            assert res.extra["relaxed_objective"] <= r @ W @ r + 1e-6       # a lower bound
        plain, unit = ref.solve(s, None, 1.0, target), ref.solve(s, None, 1.0, target, weight=np.eye(4))
        np.testing.assert_allclose(unit.extra["relaxed_objective"], plain.extra["relaxed_objective"],
                                   rtol=1e-5, atol=1e-7)
