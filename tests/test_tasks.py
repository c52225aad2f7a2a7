"""Task files: every file in tasks/ loads, both environments step, variants differ,
and the loader rejects each kind of bad field with one line naming it."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mjadapt.paths import TASKS_DIR
from mjadapt.scenarios import make_env
from mjadapt.schema import TaskError
from mjadapt.tasks import BenchSpec, load_task, load_task_file, task_ids

TASK_IDS = task_ids()


def test_the_three_paper_tasks_exist():
    assert {"car", "linear-car", "cruise"} <= set(TASK_IDS)


@pytest.mark.parametrize("task_id", TASK_IDS)
def test_both_environments_step_with_the_same_observation_layout(task_id):
    task = load_task(task_id)
    n, m = len(task.episode.state_names), len(task.episode.action_names)
    mid = (np.asarray(task.episode.action_low) + np.asarray(task.episode.action_high)) / 2
    for env_kind in ("training", "deployment"):
        env = make_env(task, env_kind, seed=0, steps=5)
        ts = env.reset()
        assert ts.observation["state"].shape == (n,)
        # the state is physical (no component depends on the variant's set-points)
        np.testing.assert_allclose(ts.observation["state"], task.episode.initial_state, atol=1e-6)
        assert env.action_spec().shape == (m,)
        for _ in range(5):
            ts = env.step(mid)
            assert np.all(np.isfinite(ts.observation["state"]))
        assert ts.last()


@pytest.mark.parametrize("task_id", TASK_IDS)
def test_snapshot_restore_reproduces_noisy_steps_exactly(task_id):
    """The oracle's contract: restore + step == step, bit for bit, noise and task state included."""
    task = load_task(task_id)
    low, high = np.asarray(task.episode.action_low), np.asarray(task.episode.action_high)
    rng = np.random.default_rng(0)
    for env_kind in ("deployment", "training"):
        env = make_env(task, env_kind, seed=3)
        env.reset()
        for _ in range(30):
            env.step(rng.uniform(low, high))
        snap = env.snapshot()
        actions = rng.uniform(low, high, size=(20, len(low)))
        first = [env.step(a).observation for a in actions]
        env.restore(snap)
        again = [env.step(a).observation for a in actions]
        for o1, o2 in zip(first, again):
            assert set(o1) == set(o2)
            for key in o1:
                np.testing.assert_array_equal(o1[key], o2[key], err_msg=f"{env_kind} {key}")


@pytest.mark.parametrize("task_id", TASK_IDS)
def test_variants_really_differ(task_id):
    task = load_task(task_id)
    assert {"deploy", "nominal"} <= set(task.variant_names)
    deploy, nominal = task.variant("deploy").deployment, task.variant("nominal").deployment
    assert deploy != nominal
    desc = task.describe()
    assert desc["training"] and desc["deployment"]
    for param, values in task.sweep:
        assert len(set(values)) == len(values) >= 2
        assert getattr(task.sweep_variant(param, values[0]).deployment, param) == values[0]


def _write(tmp_path: Path, text: str, name: str = "linear-car.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


BASE = (TASKS_DIR / "linear-car.toml").read_text()


@pytest.mark.parametrize("old,new,expect", [
    ("lag = 0.4\nmass", "lag = -0.4\nmass", "lag = -0.4"),                        # impossible value
    ("dt = 0.1", "dt = \"fast\"", "dt = 'fast': expected a number"),              # wrong type
    ("steps = 100\n", "steps = 100\nspeed_of_light = 3\n", "unknown key 'speed_of_light'"),
    ("action_high = [3.0]", "action_high = [-3.0]", "bounds are empty"),          # empty bounds
    ("mjcf = \"linear-car.xml\"\n", "", "missing field 'mjcf'"),                  # missing field
    ("[variants.nominal]     # MuJoCo with the training lag: the physics-only gap\nlag = 0.5",
     "[variants.other]\nlag = 0.5", "missing variant 'nominal'"),
    ("lag = [0.3, 0.4, 0.5, 0.6, 0.7]", "mass = [1.0]", "at least two numbers"),
    ("seeds = 10 ", "seeds = 0 ", "[bench] seeds = 0: must be in [1, 1000]"),
    ("[bench]", "[bench]\nquick_steps = 1.5\n#", "[bench] quick_steps = 1.5: expected an integer"),
    ("[bench]", "[bench]\nsweep = false\n#", "[bench] sweep = False: needs sweep_skip_reason"),
    ("[bench]", "[bench]\nsweep_skip_reason = \"x\"\n#", "sweep_skip_reason = 'x': only with sweep = false"),
    ("[bench]", "[bench]\npaper_collision_s = -1.0\n#", "paper_collision_s = -1.0: must be positive"),
    ("[bench]", "[bench]\nseed = 2\n#", "[bench]: unknown key 'seed'"),
    ("[bench]", "[bench]\nvariants = [\"nope\"]\n#", "[bench] variants: unknown variant 'nope'"),
    ("[bench]", "[bench]\nvariants = [\"deploy+tracking=path\"]\n#", "has no path to follow"),
    ("[objective]", "[objective]\ntracking = \"path\"", "[objective] tracking = 'path'"),
    ("dt = 0.1", "dt = 0.1\naction_rate_limit = [0.0]", "action_rate_limit = (0.0,): limits must be > 0"),
    ("dt = 0.1", "dt = 0.1\naction_rate_limit = [1.0, 2.0]", "action_rate_limit = (1.0, 2.0): needs 1 entries"),
    ("action_box = \"full\"", "action_box = 0.9", "action_box = 0.9: must be"),
])
def test_loader_rejects_bad_fields_in_one_line(tmp_path, old, new, expect):
    assert old in BASE
    path = _write(tmp_path, BASE.replace(old, new, 1))
    with pytest.raises(TaskError) as err:
        load_task_file(path)
    msg = str(err.value)
    assert expect in msg and "linear-car.toml" in msg and "\n" not in msg


def test_unknown_task_and_variant_name_the_culprit():
    with pytest.raises(TaskError, match="unknown task 'nope'"):
        load_task("nope")
    with pytest.raises(TaskError, match="unknown variant 'nope'"):
        load_task("linear-car").variant("nope")


@pytest.mark.slow
def test_cli_errors_are_one_line_without_traceback():
    for args in (["describe", "nope"], ["describe", "car", "--variant", "nope"],
                 ["run", "car", "--method", "nope", "--no-record"]):
        proc = subprocess.run([sys.executable, "-m", "mjadapt.cli", *args], capture_output=True, text=True)
        assert proc.returncode == 2
        assert "Traceback" not in proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1 and "nope" in proc.stderr


@pytest.mark.slow
def test_cli_list_and_describe():
    out = subprocess.run([sys.executable, "-m", "mjadapt.cli", "list"], capture_output=True, text=True,
                         check=True).stdout
    for tid in ("car", "linear-car", "cruise"):
        assert f"\n{tid}\n" in f"\n{out}" and "  deploy" in out
    import json
    desc = json.loads(subprocess.run([sys.executable, "-m", "mjadapt.cli", "describe", "cruise"],
                                     capture_output=True, text=True, check=True).stdout)
    assert desc["training"]["v_set"] != desc["deployment"]["v_set"]


def test_scenario_state_names_are_enforced(tmp_path):
    path = _write(tmp_path, BASE.replace('state_names = ["position", "velocity", "acceleration"]',
                                         'state_names = ["p", "v", "a"]'))
    with pytest.raises(TaskError, match="observes"):
        load_task_file(path)


def test_bench_tables_say_how_the_bench_treats_each_task():
    """The bench's per-task settings live in the task files ([bench]), defaults elsewhere."""
    assert load_task("linear-car").bench == BenchSpec(seeds=10, option_variants=("deploy+action_box=0.1",))
    assert load_task("car").bench.quick_steps == 150
    assert load_task("car").bench.variants == ("deploy+tracking=path", "slew-limited")
    cruise = load_task("cruise").bench
    assert (cruise.quick_steps, cruise.seeds, cruise.paper_collision_s) == (400, 5, 183.0)
    # enough seeds for the tables' 95 % intervals (#36): >= 10 on the car tasks, >= 5 on cruise
    assert all(load_task(t).bench.seeds >= 10 for t in ("car", "car2", "linear-car"))
    for tid in ("car2", "cruise"):
        bench = load_task(tid).bench
        assert not bench.sweep and bench.sweep_skip_reason


# ------------------------------------------------------------------------- scenario modules
TOY_SCENARIO = ("from mjadapt.scenarios.linear_car import (STATE_NAMES, DeploymentParams, DeploymentTask,\n"
                "    ObjectiveParams, TrainingModel, TrainingParams, make_physics, policy_cost)\n")


@pytest.fixture
def toy_package(tmp_path, monkeypatch):
    """An importable package ``toy_pkg`` outside mjadapt (removed from sys.modules after)."""
    pkg = tmp_path / "toy_pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    monkeypatch.syspath_prepend(str(tmp_path))
    yield pkg
    for name in [m for m in sys.modules if m == "toy_pkg" or m.startswith("toy_pkg.")]:
        del sys.modules[name]


def _toy_task(tmp_path: Path, scenario: str) -> Path:
    text = BASE.replace('id = "linear-car"', 'id = "toy"').replace('scenario = "linear-car"',
                                                                 f'scenario = "{scenario}"')
    return _write(tmp_path, text, "toy.toml")


@pytest.mark.slow
def test_a_scenario_can_be_any_module_that_defines_the_required_names(tmp_path, toy_package):
    (toy_package / "toy_scenario.py").write_text(TOY_SCENARIO)
    task = load_task_file(_toy_task(tmp_path, "toy_pkg.toy_scenario"))
    reference = load_task("linear-car")
    assert task.scenario == "toy_pkg.toy_scenario"
    assert task.describe()["deployment"] == reference.describe()["deployment"]
    for env_kind in ("training", "deployment"):   # the same physics as the built-in module's
        a, b = make_env(task, env_kind, seed=0, steps=3), make_env(reference, env_kind, seed=0, steps=3)
        a.reset(), b.reset()
        for _ in range(3):
            np.testing.assert_array_equal(a.step([1.0]).observation["state"], b.step([1.0]).observation["state"])
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    proc = subprocess.run([sys.executable, "-m", "mjadapt.cli", "describe", str(tmp_path / "toy.toml")],
                          capture_output=True, text=True, env=env)
    assert proc.returncode == 0 and '"task": "toy"' in proc.stdout, proc.stderr


@pytest.mark.parametrize("scenario,module_text,expect", [
    ("toy_pkg.partial", TOY_SCENARIO.replace(" DeploymentTask,", "").replace(" policy_cost)", ")"),
     "scenario module 'toy_pkg.partial' lacks policy_cost, DeploymentTask"),
    ("toy_pkg.broken", "import no_such_dependency_xyz\n",
     "scenario module 'toy_pkg.broken' does not import: ModuleNotFoundError"),
    ("toy_pkg.missing", None, "unknown scenario (known: car, linear-car, cruise"),
    ("no_such_pkg_xyz.scenario", None, "no module 'no_such_pkg_xyz' is importable"),
    ("not a module", None, "unknown scenario (known: car, linear-car, cruise"),
])
def test_a_scenario_module_that_is_missing_or_incomplete_is_one_line(tmp_path, toy_package, scenario,
                                                                     module_text, expect):
    if module_text is not None:
        (toy_package / f"{scenario.split('.')[-1]}.py").write_text(module_text)
    with pytest.raises(TaskError) as err:
        load_task_file(_toy_task(tmp_path, scenario))
    msg = str(err.value)
    assert msg.startswith(f"toy.toml: scenario = {scenario!r}: ") and expect in msg and "\n" not in msg, msg
