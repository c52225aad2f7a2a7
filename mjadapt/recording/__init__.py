"""Rerun recordings of episodes: one stream per run, one default blueprint per task, inspect.

Conventions (docs/design.md §5, rerun-sdk 0.41):

* One ``rr.RecordingStream`` per run, never the global stream. Application id
  ``mjadapt-<task>`` (one per task, so a layout edited in the viewer for the car does not
  carry over into cruise; Rerun 0.41 rewrites ids containing ``/`` or ``.`` into hashed
  entry names, hence the dash), recording id ``<task>-<variant>-<env>-s<seed>-<hex>`` per
  run, recording property ``run`` (task, variant, env, seed, scene). The stream writes
  into a hidden temp file next to ``path`` that ``close()`` moves atomically onto ``path``,
  so a file at ``path`` always has its footer; ``meta.complete`` says whether the run
  finished (metrics logged, not marked incomplete).
* Exactly one blueprint, passed as ``default_blueprint`` to ``save``.
* Timelines ``step`` (sequence) and ``sim_time`` (duration, ``step * dt`` s). Row ``k``
  holds the state s_k, the action a_{k-1} that led to it, π*(s_{k-1}) beside it, the
  state set predicted for s_k and the reach set certified for it (centred on τ_opt(k)):
  a prediction and the real state it predicts share one row.
* One frame per view. Entities (``<m>`` is the method spec, escaped for entity paths
  with :func:`method_entity`)::

    world/...                     the physical scene, metres, drawn by the task's scene
                                  (mjadapt.scenarios.scene; none for a scenario without one):
      car (3-D):  world/road (static strip along τ_opt's rear-axle path), world/reference,
                  world/<m>/{chassis, wheels} (Boxes3D from the MuJoCo chassis pose and the
                  applied steering), world/<m>/path (static rear-axle path)
      cruise (2-D, the lead car's frame, one lane per method): world/road (lane lines),
                  world/<m>/{lead, ego} Boxes2D, world/<m>/safe (D_safe marker),
                  world/reference (ghost ego at τ_opt's d_rel)
      linear car (2-D, one lane per method): world/road (the rail), world/<m>/cart,
                  world/reference (ghost cart at τ_opt's position)
    state_space/...               the planar projection over ``planar_indices`` (the scene's
                                  projection; first coordinate right, second up; stored
                                  negated because Rerun's 2-D view has y down, rerun issue #1387):
      state_space/reference (static τ_opt strip), state_space/reference/now (τ_opt(k)),
      state_space/<m>/{state, path, state_set, reach_set, world_set, certified_world};
      ellipses are the exact projections (2×2 sub-block of the shape matrix) drawn as
      closed LineStrips2D; state_space/constraints/<name> (the declared constraints)
    state_space_3d/...            the 3-D view over the scene's triple (``projection_3d``):
      reference, <m>/{state, state_set, reach_set, world_set, certified_world, tube,
      tube/centres} as Points3D / Ellipsoids3D / LineStrips3D, constraints/<name>
    sets/<m>/<kind>               every set whole: AnyValues center (n), shape (n·n) per step;
      sets/<m>/tube (centers (H·n), radii (H)) with the static sets/tube_shapes (Q_k);
      read back with read_sets / read_tubes (mjadapt.recording.sets)
    series/state/<i>/<m|reference>      Scalars
    series/action/<m>                   the applied action (m values per row when m > 1)
    series/action/<m>/pi_star           π*'s action at the same step
    series/error/<m>                    ‖τ_opt(k) − s_k‖₂
    series/error/<m>/events/<kind>      the decision events as markers on that curve
    series/path_error/<m>               distance of s_k to τ_opt's path in the state-space view
    series/solve_ms/<m>                 decision time (steps that report one)
    series/extra/<key>/<m>              other step extras (the scene may name its own:
                                        cruise's series/gap/<m>, series/gap/safe/<m>)
    events/<m>                          TextLog: one line per decision event (EVENT_KINDS)
    methods/<m>                         static AnyValues: spec, components, and the metrics
    meta, metrics                       static TextDocuments (JSON run config; metrics.json)

* Per-step data is buffered and sent with ``send_columns`` in blocks (and the paths once,
  at close), so logging costs a few µs per ``log_step`` call.
* Ellipsoid convention: ``(center, S)`` means ``{x : (x − c)ᵀ S⁻¹ (x − c) ≤ 1}``.
  A step of a method without a set after one with a set logs an empty batch so the
  viewer does not keep showing a stale ellipse.

Modules: :mod:`.stream` (the :class:`Recorder`), :mod:`.blueprint` (layout and series
look), :mod:`.state_space`, :mod:`.buffers`, :mod:`.read` (behind ``mjadapt inspect``),
:mod:`.summary` (its text), :mod:`.conventions` (ids, colours, event kinds).
"""

from mjadapt.recording.conventions import (APPLICATION_PREFIX, EVENT_KINDS, METHOD_COLORS, RecordingError,
                                           application_id, method_color, method_entity)
from mjadapt.recording.read import (inspect_recording, read_boxes, read_events, read_scalar_series, read_sets, read_strips,
                                    read_tubes)
from mjadapt.recording.stream import Recorder
from mjadapt.recording.summary import compare_recordings, compare_text, summary_text

__all__ = [
    "APPLICATION_PREFIX",
    "EVENT_KINDS",
    "METHOD_COLORS",
    "Recorder",
    "RecordingError",
    "application_id",
    "compare_recordings",
    "compare_text",
    "inspect_recording",
    "method_color",
    "method_entity",
    "read_boxes",
    "read_events",
    "read_scalar_series",
    "read_sets",
    "read_strips",
    "read_tubes",
    "summary_text",
]
