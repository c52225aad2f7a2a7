"""Recording round trips (mjadapt.recording, rerun-sdk 0.41): write synthetic runs, read them back."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from mjadapt.recording import (
    METHOD_COLORS,
    Recorder,
    RecordingError,
    compare_recordings,
    inspect_recording,
    method_color,
    method_entity,
    read_events,
    read_scalar_series,
    summary_text,
)
from mjadapt.geometry import distance_to_polyline
from mjadapt.scenarios.scene import Scene, scene_named

DT = 0.01
STATE_NAMES = ["x", "y", "sin_theta", "cos_theta"]


@pytest.fixture(scope="module", autouse=True)
def _rerun_sandbox(tmp_path_factory):
    """Keep Rerun's config/data (analytics id etc.) out of the user's home; force logging on."""
    home = tmp_path_factory.mktemp("rerun-home")
    keys = ("XDG_CONFIG_HOME", "XDG_DATA_HOME", "RERUN")
    saved = {k: os.environ.get(k) for k in keys}
    os.environ["XDG_CONFIG_HOME"] = str(home / "config")
    os.environ["XDG_DATA_HOME"] = str(home / "data")
    os.environ.pop("RERUN", None)
    yield
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


def _spd(rng, n, scale=0.05):
    A = rng.normal(size=(n, n))
    return scale * (A @ A.T + 0.1 * np.eye(n))


def _synthetic(T=30, methods=("none", "paper-sdp"), seed=0):
    """Reference and per-method step data; `none` has no sets, others skip the state set every 7th step."""
    rng = np.random.default_rng(seed)
    th = np.linspace(0, 1.0, T + 1)
    ref = np.stack([5 * th, 2 * th**2, np.sin(th), np.cos(th)], axis=1)
    runs = {}
    for k, m in enumerate(methods):
        rows = []
        for t in range(T):
            s = ref[t] + 0.05 * (k + 1) * rng.normal(size=4)
            row = dict(step=t, state=s, action=np.array([0.1 * np.sin(t + k)]),
                       policy_action=np.array([0.2 * np.cos(t)]),
                       error=float(np.linalg.norm(ref[t] - s)), solve_ms=None if m == "none" else 1.0 + 0.01 * t)
            if m != "none":
                row["state_set"] = None if t % 7 == 0 else (s + (0.0 if t != 20 else 10.0), _spd(rng, 4))
                row["reach_set"] = (ref[t + 1], _spd(rng, 4, 0.01))
            row["body_pose"] = (np.array([s[0], s[1], 0.3]), np.array([np.cos(t / 20), 0, 0, np.sin(t / 20)]))
            rows.append(row)
        runs[m] = rows
    return ref, runs


def _record(path, ref, runs, *, raise_after=None, exc=None, metrics=None, components=None, events=()):
    methods = list(runs)
    with Recorder(path, task="car", variant="deploy", env="deployment", seed=0, methods=methods,
                  state_names=STATE_NAMES, action_names=["phi"], dt=DT, scene=scene_named("car"),
                  planar_indices=(0, 1), components=components) as rec:
        rec.log_reference(ref)
        T = len(next(iter(runs.values())))
        for t in range(T):
            if raise_after is not None and t == raise_after:
                raise exc
            for m in methods:
                rec.log_step(m, **runs[m][t])
        for ev in events:
            rec.log_event(*ev)
        if metrics is not None:
            rec.log_metrics(metrics)
    return rec


def _chunks(path, entity):
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    store = reader.store(store=reader.recordings()[0])
    return [c for c in store.stream().filter(content=entity).to_chunks() if c.entity_path == entity]


def _column_rows(path, entity, component):
    """{step: list of instances} for one component of one entity."""
    out = {}
    for c in _chunks(path, entity):
        rb = c.to_record_batch()
        if component not in rb.schema.names:
            continue
        for s, v in zip(rb.column("step").to_pylist(), rb.column(component).to_pylist()):
            out[s] = v
    return out


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    ref, runs = _synthetic()
    path = tmp_path_factory.mktemp("rec") / "recording.rrd"
    metrics = {"task": "car", "variant": "deploy", "env": "deployment", "seed": 0, "steps": 30,
               "runs": [{"method": "none", "tracking_error_mean": np.float64(0.25), "certificate_self_check": None,
                         "collided": False},
                        {"method": "paper-sdp", "tracking_error_mean": 0.125, "certificate_self_check": 1.0,
                         "collided": False}]}
    rec = _record(path, ref, runs, metrics=metrics, components=COMPONENTS,
                  events=[("paper-sdp", 5, "kept_policy", "comparison chose pi*"),
                          ("paper-sdp", 9, "fallback", "solver: infeasible")])
    return path, ref, runs, metrics, rec


COMPONENTS = {"paper-sdp": {"optimiser": "paper-sdp", "model": "mu", "horizon": 1, "compare": True}}


def test_series_read_back_equal_logged_values(recorded):
    path, ref, runs, _, _ = recorded
    for i in range(4):
        steps, vals = read_scalar_series(path, f"series/state/{i}/reference")
        np.testing.assert_array_equal(steps, np.arange(len(ref)))
        np.testing.assert_array_equal(vals, ref[:, i])
    for m, rows in runs.items():
        for i in range(4):
            steps, vals = read_scalar_series(path, f"series/state/{i}/{m}")
            np.testing.assert_array_equal(steps, np.arange(len(rows)))
            np.testing.assert_array_equal(vals, [r["state"][i] for r in rows])
        _, err = read_scalar_series(path, f"series/error/{m}")
        np.testing.assert_array_equal(err, [r["error"] for r in rows])
        _, act = read_scalar_series(path, f"series/action/{m}")
        np.testing.assert_array_equal(act, [r["action"][0] for r in rows])
    with pytest.raises(RecordingError):
        read_scalar_series(path, "series/solve_ms/none")       # never given a solve time
    steps, solve = read_scalar_series(path, "series/solve_ms/paper-sdp")
    np.testing.assert_allclose(solve, 1.0 + 0.01 * steps)


def test_sim_time_is_step_times_dt_exactly(recorded):
    path = recorded[0]
    (chunk,) = [c for c in _chunks(path, "/series/error/paper-sdp") if not c.is_static]
    rb = chunk.to_record_batch()
    assert sorted(chunk.timeline_names) == ["sim_time", "step"]
    steps = np.asarray(rb.column("step").to_pylist())
    nanos = rb.column("sim_time").cast("int64").to_numpy()
    np.testing.assert_array_equal(nanos, np.round(steps * DT * 1e9).astype(np.int64))


def _quat_to_mat(q):
    x, y, z, w = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def test_one_frame_per_view_entity_layout(recorded):
    """world/ holds only the physical scene, state_space/ only the planar state projection."""
    ents = inspect_recording(recorded[0])["entities"]
    world = {p for p in ents if p.startswith("world/")}
    assert world == {"world/road", "world/reference", "world/none/chassis", "world/none/wheels", "world/none/path",
                     "world/paper-sdp/chassis", "world/paper-sdp/wheels", "world/paper-sdp/path"}
    assert not any("Ellipsoids3D" in " ".join(ents[p]) or "Points3D" in " ".join(ents[p]) for p in world)
    for kind in ("state_set", "reach_set"):
        assert "LineStrips2D:strips" in ents[f"state_space/paper-sdp/{kind}"]
        assert f"state_space/none/{kind}" not in ents                 # never given for `none`
    for p in ("state_space/reference", "state_space/none/path"):
        assert "LineStrips2D:strips" in ents[p]
    assert "Points2D:positions" in ents["state_space/reference/now"]
    assert "Points2D:positions" in ents["state_space/paper-sdp/state"]
    for m in ("none", "paper-sdp"):
        for p in (f"series/action/{m}", f"series/action/{m}/pi_star", f"series/error/{m}", f"series/path_error/{m}"):
            assert "Scalars:scalars" in ents[p], p


def test_planar_ellipses_are_exact_projections(recorded):
    path, _, runs, _, _ = recorded
    P = [0, 1]
    for kind in ("state_set", "reach_set"):
        strips = _column_rows(path, "/state_space/paper-sdp/" + kind, "LineStrips2D:strips")
        for t in (3, 15, 29):
            c, S = runs["paper-sdp"][t][kind]
            pts = np.asarray(strips[t][0], dtype=float)
            pts[:, 1] *= -1                                            # y stored negated (y up)
            d = pts - c[P]
            q = np.einsum("pi,ij,pj->p", d, np.linalg.inv(S[np.ix_(P, P)]), d)
            np.testing.assert_allclose(q, 1.0, atol=1e-4)            # boundary of the 2x2 marginal
    # steps without a state set (t % 7 == 0, after one with a set) log an empty batch: no stale ellipse
    strips = _column_rows(path, "/state_space/paper-sdp/state_set", "LineStrips2D:strips")
    assert strips[7] == [] and strips[14] == [] and len(strips[8]) == 1
    assert 0 not in strips                                         # nothing before the first set


def test_pi_star_action_and_path_error_read_back(recorded):
    path, ref, runs, _, _ = recorded
    for m, rows in runs.items():
        _, pi = read_scalar_series(path, f"series/action/{m}/pi_star")
        np.testing.assert_array_equal(pi, [r["policy_action"][0] for r in rows])
        _, pe = read_scalar_series(path, f"series/path_error/{m}")
        S = np.array([r["state"] for r in rows])
        np.testing.assert_allclose(pe, distance_to_polyline(S[:, :2], ref[:, :2]))
    np.testing.assert_allclose(distance_to_polyline(np.array([[0.5, 1.0]]), np.array([[0.0, 0.0], [1.0, 0.0]])), [1.0])


def test_decision_events_are_marked(recorded):
    path = recorded[0]
    ev = read_events(path)
    kept = [e for e in ev if e["kind"] == "kept_policy"]
    assert [(e["method"], e["step"], e["level"]) for e in kept] == [("paper-sdp", 5, "INFO")]
    assert "comparison chose pi*" in kept[0]["text"]
    fb = [e for e in ev if e["kind"] == "fallback"]
    assert [(e["step"], e["level"]) for e in fb] == [(9, "WARN")] and "infeasible" in fb[0]["text"]
    # the recorder checks the real state against the set predicted for it: at t = 20 it is 10 away
    out = {(e["method"], e["step"]) for e in ev if e["kind"] == "outside_state_set"}
    assert out == {("paper-sdp", 20)}
    # and as markers on the tracking-error curve, at that step's error
    steps, vals = read_scalar_series(path, "series/error/paper-sdp/events/kept_policy")
    assert steps.tolist() == [5] and vals[0] == recorded[2]["paper-sdp"][5]["error"]
    info = inspect_recording(path)
    assert info["events"]["paper-sdp"] == {"fallback": 1, "kept_policy": 1, "outside_state_set": 1}
    assert "TextLog:text" in info["entities"]["events/paper-sdp"]


def test_log_event_rejects_unknown_kind_and_dedups(tmp_path):
    rec = Recorder(tmp_path / "e.rrd", task="linear-car", variant="deploy", env="deployment", seed=0,
                   methods=["none"], state_names=["p", "v", "a"], action_names=["u"], dt=0.1,
                   scene=scene_named("linear-car"))
    with pytest.raises(ValueError, match="unknown event kind"):
        rec.log_event("none", 1, "oops", "")
    rec.log_event("none", 1, "diverged", "state not finite")
    rec.log_event("none", 1, "diverged", "again")
    rec.close()
    assert [(e["kind"], e["level"]) for e in read_events(tmp_path / "e.rrd")] == [("diverged", "CRITICAL")]


def test_exactly_one_blueprint_with_series_views(recorded):
    from rerun.chunk import RrdReader

    path = recorded[0]
    reader = RrdReader(path)
    assert len(reader.recordings()) == 1
    (bp,) = reader.blueprints()
    origins, classes = [], []
    for c in reader.stream(store=bp).to_chunks():
        rb = c.to_record_batch()
        if "ViewBlueprint:space_origin" in rb.schema.names:
            origins += [v[0] for v in rb.column("ViewBlueprint:space_origin").to_pylist() if v]
            classes += [v[0] for v in rb.column("ViewBlueprint:class_identifier").to_pylist() if v]
    for o in [f"series/state/{i}" for i in range(4)] + ["series/action", "series/error", "series/path_error",
                                                        "series/solve_ms", "state_space", "world", "events"]:
        assert o in origins, (o, origins)
    assert {"2D", "3D", "TimeSeries", "TextLog"} <= set(classes)
    by_origin = dict(zip(origins, classes))
    assert by_origin["world"] == "3D" and by_origin["state_space"] == "2D"
    assert inspect_recording(path)["blueprints"] == 1


def test_inspect_summary_and_metrics_round_trip(recorded):
    path, ref, runs, metrics, rec = recorded
    info = inspect_recording(path)
    assert info["application_id"] == "mjadapt-car" == rec.application_id
    assert info["recording_id"] == rec.recording_id
    assert (info["task"], info["variant"], info["complete"]) == ("car", "deploy", True)
    assert info["components"]["paper-sdp"] == COMPONENTS["paper-sdp"] and info["components"]["none"] == {}
    assert info["methods"] == ["none", "paper-sdp"]
    assert info["steps"] == 30
    assert info["metrics"] == json.loads(json.dumps(metrics, default=float))
    assert info["metrics"]["runs"][0]["certificate_self_check"] is None
    assert info["meta"]["complete"] is True and info["meta"]["steps"] == {"none": 30, "paper-sdp": 30}
    json.dumps(info)                                             # CLI can print it as JSON


def _other_app_rrd(path):
    import rerun as rr

    rec = rr.RecordingStream(application_id="someone-else", recording_id="x")
    rec.save(path)
    rec.log("a", rr.Scalars(1.0), static=True)
    rec.flush()
    rec.disconnect()


@pytest.mark.parametrize("kind", ["missing", "empty", "truncated", "garbage", "text", "foreign-app"])
def test_inspect_bad_files_raise_one_line_recording_error(recorded, tmp_path, kind):
    good = recorded[0]
    p = tmp_path / f"{kind}.rrd"
    if kind == "empty":
        p.write_bytes(b"")
    elif kind == "truncated":
        data = good.read_bytes()
        p.write_bytes(data[: len(data) // 2])
    elif kind == "garbage":
        p.write_bytes(np.random.default_rng(1).bytes(4096))
    elif kind == "text":
        p.write_text("step,value\n0,1.0\n" * 50)
    elif kind == "foreign-app":
        _other_app_rrd(p)
    for fn in (inspect_recording, lambda q: read_scalar_series(q, "series/error/none")):
        with pytest.raises(RecordingError) as ei:
            fn(p)
        msg = str(ei.value)
        assert "\n" not in msg and str(p) in msg, msg


@pytest.mark.parametrize("exc", [KeyboardInterrupt(), RuntimeError("solver blew up")])
def test_exception_inside_with_leaves_complete_file_and_no_temp(tmp_path, exc):
    ref, runs = _synthetic(T=30)
    path = tmp_path / "out" / "recording.rrd"
    with pytest.raises(type(exc)):
        _record(path, ref, runs, raise_after=12, exc=exc)
    assert path.is_file()
    assert [q.name for q in path.parent.iterdir()] == ["recording.rrd"]   # temp file moved, nothing left
    info = inspect_recording(path)                                          # complete: footer + manifest
    assert info["steps"] == 12 and info["metrics"] is None
    assert info["complete"] is False                                        # the run was interrupted
    assert "NO" in summary_text(info)
    steps, vals = read_scalar_series(path, "series/state/0/paper-sdp")
    np.testing.assert_array_equal(steps, np.arange(12))
    np.testing.assert_array_equal(vals, [r["state"][0] for r in runs["paper-sdp"][:12]])
    assert "state_space/paper-sdp/path" in info["entities"]


def test_close_is_idempotent_and_log_after_close_fails(tmp_path):
    path = tmp_path / "r.rrd"
    rec = Recorder(path, task="linear-car", variant="deploy", env="deployment", seed=3, methods=["none"],
                   state_names=["p", "v", "a"], action_names=["u"], dt=0.1, scene=scene_named("linear-car"))
    rec.log_step("none", 0, np.zeros(3), np.zeros(1), 0.0)
    rec.close()
    rec.close()
    assert inspect_recording(path)["steps"] == 1
    with pytest.raises(RecordingError):
        rec.log_step("none", 1, np.zeros(3), np.zeros(1), 0.0)


def test_cruise_extras_and_multi_action(tmp_path):
    path = tmp_path / "cruise.rrd"
    T = 25
    with Recorder(path, task="cruise", variant="deploy", env="deployment", seed=1, methods=["none", "grid"],
                  state_names=["int_verr", "verr", "v_ego"], action_names=["a_cmd", "dummy"], dt=0.1,
                  scene=scene_named("cruise")) as rec:
        rec.log_reference(np.zeros((T + 1, 3)))
        for t in range(T):
            for k, m in enumerate(["none", "grid"]):
                lead, ego = 50 + 2.5 * t, 10 + 2.0 * t + k
                rec.log_step(m, t, np.array([t, 1.0, 20.0]), np.array([0.5 * k, -1.0]), 0.1 * t,
                             extras={"gap": lead - ego, "safe_gap": 10 + 1.4 * 20.0, "lead_x": lead, "ego_x": ego,
                                     "v_lead": 25.0})
    info = inspect_recording(path)
    ents = info["entities"]
    for m in ("none", "grid"):
        assert {f"series/gap/{m}", f"series/gap/safe/{m}", f"series/extra/v_lead/{m}",
                f"world/{m}/ego", f"world/{m}/lead", f"world/{m}/safe"} <= set(ents)
    assert info["application_id"] == "mjadapt-cruise"
    steps, gap = read_scalar_series(path, "series/gap/grid")
    np.testing.assert_allclose(gap, 40 + 0.5 * steps - 1)
    _, act = read_scalar_series(path, "series/action/grid")
    assert act.shape == (T, 2)
    np.testing.assert_array_equal(act[0], [0.5, -1.0])


def test_a_scenario_without_a_scene_still_records_states_sets_and_events(tmp_path):
    """A toy scenario defines no scene: the default draws no world, everything else is recorded."""
    scene = scene_named("toy")
    assert type(scene) is Scene and scene.name == "toy" and scene.world_view is None
    rng = np.random.default_rng(4)
    T, names = 12, ["p", "q", "r"]
    ref = np.cumsum(rng.normal(size=(T + 1, 3)), axis=0)
    path = tmp_path / "toy.rrd"
    with Recorder(path, task="toy", variant="deploy", env="deployment", seed=0, methods=["none", "grid"],
                  state_names=names, action_names=["u"], dt=0.5, scene=scene) as rec:
        rec.log_reference(ref)
        for t in range(T):
            for m in ("none", "grid"):
                s = ref[t] + (0.1 if m == "grid" else 0.0)
                rec.log_step(m, t, s, None if t == 0 else np.array([0.1 * t]), float(t),
                             state_set=(s, _spd(rng, 3)), reach_set=(ref[t + 1], _spd(rng, 3, 0.01)),
                             extras={"speed": 2.0 * t})
        rec.log_event("grid", 3, "kept_policy", "chose pi*")
        rec.log_metrics({"task": "toy", "runs": [{"method": "grid", "tracking_error_mean": 0.5}]})
    info = inspect_recording(path)
    assert info["application_id"] == "mjadapt-toy" and info["complete"] is True and info["steps"] == T
    assert info["meta"]["scene"] == "toy" and info["meta"]["planar_indices"] == [0, 1]
    ents = info["entities"]
    assert not any(e.startswith("world/") for e in ents)                   # no world drawn
    for m in ("none", "grid"):
        for kind in ("state_set", "reach_set", "path", "state"):
            assert f"state_space/{m}/{kind}" in ents
        assert f"series/extra/speed/{m}" in ents and f"series/path_error/{m}" in ents
        steps, vals = read_scalar_series(path, f"series/state/1/{m}")
        np.testing.assert_array_equal(steps, np.arange(T))
        np.testing.assert_array_equal(vals, ref[:T, 1] + (0.1 if m == "grid" else 0.0))
    assert [(e["method"], e["step"], e["kind"]) for e in read_events(path)] == [("grid", 3, "kept_policy")]
    assert info["metrics"]["runs"][0]["tracking_error_mean"] == 0.5


def test_method_colours_fixed_and_stable():
    assert method_color("paper-sdp") == METHOD_COLORS["paper-sdp"]
    assert len({METHOD_COLORS[m] for m in METHOD_COLORS}) == len(METHOD_COLORS)
    c = method_color("my-new-method")
    assert c == method_color("my-new-method") and all(0 <= v <= 255 for v in c)


def test_logging_sends_in_blocks_not_per_step(tmp_path, monkeypatch):
    """log_step buffers: 500 steps x 7 methods reach Rerun in a few send_columns calls per
    entity (blocks of _FLUSH_ROWS rows), not one per step, and read back whole."""
    from mjadapt.recording import stream

    methods = ["none", "paper-sdp", "lifted-sdp", "pso", "pso-deep", "grid", "sim-oracle"]
    T, n = 500, 4
    rng = np.random.default_rng(0)
    ref = rng.normal(size=(T + 1, n))
    S = _spd(rng, n)
    states = ref[:T, None, :] + 0.01 * rng.normal(size=(T, len(methods), n))
    quat = np.array([1.0, 0, 0, 0])
    path = tmp_path / "big.rrd"
    calls: dict[str, int] = {}
    real_send = stream.Recorder.send

    def counting_send(self, entity, steps, columns):
        calls[entity] = calls.get(entity, 0) + 1
        return real_send(self, entity, steps, columns)

    monkeypatch.setattr(stream.Recorder, "send", counting_send)
    with Recorder(path, task="car", variant="deploy", env="deployment", seed=0, methods=methods,
                  state_names=STATE_NAMES, action_names=["phi"], dt=DT, scene=scene_named("car"),
                  planar_indices=(0, 1)) as rec:
        rec.log_reference(ref)
        for t in range(T):
            for k, m in enumerate(methods):
                s = states[t, k]
                rec.log_step(m, t, s, np.array([0.1]), 0.5, solve_ms=2.0, state_set=(s, S),
                             reach_set=(ref[t + 1], S), body_pose=(np.r_[s[:2], 0.3], quat),
                             policy_action=np.array([0.0]))
    blocks = -(-T // stream._FLUSH_ROWS)
    assert calls and max(calls.values()) <= blocks, max(calls.items(), key=lambda kv: kv[1])
    assert inspect_recording(path)["steps"] == T
    steps, values = read_scalar_series(path, "series/error/grid")
    assert len(steps) == T and np.allclose(values, 0.5)


def test_long_episode_spans_several_send_blocks(tmp_path):
    """More steps than one buffered block; a set gap across the block boundary still clears the view."""
    T, n = 1100, 4
    rng = np.random.default_rng(2)
    S = _spd(rng, n)
    path = tmp_path / "long.rrd"
    with Recorder(path, task="car", variant="deploy", env="deployment", seed=0, methods=["lifted-sdp"],
                  state_names=STATE_NAMES, action_names=["phi"], dt=DT, scene=scene_named("car"),
                  planar_indices=(0, 1)) as rec:
        for t in range(T):
            s = np.full(n, 0.001 * t)
            gap = 505 <= t < 530
            rec.log_step("lifted-sdp", t, s, None if t == 0 else np.array([0.0]), 0.0,
                         state_set=None if gap else (s, S))
    steps, vals = read_scalar_series(path, "series/state/0/lifted-sdp")
    np.testing.assert_array_equal(steps, np.arange(T))
    np.testing.assert_allclose(vals, 0.001 * np.arange(T))
    assert len(read_scalar_series(path, "series/action/lifted-sdp")[0]) == T - 1
    half = _column_rows(path, "/state_space/lifted-sdp/state_set", "LineStrips2D:strips")
    assert half[505] == [] and 506 not in half and len(half[530]) == 1 and len(half[504]) == 1
    assert len(half) == T - 25 + 1


def test_chassis_box_follows_body_pose(recorded):
    """Boxes3D at world/<m>/car: MuJoCo wxyz quaternion stored as xyzw, box centre = pos + R offset."""
    box_offset = [1.05, 0.0, 0.3]             # the default car's body box centre (mjcf/car.xml)
    path, _, runs, _, _ = recorded
    cent = _column_rows(path, "/world/none/chassis", "Boxes3D:centers")
    quat = _column_rows(path, "/world/none/chassis", "Boxes3D:quaternions")
    wheels = _column_rows(path, "/world/none/wheels", "Boxes3D:centers")
    for t in (0, 10, 29):
        pos, (w, x, y, z) = runs["none"][t]["body_pose"]
        np.testing.assert_allclose(quat[t][0], [x, y, z, w], atol=1e-6)
        R = _quat_to_mat([x, y, z, w])
        np.testing.assert_allclose(cent[t][0], pos + R @ np.asarray(box_offset), atol=1e-5)
        # rear-left wheel at the rear axle, track/2 to the left; front-left a wheelbase ahead of it
        np.testing.assert_allclose(wheels[t][0], pos + R @ [0, 0.75, 0], atol=1e-5)
        np.testing.assert_allclose(wheels[t][2], pos + R @ [2.1, 0.75, 0], atol=1e-5)


def test_method_specs_are_escaped_and_carry_properties(tmp_path):
    """A spec like grid@10+cmp is one entity path part; its components are properties of methods/<m>."""
    from rerun.chunk import RrdReader

    spec = "grid@10+cmp"
    comp = {"optimiser": "grid", "model": "mu", "horizon": 10, "compare": True}
    path = tmp_path / "spec.rrd"
    with Recorder(path, task="car", variant="deploy", env="deployment", seed=0, methods=[spec],
                  state_names=STATE_NAMES, action_names=["phi"], dt=DT, scene=scene_named("car"),
                  components={spec: comp}) as rec:
        rec.log_step(spec, 0, np.zeros(4), None, 0.0)
        rec.log_step(spec, 1, np.ones(4), np.array([0.1]), 1.0)
        rec.log_metrics({"task": "car", "variant": "deploy", "runs": [{"method": spec, "tracking_error_mean": 0.5}]})
    _, err = read_scalar_series(path, f"series/error/{method_entity(spec)}")
    np.testing.assert_array_equal(err, [0.0, 1.0])
    reader = RrdReader(path)
    store = reader.store(store=reader.recordings()[0])
    props = {}
    for c in store.stream().filter(content=f"/methods/{method_entity(spec)}").to_chunks():
        props.update({k: v[0][0] for k, v in c.to_record_batch().to_pydict().items() if not k.startswith("rerun.")})
    assert props == {"spec": spec, **comp, "tracking_error_mean": 0.5}
    run_props = [c.to_record_batch().to_pydict() for c in store.stream().filter(content="/__properties/run").to_chunks()]
    assert run_props and run_props[0]["task"] == [["car"]] and run_props[0]["seed"] == [[0]]


def test_compare_side_by_side_and_refuses_other_tasks(recorded, tmp_path):
    from mjadapt.recording import compare_text

    path, ref, runs, metrics, _ = recorded
    other = tmp_path / "b.rrd"
    m2 = json.loads(json.dumps(metrics, default=float))
    m2["runs"][1]["tracking_error_mean"] = 0.1
    _record(other, ref, runs, metrics=m2)
    cmp = compare_recordings(path, other)
    assert cmp["methods"]["paper-sdp"]["tracking_error_mean"] == [0.125, 0.1]
    assert "-0.025" in compare_text(cmp)
    cruise = tmp_path / "cruise.rrd"
    with Recorder(cruise, task="cruise", variant="deploy", env="deployment", seed=0, methods=["none"],
                  state_names=["a", "b", "c"], action_names=["u"], dt=0.1,
                  scene=scene_named("cruise")) as rec:
        rec.log_step("none", 0, np.zeros(3), None, 0.0)
    with pytest.raises(RecordingError, match="cannot compare") as ei:
        compare_recordings(path, cruise)
    assert "\n" not in str(ei.value)


def test_cli_inspect_summary_json_and_compare_refusal(recorded, tmp_path, capsys):
    from mjadapt.cli import main

    path = recorded[0]
    assert main(["inspect", str(path)]) == 0
    out = capsys.readouterr().out
    assert "task car, variant deploy" in out and "complete: yes" in out and "tracking_error_mean" in out
    assert "kept_policy 1" in out
    assert main(["inspect", str(path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["application_id"] == "mjadapt-car"
    lin = tmp_path / "lin.rrd"
    with Recorder(lin, task="linear-car", variant="deploy", env="deployment", seed=0, methods=["none"],
                  state_names=["p", "v", "a"], action_names=["u"], dt=0.1,
                  scene=scene_named("linear-car")) as rec:
        rec.log_step("none", 0, np.zeros(3), None, 0.0)
    assert main(["inspect", str(path), "--compare", str(lin)]) == 2
    err = capsys.readouterr().err
    assert "cannot compare" in err and len(err.strip().splitlines()) == 1


def test_mark_incomplete_and_missing_metrics_say_incomplete(tmp_path):
    for how in ("mark", "no-metrics"):
        path = tmp_path / f"{how}.rrd"
        rec = Recorder(path, task="linear-car", variant="deploy", env="deployment", seed=0, methods=["none"],
                       state_names=["p", "v", "a"], action_names=["u"], dt=0.1,
                       scene=scene_named("linear-car"))
        rec.log_step("none", 0, np.zeros(3), None, 0.0)
        if how == "mark":
            rec.log_metrics({"runs": []})
            rec.mark_incomplete()
        rec.close()
        assert inspect_recording(path)["complete"] is False, how


def test_real_run_marks_every_kept_policy_step(tmp_path):
    """paper-sdp+cmp on the car: one kept_policy event per step eq. (12) chose pi*, at the row whose
    applied action is pi*'s; the recording knows the spec's components and stores all of metrics.json."""
    from mjadapt.run import execute

    out, result = execute("car", methods=["paper-sdp+cmp"], steps=12, out=tmp_path / "run", progress=False)
    path = out / "recording.rrd"
    (row,) = result["runs"]
    kept = [e for e in read_events(path) if e["kind"] == "kept_policy"]
    assert kept and len(kept) == row["compare_kept_policy_steps"]
    ent = method_entity("paper-sdp+cmp")
    _, applied = read_scalar_series(path, f"series/action/{ent}")
    _, pi = read_scalar_series(path, f"series/action/{ent}/pi_star")
    for e in kept:                                  # action rows are steps 1..T
        assert applied[e["step"] - 1] == pytest.approx(pi[e["step"] - 1])
    info = inspect_recording(path)
    assert info["application_id"] == "mjadapt-car" and info["complete"] is True
    assert info["components"]["paper-sdp+cmp"] == row["components"]
    assert info["metrics"] == json.loads((out / "metrics.json").read_text())
