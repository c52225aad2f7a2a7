"""The state-space view: τ_opt, each method's states and path, its state and reach sets.

A planar projection over two state coordinates (``planar``, first right, second up).
Rerun's 2-D view has y down (rerun issue #1387), so the second coordinate is stored
negated. Ellipses are the exact projections (the 2×2 sub-block of the shape matrix),
drawn as closed LineStrips2D because ``Ellipses2D`` is axis-aligned only. Every
function takes the :class:`~mjadapt.recording.stream.Recorder` as ``rec``.
"""

from __future__ import annotations

import numpy as np

from mjadapt.recording.buffers import SetRows
from mjadapt.recording.conventions import UI_LINE, UI_POINT

ELLIPSE_POINTS = 49       # points of a closed planar ellipse strip (first == last)


def ellipse_strips(centers: np.ndarray, S: np.ndarray, n_points: int = ELLIPSE_POINTS) -> np.ndarray:
    """Closed boundary points (k, n_points, 2) of planar ellipses {x: (x-c)ᵀS⁻¹(x-c) ≤ 1}."""
    S = 0.5 * (S + np.swapaxes(S, 1, 2))
    lam, V = np.linalg.eigh(S)
    L = V * np.sqrt(np.clip(lam, 0.0, None))[:, None, :]          # (k, 2, 2): x = c + L u
    th = np.linspace(0.0, 2 * np.pi, n_points)
    u = np.stack([np.cos(th), np.sin(th)])                          # (2, P)
    return centers[:, None, :] + np.einsum("kij,jp->kpi", L, u)


def to_view(X: np.ndarray, planar: tuple[int, int]) -> np.ndarray:
    """Planar coordinates with the second one negated (y up in Rerun's y-down 2-D view)."""
    P = X[..., list(planar)].copy()
    P[..., 1] *= -1.0
    return P


def log_reference(rec, X: np.ndarray) -> None:
    """τ_opt as a static strip and a marker at τ_opt(k) on every step."""
    rr, steps = rec.rr, np.arange(X.shape[0])
    rec.log_static("state_space/reference", rr.LineStrips2D([to_view(X, rec.planar)], colors=[rec.rgba("reference")],
                                                            radii=[UI_LINE * 1.6], draw_order=10.0))
    white = np.tile([255, 255, 255, 255], (len(steps), 1))
    rec.send("state_space/reference/now", steps,
             rr.Points2D.columns(positions=to_view(X, rec.planar), colors=white, radii=np.full(len(steps), UI_POINT * 1.3)))


def send_states(rec, method: str, steps: np.ndarray, S: np.ndarray) -> None:
    """A block of one method's states as points."""
    colors = np.tile(rec.rgba(method), (len(steps), 1))
    rec.send(f"state_space/{rec.entity(method)}/state", steps,
             rec.rr.Points2D.columns(positions=to_view(S, rec.planar), colors=colors, radii=np.full(len(steps), UI_POINT)))


def send_sets(rec, method: str, kind: str, buf: SetRows, alpha: int) -> None:
    """Planar ellipse strips (exact projections); empty rows where a set stops being given,
    so the viewer does not keep showing a stale ellipse."""
    rows: list[int] = []
    lengths: list[int] = []
    centers: list[np.ndarray] = []
    shapes: list[np.ndarray] = []
    last = buf.last_present
    for step, c, Sm in zip(buf.steps, buf.centers, buf.shapes):
        if c is not None:
            rows.append(step)
            lengths.append(1)
            centers.append(c)
            shapes.append(Sm)
            last = True
        elif last:
            rows.append(step)
            lengths.append(0)
            last = False
    buf.last_present = last
    if not rows or rec.planar is None:
        return
    P, n = list(rec.planar), rec.n
    C = np.asarray(centers).reshape(-1, n)
    Sh = np.asarray(shapes).reshape(-1, n, n)
    k = C.shape[0]
    if k:
        pts = ellipse_strips(C[:, P], Sh[:, P][:, :, P])
        pts[..., 1] *= -1.0
        strips = list(pts)
    else:
        strips = []
    cols = rec.rr.LineStrips2D.columns(strips=strips, colors=np.tile(rec.rgba(method, alpha), (k, 1)),
                                       radii=np.full(k, UI_LINE * 1.6 if kind == "reach_set" else UI_LINE))
    rec.send(f"state_space/{rec.entity(method)}/{kind}", rows, cols.partition(lengths))


def log_path(rec, method: str, path: list[np.ndarray]) -> None:
    """At close: a method's whole path as a static strip."""
    if len(path) >= 2:
        rec.log_static(f"state_space/{rec.entity(method)}/path",
                       rec.rr.LineStrips2D([to_view(np.asarray(path), rec.planar)], colors=[rec.rgba(method)],
                                           radii=[UI_LINE]))
