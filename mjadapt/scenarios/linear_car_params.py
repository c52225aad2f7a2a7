"""The linear car's task-file contract, light (no torch, no MuJoCo): its state and action names and
the parameter tables of a task file.

What the task loader reads to validate a task file (``mjadapt list``, ``describe``, a bad
``--set``: mjadapt.scenarios.registry.TABLE_MODULES); :mod:`mjadapt.scenarios.linear_car` holds
the models and re-exports all of it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from mjadapt.scenarios.schedule import ScheduledChange, check_schedule
from mjadapt.schema import require

#: Deployment parameters a ``schedule`` may change mid-episode: the actuator lag (its dynprm).
SCHEDULABLE = ("lag",)

STATE_NAMES = ("position", "velocity", "acceleration")
ACTION_NAMES = ("acceleration_command",)
PAPER_A_TRAIN = (1.0, 0.1, 0.0047, 0.0, 1.0, 0.0906, 0.0, 0.0, 0.8187)
PAPER_B_TRAIN = (0.003, 0.0094, 0.1813)


@dataclass(frozen=True)
class TrainingParams:
    a_matrix: tuple[float, ...] = PAPER_A_TRAIN
    b_vector: tuple[float, ...] = PAPER_B_TRAIN
    noise_mean: tuple[float, ...] = (0.0, 0.0, 0.2)
    noise_std: float = math.exp(-4.0)

    def check(self) -> None:
        require(len(self.a_matrix) == 9, "a_matrix", self.a_matrix, "needs 9 entries (3x3, row-major)")
        require(len(self.b_vector) == 3, "b_vector", self.b_vector, "needs 3 entries")
        require(len(self.noise_mean) == 3, "noise_mean", self.noise_mean, "needs 3 entries")
        require(0 <= self.noise_std <= 100, "noise_std", self.noise_std, "must be in [0, 100]")


@dataclass(frozen=True)
class DeploymentParams:
    mjcf: str
    lag: float = field(default=0.4, metadata={"time_constant": True})   # s (mjadapt.tasks.physics)
    mass: float = 1000.0
    noise_std: float = math.exp(-4.0)
    physics_timestep: float = 0.001
    # parameter changes during the episode (mjadapt.scenarios.schedule)
    schedule: tuple[ScheduledChange, ...] = field(default=(), metadata={"late": True})

    def check(self) -> None:
        check_schedule(self, SCHEDULABLE)
        require(0 < self.lag <= 100, "lag", self.lag, "must be in (0, 100] (a time constant in s)")
        require(self.mass > 0, "mass", self.mass, "must be positive")
        require(0 <= self.noise_std <= 100, "noise_std", self.noise_std, "must be in [0, 100]")
        require(self.physics_timestep > 0, "physics_timestep", self.physics_timestep, "must be positive")


@dataclass(frozen=True)
class ObjectiveParams:
    """Move from rest to ``target`` and stop there."""

    target: float = 5.0
    position_weight: float = 1.0
    velocity_weight: float = 0.5
    action_weight: float = 0.01
    terminal_weight: float = 20.0

    def check(self) -> None:
        for name in ("position_weight", "velocity_weight", "action_weight", "terminal_weight"):
            require(getattr(self, name) >= 0, name, getattr(self, name), "must be >= 0")
