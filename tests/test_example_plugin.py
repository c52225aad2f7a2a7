"""docs/extending.md's example as a user meets it: examples/mjadapt-example installed with pip
(into a folder of its own, on PYTHONPATH under this interpreter: a venv "with system
site-packages" would see the base interpreter's packages, not this environment's torch
and MuJoCo, when the suite itself runs in a venv) registers the optimiser `random-shooting`; `mjadapt list
--methods` shows it, `mjadapt run` composes it with @10 and +cmp under the example's own
policy (--policy module:callable), and `mjadapt bench --compare-with` puts its row beside
built-in rows of an earlier bench, reused by config key, not rerun."""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "mjadapt-example"
PD = "mjadapt_example.policies:linear_car_pd"

# linear-car with surrogates small enough to train in seconds for the example's policy
TINY = (REPO / "tasks" / "linear-car.toml").read_text().replace('id = "linear-car"', 'id = "tiny-car"') \
    .replace("[surrogate]\nmu_hidden = [10, 5]\nembed_dim = 0\n", """[surrogate]
mu_hidden = [6]
deep_hidden = [16]
sigma_hidden = [8]
policy_rollouts = 2
random_rollouts = 2
calibration_rollouts = 2
covariance_states = 20
covariance_samples = 4
epochs = 20
deep_epochs = 10
""").replace("[adapter]\n", "[adapter]\ncertify_every = 50\n") \
    .replace('option_variants = ["deploy+action_box=0.1"]',
             'quick_steps = 12\nsweep = false\nsweep_skip_reason = "a test\'s tiny task"')


def _run(cmd, cwd, env, timeout=300):
    out = subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True,
                         timeout=timeout)
    assert out.returncode == 0, f"{' '.join(map(str, cmd))} -> {out.returncode}\n{out.stderr[-3000:]}"
    return out.stdout


def _pd(states):
    pos, vel = states[:, 0], states[:, 1]
    return np.clip(1.6 * (5.0 - pos) - 3.0 * vel - 0.2 / 0.1813, -3.0, 3.0)


@pytest.mark.slow
def test_the_example_package_lists_runs_and_benches_beside_the_builtins(tmp_path):
    assert "[surrogate]\nmu_hidden = [6]" in TINY, "tasks/linear-car.toml changed: update TINY"
    src = tmp_path / "example"
    shutil.copytree(EXAMPLE, src, ignore=shutil.ignore_patterns("__pycache__", "*.egg-info", "build"))
    tasks = tmp_path / "tasks"
    tasks.mkdir()
    (tasks / "tiny-car.toml").write_text(TINY)
    site = tmp_path / "site"
    py = sys.executable
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "MJADAPT_TASK_PATH")}
    env.update(PYTHONPATH=os.pathsep.join([str(site), str(REPO)]), MJADAPT_TASK_PATH=str(tasks),
               MJADAPT_CACHE=str(tmp_path / "cache"), MUJOCO_GL="disable", RERUN_ANALYTICS="0",
               PIP_DISABLE_PIP_VERSION_CHECK="1", PIP_NO_INPUT="1")
    _run([py, "-m", "pip", "install", "--no-deps", "--no-build-isolation", "-q", "--target", site, src],
         tmp_path, env)
    work = tmp_path / "work"
    work.mkdir()
    cli = [py, "-m", "mjadapt.cli"]

    listing = _run([*cli, "list", "--methods"], work, env)
    line = next(ln for ln in listing.splitlines() if ln.split()[:1] == ["random-shooting"])
    assert "plug-in" in line and "entry point mjadapt-example 0.1.0 (mjadapt_example.shooting:RandomShooting)" in line
    assert "ERROR" not in listing and "grid" in listing

    _run([*cli, "run", "tiny-car", "--policy", PD, "--method", "none", "--method", "random-shooting@10",
          "--method", "random-shooting+cmp", "--steps", "12", "--out", "run", "--no-record", "--quiet"], work, env)
    result = json.loads((work / "run" / "metrics.json").read_text())
    assert result["complete"] and result["policy"]["source"] == PD
    rows = {r["method"]: r for r in result["runs"]}
    assert list(rows) == ["none", "random-shooting@10", "random-shooting+cmp"]
    assert rows["random-shooting@10"]["components"] == {"optimiser": "random-shooting", "model": "mu",
                                                        "horizon": 10, "compare": False, "safe": False}
    assert rows["random-shooting+cmp"]["compare_kept_policy_steps"] is not None
    for r in rows.values():
        assert r["diverged_at"] is None and r["fallback_steps"] == 0 and np.isfinite(r["tracking_error_mean"])

    ref = ("from mjadapt.bench import bench; bench(tasks=['tiny-car'], methods=['none', 'grid'], quick=True, "
           f"out='ref', jobs=1, progress=False, scaling=False, policy={PD!r})")
    _run([py, "-c", ref], work, env)
    _run([*cli, "bench", "--quick", "--tasks", "tiny-car", "--policy", PD, "--method", "random-shooting@10+cmp",
          "--compare-with", "ref", "--out", "cmp", "--jobs", "1", "--quiet"], work, env)
    readme = (work / "cmp" / "README.md").read_text()
    table = [ln for ln in readme.splitlines() if ln.startswith("| `")]
    assert [ln.split("|")[1].strip() for ln in table[:3]] == ["`none` ‡", "`grid` ‡", "`random-shooting@10+cmp`"]
    assert "2 rows whose config key equals this checkout's" in readme and "were **not rerun**" in readme
    with open(work / "cmp" / "summary.csv") as fh:
        assert [r["method"] for r in csv.DictReader(fh)] == ["random-shooting@10+cmp"]   # only its own
    with open(work / "cmp" / "comparison.csv") as fh:
        joined = {r["method"]: r for r in csv.DictReader(fh)}
    with open(work / "ref" / "summary.csv") as fh:
        reference = {r["method"]: r for r in csv.DictReader(fh)}
    for m in ("none", "grid"):   # reused as committed, value for value
        assert joined[m]["tracking_error_mean"] == reference[m]["tracking_error_mean"]
        assert joined[m]["config_key"] == reference[m]["config_key"]

    # the policy given is pi*: tau_opt is its rollout, and pi* unchanged ("none") applies it
    with np.load(work / "ref" / "runs" / "tiny-car-deploy-s0" / "trajectories.npz") as tr:
        tau, states, actions = tr["tau_opt"], tr["none:states"], tr["none:actions"]
    A = np.array([1.0, 0.1, 0.0047, 0.0, 1.0, 0.0906, 0.0, 0.0, 0.8187]).reshape(3, 3)
    B = np.array([0.003, 0.0094, 0.1813])
    resid = tau[1:] - tau[:-1] @ A.T - np.outer(_pd(tau[:-1]), B) - np.array([0.0, 0.0, 0.2])
    assert np.abs(resid).max() < 6 * 0.01831563888873418
    np.testing.assert_allclose(actions.reshape(-1), _pd(states[:-1]), atol=1e-9)
