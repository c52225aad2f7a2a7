"""`mjadapt bench --quick` end to end on linear-car: outputs, resume, re-run of broken runs.

One quick bench (all importable methods, the 2-value sweep, a one-net scaling table)
into a temporary folder; later tests resume it. Horizons are cut to a few steps so the
whole module stays well under 90 s on 2 cores.
"""

from __future__ import annotations

import csv
import json
import re
import shutil
from pathlib import Path

import pytest

from mjadapt import bench as bench_mod
from mjadapt.bench import aggregate, bench, fmt, is_finished, load_rows, read_trajectories
from mjadapt.bench.jobs import resolve
from mjadapt.tasks import load_task

STEPS = 6
SCALING = dict(repeats=1, widths=(8,), depths=(1,), seed=0)
DETERMINISTIC = ("none", "grid", "lifted-sdp", "paper-sdp", "sim-oracle")


def _bench(out: Path, jobs: int) -> dict:
    bench(tasks=["linear-car"], quick=True, out=out, jobs=jobs, progress=False, steps=STEPS,
          scaling=SCALING)
    return json.loads((out / "bench_status.json").read_text())


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "results"
    status = _bench(out, jobs=2)  # the process pool path
    return out, status


def _metrics(folder: Path) -> dict:
    return json.loads((folder / "metrics.json").read_text())


def _expected_methods() -> set[str]:
    methods, skipped = resolve(None)
    assert not skipped, f"methods that do not import: {skipped}"
    return set(methods)


@pytest.mark.slow
def test_quick_bench_writes_everything(quick):
    out, status = quick
    assert status["failures"] == {}
    assert status["runs_executed"] == status["runs_total"] == 3   # deploy s0 + 2 sweep values
    runs = sorted(p.name for p in (out / "runs").iterdir())
    assert runs == ["linear-car-deploy-s0", "linear-car-sweep-lag=0.3-s0", "linear-car-sweep-lag=0.7-s0"]
    main = _metrics(out / "runs" / "linear-car-deploy-s0")
    assert {r["method"] for r in main["runs"]} == _expected_methods()   # quick runs every method
    assert main["steps"] == STEPS
    sweep = _metrics(out / "runs" / "linear-car-sweep-lag=0.3-s0")
    assert sweep["deployment_params"]["lag"] == 0.3 if "deployment_params" in sweep else True
    for name in ("README.md", "summary.csv", "sweep.csv", "scaling.json"):
        assert (out / name).is_file(), name
    plots = {p.name for p in (out / "plots").glob("*.png")}
    for name in ("linear-car-deploy-trajectories.png", "linear-car-deploy-error.png",
                 "linear-car-deploy-solve-ms.png", "sweep-linear-car-lag.png", "scaling.png"):
        assert name in plots, name
    readme = (out / "README.md").read_text()
    for name in plots:
        assert f"(plots/{name})" in readme
    assert "Wall time of this invocation" in readme and "cores" in readme
    traj = read_trajectories(out / "runs" / "linear-car-deploy-s0" / "trajectories.npz")
    assert traj["tau_opt"].shape == (STEPS + 1, 3)
    for m, d in traj["methods"].items():
        assert d["states"].shape == (STEPS + 1, 3) and d["errors"].shape == (STEPS + 1,)
        row = next(r for r in main["runs"] if r["method"] == m)
        assert d["errors"][1:].mean() == pytest.approx(row["tracking_error_mean"], rel=1e-12)


@pytest.mark.slow
def test_csv_and_table_agree_with_metrics(quick):
    out, _ = quick
    with open(out / "summary.csv", newline="") as fh:
        rows = rows_csv = list(csv.DictReader(fh))
    main = _metrics(out / "runs" / "linear-car-deploy-s0")
    assert len(rows) == len(main["runs"])
    for r, m in zip(sorted(rows, key=lambda r: r["method"]), sorted(main["runs"], key=lambda r: r["method"])):
        assert (r["task"], r["variant"], int(r["seed"]), int(r["steps"])) == ("linear-car", "deploy", 0, STEPS)
        for key, value in m.items():
            cell = r[key]
            if value is None:
                assert cell == ""
            elif isinstance(value, bool):
                assert cell == str(value).lower()
            elif isinstance(value, (int, float)):
                assert float(cell) == value, key
            elif isinstance(value, dict):
                assert json.loads(cell) == value
            else:
                assert cell == value

    with open(out / "sweep.csv", newline="") as fh:
        sweep_rows = list(csv.DictReader(fh))
    for value in (0.3, 0.7):
        m = _metrics(out / "runs" / f"linear-car-sweep-lag={value:g}-s0")
        got = {r["method"]: float(r["tracking_error_mean"]) for r in sweep_rows if float(r["value"]) == value}
        assert got == {r["method"]: r["tracking_error_mean"] for r in m["runs"]}

    # the README table of linear-car: one line per method, cells formatted from metrics.json
    readme = (out / "README.md").read_text()
    section = readme.split("## `linear-car`", 1)[1].split("\n## ", 1)[0]
    main_table, factorial = section.split("**Factorial tables**", 1)
    table = [line for line in main_table.splitlines() if line.startswith("| `")]
    # the factorial tables: one row per optimiser of the roster, `none` without ratio
    rows = [line for line in factorial.split("**Components.**")[0].splitlines() if line.startswith("| `")]
    none_row = next(line for line in rows if line.startswith("| `none`"))
    assert fmt(next(r for r in main["runs"] if r["method"] == "none")["tracking_error_mean"]) in none_row
    assert len(table) == len(main["runs"])
    head = next(line for line in main_table.splitlines() if line.startswith("| method"))
    col = {h.strip(): i for i, h in enumerate(head.strip("|").split("|"))}
    # safety first: the hard-constraint column comes before tracking
    assert col["hard violation (s, worst seed)"] < col["tracking error (mean [95 % CI])"]
    for line in table:
        cells = [c.strip().strip("*") for c in line.strip("|").split("|")]
        method = cells[0].strip("`")
        m = next(r for r in main["runs"] if r["method"] == method)
        assert cells[col["hard violation (s, worst seed)"]].lstrip("⚠ ") == fmt(m["hard_violation_s"])
        assert cells[col["tracking error (mean [95 % CI])"]] == fmt(m["tracking_error_mean"])
        assert cells[col["max error"]] == fmt(m["tracking_error_max"])
        # smoothness beside tracking (the linear car has no path: no path-error column)
        assert "path error (m)" not in col
        assert cells[col["action TV Σ‖Δa‖"]] == fmt(m["action_total_variation"])
        assert cells[col["saturation"]] == fmt(m["action_saturation"])
        assert cells[col["solve ms median"]] == fmt(m["solve_ms_median"])
        assert cells[col["solve ms p95"]] == fmt(m["solve_ms_p95"])
        assert cells[col[f"fallbacks (of {STEPS} steps)"]] == fmt(m["fallback_steps"])
    # one seed: no interval, so the best tracking error is not bold and the reading says so
    best = min(main["runs"], key=lambda r: r["tracking_error_mean"])
    assert not best["hard_violation_s"]   # (an unsafe method is never bold: tested on hand-made rows)
    i = col["tracking error (mean [95 % CI])"]
    assert not any(line.strip("|").split("|")[i].strip().startswith("**") for line in table)
    assert f"`{best['method']}` tracks τ_opt best on one seed" in section
    # summary.csv's interval columns: present, empty with one seed; P(beats pi*) of one pair
    assert all(r["tracking_error_mean_ci_low"] == "" and r["seeds"] == "1" for r in rows_csv)
    assert {r["p_improve_vs_none"] for r in rows_csv if r["method"] != "none"} <= {"0.0", "0.5", "1.0"}
    # aggregate over one seed is the metrics itself
    agg = {a["method"]: a for a in aggregate([r for r in load_rows(out / "runs", bench_mod.plan(
        ["linear-car"], quick=True, steps=STEPS).main)])}
    for m in main["runs"]:
        assert agg[m["method"]]["tracking_error_mean"] == m["tracking_error_mean"]
        assert agg[m["method"]]["fallback_steps"] == m["fallback_steps"]


@pytest.mark.slow
def test_finished_run_detection(quick, tmp_path):
    out, _ = quick
    src = out / "runs" / "linear-car-deploy-s0"
    key = json.loads((src / "bench_config.json").read_text())["key"]
    folder = tmp_path / src.name
    shutil.copytree(src, folder)
    assert is_finished(folder, key)
    assert not is_finished(folder, "another-config")
    m = json.loads((folder / "metrics.json").read_text())
    m["runs"][0]["tracking_error_mean"] = 0.0   # valid JSON, but not what the run wrote
    (folder / "metrics.json").write_text(json.dumps(m))
    assert not is_finished(folder, key)


@pytest.mark.slow
def test_resume_skips_finished_runs(quick):
    out, _ = quick
    stamps = {p: p.stat().st_mtime_ns for p in (out / "runs").glob("*/metrics.json")}
    status = _bench(out, jobs=1)
    assert status["runs_executed"] == 0 and status["runs_reused"] == 3
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    assert "0 run(s) executed, 3 reused" in (out / "README.md").read_text()


@pytest.mark.slow
def test_broken_runs_are_rerun(quick):
    out, _ = quick
    runs = out / "runs"
    truncated = runs / "linear-car-sweep-lag=0.7-s0"   # metrics.json cut mid-write
    partial = runs / "linear-car-sweep-lag=0.3-s0"     # crashed before bench_config.json
    before = {f: _metrics(f) for f in (truncated, partial)}
    code_before = {f: json.loads((f / "bench_config.json").read_text())["code_sha"] for f in before}
    text = (truncated / "metrics.json").read_text()
    (truncated / "metrics.json").write_text(text[: len(text) // 2])
    (partial / "bench_config.json").unlink()
    kept = (runs / "linear-car-deploy-s0" / "metrics.json").stat().st_mtime_ns

    status = _bench(out, jobs=1)
    assert status["failures"] == {}
    assert status["runs_executed"] == 2 and status["runs_reused"] == 1
    assert set(status["run_wall_s"]) == {truncated.name, partial.name}
    assert (runs / "linear-car-deploy-s0" / "metrics.json").stat().st_mtime_ns == kept
    for folder, old in before.items():
        conf = json.loads((folder / "bench_config.json").read_text())
        assert is_finished(folder, conf["key"])
        if conf["code_sha"] is None or conf["code_sha"] != code_before[folder]:
            continue   # the sources changed between the two runs (concurrent edits): not comparable
        new = {r["method"]: r for r in _metrics(folder)["runs"]}
        for r in old["runs"]:   # same seed, same code, same numbers (no wall-clock budget)
            if r["method"] in DETERMINISTIC:
                assert new[r["method"]]["tracking_error_mean"] == r["tracking_error_mean"], r["method"]


def test_quick_plan_runs_all_methods_with_short_horizons():
    p = bench_mod.plan(quick=True)
    methods = _expected_methods()
    assert {j.seed for j in p.main} == {0}
    for j in p.main:
        assert set(j.methods) == methods
        assert j.steps == load_task(j.task).bench.quick_steps   # the task file's [bench]
    assert len({(j.task, j.sweep[0]) for j in p.sweep}) == 1 and len(p.sweep) == 2
    full = bench_mod.plan(tasks=["linear-car"])
    assert sorted(j.seed for j in full.main if j.variant == "deploy") == list(range(load_task("linear-car").bench.seeds))
    # the option variants of the task's [bench] table run on the first seed only
    assert {j.seed for j in full.main if j.variant != "deploy"} == {0}
    assert [j.sweep[1] for j in full.sweep] == [0.3, 0.4, 0.5, 0.6, 0.7]
    assert len({j.key for j in full.main + full.sweep}) == len(full.main) + len(full.sweep)
    assert re.fullmatch(r"[0-9a-f]{20}", full.main[0].key)


def test_seeds_files_gives_each_task_its_own_seeds_in_quick_mode_and_keeps_the_runs_of_fewer_seeds():
    """`--seeds files`: the task files' [bench] seeds with the quick horizons; a run it shares
    with `--seeds 3` has the same config key, so the larger bench resumes the smaller one."""
    files = bench_mod.plan(quick=True, seeds="files")
    for t in {j.task for j in files.main}:
        assert sorted(j.seed for j in files.main if j.task == t) == list(range(load_task(t).bench.seeds))
    assert {j.seed for j in files.maps} == {0, 1, 2}
    three = bench_mod.plan(quick=True, seeds=3)
    assert {j.key for j in three.jobs} <= {j.key for j in files.jobs}


def test_a_task_files_bench_table_shapes_its_plan_without_a_bench_edit(tmp_path, monkeypatch):
    """Quick horizon, default seeds and whether the full bench sweeps it: the task file says."""
    from mjadapt.paths import TASKS_DIR

    text = (TASKS_DIR / "linear-car.toml").read_text().replace('id = "linear-car"', 'id = "toy-bench"')
    text = re.sub(r"^seeds = .*\n", "", text, flags=re.M).replace(
        "[bench]", '[bench]\nquick_steps = 7\nseeds = 2\nsweep = false\nsweep_skip_reason = "a toy"')
    (tmp_path / "toy-bench.toml").write_text(text)
    monkeypatch.setenv("MJADAPT_TASK_PATH", str(tmp_path))
    quick = bench_mod.plan(methods=["none"], quick=True, sweep=False, maps=False)
    assert {j.steps for j in quick.main if j.task == "toy-bench"} == {7}
    full = bench_mod.plan(methods=["none"], maps=False)
    seeds = {t: sorted(j.seed for j in full.main if j.task == t and j.variant == "deploy")
             for t in {j.task for j in full.main}}
    assert seeds["toy-bench"] == [0, 1] and seeds["cruise"] == list(range(5)) and seeds["linear-car"] == list(range(10))
    # the [bench] safety_variants: main jobs of their own, seed 0, the safety methods
    declared = {(t, v) for t in {j.task for j in full.main} for v in load_task(t).bench.safety_variants}
    safety = {(j.task, j.variant): j for j in full.main if (j.task, j.variant) in declared}
    assert set(safety) == {("cruise", "lead-brakes"), ("cruise", "cut-in"), ("cruise", "brake-hard"),
                           ("car", "off-road")}
    # [bench] variants run the roster on every seed, option_variants on the first one
    assert {(j.variant, j.seed) for j in full.main if j.task == "car" and j.variant != "deploy"
            and (j.task, j.variant) not in declared} == {
        *((v, s) for v in ("deploy+tracking=path", "slew-limited") for s in range(10)), ("deploy+action_box=full", 0)}
    assert all(j.seed == 0 and "lifted-sdp+cmp+safe" in j.methods and "none" in j.methods
               and j.steps == load_task(j.task).episode.steps for j in safety.values())
    assert {j.task for j in full.sweep} == {"car", "linear-car"}   # car2, cruise and the toy say no
    assert "The `toy-bench` shift sweep is left out: a toy." in full.notes


def _agg(method, err, collisions=None, gap=None, fallbacks=0, solve=None):
    return {"method": method, "seeds": 2, "steps": 100, "tracking_error_mean": err,
            "tracking_error_std": 0.01, "tracking_error_max": 2 * err, "min_gap_m": gap,
            "tracking_error_mean_ci_low": 0.98 * err, "tracking_error_mean_ci_high": 1.02 * err,
            "min_gap_m_ci_low": gap, "min_gap_m_ci_high": None if gap is None else gap + 0.5,
            "collisions": collisions, "safe_gap_violation_s": None if gap is None else 1.0,
            "solve_ms_median": solve, "solve_ms_p95": solve, "fallback_steps": fallbacks,
            "certificate_self_check": 1.0, "certificate_self_check_min": 1.0}


def test_reading_states_facts_from_the_numbers():
    task = load_task("cruise")
    agg = [_agg("none", 2.0, collisions=2, gap=-1.0), _agg("paper-sdp", 2.0, 0, 3.0, 80, 30.0),
           _agg("lifted-sdp", 1.0, 0, 4.0, 5, 9.0), _agg("sim-oracle", 0.5, 0, 5.0, 0, 40.0)]
    text = " ".join(bench_mod.reading(agg, task, 2000, {"none": 183.5}))
    assert "`sim-oracle` tracks τ_opt best of the methods that kept their hard constraints: mean 0.5 [0.49, 0.51]" in text
    assert "on the learned surrogates: `lifted-sdp` tracks best" in text
    assert "`lifted-sdp` 0.5×" in text and "`sim-oracle` 0.25×" in text
    assert "The paper's method `paper-sdp` does not change the tracking error of `none`" in text
    assert "its solver failed in 80" in text
    assert "`none` collided with the lead car in 2 of 2 seeds (first at t = 183.5 s)" in text
    assert "collision-free in every seed: `paper-sdp`, `lifted-sdp`, `sim-oracle`" in text
    assert "(The paper reports a collision without adaptation at t = 183 s.)" in text   # cruise's [bench]
    table = bench_mod.markdown_table(agg)
    lifted = next(line for line in table.splitlines() if line.startswith("| `lifted-sdp`"))
    assert "**1 [0.98, 1.02]**" not in lifted and "| 1 [0.98, 1.02] |" in lifted   # best is sim-oracle
    oracle = next(line for line in table.splitlines() if line.startswith("| `sim-oracle`"))
    assert "**0.5 [0.49, 0.51]**" in oracle and "**5 [5, 5.5]**" in oracle   # lowest error, largest gap
    assert "**0/2**" in oracle and "**0/2**" in lifted and "2/2" in table.splitlines()[2]
