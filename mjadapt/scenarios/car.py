"""Car (paper §5): a kinematic car following a curving road.

Training: the paper's kinematic car, state [x, y, sin θ, cos θ], action the
steering angle φ, constant speed u, wheelbase ℓ:
ẋ = u cos θ, ẏ = u sin θ, θ̇ = (u/ℓ) tan φ (written by the paper on sin θ, cos θ).
One control step holds φ, so the curvature is constant over the step and the
step is integrated *exactly* on the arc: the heading turns by
a = (u dt / ℓ) tan φ and the rear-axle point moves by the chord
u dt · sinc(a/2) in the direction θ + a/2; (sin θ, cos θ) is rotated as a unit
vector (two half-angle rotations), so sin² + cos² = 1 is kept to rounding.
Process noise: Gaussian on x, y (m) and on the heading angle (rad, a rotation).

Deployment: a four-wheeled MuJoCo car (``mjcf/car.xml``): chassis on a free
joint, Ackermann-steered front wheels on stiff position servos, rear wheels
driven through an open differential by a velocity servo at u / r, sphere
tyres with Coulomb friction (condim 3) on a ground plane. The state is read at
the rear-axle midpoint (the kinematic model's reference point).

Objective: follow the road y_r(x) = A (1 − cos(2π x / L)) (a left then a right
then a left bend), penalising the lateral offset, the heading error to the road
tangent and the steering effort.

Speed command (task ``car2``): when the task's action names include
``"speed"``, that action is the speed u of the training model (the kinematic
car reads it per step) and the MuJoCo drive servo's target in deployment. The
deployment ``speed`` is then the speed the car reaches when commanded the
training speed: a command u drives at u · speed / training.speed (the 4.9 →
5.1 m/s shift becomes a drive gain of 5.1/4.9 an adapter can compensate). The
objective adds speed_weight · (u − reference_speed)².
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import mujoco
import numpy as np
from dm_control import mjcf

from mjadapt import lazy
from mjadapt.geometry import quat_yaw_wxyz, rotate_z
from mjadapt.scenarios import base
from mjadapt.scenarios.car_params import (ACTION_NAMES, HEADING_INDICES, PATH_INDICES,  # noqa: F401
                                          SCHEDULABLE, STATE_NAMES, DeploymentParams, ObjectiveParams,
                                          TrainingParams, _road, road_centerline, road_heading,
                                          safety_road)  # - the task-file contract, re-exported
from mjadapt.scenarios.car_scene import CarScene

torch = lazy.module("torch")  # the training model's only: a MuJoCo-only use (a model check) never imports it

SPIN_JOINTS = ("rear_left_spin", "rear_right_spin", "front_left_spin", "front_right_spin")
STEER_JOINTS = ("steer_left", "steer_right")
TYRES = ("rear_left_tyre", "rear_right_tyre", "front_left_tyre", "front_right_tyre")
#: Every name of the MJCF the car reads or rewrites (checked at the door: mjadapt.tasks.mjcf_check).
REQUIRED_MODEL_NAMES = {
    "body": ("chassis", "rear_left", "rear_right", "front_left_knuckle", "front_right_knuckle"),
    "joint": ("root",) + SPIN_JOINTS + STEER_JOINTS,
    "geom": ("body", "ground") + TYRES + tuple(t.replace("_tyre", "_rim") for t in TYRES),
    "site": ("rear_axle",),
    "actuator": STEER_JOINTS + ("drive",),
}


def check_model(model) -> None:
    """The chassis rides on a free joint (its qpos is position and quaternion)."""
    root = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "root")
    if int(model.jnt_type[root]) != int(mujoco.mjtJoint.mjJNT_FREE):
        raise ValueError("joint 'root' must be a free joint (the chassis pose)")


def speed_index(task) -> int | None:
    """Index of the speed command in the action, or None (steering only: constant speed)."""
    names = tuple(task.episode.action_names)
    return names.index("speed") if "speed" in names else None


# ---- road ---------------------------------------------------------------------------

def road_errors(objective: ObjectiveParams, states: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Lateral offset (m, first order: (y − y_r) cos ψ_r) and heading cost 2 − 2 cos(θ − ψ_r)."""
    x, y, s, c = states[..., 0], states[..., 1], states[..., 2], states[..., 3]
    yr, slope = _road(objective, x, torch)
    inv = torch.rsqrt(1.0 + slope ** 2)              # cos ψ_r; sin ψ_r = slope * inv
    lateral = (y - yr) * inv
    heading = 2.0 - 2.0 * (c * inv + s * slope * inv)
    return lateral, heading


def policy_cost(task, states: torch.Tensor, actions: torch.Tensor, extras) -> torch.Tensor:
    """Road-following cost per rollout (batch,): mean over the steps of the running cost."""
    obj = task.objective
    lateral, heading = road_errors(obj, states[:, 1:])
    phi = actions[..., 0]
    running = obj.lateral_weight * lateral ** 2 + obj.heading_weight * heading
    running = running + obj.steering_weight * phi ** 2
    iv = speed_index(task)
    if iv is not None:
        running = running + obj.speed_weight * (actions[..., iv] - obj.reference_speed) ** 2
    cost = running.mean(dim=1)
    if obj.steering_rate_weight > 0 and phi.shape[1] > 1:
        rate = (phi[:, 1:] - phi[:, :-1]) / task.episode.dt
        cost = cost + obj.steering_rate_weight * (rate ** 2).mean(dim=1)
    return cost


# ---- training model -----------------------------------------------------------------

class TrainingModel(base.TrainingModel):
    """Exact constant-curvature integration of the kinematic car (see the module doc).

    Over one step the heading turns by a = (u dt / ℓ) tan φ and the rear-axle
    point moves along the arc, i.e. by the chord u dt · sinc(a/2) in the
    direction θ + a/2. The heading is rotated as a unit vector (half-angle
    rotations), so sin² + cos² = 1 holds to rounding. ``initial`` projects
    (sin θ, cos θ) of perturbed initial states onto the unit circle.
    """

    full_dim = 4
    noise_dim = 3

    def __init__(self, task, params: TrainingParams):
        super().__init__(task, params)
        self.noise_scale = torch.tensor(params.noise_std, dtype=torch.float64)
        self.speed_index = speed_index(task)
        self.step_length = params.speed * self.dt
        self.turn_gain = self.step_length / params.wheelbase

    def initial(self, batch, initial_state=None):
        if initial_state is None:
            s0 = torch.tensor(self.task.episode.initial_state, dtype=torch.float64)
            initial_state = s0.expand(batch, 4)
        return _unit_heading(initial_state.to(torch.float64)).clone()

    def step(self, full, action, k, noise):
        x, y, s, c = full.unbind(-1)
        if self.speed_index is None:
            step_length, turn_gain = self.step_length, self.turn_gain
        else:  # commanded speed: the arc length and the turn both scale with u
            step_length = action[:, self.speed_index] * self.dt
            turn_gain = step_length / self.params.wheelbase
        half = (0.5 * turn_gain) * torch.tan(action[:, 0])        # half the heading change
        ch, sh = torch.cos(half), torch.sin(half)
        sm, cm = s * ch + c * sh, c * ch - s * sh                   # heading at mid-step
        chord = step_length * torch.sinc(half / math.pi)            # sin(h)/h, smooth at 0
        x, y = x + chord * cm, y + chord * sm
        if noise is not None:
            n = noise * self.noise_scale
            x, y = x + n[:, 0], y + n[:, 1]
            half = half + n[:, 2]                                  # heading noise: extra turn
            ch, sh = torch.cos(half), torch.sin(half)
        return torch.stack([x, y, sm * ch + cm * sh, cm * ch - sm * sh], dim=-1)

    def observe(self, full):
        return full


def _unit_heading(full: torch.Tensor) -> torch.Tensor:
    """Project (sin θ, cos θ) back onto the unit circle (perturbed initial states)."""
    norm = torch.sqrt(full[..., 2] ** 2 + full[..., 3] ** 2).clamp_min(1e-12)
    return torch.cat([full[..., :2], full[..., 2:4] / norm[..., None]], dim=-1)


# ---- MuJoCo model -------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class ChassisGeometry:
    """Where the car's parts sit in the chassis body's frame (origin: the rear-axle midpoint at
    axle height, x forward, y left), metres: the MJCF builder and the drawing both use it."""

    wheelbase: float
    track: float
    wheel_radius: float
    half_sizes: np.ndarray      # body box half sizes (x, y, z)
    offset: np.ndarray          # body box centre
    wheels: np.ndarray          # (4, 3) wheel centres: rear left, rear right, front left, front right
    wheel_half: np.ndarray      # a wheel drawn as a box: radius, rim half width, radius


#: Body length beyond each axle (m), and the rims' half width (m).
CHASSIS_OVERHANG = 0.8
RIM_HALF_WIDTH = 0.1


def chassis_geometry(wheelbase: float, track: float, wheel_radius: float) -> ChassisGeometry:
    """The body box and wheel positions of a car of this wheelbase, track and wheel radius."""
    L, half, r = float(wheelbase), float(track) / 2, float(wheel_radius)
    return ChassisGeometry(
        wheelbase=L, track=float(track), wheel_radius=r,
        half_sizes=np.array([L / 2 + CHASSIS_OVERHANG, max(half - 0.05, 0.2), 0.25]),
        offset=np.array([L / 2, 0.0, r]),
        wheels=np.array([[0.0, half, 0.0], [0.0, -half, 0.0], [L, half, 0.0], [L, -half, 0.0]]),
        wheel_half=np.array([r, RIM_HALF_WIDTH, r]))


def build_model(task, params: DeploymentParams) -> mjcf.RootElement:
    """The base MJCF with the variant's geometry, masses, friction and gains written in."""
    root = mjcf.from_path(str(task.mjcf_path(params.mjcf)))
    root.option.timestep = params.physics_timestep
    geo = chassis_geometry(params.wheelbase, params.track, params.wheel_radius)
    r = geo.wheel_radius

    chassis = root.find("body", "chassis")
    chassis.pos = [0.0, 0.0, r]
    body = root.find("geom", "body")
    body.pos = geo.offset.tolist()
    body.size = geo.half_sizes.tolist()
    body.mass = params.chassis_mass

    for name, pos in zip(("rear_left", "rear_right", "front_left_knuckle", "front_right_knuckle"), geo.wheels):
        root.find("body", name).pos = pos.tolist()
    for name in ("rear_left", "rear_right", "front_left", "front_right"):
        tyre = root.find("geom", f"{name}_tyre")
        tyre.size = [r]
        tyre.mass = params.wheel_mass
        tyre.friction = [params.friction, 0.005, 0.0001]
        root.find("geom", f"{name}_rim").size = geo.wheel_half[:2].tolist()
    root.find("geom", "ground").friction = [params.friction, 0.005, 0.0001]

    for name in STEER_JOINTS:
        servo = root.find("actuator", name)
        servo.kp = params.steer_kp
        servo.dampratio = params.steer_dampratio
    root.find("actuator", "drive").kv = params.drive_kv
    if params.steer_rate_limit > 0:
        _slew_limited_steering(root, params)
    return root


def _slew_limited_steering(root: mjcf.RootElement, params: DeploymentParams) -> None:
    """Replace the steering position servos by servos whose target is an activation that
    integrates a rate command clamped by MuJoCo to +-steer_rate_limit (ctrlrange): the
    same kp and damping ratio, the target now slews at most limit x dt per control step.
    The task writes the rate that reaches the Ackermann angle in one control step
    (DeploymentTask._write_controls); the physics clamps it."""
    for i, name in enumerate(STEER_JOINTS):
        old = root.find("actuator", name)
        lo, hi = old.ctrlrange
        old.remove()
        r = params.steer_rate_limit
        root.actuator.insert("general", i, name=name, joint=name, dyntype="integrator", actearly=True,
                             gainprm=[params.steer_kp], biastype="affine",
                             biasprm=[0.0, -params.steer_kp, params.steer_dampratio],
                             actlimited=True, actrange=[lo, hi], ctrllimited=True, ctrlrange=[-r, r])


class Physics(base.Physics):
    """Named accessors of the car's state."""

    def rear_axle_xy(self) -> np.ndarray:
        return self.named.data.site_xpos["rear_axle"][:2].copy()

    def heading_vector(self) -> np.ndarray:
        """(sin θ, cos θ) of the chassis yaw (its forward axis projected on the ground)."""
        fwd = self.named.data.xmat["chassis"].reshape(3, 3)[:, 0]
        norm = math.hypot(fwd[0], fwd[1])
        return np.array([fwd[1] / norm, fwd[0] / norm])

    def heading(self) -> float:
        s, c = self.heading_vector()
        return math.atan2(s, c)

    def speed(self) -> float:
        """Horizontal speed of the rear-axle point (m/s)."""
        vel = np.zeros(6)
        mujoco.mj_objectVelocity(self.model.ptr, self.data.ptr, mujoco.mjtObj.mjOBJ_SITE,
                                 self.model.site("rear_axle").id, vel, 0)
        return float(np.hypot(vel[3], vel[4]))

    def steering_angles(self) -> np.ndarray:
        return np.array([self.named.data.qpos[j][0] for j in STEER_JOINTS])

    def chassis_pose(self) -> np.ndarray:
        """[px, py, pz, qw, qx, qy, qz] of the chassis body."""
        return np.concatenate([self.named.data.xpos["chassis"], self.named.data.xquat["chassis"]])


def make_physics(task, params: DeploymentParams) -> Physics:
    root = build_model(task, params)
    return Physics.from_xml_string(root.to_xml_string(), assets=root.get_assets())


def ackermann(phi, wheelbase: float, track: float):
    """Left and right front-wheel angles for the bicycle steering angle ``phi`` (a float, or an
    array: then two arrays).

    Both wheel axes meet the rear-axle line at the turning centre, at distance
    R = ℓ / tan φ from the rear-axle midpoint: tan δ = ℓ tan φ / (ℓ ∓ (t/2) tan φ).
    Element by element with :mod:`math`: numpy's SIMD tan/arctan differ from libm in the
    last bit, and the steering servos' targets must stay what they were.
    """
    if np.ndim(phi) == 0:
        return _ackermann(float(phi), wheelbase, track)
    left, right = np.vectorize(_ackermann, otypes=(float, float))(np.asarray(phi, dtype=float), wheelbase, track)
    return left, right


def _ackermann(phi: float, wheelbase: float, track: float) -> tuple[float, float]:
    t = math.tan(phi)
    half = track / 2
    return (math.atan(wheelbase * t / (wheelbase - half * t)),
            math.atan(wheelbase * t / (wheelbase + half * t)))


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a ⊗ b, wxyz, by MuJoCo itself: the physics state is built with it (bit for bit)."""
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, a, b)
    return out


#: The dataclass defaults: the car drawn when no variant is given (only its geometry is read).
_DEFAULT_DEPLOYMENT = DeploymentParams(mjcf="car.xml")


def scene(task, params: DeploymentParams | None = None) -> CarScene:
    """The recording's car: this variant's chassis (``params``; None: the default car)."""
    p = params if params is not None else _DEFAULT_DEPLOYMENT
    geo = chassis_geometry(p.wheelbase, p.track, p.wheel_radius)
    return CarScene(geo, functools.partial(ackermann, wheelbase=geo.wheelbase, track=geo.track))


class DeploymentTask(base.DeploymentTask):
    """Start settled and rolling straight at the target speed; steer by Ackermann angles.

    The settled rolling state (ride height, pitch/roll, wheel spin, chassis
    velocity in the heading frame) is found once per model by driving straight
    for ``SETTLE_S`` seconds; each reset moves/rotates it to the initial state.
    The ground is flat and level, so this is an exact symmetry of the physics.
    """

    SETTLE_S = 1.5
    # the servo targets are a function of the action alone, unless the steering rack slews
    # (targets from the servos' state) or a schedule changes the speed mid-episode (__init__)
    step_dependent_controls = False

    def __init__(self, task, params: DeploymentParams, seed: int = 0):
        super().__init__(task, params, seed=seed)
        self.step_dependent_controls = params.steer_rate_limit > 0 or bool(params.schedule)
        self._settled: dict | None = None
        self._settled_key = None

    # -- settling -------------------------------------------------------------------
    def _wheel_rate(self, commanded: float | None = None) -> float:
        """Drive servo target (rad/s): the deployment speed, or the command times its gain."""
        speed = self.params.speed
        if commanded is not None:
            speed = commanded * self.params.speed / self.task.training.speed
        return speed / self.params.wheel_radius

    def _settle(self, physics: Physics) -> dict:
        p = self.params
        m, d = physics.model.ptr, physics.data.ptr
        mujoco.mj_resetData(m, d)
        physics.named.data.qpos["root"][:3] = [0.0, 0.0, p.wheel_radius]
        physics.named.data.qpos["root"][3:] = [1.0, 0.0, 0.0, 0.0]
        physics.named.data.qvel["root"][:3] = [p.speed, 0.0, 0.0]
        for j in SPIN_JOINTS:
            physics.named.data.qvel[j] = self._wheel_rate()
        self._write_controls(physics, 0.0)
        for _ in range(int(round(self.SETTLE_S / physics.model.opt.timestep))):
            mujoco.mj_step(m, d)
        root_q = physics.named.data.qpos["root"].copy()
        yaw = physics.heading()
        return {
            "z": float(root_q[2]),
            "tilt": _quat_mul(quat_yaw_wxyz(-yaw), root_q[3:]),            # pitch/roll, yaw removed
            "lin_vel": rotate_z(physics.named.data.qvel["root"][:3].copy(), -yaw),
            "ang_vel": physics.named.data.qvel["root"][3:].copy(),      # body frame: yaw-free
            "qpos": {j: float(physics.named.data.qpos[j][0]) for j in SPIN_JOINTS + STEER_JOINTS},
            "qvel": {j: float(physics.named.data.qvel[j][0]) for j in SPIN_JOINTS + STEER_JOINTS},
            "act": physics.data.act.copy(),
        }

    def settled(self, physics: Physics) -> dict:
        key = (id(physics), float(physics.model.opt.timestep))
        if self._settled is None or self._settled_key != key:
            self._settled, self._settled_key = self._settle(physics), key
        return self._settled

    # -- hooks ------------------------------------------------------------------------
    def reset_physics(self, physics: Physics) -> None:
        st = self.settled(physics)
        mujoco.mj_resetData(physics.model.ptr, physics.data.ptr)
        x, y, s, c = self.task.episode.initial_state
        theta = math.atan2(s, c)
        physics.named.data.qpos["root"][:3] = [x, y, st["z"]]
        physics.named.data.qpos["root"][3:] = _quat_mul(quat_yaw_wxyz(theta), st["tilt"])
        physics.named.data.qvel["root"][:3] = rotate_z(st["lin_vel"], theta)
        physics.named.data.qvel["root"][3:] = st["ang_vel"]
        for j in SPIN_JOINTS + STEER_JOINTS:
            physics.named.data.qpos[j] = st["qpos"][j]
            physics.named.data.qvel[j] = st["qvel"][j]
        physics.data.act[:] = st["act"]
        self._write_controls(physics, 0.0)

    def _write_controls(self, physics: Physics, phi: float, speed: float | None = None) -> None:
        left, right = ackermann(phi, self.params.wheelbase, self.params.track)
        ctrl, (i_left, i_right, i_drive) = physics.data.ctrl, self._control_ids(physics)
        if self.params.steer_rate_limit > 0:   # rate-driven targets: the rate that gets there this step
            dt, model = self.task.episode.dt, physics.model
            for i, angle in ((i_left, left), (i_right, right)):
                target = physics.data.act[model.actuator_actadr[i]]
                ctrl[i] = (angle - target) / dt
        else:
            ctrl[i_left], ctrl[i_right] = left, right
        ctrl[i_drive] = self._wheel_rate(speed)

    def _control_ids(self, physics: Physics) -> tuple[int, int, int]:
        """Actuator indices of the two steering servos and the drive, looked up once per model:
        named indexing costs more than the rest of a control write (the oracle writes
        controls for every candidate and step, :mod:`mjadapt.rollout`)."""
        model = physics.model.ptr
        if getattr(self, "_ids_model", None) is not model:
            self._ids = tuple(model.actuator(name).id for name in ("steer_left", "steer_right", "drive"))
            self._ids_model = model
        return self._ids

    def apply_action(self, action, physics: Physics) -> None:
        iv = speed_index(self.task)
        self._write_controls(physics, float(action[0]), None if iv is None else float(action[iv]))

    def state(self, physics: Physics) -> np.ndarray:
        return np.concatenate([physics.rear_axle_xy(), physics.heading_vector()])

    def add_noise(self, physics: Physics) -> None:
        """Shift the car by (dx, dy) and turn it (pose and velocity) about the rear axle by dθ."""
        if self.params.noise_std == 0:
            return
        dx, dy, dth = self.params.noise_std * self.random.standard_normal(3)
        root_q = physics.named.data.qpos["root"]
        root_v = physics.named.data.qvel["root"]
        root_q[0] += dx          # the chassis origin is the rear-axle site: turning about it
        root_q[1] += dy          # leaves it in place
        root_q[3:] = _quat_mul(quat_yaw_wxyz(dth), root_q[3:].copy())
        root_v[:3] = rotate_z(root_v[:3].copy(), dth)   # angular velocity is in the body frame

    def extras(self, physics: Physics) -> dict[str, np.ndarray]:
        return {"body_pose": physics.chassis_pose()}
