"""Benchmark figures (matplotlib, Agg, PNG), in the method styles of :mod:`mjadapt.style`
(one colour per optimiser, dashed for +cmp, markers for lookahead: the same in every
figure and in the recordings). Every axis carries its unit, legends sit outside the
data, and axes whose values span decades are logarithmic.

Every function takes an output path and data read back from a run folder
(:func:`mjadapt.bench.read_trajectories`, CSV rows, scaling rows), writes one PNG and
returns its path. Nothing here runs an episode.
"""

from __future__ import annotations

import io
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.ticker  # noqa: E402,F401
import numpy as np  # noqa: E402
from matplotlib.gridspec import GridSpec  # noqa: E402

from mjadapt import style as _style  # noqa: E402
from mjadapt.cache import atomic_write_bytes  # noqa: E402
from mjadapt.recording import (inspect_recording, method_entity, read_boxes, read_events,  # noqa: E402
                               read_scalar_series, read_strips)
from mjadapt.scenarios.scene import scene_named, scene_of  # noqa: E402

REFERENCE_STYLE = dict(color="black", linestyle=_style.REFERENCE.linestyle,
                       linewidth=_style.REFERENCE.linewidth, label="τ_opt")
DPI = 110
#: Units of state components and swept parameters (axis labels).
UNITS = {"x": "m", "y": "m", "sin_theta": "1", "cos_theta": "1", "position": "m", "velocity": "m/s",
         "acceleration": "m/s²", "int_v_err": "m", "v_err": "m/s", "v_ego": "m/s", "a_ego": "m/s²",
         "d_rel": "m", "v_rel": "m/s", "v_set": "m/s", "wheelbase": "m", "speed": "m/s", "lag": "s",
         "ego_lag": "s", "lead_lag": "s", "mass": "kg", "steering": "rad",
         "acceleration_command": "m/s²", "ego_acceleration_command": "m/s²"}
ERROR_LABEL = "‖τ_opt(t) − s_t‖₂ (state units)"

#: Programs of the scaling table that are not adapter methods.
EXTRA_COLORS = {"certificate": (0.35, 0.35, 0.35)}


def color(method: str) -> tuple[float, float, float]:
    """The colour of a method (its optimiser's), as matplotlib RGB in [0, 1]."""
    if method in EXTRA_COLORS:
        return EXTRA_COLORS[method]
    return _style.style(method).color


def line(method: str) -> dict:
    """``Axes.plot`` keywords of a method: colour, line style, width, marker, label."""
    if method in EXTRA_COLORS:
        return dict(color=EXTRA_COLORS[method], label=method)
    return {**_style.style(method).plot_kwargs(), "label": method}


def label(name: str) -> str:
    """``name (unit)`` for an axis."""
    unit = UNITS.get(name)
    return f"{name} ({unit})" if unit else name


def _log_if_decades(ax, values, axis: str = "y", decades: float = 1.5) -> None:
    """Log scale when the (all positive) values span more than ``decades`` orders of magnitude."""
    v = np.asarray(values, dtype=float).ravel()
    v = v[np.isfinite(v)]
    if v.size and v.min() > 0 and np.log10(v.max() / v.min()) > decades:
        (ax.set_yscale if axis == "y" else ax.set_xscale)("log")


def _legend_right(ax) -> None:
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0, frameon=False)


def _save(fig, path: Path) -> Path:
    """The figure as a PNG, written atomically (an interrupted report never leaves half a plot)."""
    path = Path(path)
    buf = io.BytesIO()
    fig.savefig(buf, format=path.suffix.lstrip(".") or "png", dpi=DPI, bbox_inches="tight")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return path


def _clip_view(ax, reference: list[np.ndarray], series: dict[str, np.ndarray], room: float = 1.5) -> None:
    """Keep the y-range near the reference (τ_opt, D_safe, ...) so one diverging method
    does not flatten the others; methods leaving the view are named on the axis."""
    ref = np.concatenate([np.ravel(r) for r in reference if r is not None and np.size(r)])
    ref = ref[np.isfinite(ref)]
    data = {m: np.asarray(v)[np.isfinite(v)] for m, v in series.items()}
    allv = np.concatenate([ref] + [v for v in data.values() if v.size])
    if not ref.size or not allv.size:
        return
    lo, hi = float(ref.min()), float(ref.max())
    span = max(hi - lo, 1e-3 * max(1.0, abs(hi)), 1e-9)
    band = (lo - room * span, hi + room * span)
    view = (max(float(allv.min()), band[0]), min(float(allv.max()), band[1]))
    off = [m for m, v in data.items() if v.size and (v.min() < view[0] - 1e-9 or v.max() > view[1] + 1e-9)]
    if not off:
        return
    pad = 0.05 * (view[1] - view[0] or 1.0)
    ax.set_ylim(view[0] - pad, view[1] + pad)
    ax.set_title("off scale: " + ", ".join(off), fontsize=8, loc="right", color="dimgray")


def _time(n: int, dt: float) -> np.ndarray:
    return np.arange(n) * dt


def _legend(fig, axes) -> None:
    handles, labels = {}, []
    for ax in np.ravel(axes):
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in handles:
                handles[lab] = h
                labels.append(lab)
    fig.legend([handles[lab] for lab in labels], labels, loc="lower center", ncol=min(len(labels), 5),
               bbox_to_anchor=(0.5, -0.02), frameon=False)


def trajectories(path: Path, task, traj: dict) -> Path:
    """The paper-style figure: τ_opt and each method's state, one panel per component
    (plus the scene's physical plane, e.g. the car's x–y plane)."""
    names = traj["state_names"]
    dt = traj["dt"]
    tau = traj["tau_opt"]
    plane = scene_of(task).trajectory_plane
    plane = [names.index(n) for n in plane] if plane is not None and set(plane) <= set(names) else None
    n = len(names) + (1 if plane else 0)
    cols = 2 if n > 1 else 1
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(6 * cols, 2.6 * rows), squeeze=False)
    axes = axes.ravel()
    for i, name in enumerate(names):
        ax = axes[i]
        for m, d in traj["methods"].items():
            s = d["states"]
            ax.plot(_time(len(s), dt), s[:, i], **line(m))
        ax.plot(_time(len(tau), dt), tau[:, i], **REFERENCE_STYLE)
        _clip_view(ax, [tau[:, i]] + [d["states"][:, i] for m, d in traj["methods"].items() if m == "none"],
                   {m: d["states"][:, i] for m, d in traj["methods"].items()})
        ax.set_ylabel(label(name))
        ax.set_xlabel("t (s)")
        ax.grid(alpha=0.3)
    if plane:
        ax, (i, j) = axes[len(names)], plane
        for m, d in traj["methods"].items():
            ax.plot(d["states"][:, i], d["states"][:, j], **line(m))
        ax.plot(tau[:, i], tau[:, j], **REFERENCE_STYLE)
        ax.set_xlabel(label(names[i]))
        ax.set_ylabel(label(names[j]))
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    for ax in axes[n:]:
        ax.set_visible(False)
    fig.suptitle(f"{task.id}: τ_opt and the deployment trajectories")
    fig.tight_layout(rect=(0, 0.05, 1, 0.97))
    _legend(fig, axes[:n])
    return _save(fig, path)


def cruise_gap(path: Path, task, traj: dict) -> Path:
    """Cruise: d_rel with each method's D_safe = D_default + t_gap v_ego (dashed), and v_rel."""
    names = traj["state_names"]
    dt = traj["dt"]
    tau = traj["tau_opt"]
    i_d, i_v = names.index("d_rel"), names.index("v_rel")
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for m, d in traj["methods"].items():
        s = d["states"]
        t = _time(len(s), dt)
        a1.plot(t, s[:, i_d], **line(m))
        safe = d["extras"].get("safe_gap")
        if safe is not None:
            a1.plot(_time(len(safe), dt), safe, color=color(m), linewidth=0.9, linestyle=":")
        a2.plot(t, s[:, i_v], **line(m))
    a1.plot(_time(len(tau), dt), tau[:, i_d], **REFERENCE_STYLE)
    a2.plot(_time(len(tau), dt), tau[:, i_v], **REFERENCE_STYLE)
    none = traj["methods"].get("none")
    _clip_view(a1, [tau[:, i_d], np.zeros(1)] + ([none["states"][:, i_d]] if none else []),
               {m: d["states"][:, i_d] for m, d in traj["methods"].items()})
    _clip_view(a2, [tau[:, i_v]] + ([none["states"][:, i_v]] if none else []),
               {m: d["states"][:, i_v] for m, d in traj["methods"].items()})
    a1.axhline(0.0, color="grey", linewidth=0.8)
    a1.plot([], [], color="grey", linestyle=":", label="D_safe (per method)")
    a1.set_ylabel("d_rel (m)")
    a2.set_ylabel("v_rel (m/s)")
    a2.set_xlabel("t (s)")
    for ax in (a1, a2):
        ax.grid(alpha=0.3)
    fig.suptitle(f"{task.id}: gap to the lead car and relative speed")
    fig.tight_layout(rect=(0, 0.06, 1, 0.97))
    _legend(fig, [a1, a2])
    return _save(fig, path)


def tracking_error(path: Path, task, trajs: dict[int, dict]) -> Path:
    """‖τ_opt(t) − s_t‖ over time per method: mean over seeds, shaded min–max."""
    fig, ax = plt.subplots(figsize=(9, 4))
    first = next(iter(trajs.values()))
    means = {}
    for m in first["methods"]:
        errs = [tr["methods"][m]["errors"] for tr in trajs.values() if m in tr["methods"]]
        n = min(len(e) for e in errs)
        E = np.stack([e[:n] for e in errs])
        t = _time(n, first["dt"])
        means[m] = E.mean(0)
        ax.plot(t, means[m], **line(m))
        if len(E) > 1:
            ax.fill_between(t, E.min(0), E.max(0), color=color(m), alpha=0.15, linewidth=0)
    late = np.concatenate([v[1:] for v in means.values()]) if means else np.zeros(0)
    _log_if_decades(ax, late, decades=2.0)
    if ax.get_yscale() == "linear" and "none" in means:  # the view follows the unadapted policy's error
        _clip_view(ax, [means["none"], np.zeros(1)], means, room=2.0)
    ax.set_xlabel("t (s)")
    ax.set_ylabel(ERROR_LABEL)
    seeds = len(trajs)
    ax.set_title(f"{task.id}: tracking error, {seeds} seed{'s' if seeds > 1 else ''}"
                 + (" (mean, min–max shaded)" if seeds > 1 else ""))
    ax.grid(alpha=0.3, which="both")
    _legend_right(ax)
    return _save(fig, path)


def solve_times(path: Path, task, trajs: dict[int, dict]) -> Path | None:
    """Per-step decision time per method (all seeds pooled), box plot on a log axis."""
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
    fig, ax = plt.subplots(figsize=(1.3 * len(data) + 3, 4))
    box = ax.boxplot(data, patch_artist=True, showfliers=True, whis=(5, 95),
                     flierprops=dict(markersize=2, alpha=0.4))
    for patch, m in zip(box["boxes"], labels):
        patch.set_facecolor(color(m))
        patch.set_alpha(0.7)
    ax.set_xticks(range(1, len(labels) + 1), labels, rotation=20)
    ax.set_yscale("log")
    ax.set_ylabel("decision time per step (ms)")
    ax.set_title(f"{task.id}: per-step solve time (whiskers 5–95 %)")
    ax.grid(alpha=0.3, axis="y", which="both")
    return _save(fig, path)


def sweep(path: Path, task, param: str, rows: list[dict], deploy_value: float | None = None) -> Path:
    """Mean tracking error versus the swept deployment parameter, per method (seed count in the title)."""
    fig, ax = plt.subplots(figsize=(8, 4))
    ys = []
    for m in dict.fromkeys(r["method"] for r in rows):
        pts = sorted((r["value"], r["tracking_error_mean"]) for r in rows if r["method"] == m)
        x, y = zip(*pts)
        ys.extend(y)
        ax.plot(x, y, **{**line(m), "marker": line(m).get("marker") or "o", "markevery": 1})
    if deploy_value is not None:
        ax.axvline(deploy_value, color="grey", linestyle=":", label="deploy (surrogates trained here)")
    _log_if_decades(ax, ys, decades=1.0)
    seeds = len({r.get("seed", 0) for r in rows})
    ax.set_xlabel(label(param))
    ax.set_ylabel(f"mean {ERROR_LABEL}")
    ax.set_title(f"{task.id}: shift sweep of {param}, {seeds} seed{'s' if seeds > 1 else ''} "
                 f"(surrogates of the deploy variant)", fontsize=10)
    ax.grid(alpha=0.3, which="both")
    _legend_right(ax)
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


__all__ = ["color", "line", "label", "trajectories", "cruise_gap", "tracking_error", "solve_times", "sweep", "scaling"]


class _RecordingView:
    """What a scene's ``draw_world`` reads of a recording (see :meth:`mjadapt.scenarios.scene.Scene.draw_world`)."""

    def __init__(self, rrd: Path, entities: dict, methods: list[str], snapshots: list[int]):
        self.rrd, self.entities, self.methods, self.snapshots = rrd, entities, methods, snapshots
        self.entity = {m: method_entity(m) for m in methods}
        # thicker lines first, so methods that overlap (an adapter equal to none) stay visible
        self.width = {m: 2.8 - 1.8 * i / max(1, len(methods) - 1) for i, m in enumerate(methods)}
        self.reference_style = REFERENCE_STYLE
        self.color = color

    def strips(self, entity: str) -> dict:
        return read_strips(self.rrd, entity) if entity in self.entities else {}

    def boxes(self, entity: str) -> dict:
        return read_boxes(self.rrd, entity) if entity in self.entities else {}


def pareto(path: Path, task, agg: list[dict], fronts: dict[str, list[str]]) -> Path:
    """Error against action total variation per method (mean over seeds), one panel per error
    (tracking; path where the task has one): the front of ``fronts[key]`` (methods on the
    learned surrogates and π*) joined, oracles hollow and named as such."""
    keys = [k for k in ("tracking_error_mean", "path_error_mean") if any(a.get(k) is not None for a in agg)]
    names = {"tracking_error_mean": ERROR_LABEL, "path_error_mean": "path error: distance to τ_opt's path (m)"}
    fig, axes = plt.subplots(1, len(keys), figsize=(6.2 * len(keys), 5.0), squeeze=False)
    for ax, key in zip(axes[0], keys):
        pts = [(a["action_total_variation"], a[key], a["method"]) for a in agg
               if a.get(key) is not None and a.get("action_total_variation") is not None]
        for x, y, m in pts:
            oracle = _style.style(m).rgb == _style.OPTIMISER_COLORS["sim-oracle"]
            ax.scatter([x], [y], s=46, marker="s" if oracle else "o", color=color(m),
                       facecolors="none" if oracle else color(m), linewidths=1.5, zorder=3)
            ax.annotate(m + (" (oracle)" if oracle else ""), (x, y), fontsize=6.5, xytext=(3, 3),
                        textcoords="offset points", color="dimgray")
        front = sorted((x, y) for x, y, m in pts if m in fronts.get(key, []))
        if front:
            fx, fy = zip(*front)
            ax.step(fx, fy, where="post", color="black", linewidth=1.0, alpha=0.6, zorder=2,
                    label="front (non-oracle)")
            ax.legend(fontsize=8, frameon=False)
        ax.set_xlabel("action total variation Σ‖a_t − a_{t−1}‖ (action units)")
        ax.set_ylabel(names[key])
        _log_if_decades(ax, [p[0] for p in pts], axis="x", decades=1.0)
        _log_if_decades(ax, [p[1] for p in pts], decades=1.0)
        ax.grid(alpha=0.3)
    fig.suptitle(f"{task.id}: tracking against smoothness (mean over seeds)")
    return _save(fig, path)


def recording_preview(rrd: Path, out: Path, snapshots: int = 6) -> Path:
    """The default blueprint's views, drawn from a recording's own data with matplotlib.

    Left: the world view (the physical scene, metres, drawn by the recording's scene: its
    meta ``scene`` names the scenario) and the state-space view (τ_opt, the paths, the
    predicted state sets and certified reach sets at ``snapshots`` steps). Right: the time
    series (every state component, the applied action beside π*'s, tracking and path error
    with the decision events, decision time, the scene's own views). Everything is read
    back from the ``.rrd`` (not from metrics), so the picture shows what a user sees in the
    Rerun viewer, for READMEs and CI where the viewer cannot run.
    """
    rrd = Path(rrd)
    info = inspect_recording(rrd)
    meta, ents = info.get("meta", {}), info["entities"]
    methods, scene = info["methods"], scene_named(meta.get("scene"))
    names = meta.get("state_names") or []

    def series(entity):
        if "Scalars:scalars" not in ents.get(entity, ()):
            return None
        steps, values = read_scalar_series(rrd, entity)
        return steps, (values if values.ndim == 1 else values[:, 0])

    panels = [(f"series/state/{i}", nm) for i, nm in enumerate(names)]
    panels += [("series/action", "action: applied (solid), π* (dotted)"), ("series/error", "tracking error"),
               ("series/path_error", "path error"), ("series/solve_ms", "decision time (ms)")]
    panels += [(v.origin, v.preview_name) for v in scene.series_views]
    dotted = {"series/action": "series/action/{e}/pi_star", **{v.origin: v.dotted for v in scene.series_views}}
    panels = [p for p in panels if any(e.startswith(p[0] + "/") and "Scalars:scalars" in v for e, v in ents.items())]
    rows = math.ceil(len(panels) / 2)
    fig = plt.figure(figsize=(15, max(7.5, 2.1 * rows)))
    gs = GridSpec(max(rows, 2), 3, figure=fig, width_ratios=[1.25, 1, 1], hspace=0.6, wspace=0.28)
    half = max(rows, 2) // 2
    ax_world = fig.add_subplot(gs[:half, 0])
    ax_state = fig.add_subplot(gs[half:, 0])
    steps_all = {m: int(n) for m, n in (meta.get("steps") or {}).items()} or {m: info["steps"] for m in methods}
    T = max(steps_all.values(), default=info["steps"])
    snap = sorted({int(round(x)) for x in np.linspace(1, max(T - 1, 1), snapshots)})
    view = _RecordingView(rrd, ents, methods, snap)
    E, widths = view.entity, view.width

    # ---- world view (metres): the scene's own drawing
    scene.draw_world(ax_world, view)
    if ax_world.get_legend_handles_labels()[0]:
        ax_world.legend(fontsize=7, loc="best")
    ax_world.grid(alpha=0.3)

    # ---- state-space view (the planar projection; stored with the second coordinate negated)
    pi = meta.get("planar_indices") or [0, 1]
    a_name, b_name = (names[i] if i < len(names) else f"s{i}" for i in pi)

    def up(P):
        return P[:, 0], -P[:, 1]

    ref = view.strips("state_space/reference").get(None)
    if ref:
        ax_state.plot(*up(ref[0]), **REFERENCE_STYLE)
    for m in methods:
        e = E[m]
        p = view.strips(f"state_space/{e}/path").get(None)
        if p:
            ax_state.plot(*up(p[0]), color=color(m), lw=widths[m], label=m)
        for kind, ls, lw in (("state_set", "-", 0.9), ("reach_set", ":", 1.4)):
            strips = view.strips(f"state_space/{e}/{kind}")
            for t in snap:
                for st in strips.get(t) or []:
                    ax_state.plot(*up(st), color=color(m), ls=ls, lw=lw)
    ax_state.plot([], [], color="0.3", lw=0.9, label="state set E(μ, ρΣ)")
    ax_state.plot([], [], color="0.3", ls=":", lw=1.4, label="certified reach set")
    ax_state.set_xlabel(a_name)
    ax_state.set_ylabel(b_name)
    ax_state.set_title(f"state space ({a_name}, {b_name}): sets at steps {', '.join(map(str, snap))}", fontsize=9)
    ax_state.legend(fontsize=7, loc="best")
    ax_state.grid(alpha=0.3)

    # ---- time series
    events = read_events(rrd)
    marks = {"kept_policy": ("o", "kept π*"), "fallback": ("x", "fallback"),
             "certificate_failure": ("s", "certificate failed"), "outside_state_set": ("v", "outside state set"),
             "diverged": ("*", "diverged")}
    for j, (prefix, label) in enumerate(panels):
        ax = fig.add_subplot(gs[j // 2, 1 + j % 2])
        if prefix.startswith("series/state/"):
            sr = series(f"{prefix}/reference")
            if sr is not None:
                ax.plot(*sr, **REFERENCE_STYLE)
        for m in methods:
            sr = series(f"{prefix}/{E[m]}")
            if sr is not None:
                ax.plot(*sr, color=color(m), lw=widths[m] * 0.7, label=m)
            extra = dotted.get(prefix)
            sr2 = series(extra.format(e=E[m], m=m)) if extra else None
            if sr2 is not None:
                ax.plot(*sr2, color=color(m), lw=1.0, ls=":")
            if prefix == "series/error" and sr is not None:
                lookup = dict(zip(sr[0].tolist(), sr[1].tolist()))
                for kind, (mk, _) in marks.items():
                    pts = [(e["step"], lookup[e["step"]]) for e in events
                           if e["method"] == m and e["kind"] == kind and e["step"] in lookup]
                    if pts:
                        ax.scatter(*zip(*pts), marker=mk, s=9, color=color(m), zorder=5, lw=0.6,
                                   facecolors="none" if mk in "osv" else None)
        if prefix == "series/error":
            for kind, (mk, txt) in marks.items():
                if any(e["kind"] == kind for e in events):
                    ax.scatter([], [], marker=mk, s=16, color="0.3", label=txt,
                               facecolors="none" if mk in "osv" else None)
            ax.legend(fontsize=6, loc="upper left", ncol=2)
        ax.set_title(label, fontsize=9)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
        if j >= len(panels) - 2:
            ax.set_xlabel("step", fontsize=8)
    status = "" if info.get("complete") else "  [INCOMPLETE]"
    fig.suptitle(f"{info['task']}/{info['variant']} ({info['application_id']}), recording {info['recording_id']}, "
                 f"{info['steps']} steps{status}", fontsize=10, x=0.35)
    return _save(fig, out)
