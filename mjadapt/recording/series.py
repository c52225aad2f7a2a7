"""The time series of a run (``series/...``) and the decision events (``events/<m>``).

Every function takes the :class:`~mjadapt.recording.stream.Recorder` as ``rec`` and a
method's buffered :class:`~mjadapt.recording.buffers.StepRows`.
"""

from __future__ import annotations

import numpy as np

from mjadapt.geometry import distance_to_polyline
from mjadapt.recording.buffers import StepRows
from mjadapt.recording.conventions import EVENT_KINDS, EVENT_MARKERS


def send_block(rec, method: str, b: StepRows, steps: np.ndarray, S: np.ndarray) -> None:
    """A block of one method's steps: states, tracking and path error, actions, decision
    times, and the step extras (at the scene's entity for them)."""
    rr, e = rec.rr, rec.entity(method)
    for i in range(rec.n):
        rec.send(f"series/state/{i}/{e}", steps, rr.Scalars.columns(scalars=S[:, i]))
    rec.send(f"series/error/{e}", steps, rr.Scalars.columns(scalars=np.asarray(b.errors)))
    if rec.reference is not None and rec.planar is not None:
        P = list(rec.planar)
        ok = np.all(np.isfinite(S[:, P]), axis=1)
        if ok.any():
            d = distance_to_polyline(S[ok][:, P], rec.reference[:, P])
            rec.send(f"series/path_error/{e}", steps[ok], rr.Scalars.columns(scalars=d))
    for ent, st, vals in ((f"series/action/{e}", b.action_steps, b.actions),
                          (f"series/action/{e}/pi_star", b.policy_steps, b.policy_actions)):
        if st:
            cols = rr.Scalars.columns(scalars=np.asarray(vals).reshape(-1))
            if rec.m > 1:
                cols = cols.partition([rec.m] * len(st))
            rec.send(ent, st, cols)
    if b.solve_steps:
        rec.send(f"series/solve_ms/{e}", b.solve_steps, rr.Scalars.columns(scalars=np.asarray(b.solve_ms)))
    for key, (ks, vs) in b.extras.items():
        rec.send(rec.scene.extra_entity(key, e), ks, rr.Scalars.columns(scalars=np.asarray(vs)))


def send_events(rec, method: str, b: StepRows) -> None:
    """The buffered decision events: one TextLog line each, and a marker on the tracking-error
    curve at that step's error (steps whose error is known)."""
    rr, e = rec.rr, rec.entity(method)
    ev_steps = [s for s, _, _ in b.events]
    texts = [f"[{kind}] {text}".rstrip() for _, kind, text in b.events]
    levels = [EVENT_KINDS[kind] for _, kind, _ in b.events]
    rec.send(f"events/{e}", ev_steps, rr.TextLog.columns(text=texts, level=levels))
    for kind in EVENT_KINDS:
        at = [s for s, k, _ in b.events if k == kind and s in b.error_at]
        if at:
            rec.send(f"series/error/{e}/events/{kind}", at, rr.Scalars.columns(scalars=[b.error_at[s] for s in at]))


def log_styles(rec) -> None:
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
