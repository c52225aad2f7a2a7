"""Online surrogates (``~online``): the update recovers from a known parameter jump, never
makes a certificate unsound, keeps mu_NN's ReLU structure exact, and is deterministic; the
spec grammar; scheduled parameter changes reach the MuJoCo physics at the stated step."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from mjadapt.episode.metrics import RECOVERY_FACTOR, model_metrics
from mjadapt.episode.records import Trace
from mjadapt.methods import ONLINE_ROSTER, default_roster, parse_spec
from mjadapt.schema import TaskError
from mjadapt.sdp.certificate import ReachCertifier
from mjadapt.sdp.ellipsoids import ellipsoid_form, sample_ellipsoid
from mjadapt.sdp.lifted import LiftedSDP
from mjadapt.sdp.network import random_relu_net
from mjadapt.surrogates.model import Surrogates
from mjadapt.surrogates.nets import build_models
from mjadapt.surrogates.online import ForgettingLeastSquares, OnlineSurrogates
from mjadapt.tasks import AdapterSpec

# The paper's linear car (position, velocity, acceleration; t_s = 0.1 s) before and after its
# actuator lag jumps from 0.5 s to 0.3 s (exact zero-order hold of 1/(tau s + 1), two integrators).
def _zoh(lag: float, dt: float = 0.1):
    e = np.exp(-dt / lag)
    a13, a23 = lag * (dt - lag * (1 - e)), lag * (1 - e)
    return np.array([[1, dt, a13], [0, 1, a23], [0, 0, e]]), np.array([dt * dt / 2 - a13, dt - a23, 1 - e])


BEFORE, AFTER = _zoh(0.5), _zoh(0.3)
NOISE = 0.01
JUMP = 300
#: Steps after the jump within which the online mu_NN's one-step error must be back within
#: RECOVERY_FACTOR of the refitted model's (measured: 45 steps with forgetting 0.95: the old data
#: must fade below the noise, 0.95^n x jump <= noise).
RECOVERY_WITHIN = 60


def _stream(n: int, seed: int, jump: int | None = JUMP):
    """(s_t, a_t, s_{t+1}) of the linear system under a random input, its matrices jumping at ``jump``."""
    rng = np.random.default_rng(seed)
    s, out = np.zeros(3), []
    for t in range(n):
        A, B = AFTER if jump is not None and t >= jump else BEFORE
        a = rng.uniform(-3, 3, size=1)
        s1 = A @ s + B * a[0] + NOISE * rng.standard_normal(3)
        out.append((s, a, s1))
        s = s1 if np.abs(s1).max() < 50 else np.zeros(3)   # keep the position in range
    return out


def _linear_surrogates(seed: int = 0) -> Surrogates:
    """Surrogates of the linear system before the jump: mu_NN's skip and mu*_NN's linear part are
    the exact pre-jump map, their ReLU / tanh layers random with a zero last layer (a small net
    that has learned the nominal system), Sigma_NN the process noise."""
    torch.manual_seed(seed)
    arch = {"n": 3, "m": 1, "mu_hidden": [6], "embed_dim": 0, "embed_hidden": [4], "skip": True,
            "deep_hidden": [8, 8], "sigma_hidden": [4]}
    mu, deep, sigma = build_models(arch)
    AB = np.hstack([BEFORE[0], BEFORE[1][:, None]])
    with torch.no_grad():
        mu.skip.weight.copy_(torch.as_tensor(AB))
        mu.out.weight.zero_(), mu.out.bias.zero_()
        mu.pass_offset.fill_(-100.0)
        deep.linear[:-1] = torch.as_tensor((AB - np.hstack([np.eye(3), np.zeros((3, 1))])).T)
        deep.net[-1].weight.zero_(), deep.net[-1].bias.zero_()
        sigma.scale.fill_(NOISE)
    data = _stream(2000, seed + 100, jump=None)
    heldout = {k: np.array([d[i] for d in data]) for i, k in enumerate(("states", "actions", "next_states"))}
    report = {"calibration": {"probability": 0.9, "kappa": 1.0, "dimension_scale": [1.0, 1.0, 1.0]}}
    return Surrogates("linear", "nominal", "", mu, deep, sigma, report=report, heldout=heldout)


SETTINGS = AdapterSpec(online_forgetting=0.95, online_prior_samples=2.0)


def test_rls_matches_batch_least_squares_with_forgetting_and_prior():
    rng = np.random.default_rng(1)
    F, k, lam = 5, 2, 0.9
    R0 = 3.0 * np.eye(F)
    ls = ForgettingLeastSquares(R0, k, lam)
    phis, rs = rng.normal(size=(40, F)), rng.normal(size=(40, k))
    for phi, r in zip(phis, rs):
        ls.update(phi, r)
    w = lam ** np.arange(39, -1, -1)
    batch = np.linalg.solve((phis * w[:, None]).T @ phis + R0, (phis * w[:, None]).T @ rs)
    assert np.allclose(ls.D, batch, atol=1e-10)


def test_online_model_recovers_from_a_parameter_jump():
    """The known jump: the online mu_NN's one-step error comes back within RECOVERY_FACTOR of
    the refitted model's (least squares on post-jump data) within RECOVERY_WITHIN steps, and the
    nominal mu_NN it started from stays wrong."""
    nominal = _linear_surrogates()
    online = OnlineSurrogates.start_from(nominal, SETTINGS)
    stream = _stream(JUMP + 300, seed=7)
    fit = _stream(3000, seed=8, jump=0)
    X = np.array([np.r_[s, a, 1.0] for s, a, _ in fit])
    coef = np.linalg.lstsq(X, np.array([s1 for *_, s1 in fit]), rcond=None)[0]
    e_online, e_refit, e_nominal = [], [], []
    for s, a, s1 in stream:
        e_online.append(np.linalg.norm(online.mu(s, a) - s1))
        e_nominal.append(np.linalg.norm(nominal.mu(s, a) - s1))
        e_refit.append(np.linalg.norm(np.r_[s, a, 1.0] @ coef - s1))
        online.learn(s, a, s1)
    trace = Trace("lin", np.zeros((1, 3)), np.zeros((0, 1)), np.zeros(1), [], [], 0, {}, [], {}, 0.0,
                  model_errors=e_online, reference_errors=e_refit, change_step=JUMP)
    m = model_metrics(trace)
    assert m["model_recovered"] and m["model_recovery_steps"] <= RECOVERY_WITHIN, m
    after = slice(JUMP + RECOVERY_WITHIN, None)
    assert np.mean(e_online[after]) <= RECOVERY_FACTOR * np.mean(e_refit[after])
    assert np.mean(e_nominal[after]) > 3 * np.mean(e_refit[after])        # the jump is real
    assert np.mean(e_online[:JUMP]) <= RECOVERY_FACTOR * np.mean(e_refit[:JUMP]) * 1.5   # no harm before


def test_exported_net_is_the_current_mu_and_keeps_its_hidden_layers():
    online = OnlineSurrogates.start_from(_linear_surrogates(), SETTINGS)
    hidden = [w.copy() for w in online.relu_net.weights[:-1]]
    rng = np.random.default_rng(2)
    S, A = rng.normal(size=(50, 3)), rng.uniform(-3, 3, size=(50, 1))
    for s, a, s1 in _stream(80, seed=3):
        online.learn(s, a, s1)
        assert np.allclose(online.relu_net.forward(S, A), online.mu(S, A), atol=1e-10)
    assert all(np.array_equal(h, w) for h, w in zip(hidden, online.relu_net.weights[:-1]))
    # the torch module itself carries the update (so every forward sees it)
    with torch.no_grad():
        torch_out = online.mu_model(torch.as_tensor(S), torch.as_tensor(A)).numpy()
    assert np.allclose(torch_out, online.mu(S, A), atol=1e-10)


@pytest.mark.slow
def test_updates_never_make_a_certificate_unsound():
    """After each batch of updates the certificate is computed on the current net by the SAME
    certifier, agrees with a fresh certifier, and every sampled residual of the state set
    through the current mu_NN lies inside it: on the compiled cvxpy path (direct=False, which
    keeps its programs: the output map is a parameter) and on the default direct path that
    runs use (its programs are rebuilt on the new net, compiling nothing)."""
    online = OnlineSurrogates.start_from(_linear_surrogates(), SETTINGS)
    certifiers = {"compiled": ReachCertifier(online.relu_net, parametric_output=True, direct=False),
                  "direct": ReachCertifier(online.relu_net, parametric_output=True)}
    rng = np.random.default_rng(4)
    mean, cov, rho, action = np.array([1.0, 0.5, 0.2]), np.diag([0.04, 0.02, 0.05]), 6.25, np.array([0.7])
    stream = _stream(JUMP + 60, seed=5)
    builds = []
    for i, chunk in enumerate(range(0, len(stream), 60)):
        for s, a, s1 in stream[chunk:chunk + 60]:
            online.learn(s, a, s1)
        target = online.mu(mean, action) + 0.05
        pts = sample_ellipsoid(mean, cov, rho, 4000, rng)
        r = target - online.mu(pts, np.broadcast_to(action, (len(pts), 1)))
        fresh = ReachCertifier(online.relu_net).certify(mean, cov, rho, action, target)
        for name, certifier in certifiers.items():
            certifier.update_net(online.relu_net)
            res = certifier.certify(mean, cov, rho, action, target)
            assert res.ok, (name, res.reason)
            assert np.all(ellipsoid_form(r, res.omega, res.centre) <= 1.0 + 1e-6), name
            assert np.linalg.slogdet(res.omega)[1] == pytest.approx(np.linalg.slogdet(fresh.omega)[1],
                                                                    abs=1e-3), name
        builds.append(certifiers["compiled"].programs.builds)
    assert builds[-1] == builds[0]   # no recompilation for a new last layer


def test_updates_are_deterministic():
    base = _linear_surrogates()
    a, b = (OnlineSurrogates.start_from(base, SETTINGS) for _ in range(2))
    for s, u, s1 in _stream(200, seed=6):
        a.learn(s, u, s1)
        b.learn(s, u, s1)
    assert np.array_equal(a.state_vector(), b.state_vector())
    assert not np.array_equal(a.state_vector(), OnlineSurrogates.start_from(base, SETTINGS).state_vector())
    # each method's copy is its own: the nominal surrogates it started from are untouched
    assert np.array_equal(base.mu_model.skip.weight.detach().numpy(), np.hstack([BEFORE[0], BEFORE[1][:, None]]))


def test_online_lifted_program_is_the_compiled_one():
    """lifted-sdp~online solves the program assembled straight into Clarabel (no compilation
    per last layer); with the compiled path's bounds it is the same program."""
    net = random_relu_net(np.random.default_rng(0), sizes=(4, 10, 3), n_state=3)
    low, high = np.array([-1.0]), np.array([1.0])
    state, target = np.array([0.3, -0.2, 0.1]), np.array([0.2, 0.1, -0.3])
    compiled = LiftedSDP(net, low, high).solve(state, None, 1.0, target)
    direct = LiftedSDP(net, low, high, direct=True, symbolic=False).solve(state, None, 1.0, target)
    assert compiled.ok and direct.ok
    assert direct.extra["relaxed_objective"] == pytest.approx(compiled.extra["relaxed_objective"], rel=1e-4, abs=1e-7)
    assert np.allclose(direct.action, compiled.action, atol=1e-3)


def test_online_spec_grammar():
    s = parse_spec("cem~online@10+cmp")
    assert s.text == "cem@10~online+cmp" and s.online and s.compare and s.horizon == 10
    assert s.components == {"optimiser": "cem", "model": "mu~online", "horizon": 10, "compare": True,
                            "safe": False}
    assert parse_spec("grid").components["model"] == "mu"
    assert parse_spec("pso-deep~online").components["model"] == "deep~online"
    for bad, says in (("none~online", "~online does not apply to none"),
                      ("sim-oracle~online+cmp", "~online does not apply to sim-oracle"),
                      ("grid~online~online", "duplicate suffix '~online'"),
                      ("grid~offline", "unknown suffix '~offline'")):
        with pytest.raises(TaskError, match=says):
            parse_spec(bad)
    roster = default_roster()
    assert all(parse_spec(m).text in roster for m in ONLINE_ROSTER)
    assert all(dataclasses.replace(parse_spec(m), online=False).text in roster for m in ONLINE_ROSTER)


def test_recovery_metric_counts_from_the_change():
    e = [1.0] * 50 + [0.5] * 10 + [0.1] * 40
    trace = Trace("m", np.zeros((1, 3)), np.zeros((0, 1)), np.zeros(1), [], [], 0, {}, [], {}, 0.0,
                  model_errors=e, reference_errors=[0.1] * 100, change_step=40, update_ms=[0.2, 0.4])
    m = model_metrics(trace)
    assert m["model_error_first"] == pytest.approx(1.0) and m["model_error_last"] == pytest.approx(0.1)
    # the first 20-step window from step 40 whose mean is <= 1.5 x 0.1 starts at step 58
    # (two steps of 0.5, eighteen of 0.1: 0.14)
    assert m["model_recovery_steps"] == 18 and m["model_recovered"] and m["online_update_ms_median"] == pytest.approx(0.3)
    never = model_metrics(dataclasses.replace(trace, model_errors=[1.0] * 100))
    assert never["model_recovered"] is False and never["model_recovery_steps"] is None
    none = model_metrics(dataclasses.replace(trace, reference_errors=[None] * 100))
    assert none["model_recovered"] is None and none["model_error_first"] == pytest.approx(1.0)


def _task_with(tmp_path, name: str, block: str):
    from mjadapt.paths import TASKS_DIR
    from mjadapt.tasks import load_task_file

    path = tmp_path / f"{name}.toml"
    path.write_text((TASKS_DIR / f"{name}.toml").read_text() + "\n" + block + "\n")
    return load_task_file(path)


@pytest.mark.parametrize("entry, says", [
    ('{ time_s = 1.0, parameter = "v_set", value = 30.0 }', "schedule[0] parameter = 'v_set': cannot change"),
    ('{ time_s = 1.0, parameter = "ego_lag", value = -1.0 }', "schedule[0] value: ego_lag = -1.0"),
    ('{ time_s = -1.0, parameter = "ego_lag", value = 0.6 }', "schedule[0] time_s = -1.0: must be >= 0"),
    ('{ time_s = 250.0, parameter = "ego_lag", value = 0.6 }', "must be before the episode's end (2000 steps"),
    ('{ time_s = 1.0, parameter = "ego_lag" }', "schedule[0]: missing field 'value'"),
    ('{ time_s = 5.0, parameter = "ego_lag", value = 0.6 }, { time_s = 1.0, parameter = "ego_lag", value = 0.7 }',
     "times must not decrease"),
])
def test_bad_schedules_are_one_line_errors(tmp_path, entry, says):
    with pytest.raises(TaskError) as err:
        _task_with(tmp_path, "cruise", f"[variants.bad]\nschedule = [{entry}]")
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith("cruise.toml: [variants.bad]") and says in msg, msg


def test_schedule_changes_the_physics_at_the_stated_step():
    """cruise lag-step: the ego throttle's dynprm is 0.55 s up to step 999 and 0.85 s from
    step 1000 (t = 100 s) on, in MuJoCo itself; a reset restores it. car speed-step: the
    drive servo's target follows 5.1 -> 4.5 m/s at step 250 (t = 2.5 s)."""
    from mjadapt.scenarios import make_env
    from mjadapt.surrogates import resolve_variant
    from mjadapt.tasks import load_task

    cruise = load_task("cruise")
    env = make_env(cruise, "deployment", "lag-step", steps=1002)
    model, act = env.physics.model, env.physics.model.actuator("ego_throttle").id
    env.reset()
    lags = []
    for _ in range(1001):
        env.step([0.0])
        lags.append(float(model.actuator_dynprm[act, 0]))   # in force for the step just taken
    assert lags[998] == 0.55 and lags[999] == 0.55 and lags[1000] == 0.85
    env.reset()
    assert model.actuator_dynprm[act, 0] == 0.55 and env.task.params.ego_lag == 0.55
    assert resolve_variant(cruise, "lag-step").name == "deploy"   # trained before the change
    car = load_task("car")
    env = make_env(car, "deployment", "speed-step", steps=260)
    env.reset()
    targets = []
    for _ in range(252):
        env.step([0.0])
        targets.append(float(env.physics.named.data.ctrl["drive"]) * car.variant("deploy").deployment.wheel_radius)
    assert targets[248] == pytest.approx(5.1) and targets[249] == pytest.approx(5.1)
    assert targets[250] == pytest.approx(4.5)


@pytest.mark.slow
def test_an_online_episode_is_deterministic_and_reports_its_model(tmp_path):
    """Two runs of the same seed give the same metrics (every field but wall times); the online
    method reports its model error, update cost and components; its surrogates started from
    the shipped nominal ones and learned (its first-step model error is the nominal one's)."""
    from mjadapt import run

    def once(out):
        return run.execute("car", methods=["lifted-sdp~online+cmp", "lifted-sdp+cmp"], steps=12,
                           record=False, progress=False, out=out)[1]["runs"]

    a, b = once(tmp_path / "a"), once(tmp_path / "b")
    timed = ("wall_s", "solve_ms_median", "solve_ms_p95", "solver_ms_median", "online_update_ms_median")
    for ra, rb in zip(a, b):
        assert {k: v for k, v in ra.items() if k not in timed} == {k: v for k, v in rb.items() if k not in timed}
    online, fixed = a
    assert online["components"]["model"] == "mu~online" and fixed["components"]["model"] == "mu"
    assert online["online_update_ms_median"] > 0 and fixed["online_update_ms_median"] is None
    assert online["model_error_first"] > 0 and online["reference_model_error_first"] is not None
    assert fixed["reference_model_error_first"] == fixed["model_error_first"]   # deploy's own
    assert online["certificate_soundness_outside"] == 0 and online["certificate_failures"] == 0
