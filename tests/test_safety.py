"""Safety that holds in the world: constraints on ellipsoids, tubes, the online radius, +safe.

Every test here can fail: a constraint check that misses a small crossing, a road bound
that a sampled point of the ellipsoid exceeds, an online radius that does not return to
its nominal coverage after a shift, a filter that lets a car drive into a stopped lead.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from mjadapt.safety.constraints import Halfspace, RoadBand, RoadCurve, build_constraints
from mjadapt.safety.online import QuantileTracker
from mjadapt.safety.spec import SafetySpec
from mjadapt.safety.tubes import TubeModel, block_inverses, fit, marginal_radius, online_far, online_rate
from mjadapt.safety.world import SafetyKit, WorldSets
from mjadapt.schema import TaskError
from mjadapt.sdp.ellipsoids import minkowski_outer, sample_ellipsoid, sample_surface


def _random_shape(rng, n, scale=1.0):
    A = rng.normal(size=(n, n)) * scale
    return A @ A.T + 1e-3 * scale ** 2 * np.eye(n)


def test_halfspace_on_an_ellipsoid_is_exact_and_catches_a_small_crossing():
    rng = np.random.default_rng(0)
    a = np.array([0.0, 0.0, 0.0, -1.0, 0.0])           # -d <= 0  (d >= 0)
    h = Halfspace("collision", a, 0.0, hard=True)
    S = _random_shape(rng, 5, 0.5)
    half = math.sqrt(a @ S @ a)                          # the ellipsoid's half-extent along a
    for margin, inside in ((1e-3, False), (-1e-3, True)):
        c = np.zeros(5)
        c[3] = half - margin                             # crosses d = 0 by `margin` (or stays 1e-3 clear)
        sup = float(h.sup(c, S))
        assert (sup <= 0) == inside, (margin, sup)
        assert sup == pytest.approx(margin, abs=1e-12)
        pts = sample_surface(c, S, 1.0, 20000, rng)
        assert h.values(pts).max() <= sup + 1e-12        # sound ...
        assert h.values(pts).max() >= sup - 0.05 * half  # ... and exact (the samples come close)


def test_road_check_is_sound_on_sampled_points():
    A, L, w = 2.0, 25.0, 1.0
    k = 2 * math.pi / L
    road = RoadCurve("x", "y", lambda x: A * (1 - np.cos(k * x)), lambda x: A * k * np.sin(k * x), A * k * k)
    band = RoadBand("road", 0, 1, road, w, hard=True)
    rng = np.random.default_rng(1)
    gaps = []
    for _ in range(200):
        scale = rng.choice([0.02, 0.2, 1.0])
        S = _random_shape(rng, 4, scale)
        x0 = rng.uniform(0, 25)
        c = np.array([x0, road.centre(x0) + rng.uniform(-1.5, 1.5), 0.0, 1.0])
        sup = float(band.sup(c, S))
        pts = np.vstack([sample_surface(c, S, 1.0, 3000, rng), sample_ellipsoid(c, S, 1.0, 1000, rng)])
        worst = float(band.values(pts).max())
        assert worst <= sup + 1e-9, (scale, worst, sup)
        if scale == 0.02:
            gaps.append(sup - worst)
    assert max(gaps) < 0.02     # tight for the small sets a tube holds (K/2 S_xx + sampling)


def _toy_world(H=5, backup=(-1.0,), radius=1.0, search_points=5, arrest=False, heldout=None,
               marginal=False, clearance=0.0):
    """A double integrator [p, v] with action a (velocity change), a wall at p <= 1;
    ``heldout``: mu_NN's data states, whose v range is then the model domain; ``marginal``:
    the wall is checked on its own marginal tube of p (as tubes.fit makes for every task)."""
    def mu(s, a):
        s = np.atleast_2d(s)
        a = np.atleast_2d(a)
        return np.stack([s[:, 0] + s[:, 1] + a[:, 0], s[:, 1] + a[:, 0]], 1)
    Q = np.stack([np.eye(2) * 1e-4 * (k + 1) for k in range(H)])
    model = TubeModel(Q, np.ones(H), radius, radius, 0.9)
    if marginal:
        model.groups, model.group_scale, model.group_radius = ((0,),), np.ones((1, H)), np.array([radius])
    spec = SafetySpec(H, backup, 0.05, search_points, (), ("v",) if heldout is not None else ())
    wall = Halfspace("wall", np.array([1.0, 0.0]), 1.0, hard=True, arrest=arrest, clearance=clearance)
    kit = SafetyKit(spec, [wall], model, (1,) if heldout is not None else ())
    sur = SimpleNamespace(mu=mu, heldout={} if heldout is None else {"states": heldout})
    return WorldSets(kit, sur, [-1.0], [1.0], steps=100, safe=True), mu


def test_a_violation_the_tube_missed_is_caught():
    world, mu = _toy_world()
    s = np.array([0.0, 0.0])
    margin, _ = world.margins(s, np.array([[0.0]]))
    assert margin[0] < 0                        # standing still far from the wall: certified
    world.decided(0, s, np.array([0.0]))
    assert world.certified[0]
    # the real world does not do what mu predicts: the state lands 1e-3 beyond the wall
    violated = world.arrived(1, np.array([1.001, 0.0]))
    assert violated == ["wall"]
    out = world.summary()
    assert out["violations_while_certified"] == 1 and out["violations_while_certified_rate"] == 1.0
    assert out["world_reach_coverage"] == 0.0 and out["world_tube_coverage"]["per_k"][0] == 0.0


def test_safe_filter_keeps_a_certified_proposal_and_replaces_an_unsafe_one():
    world, mu = _toy_world(H=5)
    s = np.array([0.0, 0.0])
    a, info = world.filter(s, np.array([0.1]), np.array([0.0]))
    assert not info["intervened"] and a[0] == pytest.approx(0.1)
    s = np.array([0.5, 0.3])                      # heading for the wall
    a, info = world.filter(s, np.array([0.5]), np.array([0.0]))
    assert info["intervened"] and info["certified"]
    m, _ = world.margins(s, a[None])
    assert m[0] <= 0 and a[0] < 0.5
    # minimal intervention: no certified candidate of the grid is closer to the proposal
    ok = world.margins(s, world.candidates)[0] <= 0
    assert np.min(np.abs(world.candidates[ok, 0] - 0.5)) >= abs(a[0] - 0.5) - 1e-12
    s = np.array([2.0, 1.0])                      # past saving: the backup action, uncertified
    a, info = world.filter(s, np.array([0.5]), np.array([0.0]))
    assert info["intervened"] and not info["certified"] and a[0] == -1.0


def test_an_error_in_a_state_the_constraint_does_not_read_leaves_its_tube_alone():
    """Cruise under a shifted ego lag: mu_NN mispredicts a_ego by 255x its calibrated error and
    d_rel by 3x. One radius for the whole state then widened the collision tube 255x and
    nothing certified, so +safe braked for no reason. Here v is mispredicted at every step,
    p never: the whole tube's radius grows, the wall's (marginal on p) shrinks, and the
    same proposal still certifies."""
    s = np.array([0.0, 0.0])
    for marginal in (False, True):
        world, mu = _toy_world(H=5, marginal=marginal, radius=3.0)
        for k in range(60):
            world.decided(k, s, np.array([0.0]))
            world.arrived(k + 1, s + np.array([0.0, 0.5]))     # p exact, v off by 0.5 (50 sigma)
        grew = world.tube.ratio
        certified = world.margins(np.array([0.8, 0.0]), np.array([[0.0]]))[0][0] <= 0
        if marginal:
            out = world.summary()
            assert out["world_constraint_tube_coverage"]["wall"] == 1.0
            assert out["world_constraint_tube_radius_ratio"]["wall"] < 1.0
            assert out["world_tube_coverage"]["all"] < 0.9 and grew > 1.5    # the whole tube missed
            assert certified
        else:
            assert grew > 1.5 and not certified


def test_marginal_tubes_hold_the_states_they_read_at_p_on_fresh_rollouts():
    """tubes.fit's marginal tube of each index set: on rollouts it never saw, the real future
    of those states stays inside over the whole horizon at ~p, while being narrower than the
    whole tube's projection (an error of the other states does not widen it)."""
    rng = np.random.default_rng(3)
    H, p = 6, 0.9
    sigma = np.array([0.01, 0.5, 0.5])              # p well predicted, the others badly

    def rollouts(count):
        out = []
        for _ in range(count):
            S = [np.zeros(3)]
            A = rng.uniform(-1, 1, size=(80, 1))
            for a in A:
                S.append(0.9 * S[-1] + a[0] + sigma * rng.normal(size=3))
            out.append((np.array(S), A))
        return out

    mu = lambda s, a: 0.9 * np.atleast_2d(s) + np.atleast_2d(a)[:, :1]
    model = fit(mu, rollouts(60), H, p, groups=((0,),))
    inv = block_inverses(model.shapes, (0,))
    hits = []
    for S, A in rollouts(40):
        for t in range(len(A) - H + 1):
            x, ok = S[t], True
            for k in range(H):
                x = mu(x, A[t + k][None])[0]
                m = float(marginal_radius(S[t + k + 1] - x, inv[k], (0,)))
                ok &= m <= model.group_radius[0] * model.group_scale[0][k]
            hits.append(ok)
    assert abs(np.mean(hits) - p) <= 0.05
    whole = model.tube_radius * model.scale * np.sqrt(model.shapes[:, 0, 0])
    own = model.group_radius[0] * model.group_scale[0] * np.sqrt(model.shapes[:, 0, 0])
    assert np.all(own < whole)


def test_a_clearance_keeps_certified_plans_off_the_boundary_but_not_the_violation_count():
    """Cruise's d_rel tube is ~0 wide a few steps ahead, so without a clearance +safe braked to
    micrometres of the lead (and touched it once). A plan stopping 0.5 from the wall
    certifies with clearance 0, not with 1; a real state past the wall by less than the
    clearance but not past the wall itself is no violation."""
    s = np.array([0.3, 0.2])                      # [0, -1, ...]: p = 0.5, then away from the wall
    plain, _ = _toy_world(H=3)
    kept, _ = _toy_world(H=3, clearance=1.0)
    assert plain.margins(s, np.array([[0.0]]))[0][0] <= 0
    assert kept.margins(s, np.array([[0.0]]))[0][0] > 0
    kept.decided(0, s, np.array([-1.0]))
    assert kept.arrived(1, np.array([0.9, 0.0])) == []           # inside the clearance, not a violation


def test_a_braking_distance_longer_than_the_horizon_is_not_certified():
    """Cruise brake-hard: a check that saw only H_s certified a plan whose backup was still
    closing on the lead at H_s and hit it after. Here: at p = -12, v = 5, braking by 1 per
    step stays inside the wall for H = 3 steps (p = 0) but crosses it at step 4."""
    s = np.array([-12.0, 5.0])
    plain, mu = _toy_world(H=3)
    arrested, _ = _toy_world(H=3, arrest=True)
    x, crossed = s, []
    for a in (0.0, -1.0, -1.0, -1.0):          # the plan [proposal, backup, ...] one step past H
        x = mu(x, np.array([[a]]))[0]
        crossed.append(x[0] > 1.0)
    assert crossed == [False, False, False, True]
    assert plain.margins(s, np.array([[0.0]]))[0][0] <= 0    # H alone: certified
    assert arrested.margins(s, np.array([[0.0]]))[0][0] > 0
    a, info = arrested.filter(s, np.array([0.0]), np.array([0.0]))
    assert not info["certified"] and a[0] == -1.0                               # the backup
    far = np.array([-40.0, 1.0])                # stopped well within H: certified as before
    assert arrested.filter(far, np.array([0.0]), np.array([0.0]))[1]["certified"]


def test_outside_the_model_domain_nothing_certifies():
    """mu_NN's data had |v| <= 1: a real state at v = 2 is where it extrapolates, so +safe
    applies the backup however safe the (extrapolated) tube looks, and the step counts."""
    data = np.column_stack([np.zeros(50), np.linspace(-1.0, 1.0, 50)])
    world, _ = _toy_world(heldout=data)
    s = np.array([-100.0, 1.05])                # within the 10 % slack: as before
    assert world.filter(s, np.array([0.5]), np.array([0.0]))[1]["certified"]
    s = np.array([-100.0, 2.0])
    a, info = world.filter(s, np.array([0.5]), np.array([0.0]))
    assert info["intervened"] and not info["certified"] and a[0] == -1.0
    world.decided(0, s, a)
    assert not world.certified[0] and world.summary()["safety_outside_domain_steps"] == 1


def test_online_radius_returns_to_nominal_on_a_shifting_stream():
    rng = np.random.default_rng(2)
    p, T = 0.9, 2000
    scores = np.abs(rng.normal(size=T)) * np.where(np.arange(T) < T // 2, 1.0, 2.0)   # shift x2 mid-stream
    static = float(np.quantile(np.abs(rng.normal(size=5000)), p))                    # calibrated before it
    tracker = QuantileTracker(static, online_rate(T), p)
    misses = []
    for x in scores:
        misses.append(x > tracker.radius)
        tracker.update(misses[-1])
    misses = np.array(misses)
    static_cov = np.mean(scores[T // 2:] <= static)
    assert static_cov < p - 0.15                          # the shift breaks the static radius ...
    assert abs(1 - misses.mean() - p) <= 0.05             # ... the online one keeps the long run at p
    assert abs(1 - misses[-T // 4:].mean() - p) <= 0.05   # and is back at p after the shift
    assert tracker.ratio == pytest.approx(2.0, rel=0.35)  # by growing with the scores' scale


def _track(tracker, scores):
    misses, radii = [], []
    for x in scores:
        radii.append(tracker.radius)
        misses.append(x > radii[-1])
        tracker.update(misses[-1])
    return np.array(misses), np.array(radii)


def test_online_radius_misses_by_the_telescoped_amount_when_it_must_move_beyond_its_range():
    """The plain rule's limit (design §3.12): the miss rate is off by exactly
    (log λ_end − log λ_start)/(ηT); a 20× scale shift (beyond its 5×) leaves it ~0.05 · ln 20
    / ln 5 short of p, as cruise's pso-deep measured. The far range keeps it within 0.05."""
    rng = np.random.default_rng(4)
    p, T = 0.9, 2000
    scores = np.abs(rng.normal(size=T)) * 20.0
    static = float(np.quantile(np.abs(rng.normal(size=5000)), p))
    plain = QuantileTracker(static, online_rate(T), p)
    misses, _ = _track(plain, scores)
    shortfall = np.mean(misses) - (1 - p)
    assert shortfall == pytest.approx(np.log(plain.ratio) / (plain.rate * T), rel=1e-9)
    assert 0.07 < shortfall < 0.1                       # 0.05 · ln 20 / ln 5 ≈ 0.093
    band, gain = online_far(online_rate(T))
    far = QuantileTracker(static, online_rate(T), p, band, gain)
    misses, _ = _track(far, scores)
    excess = misses.sum() - (1 - p) * T                  # = B + (ln R / η − B) / (1 + G), exactly
    assert excess == pytest.approx(band + (np.log(far.ratio) / far.rate - band) / (1 + gain), rel=1e-6)
    assert abs(1 - misses.mean() - p) <= 0.05 and far.far_updates > 0


@pytest.mark.parametrize("T", [150, 400, 2000])
def test_online_far_range_holds_the_tolerance_up_to_100x_and_is_the_plain_rule_inside_its_band(T):
    rng = np.random.default_rng(T)
    p, rate = 0.9, online_rate(T)
    band, gain = online_far(rate)
    static = float(np.quantile(np.abs(rng.normal(size=5000)), p))
    for scale in (30.0, 90.0, 1 / 30):                   # shifts up and down, far beyond 5x
        misses, _ = _track(QuantileTracker(static, rate, p, band, gain), np.abs(rng.normal(size=T)) * scale)
        assert abs(1 - misses.mean() - p) <= 0.05 + 1.0 / T, scale
    scores = np.abs(rng.normal(size=T)) * 1.5            # stays inside the band: bit for bit the plain rule
    far = QuantileTracker(static, rate, p, band, gain)
    m_far, r_far = _track(far, scores)
    m_plain, r_plain = _track(QuantileTracker(static, rate, p), scores)
    assert far.far_updates == 0 and np.array_equal(r_far, r_plain) and np.array_equal(m_far, m_plain)


def test_minkowski_outer_contains_the_sum():
    rng = np.random.default_rng(3)
    Q1, Q2 = _random_shape(rng, 3), _random_shape(rng, 3, 0.3)
    Q = minkowski_outer(Q1, Q2)
    x = sample_surface(np.zeros(3), Q1, 1.0, 5000, rng) + sample_surface(np.zeros(3), Q2, 1.0, 5000, rng)
    assert np.max(np.einsum("bi,ij,bj->b", x, np.linalg.inv(Q), x)) <= 1 + 1e-9


def test_safety_table_errors_name_the_field(tmp_path):
    from mjadapt.safety.spec import parse_safety
    ok = {"horizon": 5, "backup_action": [-3.0],
          "constraints": {"collision": {"coefficients": {"d_rel": -1.0}, "bound": 0.0}}}
    spec = parse_safety("t.toml", ok, ["d_rel", "v"], [-3.0], [2.0], has_road=False)
    assert spec.horizon == 5 and spec.backup_action == (-3.0,) and spec.hard[0].name == "collision"
    assert spec.model_domain == () and not spec.hard[0].arrest
    bad = [({"horizon": 0}, "horizon"),
           ({"backup_action": [5.0]}, "backup_action"),
           ({"backup_action": "brake"}, "backup_action"),
           ({"constraints": {"c": {"coefficients": {"gap": 1.0}}}}, "unknown state 'gap'"),
           ({"constraints": {"c": {"kind": "road", "half_width": 1.0}}}, "declares no road"),
           ({"constraints": {"c": {"coefficients": {"d_rel": 1.0}, "hard": False}}}, "at least one constraint must be hard"),
           ({"model_domain": ["a_lead"]}, "model_domain: unknown state 'a_lead'"),
           ({"constraints": {"c": {"coefficients": {"d_rel": -1.0}}, "s": {"coefficients": {"v": 1.0},
                                                                        "hard": False, "arrest": True}}},
            r"\[safety.constraints.s\] arrest = True: only a hard halfspace"),
           ({"constraints": {"c": {"coefficients": {"d_rel": -1.0}, "clearance": -1.0}}}, "clearance = -1.0: must be non-negative"),
           ({"constraints": {"c": {"coefficients": {"d_rel": -1.0}}, "s": {"coefficients": {"v": 1.0},
                                                                        "hard": False, "clearance": 1.0}}},
            r"\[safety.constraints.s\] clearance = 1.0: only a hard constraint")]
    for change, words in bad:
        with pytest.raises(TaskError, match=words):
            parse_safety("t.toml", {**ok, **change}, ["d_rel", "v"], [-3.0], [2.0], has_road=False)


def test_every_task_declares_its_safety():
    from mjadapt.tasks import load_task, task_ids
    for tid in task_ids():
        task = load_task(tid)
        assert task.safety is not None and task.safety.hard, tid
        cons = build_constraints(task)
        s0 = np.asarray(task.episode.initial_state, float)
        assert all(c.values(s0[None])[0] <= 0 for c in cons if c.hard), tid   # the start is safe
