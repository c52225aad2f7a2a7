"""Task files: every file in tasks/ loads, both environments step, variants differ,
and the loader rejects each kind of bad field with one line naming it."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mjadapt.scenarios import make_env
from mjadapt.schema import TaskError
from mjadapt.paths import TASKS_DIR
from mjadapt.tasks import load_task, load_task_file, task_ids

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


def test_cli_errors_are_one_line_without_traceback():
    for args in (["describe", "nope"], ["describe", "car", "--variant", "nope"],
                 ["run", "car", "--method", "nope", "--no-record"]):
        proc = subprocess.run([sys.executable, "-m", "mjadapt.cli", *args], capture_output=True, text=True)
        assert proc.returncode == 2
        assert "Traceback" not in proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1 and "nope" in proc.stderr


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
