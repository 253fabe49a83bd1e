"""The arms a tabletop scene can hold, by robot name, and what every arm gets the same way: its IK model,
its keyframes and its joint positions for a configuration.

`ARMS` maps the robot name (a dataset's `robot_type`, an env config's `robot`) to the function that adds
the arm to a spec: `(spec, parent, pos, prefix) -> ArmInfo`.
"""

from collections.abc import Callable

import mujoco
import numpy as np

from onevla.errors import ConfigError
from onevla.sim.robots.base import ArmInfo
from onevla.sim.robots.panda import add_panda
from onevla.sim.robots.widowx import add_widowx

ARMS: dict[str, Callable[..., ArmInfo]] = {"widowx": add_widowx, "franka": add_panda}


def check_robot(name: str) -> None:
    if name not in ARMS:
        raise ConfigError(f"robot must be one of {', '.join(ARMS)} (the arms); got {name!r}")


def add_arm(
    name: str, spec: mujoco.MjSpec, parent: mujoco.MjsBody, pos=(0, 0, 0), prefix: str = ""
) -> ArmInfo:
    """Add arm `name` to `spec` under `parent` at `pos`; return its names."""
    check_robot(name)
    return ARMS[name](spec, parent, pos=pos, prefix=prefix)


def robot_only_spec(name: str, prefix: str = "") -> tuple[mujoco.MjSpec, ArmInfo]:
    """A spec holding just arm `name`, base at the origin: the IK model (its world is the base frame)."""
    spec = mujoco.MjSpec()
    info = add_arm(name, spec, spec.worldbody, prefix=prefix)
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.timestep = 0.002
    return spec, info


def add_keyframes(spec: mujoco.MjSpec, info: ArmInfo) -> mujoco.MjModel:
    """Add the `home` (the arm's home configuration, fingers closed) and `ready` (the tabletop start, gripper
    open) keyframes, other bodies at their default poses, and compile."""
    model = spec.compile()
    for key, arm_q, gripper_cmd in (("home", info.home_arm_q, -1.0), ("ready", info.ready_arm_q, 1.0)):
        qpos = model.qpos0.copy()
        ctrl = np.zeros(model.nu)
        for joint, value in joint_positions(info, arm_q, gripper_cmd=gripper_cmd).items():
            qpos[model.joint(joint).qposadr[0]] = value
        for act, value in zip(info.arm_actuators, arm_q, strict=True):
            ctrl[model.actuator(act).id] = value
        ctrl[model.actuator(info.gripper_actuator).id] = info.finger_target(gripper_cmd)
        spec.add_key(name=key, qpos=qpos.tolist(), ctrl=ctrl.tolist())
    return spec.compile()


def joint_positions(info: ArmInfo, arm_q, gripper_cmd: float = 1.0) -> dict[str, float]:
    """Joint name -> position for arm configuration `arm_q`, fingers at the given gripper command (the right
    finger mirrors the left: every arm's fingers slide along +y, the right one over negative positions)."""
    q = dict(zip(info.arm_joints, arm_q, strict=True))
    f = info.finger_target(gripper_cmd)
    q[info.finger_joints[0]], q[info.finger_joints[1]] = f, -f
    return q
