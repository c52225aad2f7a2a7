"""Deployment parameters that change during an episode (non-stationary shifts).

A deployment table may declare ``schedule = [{time_s = 2.5, parameter = "speed", value = 4.5}]``
(realworldrl_suite's non-stationary perturbations): at the first control step k with
k * dt >= time_s the parameter takes the value in the MuJoCo physics (the scenario's
``DeploymentTask.apply_parameters`` writes it: an actuator's dynprm, a servo's target),
for the rest of the episode. Only the parameters a scenario lists in its ``SCHEDULABLE``
can change (those it can write into a built model); every value is validated like the
parameter itself. Surrogates are trained at the start setting (:func:`start`): a user
trains before deployment and does not know what will change.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from mjadapt.schema import require


@dataclass(frozen=True)
class ScheduledChange:
    """``parameter`` takes ``value`` from ``time_s`` (seconds from the episode's start) on."""

    time_s: float
    parameter: str
    value: float

    def check(self) -> None:
        require(self.time_s >= 0, "time_s", self.time_s, "must be >= 0 s")


def check_schedule(params: Any, schedulable: tuple[str, ...]) -> None:
    """For a DeploymentParams.check(): known parameters, times in order, valid values."""
    schedule = getattr(params, "schedule", ())
    for i, change in enumerate(schedule):
        require(change.parameter in schedulable, f"schedule[{i}] parameter", change.parameter,
                f"cannot change during an episode (schedulable: {', '.join(schedulable) or 'none'})")
        try:
            dataclasses.replace(params, **{change.parameter: change.value, "schedule": ()}).check()
        except ValueError as err:
            raise ValueError(f"schedule[{i}] value: {err}") from None
    times = [c.time_s for c in schedule]
    require(times == sorted(times), "schedule", [dataclasses.asdict(c) for c in schedule],
            "times must not decrease")


def at(params: Any, time_s: float) -> Any:
    """The parameters in force at ``time_s`` (the schedule itself is kept)."""
    changes = {c.parameter: c.value for c in getattr(params, "schedule", ()) if c.time_s <= time_s}
    return dataclasses.replace(params, **changes) if changes else params


def step_of(time_s: float, dt: float) -> int:
    """The first control step k with k * dt >= time_s (to rounding)."""
    return max(0, math.ceil(time_s / dt - 1e-9))


def first_change_step(params: Any, dt: float) -> int | None:
    """The control step of the first scheduled change, or None without a schedule."""
    schedule = getattr(params, "schedule", ())
    return step_of(schedule[0].time_s, dt) if schedule else None


def start(params: Any) -> Any:
    """The setting the episode starts in, without its schedule (what surrogates are trained on)."""
    if not getattr(params, "schedule", ()):
        return params
    return dataclasses.replace(at(params, 0.0), schedule=())


def final(params: Any) -> Any:
    """The setting after every scheduled change, without the schedule."""
    if not getattr(params, "schedule", ()):
        return params
    return dataclasses.replace(at(params, math.inf), schedule=())
