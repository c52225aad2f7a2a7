"""The cruise scene: the road in the lead car's frame, one lane per method.

The lead's rear bumper sits at x = 0, the ego behind it at −gap, so the drawn
bumper-to-bumper distance is the gap; a red mark shows D_safe. Built by
:func:`mjadapt.scenarios.cruise.scene` with the cars' size from the MJCF.
"""

from __future__ import annotations

import numpy as np

from mjadapt.scenarios.scene import LaneScene, SeriesView, lane


class CruiseScene(LaneScene):
    """``car_half``: (half length, half width) of both cars' boxes (m)."""

    world_name = "world (m): road in the lead car's frame, a lane per method"
    world_what = "ego (colour) and lead (grey)"
    projection = ("d_rel", "v_rel")
    projection_3d = ("d_rel", "v_rel", "v_ego")
    mover = "ego"
    xlabel = "x in the lead car's frame (m)"
    extra_series = {"gap": "series/gap/{e}", "safe_gap": "series/gap/safe/{e}"}
    series_views = (SeriesView("series/gap", "gap and D_safe (m)", "gap (solid), D_safe (dotted) (m)",
                               lines=(("series/gap/{e}", "gap {m}", 1.5), ("series/gap/safe/{e}", "D_safe {m}", 0.75)),
                               dotted="series/gap/safe/{e}"),)

    def __init__(self, car_half: tuple[float, float]):
        super().__init__("cruise")
        self.box_half = tuple(car_half)

    def reference_x(self, rec, reference: np.ndarray) -> np.ndarray | None:
        if "d_rel" not in rec.state_names:
            return None
        return -reference[:, rec.state_names.index("d_rel")] - self.box_half[0]     # τ_opt's ghost ego

    def road(self, rec, reference: np.ndarray, lanes: list[float]) -> list[np.ndarray]:
        d = reference[:, rec.state_names.index("d_rel")]
        x_far = -(1.5 * float(np.nanmax(d)) + 20.0) if np.isfinite(d).any() else -150.0
        x0, x1, hy = x_far, 5.0 * self.box_half[0], self.box_half[1]
        return [np.array([[x0, y + s * 2 * hy], [x1, y + s * 2 * hy]]) for y in lanes for s in (-1, 1)]

    def send_world(self, rec, method: str, rows) -> None:
        """Lead and ego boxes in the lead's frame (lead's rear bumper at x = 0), D_safe marker."""
        rr, e, ex = rec.rr, rec.entity(method), rows.extras
        if "lead_x" in ex and "ego_x" in ex:
            lead = dict(zip(*ex["lead_x"]))
            rel = [(s, ego - lead[s]) for s, ego in zip(*ex["ego_x"]) if s in lead]
        elif "gap" in ex:
            rel = [(s, -g) for s, g in zip(*ex["gap"])]
        else:
            return
        rel = [(s, x) for s, x in rel if np.isfinite(x)]
        if not rel:
            return
        steps = np.asarray([s for s, _ in rel])
        xs = np.asarray([x for _, x in rel])
        k, y = len(steps), lane(rec, method)
        hx, hy = self.box_half
        self.send_boxes(rec, method, steps, xs - hx)
        rec.send(f"world/{e}/lead", steps,
                 rr.Boxes2D.columns(centers=np.tile([hx, y], (k, 1)), half_sizes=np.tile([hx, hy], (k, 1)),
                                    colors=np.tile([200, 200, 200, 255], (k, 1)), labels=["lead"] * k,
                                    draw_order=np.full(k, 3.0)))
        if "safe_gap" in ex:
            ss, dv = ex["safe_gap"]
            strips = [np.array([[-d, y - 1.5 * hy], [-d, y + 1.5 * hy]]) for d in dv]
            rec.send(f"world/{e}/safe", ss,
                     rr.LineStrips2D.columns(strips=strips, colors=np.tile([255, 60, 60, 255], (len(ss), 1)),
                                             radii=np.full(len(ss), 0.15), labels=["D_safe"] * len(ss)))

    def draw_extra(self, ax, y: float, half: tuple[float, float]) -> None:
        hx, hy = half           # the lead, its rear bumper at x = 0
        ax.fill([0, 2 * hx, 2 * hx, 0], [-y - hy, -y - hy, -y + hy, -y + hy], fc="0.8", ec="0.4", lw=0.8)
