"""How a scenario shows itself: its world in a recording and in the figures.

The recorder (:mod:`mjadapt.recording`) and the figures (:mod:`mjadapt.plots`) know
nothing about cars or lanes; they ask the task's :class:`Scene`. A scenario module
opts in with a function ``scene(task, params) -> Scene`` (``params`` the variant's
deployment parameters; ``task`` and ``params`` may be None for the scenario's
defaults, e.g. when a figure is drawn from a recording alone). A scenario without one
gets the default :class:`Scene`: it draws no world, and the recording still has the
state-space view, every series and the decision events.

Hooks called by the recorder get it as ``rec``: ``rec.rr`` (the rerun module),
``rec.send(entity, steps, columns)`` (per-step columns on the step and sim_time
timelines), ``rec.log_static(entity, archetype)``, ``rec.entity(method)`` (the
method's escaped entity path part), ``rec.rgba(method, alpha)``, ``rec.methods``
and ``rec.state_names``; ``rows`` are a method's buffered
:class:`mjadapt.recording.buffers.StepRows`. Entities go under ``world/`` (metres,
the physical scene; docs/design.md §5).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import numpy as np

from mjadapt.scenarios import scenario_module
from mjadapt.schema import TaskError

#: Metres between the lanes of scenes that draw one lane per method.
LANE_SPACING = 4.0


@dataclass(frozen=True)
class SeriesView:
    """A scenario's own time-series view (cruise: the gap), in the blueprint and the preview.

    Templates name a method by ``{e}`` (its entity path part) and ``{m}`` (its spec).
    """

    origin: str                                    # entity prefix, e.g. "series/gap"
    name: str                                      # the viewer's title
    preview_name: str                              # the preview panel's title
    lines: tuple[tuple[str, str, float], ...] = ()  # (entity, legend name, width) per method
    dotted: str | None = None                      # the preview's dotted companion line per method


class Scene:
    """The default scene: no world drawing, the state-space view over the first two states.

    Subclasses set the class attributes and override the hooks they need.
    """

    world_view: str | None = None                 # "3D", "2D" or None (no world view)
    world_name: str = ""                          # the world view's title
    projection: tuple[str, str] | None = None     # state names of the state-space view (right, up)
    projection_3d: tuple[str, str, str] | None = None   # state names of the 3-D state-space view
    trajectory_plane: tuple[str, str] | None = None   # plots.trajectories: an extra panel of this plane
    series_views: tuple[SeriesView, ...] = ()
    extra_series: Mapping[str, str] = MappingProxyType({})   # extras key -> series entity ("{e}": the method)

    def __init__(self, name: str = "generic"):
        self.name = name                            # stored as the recording's meta "scene"

    def planar_indices(self, state_names: list[str]) -> tuple[int, int] | None:
        """Indices of the state-space view: ``projection`` if the task has both states, else
        the first two states (None with fewer than two)."""
        names = list(state_names)
        if self.projection is not None and set(self.projection) <= set(names):
            return tuple(names.index(n) for n in self.projection)
        return (0, 1) if len(names) >= 2 else None

    def space_indices(self, state_names: list[str]) -> tuple[int, int, int] | None:
        """Indices of the 3-D state-space view: ``projection_3d`` if the task has those states,
        else the first three states (None with fewer than three)."""
        names = list(state_names)
        if self.projection_3d is not None and set(self.projection_3d) <= set(names):
            return tuple(names.index(n) for n in self.projection_3d)
        return (0, 1, 2) if len(names) >= 3 else None

    def extra_entity(self, key: str, e: str) -> str:
        """The series entity of the step extra ``key`` of the method whose entity part is ``e``."""
        template = self.extra_series.get(key)
        return template.format(e=e) if template else f"series/extra/{key}/{e}"

    def series_lines(self, method: str, e: str) -> list[tuple[str, str, float]]:
        """(entity, legend name, width) of this scene's own series lines of one method."""
        return [(ent.format(e=e, m=method), name.format(e=e, m=method), width)
                for view in self.series_views for ent, name, width in view.lines]

    # ---- recorder hooks (see the module doc for ``rec`` and ``rows``)

    def log_world_reference(self, rec: Any, reference: np.ndarray) -> None:
        """Draw τ_opt (T+1, n) in the world: static entities or one row per step."""

    def send_world(self, rec: Any, method: str, rows: Any) -> None:
        """Draw a block of one method's buffered steps in the world."""

    def log_paths(self, rec: Any, method: str, rows: Any) -> None:
        """At close: static world entities from all of one method's steps (e.g. its path)."""

    # ---- the matplotlib counterpart (preview.recording_preview)

    def draw_world(self, ax: Any, view: Any) -> None:
        """Draw the recorded world on the matplotlib axes ``ax``.

        ``view`` reads the recording: ``view.methods``, ``view.entity[m]``,
        ``view.strips(entity)`` and ``view.boxes(entity)`` (empty if not recorded),
        ``view.color(m)``, ``view.width[m]``, ``view.snapshots`` (steps to draw) and
        ``view.reference_style`` (``Axes.plot`` keywords of τ_opt).
        """
        ax.text(0.5, 0.5, f"scenario {self.name!r} draws no world view", transform=ax.transAxes,
                ha="center", va="center", fontsize=9, color="0.4")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title("world: not drawn for this scenario", fontsize=9)


def lane(rec: Any, method: str) -> float:
    """The lateral position (m) of a method's lane in scenes that draw one lane per method."""
    return LANE_SPACING * rec.methods.index(method)


class LaneScene(Scene):
    """A 2-D world of one lane per method along x: a box per method (``mover``, half sizes
    ``box_half``) and a ghost box at τ_opt's x in every lane.

    Subclasses say where τ_opt's box is (``reference_x``) and draw the lane lines (``road``).
    """

    world_view = "2D"
    mover = "cart"                     # the entity name of a method's box: world/<m>/<mover>
    box_half: tuple[float, float] = (1.0, 0.5)
    xlabel = "position (m)"            # preview: the world axis' label
    world_what = "cart"                # preview: what the boxes are, in the title

    def reference_x(self, rec: Any, reference: np.ndarray) -> np.ndarray | None:
        """x of τ_opt's ghost box centre per step (None: draw no world reference)."""
        return None

    def road(self, rec: Any, reference: np.ndarray, lanes: list[float]) -> list[np.ndarray]:
        """The lane lines, (2, 2) strips."""
        return []

    def log_world_reference(self, rec: Any, reference: np.ndarray) -> None:
        x = self.reference_x(rec, reference)
        if x is None:
            return
        rr, k = rec.rr, len(rec.methods)
        lanes = [lane(rec, m) for m in rec.methods]
        strips = self.road(rec, reference, lanes)
        rec.log_static("world/road", rr.LineStrips2D(strips, colors=[[120, 120, 120, 255]] * len(strips),
                                                     radii=[0.08] * len(strips), draw_order=1.0))
        centers = np.stack([np.repeat(x, k), np.tile(lanes, len(x))], axis=1)
        cols = rr.Boxes2D.columns(centers=centers, half_sizes=np.tile(self.box_half, (len(centers), 1)),
                                  colors=np.tile([230, 230, 230, 110], (len(centers), 1)),
                                  labels=["τ_opt"] * len(centers), draw_order=np.full(len(centers), 2.0))
        steps = np.arange(reference.shape[0])
        rec.send("world/reference", steps, cols.partition([k] * len(steps)))

    def send_boxes(self, rec: Any, method: str, steps: np.ndarray, x: np.ndarray) -> None:
        """A method's box at ``x`` in its lane at ``steps``."""
        k = len(steps)
        rec.send(f"world/{rec.entity(method)}/{self.mover}", steps,
                 rec.rr.Boxes2D.columns(centers=np.stack([x, np.full(k, lane(rec, method))], axis=1),
                                        half_sizes=np.tile(self.box_half, (k, 1)),
                                        colors=np.tile(rec.rgba(method), (k, 1)), labels=[method] * k,
                                        draw_order=np.full(k, 3.0)))

    def draw_extra(self, ax: Any, y: float, half: tuple[float, float]) -> None:
        """Preview: anything drawn beside a method's box in its lane at ``y`` (stored y, down)."""

    def draw_world(self, ax: Any, view: Any) -> None:
        snap = view.snapshots
        for m in view.methods:
            boxes = view.boxes(f"world/{view.entity[m]}/{self.mover}")
            for j, t in enumerate(snap):
                b = boxes.get(t)
                if b is None:
                    continue
                (cx, cy), (hx, hy) = b["centers"][0], b["half_sizes"][0]
                a = 0.2 + 0.8 * (j + 1) / len(snap)
                xs, ys = [cx - hx, cx + hx, cx + hx, cx - hx], [-cy - hy, -cy - hy, -cy + hy, -cy + hy]
                ax.fill(xs, ys, fc=(*view.color(m), a * 0.5), ec=view.color(m), lw=1.0,
                        label=m if j == len(snap) - 1 else None)
                self.draw_extra(ax, cy, (hx, hy))
        ax.autoscale_view()
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel(self.xlabel)
        ax.set_yticks([])
        ax.set_title(f"world (m): {self.world_what} at steps {', '.join(map(str, snap))}; a lane per method",
                     fontsize=9)


def scene_of(task: Any, params: Any = None) -> Scene:
    """The scene of ``task``'s scenario for the deployment parameters ``params`` (None: the
    scenario's defaults); the default scene if the scenario defines none."""
    name = getattr(task, "scenario", None)
    return _scene(name, task, params)


def scene_named(name: str | None) -> Scene:
    """The scene of the scenario called ``name`` with its defaults (a recording's meta
    ``scene``); the default scene for a name no registered scenario has."""
    return _scene(name, None, None)


def _scene(name: str | None, task: Any, params: Any) -> Scene:
    try:
        module = scenario_module(name)
    except TaskError:                      # not a scenario this installation knows: nothing to ask
        return Scene(name or "generic")
    make = getattr(module, "scene", None)
    return make(task, params) if make is not None else Scene(name)


__all__ = ["LANE_SPACING", "LaneScene", "Scene", "SeriesView", "lane", "scene_named", "scene_of"]
