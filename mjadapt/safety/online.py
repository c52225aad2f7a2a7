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

The far range. With S_t = sum(miss - (1 - p)) the plain rule is log lambda = log lambda_0
+ eta S_t, so a radius that must move by R costs ln R / eta excess misses however long it
takes. Beyond a dead band |S_t| <= B the step is (1 + G) eta:

    log lambda_t = [the plain rule's sum] + G eta sign(S_t) max(0, |S_t| - B),

so the excess count is B + (ln R / eta - B) / (1 + G) instead of ln R / eta (tubes.online_far
picks B and G). Inside the band the radius is the plain rule's, bit for bit: S_t comes
from integer counts and the extra term is exactly 0.
"""

from __future__ import annotations

import math


class QuantileTracker:
    """The online radius of one set kind of one method's episode."""

    def __init__(self, radius: float, rate: float, probability: float,
                 band: float = math.inf, gain: float = 0.0):
        if not radius > 0:
            raise ValueError(f"radius {radius!r}: must be positive")
        if not (band >= 0 and gain >= 0):
            raise ValueError(f"band {band!r}, gain {gain!r}: must be non-negative")
        self.start = float(radius)
        self.log_radius = math.log(radius)    # the plain rule's running sum
        self.rate = float(rate)
        self.alpha = 1.0 - float(probability)
        self.band, self.gain = float(band), float(gain)
        self.updates = 0
        self.misses = 0
        self.far_updates = 0                  # updates that left the dead band

    @property
    def excess(self) -> float:
        """S_t = misses - (1 - p) updates, from integer counts (no rounding drift)."""
        return self.misses - self.alpha * self.updates

    def _beyond(self) -> float:
        """How far |S_t| is past the band (<= 0 inside; 1e-9 absorbs the counts' rounding)."""
        return abs(self.excess) - self.band - 1e-9

    @property
    def radius(self) -> float:
        beyond = self._beyond()
        if beyond <= 0:
            return math.exp(self.log_radius)
        return math.exp(self.log_radius + math.copysign(self.gain * self.rate * beyond, self.excess))

    def update(self, miss: bool) -> None:
        self.log_radius += self.rate * (float(bool(miss)) - self.alpha)
        self.updates += 1
        self.misses += bool(miss)
        self.far_updates += self._beyond() > 0

    @property
    def ratio(self) -> float:
        """Current over static radius."""
        return self.radius / self.start
