"""Issue #33, results at the edges: paths stay inside their folders (symlinks followed),
artifacts of the wrong dtype or shape are rebuilt, the bench report survives diverged
and missing points, output folders never lose or overwrite what mjadapt did not write,
and concurrent trainings of one artifact train once, bit for bit the same."""

from __future__ import annotations

import functools
import hashlib
import json
import os
import tempfile
import threading
import time
from pathlib import Path
from unittest import mock

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_edges_input import _one_error
from test_reliability import SETTINGS, _call, _files

from mjadapt import cache, outputs, paths, tasks
from mjadapt.schema import TaskError

#: Generated tests reset what they patch themselves (monkeypatch.context, fresh folders).
GEN = {**SETTINGS, "suppress_health_check": [HealthCheck.too_slow, HealthCheck.function_scoped_fixture]}


# ------------------------------------------------------------------ 1. one containment rule
@settings(max_examples=50, **GEN)
@given(links=st.lists(st.tuples(st.sampled_from(["in", "in/deep", "out"]), st.sampled_from(["d1", "d2"])),
                      max_size=3, unique_by=lambda t: t[1]),
       rel=st.sampled_from(["d1/f.xml", "d2/f.xml", "in/f.xml", "d1/deep/f.xml", "f.xml", "d2/d1/f.xml"]))
def test_contained_follows_every_symlink_and_refuses_what_leaves_the_folder(links, rel):
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        base, outside = root / "base", root / "outside"
        for folder in (base / "in" / "deep", outside / "deep"):
            folder.mkdir(parents=True)
        for target, name in links:   # base/<name> -> a folder inside base, or outside it
            dest = outside if target == "out" else base / target
            (base / name).symlink_to(dest, target_is_directory=True)
        real = os.path.realpath(base / rel)
        inside = Path(real).is_relative_to(base.resolve())
        if inside:
            assert paths.contained(base, rel, "x") == Path(real)
        else:
            with pytest.raises(paths.ContainmentError, match="outside"):
                paths.contained(base, rel, "x")


def _task_copy(folder: Path, tid: str = "linear-car", mjcf: str = "linear-car.xml") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    text = (paths.TASKS_DIR / f"{tid}.toml").read_text().replace(f'mjcf = "{tid}.xml"', f'mjcf = "{mjcf}"')
    (folder / f"{tid}.toml").write_text(text)
    return folder / f"{tid}.toml"


@pytest.mark.parametrize("layout", ["mjcf folder to elsewhere", "mjcf folder to /etc", "model file to elsewhere"])
def test_a_symlink_out_of_the_task_folder_is_refused(tmp_path, layout):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "ext.xml").write_text((paths.MJCF_DIR / "linear-car.xml").read_text())
    task_file = _task_copy(tmp_path / "tasks", mjcf="passwd" if "/etc" in layout else "ext.xml")
    mjcf = tmp_path / "tasks" / "mjcf"
    if layout == "mjcf folder to elsewhere":
        mjcf.symlink_to(elsewhere, target_is_directory=True)
    elif layout == "mjcf folder to /etc":
        mjcf.symlink_to("/etc", target_is_directory=True)
    else:
        mjcf.mkdir()
        (mjcf / "ext.xml").symlink_to(elsewhere / "ext.xml")
    code, stderr = _call(["run", str(task_file), "--method", "none", "--steps", "1", "--no-record",
                          "--out", str(tmp_path / "o")])
    assert "outside" in _one_error(code, stderr, ["mjcf"])
    assert not (tmp_path / "o").exists()


def test_symlinks_that_stay_inside_and_the_repository_layout_are_allowed(tmp_path):
    task_file = _task_copy(tmp_path / "repo" / "tasks")   # tasks/ + mjcf/ beside it
    (tmp_path / "repo" / "mjcf").mkdir()
    (tmp_path / "repo" / "mjcf" / "linear-car.xml").write_text((paths.MJCF_DIR / "linear-car.xml").read_text())
    assert tasks.load_task(task_file).mjcf_path("linear-car.xml") == (tmp_path / "repo" / "mjcf" / "linear-car.xml")
    inner = _task_copy(tmp_path / "own", mjcf="model.xml")   # mjcf/ -> models/ inside the task's folder
    (tmp_path / "own" / "models").mkdir()
    (tmp_path / "own" / "models" / "model.xml").write_text((paths.MJCF_DIR / "linear-car.xml").read_text())
    (tmp_path / "own" / "mjcf").symlink_to(tmp_path / "own" / "models", target_is_directory=True)
    assert tasks.check_model(tasks.load_task(inner)) == tmp_path / "own" / "models" / "model.xml"
    builtin = _task_copy(tmp_path / "alone")   # no mjcf/ anywhere near: the built-in model
    assert tasks.load_task(builtin).mjcf_path("linear-car.xml") == (paths.MJCF_DIR / "linear-car.xml").resolve()


def test_task_files_and_cache_artifacts_obey_the_same_rule(tmp_path, monkeypatch):
    elsewhere = tmp_path / "elsewhere"
    _task_copy(elsewhere)
    (tmp_path / "path").mkdir()
    (tmp_path / "path" / "linear-car.toml").symlink_to(elsewhere / "linear-car.toml")
    monkeypatch.setenv("MJADAPT_TASK_PATH", str(tmp_path / "path"))
    with pytest.raises(TaskError, match="outside"):
        tasks.load_task("linear-car")
    monkeypatch.delenv("MJADAPT_TASK_PATH")
    (tmp_path / "cache").mkdir()
    (tmp_path / "cache" / "linear-car").symlink_to(elsewhere, target_is_directory=True)
    monkeypatch.setattr(cache, "CACHE_DIR", tmp_path / "cache")
    with pytest.raises(TaskError, match="outside"):
        cache.artifact_path("policy", "linear-car", "training", "abc")


# ------------------------------------------------------------------ 7. artifacts: dtype and shape
@functools.lru_cache(maxsize=1)
def _artifacts():
    from mjadapt import policy, surrogates

    task = tasks.load_task("linear-car")
    pol = cache.load_any("policy", task.id, "training", policy.policy_key(task))
    sur = cache.load_any(surrogates.KIND, task.id, "deploy", surrogates.surrogate_key(task, "deploy"))
    return task, pol, sur


def _corrupt(a: np.ndarray, how: str) -> np.ndarray | None:
    if how == "int64":
        return a.astype(np.int64)
    if how == "other float":
        return a.astype(np.float32 if a.dtype == np.float64 else np.float64)
    if how == "bool":
        return a.astype(bool)
    if how == "flat":
        return a.reshape(-1) if a.ndim > 1 else a.reshape(1, -1)
    if how == "extra row":
        return np.concatenate([a, a[:1]]) if a.ndim and len(a) else np.zeros(3)
    return None   # dropped


@settings(max_examples=50, **GEN)
@given(which=st.sampled_from(["policy", "surrogates"]), index=st.integers(0, 10_000),
       how=st.sampled_from(["int64", "other float", "bool", "flat", "extra row", "drop"]))
def test_an_artifact_array_of_the_wrong_dtype_or_shape_is_unusable(which, index, how):
    from mjadapt import policy
    from mjadapt.surrogates import store

    task, pol, sur = _artifacts()
    arrays, meta = pol if which == "policy" else sur
    key = sorted(arrays)[index % len(arrays)]
    bad = _corrupt(arrays[key], how)
    changed = {k: v for k, v in arrays.items() if k != key}
    if bad is not None:
        changed[key] = bad
    with pytest.raises(ValueError) as info:
        if which == "policy":
            policy._from_arrays(task, changed)
        else:
            store._from_arrays(task, "deploy", "k", changed, meta)
    assert "\n" not in str(info.value)


class _Rebuild(Exception):
    pass


def test_int64_surrogate_weights_are_rebuilt_with_a_warning(tmp_path, monkeypatch):
    from mjadapt import surrogates

    task, _, (arrays, meta) = _artifacts()
    key = surrogates.surrogate_key(task, "deploy")
    weight = next(k for k in sorted(arrays) if k.startswith("mu/") and k.endswith("weight"))
    monkeypatch.setattr(cache, "CACHE_DIR", tmp_path)
    monkeypatch.setattr(cache, "shipped_path", lambda *a: tmp_path / "none.npz")
    cache.save(cache.artifact_path(surrogates.KIND, task.id, "deploy", key), key,
               {**arrays, weight: np.round(arrays[weight]).astype(np.int64)}, meta)
    monkeypatch.setattr(surrogates.store, "collect", lambda *a, **kw: (_ for _ in ()).throw(_Rebuild()))
    with pytest.warns(UserWarning, match=f"{weight} has dtype int64, expected float64") as record, \
            pytest.raises(_Rebuild):
        surrogates.load_or_train(task, "deploy", policy=object(), progress=False)
    assert len(record) == 1 and "rebuilding" in str(record[0].message)


# ------------------------------------------------------------------ 10. the report survives None
METRICS = ("tracking_error_mean", "tracking_error_max", "tracking_error_normalized", "path_error_mean",
           "solve_ms_median", "solve_ms_p95", "fallback_steps", "min_gap_m", "safe_gap_violation_s",
           "state_set_coverage", "state_set_coverage_uncalibrated", "reach_coverage", "certificate_failures",
           "certificate_volume_ratio", "certificate_volume_ratio_max", "certificate_soundness_outside",
           "certificate_self_check", "certificate_self_check_min", "action_total_variation",
           "compare_kept_policy_steps", "diverged_at")


@functools.lru_cache(maxsize=1)
def _quick_plan_task():
    return tasks.load_task("car")


@functools.lru_cache(maxsize=1)
def _quick_plan():
    from mjadapt.bench import plan
    return plan(tasks=["car"], methods=["none", "grid", "paper-sdp+cmp", "cem@10"], quick=True)


@settings(max_examples=40, **GEN)
@given(seed=st.integers(0, 2 ** 32 - 1), missing=st.floats(0, 0.5), null=st.floats(0, 1))
def test_the_bench_report_tolerates_diverged_and_missing_points(tmp_path_factory, seed, missing, null):
    """Rows as finished runs write them, with a fraction ``missing`` of the points absent and a
    fraction ``null`` of every metric null (a diverged point: no finite step)."""
    from mjadapt.bench import maps as maps_mod
    from mjadapt.bench import report, tables

    p, rng = _quick_plan(), np.random.default_rng(seed)

    def value():
        return None if rng.random() < null else float(rng.choice([0.0, rng.uniform(0, 50)]))

    def rows(jobs, extra):
        return [{"task": j.task, "variant": j.label, "seed": j.seed, "steps": j.steps, "method": m,
                 "components": None, "collided": [None, True, False][rng.integers(3)],
                 **{k: value() for k in METRICS}, **extra(j)}
                for j in jobs for m in j.methods if rng.random() >= missing]
    main = rows(p.main, lambda j: {})
    sweep = rows(p.sweep, lambda j: {"parameter": j.sweep[0], "value": j.sweep[1], "surrogate_variant": j.variant})
    maps = rows(p.maps, lambda j: {"map": j.map_name, "x": j.grid[0][0], "x_value": j.grid[0][1], "y": j.grid[1][0],
                                   "y_value": j.grid[1][1], "surrogate_variant": j.variant})
    out = tmp_path_factory.mktemp("report")
    loaded = {"car": _quick_plan_task()}
    status = {"quick": True, "git": None, "wall_s": 1.0, "cores": 2, "jobs": 1, "runs_executed": 0,
              "runs_reused": 0, "runs_total": len(p.jobs), "failures": {}, "backend": "local"}
    grids = maps_mod.ratio_grids(maps)
    with mock.patch.object(report, "load_task", loaded.__getitem__):   # the tables, not the loader, are tested
        text = report._readme(out, p, status, main, sweep, grids, None, {}, [])
    assert text.startswith("# mjadapt benchmark results") and "Shift sweep" in text
    tables.write_csv(out / "summary.csv", main)
    agg = tables.aggregate(main)
    tables.markdown_table(agg)
    for _, key in tables.FACTORIAL_METRICS:
        tables.factorial_table(agg, key)


# ------------------------------------------------------------------ 11/13. output folders
OURS = {"run": ("metrics.json", '{"task": "t", "runs": [], "complete": true}'),
        "bench": ("bench_status.json", '{"runs_total": 1, "runs_executed": 1}'),
        "train": ("train_report.json", '{"surrogates": {}, "policy": {}}')}
USER_FILES = ["summary.csv", "notes.txt", "README.md", "metrics.json", "plots", ".hidden", "recording.rrd",
              "bench_status.json", "train_report.json"]


@settings(max_examples=50, **GEN)
@given(user=st.lists(st.sampled_from(USER_FILES), unique=True, max_size=3),
       ours=st.sampled_from([None, "marker-run", "marker-bench", "marker-train", "run", "bench", "train"]),
       kind=st.sampled_from(outputs.KINDS))
def test_only_new_empty_or_own_folders_are_written(user, ours, kind):
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "out"
        folder.mkdir()
        for name in user:   # the user's own files, whatever their names
            if name == "plots":
                (folder / name).mkdir()
            else:
                (folder / name).write_text("the user's own file")
        owner = None
        if ours is not None and ours.startswith("marker-"):
            owner = ours.split("-")[1]
            (folder / outputs.MARKER).write_text(json.dumps({"kind": owner}))
        elif ours is not None and OURS[ours][0] not in user:
            owner = ours
            (folder / OURS[ours][0]).write_text(OURS[ours][1])
        before = {p: p.read_bytes() if p.is_file() else None for p in folder.rglob("*")}
        accepted = not before or owner == kind
        if accepted:
            outputs.check_folder(folder, kind)
        else:
            with pytest.raises(TaskError, match="--out"):
                outputs.check_folder(folder, kind)
        assert {p: p.read_bytes() if p.is_file() else None for p in folder.rglob("*")} == before


def test_run_bench_and_train_refuse_a_folder_they_did_not_write(tmp_path, monkeypatch):
    folder = tmp_path / "mine"
    folder.mkdir()
    (folder / "summary.csv").write_text("my numbers")
    (folder / "notes.txt").write_text("my notes")
    before = _files(folder), (folder / "summary.csv").read_text()
    for argv in (["run", "linear-car", "--method", "none", "--steps", "1", "--no-record"],
                 ["bench", "--quick", "--tasks", "linear-car", "--method", "none"],
                 ["train", "linear-car"]):
        code, stderr = _call([*argv, "--quiet", "--out", str(folder)])
        assert "not a mjadapt" in _one_error(code, stderr, ["--out"])
    assert (_files(folder), (folder / "summary.csv").read_text()) == before


@pytest.mark.slow
def test_an_interrupted_rerun_keeps_the_finished_result(tmp_path, monkeypatch):
    from mjadapt import run as run_mod

    out = tmp_path / "run"
    run_mod.execute("linear-car", methods=["none", "grid"], steps=3, out=out, progress=False)
    finished = {n: (out / n).read_bytes() for n in run_mod.FINAL}
    real, calls = run_mod.run_method, []

    def interrupted_second(*a, **kw):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*a, **kw)
    monkeypatch.setattr(run_mod, "run_method", interrupted_second)
    with pytest.raises(KeyboardInterrupt):
        run_mod.execute("linear-car", methods=["none", "grid"], steps=3, out=out, progress=False)
    assert {n: (out / n).read_bytes() for n in run_mod.FINAL} == finished   # nothing lost or changed
    partial = json.loads((out / "metrics.partial.json").read_text())
    assert partial["complete"] is False and [r["method"] for r in partial["runs"]] == ["none"]
    assert (out / "recording.partial.rrd").is_file()
    monkeypatch.setattr(run_mod, "run_method", real)
    _, result = run_mod.execute("linear-car", methods=["none"], steps=2, out=out, record=False, progress=False)
    assert json.loads((out / "metrics.json").read_text())["runs"][0]["method"] == "none" and result["complete"]
    assert not any((out / n).exists() for n in (*run_mod.PARTIAL, "recording.rrd"))   # ours, and stale


def test_a_folder_in_use_by_another_command_is_refused(tmp_path):
    held = outputs.claim(tmp_path / "o", "run")
    code, stderr = _call(["run", "linear-car", "--method", "none", "--steps", "1", "--no-record", "--quiet",
                          "--out", str(tmp_path / "o")])
    assert "in use" in _one_error(code, stderr, ["--out"])
    held.release()
    outputs.claim(tmp_path / "o", "run").release()


# ------------------------------------------------------------------ 12. one artifact, trained once
def test_claim_serialises_and_says_when_another_process_wrote_meanwhile(tmp_path):
    path = tmp_path / "a.npz"
    order = []

    def first():
        with cache.claim(path) as changed:
            order.append(("first", changed))
            time.sleep(0.3)
            path.write_bytes(b"trained")

    t = threading.Thread(target=first)
    t.start()
    time.sleep(0.1)
    with cache.claim(path, since=None) as changed:
        order.append(("second", changed, path.read_bytes()))
    t.join()
    assert order[0] == ("first", False) and order[1][0] == "second" and order[1][2] == b"trained"


def _tiny(task):
    import dataclasses
    return dataclasses.replace(task, id="tiny-car", policy=dataclasses.replace(task.policy, iterations=3, batch=2,
                                                                              hidden=(4,)))


@pytest.mark.slow
def test_concurrent_trainings_of_one_policy_train_it_once(tmp_path, monkeypatch):
    from mjadapt import policy

    monkeypatch.setattr(cache, "CACHE_DIR", tmp_path)
    task = _tiny(tasks.load_task("linear-car"))
    real, trained = policy.train_policy, []

    def slow_train(*a, **kw):
        trained.append(1)
        time.sleep(0.5)
        return real(*a, **kw)
    monkeypatch.setattr(policy, "train_policy", slow_train)
    results = []
    threads = [threading.Thread(target=lambda: results.append(policy.load_or_train(task, progress=False)))
               for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(trained) == 1 and len(results) == 2
    assert sorted(r.report["cached"] for r in results) == [False, True]
    np.testing.assert_array_equal(results[0].tau_opt, results[1].tau_opt)


def test_least_squares_is_the_same_bits_on_every_call():
    """torch's default ?gelsy reads an uninitialised pivot array: its last bits varied by call."""
    from mjadapt.surrogates.fit import lstsq

    rng = np.random.default_rng(0)
    X = torch.as_tensor(np.c_[rng.normal(size=(670, 4)) * [0.3, 1, 3, 10], np.ones(670)])
    Y = torch.as_tensor(rng.normal(size=(670, 3)))
    digests = {hashlib.sha256(lstsq(X, Y).numpy().tobytes()).hexdigest() for _ in range(300)}
    assert len(digests) == 1
    np.testing.assert_allclose(lstsq(X, Y).numpy(), np.linalg.lstsq(X.numpy(), Y.numpy(), rcond=None)[0],
                               rtol=1e-10, atol=1e-12)


TINY = {"[policy]\nhidden = [64, 64]": "[policy]\nhidden = [8]",
        "iterations = 300\nbatch = 32": "iterations = 5\nbatch = 4",
        "[surrogate]\nmu_hidden = [10, 5]\nembed_dim = 0":
            "[surrogate]\nmu_hidden = [10, 5]\nembed_dim = 0\npolicy_rollouts = 2\nrandom_rollouts = 2\n"
            "calibration_rollouts = 1\ncovariance_states = 10\ncovariance_samples = 4\nepochs = 5\n"
            "deep_epochs = 2\ndeep_hidden = [16, 16]\nsigma_hidden = [8]"}


def _arrays(cache_dir: Path) -> dict[str, bytes]:
    out = {}
    for path in sorted(cache_dir.rglob("*.npz")):
        with np.load(path) as data:
            out.update({f"{path.name.split('-')[0]}/{k}": data[k].tobytes() for k in data.files if k != "__header__"})
    return out


@pytest.mark.slow
def test_two_processes_train_one_artifact_once_and_the_same_bits(tmp_path):
    import subprocess
    import sys

    text = (paths.TASKS_DIR / "linear-car.toml").read_text().replace('id = "linear-car"', 'id = "tiny"')
    for old, new in TINY.items():
        assert old in text
        text = text.replace(old, new)
    (tmp_path / "tiny.toml").write_text(text)
    base = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1]), "MJADAPT_TORCH_THREADS": "1"}

    caches = [tmp_path / "shared", tmp_path / "shared", tmp_path / "apart"]
    procs = [subprocess.Popen([sys.executable, "-m", "mjadapt.cli", "train", str(tmp_path / "tiny.toml"), "--quiet",
                               "--out", str(tmp_path / f"report{i}")], env={**base, "MJADAPT_CACHE": str(c)},
                              cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i, c in enumerate(caches)]   # all three at once
    for p in procs:
        _, err = p.communicate(timeout=900)
        assert p.returncode == 0, err
    reports = [json.loads((tmp_path / f"report{i}" / "train_report.json").read_text()) for i in range(3)]
    # the two on one cache: one trains, the other waits and loads its result
    assert sorted(r["cached"] for r in reports[:2]) == [False, True] and reports[2]["cached"] is False
    # pi*, the surrogates and their world-tube calibration ([safety]), each written once
    assert len(list(caches[0].rglob("*.npz"))) == 3
    # the two trainings that ran side by side (one per cache) are the same bit for bit
    shared, apart = _arrays(caches[0]), _arrays(caches[2])
    assert shared.keys() == apart.keys()
    assert [k for k in shared if shared[k] != apart[k]] == []
