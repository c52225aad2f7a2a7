"""The package as a user gets it: build the wheel, install it (without deps) into a folder
of its own and run the CLI from another directory with that folder first on PYTHONPATH,
under this interpreter (``sys.executable``, which has torch & co. however it was installed:
system, virtual environment, conda). tasks/ and mjcf/ must travel inside the wheel."""

from __future__ import annotations

import pytest

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SOURCES = ("mjadapt", "tasks", "mjcf", "pyproject.toml", "setup.py", "MANIFEST.in", "README.md")


def _run(cmd, cwd, env, timeout=300):
    out = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert out.returncode == 0, f"{' '.join(map(str, cmd))} -> {out.returncode}\n{out.stdout[-2000:]}\n{out.stderr[-3000:]}"
    return out.stdout


@pytest.mark.slow
def test_wheel_installs_and_runs_from_anywhere(tmp_path):
    src = tmp_path / "src"  # a clean copy: no caches, runs or build folders of the checkout
    src.mkdir()
    for name in SOURCES:
        path = REPO / name
        if path.is_dir():
            shutil.copytree(path, src / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc", "_data"))
        elif path.exists():
            shutil.copy2(path, src / name)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "MJADAPT_ROOT", "MJADAPT_TASK_PATH")}
    env.update(PIP_DISABLE_PIP_VERSION_CHECK="1", PIP_NO_INPUT="1", MJADAPT_CACHE=str(tmp_path / "cache"),
               MUJOCO_GL="disable", RERUN_ANALYTICS="0")
    dist = tmp_path / "dist"
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(dist),
          str(src)], tmp_path, env)
    wheel = next(dist.glob("mjadapt-*.whl"))
    names = zipfile.ZipFile(wheel).namelist()
    for shipped in ("mjadapt/_data/tasks/car.toml", "mjadapt/_data/mjcf/car.xml", "mjadapt/gym.py"):
        assert shipped in names, f"{shipped} missing from {wheel.name}"

    # not a venv "with system site-packages": from inside a venv those are the base
    # interpreter's, without this environment's torch and MuJoCo
    target = tmp_path / "site"
    _run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-build-isolation", "-q", "--target",
          str(target), str(wheel)], tmp_path, env)
    env["PYTHONPATH"] = str(target)
    py = sys.executable
    # the editable install of the checkout must not shadow the wheel
    where = _run([py, "-c", "import mjadapt.paths as p; print(p.__file__); print(p.ROOT)"], tmp_path, env)
    assert str(target) in where.splitlines()[0], where
    assert where.splitlines()[1].endswith(os.path.join("mjadapt", "_data")), where
    entry = next(target.glob("mjadapt-*.dist-info")) / "entry_points.txt"
    assert "mjadapt = mjadapt.cli:main" in entry.read_text()
    cli = [py, "-m", "mjadapt.cli"]

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    listing = _run([*cli, "list"], elsewhere, env)
    assert {"car", "linear-car", "cruise"} <= {line for line in listing.splitlines() if not line.startswith(" ")}
    _run([*cli, "run", "linear-car", "--method", "none", "--steps", "5", "--no-record"], elsewhere, env)
    runs = list((elsewhere / "runs").glob("linear-car-deploy-deployment-s0-*/metrics.json"))
    assert len(runs) == 1, "run writes under ./runs of the working directory"

    # a user task file by path, its MJCF resolved from the built-in mjcf/ folder
    user = elsewhere / "my-car.toml"
    user.write_text((REPO / "tasks" / "linear-car.toml").read_text().replace('id = "linear-car"', 'id = "my-car"'))
    desc = _run([*cli, "describe", str(user), "--set", "deployment.lag=0.3"], elsewhere, env)
    assert '"variant": "deploy+lag=0.3"' in desc
