"""The viewer's layout: one default blueprint per recording.

Left: the scene's world view (if it has one) above the state-space view. Right: a
grid of time series (each state component, the action, tracking and path error,
decision time, then the scene's own views such as cruise's gap), with the decision
events and the metrics below.
"""

from __future__ import annotations

from mjadapt.scenarios.scene import Scene


def blueprint(scene: Scene, state_names: list[str], action_names: list[str], planar: tuple[int, int] | None,
              triple: tuple[int, int, int] | None = None):
    """The default blueprint of a recording of ``scene`` (``planar``, ``triple``: the indices of
    the 2-D and 3-D state-space views)."""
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
    if triple is not None:
        a, b, c = (state_names[i] for i in triple)
        spatial.append(rrb.Spatial3DView(
            origin="state_space_3d", name=f"state space 3-D: {a}, {b}, {c} (sets as ellipsoids, tubes, constraints)"))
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
