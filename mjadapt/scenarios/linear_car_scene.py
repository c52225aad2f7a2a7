"""The linear car's scene: each method's cart on its own rail, τ_opt's ghost cart beside it.

Built by :func:`mjadapt.scenarios.linear_car.scene` with the cart's size from the MJCF.
"""

from __future__ import annotations

import numpy as np

from mjadapt.scenarios.scene import LaneScene


class LinearCarScene(LaneScene):
    """``cart_half``: (half length, half width) of the cart's box (m); the position is state 0."""

    world_name = "world (m): cart on its rail, a lane per method"
    world_what = "cart"
    projection = ("position", "velocity")
    projection_3d = ("position", "velocity", "acceleration")
    mover = "cart"
    xlabel = "position (m)"

    def __init__(self, cart_half: tuple[float, float]):
        super().__init__("linear-car")
        self.box_half = tuple(cart_half)

    def reference_x(self, rec, reference: np.ndarray) -> np.ndarray:
        return reference[:, 0]

    def road(self, rec, reference: np.ndarray, lanes: list[float]) -> list[np.ndarray]:
        pos = reference[:, 0]
        x0, x1 = float(np.nanmin(pos)) - 5.0, float(np.nanmax(pos)) + 5.0
        return [np.array([[x0, y + 1.2 * self.box_half[1]], [x1, y + 1.2 * self.box_half[1]]]) for y in lanes]

    def send_world(self, rec, method: str, rows) -> None:
        S, steps = np.asarray(rows.states), np.asarray(rows.steps, dtype=np.int64)
        ok = np.isfinite(S[:, 0])
        if ok.any():
            self.send_boxes(rec, method, steps[ok], S[ok, 0])
