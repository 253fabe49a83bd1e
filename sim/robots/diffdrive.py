"""The differential-drive base (our own: there is no standard model) and its wheel-level command controller.

Numbers: a round chassis 0.35 m across, two driven wheels of radius
0.05 m, 0.30 m apart, on a lateral axle through the chassis centre, velocity actuators on the wheels;
two frictionless ball casters (front and back) carry the rest of the weight. Top speed 0.5 m/s and
1.5 rad/s; a mast to an egocentric RGB camera 1.25 m above the floor, looking straight ahead with a
90 degree field of view (the OneVLA release's VLN-CE setting). Total mass about 7 kg.

Collisions are the real contacts of the chassis cylinder: it meets walls and furniture with low friction, so
at a grazing angle the wall's reaction pushes the base sideways, the wheels skid, and it slides along;
head-on the reaction is along the wheels and the base stops (close to VLN-CE's sliding rule).

Frames: base x forward, y left, z up; the free joint's origin is the chassis centre at axle height.
"""

import math
from dataclasses import dataclass

import mujoco

from onevla.sim import contracts as C

CHASSIS_RADIUS = 0.175  # [m]
CHASSIS_HALF_HEIGHT = 0.06  # [m]
WHEEL_RADIUS = 0.05  # [m]
WHEEL_HALF_WIDTH = 0.015  # [m]
WHEEL_SEPARATION = 0.30  # [m] between the wheel contact points
CASTER_RADIUS = 0.02  # [m]
CAMERA_HEIGHT = 1.25  # [m] above the floor
CAMERA_FOVY = 90.0  # [deg] MuJoCo's vertical field of view; square images: 90 degrees horizontally too
MAX_SPEED = 0.5  # [m/s]
MAX_YAW_RATE = 1.5  # [rad/s]
MAX_WHEEL_SPEED = (MAX_SPEED + MAX_YAW_RATE * WHEEL_SEPARATION / 2) / WHEEL_RADIUS  # [rad/s]
WHEEL_KV = 1.0  # [N m s/rad] velocity servo gain
WHEEL_TORQUE = 1.5  # [N m] limit per wheel
CHASSIS_MASS = 6.0  # [kg]
WHEEL_MASS = 0.3  # [kg]
TRACTION_MARGIN = 0.05  # [m/s] most the commanded speed exceeds the measured one (see CommandController)
HOLD_GAIN = 4.0  # [1/s] proportional gain holding a reached goal while the base settles
BASE_BODY = "base"
WHEELS = ("left_wheel", "right_wheel")  # joint and actuator names


def add_base(spec: mujoco.MjSpec) -> None:
    """Add the base at the world origin (a free body) with its wheels, casters, mast and camera."""
    z = WHEEL_RADIUS
    base = spec.worldbody.add_body(name=BASE_BODY, pos=[0, 0, z])
    base.add_freejoint(name="base_free")
    robot_rgba = [0.85, 0.85, 0.88, 1]
    base.add_geom(
        name="chassis",
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[CHASSIS_RADIUS, CHASSIS_HALF_HEIGHT, 0],
        pos=[0, 0, 0.055],
        mass=CHASSIS_MASS,
        rgba=robot_rgba,
        condim=1,  # frictionless against walls and furniture (priority 1: its condim wins)
        priority=1,
    )
    for sx in (1, -1):  # frictionless ball casters: priority 1 makes their condim 1 win over the floor's
        base.add_geom(
            name=f"caster_{'front' if sx > 0 else 'back'}",
            type=mujoco.mjtGeom.mjGEOM_SPHERE,
            size=[CASTER_RADIUS, 0, 0],
            pos=[sx * 0.13, 0, CASTER_RADIUS - z],
            mass=0.05,
            condim=1,
            priority=1,
            rgba=[0.2, 0.2, 0.2, 1],
        )
    # Mast and head: seen in no camera of ours, visual only (the chassis is the collision body).
    base.add_geom(
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[0.025, (CAMERA_HEIGHT - 0.15 - z) / 2, 0],
        pos=[-0.05, 0, (CAMERA_HEIGHT + 0.15) / 2 - z],
        contype=0,
        conaffinity=0,
        mass=0.3,
        rgba=robot_rgba,
    )
    base.add_geom(
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[0.04, 0.06, 0.04],
        pos=[0.0, 0, CAMERA_HEIGHT - z],
        contype=0,
        conaffinity=0,
        mass=0.2,
        rgba=[0.2, 0.2, 0.25, 1],
    )
    # The camera looks along base +x (MuJoCo cameras look along their -z, with +y up).
    base.add_camera(
        name=C.CAM_EGO, pos=[0.045, 0, CAMERA_HEIGHT - z], xyaxes=[0, -1, 0, 0, 0, 1], fovy=CAMERA_FOVY
    )
    for name, sy in zip(WHEELS, (1, -1), strict=True):
        wheel = base.add_body(name=name, pos=[0, sy * WHEEL_SEPARATION / 2, 0])
        wheel.add_joint(
            name=name, type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 1, 0], damping=0.01, armature=0.002
        )
        wheel.add_geom(
            type=mujoco.mjtGeom.mjGEOM_CYLINDER,
            size=[WHEEL_RADIUS, WHEEL_HALF_WIDTH, 0],
            quat=[math.cos(math.pi / 4), math.sin(math.pi / 4), 0, 0],
            mass=WHEEL_MASS,
            friction=[1.2, 0.01, 0.0001],
            rgba=[0.1, 0.1, 0.1, 1],
        )
        act = spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_velocity(kv=WHEEL_KV)
        act.ctrllimited = True
        act.ctrlrange = [-MAX_WHEEL_SPEED, MAX_WHEEL_SPEED]
        act.forcelimited = True
        act.forcerange = [-WHEEL_TORQUE, WHEEL_TORQUE]


def yaw_of(quat) -> float:
    """Heading [rad] of a (w, x, y, z) quaternion about world z."""
    w, x, y, z = quat
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def wrap(angle: float) -> float:
    """`angle` wrapped to [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(frozen=True)
class CommandConfig:
    """The discrete commands (FORWARD, TURN, STOP) and how the wheel-level controller executes them."""

    forward: float = 0.25  # [m] FORWARD distance
    turn_deg: float = 15.0  # [deg] TURN_LEFT / TURN_RIGHT angle (30 as the OneVLA release's option)
    accel: float = 1.5  # [m/s^2] linear acceleration and braking of the speed profile
    yaw_accel: float = 6.0  # [rad/s^2]
    pos_tol: float = 0.003  # [m] FORWARD reached within this
    yaw_tol: float = math.radians(0.3)  # [rad] TURN reached within this
    stall_window: float = 0.4  # [s] a command that gains less than `stall_progress` over this has stalled
    stall_progress: float = 0.004  # [m] (or rad for turns, scaled by the chassis radius)
    timeout: float = 3.0  # [s] longest a command runs

    def __post_init__(self):
        from onevla.errors import ConfigError

        if self.turn_deg not in (15.0, 30.0):
            raise ConfigError(
                f"turn_deg must be 15 or 30 (VLN-CE and the OneVLA release); got {self.turn_deg}"
            )
        for name in ("forward", "accel", "yaw_accel", "pos_tol", "yaw_tol", "stall_window", "timeout"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"CommandConfig.{name} must be positive; got {getattr(self, name)}")


class CommandController:
    """Executes one discrete command on the dynamics: a trapezoid-like speed profile toward the command's
    goal (distance along the start heading, or yaw), converted to wheel speeds for the velocity servos.

    `start(command, pose)`, then `update(pose, dt) -> (left, right) wheel speeds [rad/s]` until `done`;
    `stalled` tells whether the command ended because progress stopped (an obstacle) rather than arrival.
    Plain floats (no numpy) keep a control update at a few microseconds.
    """

    def __init__(self, config: CommandConfig = CommandConfig()):
        self.config = config
        self.turn = math.radians(config.turn_deg)
        self.command = C.NAV_STOP_INDEX
        self.done, self.stalled = True, False

    def start(self, command: int, x: float, y: float, yaw: float) -> None:
        self.command = command
        self.x0, self.y0, self.yaw0 = x, y, yaw
        self.hx, self.hy = math.cos(yaw), math.sin(yaw)
        sign = {C.NAV_TURN_LEFT_INDEX: 1.0, C.NAV_TURN_RIGHT_INDEX: -1.0}.get(command, 0.0)
        self.yaw_goal = yaw + sign * self.turn
        self.t = 0.0
        self.v = self.w = 0.0  # [m/s], [rad/s] the profile's current commands
        self.best = 0.0  # best progress so far [m] (turns: rad * chassis radius)
        self.best_t = 0.0
        self.done = command == C.NAV_STOP_INDEX
        self.stalled = False

    def update(self, x: float, y: float, yaw: float, dt: float, speed: float = 0.0) -> tuple[float, float]:
        """Wheel speeds for the pose now; `speed` [m/s] is the measured forward speed of the base."""
        cfg = self.config
        self.t += dt
        heading_err = wrap(self.yaw_goal - yaw)
        if self.command == C.NAV_FORWARD_INDEX:
            along = (x - self.x0) * self.hx + (y - self.y0) * self.hy
            err = cfg.forward - along
            progress = along
            reached = abs(err) < cfg.pos_tol
            v_goal = math.copysign(min(MAX_SPEED, math.sqrt(2.0 * cfg.accel * abs(err))), err)
            w_goal = max(-MAX_YAW_RATE, min(MAX_YAW_RATE, 4.0 * heading_err))
        else:
            err = heading_err
            progress = (self.turn - abs(err)) * CHASSIS_RADIUS
            reached = abs(err) < cfg.yaw_tol
            v_goal = 0.0
            w_goal = math.copysign(min(MAX_YAW_RATE, math.sqrt(2.0 * cfg.yaw_accel * abs(err))), err)
        # Acceleration limits on the profile (the servos follow it; the contacts decide what happens).
        dv, dw = cfg.accel * dt, cfg.yaw_accel * dt
        self.v = max(self.v - dv, min(self.v + dv, v_goal))
        self.w = max(self.w - dw, min(self.w + dw, w_goal))
        # Traction control: never ask the wheels for much more speed than the base has. Against an obstacle
        # the servos would otherwise saturate both wheels and lose the differential that holds the heading,
        # and the base would swing round into the wall instead of sliding along it.
        self.v = max(speed - TRACTION_MARGIN, min(speed + TRACTION_MARGIN, self.v))
        if progress > self.best + cfg.stall_progress:
            self.best, self.best_t = progress, self.t
        if reached:
            self.done = True
        elif self.t - self.best_t > cfg.stall_window or self.t > cfg.timeout:
            self.done = self.stalled = True
        if self.done:
            self.v = self.w = 0.0
        half = self.w * WHEEL_SEPARATION / 2
        return (self.v - half) / WHEEL_RADIUS, (self.v + half) / WHEEL_RADIUS

    def hold(self, x: float, y: float, yaw: float) -> tuple[float, float]:
        """Wheel speeds that hold a reached command's goal while the base comes to rest (the contacts'
        compliance would otherwise let it spring back a fraction of a degree); zero after a stall."""
        if self.stalled or self.command == C.NAV_STOP_INDEX:
            return 0.0, 0.0
        w = HOLD_GAIN * wrap(self.yaw_goal - yaw)
        v = 0.0
        if self.command == C.NAV_FORWARD_INDEX:
            v = HOLD_GAIN * (self.config.forward - ((x - self.x0) * self.hx + (y - self.y0) * self.hy))
        half = w * WHEEL_SEPARATION / 2
        return (v - half) / WHEEL_RADIUS, (v + half) / WHEEL_RADIUS
