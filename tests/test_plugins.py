"""Optimiser plug-ins (entry points and module.path:Class): checked at the door in one line
naming the plug-in, composed like a built-in, and at run time a failing or non-finite
proposal is a counted fallback to pi*, never a traceback."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np
import pytest

from mjadapt.adapters import OPTIMISERS, catalogue, optimiser_class, plugins
from mjadapt.methods import parse_spec, resolve, sort_key
from mjadapt.run import execute
from mjadapt.schema import TaskError, check_method_name

MODULE = '''
import numpy as np
from mjadapt.adapters import Decision, Optimiser


class Good(Optimiser):
    """The cheapest of 64 random held actions (a real, tiny optimiser)."""
    max_horizon = 20

    def propose(self, step, objective):
        rng = np.random.default_rng([self.context.seed, step.k])
        a = np.vstack([rng.uniform(self.context.low, self.context.high, (64, len(self.context.low))),
                       step.policy_action])
        return Decision(a[int(np.argmin(objective.held(self.predictor(), a)))])


class Flaky(Optimiser):
    """Step 1 raises, 2 proposes NaN, 3 the wrong shape, 4 not a Decision; otherwise pi* + 0.1."""

    def propose(self, step, objective):
        if step.k == 1:
            raise RuntimeError("solver exploded")
        if step.k == 2:
            return Decision(np.full_like(step.policy_action, np.nan))
        if step.k == 3:
            return Decision(np.zeros(5))
        if step.k == 4:
            return step.policy_action
        return Decision(step.policy_action + 0.1)


class BrokenInit(Optimiser):
    def __init__(self, context, horizon=1):
        raise ValueError("needs a GPU")

    def propose(self, step, objective):
        return Decision(step.policy_action)


class NoPropose(Optimiser):
    pass


class WrongSignature(Optimiser):
    def propose(self, step):
        return Decision(step.policy_action)


class WrongInit(Optimiser):
    def __init__(self, context):
        super().__init__(context)

    def propose(self, step, objective):
        return Decision(step.policy_action)


class BadHorizon(Good):
    max_horizon = 0


class BadModel(Good):
    model = "gpt"


class BadFlag(Good):
    comparable = "yes"


class NotAnOptimiser:
    def propose(self, step, objective):
        return None
'''


@pytest.fixture()
def user_module(tmp_path, monkeypatch):
    (tmp_path / "user_opts.py").write_text(textwrap.dedent(MODULE))
    (tmp_path / "broken_opts.py").write_text("import numpy\nraise ImportError('libfoo.so: cannot open')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    plugins.load.cache_clear()
    yield tmp_path
    plugins.load.cache_clear()
    for name in ("user_opts", "broken_opts"):
        sys.modules.pop(name, None)


def test_a_plugin_composes_like_a_builtin(user_module):
    spec = parse_spec("user_opts:Good@10+cmp")
    assert spec.text == "user_opts:Good@10+cmp" and spec.optimiser == "user_opts:Good"
    assert spec.components == {"optimiser": "user_opts:Good", "model": "mu", "horizon": 10, "compare": True}
    with pytest.raises(TaskError, match="horizon > 20 not supported by user_opts:Good"):
        parse_spec("user_opts:Good@21")
    # tables: built-ins in registry order, then plug-ins
    order = sorted(["user_opts:Good", "grid@10", "none", "user_opts:Good@10+cmp"], key=sort_key)
    assert order == ["none", "grid@10", "user_opts:Good", "user_opts:Good@10+cmp"]


@pytest.mark.parametrize("spec, says", [
    ("broken_opts:X", "optimiser plug-in 'broken_opts:X' does not import: ImportError: libfoo.so"),
    ("no_such_module_xyz:X", "does not import: ModuleNotFoundError"),
    ("user_opts:Missing", "module 'user_opts' has no 'Missing'"),
    ("user_opts:NotAnOptimiser", "is not a subclass of mjadapt.adapters.Optimiser"),
    ("user_opts:NoPropose", "NoPropose does not implement propose"),
    ("user_opts:WrongSignature@10", "WrongSignature.propose(self, step) does not match (self, step, objective)"),
    ("user_opts:WrongInit", "WrongInit.__init__(self, context) does not match (self, context, horizon)"),
    ("user_opts:BadHorizon", "max_horizon = 0"),
    ("user_opts:BadModel+cmp", "model = 'gpt'"),
    ("user_opts:BadFlag", "comparable = 'yes' (True or False)"),
])
def test_a_bad_plugin_is_one_line_naming_it(user_module, spec, says):
    with pytest.raises(TaskError) as err:
        resolve([spec])
    msg = str(err.value)
    assert says in msg and "\n" not in msg and spec.split("@")[0].split("+")[0] in msg


def test_method_names_admit_import_paths_only_as_the_optimiser():
    for ok in ("grid@10+cmp", "mypkg.opt:Shooting", "mypkg.opt:Shooting@10+cmp", "m:C.Inner"):
        assert check_method_name(ok) == ok
    for bad in ("mypkg/opt:X", "a:b:c", "../x:Y", "mypkg:X@10+CMP", "Grid", "x:Y@1..2"):
        with pytest.raises(TaskError, match="not a valid name"):
            check_method_name(bad)


@pytest.mark.slow
def test_runtime_failures_are_counted_fallbacks_and_the_episode_goes_on(user_module, tmp_path):
    _, result = execute("linear-car", methods=["user_opts:Flaky", "user_opts:Flaky+cmp", "none"], steps=8,
                        out=tmp_path / "run", record=False, progress=False)
    flaky, flaky_cmp, none = result["runs"]
    assert result["complete"] and flaky["diverged_at"] is None
    reasons = {"RuntimeError: solver exploded": 1, "non-finite action": 1,
               "action of shape (5,), expected (1,)": 1, "propose returned ndarray, not a Decision": 1}
    assert flaky["fallback_steps"] == 4 and flaky["fallback_reasons"] == reasons
    # +cmp: a NaN or misshapen candidate is a failure, never "eq. (12) kept pi*"
    assert flaky_cmp["fallback_steps"] == 4 and flaky_cmp["fallback_reasons"] == reasons
    assert flaky["tracking_error_mean"] != none["tracking_error_mean"]   # its other steps did act


def test_a_plugin_that_cannot_start_stops_the_run_before_any_episode(user_module, tmp_path):
    with pytest.raises(TaskError) as err:
        execute("linear-car", methods=["none", "user_opts:BrokenInit"], steps=2, out=tmp_path / "r",
                record=False, progress=False)
    assert "method 'user_opts:BrokenInit': the optimiser plug-in failed to start: ValueError: needs a GPU" \
        == str(err.value)
    assert not (tmp_path / "r" / "metrics.json").exists()


@pytest.mark.slow
def test_bad_plugin_through_the_cli_is_one_line_exit_2(user_module):
    env = {**__import__("os").environ, "PYTHONPATH": f"{user_module}:{sys.path[0]}"}
    proc = subprocess.run([sys.executable, "-m", "mjadapt.cli", "run", "linear-car", "--method",
                           "user_opts:WrongSignature@10", "--steps", "2", "--no-record"],
                          capture_output=True, text=True, env=env)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "user_opts:WrongSignature" in lines[0] and "does not match" in lines[0]


def _fake_distribution(root, entries: dict[str, str]):
    """A dist-info on sys.path, as pip leaves it: importlib.metadata finds its entry points."""
    info = root / "fake_opts-0.3.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: fake-opts\nVersion: 0.3\n")
    (info / "entry_points.txt").write_text(
        "[mjadapt.optimisers]\n" + "".join(f"{k} = {v}\n" for k, v in entries.items()))


def test_entry_points_name_plugins_like_builtins(user_module):
    _fake_distribution(user_module, {"good-opt": "user_opts:Good", "grid": "user_opts:Good",
                                     "flaky": "user_opts:NotAnOptimiser"})
    plugins.entry_points.cache_clear()
    try:
        spec = parse_spec("good-opt@5+cmp")
        assert spec.text == "good-opt@5+cmp" and optimiser_class("good-opt").__name__ == "Good"
        assert parse_spec("grid").optimiser == "grid" and optimiser_class("grid") is not optimiser_class("good-opt")
        listed = catalogue()
        assert [r["name"] for r in listed[:len(OPTIMISERS)]] == list(OPTIMISERS)
        rows = {r["name"]: r for r in listed if r["kind"] == "plug-in"}
        assert "shadows the built-in optimiser 'grid'" in rows["grid"]["error"]
        assert rows["good-opt"]["source"] == "entry point fake-opts 0.3 (user_opts:Good)"
        assert rows["good-opt"]["honours"].startswith("model mu, @H <= 20")
        assert "not a subclass" in rows["flaky"]["error"]
        with pytest.raises(TaskError, match="entry point of fake-opts 0.3.*is not a subclass"):
            parse_spec("flaky")
        assert np.isfinite(sort_key("good-opt")[0])
    finally:
        plugins.entry_points.cache_clear()
