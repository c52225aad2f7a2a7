"""The car's task-file contract, light (no torch, no MuJoCo): its state and action names,
the parameter tables of a task file and the road they describe.

What the task loader reads to validate a task file (``mjadapt list``, ``describe``, a bad
``--set``: mjadapt.scenarios.registry.TABLE_MODULES); :mod:`mjadapt.scenarios.car` holds
the models and re-exports all of it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mjadapt.safety.constraints import RoadCurve
from mjadapt.scenarios.schedule import ScheduledChange, check_schedule
from mjadapt.schema import require

STATE_NAMES = ("x", "y", "sin_theta", "cos_theta")
#: State components of the position, for path_error_mean (distance to tau_opt's path) and the
#: path objective; of the heading vector (sin, cos), compared there with tau_opt's heading.
PATH_INDICES = (0, 1)
HEADING_INDICES = (2, 3)
ACTION_NAMES = ("steering",)      # car2 adds "speed" (see the module doc)
#: Deployment parameters a ``schedule`` may change mid-episode: the drive servo's target speed
#: (written into the servo's target every control step, so a change takes effect at once).
SCHEDULABLE = ("speed",)


@dataclass(frozen=True)
class TrainingParams:
    """The paper's kinematic car: wheelbase ℓ (m), speed u (m/s), process noise."""

    wheelbase: float = 2.5
    speed: float = 4.9
    noise_std: tuple[float, ...] = (1e-3, 1e-3, 1e-3)   # x (m), y (m), heading (rad) per step

    def check(self) -> None:
        require(self.wheelbase > 0, "wheelbase", self.wheelbase, "must be positive (m)")
        require(self.speed > 0, "speed", self.speed, "must be positive (m/s)")
        require(len(self.noise_std) == 3, "noise_std", self.noise_std,
                "needs 3 entries (x, y, heading)")
        require(all(0 <= s <= 10 for s in self.noise_std), "noise_std", self.noise_std, "must be in [0, 10]")


@dataclass(frozen=True)
class DeploymentParams:
    """The MuJoCo car. Lengths in m, masses in kg, speed in m/s, gains in SI units."""

    mjcf: str
    wheelbase: float = 2.1            # rear axle to front axle (moves the front axle)
    speed: float = 5.1                # target speed: the drive servo targets speed / wheel_radius
    wheel_radius: float = 0.3
    track: float = 1.5                # left-right wheel distance (both axles)
    chassis_mass: float = 1200.0
    wheel_mass: float = 20.0
    friction: float = 1.0             # tyre-ground Coulomb coefficient (both tangential directions)
    steer_kp: float = 8000.0          # steering position servo stiffness (N m / rad)
    steer_dampratio: float = 1.0      # steering servo damping ratio
    drive_kv: float = 1000.0          # drive velocity servo gain (N m s / rad on the mean wheel speed)
    noise_std: float = 1e-3           # per step: x, y (m) and heading (rad)
    physics_timestep: float = 0.002   # the 0.01 s control step is split into substeps
    # the steering rack's slew limit (rad/s of each front wheel's servo target; 0: none): the
    # servos' targets are then MuJoCo activations driven at a rate clamped to +-limit (build_model)
    steer_rate_limit: float = field(default=0.0, metadata={"late": True})
    # parameter changes during the episode (mjadapt.scenarios.schedule)
    schedule: tuple[ScheduledChange, ...] = field(default=(), metadata={"late": True})

    def check(self) -> None:
        for name in ("wheelbase", "speed", "wheel_radius", "track", "chassis_mass", "wheel_mass",
                     "friction", "steer_kp", "steer_dampratio", "drive_kv", "physics_timestep"):
            require(getattr(self, name) > 0, name, getattr(self, name), "must be positive")
        require(0 <= self.noise_std <= 10, "noise_std", self.noise_std, "must be in [0, 10]")
        require(self.physics_timestep <= 0.005, "physics_timestep", self.physics_timestep,
                "must be <= 0.005 s (stiff tyre contact and steering servo)")
        require(self.track < 2 * self.wheelbase, "track", self.track, "must be < 2 * wheelbase")
        require(0 <= self.steer_rate_limit <= 1000, "steer_rate_limit", self.steer_rate_limit,
                "must be in [0, 1000] rad/s (0: no limit)")
        check_schedule(self, SCHEDULABLE)


@dataclass(frozen=True)
class ObjectiveParams:
    """Follow the road y_r(x) = A (1 − cos(2π x / L)) from [0, 0, 0, 1]."""

    road_amplitude: float = 2.0       # A (m)
    road_wavelength: float = 25.0     # L (m); ~24.5 m are driven in 500 steps
    lateral_weight: float = 1.0       # on the lateral offset to the centreline (m²)
    heading_weight: float = 1.0       # on 2 − 2 cos(θ − ψ_road) (≈ heading error², rad²)
    steering_weight: float = 0.01     # on φ² (rad²)
    steering_rate_weight: float = 0.0  # on ((φ_t − φ_{t−1}) / dt)²
    # tasks with a speed action (car2): on (u − reference_speed)², u in m/s
    speed_weight: float = field(default=0.0, metadata={"late": True})
    reference_speed: float = field(default=4.9, metadata={"late": True})

    def check(self) -> None:
        require(self.road_wavelength > 0, "road_wavelength", self.road_wavelength, "must be positive")
        require(self.reference_speed > 0, "reference_speed", self.reference_speed, "must be positive (m/s)")
        for name in ("lateral_weight", "heading_weight", "steering_weight", "steering_rate_weight",
                     "speed_weight"):
            require(getattr(self, name) >= 0, name, getattr(self, name), "must be >= 0")


# ---- road ---------------------------------------------------------------------------

def _road(objective: ObjectiveParams, x, lib):
    """Centreline y_r(x) and slope dy_r/dx (numpy or torch)."""
    k = 2.0 * math.pi / objective.road_wavelength
    return (objective.road_amplitude * (1.0 - lib.cos(k * x)),
            objective.road_amplitude * k * lib.sin(k * x))


def road_centerline(objective: ObjectiveParams, x: np.ndarray) -> np.ndarray:
    """y of the road centreline at ``x`` (for plots and recordings)."""
    return _road(objective, np.asarray(x, dtype=np.float64), np)[0]


def road_heading(objective: ObjectiveParams, x: np.ndarray) -> np.ndarray:
    """Heading angle (rad) of the road tangent at ``x``."""
    return np.arctan(_road(objective, np.asarray(x, dtype=np.float64), np)[1])


def safety_road(task):
    """The road of the ``[safety]`` "road" constraint: y_r(x), its slope and sup |y_r''| = A (2π/L)²."""
    obj = task.objective
    k = 2.0 * math.pi / obj.road_wavelength
    return RoadCurve("x", "y", lambda x: road_centerline(obj, x),
                     lambda x: _road(obj, np.asarray(x, dtype=np.float64), np)[1],
                     float(abs(obj.road_amplitude) * k * k))
