"""Two-dimensional shift maps: where does adaptation stop helping?

Each map point is a deployment with two parameters shifted from the ``deploy``
variant (``[sweep.maps.NAME]`` of the task file). A method's cell is its mean tracking
error over seeds divided by that of ``none`` (pi* unchanged) at the same point: below 1
adaptation helps, above 1 it hurts. The heatmaps share one logarithmic colour scale
centred at 1 and draw the ratio-1 boundary along cell edges. One map shows the three kinds of surrogates
side by side: fixed (``deploy``'s), ``~online`` (``nominal``'s, learning during the
episode) and, from ``--retrain`` runs, ``METHOD (retrained)`` (trained at the point).
A cell where the method collided or left a hard constraint (in some seed) is marked ✖ on
the plot and in the table, and the readings never count it as helping: a method that
collides is not better than pi*, whatever its tracking error.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib.colors as mcolors
import numpy as np

from mjadapt import plots
from mjadapt.bench import stats
from mjadapt.bench.jobs import method_order
from mjadapt.bench.tables import fmt

#: How a method on surrogates retrained at each point is named in the maps.
RETRAINED = " (retrained)"

#: Units of the deployment parameters a map may sweep (axis labels, tables).
UNITS = {"wheelbase": "m", "speed": "m/s", "v_set": "m/s", "ego_lag": "s", "lead_lag": "s", "lag": "s",
         "mass": "kg", "friction": "", "wheel_radius": "m", "track": "m"}


def label(param: str) -> str:
    unit = UNITS.get(param, "")
    return f"{param} ({unit})" if unit else param


def ratio_grids(rows: list[dict]) -> dict[tuple[str, str], dict]:
    """(task, map) -> {"x", "y", "xs", "ys", "seeds", "methods",
    "error": {m: {(vx, vy): mean}}, "ratio": {m: {(vx, vy): mean / mean of none}},
    "unsafe": {m: {(vx, vy) where m collided or left a hard constraint in some seed}}};
    methods of retrained runs are named ``METHOD (retrained)`` (their ``none`` is the same run)."""
    out: dict[tuple[str, str], dict] = {}
    for r in rows:
        retrained = r["surrogate_variant"] != "deploy"
        if retrained and r["method"] == "none":
            continue
        g = out.setdefault((r["task"], r["map"]), {"x": r["x"], "y": r["y"], "xs": set(), "ys": set(),
                                                   "seeds": set(), "samples": {}, "unsafe": {}})
        g["xs"].add(r["x_value"]), g["ys"].add(r["y_value"]), g["seeds"].add(r["seed"])
        name = r["method"] + (RETRAINED if retrained else "")
        if r.get("collided") or (r.get("hard_violation_s") or 0) > 0:
            g["unsafe"].setdefault(name, set()).add((r["x_value"], r["y_value"]))
        if r.get("tracking_error_mean") is not None:
            g["samples"].setdefault(name, {}).setdefault((r["x_value"], r["y_value"]), {})[r["seed"]] = \
                r["tracking_error_mean"]
    for g in out.values():
        g["xs"], g["ys"], g["seeds"] = sorted(g["xs"]), sorted(g["ys"]), sorted(g["seeds"])
        g["methods"] = method_order(g["samples"])
        samples = g.pop("samples")
        g["error"] = {m: {p: float(np.mean(list(v.values()))) for p, v in pts.items()} for m, pts in samples.items()}
        none = g["error"].get("none", {})
        g["ratio"] = {m: {p: e / none[p] for p, e in pts.items() if none.get(p)}
                      for m, pts in g["error"].items() if m != "none"}
        # the ratio's paired interval over the point's seeds (no bounds with one seed)
        ref = samples.get("none", {})
        g["ratio_ci"] = {m: {p: stats.ratio_interval([v[s] for s in v if s in ref.get(p, {})],
                                                     [ref[p][s] for s in v if s in ref.get(p, {})])
                             for p, v in pts.items() if none.get(p)}
                         for m, pts in samples.items() if m != "none"}
    return out


def grid_summary(values: dict[str, dict], unsafe: dict[str, set]) -> list[dict]:
    """Per method over a grid of shifts (robust-RL practice: the worst case over a published
    grid, beside the mean): {"method", "points", "mean", "worst", "worst_at", "unsafe"},
    ``unsafe`` counting the points where it collided or left a hard constraint."""
    out = []
    for m, pts in values.items():
        pts = {p: v for p, v in pts.items() if v is not None}
        if not pts:
            continue
        at, worst = max(pts.items(), key=lambda t: t[1])
        out.append({"method": m, "points": len(pts), "mean": float(np.mean(list(pts.values()))),
                    "worst": worst, "worst_at": at, "unsafe": len(unsafe.get(m, set()))})
    return out


def heatmaps(path: Path, task, grid: dict) -> Path | None:
    """One heatmap per method of its error ratio to ``none`` (three to a row); shared log
    colour scale; the ratio-1 boundary drawn along cell edges (never interpolated between
    a few points); the deploy (★) and training (○) parameters marked at their cell's corner
    when they fall on a cell's value; ✖ where the method collided or left a hard constraint."""
    methods = [m for m in grid["methods"] if m != "none" and grid["ratio"].get(m)]
    if not methods:
        return None
    xs, ys = grid["xs"], grid["ys"]
    cubes = {m: np.array([[grid["ratio"][m].get((x, y), np.nan) for x in xs] for y in ys]) for m in methods}
    finite = np.concatenate([c[np.isfinite(c) & (c > 0)] for c in cubes.values()])
    if not finite.size:
        return None
    span = max(1.05, float(np.exp(np.abs(np.log(finite)).max())))
    norm = mcolors.LogNorm(vmin=1 / span, vmax=span)   # symmetric in log: 1 sits in the middle
    cols = min(3, len(methods))
    rows = -(-len(methods) // cols)
    fig, axes = plots.plt.subplots(rows, cols, figsize=(4.2 * cols + 1.2, 3.8 * rows + 0.6), squeeze=False,
                                   layout="constrained")
    for ax in axes.flat[len(methods):]:
        ax.set_visible(False)
    ex, ey = _edges(xs), _edges(ys)
    deploy = task.variant("deploy").deployment
    marks = [((getattr(deploy, grid["x"]), getattr(deploy, grid["y"])), (+1, +1),
              dict(marker="*", color="gold", markersize=13, markeredgecolor="black"), "deploy"),
             ((getattr(task.training, grid["x"], None), getattr(task.training, grid["y"], None)), (-1, -1),
              dict(marker="o", markerfacecolor="none", markeredgecolor="black", markersize=9), "training")]
    for ax, m in zip(axes.flat, methods):
        c = cubes[m]
        mesh = ax.pcolormesh(ex, ey, np.ma.masked_invalid(c), cmap="RdBu_r", norm=norm, shading="flat")
        bad = grid.get("unsafe", {}).get(m, set())
        helps = np.isfinite(c) & (c < 1) & np.array([[(x, y) not in bad for x in xs] for y in ys])
        _boundary(ax, helps, np.isfinite(c), ex, ey)
        for i, y in enumerate(ys):
            for j, x in enumerate(xs):
                if (x, y) in bad:   # collided / left its hard constraints: marked, never "helps"
                    ax.text(ex[j] + 0.06 * (ex[j + 1] - ex[j]), ey[i + 1] - 0.06 * (ey[i + 1] - ey[i]), "✖",
                            ha="left", va="top", fontsize=13, color="crimson")
                if np.isfinite(c[i, j]):
                    ax.text(x, y, f"{c[i, j]:.2f}" + ("\ncollided" if (x, y) in bad else ""), ha="center",
                            va="center", fontsize=8, fontweight="bold" if (x, y) in bad else "normal")
        for (px, py), (sx, sy), kw, name in marks:
            if px is None or py is None:
                continue
            j, i = int(np.clip(np.searchsorted(ex, px) - 1, 0, len(xs) - 1)), int(
                np.clip(np.searchsorted(ey, py) - 1, 0, len(ys) - 1))
            hx = (ex[j + 1] if sx > 0 else ex[j]) - xs[j]     # centre to the cell's edge on that side
            hy = (ey[i + 1] if sy > 0 else ey[i]) - ys[i]
            on_value = abs(px - xs[j]) < 0.5 * abs(hx) and abs(py - ys[i]) < 0.5 * abs(hy)
            if on_value:   # keep the cell's number readable: the mark goes to the cell's corner
                px, py = xs[j] + 0.7 * hx, ys[i] + 0.7 * hy
            ax.plot(px, py, linestyle="none", label=name + (" (cell corner)" if on_value else ""), **kw)
        ax.set_xlabel(label(grid["x"]))
        ax.set_ylabel(label(grid["y"]))
        ax.set_title(f"{m} / none", fontsize=10)
    ax0 = axes[0][0]
    ax0.plot([], [], color="black", linewidth=2.0, label="ratio 1 (cell edges)")
    ax0.plot([], [], linestyle="none", marker="$✖$", color="crimson", label="collided / left a hard constraint")
    fig.legend(*ax0.get_legend_handles_labels(), loc="outside lower center", ncol=4, fontsize=8, frameon=False)
    cb = fig.colorbar(mesh, ax=axes.ravel().tolist(), shrink=0.9)
    ticks = np.geomspace(1 / span, span, 5)
    cb.ax.yaxis.set_major_locator(plots.matplotlib.ticker.FixedLocator(ticks))
    cb.ax.yaxis.set_major_formatter(plots.matplotlib.ticker.FixedFormatter([f"{t:.3g}×" for t in ticks]))
    cb.ax.yaxis.set_minor_locator(plots.matplotlib.ticker.NullLocator())
    cb.set_label("tracking error ratio to none (log scale)")
    n = len(grid["seeds"])
    fig.suptitle(f"{task.id}: {grid['x']} × {grid['y']}; surrogates fixed at deploy, ~online from nominal"
                 f"{', (retrained) at each point' if any(m.endswith(RETRAINED) for m in methods) else ''}; "
                 f"mean over {n} seed{'s' if n != 1 else ''}", fontsize=10)
    return plots._save(fig, path)


def _boundary(ax, helps: np.ndarray, known: np.ndarray, ex, ey) -> None:
    """The edges between cells where the method helps (ratio < 1, kept its hard constraints)
    and known cells where it does not: the ratio-1 boundary, exact on any grid."""
    kw = dict(color="black", linewidth=2.0, solid_capstyle="butt")
    n_y, n_x = helps.shape
    for i in range(n_y):
        for j in range(n_x):
            if j + 1 < n_x and known[i, j] and known[i, j + 1] and helps[i, j] != helps[i, j + 1]:
                ax.plot([ex[j + 1]] * 2, [ey[i], ey[i + 1]], **kw)
            if i + 1 < n_y and known[i, j] and known[i + 1, j] and helps[i, j] != helps[i + 1, j]:
                ax.plot([ex[j], ex[j + 1]], [ey[i + 1]] * 2, **kw)


def _edges(values: list[float]):
    """Cell edges around (possibly unevenly spaced) grid values."""
    v = np.asarray(values, float)
    mid = (v[1:] + v[:-1]) / 2
    first, last = v[0] - (mid[0] - v[0]), v[-1] + (v[-1] - mid[-1])
    return np.concatenate([[first], mid, [last]])


def section(grids: dict, tasks: dict, figures: dict, planned: bool = True) -> list[str]:
    """README lines: per map a ratio table per method and its reading."""
    L = ["## Two-dimensional shift maps", ""]
    if not grids:
        return L + ["No finished map runs (see the failed runs above)." if planned else
                    "Not run (maps disabled, or no selected task declares `[sweep.maps]`).", ""]
    L += ["Each cell shifts two deployment parameters of the `deploy` variant at once; the number is "
          "the method's mean tracking error over seeds divided by that of `none` at the same point "
          "(< 1: adaptation helps; > 1: it hurts). ✖ marks a cell where the method collided or left a "
          "hard constraint: never better than `none`, whatever the ratio. All rows in `maps.csv`.", ""]
    for (tid, mname), g in grids.items():
        task = tasks[tid]
        deploy = task.variant("deploy").deployment
        dx, dy = getattr(deploy, g["x"]), getattr(deploy, g["y"])
        n = len(g["seeds"])
        L += [f"### `{tid}`: `{g['x']}` × `{g['y']}`", "",
              "Surrogates: fixed at the `deploy` variant (away from the deploy point the learned model "
              "is wrong); `~online`: the `nominal` variant's, learning from the episode itself; "
              "`(retrained)`: trained at the point before the run (`--retrain`, the oracle of a known shift). "
              f"{n} seed{'s' if n != 1 else ''} ({', '.join(map(str, g['seeds']))}); deploy point "
              f"{g['x']} = {dx:g}, {g['y']} = {dy:g}.", ""]
        for m, ratio in g["ratio"].items():
            L += [f"`{m}` / `none`:", "",
                  f"| {label(g['y'])} \\ {label(g['x'])} | " + " | ".join(f"{x:g}" for x in g["xs"]) + " |",
                  "|---:|" + "---:|" * len(g["xs"])]
            bad = g.get("unsafe", {}).get(m, set())
            for y in g["ys"]:
                cells = []
                for x in g["xs"]:
                    r = ratio.get((x, y))
                    c = fmt(r) + (" ✖ collided" if (x, y) in bad else "") + (" ★" if (x, y) == (dx, dy) else "")
                    cells.append(f"**{c}**" if r is not None and r < 1 and (x, y) not in bad else c)
                L.append(f"| {y:g} | " + " | ".join(cells) + " |")
            L.append("")
        summary = grid_summary(g["ratio"], g.get("unsafe", {}))
        if summary:
            L += ["**Over the grid** (per method: its mean and worst ratio to `none` over the "
                  f"{len(g['xs']) * len(g['ys'])} points, the points where it collided or left a hard "
                  "constraint, and where it beats `none`):", "",
                  "| method | mean ratio | worst ratio (at) | ✖ collided / left a hard constraint | beats `none` |",
                  "|:---|---:|---:|---:|---:|"]
            for s_ in summary:
                m, (wx, wy) = s_["method"], s_["worst_at"]
                bad = g.get("unsafe", {}).get(m, set())
                helps = sum(1 for p, r in g["ratio"][m].items() if r < 1 and p not in bad)
                L.append(f"| `{m}` | {fmt(s_['mean'])}× | {fmt(s_['worst'])}× ({g['x']} = {wx:g}, "
                         f"{g['y']} = {wy:g}) | {s_['unsafe']} of {s_['points']} | {helps} of {s_['points']} |")
            L.append("")
        L += ["**Reading.** " + " ".join(reading(g)), ""]
        for title, rel in figures.get(f"map {tid}/{mname}", []):
            L.append(f"* [{title}]({rel})")
        L.append("")
    return L


def reading(g: dict) -> list[str]:
    """Where each method helps (ratio < 1 and kept its hard constraints; with several seeds:
    its paired interval below 1), where it collided, its best and worst points: computed,
    not canned. With one seed per point the figures are single runs, and it says so."""
    out = []
    unsafe = g.get("unsafe", {})
    one_seed = len(g.get("seeds", ())) < 2
    if one_seed:
        out.append("One seed per point: the ratios are single runs without an interval, so an "
                   "ordering at a point is not established.")
    if unsafe.get("none"):
        out.append("`none` itself collided or left a hard constraint at "
                   + ", ".join(f"{g['x']} = {x:g}, {g['y']} = {y:g}" for x, y in sorted(unsafe["none"])) + ".")
    for m, ratio in g["ratio"].items():
        if not ratio:
            continue
        bad = unsafe.get(m, set())
        if bad:
            out.append(f"`{m}` collided or left a hard constraint at {len(bad)} of {len(ratio)} points ("
                       + ", ".join(f"{g['x']} = {x:g}, {g['y']} = {y:g}" for x, y in sorted(bad))
                       + "): not better than `none` there.")
        ratio = {p: r for p, r in ratio.items() if p not in bad}
        if not ratio:
            continue
        helps = sorted(p for p, r in ratio.items() if r < 1)
        if not one_seed:   # only where the point's paired interval lies below 1
            ci = g.get("ratio_ci", {}).get(m, {})
            sure = [p for p in helps if ci.get(p) is not None and ci[p].high is not None and ci[p].high < 1]
            out.append(f"`{m}`: its 95 % interval lies below 1 at {len(sure)} of {len(ratio)} points"
                       + (f", above 1 at {sum(1 for p in ratio if ci.get(p) is not None and ci[p].low is not None and ci[p].low > 1)}"
                          if ci else "") + ".")
        (bx, by), best = min(ratio.items(), key=lambda t: t[1])
        (wx, wy), worst = max(ratio.items(), key=lambda t: t[1])
        where = (f"at {len(helps)} of {len(ratio)} points" if 0 < len(helps) < len(ratio)
                 else "at every point" if helps else "at no point")
        of = " of the points where it kept its hard constraints" if bad else ""
        out.append(f"`{m}` beats `none` {where}{of}; best {fmt(best)}× at {g['x']} = {bx:g}, {g['y']} = {by:g}; "
                   f"worst {fmt(worst)}× at {g['x']} = {wx:g}, {g['y']} = {wy:g}.")
    return out
