"""Numbers into tables: rows of finished runs, CSV, per-method aggregates over seeds,
markdown tables and the plain-language readings computed from them."""

from __future__ import annotations

import csv
import dataclasses
import io
import json
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from mjadapt import cache
from mjadapt.bench import stats
from mjadapt.bench.compare import MARKS, row_key
from mjadapt.bench.jobs import CONFIG_FILE, ORACLES, Job, is_finished, method_order
from mjadapt.bench.work import read_trajectories
from mjadapt.methods import parse_spec
from mjadapt.style import number

LOWER, HIGHER, NEAR_ONE = "lower", "higher", "near-one"


def load_rows(runs_dir: Path, jobs: Iterable[Job]) -> list[dict]:
    """One row per finished run x method: task, variant, seed, steps (+ sweep), then metrics,
    the run's name and the row's config key (``bench --compare-with`` matches rows by it)."""
    rows = []
    for j in jobs:
        folder = Path(runs_dir) / j.name
        if not is_finished(folder, j.key):
            continue
        result = json.loads((folder / "metrics.json").read_text())
        config = json.loads((folder / CONFIG_FILE).read_text())["config"]
        lead = {"task": j.task, "variant": j.label, "seed": j.seed, "steps": result["steps"]}
        if j.sweep is not None:
            lead.update(surrogate_variant=j.variant, parameter=j.sweep[0], value=j.sweep[1])
        if j.grid is not None:
            (x, vx), (y, vy) = j.grid
            lead.update(surrogate_variant=j.label if j.retrain else j.variant, map=j.map_name,
                        x=x, x_value=vx, y=y, y_value=vy)
        for r in result["runs"]:
            rows.append({**lead, **r, "run": j.name, "config_key": row_key(config, r["method"])})
    return rows


def _csv_value(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, (dict, list)):
        return json.dumps(v, sort_keys=True)
    return str(v)


def write_csv(path: Path, rows: list[dict]) -> None:
    columns = list(dict.fromkeys(k for r in rows for k in r))
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for r in rows:
        w.writerow([_csv_value(r.get(c)) for c in columns])
    cache.atomic_write_text(path, buf.getvalue())


def _vals(rows, key):
    return [r[key] for r in rows if r.get(key) is not None]


def aggregate(rows: list[dict]) -> list[dict]:
    """Per method over seeds (rows of one task and variant), in the order methods appear.

    tracking error: mean and sample std of the per-seed means; max error, min gap and
    lowest coverage: the worst seed; collisions: seeds that collided; gap < D_safe,
    fallbacks, coverage: means; solve ms: median of the per-seed medians and the
    largest per-seed p95.
    """
    out = []
    for m in method_order(r["method"] for r in rows):
        rs = [r for r in rows if r["method"] == m]
        err = _vals(rs, "tracking_error_mean")
        pick = {
            "tracking_error_max": max, "min_gap_m": min, "safe_gap_violation_s": np.mean,
            "solve_ms_median": np.median, "solve_ms_p95": max, "fallback_steps": np.mean,
            "certificate_self_check": np.mean, "certificate_self_check_min": min,
            "tracking_error_normalized": np.mean, "state_set_coverage": np.mean,
            "state_set_coverage_uncalibrated": np.mean, "reach_coverage": np.mean,
            "certificate_failures": sum, "certificate_volume_ratio": np.median,
            "certificate_volume_ratio_max": max, "certificate_soundness_outside": sum,
            "path_error_mean": np.mean, "action_total_variation": np.mean,
            "action_saturation": np.mean, "compare_kept_policy_steps": np.mean,
            "hard_violation_s": max, "soft_violation_s": np.mean, "safety_interventions": np.mean,
            "safety_uncertified_steps": np.mean, "violations_while_certified": sum,
            "violations_while_certified_rate": max, "world_reach_coverage": np.mean,
            "world_reach_coverage_static": np.mean, "world_certified_coverage": np.mean,
            "world_tube_all": np.mean, "world_tube_all_static": np.mean, "world_reach_nominal": np.mean,
            "model_error_first": np.mean, "model_error_last": np.mean,
            "reference_model_error_last": np.mean, "model_recovery_steps": np.mean,
            "online_update_ms_median": np.median, "tracking_error_after_change": np.mean,
        }
        for r in rs:   # the tubes' all-k fraction out of their per-k dicts
            for key, field in (("world_tube_all", "world_tube_coverage"),
                               ("world_tube_all_static", "world_tube_coverage_static")):
                r.setdefault(key, (r.get(field) or {}).get("all"))
        agg = {"method": m, "seeds": len(rs), "steps": rs[0]["steps"],
               "tracking_error_mean": float(np.mean(err)) if err else None,
               "tracking_error_std": float(np.std(err, ddof=1)) if len(err) > 1 else None}
        for key, fn in pick.items():
            v = _vals(rs, key)
            agg[key] = float(fn(v)) if v else None
        agg["components"] = rs[0].get("components")
        agg["reference"] = rs[0].get("reference")   # bench --compare-with: not run here
        agg["diverged"] = sum(r.get("diverged_at") is not None for r in rs)
        col = _vals(rs, "collided")
        agg["collisions"] = int(sum(bool(c) for c in col)) if col else None
        hard = _vals(rs, "hard_violation_s")
        agg["hard_violations"] = int(sum(v > 0 for v in hard)) if hard else None   # seeds
        agg.update(_intervals(rs, pick, [r for r in rows if r["method"] == "none"] if m != "none" else None))
        out.append(agg)
    return out


#: Fields with a 95 % bootstrap interval over seeds (``<field>_ci_low`` / ``_ci_high``): the
#: interval of the statistic the column reports (the mean; the worst seed for the smallest
#: gap and the hard-violation time, the median for the solve time).
INTERVAL_FIELDS = ("tracking_error_mean", "tracking_error_normalized", "path_error_mean",
                   "action_total_variation", "min_gap_m", "hard_violation_s", "soft_violation_s",
                   "safe_gap_violation_s", "solve_ms_median")
#: The paired comparison with pi* (``none``) on tracking error, per method.
RATIO_FIELD = "tracking_error_ratio_vs_none"


def _per_seed(rs: list[dict], key: str) -> dict:
    return {r.get("seed", i): r[key] for i, r in enumerate(rs) if r.get(key) is not None}


def _intervals(rs: list[dict], pick: dict, none_rows: list[dict] | None) -> dict:
    """The interval columns of one method's aggregate (None bounds with fewer than 2 seeds),
    its tracking-error ratio to ``none`` (paired by seed, paired bootstrap) and the
    probability that its run beats ``none``'s run of the same seed."""
    out = {}
    for key in INTERVAL_FIELDS:
        iv = stats.interval(list(_per_seed(rs, key).values()),
                            np.mean if key == "tracking_error_mean" else pick[key])
        out[f"{key}_ci_low"], out[f"{key}_ci_high"] = (None, None) if iv is None else (iv.low, iv.high)
    mine = _per_seed(rs, "tracking_error_mean")
    ref = _per_seed(none_rows or [], "tracking_error_mean")
    both = [s for s in mine if s in ref]
    iv = stats.ratio_interval([mine[s] for s in both], [ref[s] for s in both]) if none_rows else None
    out[RATIO_FIELD] = None if iv is None else iv.point
    out[f"{RATIO_FIELD}_ci_low"], out[f"{RATIO_FIELD}_ci_high"] = (None, None) if iv is None else (iv.low, iv.high)
    out["p_improve_vs_none"] = stats.paired_improvement(mine, ref) if none_rows else None
    return out


def ratio_text(iv: stats.Interval) -> str:
    """A ratio to pi* with its interval: ``0.82× [0.7, 0.95]``."""
    text = stats.cell(iv)
    point, _, bounds = text.partition(" ")
    return f"{point}×" + (f" {bounds}" if bounds else "")


def interval_of(a: dict, key: str) -> stats.Interval | None:
    """An aggregate's ``key`` with its interval (no bounds when the aggregate has none)."""
    if a.get(key) is None:
        return None
    return stats.Interval(a[key], a.get(f"{key}_ci_low"), a.get(f"{key}_ci_high"), a.get("seeds") or 0)


def with_intervals(rows: list[dict]) -> list[dict]:
    """summary.csv's per-run rows, each with the interval columns of its task x variant x
    method group (the same on every seed's row of the group), placed after the field they
    belong to; ``seeds``, the ratio to ``none`` and ``p_improve_vs_none`` after the tracking
    error's."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["task"], r["variant"]), []).append(r)
    extra = {}
    for (t, v), rs in groups.items():
        for a in aggregate([dict(r) for r in rs]):   # copies: aggregate adds derived keys
            extra[(t, v, a["method"])] = a
    derived = {f"{k}_ci_{e}" for k in INTERVAL_FIELDS + (RATIO_FIELD,) for e in ("low", "high")}
    derived |= {"seeds", RATIO_FIELD, "p_improve_vs_none"}
    out = []
    for r in rows:
        a, new = extra[(r["task"], r["variant"], r["method"])], {}
        for k, val in r.items():
            if k in derived:   # rows read back from a summary.csv: recomputed, not kept stale
                continue
            new[k] = val
            if k in INTERVAL_FIELDS:
                new[f"{k}_ci_low"], new[f"{k}_ci_high"] = a[f"{k}_ci_low"], a[f"{k}_ci_high"]
            if k == "tracking_error_mean":
                new["seeds"] = a["seeds"]
                for c in (RATIO_FIELD, f"{RATIO_FIELD}_ci_low", f"{RATIO_FIELD}_ci_high", "p_improve_vs_none"):
                    new[c] = a[c]
        out.append(new)
    return out


def fmt(x: Any) -> str:
    """How numbers appear in the tables (4 significant digits; '—' for null)."""
    return number(x)


def best_indices(values: list, better: str) -> set[int]:
    """Indices of the best values (ties included); empty when all values are equal."""
    idx = [i for i, v in enumerate(values) if v is not None]
    if len(idx) < 2 or len({values[i] for i in idx}) == 1:
        return set()
    score = {LOWER: lambda v: v, HIGHER: lambda v: -v, NEAR_ONE: lambda v: abs(v - 1.0)}[better]
    top = min(score(values[i]) for i in idx)
    return {i for i in idx if score(values[i]) <= top + 1e-12 * max(1.0, abs(top))}


def unsafe(a: dict) -> bool:
    """A method that collided or violated a hard constraint in some seed: never "better"."""
    return bool(a.get("collisions")) or bool(a.get("hard_violations"))


def task_columns(agg: list[dict]) -> list[tuple[str, str, str | None]]:
    """(header, key, better) of a task table: safety first (collisions, smallest gap, hard and
    soft violation time, +safe's interventions), then tracking; columns only where they apply."""
    steps = agg[0]["steps"] if agg else 0
    has = lambda key: any(a.get(key) is not None for a in agg)
    cols = [("method", "method", None)]
    if has("min_gap_m"):
        cols += [("collisions (seeds)", "collisions", LOWER), ("min gap (m)", "min_gap_m", HIGHER)]
    if has("hard_violation_s"):
        cols += [("hard violation (s, worst seed)", "hard_violation_s", LOWER)]
    if has("soft_violation_s"):
        cols += [("soft violation (s)", "soft_violation_s", LOWER)]
    elif has("min_gap_m"):
        cols += [("gap < D_safe (s)", "safe_gap_violation_s", LOWER)]
    if has("safety_interventions"):
        cols += [("+safe interventions", "safety_interventions", None)]
    cols += [("action TV Σ‖Δa‖", "action_total_variation", LOWER),
             ("saturation", "action_saturation", LOWER),
             ("tracking error (mean [95 % CI])", "tracking_error_mean", LOWER),
             ("ratio to π* [95 % CI]", RATIO_FIELD, None),
             ("P(beats π*)", "p_improve_vs_none", None),
             ("max error", "tracking_error_max", LOWER)]
    if has("path_error_mean"):
        cols += [("path error (m)", "path_error_mean", LOWER)]
    cols += [("solve ms median", "solve_ms_median", LOWER), ("solve ms p95", "solve_ms_p95", LOWER),
             (f"fallbacks (of {steps} steps)", "fallback_steps", LOWER),
             ("normalized error", "tracking_error_normalized", LOWER),
             ("state-set coverage (calibrated / paper)", "state_set_coverage", NEAR_ONE),
             ("reach coverage (real)", "reach_coverage", NEAR_ONE),
             ("certificate failures", "certificate_failures", LOWER),
             ("volume ratio median (max)", "certificate_volume_ratio", LOWER),
             ("true-set samples outside", "certificate_soundness_outside", LOWER),
             ("certificate self-check", "certificate_self_check", NEAR_ONE)]
    if has("world_reach_coverage"):
        cols += [("world reach coverage online / static", "world_reach_coverage", None),
                 ("world tube coverage (all k) online / static", "world_tube_all", None),
                 ("uncertified steps", "safety_uncertified_steps", LOWER),
                 ("violations while certified", "violations_while_certified", LOWER)]
    return cols


def _cell(a: dict, key: str) -> str:
    if key == "method":
        return f"`{a['method']}`" + (f" {MARKS[a['reference']]}" if a.get("reference") else "")
    if key in INTERVAL_FIELDS or key == RATIO_FIELD:
        iv = interval_of(a, key)
        if key == RATIO_FIELD and iv is not None:
            return ratio_text(iv)
        if iv is not None and iv.low is not None:
            return stats.cell(iv)
    if key == "collisions" and a[key] is not None:
        return f"⚠ {a[key]}/{a['seeds']}" if a[key] else f"{a[key]}/{a['seeds']}"
    if key == "hard_violation_s" and a.get(key):
        return f"⚠ {fmt(a[key])}"
    if key in ("world_reach_coverage", "world_tube_all") and a.get(key) is not None:
        static = a.get("world_reach_coverage_static" if key == "world_reach_coverage" else "world_tube_all_static")
        return f"{fmt(a[key])} / {fmt(static)}"
    if key == "state_set_coverage" and a.get(key) is not None and a.get("state_set_coverage_uncalibrated") is not None:
        return f"{fmt(a[key])} / {fmt(a['state_set_coverage_uncalibrated'])}"
    if key == "certificate_volume_ratio" and a.get(key) is not None and a.get("certificate_volume_ratio_max") is not None:
        return f"{fmt(a[key])} ({fmt(a['certificate_volume_ratio_max'])})"
    if key == "certificate_self_check" and a[key] is not None and a["certificate_self_check_min"] is not None \
            and fmt(a["certificate_self_check_min"]) != fmt(a[key]):
        return f"{fmt(a[key])} (min {fmt(a['certificate_self_check_min'])})"
    return fmt(a.get(key))


def markdown_table(agg: list[dict]) -> str:
    cols = task_columns(agg)
    lines = ["| " + " | ".join(h for h, _, _ in cols) + " |",
             "|" + "|".join(":---" if k == "method" else "---:" for _, k, _ in cols) + "|"]
    # a method that collided or left its hard constraints is never "best" at anything but safety
    safety = {"collisions", "min_gap_m", "hard_violation_s", "soft_violation_s", "safe_gap_violation_s"}
    marks = {k: column_best(agg, k, b, eligible=[k in safety or not unsafe(a) for a in agg])
             for _, k, b in cols if b}
    for i, a in enumerate(agg):
        cells = []
        for _, k, b in cols:
            c = _cell(a, k)
            if b and i in marks[k][0]:
                c = f"**{c}**"
            elif b and i in marks[k][1]:
                c = f"{c} ≈"
            cells.append(c)
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def column_best(agg: list[dict], key: str, better: str, eligible: list[bool] | None = None
                ) -> tuple[set[int], set[int]]:
    """(bold, tied) row indices of one column. A column with intervals bolds its best only
    when no other eligible interval overlaps it (stats.tie_groups: the leading group is the
    best alone); the other members of a leading group smaller than the column are "tied"
    (≈); without intervals (one seed) nothing is bold. Columns without intervals keep the
    plain rule (best value, ties included). Ineligible rows (unsafe, outside the safety
    columns) are never bold nor tied."""
    eligible = eligible or [True] * len(agg)
    values = [a.get(key) if ok else None for a, ok in zip(agg, eligible)]
    if key not in INTERVAL_FIELDS or better == NEAR_ONE:
        return best_indices(values, better), set()
    idx = [i for i, v in enumerate(values) if v is not None]
    if len(idx) < 2 or len({values[i] for i in idx}) == 1:
        return set(), set()
    ivs = {str(i): interval_of(agg[i], key) for i in idx}
    if any(iv.low is None for iv in ivs.values()):   # one seed: no interval, no supported best
        return set(), set()
    lead = [int(i) for i in stats.tie_groups(ivs, lower_is_better=better == LOWER)[0]]
    if len(lead) == 1:
        return set(lead), set()
    return set(), (set(lead) if len(lead) < len(idx) else set())


def first_collisions(runs_dir: Path, jobs: Iterable[Job]) -> dict[str, float]:
    """Earliest time (s, over seeds) at which each method's gap reached 0, from trajectories."""
    out: dict[str, float] = {}
    for j in jobs:
        path = Path(runs_dir) / j.name / "trajectories.npz"
        if not is_finished(path.parent, j.key):
            continue
        tr = read_trajectories(path)
        for m, d in tr["methods"].items():
            gap = d["extras"].get("gap")
            if gap is not None and (gap <= 0).any():
                t = float(np.argmax(gap <= 0) * tr["dt"])
                out[m] = min(out.get(m, t), t)
    return out


def is_oracle(method: str) -> bool:
    """Reads the real deployment model (a physical limit, not an adapter)."""
    try:
        return parse_spec(method).model == "sim"
    except Exception:   # a spec this checkout no longer knows
        return method in ORACLES


def pareto_front(agg: list[dict], error: str, smooth: str = "action_total_variation",
                 intervals: bool = False) -> list[str]:
    """The methods (oracles and unsafe methods excluded: a method that left its hard
    constraints is never on a front) that no other such method beats on both ``error`` and
    ``smooth`` (lower is better on both; ties keep both), by increasing ``smooth``. With
    ``intervals``, "beats" needs separated 95 % intervals on both axes (the front of what
    the seeds support: it holds the point front and every method not clearly beaten)."""
    cand = [a for a in agg if a.get(error) is not None and a.get(smooth) is not None
            and not is_oracle(a["method"]) and not unsafe(a)]

    def beats(b, a):
        if intervals:
            return all(interval_of(b, k).high is not None and interval_of(a, k).low is not None
                       and interval_of(b, k).high < interval_of(a, k).low for k in (smooth, error))
        return b[smooth] <= a[smooth] and b[error] <= a[error] and (b[smooth] < a[smooth] or b[error] < a[error])
    front = [a for a in cand if not any(beats(b, a) for b in cand if b is not a)]
    return [a["method"] for a in sorted(front, key=lambda a: (a[smooth], a[error], a["method"]))]


#: Metrics of the factorial tables: (title, key, unit note).
FACTORIAL_METRICS = (("mean tracking error ‖τ_opt(t) − s_t‖", "tracking_error_mean"),
                     ("normalized tracking error (each component over τ_opt's range)", "tracking_error_normalized"),
                     ("path error (m: distance to τ_opt's path)", "path_error_mean"),
                     ("action total variation Σ‖a_t − a_{t−1}‖", "action_total_variation"))


def _factorial_cells(agg: list[dict]) -> tuple[dict, list[str], list[int]]:
    """{(optimiser, H, cmp): aggregate}, optimisers in registry order, horizons present."""
    cells, opts, hs = {}, [], set()
    for a in agg:
        try:
            spec = parse_spec(a["method"])
        except Exception:   # a spec this checkout no longer knows: leave it to the main table
            continue
        if spec.online:     # not a factorial cell: online_table sets it beside its fixed one
            continue
        cells[(spec.optimiser, spec.horizon, spec.compare)] = a
        if spec.optimiser not in opts:
            opts.append(spec.optimiser)
        hs.add(spec.horizon)
    return cells, opts, sorted(hs)


def factorial_table(agg: list[dict], key: str) -> str | None:
    """One row per optimiser, one column per (H, +cmp): the effect of each component reads
    off along a row. Cells: the mean over seeds and its ratio to ``none``."""
    cells, opts, hs = _factorial_cells(agg)
    if not any(a.get(key) is not None for a in cells.values()):
        return None
    ref = cells.get(("none", 1, False), {}).get(key)
    cols = [(h, c) for h in hs for c in (False, True)]
    head = ["optimiser"] + [f"H={h}" + ("+cmp" if c else "") for h, c in cols]
    lines = ["| " + " | ".join(head) + " |", "|:---|" + "---:|" * len(cols)]
    for o in opts:
        row = [f"`{o}`"]
        for h, c in cols:
            a = cells.get((o, h, c))
            v = None if a is None else a.get(key)
            if v is None:
                row.append("—")
                continue
            text = fmt(v)
            if ref and key != "action_total_variation" and not (o == "none"):
                text += f" ({v / ref:.2f}×)"
            if a.get("diverged"):
                text += f" ⚠{a['diverged']} diverged"
            row.append(text)
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def online_pairs(agg: list[dict]) -> list[tuple[dict, dict | None]]:
    """(``~online`` method, its fixed counterpart or None) for each online method in ``agg``."""
    by, out = {a["method"]: a for a in agg}, []
    for a in agg:
        try:
            spec = parse_spec(a["method"])
        except Exception:
            continue
        if spec.online:
            out.append((a, by.get(dataclasses.replace(spec, online=False).text)))
    return out


def online_table(agg: list[dict]) -> str | None:
    """Each ``~online`` method beside its fixed counterpart: tracking error (and after a
    scheduled change), mu_NN's one-step error over the first and last 10 % of the steps,
    the steps until it came within 1.5x of the reference's, the update's cost."""
    pairs = online_pairs(agg)
    if not pairs:
        return None
    change = any(o.get("tracking_error_after_change") is not None for o, _ in pairs)
    head = ["method", "tracking error", "fixed surrogates", "ratio"]
    head += ["after the change", "fixed, after the change"] if change else []
    head += ["μ_NN one-step error first → last 10 %", "fixed", "reference (fitted at the setting)",
             "recovery steps", "update ms median"]
    lines = ["| " + " | ".join(head) + " |", "|:---|" + "---:|" * (len(head) - 1)]
    for o, f in pairs:
        f = f or {}
        e, ef = o.get("tracking_error_mean"), f.get("tracking_error_mean")
        row = [f"`{o['method']}`", fmt(e), fmt(ef), f"{e / ef:.3g}×" if e is not None and ef else "—"]
        if change:
            row += [fmt(o.get("tracking_error_after_change")), fmt(f.get("tracking_error_after_change"))]
        row += [f"{fmt(o.get('model_error_first'))} → {fmt(o.get('model_error_last'))}",
                f"{fmt(f.get('model_error_first'))} → {fmt(f.get('model_error_last'))}",
                fmt(o.get("reference_model_error_last")), fmt(o.get("model_recovery_steps")),
                fmt(o.get("online_update_ms_median"))]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


