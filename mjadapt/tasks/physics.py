"""Physics-feasible deployment values: what the MuJoCo model can integrate in the task's
control step. Checked wherever deployment parameters enter (the task file's
``[deployment]``, each variant, each sweep and map value, ``--set``), so a value that is
in its own range but infeasible with the others stops at the door in one line instead of
running forever or diverging inside data collection.

* ``physics_timestep`` tiles the control step ``dt`` in ``round(dt / physics_timestep)``
  substeps (``make_deployment_env``): at least one, at most :data:`MAX_SUBSTEPS`.
* A deployment field declared ``metadata={"time_constant": True}`` (an actuator lag) must
  span at least :data:`MIN_TIME_CONSTANT_STEPS` physics steps: MuJoCo integrates a
  ``filter`` actuator with explicit Euler, which is unstable below 0.5 steps and inaccurate
  below a few.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from mjadapt.schema import TaskError

#: Largest number of physics steps per control step (the cruise task uses 100, the car 5).
MAX_SUBSTEPS = 1000
#: Smallest time constant, in physics steps.
MIN_TIME_CONSTANT_STEPS = 5


def substeps(dt: float, physics_timestep: float) -> int:
    """Physics steps per control step, as ``make_deployment_env`` tiles it."""
    return max(1, int(round(dt / physics_timestep)))


def time_constants(params: Any) -> list[str]:
    """The deployment fields the scenario declares as time constants."""
    return [f.name for f in dataclasses.fields(params) if f.metadata.get("time_constant")]


def check_physics(episode: Any, params: Any, where: str) -> None:
    """One-line TaskError (``where`` prefixes it) if ``params`` cannot be integrated at the
    episode's control step ``dt``."""
    h = getattr(params, "physics_timestep", None)
    if h is None:
        return
    dt = episode.dt
    if h > dt:
        raise TaskError(f"{where} physics_timestep = {h!r}: must be <= the control step "
                        f"[episode] dt = {dt!r}")
    n = substeps(dt, h)
    if n > MAX_SUBSTEPS:
        raise TaskError(f"{where} physics_timestep = {h!r}: {n} physics steps per control step "
                        f"(dt = {dt:g} s); at most {MAX_SUBSTEPS} (physics_timestep >= "
                        f"{dt / MAX_SUBSTEPS:g} s)")
    step = dt / n
    for name in time_constants(params):
        value = getattr(params, name)
        if value < MIN_TIME_CONSTANT_STEPS * step:
            raise TaskError(f"{where} {name} = {value!r}: a time constant must span at least "
                            f"{MIN_TIME_CONSTANT_STEPS} physics steps (>= {MIN_TIME_CONSTANT_STEPS * step:g} s "
                            f"at physics_timestep = {step:g} s)")
