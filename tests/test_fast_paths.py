"""Fast paths must give the slow paths' results: numpy forwards of the small nets, the direct
Clarabel path, batched mujoco.rollout oracles. Each is checked against the slow path."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "disable")

import numpy as np
import pytest
import torch

from mjadapt import policy as policy_mod
from mjadapt import surrogates as sur_mod
from mjadapt.tasks import load_task


@pytest.fixture(scope="module", params=["car", "cruise"])
def shipped(request):
    """The shipped surrogates (car has the embedder; cruise has none)."""
    task = load_task(request.param)
    pol = policy_mod.load_or_train(task, progress=False)
    return task, sur_mod.load_or_train(task, task.variant(None).name, pol, progress=False)


def _inputs(task, sur, n=64, seed=0):
    rng = np.random.default_rng(seed)
    lo = np.asarray(sur.report["data"]["state_low"])
    hi = np.asarray(sur.report["data"]["state_high"])
    s = rng.uniform(lo, hi, size=(n, len(lo)))
    a = rng.uniform(task.episode.action_low, task.episode.action_high, size=(n, len(task.episode.action_low)))
    return s, a


def test_numpy_forwards_equal_torch(shipped):
    task, sur = shipped
    s, a = _inputs(task, sur)
    ts, ta = torch.as_tensor(s), torch.as_tensor(a)
    with torch.no_grad():
        ref_mu = sur.mu_model(ts, ta).numpy()
        ref_sigma = sur.sigma_model(ts, ta).numpy()
        ref_deep = sur.deep_model(ts, ta).numpy()
        ref_embed = sur.mu_model.embed(ts).numpy()
    scale = np.abs(ref_mu).max() + 1.0
    assert np.max(np.abs(sur.mu(s, a) - ref_mu)) < 1e-10 * scale
    assert np.max(np.abs(sur.embed(s) - ref_embed)) < 1e-10 * scale
    assert np.max(np.abs(sur.sigma(s, a) - ref_sigma)) < 1e-10 * np.abs(ref_sigma).max()
    # the deep net's MLP runs in float32 (as in torch): equal up to float32 rounding of the
    # normalised change, i.e. relative 1e-5 of the per-step change d_std
    d_std = sur.deep_model.d_std.numpy()
    assert np.all(np.abs(sur.deep(s, a) - ref_deep) <= 1e-5 * d_std + 1e-12 * np.abs(ref_deep))
    # unbatched calls give the unbatched row
    assert np.array_equal(sur.mu(s[3], a[3]), sur.mu(s[3:4], a[3:4])[0])
    assert sur.sigma(s[0], a[0]).shape == (len(s[0]), len(s[0]))


def test_numpy_forwards_follow_in_place_updates(shipped):
    """The numpy views share the modules' storage: an in-place update (e.g. a calibration of
    Sigma_NN's scale) is seen at once; a replaced tensor after refresh()."""
    task, sur = shipped
    s, a = _inputs(task, sur, n=4)
    before = sur.sigma(s, a)
    scale = sur.sigma_model.scale
    old = scale.clone()
    try:
        with torch.no_grad():
            scale.mul_(2.0)
        floor = sur.sigma_model.var_floor.numpy()
        eye = np.eye(before.shape[-1])
        assert np.allclose(sur.sigma(s, a) - floor * eye, 4 * (before - floor * eye), rtol=1e-12, atol=0)
    finally:
        with torch.no_grad():
            scale.copy_(old)
    sur.refresh()
    assert np.array_equal(sur.sigma(s, a), before)


@pytest.mark.parametrize("task_id", ["car", "cruise", "linear-car"])
def test_rollout_matches_stepping_the_env(task_id):
    """mjadapt.rollout through mujoco.rollout == stepping the env one by one with noise off
    (substeps, clipping, the cruise lead command and ∫v_err included); the env is untouched."""
    from mjadapt.rollout import Rollout
    from mjadapt.scenarios import make_deployment_env

    task = load_task(task_id)
    env = make_deployment_env(task, seed=0, steps=50)
    env.reset()
    rng = np.random.default_rng(1)
    lo, hi = np.asarray(task.episode.action_low), np.asarray(task.episode.action_high)
    for _ in range(5):
        env.step(rng.uniform(lo, hi))  # with process noise: a generic mid-episode state
    B, H = 5, 3
    acts = rng.uniform(lo, hi, size=(B, H, len(lo)))
    acts[0, 0] = 2 * hi - lo  # out of the box: clipped as env.step clips it
    state, k = env.physics.get_state().copy(), env.task.k
    ro = Rollout(env, threads=2)
    try:
        out = ro.next_states(acts)
        last = ro.next_states(acts, steps=[H - 1])
    finally:
        ro.close()
    assert np.array_equal(env.physics.get_state(), state) and env.task.k == k
    snap, warm = env.snapshot(), env.physics.data.qacc_warmstart.copy()
    ref = np.empty_like(out)
    with env.noise_free():
        for b in range(B):
            env.restore(snap)
            env.physics.data.qacc_warmstart[:] = warm  # the same constraint warm start per candidate
            for j in range(H):
                ref[b, j] = env.step(acts[b, j]).observation["state"]
    assert np.allclose(out, ref, rtol=0, atol=1e-12 * (1 + np.abs(ref).max()))
    assert np.array_equal(last[:, H - 1], out[:, H - 1]) and np.isnan(last[:, : H - 1]).all()


@pytest.fixture(scope="module")
def programs():
    """The three program kinds on a random net with unstable neurons, solved once each."""
    from mjadapt.sdp.certificate import ReachCertifier
    from mjadapt.sdp.lifted import LiftedSDP
    from mjadapt.sdp.network import random_relu_net
    from mjadapt.sdp.quadratic import chi2_radius
    from mjadapt.sdp.theorem1 import PaperSDP

    rng = np.random.default_rng(3)
    net = random_relu_net(rng, (5, 8, 8, 4), 4)
    mean, cov, rho = rng.normal(size=4), 0.05 ** 2 * np.eye(4), chi2_radius(0.95, 4)
    a = np.array([0.2])
    target = net.forward(mean[None], a[None])[0] + 0.01
    low, high = -np.ones(1), np.ones(1)
    # the cvxpy-compiled programs (direct=False): the reference paths these tests check
    cert, paper = ReachCertifier(net, direct=False), PaperSDP(net, low, high, flat_reg=1e-4, direct=False)
    lifted_set, lifted = LiftedSDP(net, low, high, state_mode="set"), LiftedSDP(net, low, high)
    out = []
    for obj, call in [(cert, lambda: cert.certify(mean, cov, rho, a, target)),
                      (paper, lambda: paper.solve(mean, cov, rho, target)),
                      (lifted_set, lambda: lifted_set.solve(mean, cov, rho, target)),
                      (lifted, lambda: lifted.solve(mean, None, rho, target, anchor=a, trust_weight=0.1))]:
        res = call()
        assert res.ok, res.reason
        out.append((obj.last, res))
    return out


def test_direct_cone_data_equals_cvxpy(programs):
    """ConeData's fixed-pattern (q, A, b) equals cvxpy's apply_parameters on the same values."""
    for prog, _ in programs:
        comp = prog.compiled
        assert comp.fast and comp._direct is not None
        q1, A1, b1 = comp._direct.data()
        q0, A0, b0 = comp.cvxpy_data()
        assert q1.shape == q0.shape and A1.shape == A0.shape and b1.shape == b0.shape
        assert np.max(np.abs(q1 - q0)) <= 1e-12 * (1 + np.abs(q0).max())
        assert abs(A1 - A0).max() <= 1e-12 * (1 + abs(A0).max())
        assert np.max(np.abs(b1 - b0)) <= 1e-12 * (1 + np.abs(b0).max())


def test_direct_path_solution_equals_problem_solve(programs):
    """The direct Clarabel path returns the solution cvxpy's problem.solve returns."""
    import cvxpy as cp

    for prog, _ in programs:
        comp = prog.compiled
        assert comp.run(None).ok
        direct = {v.id: np.array(v.value) for v in comp.problem.variables()}
        obj_direct = comp.problem.objective.value
        comp.problem.solve(solver=cp.CLARABEL)
        assert comp.problem.status == cp.OPTIMAL
        assert abs(comp.problem.value - obj_direct) <= 1e-6 * (1 + abs(obj_direct))
        for v in comp.problem.variables():
            ref = np.asarray(v.value)
            assert np.allclose(direct[v.id], ref, rtol=1e-5, atol=1e-6 * (1 + np.abs(ref).max()))


def test_sim_oracle_rollout_costs_equal_stepping():
    """The sim-oracle's batched costs equal the old stepping path's on the same candidates."""
    from mjadapt.adapters.base import Objective
    from mjadapt.adapters.sim_oracle import stepping_cost
    from mjadapt.rollout import Rollout
    from mjadapt.scenarios import make_deployment_env

    task = load_task("car")
    env = make_deployment_env(task, seed=0, steps=50)
    env.reset()
    for _ in range(3):
        env.step(np.array([0.1]))
    H = 4
    obj = Objective(np.zeros(4), np.zeros((H, 4)) + [0.5, 0.1, 0.0, 1.0],
                    prev_action=np.array([0.05]), rate_weight=0.3)
    cands = np.linspace(task.episode.action_low, task.episode.action_high, 7)
    ro = Rollout(env, threads=1)
    try:
        warm = env.physics.data.qacc_warmstart.copy()
        fast = obj.terminal(ro.next_states(np.repeat(cands[:, None], H, 1), steps=[H - 1])[:, -1], cands)
    finally:
        ro.close()
    slow = np.empty(len(cands))
    for i, a in enumerate(cands):  # one candidate per call: the same warm start as the rollout
        env.physics.data.qacc_warmstart[:] = warm
        slow[i] = stepping_cost(env, obj, 4)(a[None])[0]
    assert np.allclose(fast, slow, rtol=1e-12, atol=1e-14)


def test_fast_parameters_keep_the_checks_that_matter(programs):
    """After compilation the programs' parameters take values cheaply but still refuse a wrong
    shape or a negative value for a nonneg parameter; the values reach the cone data."""
    from mjadapt.sdp.solve import _FastParameter

    prog = programs[-1][0]
    params = prog.problem.parameters()
    assert params and all(isinstance(p, _FastParameter) for p in params)
    nonneg = next(p for p in params if p.attributes["nonneg"])
    with pytest.raises(ValueError):
        nonneg.value = -1.0
    shaped = next(p for p in params if p.ndim == 2)
    with pytest.raises(ValueError):
        shaped.value = np.zeros((shaped.shape[0] + 1, shaped.shape[1]))
    old = nonneg.value
    nonneg.value = 2.0 * float(old) + 1.0
    q1, A1, b1 = prog.compiled._direct.data()
    q0, A0, b0 = prog.compiled.cvxpy_data()
    assert np.allclose(q1, q0) and abs(A1 - A0).max() < 1e-12 and np.allclose(b1, b0)
    nonneg.value = old


def test_profile_times_the_components_and_unwraps():
    """mjadapt.profile: one short run, components timed, the wrappers removed afterwards."""
    from mjadapt import profile
    from mjadapt.sdp import solve

    before = solve.Compiled._solve
    rows = profile.profile_run("linear-car", ["grid"], 4)
    table = rows["grid"]["table"]
    assert table["certificate total (Lemma 2)"][1] == 1.0  # one certificate per step
    assert table["Clarabel (setup + solve)"][0] > 0 and table["surrogate mu"][1] >= 1
    assert solve.Compiled._solve is before
    text = profile.markdown("linear-car", 4, rows, "cmd")
    assert "| Clarabel (setup + solve) |" in text


def test_rollout_refuses_controls_that_read_the_state():
    """Precomputed controls would be wrong for an inner feedback loop: Rollout says so, and the
    sim-oracle then steps the env instead."""
    from mjadapt.adapters.sim_oracle import SimOracleAdapter
    from mjadapt.rollout import Rollout
    from mjadapt.scenarios import make_deployment_env

    task = load_task("linear-car")
    env = make_deployment_env(task, seed=0, steps=20)
    env.reset()
    env.step(np.array([1.0]))
    Rollout(env, threads=1).close()  # the shipped task: accepted
    env.task.apply_action = lambda action, physics: physics.data.ctrl.__setitem__(
        0, action[0] - physics.data.qvel[0])
    with pytest.raises(ValueError, match="reads the MuJoCo state"):
        Rollout(env, threads=1)
    oracle = SimOracleAdapter.__new__(SimOracleAdapter)
    assert oracle._rollout(env) is None and oracle._rollout(env) is None


def test_rollouts_refuse_controls_they_cannot_precompute(monkeypatch):
    """Batched rollouts precompute each candidate's controls: a task whose controls read the
    MuJoCo state (the slew-limited rack writes rates from the servos' state) is refused, and a
    declaration of step-independent controls is checked (the state is restored either way)."""
    from mjadapt.rollout import Rollout, StateDependentControls
    from mjadapt.scenarios import make_env

    task = load_task("car")
    env = make_env(task, "deployment", "slew-limited", seed=0, steps=5)
    env.reset()
    with pytest.raises(StateDependentControls):
        Rollout(env, threads=1)
    env = make_env(task, "deployment", "deploy", seed=0, steps=5)
    env.reset()
    before = dict(vars(env.task))
    ro = Rollout(env, threads=1)   # the deploy car's servo targets depend on the action alone
    try:
        assert ro.step_dependent is False and not ro._controls_read_step(env.task)
    finally:
        ro.close()
    assert vars(env.task).keys() == before.keys()
    env.task.step_dependent_controls = False   # a false declaration on a step-dependent task
    original = type(env.task).before_step

    def by_step(self, action, physics):
        original(self, action, physics)
        physics.data.ctrl[0] = float(getattr(self, "k", 0))   # controls that change with the step
    monkeypatch.setattr(type(env.task), "before_step", by_step)
    with pytest.raises(ValueError, match="step_dependent_controls = False"):
        Rollout(env, threads=1)


def test_sim_oracle_decision_is_the_same_on_any_thread_count_and_the_reference_path():
    """The oracle's whole car search (the grid and both refinements, H = 10) picks the same action
    bit for bit on a two-thread rollout, a one-thread rollout and the reference path (every mesh
    point rolled out, no memo, the controls written per step): thread scheduling and the
    shortcuts only change the time."""
    from mjadapt.adapters.base import Objective, StepInput
    from mjadapt.adapters.search import grid_search
    from mjadapt.adapters.sim_oracle import SimOracleAdapter
    from mjadapt.rollout import Rollout
    from mjadapt.scenarios import make_deployment_env

    task = load_task("car")
    env = make_deployment_env(task, seed=0, steps=50)
    env.reset()
    for a in (0.1, 0.2, -0.05):
        env.step(np.array([a]))          # with process noise: a generic mid-course state
    H = 10
    obj = Objective(np.zeros(4), np.zeros((H, 4)) + [0.6, 0.15, 0.3, 0.95],
                    prev_action=np.array([-0.05]), rate_weight=0.3)
    step = StepInput(k=3, state=env.task.state(env.physics), policy_action=np.array([0.0]),
                     target=obj.targets[0], state_set=None, env=env)
    points = max(11, task.adapter.grid_points // 5)
    box = (np.asarray(task.episode.action_low, float), np.asarray(task.episode.action_high, float))
    before = env.physics.get_state().copy()
    results = {}
    for name, threads, reference in (("two", 2, False), ("one", 1, False), ("reference", 1, True)):
        oracle = SimOracleAdapter.__new__(SimOracleAdapter)
        oracle._ro, oracle._ro_env = Rollout(env, threads=threads), env
        try:
            if reference:
                oracle._ro.step_dependent = True   # controls written per candidate and step
            cost = oracle.cost(step, obj)
            cost = cost.__wrapped__ if reference else cost
            results[name] = grid_search(cost, *box, points, refine_rounds=2, refine_points=7,
                                        max_points=2_000)
        finally:
            oracle._ro.close()
    assert np.array_equal(env.physics.get_state(), before)   # the live env untouched
    ref = results["reference"]
    assert ref.evaluations == points + 14 and np.isfinite(ref.cost)
    for name in ("two", "one"):
        assert np.array_equal(results[name].action, ref.action), name
        assert results[name].cost == ref.cost, name
