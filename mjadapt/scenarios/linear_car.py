"""Linear car (paper §5): position, velocity and a lagged acceleration.

Training: the paper's discrete model x' = A x + B u + nu, nu ~ N([0, 0, 0.2],
e^-8 I), with the matrices exactly as printed (their first entry of B is ten
times the exact zero-order hold of a 0.5 s lag; we keep the paper's numbers).
Deployment: a MuJoCo cart on a rail whose actuator is a first-order filter
(time constant ``lag``) of the commanded acceleration; the paper's deployment
matrices are the zero-order hold of this system with lag 0.4 s.
"""

from __future__ import annotations

import numpy as np
from dm_control import mjcf

from mjadapt import lazy
from mjadapt.scenarios import base
from mjadapt.scenarios.base import zoh_matrices  # noqa: F401 - re-exported for tests and users
from mjadapt.scenarios.linear_car_params import (ACTION_NAMES, PAPER_A_TRAIN, PAPER_B_TRAIN,  # noqa: F401
                                                 SCHEDULABLE, STATE_NAMES, DeploymentParams,
                                                 ObjectiveParams, TrainingParams)  # - re-exported
from mjadapt.scenarios.linear_car_scene import LinearCarScene

torch = lazy.module("torch")  # the training model's only: a MuJoCo-only use (a model check) never imports it

#: Half length and half width (m) of the cart's box (mjcf/linear-car.xml chassis).
CART_HALF = (1.0, 0.5)
#: Every name of the MJCF the cart reads or rewrites (checked at the door: mjadapt.tasks.mjcf_check).
REQUIRED_MODEL_NAMES = {"body": ("car",), "joint": ("slide",), "geom": ("chassis",), "actuator": ("throttle",)}


def check_model(model) -> None:
    """The throttle is a first-order lag: an actuator with an activation."""
    base.require_activation(model, REQUIRED_MODEL_NAMES["actuator"])


class TrainingModel(base.TrainingModel):
    full_dim = 3
    noise_dim = 3

    def __init__(self, task, params: TrainingParams):
        super().__init__(task, params)
        self.A = torch.tensor(params.a_matrix, dtype=torch.float64).reshape(3, 3)
        self.B = torch.tensor(params.b_vector, dtype=torch.float64)
        self.mean = torch.tensor(params.noise_mean, dtype=torch.float64)

    def initial(self, batch, initial_state=None):
        s0 = torch.tensor(self.task.episode.initial_state, dtype=torch.float64)
        return s0.expand(batch, 3).clone() if initial_state is None else initial_state

    def step(self, full, action, k, noise):
        nxt = full @ self.A.T + action[:, :1] * self.B + self.mean
        return nxt if noise is None else nxt + self.params.noise_std * noise

    def observe(self, full):
        return full


def policy_cost(task, states: torch.Tensor, actions: torch.Tensor, extras) -> torch.Tensor:
    """Quadratic move-and-stop cost per rollout (batch,)."""
    obj = task.objective
    pos_err = states[:, 1:, 0] - obj.target
    vel = states[:, 1:, 1]
    running = obj.position_weight * pos_err ** 2 + obj.velocity_weight * vel ** 2
    running = running + obj.action_weight * actions[..., 0] ** 2
    terminal = obj.terminal_weight * (pos_err[:, -1] ** 2 + vel[:, -1] ** 2)
    return running.mean(dim=1) + terminal


def stage_cost(task, state, action, next_state, last: bool) -> float:
    """One step of :func:`policy_cost`: its running cost, plus the terminal cost on the last step."""
    obj = task.objective
    pos_err, vel = float(next_state[0]) - obj.target, float(next_state[1])
    cost = obj.position_weight * pos_err ** 2 + obj.velocity_weight * vel ** 2
    cost += obj.action_weight * float(np.asarray(action).ravel()[0]) ** 2
    return cost + (obj.terminal_weight * (pos_err ** 2 + vel ** 2) if last else 0.0)


def build_model(task, params: DeploymentParams) -> mjcf.RootElement:
    """The base MJCF with the variant's lag and mass written in."""
    root = mjcf.from_path(str(task.mjcf_path(params.mjcf)))
    root.option.timestep = params.physics_timestep
    root.find("geom", "chassis").mass = params.mass
    throttle = root.find("actuator", "throttle")
    throttle.dynprm = [params.lag]
    throttle.gainprm = [params.mass]
    low, high = task.episode.action_low[0], task.episode.action_high[0]
    throttle.ctrlrange = [low, high]
    return root


class Physics(base.Physics):
    def position(self) -> float:
        return float(self.named.data.qpos["slide"][0])

    def velocity(self) -> float:
        return float(self.named.data.qvel["slide"][0])

    def acceleration(self) -> float:
        return float(self.data.act[0])


def make_physics(task, params: DeploymentParams) -> Physics:
    root = build_model(task, params)
    return Physics.from_xml_string(root.to_xml_string(), assets=root.get_assets())


class DeploymentTask(base.DeploymentTask):
    step_dependent_controls = False   # ctrl is the action

    def reset_physics(self, physics: Physics) -> None:
        x, v, a = self.task.episode.initial_state
        physics.named.data.qpos["slide"] = x
        physics.named.data.qvel["slide"] = v
        physics.data.act[0] = a

    def apply_parameters(self, physics: Physics) -> None:
        physics.model.actuator_dynprm[physics.model.actuator("throttle").id, 0] = self.params.lag

    def apply_action(self, action, physics: Physics) -> None:
        physics.data.ctrl[0] = action[0]

    def state(self, physics: Physics) -> np.ndarray:
        return np.array([physics.position(), physics.velocity(), physics.acceleration()])

    def add_noise(self, physics: Physics) -> None:
        noise = self.params.noise_std * self.random.standard_normal(3)
        physics.named.data.qpos["slide"] += noise[0]
        physics.named.data.qvel["slide"] += noise[1]
        physics.data.act[0] += noise[2]


def scene(task, params=None) -> LinearCarScene:
    """The recording's rail: each method's cart in its own lane (its size does not vary)."""
    return LinearCarScene(CART_HALF)
