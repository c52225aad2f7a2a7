"""Online recalibration of a set's radius: quantile tracking on log lambda (adaptive conformal).

A conformal radius holds for data like its calibration data; an adapter drives the state
elsewhere, and a shifted deployment moves the model's error. The online radius follows
the misses it observes (Gibbs & Candes 2021; Angelopoulos et al. 2023):

    log lambda_{t+1} = log lambda_t + eta (miss_t - (1 - p)),

so every miss widens the set by e^{eta p} and every hit shrinks it by e^{-eta (1 - p)}.
Summed over an episode, mean(miss) - (1 - p) = (log lambda_end - log lambda_start) / (eta T):
the long-run miss rate is 1 - p up to how far the radius had to move (tubes.online_rate
picks eta from T). Feedback may be delayed (a k-step prediction is checked at t + k):
``update`` is called when an outcome is known, with the radius that prediction used.
"""

from __future__ import annotations

import math


class QuantileTracker:
    """The online radius of one set kind of one method's episode."""

    def __init__(self, radius: float, rate: float, probability: float):
        if not radius > 0:
            raise ValueError(f"radius {radius!r}: must be positive")
        self.start = float(radius)
        self.log_radius = math.log(radius)
        self.rate = float(rate)
        self.alpha = 1.0 - float(probability)
        self.updates = 0
        self.misses = 0

    @property
    def radius(self) -> float:
        return math.exp(self.log_radius)

    def update(self, miss: bool) -> None:
        self.log_radius += self.rate * (float(bool(miss)) - self.alpha)
        self.updates += 1
        self.misses += bool(miss)

    @property
    def ratio(self) -> float:
        """Current over static radius."""
        return self.radius / self.start
