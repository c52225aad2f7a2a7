"""The CLI answers before the heavy libraries load (issue #35): `mjadapt list` and the one-line
input errors import none of torch, cvxpy, MuJoCo or rerun; the spec checks read the built-in
optimisers' traits, which must equal their classes."""

from __future__ import annotations

import json
import os
import subprocess
import sys

from mjadapt.adapters import OPTIMISERS, TRAIT_NAMES, optimiser_class, optimiser_traits

HEAVY = ("torch", "cvxpy", "mujoco", "rerun")

#: argv -> (exit status, what stderr must say); each runs in the same fresh process, in order.
LIGHT = [
    (["list"], 0, ""),
    (["list", "--methods"], 0, ""),
    (["run", "car", "--method", "bogus"], 2, "method 'bogus': unknown optimiser 'bogus'"),
    (["run", "car", "--method", "none+cmp"], 2, "+cmp does not apply to none"),
    (["run", "car", "--method", "grid@x"], 2, "horizon '@x' must be an integer >= 1"),
    (["run", "car", "--set", "deployment.speed=-1"], 2, "--set deployment.speed = -1.0: must be positive"),
    (["run", "car", "--set", "deployment.nokey=1"], 2, "--set deployment: unknown key 'nokey'"),
    (["run", "car", "--variant", "bogus"], 2, "unknown variant 'bogus' of task 'car'"),
    (["run", "bogus-task"], 2, "unknown task 'bogus-task'"),
    (["train", "car", "--variant", "bogus"], 2, "unknown variant 'bogus' of task 'car'"),
    (["bench", "--method", "bogus"], 2, "method 'bogus': unknown optimiser 'bogus'"),
    (["bench", "--tasks", "bogus"], 2, "unknown task 'bogus'"),
]

_PROBE = """
import contextlib, io, json, sys
from mjadapt import cli
out = []
for argv in json.loads(sys.argv[1]):
    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        rc = cli.main(argv)
    out.append({"argv": argv, "rc": rc, "stderr": err.getvalue(),
                "heavy": sorted(m for m in %r if m in sys.modules)})
print(json.dumps(out))
""" % (HEAVY,)


def test_list_and_input_errors_load_no_heavy_library(tmp_path):
    argvs = [argv for argv, _, _ in LIGHT]
    proc = subprocess.run([sys.executable, "-c", _PROBE, json.dumps(argvs)], capture_output=True, text=True,
                          env={**os.environ, "MJADAPT_CACHE": str(tmp_path / "cache")})
    assert proc.returncode == 0, proc.stderr
    results = json.loads(proc.stdout)
    for (argv, rc, says), got in zip(LIGHT, results):
        assert got["heavy"] == [], f"`mjadapt {' '.join(argv)}` imported {got['heavy']}"
        assert got["rc"] == rc, (argv, got)
        assert says in got["stderr"], (argv, got["stderr"])
        if rc == 2:
            assert got["stderr"].startswith("mjadapt: error: ") and got["stderr"].count("\n") == 1, got


def test_traits_equal_the_optimiser_classes():
    """The table the spec checks read (without importing the adapters) says what each class says
    (the adapter modules are imported by the rest of the suite anyway)."""
    for name in OPTIMISERS:
        traits, cls = optimiser_traits(name), optimiser_class(name)
        assert {a: getattr(traits, a) for a in TRAIT_NAMES} == {a: getattr(cls, a) for a in TRAIT_NAMES}, name
