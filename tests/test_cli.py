"""The CLI explains itself and keeps what it finished: help lists tasks, method specs
and defaults; --version; --set derives a validated variant; piping into `head` ends
quietly; tables align; Ctrl-C keeps finished methods; outputs land in the working dir."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from mjadapt import cli
from mjadapt.schema import TaskError
from mjadapt.tasks import load_task


def _cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "mjadapt.cli", *args], capture_output=True, text=True, cwd=cwd)


def test_version_and_help_name_tasks_methods_and_defaults(capsys):
    with pytest.raises(SystemExit):
        cli.main(["--version"])
    assert capsys.readouterr().out.startswith("mjadapt ")
    with pytest.raises(SystemExit):
        cli.main(["run", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for expected in ("car", "linear-car", "cruise", "OPTIMISER[@H][~online][+cmp][+safe]", "paper-sdp", "grid",
                     "default: 0", "deployment.KEY=VALUE", "./runs/"):
        assert expected in text, expected
    with pytest.raises(SystemExit):
        cli.main(["bench", "--help"])
    assert "--method SPEC" in capsys.readouterr().out


@pytest.mark.slow
def test_describe_into_a_closed_pipe_ends_quietly():
    proc = subprocess.run(f"{sys.executable} -m mjadapt.cli describe car | head -1", shell=True,
                          capture_output=True, text=True)
    assert proc.stdout.strip() == "{" and "Traceback" not in proc.stderr and "BrokenPipe" not in proc.stderr


def test_set_derives_a_stable_validated_variant(capsys):
    task = load_task("car")
    a = task.derive("deploy", ["deployment.wheelbase=1.9", "deployment.speed=5.4"])
    b = task.derive(None, ["deployment.speed=5.40", "deployment.wheelbase=1.9"])
    assert a.name == b.name == "deploy+speed=5.4+wheelbase=1.9"
    assert (a.deployment.wheelbase, a.deployment.speed) == (1.9, 5.4)
    assert task.variant(a.name) == a  # the name is the spec: caches and make_env read it back
    assert task.derive("nominal", ["deployment.speed=6"]).deployment.wheelbase == 2.5
    assert cli.main(["describe", "car", "--set", "deployment.wheelbase=1.9", "--set", "deployment.speed=5.4"]) == 0
    desc = json.loads(capsys.readouterr().out)
    assert desc["variant"] == a.name and desc["deployment"]["wheelbase"] == 1.9
    for bad, says in [("deployment.wheelbase=abc", "expected a number"),
                      ("deployment.colour=1", "unknown key 'colour'"),
                      ("training.speed=1", "only deployment parameters"),
                      ("deployment.mjcf=x.xml", "not the model file"),
                      ("wheelbase", "TABLE.KEY=VALUE"),
                      ("deployment.wheelbase=-1", "wheelbase")]:
        with pytest.raises(TaskError, match=says):
            task.derive(None, [bad])
        assert cli.main(["describe", "car", "--set", bad]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and says.split("'")[0] in err


def test_table_aligns_any_method_name():
    runs = [{"method": m, "tracking_error_mean": 0.1, "tracking_error_max": 0.2, "solve_ms_median": None,
             "fallback_steps": 0, "certificate_coverage": 1.0, "min_gap_m": None}
            for m in ("none", "sim-oracle-lookahead@10+cmp")]
    lines = cli.metrics_table(runs).splitlines()
    assert len({len(line) for line in lines}) == 1
    assert lines[2].startswith("sim-oracle-lookahead@10+cmp  ")


def test_bench_never_reuses_a_folder_it_was_not_given(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    first = cli.fresh_bench_dir()
    first.mkdir()
    second = cli.fresh_bench_dir()
    assert second != first and not second.exists() and second.parent == tmp_path


def test_interrupt_keeps_finished_methods_and_marks_the_recording(tmp_path, monkeypatch, capsys):
    import mjadapt.run as run_mod

    real = run_mod.run_method
    calls = []

    def interrupted_second(context, method, *args, **kwargs):
        calls.append(method)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(context, method, *args, **kwargs)

    monkeypatch.setattr(run_mod, "run_method", interrupted_second)
    out = tmp_path / "run"
    out.mkdir()
    # an earlier unfinished run of mjadapt there (no finished result to keep): replaced
    (out / "metrics.json").write_text('{"task": "linear-car", "runs": [], "complete": false, "stale": true}')
    monkeypatch.chdir(tmp_path)
    code = cli.main(["run", "linear-car", "--method", "none", "--method", "grid", "--steps", "5",
                     "--out", str(out), "--quiet"])
    assert code == 130
    result = json.loads((out / "metrics.json").read_text())
    assert result["complete"] is False and [r["method"] for r in result["runs"]] == ["none"]
    assert "stale" not in result
    from mjadapt.recording import inspect_recording

    info = inspect_recording(out / "recording.rrd")
    assert info["meta"]["complete"] is False
    capsys.readouterr()
    assert cli.main(["inspect", str(out / "recording.rrd")]) == 0
    summary = capsys.readouterr().out
    assert ("INCOMPLETE" in summary or "complete: NO" in summary) and "none" in summary
    assert len(summary.splitlines()) < 60 and not summary.lstrip().startswith("{")   # ~15 truth fields per row (#12)


@pytest.mark.slow
def test_run_defaults_to_runs_under_the_working_directory(tmp_path):
    proc = _cli("run", "linear-car", "--method", "none", "--steps", "3", "--no-record", "--quiet", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout.strip().splitlines()[-1]
    assert out.startswith(str(tmp_path / "runs")), out
    assert json.loads((tmp_path / "runs").glob("*/metrics.json").__next__().read_text())["complete"] is True


def test_task_search_path_and_task_files_by_path(tmp_path, monkeypatch):
    from mjadapt.paths import TASKS_DIR
    from mjadapt.tasks import load_task as load, task_ids

    text = (TASKS_DIR / "linear-car.toml").read_text().replace('id = "linear-car"', 'id = "my-car"')
    (tmp_path / "my-car.toml").write_text(text)
    monkeypatch.setenv("MJADAPT_TASK_PATH", str(tmp_path))
    assert "my-car" in task_ids() and "car" in task_ids()
    task = load("my-car")
    assert task.mjcf_path(task.deployment.mjcf) == (TASKS_DIR.parent / "mjcf" / "linear-car.xml").resolve()
    (tmp_path / "mjcf").mkdir()  # a task's own mjcf/ folder wins over the built-in one
    (tmp_path / "mjcf" / "linear-car.xml").write_text((TASKS_DIR.parent / "mjcf" / "linear-car.xml").read_text())
    assert load(str(tmp_path / "my-car.toml")).mjcf_path("linear-car.xml") == (tmp_path / "mjcf" / "linear-car.xml").resolve()
    (tmp_path / "bad.toml").write_text(text.replace('id = "my-car"', 'id = "bad"')
                                       .replace('mjcf = "linear-car.xml"', 'mjcf = "../../my-car.toml"'))
    with pytest.raises(TaskError, match="inside an mjcf/ folder"):
        load("bad")
    with pytest.raises(TaskError, match="no such task file"):
        load("./nowhere.toml")
