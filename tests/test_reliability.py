"""Issue #15: bad input never reaches the physics, a diverging episode ends cleanly.

Property-based part: generated bad task files and CLI argument lists (hypothesis,
derandomized), each run through ``mjadapt.cli.main`` in-process. Every case must
exit 2 with one error line naming the field or argument, print no traceback,
and write nothing. The NaN part injects a non-finite state mid-episode for every
registered method and checks the ``diverged_at`` outcome and standard JSON.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import re
import warnings
from pathlib import Path
from unittest import mock

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mjadapt import cli, paths, tasks
from mjadapt.scenarios import scenario_module

SETTINGS = dict(deadline=None, derandomize=True, database=None,  # deterministic, writes nothing
                suppress_health_check=[HealthCheck.too_slow])


def _call(argv: list[str]) -> tuple[int, str]:
    """Exit code and stderr of one in-process CLI call (SystemExit from argparse included)."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()), \
            warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            code = cli.main(argv)
        except SystemExit as e:
            code = e.code
    return code, err.getvalue()


def _error_lines(stderr: str) -> list[str]:
    """stderr without argparse's usage block."""
    return [ln for ln in stderr.splitlines()
            if ln.strip() and not ln.startswith("usage:") and not ln.startswith(" ")]


def _files(root: Path) -> set[Path]:
    return {p for p in root.rglob("*")} if root.exists() else set()


def _assert_clean_failure(code: int, stderr: str, names: list[str]) -> None:
    assert "Traceback" not in stderr, stderr
    assert code == 2, (code, stderr)
    lines = _error_lines(stderr)
    assert len(lines) == 1, stderr
    assert "error:" in lines[0], stderr
    assert any(n in lines[0] for n in names), (names, lines[0])


# ------------------------------------------------------------------------- task files
TASK_TEXT = {tid: (paths.TASKS_DIR / f"{tid}.toml").read_text() for tid in ("linear-car", "car")}


def _set(text: str, table: str, key: str, value: str) -> str:
    """``key = value`` inside ``[table]`` (replacing the key, or adding it first in the table)."""
    m = re.compile(rf"(^\[{re.escape(table)}\][^\n]*\n)(.*?)(?=^\[|\Z)", re.S | re.M).search(text)
    if m is None:
        return text + f"\n[{table}]\n{key} = {value}\n"
    body = m.group(2)
    kre = re.compile(rf"^{re.escape(key)}\s*=.*$", re.M)
    body = kre.sub(lambda _: f"{key} = {value}", body) if kre.search(body) else f"{key} = {value}\n" + body
    return text[: m.start(2)] + body + text[m.end(2):]


def _schema(tid: str) -> dict[str, type]:
    mod = scenario_module(tid)
    return {"episode": tasks.EpisodeSpec, "training": mod.TrainingParams,
            "deployment": mod.DeploymentParams, "objective": mod.ObjectiveParams,
            "policy": tasks.PolicySpec, "surrogate": tasks.SurrogateSpec, "adapter": tasks.AdapterSpec,
            "bench": tasks.BenchSpec}


# fields whose valid range excludes every value <= 0 (time constants, sizes, rates, ...)
POSITIVE = {"dt", "steps", "lag", "mass", "physics_timestep", "wheelbase", "speed", "wheel_radius",
            "track", "chassis_mass", "wheel_mass", "friction", "steer_kp", "steer_dampratio", "drive_kv",
            "learning_rate", "iterations", "batch", "probability", "delta", "pso_budget_s",
            "covariance_samples", "epochs", "deep_epochs", "road_wavelength", "certify_every",
            "lookahead_steps", "grid_points", "coverage_samples", "quick_steps", "seeds", "paper_collision_s"}
NON_FINITE = ["nan", "inf", "-inf", "+nan", "1e300", "-1e12"]
WRONG_TYPE = ['"text"', "true", "{ a = 1 }"]
BAD_NAMES = st.one_of(
    st.text(st.sampled_from("abc-_/."), min_size=1, max_size=12).filter(lambda s: "/" in s or ".." in s),
    st.text(st.sampled_from("abc-_"), max_size=6).map(lambda s: "." + s),
    st.text(st.sampled_from("ABCxyz"), min_size=1, max_size=6).filter(lambda s: s != s.lower()),
    st.sampled_from(["../../../x", "/tmp/x", "a b", "x;rm", "ü", "..", "-lead"]))


@st.composite
def bad_task_file(draw) -> tuple[str, str, list[str]]:
    """(task id, file text, words one of which the error line must contain)."""
    tid = draw(st.sampled_from(sorted(TASK_TEXT)))
    text = TASK_TEXT[tid]
    tables = _schema(tid)
    kind = draw(st.sampled_from(["scalar", "scalar", "scalar", "list", "layers", "unknown", "variant-name",
                                 "variant-value", "mjcf", "sweep"]))
    if kind == "variant-name":
        name = draw(BAD_NAMES)
        text += f'\n[variants.{json.dumps(name)}]\n'
        return tid, text, [repr(name)[1:-1][:8], "variant"]
    if kind == "mjcf":
        value = draw(st.sampled_from(["/etc/hostname", "../tasks/car.toml", "../mjcf/car.xml", "", ".",
                                      str(paths.MJCF_DIR / "car.xml"), "sub/../../x.xml", "missing.xml"]))
        return tid, _set(text, "deployment", "mjcf", json.dumps(value)), ["mjcf"]
    if kind == "unknown":
        table = draw(st.sampled_from(sorted(tables)))
        key = draw(st.from_regex(r"[a-z]{3,8}_x", fullmatch=True))
        return tid, _set(text, table, key, "1.0"), [key]
    if kind == "layers":
        table, key = draw(st.sampled_from([("policy", "hidden"), ("surrogate", "mu_hidden"),
                                           ("surrogate", "deep_hidden"), ("surrogate", "sigma_hidden"),
                                           ("surrogate", "embed_hidden")]))
        value = draw(st.sampled_from(["[]", "[0]", "[-4]", "[8, 0]", "[5000]", "[1.5]", "[nan]"]))
        return tid, _set(text, table, key, value), [key]
    fields = [(t, f) for t, cls in tables.items() for f in dataclasses.fields(cls) if f.name != "mjcf"]
    if kind == "list":
        t, f = draw(st.sampled_from([(t, f) for t, f in fields if "tuple[float" in str(f.type)]))
        default = getattr(tasks.load_task(tid), t, None)
        current = list(getattr(default, f.name, ()) or ()) or [0.0]
        i = draw(st.integers(0, len(current) - 1))
        current = [repr(float(v)) for v in current]
        # a rate limit of inf means "no limit" (a valid value): only the other non-finite ones
        bad = [v for v in NON_FINITE if not (f.name == "action_rate_limit" and v == "inf")]
        current[i] = draw(st.sampled_from(bad))
        return tid, _set(text, t, f.name, "[" + ", ".join(current) + "]"), [f.name]
    numeric = [(t, f) for t, f in fields if f.type in ("float", "int", float, int, "float | None")]
    if kind in ("variant-value", "sweep"):
        t = "deployment"
        f = draw(st.sampled_from([f for tt, f in numeric if tt == t and f.type in ("float", float)]))
        value = draw(st.sampled_from(NON_FINITE))
        if kind == "sweep":
            return tid, _set(text, "sweep", f.name, f"[{value}, 1.0]"), [f.name]
        return tid, _set(text, "variants.nominal", f.name, value), [f.name]
    t, f = draw(st.sampled_from(numeric))
    choices = NON_FINITE + WRONG_TYPE
    if f.name in POSITIVE:
        choices = choices + ["0", "-1", "-0.5", "-1000"]
    if f.type in ("int", int):
        choices = [c for c in choices if c not in ("-1e12",)] + ["1.5", "10000000000"]
    return tid, _set(text, t, f.name, draw(st.sampled_from(choices))), [f.name]


@pytest.fixture(scope="module")
def sandbox(tmp_path_factory):
    return tmp_path_factory.mktemp("bad-tasks")


@settings(max_examples=160, **SETTINGS)
@given(case=bad_task_file())
def test_a_bad_task_file_is_one_line_exit_2_and_writes_nothing(sandbox, case):
    tid, text, names = case
    folder = sandbox / "tasks"
    folder.mkdir(exist_ok=True)
    (folder / f"{tid}.toml").write_text(text)
    out = sandbox / "out"
    before, runs_before = _files(sandbox), _files(paths.ROOT / "runs")
    with mock.patch.object(paths, "TASKS_DIR", folder):
        code, stderr = _call(["run", tid, "--method", "none", "--steps", "2", "--no-record", "--quiet",
                              "--out", str(out)])
    _assert_clean_failure(code, stderr, names)
    assert _files(sandbox) == before and not out.exists()
    assert _files(paths.ROOT / "runs") == runs_before


# ------------------------------------------------------------------------- CLI arguments
@st.composite
def bad_cli_args(draw) -> tuple[list[str], list[str]]:
    """(argv, words one of which the error line must contain): every case is invalid."""
    sandbox = Path(draw(st.just("@SANDBOX@")))
    a_file = str(sandbox / "a-file")
    kind = draw(st.sampled_from(["steps", "seed", "variant", "method", "task", "out", "out-sub", "env",
                                 "not-int", "bench", "train", "describe"]))
    base = ["run", "linear-car", "--method", "none", "--no-record", "--quiet", "--out", str(sandbox / "o")]
    if kind == "steps":
        n = draw(st.one_of(st.integers(max_value=0), st.integers(min_value=101, max_value=10 ** 15)))
        return base + ["--steps", str(n)], ["--steps"]
    if kind == "seed":
        n = draw(st.one_of(st.integers(max_value=-1), st.integers(min_value=2 ** 32, max_value=2 ** 80)))
        return base + ["--steps", "2", "--seed", str(n)], ["--seed"]
    if kind == "variant":
        name = draw(st.one_of(BAD_NAMES, st.from_regex(r"zz[a-z0-9]{1,6}", fullmatch=True)))
        return base + ["--steps", "2", "--variant", name], [repr(name), "variant"]
    if kind == "method":
        name = draw(st.one_of(BAD_NAMES, st.from_regex(r"zz[a-z0-9]{1,6}", fullmatch=True)))
        return ["run", "linear-car", "--method", name, "--steps", "2", "--no-record",
                "--out", str(sandbox / "o")], [repr(name), "method"]
    if kind == "task":
        name = draw(st.one_of(BAD_NAMES, st.from_regex(r"zz[a-z0-9]{1,6}", fullmatch=True)))
        return ["run", name, "--method", "none", "--steps", "2", "--out", str(sandbox / "o")], \
            [repr(name), "task"]
    if kind == "out":
        return base[:-2] + ["--steps", "2", "--out", a_file], ["--out"]
    if kind == "out-sub":
        sub = draw(st.from_regex(r"[a-z]{1,6}(/[a-z]{1,6}){0,2}", fullmatch=True))
        return base[:-2] + ["--steps", "2", "--out", f"{a_file}/{sub}"], ["--out"]
    if kind == "env":
        env = draw(st.from_regex(r"[a-z]{1,8}", fullmatch=True).filter(
            lambda e: e not in ("deployment", "training")))
        return base + ["--steps", "2", "--env", env], ["--env"]
    if kind == "not-int":
        flag = draw(st.sampled_from(["--steps", "--seed"]))
        value = draw(st.sampled_from(["abc", "1.5", "", "1e3", "nan", "0x10"]))
        return base + [flag, value], [flag]
    if kind == "bench":
        flag, value = draw(st.one_of(
            st.tuples(st.just("--seeds"), st.integers(max_value=0).map(str)),
            st.tuples(st.just("--jobs"), st.integers(max_value=0).map(str)),
            st.tuples(st.just("--out"), st.just(a_file)),
            st.tuples(st.just("--tasks"), BAD_NAMES)))
        words = [flag] if flag != "--tasks" else [repr(value), "task"]
        return ["bench", "--quick", "--methods", "none", "--quiet", flag, value] + \
            ([] if flag == "--out" else ["--out", str(sandbox / "b")]), words
    if kind == "train":
        if draw(st.booleans()):
            return ["train", "linear-car", "--quiet", "--out", a_file], ["--out"]
        name = draw(BAD_NAMES)
        return ["train", "linear-car", "--quiet", "--variant", name], [repr(name), "variant"]
    name = draw(BAD_NAMES)
    if draw(st.booleans()):
        return ["describe", name], [repr(name), "task"]
    return ["describe", "linear-car", "--variant", name], [repr(name), "variant"]


@settings(max_examples=120, **SETTINGS)
@given(case=bad_cli_args())
def test_a_bad_command_line_is_one_line_exit_2_and_writes_nothing(sandbox, case):
    argv, names = case
    box = sandbox / "cli"
    box.mkdir(exist_ok=True)
    (box / "a-file").write_text("not a folder")
    argv = [a.replace("@SANDBOX@", str(box)) for a in argv]
    before, runs_before = _files(box), _files(paths.ROOT / "runs")
    code, stderr = _call(argv)
    _assert_clean_failure(code, stderr, names)
    assert _files(box) == before
    assert _files(paths.ROOT / "runs") == runs_before


# ------------------------------------------------------------------------- divergence
class NanStateAt:
    """A wrapper env whose observed state turns NaN when the env reaches step ``k``."""

    def __init__(self, env, k: int):
        self.env, self.k = env, k

    def __getattr__(self, name):
        return getattr(self.env, name)

    def reset(self):
        return self.env.reset()

    def step(self, action):
        ts = self.env.step(action)
        if self.env._k == self.k:   # the env's own count, so oracles' snapshot/restore see it too
            obs = dict(ts.observation)
            obs["state"] = np.full_like(obs["state"], np.nan)
            ts = ts._replace(observation=obs)
        return ts


def _strict_json(text: str) -> dict:
    def reject(c):
        raise ValueError(f"non-standard JSON constant {c}")
    return json.loads(text, parse_constant=reject)


@pytest.mark.slow
def test_a_nan_state_mid_episode_ends_every_method_as_diverged(tmp_path, monkeypatch):
    """Every spec of the default roster (each optimiser, +cmp, @H) in one run: diverged at k = 2."""
    from mjadapt import run as run_mod
    from mjadapt.methods import default_roster

    task = tasks.load_task("linear-car")
    methods = default_roster(task)
    real = run_mod.make_env
    monkeypatch.setattr(run_mod, "make_env", lambda *a, **kw: NanStateAt(real(*a, **kw), 2))
    out = tmp_path / "run"
    argv = ["run", "linear-car", "--steps", "5", "--quiet", "--no-record", "--out", str(out)]
    code, stderr = _call(argv + [x for m in methods for x in ("--method", m)])
    assert code == 0, stderr
    rows = _strict_json((out / "metrics.json").read_text())["runs"]
    assert sorted(r["method"] for r in rows) == sorted(methods)
    wrong = {r["method"]: r["diverged_at"] for r in rows if r["diverged_at"] != 2}
    assert not wrong, wrong
    for r in rows:
        assert "non-finite state" in r["diverged_reason"]
        assert np.isfinite(r["tracking_error_mean"])   # measured over the finite steps 1 .. k-1


def test_the_other_methods_still_run_and_the_recording_marks_the_step(tmp_path, monkeypatch):
    from mjadapt import run as run_mod
    from mjadapt.recording import Recorder

    real, made, events = run_mod.make_env, [], []
    def first_env_diverges(*a, **kw):
        made.append(1)
        env = real(*a, **kw)
        return NanStateAt(env, 3) if len(made) == 1 else env
    monkeypatch.setattr(run_mod, "make_env", first_env_diverges)
    log_event = Recorder.log_event
    monkeypatch.setattr(Recorder, "log_event",
                        lambda self, *a: (events.append(a), log_event(self, *a))[1])
    out = tmp_path / "run"
    code, stderr = _call(["run", "linear-car", "--method", "none", "--method", "grid", "--steps", "6",
                          "--quiet", "--out", str(out)])
    assert code == 0, stderr
    rows = {r["method"]: r for r in _strict_json((out / "metrics.json").read_text())["runs"]}
    assert rows["none"]["diverged_at"] == 3 and rows["grid"]["diverged_at"] is None
    assert np.isfinite(rows["grid"]["tracking_error_final"])
    assert [(m, k, kind) for m, k, kind, _ in events if kind == "diverged"] == [("none", 3, "diverged")]
    assert (out / "recording.rrd").is_file()


def test_a_nan_action_falls_back_and_a_nan_pi_star_diverges(tmp_path):
    from mjadapt import run as run_mod
    from mjadapt.adapters import Decision
    from mjadapt.adapters.none import NoAdaptation

    def nan_act(self, step, objective=None):
        if step.k == 1:
            return Decision(np.array([np.nan]))                 # a solver's NaN: pi* instead
        return Decision(step.policy_action)
    with mock.patch.object(NoAdaptation, "propose", nan_act):
        _, result = run_mod.execute("linear-car", methods=["none"], steps=4, out=tmp_path / "a",
                                    record=False, progress=False)
    row = result["runs"][0]
    assert row["fallback_reasons"] == {"non-finite action": 1} and row["diverged_at"] is None

    from mjadapt.policy import Policy
    broken = {"on": False}
    real_policy = Policy.__call__
    def nan_policy(self, state):
        return np.full(1, np.nan) if broken["on"] else real_policy(self, state)
    def nan_act_then_nan_policy(self, step, objective=None):
        broken["on"] = True              # pi*(s_1) and the method's action at step 1 are both NaN
        return nan_act(self, step)
    with mock.patch.object(NoAdaptation, "propose", nan_act_then_nan_policy), \
            mock.patch.object(Policy, "__call__", nan_policy):
        _, result = run_mod.execute("linear-car", methods=["none"], steps=4, out=tmp_path / "b",
                                    record=False, progress=False)
    assert result["runs"][0]["diverged_at"] == 1
    _strict_json((tmp_path / "b" / "metrics.json").read_text())


def test_solver_nan_action_is_not_reported_as_optimal():
    from types import SimpleNamespace

    from mjadapt.adapters import paper_sdp
    from mjadapt.adapters.base import StepInput
    from mjadapt.adapters.search import grid_search, particle_swarm

    step = StepInput(1, np.zeros(3), np.zeros(1), np.zeros(3), None)
    res = SimpleNamespace(ok=True, action=np.array([np.nan]), status="optimal", solve_ms=1.0, solver_ms=1.0)
    d = paper_sdp.sdp_decision(None, step, res)
    assert d.fallback and d.reason == "non-finite action"
    nan_cost = lambda a: np.full(len(a), np.nan)  # noqa: E731
    assert np.isnan(grid_search(nan_cost, np.array([-1.0]), np.array([1.0]), 11).action).all()
    assert np.isnan(particle_swarm(nan_cost, np.array([-1.0]), np.array([1.0]),
                                   np.random.default_rng(0), iterations=2).action).all()
    some_nan = lambda a: np.where(a[:, 0] < 0, np.nan, (a[:, 0] - 0.5) ** 2)  # noqa: E731
    assert abs(grid_search(some_nan, np.array([-1.0]), np.array([1.0]), 21).action[0] - 0.5) < 1e-3


# ------------------------------------------------------------------------- artifacts and files
class _Rebuild(Exception):
    pass


def _bad_policy_files():
    from mjadapt import cache, policy
    task = tasks.load_task("linear-car")
    arrays, meta = cache.load_any("policy", task.id, "training", policy.policy_key(task))
    weight = next(k for k in arrays if k.startswith("policy/net") and k.endswith("weight"))
    return task, meta, {
        "missing tau_opt": {k: v for k, v in arrays.items() if k != "tau_opt"},
        "wrong shape": {**arrays, weight: np.zeros((3, 2))},
        "nan weights": {**arrays, weight: np.full_like(arrays[weight], np.nan)},
        "inf tau_opt": {**arrays, "tau_opt": np.full_like(arrays["tau_opt"], np.inf)},
        "short tau_opt": {**arrays, "tau_opt": arrays["tau_opt"][:3]},
    }


@pytest.mark.parametrize("case", ["missing tau_opt", "wrong shape", "nan weights", "inf tau_opt",
                                  "short tau_opt"])
def test_a_bad_policy_file_is_rebuilt_with_a_one_line_warning(case, tmp_path, monkeypatch):
    from mjadapt import cache, policy

    task, meta, files = _bad_policy_files()
    monkeypatch.setattr(cache, "CACHE_DIR", tmp_path)
    monkeypatch.setattr(cache, "shipped_path", lambda *a: tmp_path / "none.npz")
    key = policy.policy_key(task)
    cache.save(cache.artifact_path("policy", task.id, "training", key), key, files[case], meta)
    monkeypatch.setattr(policy, "train_policy", lambda *a, **kw: (_ for _ in ()).throw(_Rebuild()))
    with pytest.warns(UserWarning) as record, pytest.raises(_Rebuild):
        policy.load_or_train(task, progress=False)
    assert len(record) == 1 and "\n" not in str(record[0].message) and "rebuilding" in str(record[0].message)


def test_nan_surrogate_weights_are_rebuilt(tmp_path, monkeypatch):
    from mjadapt import cache, surrogates

    task = tasks.load_task("linear-car")
    key = surrogates.surrogate_key(task, "deploy")
    arrays, meta = cache.load_any(surrogates.KIND, task.id, "deploy", key)
    weight = next(k for k in arrays if k.startswith("mu/") and k.endswith("weight"))
    monkeypatch.setattr(cache, "CACHE_DIR", tmp_path)
    monkeypatch.setattr(cache, "shipped_path", lambda *a: tmp_path / "none.npz")
    cache.save(cache.artifact_path(surrogates.KIND, task.id, "deploy", key), key,
               {**arrays, weight: np.full_like(arrays[weight], np.nan)}, meta)
    monkeypatch.setattr(surrogates.store, "collect", lambda *a, **kw: (_ for _ in ()).throw(_Rebuild()))
    with pytest.warns(UserWarning, match="non-finite values in mu/"), pytest.raises(_Rebuild):
        surrogates.load_or_train(task, "deploy", policy=object(), progress=False)


def test_training_that_diverges_stops_with_one_line(tmp_path, monkeypatch):
    from mjadapt import policy
    from mjadapt.policy import TrainingError

    task = tasks.load_task("linear-car")
    task = dataclasses.replace(task, policy=dataclasses.replace(task.policy, iterations=3, batch=2))
    scen = scenario_module(task.scenario)
    monkeypatch.setattr(scen, "policy_cost", lambda *a: a[1].sum() * float("nan"))
    with pytest.raises(TrainingError, match="training diverged") as info:
        policy.train_policy(task, progress=False)
    assert "\n" not in str(info.value)


def test_stale_temporaries_of_a_killed_run_are_removed(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    stale = [out / ".recording.rrd.deadbeef.tmp", out / ".metrics.json.abc123.tmp"]
    other = out / ".notes.txt.1.tmp"
    for p in stale + [other]:
        p.write_text("half-written")
    code, stderr = _call(["run", "linear-car", "--method", "none", "--steps", "2", "--quiet",
                          "--out", str(out)])
    assert code == 0, stderr
    assert not any(p.exists() for p in stale) and other.exists()
    assert (out / "recording.rrd").is_file()


def test_metrics_json_is_standard_json(tmp_path):
    from mjadapt import cache

    cache.atomic_write_json(tmp_path / "m.json", {"a": float("nan"), "b": [np.inf, np.float64(2.0)],
                                                  "c": np.array([1.0, np.nan])})
    assert _strict_json((tmp_path / "m.json").read_text()) == {"a": None, "b": [None, 2.0], "c": [1.0, None]}


def test_names_admit_derived_variants_and_method_specs_but_never_paths():
    from mjadapt.schema import TaskError, check_name

    for ok in ("deploy", "long-wheelbase", "deploy+wheelbase=1.9", "grid@10+cmp", "sweep-lag=0.4", "car2"):
        assert check_name("variant", ok) == ok
    for bad in ("../x", "a/b", ".hidden", "a..b", "", "Deploy", "/abs", "x" * 101):
        with pytest.raises(TaskError):
            check_name("variant", bad)


def test_infinity_only_where_a_field_declares_it():
    from mjadapt.schema import TaskError, build

    @dataclasses.dataclass(frozen=True)
    class Limits:
        gain: float = 1.0
        ceiling: float = dataclasses.field(default=float("inf"), metadata={"allow_inf": True})

    assert build(Limits, {"ceiling": float("inf")}, "t").ceiling == float("inf")
    for table in ({"gain": float("inf")}, {"ceiling": float("nan")}, {"gain": 1e300}):
        with pytest.raises(TaskError, match="gain|ceiling"):
            build(Limits, table, "t")
