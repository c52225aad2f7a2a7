"""The recording preview: a recording's default blueprint drawn with matplotlib (the
Rerun viewer needs a display; READMEs and CI do not have one)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from matplotlib.gridspec import GridSpec

from mjadapt.plotbase import REFERENCE_STYLE, _save, color, plt
from mjadapt.recording import inspect_recording, method_entity, read_boxes, read_events, read_scalar_series, read_strips
from mjadapt.scenarios.scene import scene_named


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
