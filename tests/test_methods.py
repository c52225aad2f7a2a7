"""Method specs OPTIMISER[@H][+cmp]: the parser, the one composition path (eq. 12 as a wrapper,
paper-sdp+cmp = the paper's Algorithm 1), the sampling planners and the smoothness metrics."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import numpy as np
import pytest

from mjadapt.adapters import OPTIMISERS, Context, StepInput, optimiser_class
from mjadapt.adapters.base import Objective, compare_with_policy, residual_norm
from mjadapt.adapters.planners import cross_entropy, mppi
from mjadapt.episode import Trace, metrics, run_method
from mjadapt.geometry import distance_to_polyline
from mjadapt.methods import ALIASES, Method, default_roster, parse_spec
from mjadapt.schema import TaskError
from mjadapt.tasks import load_task
from test_adapters import SyntheticSurrogates, synthetic_context

COMPONENTS = {"optimiser", "model", "horizon", "compare", "safe"}


@pytest.mark.parametrize("text, canonical, components", [
    ("grid", "grid", ("grid", "mu", 1, False)),
    ("grid@1", "grid", ("grid", "mu", 1, False)),
    ("grid@10+cmp", "grid@10+cmp", ("grid", "mu", 10, True)),
    ("grid+cmp@10", "grid@10+cmp", ("grid", "mu", 10, True)),
    ("paper-sdp+cmp", "paper-sdp+cmp", ("paper-sdp", "mu", 1, True)),
    ("pso-deep@3", "pso-deep@3", ("pso-deep", "deep", 3, False)),
    ("sim-oracle@10", "sim-oracle@10", ("sim-oracle", "sim", 10, False)),
    ("mppi-deep@10+cmp", "mppi-deep@10+cmp", ("mppi-deep", "deep", 10, True)),
    ("none", "none", ("none", None, 1, False)),
    ("grid-lookahead", "grid@10", ("grid", "mu", 10, False)),
    ("sim-oracle-lookahead+cmp", "sim-oracle@10+cmp", ("sim-oracle", "sim", 10, True)),
])
def test_good_specs_resolve(text, canonical, components):
    spec = parse_spec(text)
    assert spec.text == canonical and spec.given == text
    assert tuple(spec.components[k] for k in ("optimiser", "model", "horizon", "compare")) == components
    assert parse_spec(spec.text) == spec          # the resolved spec is itself a valid spec


@pytest.mark.parametrize("text, says", [
    ("foo", "unknown optimiser 'foo' (known: none, paper-sdp"),
    ("", "no optimiser"),
    ("grid@0", "horizon '@0' must be an integer >= 1"),
    ("grid@x", "horizon '@x' must be an integer >= 1"),
    ("grid@", "horizon '@' must be an integer >= 1"),
    ("grid@2@3", "duplicate horizon suffix"),
    ("grid+cmp+cmp", "duplicate suffix '+cmp'"),
    ("grid+foo", "unknown suffix '+foo'"),
    ("grid-lookahead@5", "duplicate horizon suffix"),
    ("none+cmp", "+cmp does not apply to none"),
])
def test_bad_specs_are_one_line_errors_naming_the_spec(text, says):
    with pytest.raises(TaskError) as err:
        parse_spec(text)
    msg = str(err.value)
    assert says in msg and "\n" not in msg and repr(text) in msg


@pytest.mark.slow
def test_bad_spec_through_the_cli_exits_2_with_one_line():
    proc = subprocess.run([sys.executable, "-m", "mjadapt.cli", "run", "linear-car", "--method",
                           "grid@10+cmp+cmp", "--steps", "2", "--no-record"],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "grid@10+cmp+cmp" in lines[0] and "duplicate" in lines[0]


def test_default_roster_is_factorial_and_every_spec_names_its_components():
    from mjadapt.methods import ROSTER_EXCLUDED

    task = load_task("car")
    roster = default_roster(task)
    h = task.adapter.lookahead_steps
    assert len(roster) == len(set(roster))
    for name in OPTIMISERS:
        if name == "none":
            assert "none" in roster and "none+cmp" not in roster
            continue
        for hh, key in ((1, 1), (h, "H")):
            pair = {parse_spec(f"{name}@{hh}").text, parse_spec(f"{name}@{hh}+cmp").text} \
                if hh == 1 or optimiser_class(name).max_horizon is None else set()
            if (name, key) in ROSTER_EXCLUDED:      # left out by name, with a reason
                assert not pair & set(roster) and ROSTER_EXCLUDED[(name, key)]
            else:                                   # every other optimiser, with and without
                assert pair <= set(roster), name
    for lookahead in ("grid", "sim-oracle", "pso", "cem", "mppi"):
        assert {f"{lookahead}@{h}", f"{lookahead}@{h}+cmp"} <= set(roster)
    for excluded in ("lifted-sdp@10", "paper-sdp@10", "cem-deep@10"):   # still run by name
        assert parse_spec(excluded).text == excluded
    for text in roster:
        spec = parse_spec(text)
        assert set(spec.components) == COMPONENTS and spec.text == text
    assert set(ALIASES.values()) <= set(roster)


def _deep_differs(ctx, seed):
    """Give the synthetic context a deep surrogate that disagrees with mu (so eq. 12 bites)."""
    from mjadapt.sdp.network import random_relu_net

    other = random_relu_net(np.random.default_rng(100 + seed), sizes=(5, 8, 4), n_state=4)
    sur = SyntheticSurrogates(ctx.surrogates.relu_net)
    sur.deep = lambda s, a: 0.5 * (other.forward(s, a) + sur.relu_net.forward(s, a))
    return dataclasses.replace(ctx, surrogates=sur)


def test_grid_plus_cmp_applies_exactly_eq12_to_grids_candidate():
    outcomes = set()
    for seed in range(8):
        ctx, step, _ = synthetic_context(1, seed)
        ctx = _deep_differs(ctx, seed)
        step = dataclasses.replace(step, policy_action=np.array([0.6 * (-1) ** seed]))
        plain = Method(ctx, parse_spec("grid")).act(step)
        with_cmp = Method(ctx, parse_spec("grid+cmp")).act(step)
        np.testing.assert_array_equal(with_cmp.info["candidate"], plain.action)
        err = residual_norm(ctx.surrogates.deep, step.state,
                            np.stack([step.policy_action, plain.action]), step.target)
        expected = plain.action if err[1] < err[0] else step.policy_action
        np.testing.assert_array_equal(with_cmp.action, expected)
        assert with_cmp.kept_policy == (not err[1] < err[0]) and not with_cmp.fallback
        outcomes.add(with_cmp.kept_policy)
    assert outcomes == {True, False}     # both branches of eq. 12 were exercised


class OldPaperSdp:
    """Today's paper-sdp before specs existed, verbatim: step 1 pi*, Theorem 1, clip, eq. (12)."""

    def __init__(self, context):
        from mjadapt.sdp.theorem1 import PaperSDP

        self.context = context
        self.program = PaperSDP(context.surrogates.relu_net, context.low, context.high,
                                delta=context.task.adapter.delta)

    def act(self, step):
        if step.k == 0:
            return step.policy_action
        mean, cov = step.sdp_state_set
        res = self.program.solve(mean, cov, self.context.rho, step.target)
        if not res.ok or res.action is None or not np.all(np.isfinite(res.action)):
            return step.policy_action
        candidate = np.clip(np.asarray(res.action, float), self.context.low, self.context.high)
        return compare_with_policy(self.context, step, candidate)[0]


def test_paper_sdp_plus_cmp_is_algorithm_1_step_by_step(monkeypatch):
    from mjadapt import policy, surrogates
    from mjadapt.adapters.base import Decision, Optimiser
    from mjadapt.scenarios import make_env

    task = load_task("linear-car")
    pi = policy.load_or_train(task, progress=False)
    sur = surrogates.load_or_train(task, "deploy", pi, progress=False)
    ctx = Context(task=task, policy=pi, surrogates=sur, seed=0)

    class Reference(Optimiser):        # the old adapter's final action, proposed as is
        comparable = rate_penalty = False

        def __init__(self, context, horizon=1):
            super().__init__(context, horizon)
            self.old = OldPaperSdp(context)

        def propose(self, step, objective):
            return Decision(self.old.act(step))

    import mjadapt.methods as methods_mod

    real = methods_mod.optimiser_class
    monkeypatch.setitem(OPTIMISERS, "old-paper-sdp", "none:NoAdaptation")
    monkeypatch.setattr(methods_mod, "optimiser_class",
                        lambda name: Reference if name == "old-paper-sdp" else real(name))
    steps = 12
    new = run_method(ctx, parse_spec("paper-sdp+cmp"), make_env(task, "deployment", "deploy", seed=0, steps=steps), steps)
    old = run_method(ctx, parse_spec("old-paper-sdp"), make_env(task, "deployment", "deploy", seed=0, steps=steps), steps)
    np.testing.assert_array_equal(new.actions, old.actions)
    np.testing.assert_array_equal(new.states, old.states)
    assert new.fallbacks == 0 and new.kept_policy is not None
    row = metrics(task, new)
    assert row["method"] == "paper-sdp+cmp" and row["components"]["compare"] is True
    assert row["action_rate_weight"] is None          # Theorem 1 cannot take the rate term


@pytest.mark.slow
def test_run_rows_carry_components_decisions_and_smoothness(tmp_path):
    from mjadapt.run import execute

    _, result = execute("linear-car", methods=["none", "grid@3+cmp", "cem@3", "grid-lookahead"],
                        steps=8, record=False, progress=False, out=tmp_path)
    rows = {r["method"]: r for r in result["runs"]}
    assert set(rows) == {"none", "grid@3+cmp", "cem@3", "grid@10"}   # the resolved spec
    for r in rows.values():
        assert set(r["components"]) == COMPONENTS
        assert r["fallback_steps"] == 0 and r["fallback_reasons"] == {}
        assert r["action_total_variation"] >= 0 and 0 <= r["action_saturation"] <= 1
        assert r["path_error_mean"] is None                  # not a path-following task
    assert rows["grid@3+cmp"]["compare_kept_policy_steps"] is not None
    assert 0 <= rows["grid@3+cmp"]["compare_kept_policy_steps"] <= 8
    assert rows["cem@3"]["compare_kept_policy_steps"] is None
    assert rows["grid@10"]["components"] == {"optimiser": "grid", "model": "mu", "horizon": 10,
                                             "compare": False, "safe": False}


class LinearModel:
    """s' = A s + B a: a model whose optimal action sequence is known (it made the targets)."""

    A = np.array([[0.9, 0.1], [0.0, 0.5]])
    B = np.array([[0.2], [1.0]])

    def __call__(self, s, a):
        return s @ self.A.T + a @ self.B.T


def _linear_objective(plan, prev=None, w=0.0):
    f, s0 = LinearModel(), np.array([0.2, -0.1])
    s, targets = s0[None], []
    for a in np.atleast_2d(plan):
        s = f(s, np.atleast_2d(a))
        targets.append(s[0])
    return f, Objective(s0, np.array(targets), prev, w)


@pytest.mark.parametrize("planner, tol", [("cem", 0.01), ("mppi", 0.04)])
def test_planners_find_the_known_optimum_of_a_linear_model(planner, tol):
    a_star = np.array([0.37, -0.2, 0.1, 0.5, -0.4])[:, None]
    f, obj = _linear_objective(a_star)
    low, high = -np.ones(1), np.ones(1)
    start = np.zeros((5, 1))
    cost = lambda plans: obj.sequence(f, plans)
    run = (lambda rng: cross_entropy(cost, start, low, high, rng, 200, 20, 15, 0.5, 0.1)) \
        if planner == "cem" else (lambda rng: mppi(cost, start, low, high, rng, 200, 40, 0.1, 0.5))
    for seed in range(3):
        plan, info = run(np.random.default_rng(seed))
        assert np.abs(plan - a_star).max() < tol
        assert info["cost"] < 2e-3 * cost(start[None])[0]
    again, _ = run(np.random.default_rng(2))
    np.testing.assert_array_equal(plan, again)                    # seeded


@pytest.mark.parametrize("method", ["cem@4", "mppi@4", "cem-deep@4"])
def test_planner_optimisers_warm_start_and_repeat(method):
    ctx, step, a_star = synthetic_context(1, 0)
    m1, m2 = Method(ctx, parse_spec(method)), Method(ctx, parse_spec(method))
    m1.reset(), m2.reset()
    future = np.tile(step.target, (4, 1))
    step = dataclasses.replace(step, future=future)
    d1, d2 = m1.act(step), m2.act(step)
    np.testing.assert_array_equal(d1.action, d2.action)
    plan = m1.optimiser.plan
    assert plan.shape == (4, 1) and np.all(np.abs(plan) <= 1)
    np.testing.assert_array_equal(m1.optimiser.nominal(step), np.concatenate([plan[1:], plan[-1:]]))


@pytest.mark.parametrize("method", ["grid", "pso", "lifted-sdp", "cem@3", "grid@3"])
def test_a_heavy_action_rate_penalty_holds_every_optimiser_at_the_previous_action(method):
    ctx, step, a_star = synthetic_context(1, 1)
    prev = np.array([-0.7])
    heavy = dataclasses.replace(ctx.task, adapter=dataclasses.replace(ctx.task.adapter,
                                                                      action_rate_weight=1e4))
    step = dataclasses.replace(step, prev_action=prev, future=np.tile(step.target, (3, 1)),
                               policy_action=prev)
    free = Method(ctx, parse_spec(method)).act(step).action
    held = Method(dataclasses.replace(ctx, task=heavy), parse_spec(method)).act(step).action
    assert abs(held[0] - prev[0]) < 0.02 < abs(free[0] - prev[0])


def test_objective_hold_and_sequence_price_one_change_alike():
    f, obj = _linear_objective(np.full((4, 1), 0.1), prev=np.array([0.5]), w=2.0)
    a = np.array([[-0.3]])
    assert obj.rate(a)[0] == pytest.approx(2.0 * 0.8 ** 2)
    held_seq = np.tile(a, (1, 4, 1))
    s = obj.state[None]
    track = 0.0
    for k in range(4):
        s = f(s, a)
        track += ((s - obj.targets[k]) ** 2).sum()
    assert obj.sequence(f, held_seq)[0] == pytest.approx(track / 4 + 2.0 * 0.8 ** 2)
    assert obj.held(f, a)[0] == pytest.approx(((s - obj.target) ** 2).sum() + 2.0 * 0.8 ** 2)


def test_smoothness_metrics_on_a_hand_made_trace():
    task = load_task("car")              # steering in [-0.5, 0.5]; path = tau_opt's (x, y)
    actions = np.array([[0.0], [0.5], [0.5], [-0.5]])
    tau = np.zeros((5, 4))
    tau[:, 0] = [0.0, 2.0, 4.0, 6.0, 8.0]                   # straight road along +x
    states = np.zeros((5, 4))
    states[:, 0] = [0.0, 5.0, 1.0, 7.5, 3.0]                # far from the time-indexed points
    states[:, 1] = [0.0, 0.3, -0.1, 0.2, -0.4]              # but this close to the path
    errors = np.linalg.norm(states - tau, axis=1)
    trace = Trace("x", states, actions, errors, [None] * 4, [None] * 4, 0, {}, [], {}, 0.0)
    row = metrics(task, trace, tau)
    assert row["action_total_variation"] == pytest.approx(0.5 + 0.0 + 1.0)
    assert row["action_saturation"] == pytest.approx(3 / 4)
    assert row["path_error_mean"] == pytest.approx(np.mean([0.3, 0.1, 0.2, 0.4]))
    assert row["tracking_error_mean"] > 2 * row["path_error_mean"]
    assert metrics(task, trace)["path_error_mean"] is None          # no reference given
    cruise = load_task("cruise")
    t2 = Trace("x", np.zeros((3, 6)), np.array([[2.0], [1.999], [-3.0]]), np.zeros(3), [None] * 3,
               [None] * 3, 0, {}, [], {}, 0.0)
    r2 = metrics(cruise, t2, np.zeros((3, 6)))
    assert r2["path_error_mean"] is None and r2["action_saturation"] == pytest.approx(1.0)


def test_distance_to_polyline_uses_segments_not_vertices():
    verts = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    pts = np.array([[5.0, 1.0], [12.0, 5.0], [-3.0, 4.0]])
    np.testing.assert_allclose(distance_to_polyline(pts, verts), [1.0, 2.0, 5.0])


def test_safe_suffix_composes_with_every_optimiser_and_cmp():
    for text, canonical in (("grid@10+safe", "grid@10+safe"), ("cem@10+cmp+safe", "cem@10+cmp+safe"),
                            ("none+safe", "none+safe"), ("lifted-sdp+safe+cmp", "lifted-sdp+cmp+safe")):
        spec = parse_spec(text)
        assert spec.safe and spec.text == canonical and spec.components["safe"] is True
        assert spec.needs_surrogates    # the filter reads mu_NN's tubes
    assert parse_spec("grid@10").components["safe"] is False
    with pytest.raises(TaskError, match="duplicate suffix '\\+safe'"):
        parse_spec("grid+safe+safe")
