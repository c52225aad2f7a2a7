"""Cruise's task-file contract, light (no torch, no MuJoCo): its state and action names and
the parameter tables of a task file.

What the task loader reads to validate a task file (``mjadapt list``, ``describe``, a bad
``--set``: mjadapt.scenarios.registry.TABLE_MODULES); :mod:`mjadapt.scenarios.cruise` holds
the models and re-exports all of it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from mjadapt.scenarios.schedule import ScheduledChange, check_schedule
from mjadapt.schema import require

#: Deployment parameters a ``schedule`` may change mid-episode: the cars' lags (each throttle
#: actuator's dynprm, read by MuJoCo at every substep).
SCHEDULABLE = ("ego_lag", "lead_lag")

STATE_NAMES = ("int_v_err", "v_ego", "a_ego", "d_rel", "v_rel", "a_lead", "j_lead")
ACTION_NAMES = ("ego_acceleration_command",)


def _check_common(p) -> None:
    require(p.v_set > 0, "v_set", p.v_set, "must be positive (m/s)")
    require(0 < p.lead_lag <= 100, "lead_lag", p.lead_lag, "must be in (0, 100] (a time constant in s)")
    require(0 < p.ego_lag <= 100, "ego_lag", p.ego_lag, "must be in (0, 100] (a time constant in s)")
    require(0 <= p.noise_std <= 100, "noise_std", p.noise_std, "must be in [0, 100]")
    require(p.d_default >= 0, "d_default", p.d_default, "must be >= 0 (m)")
    require(p.t_gap >= 0, "t_gap", p.t_gap, "must be >= 0 (s)")
    require(p.lead_frequency >= 0, "lead_frequency", p.lead_frequency, "must be >= 0 (rad/s)")
    if p.lead_brake_time is not None:
        require(p.lead_brake_time >= 0, "lead_brake_time", p.lead_brake_time, "must be >= 0 (s)")
        require(p.lead_brake_decel > 0, "lead_brake_decel", p.lead_brake_decel,
                "must be positive when lead_brake_time is set (m/s^2, braking)")
        require(p.lead_brake_duration > 0, "lead_brake_duration", p.lead_brake_duration,
                "must be positive when lead_brake_time is set (s)")


@dataclass(frozen=True)
class TrainingParams:
    """The MathWorks ACC model as trained: v_set 30 m/s, both lags 0.5 s."""

    v_set: float = 30.0
    lead_lag: float = 0.5
    ego_lag: float = 0.5
    noise_std: float = 0.01           # m/s^2 per step, on the ego acceleration
    d_default: float = 10.0
    t_gap: float = 1.4
    lead_amplitude: float = 0.6       # lead command A sin(w t)
    lead_frequency: float = 0.2
    lead_brake_time: float | None = None   # optional braking event (none in the paper)
    lead_brake_decel: float = 0.0
    lead_brake_duration: float = 0.0
    # parameter changes during the episode (mjadapt.scenarios.schedule)
    schedule: tuple[ScheduledChange, ...] = field(default=(), metadata={"late": True})

    def check(self) -> None:
        _check_common(self)
        check_schedule(self, SCHEDULABLE)


@dataclass(frozen=True)
class DeploymentParams:
    """The MuJoCo road; defaults are the paper's deployment setting."""

    mjcf: str
    v_set: float = 34.5
    lead_lag: float = field(default=0.45, metadata={"time_constant": True})   # s (mjadapt.tasks.physics)
    ego_lag: float = field(default=0.55, metadata={"time_constant": True})
    lead_mass: float = 1500.0
    ego_mass: float = 1500.0
    noise_std: float = 0.01
    physics_timestep: float = 0.001
    d_default: float = 10.0
    t_gap: float = 1.4
    lead_amplitude: float = 0.6
    lead_frequency: float = 0.2
    # Events (metadata "event"): what happens in an episode, not the dynamics, so a variant
    # differing only in events uses the surrogates of the variant without them (Task.dynamics_variant).
    lead_brake_time: float | None = field(default=None, metadata={"event": True})
    lead_brake_decel: float = field(default=0.0, metadata={"event": True})
    lead_brake_duration: float = field(default=0.0, metadata={"event": True})
    # a cut-in: at cut_in_time another car enters the lane cut_in_gap ahead of the ego,
    # at the ego's speed + cut_in_speed (m/s; negative: slower), and is the lead from then on
    cut_in_time: float | None = field(default=None, metadata={"late": True, "event": True})
    cut_in_gap: float = field(default=0.0, metadata={"late": True, "event": True})
    cut_in_speed: float = field(default=0.0, metadata={"late": True, "event": True})
    # parameter changes during the episode (mjadapt.scenarios.schedule)
    schedule: tuple[ScheduledChange, ...] = field(default=(), metadata={"late": True})

    def check(self) -> None:
        _check_common(self)
        check_schedule(self, SCHEDULABLE)
        require(self.lead_mass > 0, "lead_mass", self.lead_mass, "must be positive")
        require(self.ego_mass > 0, "ego_mass", self.ego_mass, "must be positive")
        require(self.physics_timestep > 0, "physics_timestep", self.physics_timestep, "must be positive")
        if self.cut_in_time is not None:
            require(self.cut_in_time > 0, "cut_in_time", self.cut_in_time, "must be positive (s)")
            require(self.cut_in_gap > 0, "cut_in_gap", self.cut_in_gap,
                    "must be positive when cut_in_time is set (m, bumper to bumper)")


@dataclass(frozen=True)
class ObjectiveParams:
    """Smooth MathWorks ACC objective, averaged over the steps of a rollout.

    per step: speed_weight v_err^2 + action_weight u^2 + action_rate_weight (du)^2
              + safe_gap_weight relu(D_safe - gap)^2 + collision_weight relu(-gap)^2
    (MathWorks reward: -(0.1 e^2 + u_{t-1}^2) + bonus; collisions are avoided
    there only through the v_ref logic, here also by the gap penalties).
    """

    speed_weight: float = 0.1
    action_weight: float = 0.01
    action_rate_weight: float = 0.1
    safe_gap_weight: float = 1.0
    collision_weight: float = 100.0

    def check(self) -> None:
        for name in ("speed_weight", "action_weight", "action_rate_weight", "safe_gap_weight",
                     "collision_weight"):
            require(getattr(self, name) >= 0, name, getattr(self, name), "must be >= 0")
