"""Issue #33, bad input at the edges: every case is one error line, exit 2, before anything
trains, and writes nothing. Generated with hypothesis (derandomized) where a class of
inputs is meant: broken MJCF models, deeply nested TOML, environment variables,
physics-infeasible values, argparse misuse, a bad bench plan."""

from __future__ import annotations

import functools
import re
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_reliability import SETTINGS, _call, _files

from mjadapt import cache, envvars, paths, tasks
from mjadapt.scenarios import scenario_module
from mjadapt.schema import TaskError
from mjadapt.tasks.physics import MAX_SUBSTEPS, MIN_TIME_CONSTANT_STEPS, substeps, time_constants

#: Generated tests reset what they patch themselves (monkeypatch.context, fresh folders).
GEN = {**SETTINGS, "suppress_health_check": [HealthCheck.too_slow, HealthCheck.function_scoped_fixture]}
MODEL_OF = {"linear-car": "linear-car.xml", "cruise": "cruise.xml", "car": "car.xml"}


def _one_error(code, stderr: str, names: list[str]) -> str:
    """Exit 2 and exactly one stderr line, an error naming one of ``names`` (no usage block,
    no traceback, no library log lines)."""
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert code == 2, (code, stderr)
    assert len(lines) == 1 and lines[0].startswith("mjadapt: error: "), stderr
    assert any(n in lines[0] for n in names), (names, lines[0])
    return lines[0]


def _no_training(monkeypatch):
    """Fail loudly if anything would be trained (the door must stop it first)."""
    from mjadapt import policy
    from mjadapt.surrogates import store

    def boom(*a, **kw):
        raise AssertionError("trained past the door")
    monkeypatch.setattr(policy, "train_policy", boom)
    monkeypatch.setattr(store, "collect", boom)


# ------------------------------------------------------------------ 2. the MJCF at the door
def _write_task(folder: Path, tid: str, model_text: str) -> Path:
    (folder / "mjcf").mkdir(parents=True, exist_ok=True)
    (folder / "mjcf" / MODEL_OF[tid]).write_text(model_text)
    path = folder / f"{tid}.toml"
    path.write_text((paths.TASKS_DIR / f"{tid}.toml").read_text())
    return path


@st.composite
def broken_model(draw):
    """(task id, MJCF text, words the error must contain) for a model the scenario cannot use."""
    tid = draw(st.sampled_from(sorted(MODEL_OF)))
    text = (paths.MJCF_DIR / MODEL_OF[tid]).read_text()
    kind = draw(st.sampled_from(["rename", "rename", "truncate", "root", "include", "filter", "inertial"]))
    if kind == "filter" and tid == "car":
        kind = "rename"
    if kind == "inertial" and tid != "cruise":
        kind = "truncate"
    if kind == "rename":
        required = scenario_module(tid).REQUIRED_MODEL_NAMES
        what = draw(st.sampled_from(sorted(required)))
        name = draw(st.sampled_from(sorted(required[what])))
        pattern = rf'(<(?:{what}|freejoint|general|position|velocity)\b[^>]*\bname="){re.escape(name)}"'
        text, n = re.subn(pattern, rf'\g<1>{name}_renamed"', text)
        assert n == 1, (tid, what, name)
        return tid, text, [repr(name), "not a valid MuJoCo model"]
    if kind == "truncate":
        cut = draw(st.integers(1, len(text) - len("</mujoco>") - 1))
        return tid, text[:cut], ["not valid XML", "not an MJCF model"]
    if kind == "root":
        return tid, text.replace("<mujoco", "<mujocox", 1).replace("</mujoco>", "</mujocox>"), ["<mujocox>"]
    if kind == "include":
        target = draw(st.sampled_from(["../outside.xml", "/etc/passwd", "sub/../../x.xml", "../../../etc/hosts"]))
        text = text.replace("<worldbody>", f'<include file="{target}"/>\n  <worldbody>', 1)
        return tid, text, ["include"]
    if kind == "filter":
        return tid, re.sub(r'(<general\b[^>]*?)dyntype="filter"', r'\1dyntype="none"', text, count=1), ["dyntype"]
    text = re.sub(r"\s*<inertial [^>]*/>", "", text, count=1)   # the lead's mass is written into it
    return tid, text, ["cannot build"]


@settings(max_examples=30, **GEN)
@given(case=broken_model())
def test_a_model_the_scenario_cannot_use_is_one_line_at_the_door(tmp_path_factory, case):
    tid, text, names = case
    folder = tmp_path_factory.mktemp("model")
    task_file = _write_task(folder, tid, text)
    before = _files(folder)
    code, stderr = _call(["describe", str(task_file)])
    line = _one_error(code, stderr, names)
    assert MODEL_OF[tid] in line
    assert _files(folder) == before


@pytest.mark.parametrize("command", ["run", "train"])
def test_a_model_lacking_a_name_stops_run_and_train_before_anything_loads(tmp_path, monkeypatch, command):
    text = (paths.MJCF_DIR / "linear-car.xml").read_text().replace('name="throttle"', 'name="gas"')
    task_file = _write_task(tmp_path / "tasks", "linear-car", text)
    _no_training(monkeypatch)
    out = tmp_path / "out"
    extra = ["--method", "grid", "--steps", "2", "--no-record"] if command == "run" else []
    code, stderr = _call([command, str(task_file), *extra, "--quiet", "--out", str(out)])
    assert "actuator 'throttle'" in _one_error(code, stderr, ["throttle"])
    assert not out.exists()


# ------------------------------------------------------------------ 3. deeply nested TOML
@st.composite
def nested(draw) -> str:
    depth = draw(st.integers(900, 6000))
    if draw(st.booleans()):
        return "[" * depth + "]" * depth
    return "{ a = " * depth + "1" + " }" * depth


@settings(max_examples=25, **GEN)
@given(value=nested(), where=st.sampled_from(["top", "episode", "variant", "set"]))
def test_deeply_nested_toml_is_one_line(tmp_path_factory, value, where):
    folder = tmp_path_factory.mktemp("nested")
    text = (paths.TASKS_DIR / "linear-car.toml").read_text()
    argv = ["describe", str(folder / "linear-car.toml")]
    if where == "top":
        text = f"deep = {value}\n" + text
    elif where == "episode":
        text = text.replace("[episode]\n", f"[episode]\ndeep = {value}\n", 1)
    elif where == "variant":
        text += f"\n[variants.deep]\nlag = {value}\n"
    else:
        argv += ["--set", f"deployment.lag={value}"]
    (folder / "linear-car.toml").write_text(text)
    code, stderr = _call(argv)
    _one_error(code, stderr, ["linear-car.toml", "--set"])
    assert len(stderr) < 400


# ------------------------------------------------------------------ 5/6. environment variables
BAD_COUNTS = st.sampled_from(["abc", "0", "-1", "1.5", "", " ", "1025", "1e3", "0x2", "two", "99999999"])


@st.composite
def bad_environment(draw) -> tuple[str, str]:
    """(variable, value) that mjadapt must refuse; ``@FILE``/``@DIR`` name sandbox paths."""
    var = draw(st.sampled_from(sorted(envvars.VARIABLES)))
    if var in (envvars.TORCH_THREADS, envvars.ROLLOUT_THREADS):
        return var, draw(BAD_COUNTS)
    if var == envvars.CACHE:
        return var, draw(st.sampled_from(["", "@FILE", "  "]))
    if var == envvars.TASK_PATH:
        return var, draw(st.sampled_from(["@DIR/nowhere", "@FILE", "@DIR/a:@DIR/nowhere"]))
    if var == envvars.ROOT:
        return var, draw(st.sampled_from(["", "@DIR", "@DIR/nowhere", "@FILE"]))
    return var, draw(st.sampled_from(["relative/cache", "cache"]))   # XDG_CACHE_HOME


@settings(max_examples=60, **GEN)
@given(bad=bad_environment(), command=st.sampled_from(["list", "describe", "run", "train", "bench"]))
def test_every_environment_variable_is_validated_with_one_line(tmp_path_factory, monkeypatch, bad, command):
    box = tmp_path_factory.mktemp("env")
    (box / "a").mkdir()
    (box / "a-file").write_text("not a folder")
    var, value = bad
    value = value.replace("@FILE", str(box / "a-file")).replace("@DIR", str(box))
    argv = {"list": ["list"], "describe": ["describe", "linear-car"],
            "run": ["run", "linear-car", "--method", "sim-oracle", "--steps", "1", "--no-record", "--out",
                    str(box / "o")],
            "train": ["train", "linear-car", "--out", str(box / "o")],
            "bench": ["bench", "--quick", "--tasks", "linear-car", "--method", "none", "--out", str(box / "o")]}
    before = _files(box)
    with monkeypatch.context() as m:
        m.setenv(var, value)
        _no_training(m)
        code, stderr = _call(argv[command])
    _one_error(code, stderr, [var])
    assert _files(box) == before


def test_an_invalid_rollout_thread_count_never_turns_sim_oracle_into_pi_star(tmp_path, monkeypatch):
    from mjadapt import run as run_mod
    from mjadapt.rollout import Rollout

    monkeypatch.setenv(envvars.ROLLOUT_THREADS, "abc")
    with pytest.raises(envvars.EnvVarError, match=envvars.ROLLOUT_THREADS):
        run_mod.execute("linear-car", methods=["sim-oracle"], steps=2, out=tmp_path / "o", record=False,
                        progress=False)
    assert not (tmp_path / "o").exists()
    env = run_mod.make_env(tasks.load_task("linear-car"), "deployment", seed=0, steps=2)
    with pytest.raises(envvars.EnvVarError):   # not the ValueError sim-oracle steps around
        Rollout(env)


@pytest.mark.slow
def test_nothing_read_at_import_time_raises(tmp_path):
    import subprocess
    import sys

    env = {"PATH": "/usr/bin:/bin", "MUJOCO_GL": "disable", "RERUN_ANALYTICS": "0",
           envvars.TORCH_THREADS: "abc", envvars.ROLLOUT_THREADS: "-3", envvars.CACHE: "",
           envvars.TASK_PATH: str(tmp_path / "nowhere"), envvars.ROOT: str(tmp_path),
           "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    code = ("import sys, mjadapt, mjadapt.cache, mjadapt.rollout, mjadapt.surrogates.fit, mjadapt.gym, "
            "mjadapt.run; print('imported', flush=True); from mjadapt import cli; sys.exit(cli.main(['list']))")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300,
                         cwd=tmp_path)
    assert out.stdout.startswith("imported"), out.stderr   # every import went through
    _one_error(out.returncode, out.stderr, [envvars.TORCH_THREADS])   # and the first command says why


# ------------------------------------------------------------------ 8/9. physics-feasible values
def _feasible(task, field: str, value: float) -> bool:
    """The rule of mjadapt.tasks.physics, restated: substeps and time constants."""
    dep = task.deployment
    h = value if field == "physics_timestep" else dep.physics_timestep
    if h > task.episode.dt or substeps(task.episode.dt, h) > MAX_SUBSTEPS:
        return False
    step = task.episode.dt / substeps(task.episode.dt, h)
    return all((value if f == field else getattr(dep, f)) >= MIN_TIME_CONSTANT_STEPS * step
               for f in time_constants(dep))


@functools.lru_cache(maxsize=None)
def _task(tid: str):
    return tasks.load_task(tid)


@settings(max_examples=60, **GEN)
@given(tid=st.sampled_from(["linear-car", "cruise", "car"]), exponent=st.floats(-9.5, -0.5),
       which=st.integers(0, 2))
def test_physics_timesteps_and_time_constants_are_feasible_or_refused(tid, exponent, which):
    task = _task(tid)
    fields = ["physics_timestep", *time_constants(task.deployment)]
    field = fields[which % len(fields)]
    value = float(f"{10 ** exponent:.3g}")
    if tid == "car" and value > 0.005:   # the car's own range (stiff tyres)
        value = 0.005
    if _feasible(task, field, value):
        assert getattr(task.derive("deploy", [f"deployment.{field}={value!r}"]).deployment, field) == value
    else:
        with pytest.raises(TaskError) as info:
            task.derive("deploy", [f"deployment.{field}={value!r}"])
        line = str(info.value)
        assert "\n" not in line and "--set deployment." in line
        assert "physics steps" in line or "control step" in line


def test_a_physics_infeasible_set_value_is_one_line_through_the_cli():
    for value, says in (("1e-9", "at most 1000"), ("0.2", "control step")):
        code, stderr = _call(["describe", "linear-car", "--set", f"deployment.physics_timestep={value}"])
        assert says in _one_error(code, stderr, ["deployment.physics_timestep"])
    code, stderr = _call(["run", "linear-car", "--set", "deployment.lag=1e-6", "--method", "none"])
    assert "5 physics steps" in _one_error(code, stderr, ["deployment.lag"])


@pytest.mark.parametrize("table, key, value", [("variants.quick", "lag", "1e-6"),
                                               ("variants.fine", "physics_timestep", "1e-9"),
                                               ("sweep", "lag", "[1e-6, 0.4]")])
def test_an_infeasible_variant_or_sweep_value_in_a_task_file_is_one_line(tmp_path, table, key, value):
    text = (paths.TASKS_DIR / "linear-car.toml").read_text()
    text = re.sub(r"^\[sweep\]\n", "[sweep]\n", text, flags=re.M)
    if table == "sweep":
        text = re.sub(r"^lag = \[.*\]$", f"lag = {value}", text, flags=re.M)
    else:
        text += f"\n[{table}]\n{key} = {value}\n"
    (tmp_path / "linear-car.toml").write_text(text)
    code, stderr = _call(["describe", str(tmp_path / "linear-car.toml")])
    assert f"[{table}" in _one_error(code, stderr, [key])


def test_data_collection_that_meets_a_physics_error_names_the_setting(tmp_path, monkeypatch):
    monkeypatch.setattr(cache, "CACHE_DIR", tmp_path / "cache")
    code, stderr = _call(["run", "car", "--set", "deployment.steer_kp=1e9", "--method", "grid", "--steps",
                          "2", "--no-record", "--quiet", "--out", str(tmp_path / "o")])
    line = _one_error(code, stderr, ["steer_kp = 1000000000.0"])
    assert "MuJoCo diverged while collecting data" in line and not (tmp_path / "o").exists()


# ------------------------------------------------------------------ argparse, list, title
@settings(max_examples=30, **GEN)
@given(argv=st.sampled_from([[], ["run"], ["frob"], ["run", "car", "--bogus"], ["run", "car", "--steps"],
                             ["run", "car", "--seed", "x"], ["bench", "--backend", "slurm"], ["inspect"],
                             ["describe"], ["train"], ["run", "car", "--env", "sim"], ["bench", "--jobs", "1.5"],
                             ["list", "extra"], ["--nope"]]),
       junk=st.lists(st.sampled_from(["--zz", "-q", "1x", "@x"]), max_size=2))   # none completes an option
def test_argparse_errors_are_one_line(argv, junk):
    code, stderr = _call([*argv, *junk])
    _one_error(code, stderr, ["error"])
    assert "usage:" not in stderr


def test_help_stays_full(capsys):
    with pytest.raises(SystemExit) as info:
        from mjadapt import cli
        cli.main(["run", "--help"])
    assert info.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage:") and "--method" in out and "--out" in out


def test_one_broken_task_file_does_not_disable_list(tmp_path, monkeypatch, capsys):
    from mjadapt import cli

    text = (paths.TASKS_DIR / "linear-car.toml").read_text()
    (tmp_path / "mine.toml").write_text(text.replace('id = "linear-car"', 'id = "mine"'))
    (tmp_path / "broken.toml").write_text("this is [not toml")
    monkeypatch.setenv(envvars.TASK_PATH, str(tmp_path))
    assert cli.main(["list"]) == 0
    out, err = capsys.readouterr()
    ids = [ln for ln in out.splitlines() if not ln.startswith(" ")]
    assert "mine" in ids and "car" in ids and "broken" not in ids
    assert len(err.splitlines()) == 1 and "broken.toml" in err


@pytest.mark.parametrize("title", ["123", "true", "[1, 2]", "{ a = 1 }", "1.5"])
def test_a_title_must_be_a_string(tmp_path, title):
    text = (paths.TASKS_DIR / "linear-car.toml").read_text()
    text = re.sub(r"^title = .*$", f"title = {title}", text, flags=re.M)
    (tmp_path / "linear-car.toml").write_text(text)
    code, stderr = _call(["describe", str(tmp_path / "linear-car.toml")])
    _one_error(code, stderr, ["title"])


# ------------------------------------------------------------------ 4. bench validates first
@settings(max_examples=20, **GEN)
@given(flag=st.sampled_from(["--tasks", "--method"]),
       name=st.one_of(st.from_regex(r"zz[a-z0-9]{1,6}", fullmatch=True),
                      st.sampled_from(["grid@0", "grid+zz", "none@5", "none+cmp", "lifted-sdp@100000",
                                       "grid@x", "cem@@2"])),
       existing=st.booleans())
def test_bench_with_a_bad_task_or_method_leaves_nothing_behind(tmp_path_factory, monkeypatch, flag, name,
                                                               existing):
    box = tmp_path_factory.mktemp("bench")
    out = box / "b"
    if existing:
        out.mkdir()
    _no_training(monkeypatch)
    argv = ["bench", "--quick", "--quiet", "--out", str(out)]
    argv += ["--tasks", name, "--method", "none"] if flag == "--tasks" else ["--tasks", "linear-car", "--method", name]
    code, stderr = _call(argv)
    _one_error(code, stderr, [name.split("@")[0].split("+")[0], "method", "task"])
    assert _files(box) == ({out} if existing else set())


# ------------------------------------------------------------------ horizons and the cache
def test_horizons_are_capped_at_the_episode_and_named_so(tmp_path):
    from mjadapt import methods, run as run_mod

    task = tasks.load_task("linear-car")
    spec = methods.resolve(["grid@1000000"], task)[0]
    assert (spec.text, spec.horizon, spec.given) == ("grid@100", 100, "grid@1000000")
    _, result = run_mod.execute(task, methods=["grid@1000000", "none"], steps=2, out=tmp_path / "o",
                                record=False, progress=False)
    assert [r["method"] for r in result["runs"]] == ["grid@100", "none"]
    assert result["runs"][0]["components"]["horizon"] == 100


def test_a_lifted_program_too_large_for_the_relaxation_stops_at_the_door(tmp_path, monkeypatch):
    _no_training(monkeypatch)
    from mjadapt import policy
    monkeypatch.setattr(policy, "load_or_train", lambda *a, **kw: (_ for _ in ()).throw(AssertionError("loaded")))
    code, stderr = _call(["run", "car", "--method", "lifted-sdp@1000000", "--no-record", "--quiet",
                          "--out", str(tmp_path / "o")])
    assert "lifted-sdp@500" in _one_error(code, stderr, ["ReLU neurons"])


@pytest.mark.slow
def test_a_lifted_horizon_refused_three_steps_in_a_row_stops_trying(tmp_path, monkeypatch):
    from mjadapt import run as run_mod
    from mjadapt.adapters import lifted_sdp

    calls = []
    real = lifted_sdp.solve_pieces

    def refused(prog, state, target, form, max_unstable, max_pieces, **kw):   # every piece "too large"
        calls.append(1)
        return real(prog, state, target, form, max_unstable, max_pieces, refuse_above=-1, **kw)
    monkeypatch.setattr(lifted_sdp, "solve_pieces", refused)
    _, result = run_mod.execute("linear-car", methods=["lifted-sdp@5"], steps=5, out=tmp_path / "o",
                                record=False, progress=False)
    row = result["runs"][0]
    assert len(calls) == lifted_sdp.GIVE_UP_AFTER
    assert row["fallback_steps"] == 5 and row["fallback_reasons"] == {"solver: too_large": 5}


def test_refused_horizons_are_retried_once_the_horizon_has_halved(monkeypatch):
    """Near the episode's end the horizon shrinks by one a step: refused at 40, 39, 38, the
    steps skip to 19 (tried, refused three times), then to 8, where the program fits."""
    import numpy as np

    from mjadapt import policy, surrogates
    from mjadapt.adapters import Context, lifted_sdp
    from mjadapt.adapters.base import Objective, StepInput, step_box
    from mjadapt.sdp.solve import SdpResult

    task = _task("linear-car")
    pi = policy.load_or_train(task, progress=False)
    context = Context(task=task, policy=pi, surrogates=surrogates.load_or_train(task, "deploy", pi, progress=False))
    hold = lifted_sdp.HorizonLiftedSDP(context, "hold")
    tried = []

    def fits_up_to_ten(prog, *a, **kw):
        h = next(k for k, p in hold.programs.items() if p is prog)
        tried.append(h)
        return SdpResult(None, None, "too_large" if h > 10 else "failed", False, 0.0, 0.0, "", {})
    monkeypatch.setattr(lifted_sdp, "solve_pieces", fits_up_to_ten)
    for k, h in enumerate(range(40, 0, -1)):
        s = pi.tau_opt[k]
        step = StepInput(k, s, pi(s), pi.tau_opt[k + 1], None, future=pi.tau_opt[k + 1:k + 1 + h])
        hold.propose(step, Objective(s, np.asarray(pi.tau_opt[k + 1:k + 1 + h])), step_box(context, step))
    assert tried == [40, 39, 38, 19, 18, 17, *range(8, 0, -1)]


def test_a_cache_location_that_is_a_file_is_reported_before_training(tmp_path, monkeypatch):
    (tmp_path / "a-file").write_text("x")
    _no_training(monkeypatch)
    monkeypatch.setenv(envvars.CACHE, str(tmp_path / "a-file"))
    code, stderr = _call(["train", "linear-car", "--set", "deployment.lag=0.45", "--quiet",
                          "--out", str(tmp_path / "o")])
    _one_error(code, stderr, [envvars.CACHE])
    monkeypatch.delenv(envvars.CACHE)
    monkeypatch.setattr(cache, "CACHE_DIR", tmp_path / "a-file" / "sub")
    code, stderr = _call(["train", "linear-car", "--set", "deployment.lag=0.45", "--quiet",
                          "--out", str(tmp_path / "o")])
    assert "not a writable folder" in _one_error(code, stderr, ["cache folder"])


def test_lag_actuators_of_the_built_model_span_a_few_physics_steps():
    """Derived from the model, whatever a scenario declares: a filter actuator faster than
    5 physics steps is refused (MuJoCo's explicit Euler activation is unstable below half a step)."""
    import mujoco

    from mjadapt.tasks import mjcf_check

    task = tasks.load_task("linear-car")
    text = (paths.MJCF_DIR / "linear-car.xml").read_text()
    for tau, ok in (("0.4", True), ("0.005", True), ("0.004", False), ("1e-6", False)):
        model = mujoco.MjModel.from_xml_string(text.replace('dynprm="0.4"', f'dynprm="{tau}"'))
        if ok:
            mjcf_check._check_lags(mujoco, model, task, "m.xml")
        else:
            with pytest.raises(TaskError, match="actuator 'throttle' has time constant"):
                mjcf_check._check_lags(mujoco, model, task, "m.xml")
