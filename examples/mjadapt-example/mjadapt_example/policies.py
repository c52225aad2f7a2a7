"""Hand-written policies for ``--policy``: what a user's own pi* looks like.

* ``linear_car_pd`` (``--policy mjadapt_example.policies:linear_car_pd``): a numpy
  callable, the task's policy observation (k,) -> action (m,). A PD law that drives the
  linear car to its 5 m target.
* :class:`RoadFollower`: a torch module (batched, (B, 4) -> (B, 1)) that steers the car
  along the road with curvature feed-forward and heading/lateral feedback. Save it as
  TorchScript with ``python -m mjadapt_example.policies road-follower.pt`` (or as a
  ``torch.export`` archive: ``road-follower.pt2``) and pass ``--policy road-follower.pt``
  (no Python import needed to load it).
"""

from __future__ import annotations

import math
import sys
import warnings

import numpy as np
import torch

LINEAR_CAR_TARGET = 5.0   # m: the linear-car task's [objective] target


LINEAR_CAR_BIAS = 0.2 / 0.1813   # the training model's mean acceleration disturbance / B[2]


def linear_car_pd(obs: np.ndarray) -> np.ndarray:
    """[position, velocity, acceleration] -> [acceleration command]: PD on the position error,
    less the command that cancels the training model's declared disturbance mean."""
    position, velocity, _ = obs
    return np.array([1.6 * (LINEAR_CAR_TARGET - position) - 3.0 * velocity - LINEAR_CAR_BIAS])


class RoadFollower(torch.nn.Module):
    """Steering for the car task's road y_r(x) = A (1 - cos(2 pi x / L)) (A, L as in car.toml):
    phi = atan(l kappa_r(x)) + k_h (theta_r(x) - theta) + k_y (y_r(x) - y) cos theta_r."""

    def __init__(self, amplitude: float = 2.0, wavelength: float = 25.0, wheelbase: float = 2.5,
                 k_heading: float = 1.0, k_lateral: float = 0.3):
        super().__init__()
        self.amplitude, self.k = amplitude, 2 * math.pi / wavelength
        self.wheelbase, self.k_heading, self.k_lateral = wheelbase, k_heading, k_lateral

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        x, y, sin_t, cos_t = obs[:, 0], obs[:, 1], obs[:, 2], obs[:, 3]
        slope = self.amplitude * self.k * torch.sin(self.k * x)
        curvature = self.amplitude * self.k ** 2 * torch.cos(self.k * x) / (1 + slope ** 2) ** 1.5
        theta_r = torch.atan(slope)
        err = theta_r - torch.atan2(sin_t, cos_t)
        heading_error = torch.atan2(torch.sin(err), torch.cos(err))
        lateral_error = (self.amplitude * (1 - torch.cos(self.k * x)) - y) * torch.cos(theta_r)
        phi = torch.atan(self.wheelbase * curvature) + self.k_heading * heading_error \
            + self.k_lateral * lateral_error
        return phi.unsqueeze(-1)


def export(path: str) -> None:
    """The car's :class:`RoadFollower` as a file ``--policy`` loads without importing this
    package: a ``torch.export`` archive for ``*.pt2``, else TorchScript (which torch 2.13
    deprecates but still loads)."""
    module = RoadFollower().double()
    if path.endswith(".pt2"):
        torch.export.save(torch.export.export(module, (torch.zeros(1, 4, dtype=torch.float64),)), path)
    else:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            torch.jit.script(module).save(path)


if __name__ == "__main__":
    export(sys.argv[1] if len(sys.argv) > 1 else "road-follower.pt")
