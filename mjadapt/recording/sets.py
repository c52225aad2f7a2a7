"""Every set whole: centre and shape matrix per step, the 3-D state-space view, the constraints.

The planar view draws projections, from which no set can be recovered. So each method's
state set, certified reach set, world reach set and certified world set is also logged
whole, per step, as ``sets/<m>/<kind>`` (AnyValues ``center`` (n) and ``shape`` (n·n,
row-major); an empty row where a set stops), and the world tube of the applied action's
plan as ``sets/<m>/tube`` (``centers`` (H·n) and ``radii`` (H)): its shapes are
radii_k² Q_k with the calibrated Q_k logged once, static, at ``sets/tube_shapes``
(``shapes`` (H·n·n), ``horizon``, ``n``). :func:`mjadapt.recording.read.read_sets` and
``read_tubes`` read them back.

The 3-D view ``state_space_3d`` shows the scene's triple of state coordinates
(``Scene.projection_3d``): τ_opt, each method's states, its sets as ``Ellipsoids3D``
(the exact 3-D projections: the 3×3 sub-block of the shape, its eigenvectors as the
rotation) and a few of its tube's ellipsoids, with the declared constraints drawn
statically (a halfspace as a plane patch, the road band as its two edges).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from mjadapt.recording.buffers import SetRows

#: The set kinds logged whole and drawn in 3-D, with their line alpha.
WHOLE_SETS = {"state_set": 255, "reach_set": 150, "world_set": 200, "certified_world": 120}
TUBE_DRAWN = 5             # tube ellipsoids drawn per step (k = 1 and evenly up to H)


def tube_ks(horizon: int) -> list[int]:
    """0-based k of the tube ellipsoids drawn: the first, then evenly spaced up to H."""
    return sorted({0, *np.linspace(0, horizon - 1, TUBE_DRAWN).round().astype(int).tolist()})


def ellipsoid_axes(shapes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Half sizes (k, 3) and rotations (k, 4, xyzw) of 3-D ellipsoids {x: xᵀS⁻¹x ≤ 1}."""
    S = 0.5 * (shapes + np.swapaxes(shapes, -1, -2))
    lam, V = np.linalg.eigh(S)
    V = V * np.where(np.linalg.det(V) < 0, -1.0, 1.0)[:, None, None]    # a rotation, det +1
    return np.sqrt(np.clip(lam, 0.0, None)), Rotation.from_matrix(V).as_quat()


def _rows(buf: SetRows) -> tuple[list[int], list[int], list, list]:
    """Steps, lengths (1: a set, 0: an empty row after one) and the sets to send."""
    rows, lengths, centres, shapes = [], [], [], []
    last = buf.last_present
    for step, c, S in zip(buf.steps, buf.centers, buf.shapes):
        if c is not None:
            rows.append(step), lengths.append(1), centres.append(c), shapes.append(S)
            last = True
        elif last:
            rows.append(step), lengths.append(0)
            last = False
    return rows, lengths, centres, shapes


def _partitioned(rr, lengths: list[int], sizes: dict[str, int], values: dict[str, np.ndarray]):
    cols = []
    for name, size in sizes.items():
        (col,) = rr.AnyValues.columns(**{name: np.asarray(values[name], float).reshape(-1)})
        cols.append(col.partition([size * n for n in lengths]))
    return cols


def send_sets(rec, method: str, kind: str, buf: SetRows) -> None:
    """One kind of set of a block of steps: whole (``sets/``) and in 3-D."""
    rows, lengths, centres, shapes = _rows(buf)     # the presence flag is left to state_space.send_sets
    if not rows:
        return
    rr, n, e = rec.rr, rec.n, rec.entity(method)
    C = np.asarray(centres, float).reshape(-1, n)
    S = np.asarray(shapes, float).reshape(-1, n, n)
    rec.send(f"sets/{e}/{kind}", rows, _partitioned(rr, lengths, {"center": n, "shape": n * n},
                                                    {"center": C, "shape": S}))
    if rec.triple is None:
        return
    t = list(rec.triple)
    half, quat = ellipsoid_axes(S[:, t][:, :, t]) if len(C) else (np.zeros((0, 3)), np.zeros((0, 4)))
    cols = rr.Ellipsoids3D.columns(centers=C[:, t], half_sizes=half, quaternions=quat,
                                   colors=np.tile(rec.rgba(method, WHOLE_SETS[kind]), (len(C), 1)),
                                   fill_mode=["MajorWireframe"] * len(C))
    rec.send(f"state_space_3d/{e}/{kind}", rows, cols.partition(lengths))


def send_tubes(rec, method: str, steps: list[int], centres: list, radii: list) -> None:
    """The applied plans' tubes of a block of steps: whole, and a few ellipsoids in 3-D."""
    if not steps or rec.tube_shapes is None:
        return
    rr, n, e = rec.rr, rec.n, rec.entity(method)
    H = rec.tube_shapes.shape[0]
    C = np.asarray(centres, float).reshape(len(steps), H, n)
    R = np.asarray(radii, float).reshape(len(steps), H)
    ones = [1] * len(steps)
    rec.send(f"sets/{e}/tube", steps, _partitioned(rr, ones, {"centers": H * n, "radii": H},
                                                   {"centers": C, "radii": R}))
    if rec.triple is None:
        return
    t, ks = list(rec.triple), tube_ks(H)
    Q3 = rec.tube_shapes[ks][:, t][:, :, t]                               # (K, 3, 3)
    S3 = (R[:, ks] ** 2)[:, :, None, None] * Q3[None]                     # (steps, K, 3, 3)
    half, quat = ellipsoid_axes(S3.reshape(-1, 3, 3))
    k = len(ks)
    cols = rr.Ellipsoids3D.columns(centers=C[:, ks][:, :, t].reshape(-1, 3), half_sizes=half, quaternions=quat,
                                   colors=np.tile(rec.rgba(method, 90), (len(half), 1)),
                                   fill_mode=["MajorWireframe"] * len(half))
    rec.send(f"state_space_3d/{e}/tube", steps, cols.partition([k] * len(steps)))
    strips = rr.LineStrips3D.columns(strips=list(C[:, :, t]), colors=np.tile(rec.rgba(method, 140), (len(steps), 1)))
    rec.send(f"state_space_3d/{e}/tube/centres", steps, strips)


def send_states_3d(rec, method: str, steps, S: np.ndarray) -> None:
    if rec.triple is None:
        return
    rec.send(f"state_space_3d/{rec.entity(method)}/state", steps,
             rec.rr.Points3D.columns(positions=S[:, list(rec.triple)], colors=np.tile(rec.rgba(method), (len(steps), 1))))


def log_tube_shapes(rec, shapes: np.ndarray) -> None:
    """The calibrated Q_k (H, n, n), once: a tube's shapes are radii_k² Q_k."""
    rec.log_static("sets/tube_shapes", rec.rr.AnyValues(shapes=np.asarray(shapes, float).reshape(-1),
                                                        horizon=int(shapes.shape[0]), n=int(shapes.shape[1])))


def log_reference_3d(rec, X: np.ndarray) -> None:
    if rec.triple is not None:
        rec.log_static("state_space_3d/reference", rec.rr.LineStrips3D([X[:, list(rec.triple)]],
                                                                       colors=[rec.rgba("reference")]))


def log_constraints(rec, constraints, X: np.ndarray) -> None:
    """The declared constraints, static, in both state-space views (over τ_opt's range, padded):
    a halfspace a·s ≤ b on the view's coordinates as its boundary, the road band as its edges."""
    rr = rec.rr
    lo, hi = np.nanmin(X, 0), np.nanmax(X, 0)
    pad = 0.5 * (hi - lo) + 1.0
    lo, hi = lo - pad, hi + pad
    for c in constraints:
        colour = [230, 60, 60, 255] if c.hard else [230, 160, 60, 255]
        if hasattr(c, "road"):
            x = np.linspace(lo[c.ix], hi[c.ix], 200)
            edges = [np.stack([x, c.road.centre(x) + s * c.w], 1) for s in (-1.0, 1.0)]
            if rec.planar is not None and tuple(rec.planar) == (c.ix, c.iy):
                rec.log_static(f"state_space/constraints/{c.name}",
                               rr.LineStrips2D([p * [1.0, -1.0] for p in edges], colors=[colour] * 2))
            if rec.triple is not None and c.ix in rec.triple and c.iy in rec.triple:
                three = []
                for p in edges:
                    q = np.zeros((len(p), 3))
                    q[:, list(rec.triple).index(c.ix)], q[:, list(rec.triple).index(c.iy)] = p[:, 0], p[:, 1]
                    three.append(q)
                rec.log_static(f"state_space_3d/constraints/{c.name}", rr.LineStrips3D(three, colors=[colour] * 2))
            continue
        a = np.asarray(c.a, float)
        support = np.flatnonzero(a)
        if rec.planar is not None and set(support) <= set(rec.planar):
            seg = _boundary_2d(a[list(rec.planar)], c.b, lo[list(rec.planar)], hi[list(rec.planar)])
            if seg is not None:
                rec.log_static(f"state_space/constraints/{c.name}", rr.LineStrips2D([seg * [1.0, -1.0]], colors=[colour]))
        if rec.triple is not None and set(support) <= set(rec.triple):
            quad = _boundary_3d(a[list(rec.triple)], c.b, lo[list(rec.triple)], hi[list(rec.triple)])
            if quad is not None:
                rec.log_static(f"state_space_3d/constraints/{c.name}",
                               rr.Mesh3D(vertex_positions=quad, triangle_indices=[[0, 1, 2], [0, 2, 3]],
                                         vertex_colors=[[*colour[:3], 70]] * 4))


def _boundary_2d(a: np.ndarray, b: float, lo: np.ndarray, hi: np.ndarray) -> np.ndarray | None:
    """The segment of a·x = b inside the box [lo, hi] (2-D), or None."""
    j = int(np.argmax(np.abs(a)))
    i = 1 - j
    t = np.array([lo[i], hi[i]])
    p = np.zeros((2, 2))
    p[:, i], p[:, j] = t, (b - a[i] * t) / a[j]
    return p


def _boundary_3d(a: np.ndarray, b: float, lo: np.ndarray, hi: np.ndarray) -> np.ndarray | None:
    """A quad of the plane a·x = b spanning the box's range in its two other coordinates."""
    j = int(np.argmax(np.abs(a)))
    i, k = [d for d in range(3) if d != j]
    corners = [(lo[i], lo[k]), (hi[i], lo[k]), (hi[i], hi[k]), (lo[i], hi[k])]
    quad = np.zeros((4, 3))
    for r, (u, v) in enumerate(corners):
        quad[r, i], quad[r, k] = u, v
        quad[r, j] = (b - a[i] * u - a[k] * v) / a[j]
    return quad
