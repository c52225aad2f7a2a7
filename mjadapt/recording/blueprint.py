"""The viewer's layout (one default blueprint per recording) and the series' look.

Left: the scene's world view (if it has one) above the state-space view. Right: a
grid of time series (each state component, the action, tracking and path error,
decision time, then the scene's own views such as cruise's gap), with the decision
events and the metrics below.
"""

from __future__ import annotations

from mjadapt.recording.conventions import EVENT_MARKERS
from mjadapt.scenarios.scene import Scene


def blueprint(scene: Scene, state_names: list[str], action_names: list[str], planar: tuple[int, int] | None):
    """The default blueprint of a recording of ``scene`` (``planar``: the state-space view's indices)."""
    import rerun.blueprint as rrb  # heavy and optional (see conventions.method_entity)

    spatial = []
    if scene.world_view == "3D":
        spatial.append(rrb.Spatial3DView(origin="world", name=scene.world_name))
    elif scene.world_view == "2D":
        spatial.append(rrb.Spatial2DView(origin="world", name=scene.world_name))
    if planar is not None:
        a, b = (state_names[i] for i in planar)
        spatial.append(rrb.Spatial2DView(
            origin="state_space", name=f"state space: {a} → right, {b} ↑ up (τ_opt, states, sets)"))
    series = [rrb.TimeSeriesView(origin=f"series/state/{i}", name=nm) for i, nm in enumerate(state_names)]
    series.append(rrb.TimeSeriesView(origin="series/action",
                                     name="action: applied and π* (" + ", ".join(action_names) + ")"))
    series.append(rrb.TimeSeriesView(origin="series/error", name="tracking error ‖τ_opt − s‖₂"))
    if planar is not None:
        series.append(rrb.TimeSeriesView(origin="series/path_error", name="path error (state-space view)"))
    series.append(rrb.TimeSeriesView(origin="series/solve_ms", name="decision time (ms)"))
    series += [rrb.TimeSeriesView(origin=v.origin, name=v.name) for v in scene.series_views]
    right = rrb.Vertical(
        rrb.Grid(*series, grid_columns=2),
        rrb.Horizontal(rrb.TextLogView(origin="events", name="decisions (events)"),
                       rrb.TextDocumentView(origin="metrics", name="metrics"),
                       column_shares=[1.4, 1.0]),
        row_shares=[3.0, 1.0])
    top = rrb.Horizontal(rrb.Vertical(*spatial), right, column_shares=[1.0, 1.3]) if spatial else right
    return rrb.Blueprint(top, rrb.TimePanel(timeline="step"), collapse_panels=False)


def log_series_styles(rec) -> None:
    """Static colours, names and widths of every series line and event marker of the run."""
    rr = rec.rr
    lines = [("reference", f"series/state/{i}/reference", "τ_opt", 2.5, 255) for i in range(rec.n)]
    for mth in rec.methods:
        e = rec.entity(mth)
        lines += [(mth, f"series/state/{i}/{e}", mth, 1.5, 255) for i in range(rec.n)]
        lines += [(mth, f"series/error/{e}", mth, 1.5, 255), (mth, f"series/path_error/{e}", mth, 1.5, 255),
                  (mth, f"series/solve_ms/{e}", mth, 1.5, 255)]
        lines += [(mth, ent, name, w, 255) for ent, name, w in rec.scene.series_lines(mth, e)]
    for mth in rec.methods:
        for kind, marker in EVENT_MARKERS.items():
            rec.log_static(f"series/error/{rec.entity(mth)}/events/{kind}",
                           rr.SeriesPoints(colors=[rec.rgba(mth)], markers=[marker], names=[f"{mth}: {kind}"],
                                           marker_sizes=[2.5]))
    for mth, ent, name, w, alpha in lines:
        rec.log_static(ent, rr.SeriesLines(colors=[rec.rgba(mth, alpha)], names=[name], widths=[w]))
    for mth in rec.methods:
        e = rec.entity(mth)
        for ent, label, w, alpha in ((f"series/action/{e}", f"{mth} applied", 1.8, 255),
                                     (f"series/action/{e}/pi_star", f"{mth} π*", 1.0, 130)):
            names = [label] if rec.m == 1 else [f"{label} {a}" for a in rec.action_names]
            rec.log_static(ent, rr.SeriesLines(colors=[rec.rgba(mth, alpha)] * rec.m, names=names,
                                               widths=[w] * rec.m))
