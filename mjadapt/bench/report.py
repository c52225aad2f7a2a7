"""The bench's results folder: summary.csv, sweep.csv, maps.csv, plots/ and README.md,
all rebuilt from the finished run folders (so a resumed bench reports every run)."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Iterable

from mjadapt import cache, plots
from mjadapt.bench import compare
from mjadapt.bench import maps as maps_mod
from mjadapt.bench.jobs import CONFIG_FILE, Job, Plan, is_finished, method_order
from mjadapt.bench.readings import component_effects, front_reading, online_effects, reading
from mjadapt.bench.tables import (FACTORIAL_METRICS, LOWER, aggregate, best_indices, factorial_table,
                                  first_collisions, fmt, load_rows, markdown_table, online_table, pareto_front,
                                  with_intervals, write_csv)
from mjadapt.bench.work import read_trajectories
from mjadapt.tasks import DEFAULT_VARIANT, load_task


def write_report(out: Path, p: Plan, status: dict, scaling_result: dict | None,
                 t_start: float | None = None, compare_with: Path | None = None) -> None:
    """summary.csv, sweep.csv, maps.csv, plots/ and README.md from the finished run folders;
    with ``compare_with`` (a bench folder) its rows beside these in the tables and in
    comparison.csv (:mod:`mjadapt.bench.compare`), summary.csv keeps this bench's own."""
    runs_dir = out / "runs"
    main_rows = load_rows(runs_dir, p.main)
    sweep_rows = load_rows(runs_dir, p.sweep)
    map_rows = load_rows(runs_dir, p.maps)
    write_csv(out / "summary.csv", with_intervals(main_rows))
    comparison = None
    if compare_with is not None:
        comparison = compare.join(compare_with, p)
        write_csv(out / "comparison.csv", main_rows + comparison.rows)
    if p.sweep:
        write_csv(out / "sweep.csv", sweep_rows)
    if p.maps:
        write_csv(out / "maps.csv", map_rows)
    grids = maps_mod.ratio_grids(map_rows)
    figures, plot_errors = _make_plots(out, p, main_rows, sweep_rows, grids, scaling_result)
    if t_start is not None:
        status["wall_s"] = time.perf_counter() - t_start
    text = _readme(out, p, status, main_rows, sweep_rows, grids, scaling_result, figures, plot_errors,
                   comparison)
    cache.atomic_write_text(out / "README.md", text)


def _make_plots(out, p, main_rows, sweep_rows, grids, scaling_result):
    figures: dict[str, list[tuple[str, str]]] = {}
    errors: list[str] = []
    pdir = out / "plots"
    pdir.mkdir(parents=True, exist_ok=True)

    def attempt(group: str, title: str, fn, *args):
        try:
            path = fn(*args)
            if path is not None:
                figures.setdefault(group, []).append((title, Path(path).relative_to(out).as_posix()))
        except Exception as err:  # noqa: BLE001 - a broken plot must not lose the tables
            errors.append(f"{title}: {err.__class__.__name__}: {err}")

    for (tid, variant), jobs in _group_main(p).items():
        task = load_task(tid)
        trajs = {}
        for j in jobs:
            if is_finished(out / "runs" / j.name, j.key):
                trajs[j.seed] = read_trajectories(out / "runs" / j.name / "trajectories.npz")
        if not trajs:
            continue
        group = f"{tid}/{variant}"
        stem = f"{tid}-{variant}"
        first = trajs[min(trajs)]
        attempt(group, f"τ_opt and trajectories (seed {min(trajs)})", plots.trajectories,
                pdir / f"{stem}-trajectories.png", task, first)
        if any("gap" in d["extras"] for d in first["methods"].values()):   # a scenario with a lead car
            attempt(group, f"gap and relative speed with D_safe (seed {min(trajs)})", plots.cruise_gap,
                    pdir / f"{stem}-gap.png", task, first)
        attempt(group, "tracking error over time", plots.tracking_error, pdir / f"{stem}-error.png", task, trajs)
        every = pdir / f"{stem}-error-all.png"   # written beside it by plots.tracking_error
        if every.is_file():
            figures.setdefault(group, []).append(("tracking error over time, every method (one panel per family)",
                                                  every.relative_to(out).as_posix()))
        agg = aggregate([r for r in main_rows if r["task"] == tid and r["variant"] == variant])
        fronts = {k: pareto_front(agg, k) for k in ("tracking_error_mean", "path_error_mean")}
        attempt(group, "tracking against smoothness (Pareto front)", plots.pareto, pdir / f"{stem}-pareto.png",
                task, agg, fronts)
        attempt(group, "per-step solve time", plots.solve_times, pdir / f"{stem}-solve-ms.png", task, trajs)
    for (tid, param), rows in _group_sweep(sweep_rows).items():
        task = load_task(tid)
        attempt(f"sweep {tid}/{param}", f"tracking error vs {param}", plots.sweep,
                pdir / f"sweep-{tid}-{param}.png", task, param, rows,
                getattr(task.variant(DEFAULT_VARIANT).deployment, param))
    for (tid, mname), g in grids.items():
        attempt(f"map {tid}/{mname}", "tracking error relative to `none` (heatmaps)",
                maps_mod.heatmaps, pdir / f"map-{tid}-{mname}.png", load_task(tid), g)
    if scaling_result and scaling_result.get("rows"):
        attempt("scaling", "SDP solve time vs network size", plots.scaling, pdir / "scaling.png",
                scaling_result["rows"])
    return figures, errors


def _group_main(p: Plan) -> dict[tuple[str, str], list[Job]]:
    groups: dict[tuple[str, str], list[Job]] = {}
    for j in p.main:
        groups.setdefault((j.task, j.variant), []).append(j)
    return groups


def _group_sweep(rows: list[dict]) -> dict[tuple[str, str], list[dict]]:
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        groups.setdefault((r["task"], r["parameter"]), []).append(r)
    return groups


def _finished_runs_info(runs_dir: Path, jobs: Iterable[Job]) -> tuple[float, int, list[str]]:
    """Summed wall time of the finished runs, the largest concurrency they ran at, and the
    git commits their code was at (a resumed folder can hold runs of several)."""
    total, conc, gits = 0.0, 1, {}
    for j in jobs:
        try:
            conf = json.loads((runs_dir / j.name / CONFIG_FILE).read_text())
            total += float(conf["wall_s"])
            conc = max(conc, int(conf.get("concurrency", 1)))
            gits.setdefault(str(conf.get("git") or "unknown"), None)
        except (OSError, ValueError, KeyError, TypeError, RecursionError):
            pass
    return total, conc, list(gits)


def _readme(out, p, status, main_rows, sweep_rows, grids, scaling_result, figures, plot_errors,
            comparison=None) -> str:
    L: list[str] = []
    mode = "quick" if status["quick"] else "full"
    seeds = sorted({j.seed for j in p.main})
    compute_s, concurrency, run_gits = _finished_runs_info(out / "runs", p.jobs)
    made = ", ".join(f"git `{g}`" for g in run_gits) or "git `unknown`"
    L += ["# mjadapt benchmark results", "",
          f"`mjadapt bench{' --quick' if status['quick'] else ''}` ({mode} mode): runs made at {made}; "
          f"this report written {time.strftime('%Y-%m-%d %H:%M')} at `{status.get('git') or 'unknown'}`.", "",
          f"* Tasks: {', '.join(f'`{t}`' for t in dict.fromkeys(j.task for j in p.main))}; "
          f"variants: {', '.join(f'`{v}`' for v in dict.fromkeys(j.variant for j in p.main))}; "
          f"seeds: {', '.join(map(str, seeds))}.",
          f"* Methods: {', '.join(f'`{m}`' for m in method_order(p.methods))}.",
          "* π*: " + (f"the user's policy `{p.main[0].policy}` (`--policy`) for τ_opt and every method; "
                      "the surrogates were trained for it" if p.main and p.main[0].policy
                      else "mjadapt's, trained in each task's analytic model") + ".",
          f"* Wall time of this invocation: {status['wall_s']:.0f} s on {status['cores']} cores with "
          f"{status['jobs']} parallel run(s) ({_backend(status)}); {status['runs_executed']} run(s) executed, "
          f"{status['runs_reused']} reused from an earlier invocation. Compute time of all "
          f"{status['runs_total']} runs in this folder: {compute_s:.0f} s.",
          f"* Solve times are wall-clock per step, measured while up to {concurrency} runs shared "
          f"{status['cores']} cores: contention inflates them. `pso*` methods have a wall-clock "
          "budget, so their results depend on load; every other method is deterministic given the seed.",
          "* Tracking error at step t is ‖τ_opt(t) − s_t‖₂ over the task's state vector, "
          "averaged over the episode. A cell `mean [low, high]` is the mean over seeds (the worst seed for "
          "min gap and hard violation, the median for solve ms) with its 95 % percentile-bootstrap "
          "interval over the seeds (none with one seed). **Bold** marks a column's best only where its "
          "interval overlaps no other method's; ≈ marks the methods tied with the best within the intervals "
          "(a column without either has no best the seeds support; with one seed nothing is bold there).",
          "* Per-run data: `summary.csv` (one row per run × method, every metrics field, and each "
          "headline field's interval over its task × variant × method's seeds as `<field>_ci_low` / "
          "`<field>_ci_high`, with `seeds`, `tracking_error_ratio_vs_none` and `p_improve_vs_none`). "
          "The run folders (`runs/*/metrics.json`, `runs/*/trajectories.npz`) are in the bench's output "
          "folder; they are not committed with the repository's results.", ""]
    for note in p.notes:
        L.append(f"> {note}")
        L.append("")
    if p.skipped_methods:
        L += ["**Methods skipped because they do not import in this checkout:**", ""]
        L += [f"* `{m}`: {why}" for m, why in p.skipped_methods.items()] + [""]
    if status["failures"]:
        L += ["**Failed runs (not in the tables):**", ""]
        L += [f"* `{n}`: {f['error']}" for n, f in status["failures"].items()] + [""]
    if plot_errors:
        L += ["**Plots that failed:**", ""] + [f"* {e}" for e in plot_errors] + [""]
    if comparison is not None:
        L += compare.section(comparison, p)
        main_rows = main_rows + comparison.rows

    for (tid, variant), jobs in _group_main(p).items():
        task = load_task(tid)
        rows = [r for r in main_rows if r["task"] == tid and r["variant"] == variant]
        steps = jobs[0].steps
        L += [f"## `{tid}` — {task.title}", "",
              f"Variant `{variant}`, {steps} steps of {task.episode.dt:g} s, "
              f"{len({r['seed'] for r in rows})} seed(s).", ""]
        if not rows:
            L += ["No finished runs.", ""]
            continue
        agg = aggregate(rows)
        L += [markdown_table(agg), "",
              "Safety first: collisions (⚠: in some seed), smallest gap, seconds in which a hard / "
              "soft `[safety]` constraint was violated (real states), `+safe`'s interventions; a method "
              "that collided or left a hard constraint is never bold. "
              "Tracking error: mean over seeds of the per-run mean error [95 % bootstrap interval]; ratio "
              "to π*: mean error over mean error of `none` on the same seeds, with a paired bootstrap "
              "interval; P(beats π*): fraction of seeds whose run has a lower error than `none`'s run of "
              "that seed (ties half); max error, min gap: worst seed; "
              "gap < D_safe, fallbacks, coverages: mean over seeds; solve ms: median of per-seed "
              "medians, largest per-seed p95. State-set coverage: fraction of steps whose real next "
              "MuJoCo state lay in Algorithm 1's predicted set (calibrated / the paper's Σ_NN; nominal "
              "p = 0.9). Reach coverage: fraction of certified steps whose real next state lay in the "
              "certified reach set (it bounds μ_NN's prediction over the state set, not process noise "
              "or model error, so below 1 is expected). Volume ratio: certified volume over the "
              "minimum-volume ellipsoid of sampled residuals (1 is tight). True-set samples outside: "
              "samples of the true state set pushed through embedder and μ_NN that left the "
              "certificate (soundness; must be 0). Self-check: samples of the SDP's own input set "
              "inside its ellipsoid (solver sanity; must be 1). World reach / tube coverage: fraction of "
              "steps whose real next state (whole real H_s-step future) lay in the world reach set "
              "(tube) of the applied actions, online / static radius, nominal p; uncertified steps: "
              "steps whose action's plan [a, backup, ...] left the hard constraints; violations while "
              "certified: certified steps whose real future violated one (docs/truth.md).", ""]
        L += ["**Factorial tables** (one row per optimiser, one column per horizon H and "
              "comparison step `+cmp`; mean over seeds, in brackets the ratio to `none`, π* unchanged; "
              "— : not in the roster, see the methods section of the repository README):", ""]
        for title, key in FACTORIAL_METRICS:
            table = factorial_table(agg, key)
            if table is not None:
                L += [f"*{title}*", "", table, ""]
        L += ["**Components.** Tracking error: " + " ".join(component_effects(agg)), ""]
        table = online_table(agg)
        if table is not None:
            L += ["**Fixed versus online surrogates.** `~online` methods start from the `nominal` "
                  "variant's surrogates (MuJoCo at the training parameters) and learn from their own "
                  "episode; the fixed ones use the variant's own (trained at this setting beforehand). "
                  "μ_NN one-step error: ‖μ_NN(s_t, a_t) − s_{t+1}‖ against MuJoCo (docs/design.md §2.4).",
                  "", table, "", "**Reading.** " + " ".join(online_effects(agg)), ""]
        if any(a.get("path_error_mean") is not None for a in agg):
            L += ["**Components.** Path error: " + " ".join(component_effects(agg, "path_error_mean")), ""]
        hits = first_collisions(out / "runs", jobs) if any(a["collisions"] for a in agg) else {}
        L += ["**Reading.** " + " ".join(reading(agg, task, steps, hits)), ""]
        L += ["**Tracking against smoothness.** " + " ".join(front_reading(agg)), ""]
        for title, rel in figures.get(f"{tid}/{variant}", []):
            L.append(f"* [{title}]({rel})")
        L.append("")

    L += ["## Shift sweep", ""]
    if not p.sweep:
        L += ["Not run (quick mode without a sweep, or sweep disabled).", ""]
    else:
        L += ["Each value changes one deployment parameter of the `deploy` variant (seed 0). "
              "**The fixed surrogates stay those trained on the `deploy` variant**, so away from the deploy "
              "value the surrogate-based adapters face a model mismatch (that is the point: how does "
              "adaptation degrade when the learned model is wrong?); `~online` methods start from the "
              "`nominal` variant's and learn from the episode; the MuJoCo environment, and hence "
              "`sim-oracle`, uses the swept value. Cells: mean tracking error (one seed per value: no "
              "interval, so no cell is bold; ✖: collided or left a hard constraint, never best). "
              "All rows in `sweep.csv`.", ""]
        for (tid, param), rows in _group_sweep(sweep_rows).items():
            task = load_task(tid)
            dv = getattr(task.variant(DEFAULT_VARIANT).deployment, param)
            methods = method_order(r["method"] for r in rows)
            values = sorted({r["value"] for r in rows})
            L += [f"### `{tid}`: `{param}` (deploy value {dv:g})", "",
                  "| " + param + " | " + " | ".join(f"`{m}`" for m in methods) + " |",
                  "|---:|" + "---:|" * len(methods)]
            best_at = {}
            for v in values:
                here = {r["method"]: r for r in rows if r["value"] == v}
                errs = [here.get(m, {}).get("tracking_error_mean") for m in methods]
                bad = [bool(here.get(m, {}).get("collided")) or (here.get(m, {}).get("hard_violation_s") or 0) > 0
                       for m in methods]
                # one seed per value: no interval, so no cell is bold (unsafe ones never are)
                b = best_indices([None if x else e for e, x in zip(errs, bad)], LOWER) \
                    if len({r["seed"] for r in rows}) > 1 else set()
                cells = [(f"**{fmt(e)}**" if i in b else fmt(e)) + (" ✖" if bad[i] else "")
                         for i, e in enumerate(errs)]
                L.append(f"| {v:g}{' (deploy)' if v == dv else ''} | " + " | ".join(cells) + " |")
                scored = [(e, m) for e, m, x in zip(errs, methods, bad) if e is not None and not x]
                if scored:
                    best_at[v] = min(scored)[1]
            L.append("")
            summary = maps_mod.grid_summary(
                {m: {r["value"]: r.get("tracking_error_mean") for r in rows if r["method"] == m} for m in methods},
                {m: {r["value"] for r in rows if r["method"] == m and (
                    r.get("collided") or (r.get("hard_violation_s") or 0) > 0)} for m in methods})
            if summary:
                L += [f"*Over the grid* ({len(values)} values): mean and worst tracking error per method, and "
                      "the values where it collided or left a hard constraint.", "",
                      "| method | mean error | worst error (at) | ✖ collided / left a hard constraint |",
                      "|:---|---:|---:|---:|"]
                L += [f"| `{x['method']}` | {fmt(x['mean'])} | {fmt(x['worst'])} ({param} = {x['worst_at']:g}) | "
                      f"{x['unsafe']} of {x['points']} |" for x in summary] + [""]
            nseeds = len({r["seed"] for r in rows})
            if best_at:
                L += ["**Reading.** Lowest error per value"
                      + (" (one seed per value: single runs without an interval, so not an established "
                         "ordering)" if nseeds < 2 else "") + ": "
                      + ", ".join(f"{v:g}: `{m}`" for v, m in best_at.items()) + ".", ""]
                for m in methods:   # diverged or missing points (no error) are left out
                    pts = sorted((r["value"], r["tracking_error_mean"]) for r in rows
                                 if r["method"] == m and r.get("tracking_error_mean") is not None)
                    if len(pts) > 1:
                        lo, hi = min(pts, key=lambda t: t[1]), max(pts, key=lambda t: t[1])
                        L.append(f"* `{m}`: error {fmt(lo[1])} at {param} = {lo[0]:g} to {fmt(hi[1])} "
                                 f"at {hi[0]:g}.")
                L.append("")
            for title, rel in figures.get(f"sweep {tid}/{param}", []):
                L.append(f"* [{title}]({rel})")
            L.append("")

    L += maps_mod.section(grids, {t: load_task(t) for t, _ in grids}, figures, bool(p.maps))

    L += ["## SDP solve time versus network size", ""]
    if not scaling_result:
        L += ["Not run.", ""]
    elif scaling_result.get("error"):
        L += [f"Not available: {scaling_result['error']}", ""]
    else:
        rows = scaling_result["rows"]
        conf = scaling_result["config"]
        L += [f"`mjadapt.sdp.scaling.scaling_table(repeats={conf['repeats']}, widths={tuple(conf['widths'])}, "
              f"depths={tuple(conf['depths'])}, seed={conf['seed']})`: random ReLU nets [5, width × depth, 4], "
              "measured alone (no other run in parallel) in "
              f"{scaling_result.get('wall_s', float('nan')):.0f} s. ms per call after the first "
              "(first_ms: the call that compiles the program).", "",
              "| method | width | depth | median ms | p95 ms | solver median ms | first ms | ok rate | timed calls |",
              "|:---|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for r in rows:
            L.append(f"| `{r['method']}` | {r['width']} | {r['depth']} | {fmt(r.get('median_ms'))} | "
                     f"{fmt(r.get('p95_ms'))} | {fmt(r.get('solver_median_ms'))} | {fmt(r.get('first_ms'))} | "
                     f"{fmt(r.get('ok_rate'))} | {r.get('n_timed', '—')} |")
        L.append("")
        facts = []
        for m in dict.fromkeys(r["method"] for r in rows):
            rs = [r for r in rows if r["method"] == m]
            small, large = min(rs, key=lambda r: r["hidden"]), max(rs, key=lambda r: r["hidden"])
            if small is not large:
                facts.append(f"`{m}` {fmt(small['median_ms'])} ms at {small['width']}×{small['depth']} → "
                             f"{fmt(large['median_ms'])} ms at {large['width']}×{large['depth']}")
        if facts:
            L += ["**Reading.** Median solve time from the smallest to the largest net: " + "; ".join(facts) + ".", ""]
        for title, rel in figures.get("scaling", []):
            L.append(f"* [{title}]({rel})")
        L.append("")
    return "\n".join(L).rstrip() + "\n"


def _backend(status: dict) -> str:
    b = status.get("backend", "local")
    if b == "ray":
        return "Ray backend" + (f" at {status['address']}" if status.get("address") else ", local Ray instance")
    return "local process pool" if status["jobs"] > 1 else "in one process"

