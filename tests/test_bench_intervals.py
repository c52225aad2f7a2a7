"""The bench tables' statistics (#36): intervals over seeds in the aggregates and summary.csv,
bold only where the intervals separate, ties marked, readings that claim no more than the
intervals support, and a method that collided never better. Synthetic per-seed rows: no runs."""

import csv

import numpy as np
import pytest

from mjadapt.bench import maps as maps_mod
from mjadapt.bench import readings, tables
from mjadapt.tasks import load_task


def _rows(method, errors, task="car", tv=1.0, collided=False):
    return [{"task": task, "variant": "deploy", "seed": s, "steps": 100, "method": method,
             "tracking_error_mean": e, "tracking_error_max": 2 * e, "action_total_variation": tv + 0.01 * s,
             "solve_ms_median": 1.0, "solve_ms_p95": 2.0, "fallback_steps": 0,
             "hard_violation_s": 1.0 if collided and s == 0 else 0.0, "collided": collided and s == 0}
            for s, e in enumerate(errors)]


RNG = np.random.default_rng(0)
NONE = list(1.0 + 0.05 * RNG.standard_normal(10))
CLEAR = [0.5 * e for e in NONE]                    # half of pi*'s error in every seed
NOISY = [e * f for e, f in zip(NONE, (0.8, 1.3) * 5)]    # 5 % worse than pi* on average: tied
CLOSE = [0.52 * e for e in NONE]                   # overlaps CLEAR


def test_aggregate_carries_intervals_the_paired_ratio_and_p_improve():
    agg = {a["method"]: a for a in tables.aggregate(_rows("none", NONE) + _rows("a", CLEAR) + _rows("b", NOISY))}
    a = agg["a"]
    assert a["seeds"] == 10
    assert a["tracking_error_mean_ci_low"] < a["tracking_error_mean"] < a["tracking_error_mean_ci_high"]
    assert a["tracking_error_ratio_vs_none"] == pytest.approx(0.5)
    assert a["tracking_error_ratio_vs_none_ci_low"] == pytest.approx(0.5)   # paired: the same ratio each seed
    assert a["p_improve_vs_none"] == 1.0 and agg["b"]["p_improve_vs_none"] == 0.5
    assert agg["b"]["tracking_error_ratio_vs_none_ci_low"] < 1 < agg["b"]["tracking_error_ratio_vs_none_ci_high"]
    assert agg["none"]["p_improve_vs_none"] is None
    one = tables.aggregate(_rows("none", NONE[:1]))[0]   # one seed: no interval
    assert one["tracking_error_mean_ci_low"] is None and one["tracking_error_mean_ci_high"] is None


def test_summary_csv_rows_keep_every_column_and_gain_the_interval_columns_after_their_field(tmp_path):
    rows = _rows("none", NONE) + _rows("a", CLEAR)
    out = tables.with_intervals(rows)
    assert [{k: r[k] for k in rows[0]} for r in out] == rows   # every existing value kept
    cols = list(out[0])
    i = cols.index("tracking_error_mean")
    assert cols[i + 1:i + 4] == ["tracking_error_mean_ci_low", "tracking_error_mean_ci_high", "seeds"]
    assert cols.index("solve_ms_median_ci_low") == cols.index("solve_ms_median") + 1
    assert "p_improve_vs_none" in cols and "action_total_variation_ci_high" in cols
    tables.write_csv(tmp_path / "summary.csv", out)
    back = list(csv.DictReader(open(tmp_path / "summary.csv")))
    assert {r["p_improve_vs_none"] for r in back if r["method"] == "a"} == {"1.0"}
    assert {r["p_improve_vs_none"] for r in back if r["method"] == "none"} == {""}


def _cells(table, method, header):
    lines = table.splitlines()
    head = [h.strip() for h in lines[0].strip("|").split("|")]
    row = next(line for line in lines[2:] if line.startswith(f"| `{method}`"))
    return [c.strip() for c in row.strip("|").split("|")][head.index(header)]


def test_bold_only_where_the_interval_clears_every_other_and_ties_marked():
    col = "tracking error (mean [95 % CI])"
    sep = tables.aggregate(_rows("none", NONE) + _rows("a", CLEAR) + _rows("b", NOISY))
    table = tables.markdown_table(sep)
    assert _cells(table, "a", col).startswith("**") and "[" in _cells(table, "a", col)
    tied = tables.aggregate(_rows("none", NONE) + _rows("a", CLEAR) + _rows("c", CLOSE))
    table = tables.markdown_table(tied)
    assert not _cells(table, "a", col).startswith("**") and _cells(table, "a", col).endswith("≈")
    assert _cells(table, "c", col).endswith("≈") and not _cells(table, "none", col).endswith("≈")
    text = " ".join(readings.reading(tied, load_task("car"), 100))
    assert "lowest mean `a`" in text and "tied within the 95 % intervals with `c`" in text
    assert "tracks τ_opt best" not in text


def test_a_method_that_collided_is_never_bold_nor_better_whatever_its_interval():
    agg = tables.aggregate(_rows("none", NONE) + _rows("a", CLEAR, collided=True) + _rows("b", NOISY))
    table = tables.markdown_table(agg)
    assert not _cells(table, "a", "tracking error (mean [95 % CI])").startswith("**")
    text = " ".join(readings.reading(agg, load_task("car"), 100))
    assert "`a` 0.5× [0.5, 0.5] (unsafe: not better)" in text
    assert "Improves on π* within the 95 % interval (ratio below 1): no method" in text
    assert "tied with π* within the interval: 1 method" in text   # b


def test_reading_claims_an_improvement_on_pi_star_only_where_the_paired_interval_is_below_one():
    agg = tables.aggregate(_rows("none", NONE) + _rows("a", CLEAR) + _rows("paper-sdp+cmp", NOISY))
    text = " ".join(readings.reading(agg, load_task("car"), 100))
    assert "Improves on π* within the 95 % interval (ratio below 1): `a` (P(beats π*) 1)" in text
    assert "The paper's method `paper-sdp+cmp` is tied with `none` within the 95 % interval" in text
    one = tables.aggregate(_rows("none", NONE[:1]) + _rows("a", CLEAR[:1]))
    text = " ".join(readings.reading(one, load_task("car"), 100))
    assert "no interval" in text and "With one seed there are no intervals" in text


def test_front_reading_names_methods_the_intervals_cannot_separate_from_the_front():
    agg = tables.aggregate(_rows("none", NONE, tv=1.0) + _rows("a", CLEAR, tv=3.0) + _rows("c", CLOSE, tv=3.05))
    assert tables.pareto_front(agg, "tracking_error_mean") == ["none", "a"]
    assert set(tables.pareto_front(agg, "tracking_error_mean", intervals=True)) == {"none", "a", "c"}
    assert "no method beats these on both either" in " ".join(readings.front_reading(agg)) and \
        "`c`" in readings.front_reading(agg)[-1]


def test_map_section_reports_each_methods_mean_and_worst_over_the_grid_with_collisions():
    rows = []
    for x in (1.0, 2.0):
        for y in (3.0, 4.0):
            for m, e in (("none", 2.0), ("cem@10", 1.0 if x == 1.0 else 3.0)):
                bad = m != "none" and (x, y) == (2.0, 4.0)
                rows.append({"task": "car", "map": "m", "surrogate_variant": "deploy", "x": "wheelbase",
                             "x_value": x, "y": "speed", "y_value": y, "seed": 0, "method": m,
                             "tracking_error_mean": e, "collided": bad, "hard_violation_s": 1.0 if bad else 0.0})
    (_, g), = maps_mod.ratio_grids(rows).items()
    (s,) = maps_mod.grid_summary(g["ratio"], g["unsafe"])
    assert (s["mean"], s["worst"], s["unsafe"], s["points"]) == (1.0, 1.5, 1, 4)
    lines = maps_mod.section({("car", "m"): g}, {"car": load_task("car")}, {})
    row = next(line for line in lines if line.startswith("| `cem@10` |"))
    assert row == "| `cem@10` | 1× | 1.5× (wheelbase = 2, speed = 3) | 1 of 4 | 2 of 4 |"
    assert "One seed per point" in " ".join(lines)
