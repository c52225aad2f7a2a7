"""Recording round trips (mjadapt.recording, rerun-sdk 0.41): write synthetic runs, read them back."""

from __future__ import annotations

import json
import os
import time

import numpy as np
import pytest

from mjadapt.recording import (
    METHOD_COLORS,
    Recorder,
    RecordingError,
    inspect_recording,
    method_color,
    read_scalar_series,
)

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
                       error=float(np.linalg.norm(ref[t] - s)), solve_ms=None if m == "none" else 1.0 + 0.01 * t)
            if m != "none":
                row["state_set"] = None if t % 7 == 0 else (s, _spd(rng, 4))
                row["reach_set"] = (ref[t + 1], _spd(rng, 4, 0.01))
            row["body_pose"] = (np.array([s[0], s[1], 0.3]), np.array([np.cos(t / 20), 0, 0, np.sin(t / 20)]))
            rows.append(row)
        runs[m] = rows
    return ref, runs


def _record(path, ref, runs, *, raise_after=None, exc=None, metrics=None):
    methods = list(runs)
    with Recorder(path, task="car", variant="deploy", env="deployment", seed=0, methods=methods,
                  state_names=STATE_NAMES, action_names=["phi"], dt=DT, scene="car",
                  planar_indices=(0, 1), ellipsoid_indices=(0, 1, 2)) as rec:
        rec.log_reference(ref)
        T = len(next(iter(runs.values())))
        for t in range(T):
            if raise_after is not None and t == raise_after:
                raise exc
            for m in methods:
                rec.log_step(m, **runs[m][t])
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
    rec = _record(path, ref, runs, metrics=metrics)
    return path, ref, runs, metrics, rec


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


def test_ellipsoid_entities_and_geometry(recorded):
    path, _, runs, _, _ = recorded
    ents = inspect_recording(path)["entities"]
    for kind in ("state_set", "reach_set"):
        assert "Ellipsoids3D:half_sizes" in ents[f"world/paper-sdp/{kind}"]
        assert "LineStrips2D:strips" in ents[f"plane/paper-sdp/{kind}"]
        assert f"world/none/{kind}" not in ents                 # never given for `none`
    assert "Boxes3D:centers" in ents["world/none/car"]
    assert "LineStrips3D:strips" in ents["world/reference"]
    assert "LineStrips2D:strips" in ents["plane/reference"]
    assert "LineStrips2D:strips" in ents["plane/none/path"]

    I, P = [0, 1, 2], [0, 1]
    for kind in ("state_set", "reach_set"):
        half = _column_rows(path, "/world/paper-sdp/" + kind, "Ellipsoids3D:half_sizes")
        quat = _column_rows(path, "/world/paper-sdp/" + kind, "Ellipsoids3D:quaternions")
        cent = _column_rows(path, "/world/paper-sdp/" + kind, "Ellipsoids3D:centers")
        strips = _column_rows(path, "/plane/paper-sdp/" + kind, "LineStrips2D:strips")
        for t in (3, 15, 29):
            c, S = runs["paper-sdp"][t][kind]
            R = _quat_to_mat(quat[t][0])
            h = np.asarray(half[t][0])
            np.testing.assert_allclose(R @ np.diag(h**2) @ R.T, S[np.ix_(I, I)], atol=1e-5)
            np.testing.assert_allclose(cent[t][0], c[I], rtol=1e-6)
            # planar ellipse = boundary of the projection (2x2 sub-block), y stored negated
            pts = np.asarray(strips[t][0], dtype=float)
            pts[:, 1] *= -1
            d = pts - c[P]
            q = np.einsum("pi,ij,pj->p", d, np.linalg.inv(S[np.ix_(P, P)]), d)
            np.testing.assert_allclose(q, 1.0, atol=1e-4)
    # steps without a state set (t % 7 == 0, after one with a set) log an empty batch: no stale ellipsoid
    half = _column_rows(path, "/world/paper-sdp/state_set", "Ellipsoids3D:half_sizes")
    assert half[7] == [] and half[14] == [] and len(half[8]) == 1
    assert 0 not in half                                         # nothing before the first set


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
    for o in [f"series/state/{i}" for i in range(4)] + ["series/action", "series/error", "series/solve_ms",
                                                        "plane", "world"]:
        assert o in origins, (o, origins)
    assert "2D" in classes and "3D" in classes and "TimeSeries" in classes
    assert inspect_recording(path)["blueprints"] == 1


def test_inspect_summary_and_metrics_round_trip(recorded):
    path, ref, runs, metrics, rec = recorded
    info = inspect_recording(path)
    assert info["application_id"] == "mjadapt"
    assert info["recording_id"] == rec.recording_id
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
    steps, vals = read_scalar_series(path, "series/state/0/paper-sdp")
    np.testing.assert_array_equal(steps, np.arange(12))
    np.testing.assert_array_equal(vals, [r["state"][0] for r in runs["paper-sdp"][:12]])
    assert "plane/paper-sdp/path" in info["entities"]


def test_close_is_idempotent_and_log_after_close_fails(tmp_path):
    path = tmp_path / "r.rrd"
    rec = Recorder(path, task="linear-car", variant="deploy", env="deployment", seed=3, methods=["none"],
                   state_names=["p", "v", "a"], action_names=["u"], dt=0.1, scene="linear-car")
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
                  scene="cruise", ellipsoid_indices=(0, 1, 2)) as rec:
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
                f"road/{m}/ego", f"road/{m}/lead", f"road/{m}/safe"} <= set(ents)
    steps, gap = read_scalar_series(path, "series/gap/grid")
    np.testing.assert_allclose(gap, 40 + 0.5 * steps - 1)
    _, act = read_scalar_series(path, "series/action/grid")
    assert act.shape == (T, 2)
    np.testing.assert_array_equal(act[0], [0.5, -1.0])


def test_method_colours_fixed_and_stable():
    assert method_color("paper-sdp") == METHOD_COLORS["paper-sdp"]
    assert len({METHOD_COLORS[m] for m in METHOD_COLORS}) == len(METHOD_COLORS)
    c = method_color("my-new-method")
    assert c == method_color("my-new-method") and all(0 <= v <= 255 for v in c)


def test_logging_500_steps_7_methods_is_fast(tmp_path):
    methods = ["none", "paper-sdp", "lifted-sdp", "pso", "pso-deep", "grid", "sim-oracle"]
    T, n = 500, 4
    rng = np.random.default_rng(0)
    ref = rng.normal(size=(T + 1, n))
    S = _spd(rng, n)
    states = ref[:T, None, :] + 0.01 * rng.normal(size=(T, len(methods), n))
    quat = np.array([1.0, 0, 0, 0])
    path = tmp_path / "big.rrd"
    t0 = time.perf_counter()
    with Recorder(path, task="car", variant="deploy", env="deployment", seed=0, methods=methods,
                  state_names=STATE_NAMES, action_names=["phi"], dt=DT, scene="car",
                  planar_indices=(0, 1), ellipsoid_indices=(0, 1, 2)) as rec:
        rec.log_reference(ref)
        for t in range(T):
            for k, m in enumerate(methods):
                s = states[t, k]
                rec.log_step(m, t, s, np.array([0.1]), 0.5, solve_ms=2.0, state_set=(s, S),
                             reach_set=(ref[t + 1], S), body_pose=(np.r_[s[:2], 0.3], quat))
    elapsed = time.perf_counter() - t0
    print(f"logging {T} steps x {len(methods)} methods: {elapsed:.2f} s, {path.stat().st_size / 1e6:.1f} MB")
    assert elapsed < 5.0
    assert inspect_recording(path)["steps"] == T


def test_long_episode_spans_several_send_blocks(tmp_path):
    """More steps than one buffered block; a set gap across the block boundary still clears the view."""
    T, n = 1100, 4
    rng = np.random.default_rng(2)
    S = _spd(rng, n)
    path = tmp_path / "long.rrd"
    with Recorder(path, task="car", variant="deploy", env="deployment", seed=0, methods=["lifted-sdp"],
                  state_names=STATE_NAMES, action_names=["phi"], dt=DT, scene="car",
                  planar_indices=(0, 1), ellipsoid_indices=(0, 1, 2)) as rec:
        for t in range(T):
            s = np.full(n, 0.001 * t)
            gap = 505 <= t < 530
            rec.log_step("lifted-sdp", t, s, None if t == 0 else np.array([0.0]), 0.0,
                         state_set=None if gap else (s, S))
    steps, vals = read_scalar_series(path, "series/state/0/lifted-sdp")
    np.testing.assert_array_equal(steps, np.arange(T))
    np.testing.assert_allclose(vals, 0.001 * np.arange(T))
    assert len(read_scalar_series(path, "series/action/lifted-sdp")[0]) == T - 1
    half = _column_rows(path, "/world/lifted-sdp/state_set", "Ellipsoids3D:half_sizes")
    assert half[505] == [] and 506 not in half and len(half[530]) == 1 and len(half[504]) == 1
    assert len(half) == T - 25 + 1


def test_chassis_box_follows_body_pose(recorded):
    """Boxes3D at world/<m>/car: MuJoCo wxyz quaternion stored as xyzw, box centre = pos + R offset."""
    from mjadapt.recording import CAR_BOX_OFFSET

    path, _, runs, _, _ = recorded
    cent = _column_rows(path, "/world/none/car", "Boxes3D:centers")
    quat = _column_rows(path, "/world/none/car", "Boxes3D:quaternions")
    for t in (0, 10, 29):
        pos, (w, x, y, z) = runs["none"][t]["body_pose"]
        np.testing.assert_allclose(quat[t][0], [x, y, z, w], atol=1e-6)
        R = _quat_to_mat([x, y, z, w])
        np.testing.assert_allclose(cent[t][0], pos + R @ np.asarray(CAR_BOX_OFFSET), atol=1e-5)
