"""Adaptive cruise control (paper §5; MathWorks "Train DDPG Agent for ACC").

Two cars on a straight road. Each car's acceleration is a first-order lag
1/(tau s + 1) of its command, followed by two integrators. The lead follows the
command 0.6 sin(0.2 t) (optionally a braking event); the ego's command is the
action in [-3, 2] m/s^2. The "signal processing block" of the MathWorks model
turns positions and speeds into the speed error

    D_safe = D_default + t_gap * v_ego
    v_ref  = min(v_lead, v_set)  if d_rel < D_safe  else  v_set
    v_err  = v_ref - v_ego,      d_rel = x_lead - x_ego,

and pi* reads [int v_err, v_err, v_ego] (the MathWorks observation). That
observation is neither Markov (the ego acceleration, the gap and the lead's
motion are hidden) nor continuous (v_err jumps where v_ref switches), so the
task's state vector, which the surrogates see and the adapters track, is the
physical state behind it:

    STATE_NAMES = (int_v_err, v_ego, a_ego, d_rel, v_rel, a_lead, j_lead),
    v_rel = v_lead - v_ego,

a_lead and j_lead = d a_lead/dt being the lead's lagged acceleration and its rate
as a radar tracker estimates them from range. With j_lead the lead's command
u_lead = a_lead + lead_lag * j_lead is known, and it changes by at most
A w T_s per step, so one step is predictable from the state. pi*'s observation
is computed from the state by the signal-processing block above with the
environment's own v_set (``policy_observation``): v_err stays out of the state
because no smooth surrogate can predict its jump at the switch (with v_err in
the state, mu_NN's held-out RMSE was 0.59x persistence, all of it in v_err, and
the calibrated state set was ~5 m/s wide in that one component).

int v_err is a forward
Euler sum (int += v_err * T_s per control step, v_err taken before the step)
in both the training model and the MuJoCo task.

Training: the exact zero-order hold of each car's lag + double integrator over
T_s (lag 0.5 s for both cars, v_set = 30 m/s), process noise on the ego
acceleration. Deployment: MuJoCo, two slide-joint bodies whose actuators are
``dyntype="filter"`` lags (paper: v_set 34.5 m/s, lags 0.45 lead / 0.55 ego).
The lead's command is held over each control step at its value at t = k T_s in
both environments.
"""

from __future__ import annotations

import numpy as np
from dm_control import mjcf

from mjadapt import lazy
from mjadapt.scenarios import base
from mjadapt.scenarios.base import zoh_matrices
from mjadapt.scenarios.cruise_params import (ACTION_NAMES, SCHEDULABLE, STATE_NAMES,  # noqa: F401
                                             DeploymentParams, ObjectiveParams,
                                             TrainingParams)  # - the task-file contract, re-exported
from mjadapt.scenarios.cruise_scene import CruiseScene

torch = lazy.module("torch")  # the training model's only: a MuJoCo-only use (a model check) never imports it

POLICY_OBSERVATION = ("int_v_err", "v_err", "v_ego")   # what pi* reads (MathWorks)
EGO_X0 = 10.0  # m; the lead starts at EGO_X0 + d_rel (50 m for the paper's d_rel = 40 m)
FULL_NAMES = ("x_lead", "v_lead", "a_lead", "x_ego", "v_ego", "a_ego", "int_v_err", "u_lead")
#: Half length and half width (m) of both cars' boxes (mjcf/cruise.xml lead_body, ego_body).
CAR_HALF = (2.2, 0.9)
#: Every name of the MJCF the two cars read or rewrite (checked at the door: mjadapt.tasks.mjcf_check).
REQUIRED_MODEL_NAMES = {"body": ("lead", "ego"), "joint": ("lead_slide", "ego_slide"),
                        "actuator": ("lead_throttle", "ego_throttle")}


def check_model(model) -> None:
    """Each throttle is a first-order lag: an actuator with an activation (read as a_lead, a_ego)."""
    base.require_activation(model, REQUIRED_MODEL_NAMES["actuator"])


# -- the signal-processing block (numpy or torch) ---------------------------------------
def safe_gap(v_ego, d_default: float, t_gap: float):
    """D_safe = D_default + t_gap * v_ego."""
    return d_default + t_gap * v_ego


def reference_speed(d_rel, v_lead, v_ego, v_set: float, d_default: float, t_gap: float):
    """v_ref = min(v_lead, v_set) if d_rel < D_safe else v_set (hard logic)."""
    d_safe = safe_gap(v_ego, d_default, t_gap)
    if isinstance(d_rel, torch.Tensor):
        return torch.where(d_rel < d_safe, torch.clamp(v_lead, max=v_set),
                           torch.full_like(d_rel, v_set))
    return np.where(d_rel < d_safe, np.minimum(v_lead, v_set), v_set)


def speed_error(d_rel, v_lead, v_ego, v_set: float, d_default: float, t_gap: float):
    """v_err = v_ref - v_ego."""
    return reference_speed(d_rel, v_lead, v_ego, v_set, d_default, t_gap) - v_ego


def constraint_costs(task, observation) -> dict[str, float]:
    """Indicator costs of one observation (Safety-Gymnasium's convention, the Gymnasium view's
    ``info["cost"]``): collision (gap <= 0, as ``collided``) and the MathWorks safe distance
    (gap < D_safe, as ``safe_gap_violation_s``)."""
    gap, safe = float(observation["gap"]), float(observation["safe_gap"])
    return {"collision": float(gap <= 0.0), "safe_distance": float(gap < safe)}


def policy_observation(task, params, states):
    """pi*'s MathWorks observation [int v_err, v_err, v_ego] of task states (B, 7).

    v_err comes from the signal-processing block with ``params``' set speed, so pi*
    sees the deployment's v_set in deployment and the training one in training.
    numpy or torch in, the same out.
    """
    int_v_err, v_ego, d_rel, v_rel = (states[..., i] for i in (0, 1, 3, 4))
    v_err = speed_error(d_rel, v_ego + v_rel, v_ego, params.v_set, params.d_default, params.t_gap)
    stack = torch.stack if isinstance(states, torch.Tensor) else np.stack
    return stack([int_v_err, v_err, v_ego], -1)


def lead_command(t, p):
    """The lead's acceleration command at time ``t`` (s): A sin(w t), or -decel while braking."""
    is_torch = isinstance(t, torch.Tensor)
    sin, where = (torch.sin, torch.where) if is_torch else (np.sin, np.where)
    u = p.lead_amplitude * sin(p.lead_frequency * t)
    if p.lead_brake_time is not None:
        t0, t1 = p.lead_brake_time, p.lead_brake_time + p.lead_brake_duration
        braking = (t >= t0) & (t < t1)
        u = where(braking, -p.lead_brake_decel * (torch.ones_like(u) if is_torch else 1.0), u)
    return u




class TrainingModel(base.TrainingModel):
    """Full state [x_lead, v_lead, a_lead, x_ego, v_ego, a_ego, int_v_err, u_lead] (FULL_NAMES).

    u_lead is the lead's command of the latest step (it defines j_lead).
    """

    full_dim = 8
    noise_dim = 1

    def __init__(self, task, params: TrainingParams):
        super().__init__(task, params)
        mats = [zoh_matrices(lag, self.dt) for lag in (params.lead_lag, params.ego_lag)]
        self.A_lead, self.B_lead = (torch.tensor(m, dtype=torch.float64) for m in mats[0])
        self.A_ego, self.B_ego = (torch.tensor(m, dtype=torch.float64) for m in mats[1])
        self.low = float(task.episode.action_low[0])
        self.high = float(task.episode.action_high[0])

    def full_from_state(self, state: torch.Tensor, x_ego: float = EGO_X0) -> torch.Tensor:
        """Full states of task state vectors (B, 7) with the ego at ``x_ego``."""
        s = state.to(torch.float64)
        v_ego, a_ego, d_rel, v_rel, a_lead, j_lead = (s[:, i] for i in range(1, 7))
        x_e = torch.full_like(v_ego, x_ego)
        u_lead = a_lead + self.params.lead_lag * j_lead
        return torch.stack([x_e + d_rel, v_ego + v_rel, a_lead,
                            x_e, v_ego, a_ego, s[:, 0], u_lead], dim=1)

    def initial(self, batch, initial_state=None):
        """Full states; ``initial_state`` is full states (B, 8) (policy training perturbs them).

        Task states (B, 7) convert with ``full_from_state``."""
        if initial_state is None:
            s0 = torch.tensor(self.task.episode.initial_state, dtype=torch.float64)
            return self.full_from_state(s0.expand(batch, len(STATE_NAMES)))
        return initial_state.to(torch.float64)

    def v_err(self, full: torch.Tensor) -> torch.Tensor:
        p = self.params
        return speed_error(full[:, 0] - full[:, 3], full[:, 1], full[:, 4], p.v_set, p.d_default, p.t_gap)

    def step(self, full, action, k, noise):
        t = torch.as_tensor(k, dtype=torch.float64) * self.dt
        u_lead = torch.broadcast_to(lead_command(t, self.params), (full.shape[0],))  # k: int or (B,)
        u_ego = torch.clamp(action[:, 0].to(torch.float64), self.low, self.high)
        lead = full[:, 0:3] @ self.A_lead.T + u_lead[:, None] * self.B_lead
        ego = full[:, 3:6] @ self.A_ego.T + u_ego[:, None] * self.B_ego
        integ = full[:, 6:7] + self.v_err(full)[:, None] * self.dt
        if noise is not None:
            ego = ego + torch.cat([torch.zeros_like(ego[:, :2]), self.params.noise_std * noise[:, :1]], dim=1)
        return torch.cat([lead, ego, integ, u_lead[:, None]], dim=1)

    def observe(self, full):
        d_rel = full[:, 0] - full[:, 3]
        v_rel = full[:, 1] - full[:, 4]
        j_lead = (full[:, 7] - full[:, 2]) / self.params.lead_lag
        return torch.stack([full[:, 6], full[:, 4], full[:, 5], d_rel, v_rel, full[:, 2], j_lead], dim=1)

    def policy_observation(self, full):
        """[int v_err, v_err, v_ego] from the full state (v_err from the true lead speed)."""
        return torch.stack([full[:, 6], self.v_err(full), full[:, 4]], dim=1)

    def extras(self, full, k):
        p = self.params
        return {"gap": full[:, 0] - full[:, 3],
                "safe_gap": safe_gap(full[:, 4], p.d_default, p.t_gap),
                "lead_x": full[:, 0], "ego_x": full[:, 3], "v_lead": full[:, 1]}


def policy_cost(task, states: torch.Tensor, actions: torch.Tensor, extras=None) -> torch.Tensor:
    """Mean per-step ACC cost of each rollout (batch,).

    ``states`` (B, T+1, 7), ``actions`` (B, T, 1). v_err (training set speed), the
    gap and the safe gap are computed from the state vector, so ``extras`` (a dict
    of stacked (B, T+1) tensors, or a list of per-step dicts) is accepted but not needed.
    """
    obj, p = task.objective, task.training
    s = states[:, 1:]
    v_ego, gap = s[..., 1], s[..., 3]
    d_safe = safe_gap(v_ego, p.d_default, p.t_gap)
    v_err = speed_error(gap, v_ego + s[..., 4], v_ego, p.v_set, p.d_default, p.t_gap)
    u = actions[..., 0]
    running = (obj.speed_weight * v_err ** 2
               + obj.action_weight * u ** 2
               + obj.safe_gap_weight * torch.relu(d_safe - gap) ** 2
               + obj.collision_weight * torch.relu(-gap) ** 2)
    cost = running.mean(dim=1)
    if u.shape[1] > 1:
        cost = cost + obj.action_rate_weight * (u[:, 1:] - u[:, :-1]).pow(2).mean(dim=1)
    return cost


# -- MuJoCo deployment --------------------------------------------------------------------
def build_model(task, params: DeploymentParams) -> mjcf.RootElement:
    """The base MJCF with the variant's lags, masses (inertia and gain) and bounds written in."""
    root = mjcf.from_path(str(task.mjcf_path(params.mjcf)))
    root.option.timestep = params.physics_timestep
    for car, lag, mass in (("lead", params.lead_lag, params.lead_mass),
                           ("ego", params.ego_lag, params.ego_mass)):
        root.find("body", car).inertial.mass = mass
        throttle = root.find("actuator", f"{car}_throttle")
        throttle.dynprm = [lag]
        throttle.gainprm = [mass]
    root.find("actuator", "ego_throttle").ctrlrange = [task.episode.action_low[0],
                                                       task.episode.action_high[0]]
    brake = params.lead_brake_decel if params.lead_brake_time is not None else 0.0
    reach = max(abs(params.lead_amplitude), brake) + 1.0
    root.find("actuator", "lead_throttle").ctrlrange = [-reach, reach]
    return root


class Physics(base.Physics):
    """Named accessors for the two cars (position, speed, acceleration = actuator activation)."""

    def _act(self, car: str) -> float:
        return float(self.data.act[self.model.actuator(f"{car}_throttle").actadr[0]])

    def lead_x(self) -> float:
        return float(self.named.data.qpos["lead_slide"][0])

    def lead_v(self) -> float:
        return float(self.named.data.qvel["lead_slide"][0])

    def lead_a(self) -> float:
        return self._act("lead")

    def ego_x(self) -> float:
        return float(self.named.data.qpos["ego_slide"][0])

    def ego_v(self) -> float:
        return float(self.named.data.qvel["ego_slide"][0])

    def ego_a(self) -> float:
        return self._act("ego")

    def gap(self) -> float:
        return self.lead_x() - self.ego_x()

    def set_act(self, car: str, value: float) -> None:
        self.data.act[self.model.actuator(f"{car}_throttle").actadr[0]] = value


def make_physics(task, params: DeploymentParams) -> Physics:
    root = build_model(task, params)
    return Physics.from_xml_string(root.to_xml_string(), assets=root.get_assets())


class DeploymentTask(base.DeploymentTask):
    """Writes both cars' commands and integrates int v_err (forward Euler, like the training model)."""

    def __init__(self, task, params: DeploymentParams, seed: int = 0):
        super().__init__(task, params, seed=seed)
        self.int_v_err = float(task.episode.initial_state[0])
        self._v_err_before = 0.0

    def v_err(self, physics: Physics) -> float:
        p = self.params
        return float(speed_error(physics.gap(), physics.lead_v(), physics.ego_v(),
                                 p.v_set, p.d_default, p.t_gap))

    def reset_physics(self, physics: Physics) -> None:
        int_v_err, v_ego, a_ego, d_rel, v_rel, a_lead, j_lead = self.task.episode.initial_state
        physics.named.data.qpos["ego_slide"] = EGO_X0
        physics.named.data.qvel["ego_slide"] = v_ego
        physics.named.data.qpos["lead_slide"] = EGO_X0 + d_rel
        physics.named.data.qvel["lead_slide"] = v_ego + v_rel
        physics.set_act("ego", a_ego)
        physics.set_act("lead", a_lead)
        physics.named.data.ctrl["lead_throttle"] = a_lead + self.params.lead_lag * j_lead
        self.int_v_err = float(int_v_err)

    def apply_parameters(self, physics: Physics) -> None:
        for car, lag in (("lead", self.params.lead_lag), ("ego", self.params.ego_lag)):
            physics.model.actuator_dynprm[physics.model.actuator(f"{car}_throttle").id, 0] = lag

    def apply_action(self, action, physics: Physics) -> None:
        p = self.params
        if p.cut_in_time is not None and self.k == int(round(p.cut_in_time / self.task.episode.dt)):
            # the cutting-in car replaces the lead (its acceleration state carries over)
            physics.named.data.qpos["lead_slide"] = physics.ego_x() + p.cut_in_gap
            physics.named.data.qvel["lead_slide"] = physics.ego_v() + p.cut_in_speed
        self._v_err_before = self.v_err(physics)
        physics.named.data.ctrl["lead_throttle"] = float(lead_command(self.k * self.task.episode.dt, self.params))
        physics.named.data.ctrl["ego_throttle"] = action[0]

    def update(self, physics: Physics) -> None:
        self.int_v_err += self._v_err_before * self.task.episode.dt

    def state(self, physics: Physics) -> np.ndarray:
        a_lead = physics.lead_a()   # the filter actuator: d a/dt = (ctrl - a) / lag exactly
        j_lead = (float(physics.named.data.ctrl["lead_throttle"]) - a_lead) / self.params.lead_lag
        return np.array([self.int_v_err, physics.ego_v(), physics.ego_a(),
                         physics.gap(), physics.lead_v() - physics.ego_v(), a_lead, j_lead])

    def add_noise(self, physics: Physics) -> None:
        physics.set_act("ego", physics.ego_a() + self.params.noise_std * self.random.standard_normal())

    def extras(self, physics: Physics) -> dict[str, np.ndarray]:
        p = self.params
        return {"gap": np.float64(physics.gap()),
                "safe_gap": np.float64(safe_gap(physics.ego_v(), p.d_default, p.t_gap)),
                "lead_x": np.float64(physics.lead_x()), "ego_x": np.float64(physics.ego_x()),
                "v_lead": np.float64(physics.lead_v())}

    def get_task_state(self):
        return self.int_v_err

    def set_task_state(self, value) -> None:
        self.int_v_err = float(value)


def scene(task, params=None) -> CruiseScene:
    """The recording's road: both cars in the lead's frame (their size does not vary)."""
    return CruiseScene(CAR_HALF)
