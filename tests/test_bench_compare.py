"""bench --compare-with: reference rows matched per run x method by the row config key
(exact, unverified, excluded), and the fact that makes per-row reuse honest: a method's
numbers do not depend on the methods run beside it."""

from __future__ import annotations

import pytest

from mjadapt.bench import compare
from mjadapt.bench.jobs import plan
from mjadapt.bench.tables import write_csv
from mjadapt.run import execute
from mjadapt.tasks import load_task

TIMING = ("wall_s", "solve_ms_median", "solve_ms_p95", "solver_ms_median")


@pytest.mark.slow
def test_a_methods_row_does_not_depend_on_the_methods_beside_it(tmp_path):
    kw = dict(steps=6, record=False, progress=False)
    _, alone = execute("linear-car", methods=["grid@3+cmp"], out=tmp_path / "a", **kw)
    _, beside = execute("linear-car", methods=["none", "grid", "grid@3+cmp"], out=tmp_path / "b", **kw)
    mine = beside["runs"][2]
    assert mine["method"] == "grid@3+cmp"
    for key, value in alone["runs"][0].items():
        if key not in TIMING:
            assert mine[key] == value, key


def _plan():
    return plan(tasks=["linear-car"], methods=["grid"], quick=True, sweep=False, maps=False)


def test_reference_rows_are_exact_unverified_or_excluded(tmp_path):
    p = _plan()
    job = p.main[0]
    config = job.config(load_task("linear-car"))
    lead = {"task": "linear-car", "variant": "deploy", "seed": 0, "steps": job.steps}
    rows = [
        {**lead, "method": "none", "tracking_error_mean": 2.5, "components": {"optimiser": "none"},
         "collided": None, "config_key": compare.row_key(config, "none")},
        {**lead, "method": "grid@10", "tracking_error_mean": 1.0, "config_key": "0" * 20},
        {**lead, "method": "pso", "tracking_error_mean": 1.5},                 # no key: an old reference
        {**lead, "method": "grid", "tracking_error_mean": 9.0, "config_key": compare.row_key(config, "grid")},
        {**lead, "steps": job.steps + 1, "method": "cem", "tracking_error_mean": 1.2},
    ]
    (tmp_path / "ref").mkdir()
    write_csv(tmp_path / "ref" / "summary.csv", rows)
    c = compare.join(tmp_path / "ref", p)
    got = {r["method"]: r["reference"] for r in c.rows}
    assert got == {"none": compare.EXACT, "pso": compare.UNVERIFIED}   # grid: this bench's own row
    assert c.excluded == [(job.name, "grid@10", "config key differs (task file, artifacts or pi*)")]
    none = next(r for r in c.rows if r["method"] == "none")
    assert none["tracking_error_mean"] == 2.5 and none["seed"] == 0 and none["components"] == {"optimiser": "none"}
    assert none["collided"] is None
    text = "\n".join(compare.section(c, p))
    assert "1 rows whose config key equals" in text and "`linear-car-deploy-s0` `grid@10`" in text


def test_another_policy_never_matches_mjadapts_rows(tmp_path):
    p = _plan()
    mine = plan(tasks=["linear-car"], methods=["grid"], quick=True, sweep=False, maps=False,
                policy="mjadapt.scenarios.linear_car:zoh_matrices")   # any importable callable will do
    task = load_task("linear-car")
    assert compare.row_key(p.main[0].config(task), "none") != compare.row_key(mine.main[0].config(task), "none")


def test_pso_p95_keeps_its_budget_source_in_the_key():
    config = _plan().main[0].config(load_task("linear-car"))
    with_sdp = {**config, "methods": ["paper-sdp", "pso-p95"]}
    alone = {**config, "methods": ["pso-p95"]}
    assert compare.row_key(with_sdp, "pso-p95") != compare.row_key(alone, "pso-p95")
    assert compare.row_key(with_sdp, "grid") == compare.row_key(alone, "grid")
