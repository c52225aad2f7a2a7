"""Cruise (ACC) scenario: logic, physics, variants, agreement, snapshot/restore."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import scipy.linalg
import torch

from mjadapt.scenarios import cruise, make_deployment_env, make_env, training_model
from mjadapt.tasks import load_task

EXTRA_KEYS = {"gap", "safe_gap", "lead_x", "ego_x", "v_lead"}


@pytest.fixture(scope="module")
def task():
    return load_task("cruise")


def _model_with(task, **changes):
    return cruise.TrainingModel(task, dataclasses.replace(task.training, **changes))


# -- task file ------------------------------------------------------------------------------
def test_task_layout(task):
    ep = task.episode
    assert ep.state_names == cruise.STATE_NAMES
    assert "v_err" not in ep.state_names            # a jump of the observation, not a state
    assert cruise.POLICY_OBSERVATION == ("int_v_err", "v_err", "v_ego")   # MathWorks
    assert ep.dt == 0.1 and ep.steps * ep.dt >= 183.0 + 10.0   # past the paper's collision
    assert ep.action_low == (-3.0,) and ep.action_high == (2.0,)
    assert task.policy.hidden == (48, 48, 48) and task.policy.activation == "relu"
    assert {"deploy", "nominal", "setpoint-only"} <= set(task.variant_names)


def test_initial_state_is_consistent_with_the_logic(task):
    int0, v_ego, a_ego, d_rel, v_rel, a_lead, j_lead = task.episode.initial_state
    assert (a_lead, j_lead) == (0.0, 0.0)          # the lead starts coasting, as in MathWorks
    p = task.training
    assert (cruise.EGO_X0, cruise.EGO_X0 + d_rel) == (10.0, 50.0)
    assert (v_ego, v_ego + v_rel, a_ego, int0) == (20.0, 25.0, 0.0, 0.0)
    v_err0 = cruise.speed_error(d_rel, v_ego + v_rel, v_ego, p.v_set, p.d_default, p.t_gap)
    assert v_err0 == pytest.approx(10.0)           # d_rel 40 >= D_safe 38: v_ref = v_set = 30
    # the training model and the MuJoCo nominal variant start in the same state
    m = training_model(task)
    np.testing.assert_allclose(m.observe(m.initial(2))[1].numpy(), task.episode.initial_state)
    obs = make_deployment_env(task, "nominal").reset().observation
    np.testing.assert_allclose(obs["state"], task.episode.initial_state, atol=1e-12)
    # pi* reads the MathWorks observation; the deployment set speed changes its v_err: 34.5 - 20
    s0 = make_deployment_env(task, "deploy").reset().observation["state"]
    for params, v_err in ((task.training, 10.0), (task.variant("deploy").deployment, 14.5)):
        np.testing.assert_allclose(cruise.policy_observation(task, params, s0[None]), [[0.0, v_err, 20.0]])
    np.testing.assert_allclose(m.policy_observation(m.initial(1)).numpy(), [[0.0, 10.0, 20.0]])


# -- the signal-processing logic ------------------------------------------------------------
def test_safe_gap_and_reference_switch_at_the_boundary(task):
    p = task.training
    v_ego = 20.0
    d_safe = cruise.safe_gap(v_ego, p.d_default, p.t_gap)
    assert d_safe == pytest.approx(10.0 + 1.4 * 20.0)
    below = math.nextafter(d_safe, -math.inf)
    for v_lead in (25.0, 33.0):   # lead slower, then faster than v_set = 30
        at = cruise.reference_speed(d_safe, v_lead, v_ego, p.v_set, p.d_default, p.t_gap)
        under = cruise.reference_speed(below, v_lead, v_ego, p.v_set, p.d_default, p.t_gap)
        assert float(at) == p.v_set                     # d_rel == D_safe: not "closer than safe"
        assert float(under) == min(v_lead, p.v_set)     # strictly closer: follow the lead
        t = cruise.reference_speed(torch.tensor([d_safe, below], dtype=torch.float64),
                                   torch.tensor([v_lead, v_lead], dtype=torch.float64),
                                   torch.tensor([v_ego, v_ego], dtype=torch.float64),
                                   p.v_set, p.d_default, p.t_gap)
        assert t.tolist() == [p.v_set, min(v_lead, p.v_set)]
    # the same switch inside pi*'s observation (v_err = v_ref - v_ego), from the full state
    # of the training model and from the task state alike
    m = training_model(task)
    full = torch.tensor([[10.0 + d_safe, 25.0, 0, 10.0, v_ego, 0, 0, 0],
                         [10.0 + d_safe - 1e-9, 25.0, 0, 10.0, v_ego, 0, 0, 0]], dtype=torch.float64)
    assert m.policy_observation(full)[:, 1].tolist() == pytest.approx([10.0, 5.0])
    obs = cruise.policy_observation(task, p, m.observe(full))
    assert obs[:, 1].tolist() == pytest.approx([10.0, 5.0])


# -- training model -------------------------------------------------------------------------
def test_zoh_is_exact():
    for lag in (0.45, 0.5, 0.55):
        A, B = cruise.zoh_matrices(lag, 0.1)
        Ac = np.array([[0, 1, 0, 0], [0, 0, 1, 0], [0, 0, -1 / lag, 1 / lag], [0, 0, 0, 0]])
        E = scipy.linalg.expm(Ac * 0.1)
        np.testing.assert_allclose(A, E[:3, :3], atol=1e-14)
        np.testing.assert_allclose(B, E[:3, 3], atol=1e-14)


def test_gap_constant_when_ego_matches_the_lead(task):
    # (a) lead profile off, both cars at 25 m/s with zero acceleration, ego command 0
    m = _model_with(task, lead_amplitude=0.0)
    s0 = torch.tensor([[0.0, 25.0, 0.0, 40.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    full = m.initial(1, m.full_from_state(s0))
    for k in range(2000):
        full = m.step(full, torch.zeros(1, 1, dtype=torch.float64), k, None)
    assert abs(float(m.extras(full, 2000)["gap"][0]) - 40.0) < 1e-9
    # (b) lead profile on, equal lags: the ego commanded with the lead's own command
    m = training_model(task)
    full = m.initial(1, m.full_from_state(s0))
    for k in range(2000):
        u = cruise.lead_command(torch.tensor(k * m.dt, dtype=torch.float64), m.params)
        full = m.step(full, u.reshape(1, 1), k, None)
    obs = m.observe(full)[0]
    assert abs(float(obs[3]) - 40.0) < 1e-9 and abs(float(obs[4])) < 1e-12
    assert float(full[0, 1]) != pytest.approx(25.0, abs=0.1)  # the lead really moved


def test_training_model_is_differentiable(task):
    m = training_model(task)
    T = 60
    actions = torch.zeros(4, T, 1, dtype=torch.float64, requires_grad=True)
    gen = torch.Generator().manual_seed(0)
    full = m.initial(4)
    states, extras = [m.observe(full)], [m.extras(full, 0)]
    for k in range(T):
        full = m.step(full, actions[:, k], k, m.sample_noise(4, gen))
        states.append(m.observe(full))
        extras.append(m.extras(full, k + 1))
    states = torch.stack(states, 1)
    stacked = {key: torch.stack([e[key] for e in extras], 1) for key in extras[0]}
    assert set(stacked) == EXTRA_KEYS and stacked["gap"].shape == (4, T + 1)
    cost = cruise.policy_cost(task, states, actions, stacked)
    assert cost.shape == (4,)
    cost.sum().backward()
    g = actions.grad
    assert torch.isfinite(g).all() and g.abs().sum() > 0
    # without noise the gradient matches a central finite difference on one action
    a0 = torch.zeros(4, T, 1, dtype=torch.float64, requires_grad=True)
    grad = torch.autograd.grad(_rollout_cost(m, task, a0), a0)[0]
    eps = 1e-6
    bump = torch.zeros_like(a0)
    bump[0, 10, 0] = eps
    with torch.no_grad():
        fd = (_rollout_cost(m, task, a0 + bump) - _rollout_cost(m, task, a0 - bump)) / (2 * eps)
    assert float(grad[0, 10, 0]) == pytest.approx(float(fd), rel=1e-4, abs=1e-8)


def _rollout_cost(m, task, actions):
    f = m.initial(actions.shape[0])
    ss = [m.observe(f)]
    for k in range(actions.shape[1]):
        f = m.step(f, actions[:, k], k, None)
        ss.append(m.observe(f))
    return cruise.policy_cost(task, torch.stack(ss, 1), actions).sum()


def test_policy_cost_penalises_unsafe_gaps(task):
    T = 5
    base = torch.tensor(task.episode.initial_state, dtype=torch.float64).expand(1, T + 1, 7).clone()
    base[..., 1] = task.training.v_set     # v_ego = v_set, no speed error: only the gap terms remain
    base[..., 4] = 0.0                     # and v_lead = v_ego
    actions = torch.zeros(1, T, 1, dtype=torch.float64)
    d_safe = 10.0 + 1.4 * task.training.v_set
    costs = []
    for gap in (d_safe + 5.0, d_safe - 5.0, -1.0):
        s = base.clone()
        s[..., 3] = gap
        costs.append(float(cruise.policy_cost(task, s, actions)))
    assert costs[0] == 0.0 < costs[1] < costs[2]
    obj = task.objective
    assert costs[1] == pytest.approx(obj.safe_gap_weight * 25.0)
    assert costs[2] == pytest.approx(obj.safe_gap_weight * (d_safe + 1) ** 2 + obj.collision_weight)


# -- MuJoCo deployment ----------------------------------------------------------------------
@pytest.mark.parametrize("variant", ["deploy", "nominal"])
def test_mujoco_lag_matches_first_order(task, variant):
    """One control step (0.1 s) from rest with a unit step command: a = 1 - exp(-dt/tau)."""
    params = task.variant(variant).deployment
    env = make_deployment_env(task, variant)
    env.reset()
    phys = env.physics
    n_sub = int(round(task.episode.dt / phys.model.opt.timestep))
    for car, lag in (("lead", params.lead_lag), ("ego", params.ego_lag)):
        act_id = phys.model.actuator(f"{car}_throttle").id
        tau = float(phys.model.actuator_dynprm[act_id, 0])
        assert tau == pytest.approx(lag, abs=0)        # the variant's lag is in the model
        assert float(phys.model.actuator_gainprm[act_id, 0]) == getattr(params, f"{car}_mass")
        with phys.reset_context():
            phys.set_act("lead", 0.0)
            phys.set_act("ego", 0.0)
        phys.data.ctrl[:] = 0.0
        phys.data.ctrl[act_id] = 1.0
        phys.step(n_sub)
        a1 = phys._act(car)
        expected = 1 - math.exp(-task.episode.dt / tau)
        assert a1 == pytest.approx(expected, rel=2e-3)     # Euler filter with 1 ms substeps
        tau_fit = -task.episode.dt / math.log(1 - a1)
        assert tau_fit == pytest.approx(lag, rel=2e-3)
    # the same through the environment: the action reaches the ego's acceleration via its lag
    env.reset()
    with env.noise_free():
        s1 = env.step([2.0]).observation["state"]
    assert s1[2] == pytest.approx(2.0 * (1 - math.exp(-task.episode.dt / params.ego_lag)), rel=2e-3)


def test_variants_really_differ(task):
    dep, nom = task.variant("deploy").deployment, task.variant("nominal").deployment
    assert (dep.v_set, dep.lead_lag, dep.ego_lag) == (34.5, 0.45, 0.55)
    assert (nom.v_set, nom.lead_lag, nom.ego_lag) == (30.0, 0.5, 0.5)
    assert (task.training.v_set, task.training.lead_lag, task.training.ego_lag) == (30.0, 0.5, 0.5)
    so = task.variant("setpoint-only").deployment
    assert (so.v_set, so.lead_lag, so.ego_lag) == (34.5, 0.5, 0.5)
    prm = {}
    for v in ("deploy", "nominal"):
        phys = make_deployment_env(task, v).physics
        prm[v] = phys.model.actuator_dynprm[:, 0].copy()
    assert prm["deploy"].tolist() == [0.45, 0.55] and prm["nominal"].tolist() == [0.5, 0.5]
    assert dict(task.sweep)["v_set"][0] < 34.5 < dict(task.sweep)["v_set"][-1]


def test_nominal_agrees_with_training_open_loop(task):
    """Same commands, 300 steps (30 s), no noise: MuJoCo nominal vs exact ZOH training model.

    Tolerances: 2e-3 on int v_err, v_ego, a_ego, v_rel, a_lead, j_lead; 0.05 m on d_rel
    (measured 5e-4 / 3.5e-4 / 3.5e-4 / 7e-4 / 3.5e-4 and 0.023 m: Euler filter and
    semi-implicit position update with 1 ms substeps).
    """
    m = training_model(task)
    env = make_deployment_env(task, "nominal")
    ts = env.reset()
    full = m.initial(1)
    rng = np.random.RandomState(0)
    commands = np.clip(np.cumsum(rng.randn(300)) * 0.3, -3.0, 2.0)
    err = []
    with env.noise_free():
        for k, u in enumerate(commands):
            ts = env.step([u])
            full = m.step(full, torch.tensor([[u]], dtype=torch.float64), k, None)
            err.append(np.abs(ts.observation["state"] - m.observe(full)[0].numpy()))
            for key, value in m.extras(full, k + 1).items():
                tol = 0.05 if key in ("gap", "lead_x", "ego_x") else 2e-3
                assert abs(float(ts.observation[key]) - float(value[0])) < tol, key
    err = np.max(err, axis=0)
    assert np.all(err[[0, 1, 2, 4, 5, 6]] < 2e-3), err
    assert err[3] < 0.05, err


def test_collision_is_visible_in_both_environments(task):
    """Full throttle: the ego runs into the lead; the gap goes <= 0 (cars pass through, contype 0)."""
    for env_name in ("training", "deployment"):
        env = make_env(task, env_name)
        env.reset()
        gaps = [float(env.step([2.0]).observation["gap"]) for _ in range(300)]
        assert gaps[0] > 0 and min(gaps) <= 0, env_name


def test_lead_braking_event(task):
    params = task.variant("lead-brakes").deployment
    t0 = params.lead_brake_time
    assert float(cruise.lead_command(t0 - 0.1, params)) == pytest.approx(0.6 * math.sin(0.2 * (t0 - 0.1)))
    assert float(cruise.lead_command(t0, params)) == -params.lead_brake_decel
    assert float(cruise.lead_command(t0 + params.lead_brake_duration, params)) == pytest.approx(
        0.6 * math.sin(0.2 * (t0 + params.lead_brake_duration)))
    assert task.variant("deploy").deployment.lead_brake_time is None


def test_the_lead_is_observed_like_a_radar_tracker(task):
    """a_lead and j_lead: the lead's command is a_lead + lag * j_lead in both environments."""
    m = training_model(task)
    full = m.initial(1)
    env = make_deployment_env(task, "nominal")
    env.reset()
    with env.noise_free():
        for k in range(40):
            u = float(cruise.lead_command(torch.tensor(k * m.dt, dtype=torch.float64), m.params))
            full = m.step(full, torch.zeros(1, 1, dtype=torch.float64), k, None)
            s_train = m.observe(full)[0].numpy()
            s_mj = env.step([0.0]).observation["state"]
            for s in (s_train, s_mj):
                assert s[5] + task.training.lead_lag * s[6] == pytest.approx(u, abs=1e-9)
    assert abs(s_train[5]) > 0.1   # the lead really accelerates


# -- why the one-step adapters close the gap (README, cruise) ---------------------------------
@pytest.mark.slow
def test_one_step_objective_sees_the_gap_far_less_than_the_acceleration(task):
    """μ_NN's one-step response to the action, along τ_opt: the ego's lagged acceleration
    moves ≥ 100× more than the gap, so a one-step residual cannot see the gap it closes. And
    the model is right where an H = 1 adapter drives: along `lifted-sdp+cmp`'s first 700
    steps its one-step error stays small in every component (run with -s for the figures)."""
    from mjadapt import policy as policy_mod
    from mjadapt import surrogates as sur_mod
    from mjadapt.adapters import Context
    from mjadapt.episode import run_method
    from mjadapt.methods import parse_spec

    pi = policy_mod.load_or_train(task, progress=False)
    sur = sur_mod.load_or_train(task, "deploy", pi, progress=False)
    net, names = sur.relu_net, cruise.STATE_NAMES
    states, h = pi.tau_opt[100::100], 0.1
    up = net.forward(states, np.full((len(states), 1), h))
    down = net.forward(states, np.full((len(states), 1), -h))
    sens = np.median(np.abs(up - down) / (2 * h), axis=0)
    print("\nmedian |d mu_NN / d a| along tau_opt:", {k: round(float(v), 5) for k, v in zip(names, sens)})
    assert sens[names.index("a_ego")] > 100 * sens[names.index("d_rel")]

    ctx = Context(task=task, policy=pi, surrogates=sur, seed=0)
    tr = run_method(ctx, parse_spec("lifted-sdp+cmp"), make_env(task, "deployment", seed=0, steps=700), 700)
    rms = np.sqrt(np.mean((net.forward(tr.states[:-1], tr.actions) - tr.states[1:]) ** 2, axis=0))
    print("one-step rms error along lifted-sdp+cmp:", {k: round(float(v), 4) for k, v in zip(names, rms)},
          "smallest gap", round(float(tr.extras["gap"].min()), 2))
    assert np.all(rms < 0.1)
