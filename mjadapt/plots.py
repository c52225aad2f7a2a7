"""Benchmark figures (matplotlib, Agg, PNG) in the method styles of :mod:`mjadapt.style`,
readable at page width (at most :data:`MAX_WIDTH_PX`): every axis carries its unit, legends
sit outside the data, log axes are floored at the data (never at the t = 0 zero), a panel
draws at most :data:`MAX_CURVES` methods (``none`` and each optimiser family's best; the
error plot puts every method into ``*-all.png``, one panel per family).

Every function takes an output path and data read back from a run folder
(:func:`mjadapt.bench.read_trajectories`, CSV rows, scaling rows), writes one PNG and
returns its path. Nothing here runs an episode.
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.ticker  # noqa: E402,F401
import numpy as np  # noqa: E402

from mjadapt import style as _style  # noqa: E402
from mjadapt.plotbase import (DPI, ERROR_LABEL, EXTRA_COLORS, MAX_CURVES, MAX_WIDTH_PX,  # noqa: E402,F401
                              REFERENCE_STYLE, UNITS, UNSAFE_COLOR, UNSAFE_NOTE, _clip_view, _legend,
                              _legend_right, _log_floor, _log_if_decades, _MPL, _save, _time, color, label,
                              line)
from mjadapt.scenarios.scene import scene_of  # noqa: E402


def _collision_step(d: dict) -> int | None:
    """The first step where the gap to the lead car closed (a collision), if any."""
    gap = d["extras"].get("gap")
    if gap is None:
        return None
    hit = np.flatnonzero(np.asarray(gap) <= 0)
    return int(hit[0]) if hit.size else None


def _shown(traj: dict) -> list[str]:
    """The methods a one-seed figure draws: ``none`` and each family's best by tracking error."""
    scores = {m: float(np.mean(d["errors"])) for m, d in traj["methods"].items()}
    return _style.best_of_families(scores, {m for m, d in traj["methods"].items() if _collision_step(d) is not None})


def _shown_note(shown: list[str], total: int, path: Path) -> str | None:
    every = Path(path).stem.rsplit("-", 1)[0] + "-error-all.png"   # the tracking_error plot's sibling
    return None if len(shown) == total else (f"{len(shown)} of {total} methods: none and\neach optimiser "
                                             f"family's best\nby tracking error (all in {every})")


def trajectories(path: Path, task, traj: dict) -> Path:
    """The paper-style figure: τ_opt and the state of ``none`` and each family's best method,
    one panel per component (plus the scene's physical plane, e.g. the car's x–y plane)."""
    names = traj["state_names"]
    dt = traj["dt"]
    tau = traj["tau_opt"]
    shown = _shown(traj)
    methods = {m: traj["methods"][m] for m in shown}
    plane = scene_of(task).trajectory_plane
    plane = [names.index(n) for n in plane] if plane is not None and set(plane) <= set(names) else None
    n = len(names) + (1 if plane else 0)
    cols = 2 if n > 1 else 1
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5.0 * cols, 2.5 * rows), squeeze=False)
    axes = axes.ravel()
    for i, name in enumerate(names):
        ax = axes[i]
        for m, d in methods.items():
            s = d["states"]
            ax.plot(_time(len(s), dt), s[:, i], **line(m))
        ax.plot(_time(len(tau), dt), tau[:, i], **REFERENCE_STYLE)
        _clip_view(ax, [tau[:, i]] + [d["states"][:, i] for m, d in methods.items() if m == "none"],
                   {m: d["states"][:, i] for m, d in methods.items()})
        ax.set_ylabel(label(name))
        ax.set_xlabel("t (s)")
        ax.grid(alpha=0.3)
    if plane:
        ax, (i, j) = axes[len(names)], plane
        for m, d in methods.items():
            ax.plot(d["states"][:, i], d["states"][:, j], **line(m))
        ax.plot(tau[:, i], tau[:, j], **REFERENCE_STYLE)
        ax.set_xlabel(label(names[i]))
        ax.set_ylabel(label(names[j]))
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    for ax in axes[n:]:
        ax.set_visible(False)
    fig.suptitle(f"{task.id}: τ_opt and the deployment trajectories")
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    _legend(fig, axes[:n], _shown_note(shown, len(traj["methods"]), path))
    return _save(fig, path)


def cruise_gap(path: Path, task, traj: dict) -> Path:
    """Cruise: the gap d_rel, its margin to D_safe = D_default + t_gap v_ego (one line: margin
    0), and v_rel, for ``none`` and each family's best; collisions marked ✖."""
    names = traj["state_names"]
    dt = traj["dt"]
    tau = traj["tau_opt"]
    shown = _shown(traj)
    methods = {m: traj["methods"][m] for m in shown}
    i_d, i_v = names.index("d_rel"), names.index("v_rel")
    fig, (a1, a2, a3) = plt.subplots(3, 1, figsize=(9, 7.5), sharex=True)
    margins = {}
    for m, d in methods.items():
        s = d["states"]
        t = _time(len(s), dt)
        a1.plot(t, s[:, i_d], **line(m))
        gap, safe = d["extras"].get("gap"), d["extras"].get("safe_gap")
        if gap is not None and safe is not None:
            k = min(len(gap), len(safe))
            margins[m] = np.asarray(gap[:k]) - np.asarray(safe[:k])
            a2.plot(_time(k, dt), margins[m], **line(m))
        a3.plot(t, s[:, i_v], **line(m))
        hit = _collision_step(d)
        if hit is not None and hit < len(s):
            a1.plot([hit * dt], [s[hit, i_d]], marker="X", markersize=11, color=UNSAFE_COLOR,
                    markeredgecolor="black", linestyle="none", zorder=5, label="collision (gap ≤ 0)")
    a1.plot(_time(len(tau), dt), tau[:, i_d], **REFERENCE_STYLE)
    a3.plot(_time(len(tau), dt), tau[:, i_v], **REFERENCE_STYLE)
    none = methods.get("none")
    _clip_view(a1, [tau[:, i_d], np.zeros(1)] + ([none["states"][:, i_d]] if none else []),
               {m: d["states"][:, i_d] for m, d in methods.items()})
    if margins:
        _clip_view(a2, [np.zeros(1)] + ([margins["none"]] if "none" in margins else []), margins)
    _clip_view(a3, [tau[:, i_v]] + ([none["states"][:, i_v]] if none else []),
               {m: d["states"][:, i_v] for m, d in methods.items()})
    a1.axhline(0.0, color="grey", linewidth=0.8)
    hidden = {m: _collision_step(d) for m, d in traj["methods"].items() if m not in methods}
    hidden = [f"{m} (t = {k * dt:.3g} s)" for m, k in hidden.items() if k is not None]
    if hidden:   # a collision is never hidden by the curve selection
        a1.text(0.01, 0.03, "also collided (not drawn): " + ", ".join(hidden), transform=a1.transAxes,
                fontsize=7, color=UNSAFE_COLOR, va="bottom", wrap=True)
    a2.axhline(0.0, color="black", linewidth=1.2, linestyle="-.", label="D_safe (margin 0)")
    a2.axhspan(a2.get_ylim()[0], 0.0, color=UNSAFE_COLOR, alpha=0.07, linewidth=0)
    a1.set_ylabel("d_rel (m)")
    a2.set_ylabel("gap − D_safe (m)")
    a3.set_ylabel("v_rel (m/s)")
    a3.set_xlabel("t (s)")
    for ax in (a1, a2, a3):
        ax.grid(alpha=0.3)
    if not margins:
        a2.set_visible(False)
    fig.suptitle(f"{task.id}: gap to the lead car, its margin to D_safe, relative speed")
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    _legend(fig, [a1, a2, a3], _shown_note(shown, len(traj["methods"]), path))
    return _save(fig, path)


def _error_curves(trajs: dict[int, dict]) -> dict[str, np.ndarray]:
    """Method -> its per-seed error curves (seeds × steps, cut to the shortest)."""
    first = next(iter(trajs.values()))
    out = {}
    for m in first["methods"]:
        errs = [tr["methods"][m]["errors"] for tr in trajs.values() if m in tr["methods"]]
        n = min(len(e) for e in errs)
        out[m] = np.stack([np.asarray(e[:n], float) for e in errs])
    return out


def _error_panel(ax, curves: dict[str, np.ndarray], dt: float, methods: list[str], band: bool = True) -> None:
    for m in methods:
        E = curves[m]
        t = _time(E.shape[1], dt)
        ax.plot(t, E.mean(0), **line(m))
        if band and len(E) > 1:
            ax.fill_between(t, E.min(0), E.max(0), color=color(m), alpha=0.15, linewidth=0)


def _error_scale(ax, means: dict[str, np.ndarray]) -> None:
    """Log when the errors span decades (the t = 0 zero aside), floored at the data."""
    late = [v[1:] for v in means.values()]
    _log_if_decades(ax, np.concatenate(late) if late else np.zeros(0), decades=2.0)
    if ax.get_yscale() == "log":
        _log_floor(ax, late)
    elif "none" in means:   # the view follows the unadapted policy's error
        _clip_view(ax, [means["none"], np.zeros(1)], means, room=2.0)


def tracking_error(path: Path, task, trajs: dict[int, dict]) -> Path:
    """‖τ_opt(t) − s_t‖ over time: mean over seeds, shaded min–max, for ``none`` and each
    family's best (by the mean over time and seeds); every method, one panel per family,
    in ``<stem>-all.png`` beside it."""
    curves = _error_curves(trajs)
    dt = next(iter(trajs.values()))["dt"]
    means = {m: E.mean(0) for m, E in curves.items()}
    shown = _style.best_of_families({m: float(v.mean()) for m, v in means.items()})
    seeds = len(trajs)
    what = f"{seeds} seed{'s' if seeds > 1 else ''}" + (" (mean, min–max shaded)" if seeds > 1 else "")
    fig, ax = plt.subplots(figsize=(9, 4))
    _error_panel(ax, curves, dt, shown)
    _error_scale(ax, {m: means[m] for m in shown})
    ax.set_xlabel("t (s)")
    ax.set_ylabel(ERROR_LABEL)
    ax.set_title(f"{task.id}: tracking error, {what}")
    ax.grid(alpha=0.3, which="both")
    _legend_right(ax, title=_shown_note(shown, len(curves), path), title_fontsize=7)
    out = _save(fig, path)
    if len(shown) < len(curves):
        tracking_error_all(Path(path).with_name(Path(path).stem + "-all.png"), task, trajs)
    return out


def tracking_error_all(path: Path, task, trajs: dict[int, dict]) -> Path:
    """Every method's tracking error, one panel per optimiser family (``none`` in each as
    the reference), shared axes."""
    curves = _error_curves(trajs)
    dt = next(iter(trajs.values()))["dt"]
    groups = _style.by_family(list(curves))
    cols = 2 if len(groups) > 1 else 1
    rows = math.ceil(len(groups) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(6.6 * cols, 2.5 * rows), sharex=True,
                             sharey=True, squeeze=False)
    means = {m: E.mean(0) for m, E in curves.items()}
    for ax, (fam, ms) in zip(axes.flat, groups):
        _error_panel(ax, curves, dt, (["none"] if "none" in curves else []) + ms, band=False)
        ax.set_title(fam, fontsize=9, loc="left")
        ax.grid(alpha=0.3, which="both")
        _legend_right(ax)
        if ax in axes[:, 0]:
            ax.set_ylabel(ERROR_LABEL, fontsize=8)
        ax.set_xlabel("t (s)")
        ax.xaxis.set_tick_params(labelbottom=True)
    for ax in axes.flat[len(groups):]:
        ax.set_visible(False)
    _error_scale(axes.flat[0], means)
    seeds = len(trajs)
    fig.suptitle(f"{task.id}: tracking error of every method by optimiser family, mean over {seeds} "
                 f"seed{'s' if seeds > 1 else ''}")
    fig.tight_layout(rect=(0, 0, 1, 0.98))
    return _save(fig, path)


def solve_times(path: Path, task, trajs: dict[int, dict]) -> Path | None:
    """Per-step decision time per method (all seeds pooled): one horizontal box per method on
    a log axis, methods down the page (readable at page width whatever their number)."""
    first = next(iter(trajs.values()))
    data, labels = [], []
    for m in first["methods"]:
        v = np.concatenate([tr["methods"][m]["solve_ms"] for tr in trajs.values() if m in tr["methods"]])
        v = v[np.isfinite(v) & (v > 0)]
        if len(v):
            data.append(v)
            labels.append(m)
    if not data:
        return None
    fig, ax = plt.subplots(figsize=(8.5, 0.27 * len(data) + 1.4))
    pos = np.arange(len(data), 0, -1)   # the first method on top
    flat = {"orientation": "horizontal"} if _MPL >= (3, 10) else {"vert": False}   # renamed in 3.10
    box = ax.boxplot(data, positions=pos, **flat, patch_artist=True, showfliers=True, whis=(5, 95),
                     widths=0.6, flierprops=dict(markersize=2, alpha=0.3), medianprops=dict(color="black"))
    for patch, m in zip(box["boxes"], labels):
        patch.set_facecolor(color(m))
        patch.set_alpha(0.75)
    ax.set_yticks(pos, labels, fontsize=8)
    ax.set_ylim(0.3, len(data) + 0.7)
    ax.set_xscale("log")
    ax.set_xlabel("decision time per step (ms, log scale)")
    seeds = len(trajs)
    ax.set_title(f"{task.id}: per-step decision time, {seeds} seed{'s' if seeds > 1 else ''} pooled "
                 "(box: quartiles, line: median, whiskers 5–95 %)", fontsize=9)
    ax.grid(alpha=0.3, axis="x", which="both")
    return _save(fig, path)


def sweep(path: Path, task, param: str, rows: list[dict], deploy_value: float | None = None) -> Path:
    """Tracking error versus the swept deployment parameter: per method the mean over seeds
    with the min–max band, points where it collided or left a hard constraint in some seed
    ringed red; the deploy value (surrogates trained there) and the training value (π*)
    marked. At most :data:`MAX_CURVES` methods (none and each family's best by the mean)."""
    per: dict[str, dict[float, list]] = {}
    for r in rows:
        if r.get("tracking_error_mean") is not None:
            per.setdefault(r["method"], {}).setdefault(r["value"], []).append(r)
    scores = {m: float(np.mean([np.mean([r["tracking_error_mean"] for r in rs]) for rs in pts.values()]))
              for m, pts in per.items()}
    shown = _style.best_of_families(scores)
    fig, ax = plt.subplots(figsize=(8, 4))
    ys, unsafe_drawn = [], False
    for m in shown:
        xs = sorted(per[m])
        E = [np.asarray([r["tracking_error_mean"] for r in per[m][x]], float) for x in xs]
        mean = np.array([e.mean() for e in E])
        ys.extend(np.concatenate(E))
        ax.plot(xs, mean, **{**line(m), "marker": line(m).get("marker") or "o", "markevery": 1})
        if any(len(e) > 1 for e in E):
            ax.fill_between(xs, [e.min() for e in E], [e.max() for e in E], color=color(m), alpha=0.15,
                            linewidth=0)
        bad = [(x, y) for x, y in zip(xs, mean)
               if any(r.get("collided") or (r.get("hard_violation_s") or 0) > 0 for r in per[m][x])]
        if bad:
            ax.scatter(*zip(*bad), s=140, facecolors="none", edgecolors=UNSAFE_COLOR, linewidths=2, zorder=5,
                       label=None if unsafe_drawn else f"{UNSAFE_NOTE} (some seed)")
            unsafe_drawn = True
    if deploy_value is not None:
        ax.axvline(deploy_value, color="grey", linestyle=":", label="deploy (surrogates trained here)")
    train = getattr(getattr(task, "training", None), param, None)
    if isinstance(train, (int, float)):
        ax.axvline(train, color="black", linestyle="--", linewidth=1.0, label="training (π* trained here)")
    _log_if_decades(ax, ys, decades=1.0)
    _log_floor(ax, [ys])
    seeds = len({r.get("seed", 0) for r in rows})
    ax.set_xlabel(label(param))
    ax.set_ylabel(f"mean {ERROR_LABEL}")
    ax.set_title(f"{task.id}: shift sweep of {param}, {seeds} seed{'s' if seeds > 1 else ''}"
                 + (" (mean, min–max shaded)" if seeds > 1 else "") + "; surrogates fixed at deploy, ~online from nominal",
                 fontsize=10)
    ax.grid(alpha=0.3, which="both")
    _legend_right(ax, title=f"{len(shown)} of {len(per)} methods:\nnone and each family's best"
                  if len(shown) < len(per) else None, title_fontsize=7)
    return _save(fig, path)


def scaling(path: Path, rows: list[dict]) -> Path:
    """Median solve time (p95 as the bar) versus hidden width (depth 1) and depth (width 8)."""
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    methods = list(dict.fromkeys(r["method"] for r in rows))
    min_width = min(r["width"] for r in rows)
    for m in methods:
        for ax, sel, key in ((a1, lambda r: r["depth"] == 1, "width"),
                             (a2, lambda r: r["width"] == min_width, "depth")):
            pts = sorted((r[key], r["median_ms"], r["p95_ms"]) for r in rows if r["method"] == m and sel(r))
            if not pts:
                continue
            x, med, p95 = map(np.asarray, zip(*pts))
            ax.errorbar(x, med, yerr=[np.zeros_like(med), np.maximum(p95 - med, 0)], marker="o",
                        capsize=3, color=color(m), linestyle=line(m).get("linestyle", "-"), label=m)
    a1.set_xscale("log", base=2)
    a1.xaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
    a1.set_xticks(sorted({r["width"] for r in rows if r["depth"] == 1}))
    a2.set_xticks(sorted({r["depth"] for r in rows if r["width"] == min_width}))
    a1.set_xlabel("hidden width, one layer (neurons)")
    a2.set_xlabel(f"depth, width {min_width} (hidden layers)")
    a1.set_ylabel("solve time per call (ms): median, bar to p95")
    for ax in (a1, a2):
        ax.set_yscale("log")
        ax.grid(alpha=0.3, which="both")
    _legend_right(a2)
    fig.suptitle("SDP solve time versus network size")
    fig.tight_layout()
    return _save(fig, path)


#: Pareto markers by (lookahead, +cmp), ~online P, +safe *; the colour is the optimiser's.
PARETO_MARKERS = {(False, False): "o", (False, True): "^", (True, False): "s", (True, True): "D"}


def _pareto_marker(m: str) -> str:
    return "*" if m.endswith("+safe") else "P" if "~online" in m else PARETO_MARKERS[
        _style.components(m)[1] > 1, _style.components(m)[2]]


def pareto(path: Path, task, agg: list[dict], fronts: dict[str, list[str]]) -> Path:
    """Error against action total variation per method (mean over seeds), one panel per error
    (tracking; path where the task has one). The front of ``fronts[key]`` (methods on the
    learned surrogates and π* that kept their hard constraints) is joined and named; a
    method that collided or left a hard constraint in some seed is drawn hollow with a red
    edge (never on a front); every method is in the legend beside the panels."""
    keys = [k for k in ("tracking_error_mean", "path_error_mean") if any(a.get(k) is not None for a in agg)]
    names = {"tracking_error_mean": ERROR_LABEL, "path_error_mean": "path error: distance to τ_opt's path (m)"}
    fig, axes = plt.subplots(1, len(keys), figsize=(5.2 * len(keys) + 0.8, 5.4), squeeze=False)
    oracle_rgb = _style.OPTIMISER_COLORS["sim-oracle"]
    n_unsafe = 0
    for ax, key in zip(axes[0], keys):
        pts = [(a["action_total_variation"], a[key], a["method"], bool(a.get("collisions") or a.get("hard_violations")))
               for a in agg if a.get(key) is not None and a.get("action_total_variation") is not None]
        n_unsafe = max(n_unsafe, sum(u for *_, u in pts))
        front = fronts.get(key, [])
        for x, y, m, bad in pts:
            oracle = _style.style(m).rgb == oracle_rgb
            ax.scatter([x], [y], s=60 if bad else 44, marker=_pareto_marker(m), linewidths=2.0 if bad else 0.6,
                       facecolors="none" if bad else color(m), edgecolors=UNSAFE_COLOR if bad else "black",
                       zorder=3, label=m + (" (oracle)" if oracle else "") + (" ✖" if bad else ""))
            if m in front or m == "none":   # front names alternate above and below (neighbours stay apart)
                k = front.index(m) if m in front else 0
                ax.annotate(m, (x, y), fontsize=7, xytext=(4, 4 if k % 2 == 0 else -10),
                            textcoords="offset points", color="0.2")
        fpts = sorted((x, y) for x, y, m, _ in pts if m in front)
        if fpts:
            fx, fy = zip(*fpts)
            ax.step(fx, fy, where="post", color="black", linewidth=1.0, alpha=0.6, zorder=2,
                    label="front (learned surrogates, safe)")
        ax.set_xlabel("action total variation Σ‖a_t − a_{t−1}‖ (action units)")
        ax.set_ylabel(names[key])
        _log_if_decades(ax, [p[0] for p in pts], axis="x", decades=1.0)
        _log_if_decades(ax, [p[1] for p in pts], decades=1.0)
        ax.grid(alpha=0.3, which="both")
    if n_unsafe:
        axes[0][0].scatter([], [], s=60, marker="o", facecolors="none", edgecolors=UNSAFE_COLOR, linewidths=2,
                           label=f"✖ hollow, red: {UNSAFE_NOTE}")
    fig.suptitle(f"{task.id}: tracking against smoothness (mean over seeds; lower left is better)"
                 + (f"\n{n_unsafe} method{'s' if n_unsafe > 1 else ''} {UNSAFE_NOTE} in some seed: "
                    "hollow red, never on the front" if n_unsafe else ""), fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="center left", bbox_to_anchor=(1.0, 0.5), frameon=False, fontsize=7,
               ncol=2 if len(labels) > 40 else 1,
               title="o one step, ▲ +cmp, ■ @H, ◆ @H+cmp,\n✚ ~online, ★ +safe", title_fontsize=7)
    return _save(fig, path)


__all__ = ["color", "line", "label", "trajectories", "cruise_gap",
           "tracking_error", "tracking_error_all", "solve_times", "sweep", "scaling", "pareto"]

