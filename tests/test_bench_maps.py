"""Two-dimensional shift maps (task-file syntax, plan, ratios, report), the order of the
bench's jobs, and pool workers that die with their parent."""

from __future__ import annotations

import csv
import dataclasses
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from mjadapt.bench import maps as maps_mod
from mjadapt.bench import jobs as plan_mod
from mjadapt.schema import TaskError
from mjadapt.paths import TASKS_DIR
from mjadapt.tasks import load_task, load_task_file


def _car_with(tmp_path: Path, block: str) -> Path:
    text = (TASKS_DIR / "car.toml").read_text()
    head, tail = text.split("[sweep.maps.wheelbase-speed]", 1)
    tail = tail.split("\n\n", 1)[1]
    path = tmp_path / "car.toml"
    path.write_text(head + textwrap.dedent(block) + "\n" + tail)
    return path


def test_shift_maps_in_task_files():
    car, cruise = load_task("car").maps, load_task("cruise").maps
    assert [(m.x, m.y, m.x_values, m.y_values) for m in car] == [
        ("wheelbase", "speed", (1.7, 2.1, 2.5, 2.9), (4.5, 5.1, 6.0))]
    assert [(m.x, m.y) for m in cruise] == [("v_set", "ego_lag")]
    assert load_task("linear-car").maps == ()


@pytest.mark.parametrize("block, says", [
    ('[sweep.maps.m]\nx = "mass"\ny = "speed"\n', "x = 'mass': must name a swept parameter"),
    ('[sweep.maps.m]\nx = "speed"\ny = "speed"\n', "x and y name the same parameter 'speed'"),
    ('[sweep.maps.m]\nx = "wheelbase"\ny = "speed"\nz = 1\n', "unknown key 'z'"),
    ('[sweep.maps.m]\nx = "wheelbase"\ny = "speed"\ny_values = [5.0]\n', "y_values = [5.0]: expected a list"),
    ('[sweep.maps.m]\nx = "wheelbase"\ny = "speed"\nx_values = [1.0, -2.0]\n', "[sweep.maps.m] x_values"),
    ('[sweep]\nmaps = 3\n', "expected tables [sweep.maps.NAME]"),
    ('[sweep.maps."../m"]\nx = "wheelbase"\ny = "speed"\n', "map '../m': not a valid name"),
])
def test_bad_shift_maps_are_one_line_errors(tmp_path, block, says):
    if block.startswith("[sweep]\n"):   # replace the whole [sweep] table
        text = (TASKS_DIR / "car.toml").read_text()
        head, rest = text.split("[sweep]\n", 1)
        rest = rest.split("[policy]", 1)[1]
        path = tmp_path / "car.toml"
        path.write_text(head + block + "wheelbase = [1.7, 2.1]\n\n[policy]" + rest)
    else:
        path = _car_with(tmp_path, block)
    with pytest.raises(TaskError) as err:
        load_task_file(path)
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith("car.toml: ") and says in msg, msg


def test_map_plan_fixed_online_and_retrained_surrogates():
    fixed = plan_mod.plan(tasks=["car"], methods=["none"], seeds=[0, 2], sweep=False,
                          map_methods=["grid", "grid~online"])
    both = plan_mod.plan(tasks=["car"], methods=["none"], seeds=[0, 2], sweep=False,
                         map_methods=["grid", "grid~online"], retrain=True)
    car = load_task("car")
    assert len(fixed.maps) == 4 * 3 * 2 and len(both.maps) == 2 * 4 * 3 * 2
    assert {j.methods for j in fixed.maps} == {("none", "grid", "grid~online")}
    # --retrain runs the fixed methods on surrogates of the point beside, never instead of, the others
    retrained = [j for j in both.maps if j.retrain]
    beside = [j for j in both.maps if not j.retrain]
    assert {j.methods for j in retrained} == {("none", "grid")} and len(retrained) == 24
    assert {j.methods for j in beside} == {("none", "grid", "grid~online")} and all(j.reference for j in beside)
    deploy_key = fixed.main[0].config(car)["artifacts"]["surrogates"]
    nominal_key = plan_mod.artifact_keys(car, "nominal")["surrogates"]
    assert {j.config(car)["artifacts"]["surrogates"] for j in fixed.maps} == {deploy_key}
    assert {j.config(car)["artifacts"]["nominal"] for j in fixed.maps} == {nominal_key}
    retrained_keys = {j.config(car)["artifacts"]["surrogates"] for j in retrained}
    assert len(retrained_keys) == 12 and deploy_key in retrained_keys   # one point is deploy
    # the fixed runs of a --retrain bench measure the model error against the point's surrogates
    assert {j.config(car)["artifacts"]["reference"] for j in beside} == retrained_keys
    assert "nominal" in beside[0].surrogate_variants(car)
    names = {j.name for j in both.maps}
    assert len(names) == 48 and "car-map-wheelbase=1.7-speed=4.5-retrained-s2" in names
    assert len({j.key for j in fixed.maps + both.maps}) == 72
    # unavailable map methods are left out with a note, none is always there
    p = plan_mod.plan(tasks=["car"], methods=["none"], quick=True, sweep=False, map_methods=["no-such"])
    assert {j.methods for j in p.maps} == {("none",)} and any("`no-such`" in n for n in p.notes)


def test_ratio_grids_and_reading():
    rows = []
    for seed, (e_none, e_grid) in enumerate([(1.0, 0.5), (3.0, 0.5)]):
        for x, scale in ((1.0, 1.0), (2.0, 4.0)):
            for m, e in (("none", e_none), ("grid", e_grid * scale)):
                rows.append({"task": "car", "map": "m", "surrogate_variant": "deploy", "x": "wheelbase",
                             "x_value": x, "y": "speed", "y_value": 5.0, "seed": seed, "method": m,
                             "tracking_error_mean": e})
    retrained = [{**r, "surrogate_variant": "map-x"} for r in rows]
    (key, g), = maps_mod.ratio_grids(rows + retrained).items()
    assert key == ("car", "m") and g["seeds"] == [0, 1] and g["xs"] == [1.0, 2.0]
    assert g["methods"] == ["none", "grid", "grid (retrained)"]   # one map, no second none
    assert g["ratio"]["grid (retrained)"] == g["ratio"]["grid"]
    assert g["ratio"]["grid"] == {(1.0, 5.0): pytest.approx(0.25), (2.0, 5.0): pytest.approx(1.0)}
    text = " ".join(maps_mod.reading(g))
    assert "`grid` beats `none` at 1 of 2 points; best 0.25× at wheelbase = 1, speed = 5" in text


@pytest.mark.slow
def test_quick_map_bench_writes_ratios_and_heatmap(tmp_path):
    from mjadapt.bench import bench, fmt

    out = tmp_path / "results"
    bench(tasks=["car"], methods=["none"], quick=True, steps=4, sweep=False, map_methods=["grid"],
          scaling=False, jobs=1, progress=False, out=out)
    with open(out / "maps.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 8 and {r["method"] for r in rows} == {"none", "grid"}
    err = {(float(r["x_value"]), float(r["y_value"]), r["method"]): float(r["tracking_error_mean"]) for r in rows}
    readme = (out / "README.md").read_text()
    section = readme.split("## Two-dimensional shift maps", 1)[1].split("\n## ", 1)[0]
    assert "(plots/map-car-wheelbase-speed.png)" in section and (out / "plots/map-car-wheelbase-speed.png").is_file()
    assert "1 seed (0)" in section and "fixed at the `deploy` variant" in section
    table = [line for line in section.splitlines() if line.startswith("| 4.5 |") or line.startswith("| 6 |")]
    assert len(table) == 2
    for line in table:
        y = float(line.split("|")[1])
        cells = [c.strip().strip("*") for c in line.strip("|").split("|")[1:]]
        for x, cell in zip((1.7, 2.9), cells):
            assert cell == fmt(err[(x, y, "grid")] / err[(x, y, "none")])


def test_jobs_run_longest_first(tmp_path):
    p = plan_mod.plan(tasks=["linear-car"], methods=["none", "grid"], sweep=False, maps=False, seeds=3)
    p = dataclasses.replace(p, main=[j for j in p.main if j.variant == "deploy"])   # not the option variant
    assert [j.seed for j in plan_mod.order(p.main)] == [0, 1, 2]        # equal estimates: stable
    (tmp_path / p.main[2].name).mkdir()
    (tmp_path / p.main[2].name / "bench_config.json").write_text('{"wall_s": 99.0}')
    assert plan_mod.order(p.main, tmp_path)[0] is p.main[2]              # measured before
    short = plan_mod.plan(tasks=["linear-car"], methods=["none"], steps=5, sweep=False, maps=False).main[0]
    assert plan_mod.order([short, p.main[0]])[0] is p.main[0]            # estimate: steps x methods


@pytest.mark.slow
def test_pool_workers_exit_when_the_bench_is_killed(tmp_path):
    parent = tmp_path / "parent.py"
    parent.write_text(textwrap.dedent("""
        import multiprocessing, os, sys, time
        import concurrent.futures as cf
        from mjadapt.bench import work
        if __name__ == "__main__":
            pool = cf.ProcessPoolExecutor(1, multiprocessing.get_context("spawn"),
                                          initializer=work.init_worker, initargs=(True,))
            print(pool.submit(os.getpid).result(), flush=True)
            time.sleep(600)
    """))
    proc = subprocess.Popen([sys.executable, str(parent)], stdout=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])})
    try:
        worker = int(proc.stdout.readline())
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        deadline = time.time() + 15
        while time.time() < deadline and _alive(worker):
            time.sleep(0.2)
        assert not _alive(worker), "the pool worker outlived its killed parent"
    finally:
        proc.kill()


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    return "\nState:\tZ" not in state


def test_backend_errors_are_one_line_and_come_first(tmp_path):
    from mjadapt.bench import bench

    for kwargs, says in ((dict(address="10.0.0.1:6379"), "--address needs --backend ray"),
                         (dict(backend="slurm"), "--backend 'slurm': unknown")):
        with pytest.raises(TaskError, match=says):
            bench(out=tmp_path / "out", progress=False, **kwargs)
    assert not (tmp_path / "out").exists()   # nothing planned, nothing written


def test_a_map_cell_where_a_method_collides_is_marked_and_never_counted_as_helping(tmp_path):
    rows = []
    for x in (30.0, 34.5):
        for y in (0.45, 0.55):
            for m, e in (("none", 2.0), ("lifted-sdp+cmp", 1.0)):
                collided = m != "none" and (x, y) == (30.0, 0.55)
                rows.append({"task": "cruise", "map": "m", "surrogate_variant": "deploy", "x": "v_set",
                             "x_value": x, "y": "ego_lag", "y_value": y, "seed": 0, "method": m,
                             "tracking_error_mean": e, "collided": collided,
                             "hard_violation_s": 1.0 if collided else 0.0})
    (_, g), = maps_mod.ratio_grids(rows).items()
    assert g["unsafe"] == {"lifted-sdp+cmp": {(30.0, 0.55)}}
    text = " ".join(maps_mod.reading(g))
    assert "`lifted-sdp+cmp` collided or left a hard constraint at 1 of 4 points (v_set = 30, ego_lag = 0.55)" in text
    assert "beats `none` at every point of the points where it kept its hard constraints" in text
    task = load_task("cruise")
    lines = maps_mod.section({("cruise", "m"): g}, {"cruise": task}, {})
    row = next(line for line in lines if line.startswith("| 0.55 |"))
    assert "0.5 ✖ collided" in row and "**0.5 ✖" not in row        # marked, and not bold ("helps")
    assert maps_mod.heatmaps(tmp_path / "m.png", task, g).is_file()


def test_a_method_that_collides_is_never_called_better_in_the_tables():
    from mjadapt.bench import markdown_table, reading

    def agg(method, err, collisions, gap, hard, interventions=None):
        return {"method": method, "seeds": 1, "steps": 2000, "tracking_error_mean": err, "tracking_error_std": None,
                "tracking_error_max": 2 * err, "min_gap_m": gap, "collisions": collisions, "hard_violations": collisions,
                "hard_violation_s": hard, "soft_violation_s": 100.0, "safe_gap_violation_s": 100.0,
                "safety_interventions": interventions, "solve_ms_median": 1.0, "solve_ms_p95": 1.0,
                "fallback_steps": 0, "certificate_self_check": None, "certificate_self_check_min": None}
    rows = [agg("none", 2.0, 0, 40.0, 0.0), agg("lifted-sdp+cmp", 1.0, 1, -3.1, 5.5),
            agg("lifted-sdp+cmp+safe", 1.2, 0, 0.5, 0.0, interventions=12)]
    text = " ".join(reading(rows, load_task("cruise"), 2000))
    assert text.startswith("**Safety first.** Left a hard constraint")
    assert "`lifted-sdp+cmp` has the lowest tracking error (1) but left its hard constraints" in text
    assert "`lifted-sdp+cmp+safe` tracks τ_opt best of the methods that kept their hard constraints on one " \
           "seed (mean 1.2; no interval" in text
    assert "`lifted-sdp+cmp` 0.5× (unsafe: not better)" in text
    table = markdown_table(rows).splitlines()
    head = [h.strip() for h in table[0].strip("|").split("|")]
    assert head[1:5] == ["collisions (seeds)", "min gap (m)", "hard violation (s, worst seed)", "soft violation (s)"]
    assert head.index("+safe interventions") < head.index("tracking error (mean [95 % CI])")
    i = head.index("tracking error (mean [95 % CI])")
    cells = {line.split("|")[1].strip(): [c.strip() for c in line.strip("|").split("|")] for line in table[2:]}
    # one seed: no interval, so no best is bold (tests/test_bench_intervals.py: with intervals)
    assert not cells["`lifted-sdp+cmp`"][i].startswith("**") and not cells["`lifted-sdp+cmp+safe`"][i].startswith("**")
    assert cells["`lifted-sdp+cmp`"][1] == "⚠ 1/1"
