"""README's "Adding a task", done by a user: a new scenario outside mjadapt, end to end.

A package written into a temporary folder defines a point mass pushed by a motor on a
rail (its own analytic model, cost, MJCF and dm_control task; no scene), and a task file
beside it names the module by import path. Without editing mjadapt, `mjadapt run` trains
pi* and the surrogates, runs adapters, writes metrics and a recording that `inspect`
reads, and `mjadapt bench --quick` puts it in the tables.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

SCENARIO = '''
"""A point mass on a rail pushed by a motor: x'' = u / mass (the toy of a test)."""
from dataclasses import dataclass

import numpy as np
import torch
from dm_control import mjcf

from mjadapt.scenarios import base
from mjadapt.schema import require

STATE_NAMES = ("position", "velocity")


@dataclass(frozen=True)
class TrainingParams:
    gain: float = 1.0                 # acceleration per unit of command

    def check(self):
        require(self.gain > 0, "gain", self.gain, "must be positive")


@dataclass(frozen=True)
class DeploymentParams:
    mjcf: str
    mass: float = 1.25                # the shift: a heavier mass than the model's 1 kg
    physics_timestep: float = 0.01

    def check(self):
        require(self.mass > 0, "mass", self.mass, "must be positive")
        require(self.physics_timestep > 0, "physics_timestep", self.physics_timestep, "must be positive")


@dataclass(frozen=True)
class ObjectiveParams:
    target: float = 1.0

    def check(self):
        pass


class TrainingModel(base.TrainingModel):
    full_dim, noise_dim = 2, 2

    def initial(self, batch, initial_state=None):
        s0 = torch.tensor(self.task.episode.initial_state, dtype=torch.float64)
        return s0.expand(batch, 2).clone() if initial_state is None else initial_state

    def step(self, full, action, k, noise):
        x, v = full.unbind(-1)
        v = v + self.dt * self.params.gain * action[:, 0]
        nxt = torch.stack([x + self.dt * v, v], -1)
        return nxt if noise is None else nxt + 1e-4 * noise

    def observe(self, full):
        return full


def policy_cost(task, states, actions, extras):
    err = states[:, 1:, 0] - task.objective.target
    return (err ** 2 + 0.1 * states[:, 1:, 1] ** 2 + 0.01 * actions[..., 0] ** 2).mean(1)


class Physics(base.Physics):
    pass


def make_physics(task, params):
    root = mjcf.from_path(str(task.mjcf_path(params.mjcf)))
    root.option.timestep = params.physics_timestep
    root.find("geom", "puck").mass = params.mass
    return Physics.from_xml_string(root.to_xml_string(), assets=root.get_assets())


class DeploymentTask(base.DeploymentTask):
    def reset_physics(self, physics):
        physics.named.data.qpos["rail"], physics.named.data.qvel["rail"] = self.task.episode.initial_state

    def apply_action(self, action, physics):
        physics.named.data.ctrl["motor"] = action[0]

    def state(self, physics):
        return np.array([physics.named.data.qpos["rail"][0], physics.named.data.qvel["rail"][0]])
'''

MJCF = """
<mujoco model="puck">
  <option timestep="0.01" gravity="0 0 0" integrator="Euler"/>
  <worldbody>
    <body name="puck">
      <joint name="rail" type="slide" axis="1 0 0"/>
      <geom name="puck" type="sphere" size="0.1" mass="1.25" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
  <actuator><motor name="motor" joint="rail" gear="1" ctrllimited="true" ctrlrange="-2 2"/></actuator>
</mujoco>
"""

TASK = """
id = "puck"
scenario = "puck_pkg.puck"
title = "A toy: push a point mass 1 m along a rail"

[episode]
dt = 0.1
steps = 30
initial_state = [0.0, 0.0]
action_low = [-2.0]
action_high = [2.0]
state_names = ["position", "velocity"]
action_names = ["force"]

[training]
gain = 1.0

[deployment]
mjcf = "puck.xml"

[objective]
target = 1.0

[variants.deploy]
[variants.nominal]
mass = 1.0

[sweep]
mass = [1.0, 1.5]

[policy]
hidden = [8]
iterations = 40
batch = 8

[surrogate]
mu_hidden = [6]
deep_hidden = [8]
sigma_hidden = [4]
policy_rollouts = 2
random_rollouts = 2
calibration_rollouts = 2
covariance_states = 20
covariance_samples = 4
epochs = 20
deep_epochs = 5

[bench]
quick_steps = 12
sweep = false
sweep_skip_reason = "a toy of a test"
"""


def _mjadapt(args: list[str], cwd: Path, env: dict) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, "-m", "mjadapt.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc


@pytest.mark.slow
def test_a_new_scenario_outside_mjadapt_runs_records_and_benches(tmp_path):
    pkg = tmp_path / "user" / "puck_pkg"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "puck.py").write_text(textwrap.dedent(SCENARIO))
    tasks = tmp_path / "user" / "tasks"
    (tasks / "mjcf").mkdir(parents=True)
    (tasks / "mjcf" / "puck.xml").write_text(MJCF)
    (tasks / "puck.toml").write_text(TASK)
    work = tmp_path / "work"
    work.mkdir()
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path / "user"), str(root)]),
           "MJADAPT_TASK_PATH": str(tasks), "MJADAPT_CACHE": str(tmp_path / "cache"),
           "MUJOCO_GL": "disable"}

    assert "puck" in _mjadapt(["list"], work, env).stdout.split()
    _mjadapt(["run", "puck", "--method", "none", "--method", "grid", "--method", "grid@5+cmp",
              "--out", "run", "--quiet"], work, env)
    result = json.loads((work / "run" / "metrics.json").read_text())
    assert result["complete"] and [r["method"] for r in result["runs"]] == ["none", "grid", "grid@5+cmp"]
    for row in result["runs"]:   # real episodes: finite errors, certificates on the new net
        assert row["diverged_at"] is None and 0 <= row["tracking_error_mean"] < 10
        assert row["state_set_coverage"] is not None
    info = json.loads(_mjadapt(["inspect", "run/recording.rrd", "--json"], work, env).stdout)
    assert info["complete"] and info["task"] == "puck" and info["meta"]["scene"] == "puck_pkg.puck"
    assert info["steps"] == 31 and "series/error/grid" in info["entities"]   # rows s_0 .. s_30

    _mjadapt(["bench", "--quick", "--tasks", "puck", "--method", "none", "--method", "grid",
              "--out", "bench"], work, env)
    summary = (work / "bench" / "summary.csv").read_text()
    assert summary.count("\npuck,") >= 2, summary[:500]
    assert "puck" in (work / "bench" / "README.md").read_text()
