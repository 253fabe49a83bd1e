"""The Bridge-like tabletop scene: a table, the arm at its back edge, the task's objects, distractors,
lights and two cameras (third-person over the arm's shoulder, and one on the wrist).

Frames: the robot base sits at the world origin on the table top (z = 0), x pointing across the table.
Each arm has its mount (`MOUNTS`): its layouts' workspace in front of its base, the table under it and the
third-person camera. The WidowX's is Bridge's; the Franka's puts the workspace 0.5 m in front of its base
(within its 0.85 m reach, gripper pointing down), 1.3 times larger for its wider hand, on a larger table,
and its camera on the same side as the WidowX's, 0.1 m further out to the right, to see the larger arm
and the workspace.
"""

from dataclasses import dataclass

import mujoco
import numpy as np

from onevla.sim.bridge.layouts import Workspace
from onevla.sim.bridge.objects import DISTRACTORS, OBJECTS, add_object
from onevla.sim.bridge.tasks.base import BridgeTask
from onevla.sim.contracts import CAM_THIRD_PERSON, CAM_WRIST
from onevla.sim.robots.arms import add_arm, check_robot
from onevla.sim.robots.base import ArmInfo
from onevla.sim.robots.panda import HAND_HALF

TABLE_RGBA = (0.55, 0.42, 0.3, 1.0)
FLOOR_Z = -0.75  # [m]
PARK_Z = FLOOR_Z + 0.1  # [m] unused distractors rest on the floor under the table, out of view
THIRD_PERSON_FOVY = 45.0  # [deg] MuJoCo's camera fovy is always in degrees
WRIST_FOVY = 75.0  # [deg]
HAND_MARGIN = 0.01  # [m] kept between the Franka hand's footprint at a grasp and any other object


@dataclass(frozen=True)
class Mount:
    """Where one arm's workspace, table and third-person camera are, in its base frame  [m]."""

    workspace: Workspace  # where the layouts are drawn (sim/bridge/layouts.py)
    table_half: tuple[float, float, float]  # table top half sizes
    table_center_x: float
    third_person_pos: tuple[float, float, float]
    third_person_lookat: tuple[float, float, float]


MOUNTS = {
    # The table's back edge 0.08 m behind the base; the camera above and to the right of the shoulder.
    "widowx": Mount(Workspace((0.30, 0.0)), (0.36, 0.45, 0.02), 0.28, (-0.05, -0.38, 0.50), (0.32, 0.0, 0.0)),
    "franka": Mount(
        Workspace((0.50, 0.0), 1.3, hand_half=(HAND_HALF[1] + HAND_MARGIN, HAND_HALF[0] + HAND_MARGIN)),
        (0.50, 0.60, 0.02),
        0.42,
        (0.15, -0.45, 0.50),
        (0.50, 0.0, 0.0),
    ),
}


def mount(robot: str) -> Mount:
    check_robot(robot)
    return MOUNTS[robot]


def look_at_quat(pos, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Quaternion (w, x, y, z) of a MuJoCo camera at `pos` looking at `target` (cameras look along -z)."""
    forward = np.asarray(target, float) - np.asarray(pos, float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    cam_up = np.cross(right, forward)
    R = np.stack([right, cam_up, -forward], axis=1)
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, R.flatten())
    return q


def build_scene(
    task: BridgeTask, distractors: tuple[str, ...] = DISTRACTORS, robot: str = "widowx"
) -> tuple[mujoco.MjSpec, ArmInfo]:
    """The scene of `task` with arm `robot` as an MjSpec (compile it once per env; episodes only move and
    repaint things)."""
    place = mount(robot)
    table_half, table_x = place.table_half, place.table_center_x
    spec = mujoco.MjSpec()
    spec.modelname = f"bridge_{robot}_{task.name}"
    spec.compiler.degree = False
    spec.option.timestep = 0.002  # [s] 500 Hz physics
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 10.0  # stiff tangential contact: grasped objects do not creep out of the fingers
    # Software GL: shadows and multisampling are 40x the cost of a frame.
    spec.visual.quality.shadowsize = 0
    spec.visual.quality.offsamples = 0
    spec.visual.headlight.ambient = [0.35, 0.35, 0.35]
    spec.visual.headlight.diffuse = [0.4, 0.4, 0.4]
    spec.visual.global_.offwidth = 640
    spec.visual.global_.offheight = 640

    spec.add_texture(
        name="sky",
        type=mujoco.mjtTexture.mjTEXTURE_SKYBOX,
        builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
        rgb1=[0.75, 0.78, 0.8],
        rgb2=[0.45, 0.47, 0.5],
        width=64,
        height=64,
    )
    world = spec.worldbody
    world.add_geom(
        name="floor",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[3, 3, 0.1],
        pos=[0, 0, FLOOR_Z],
        rgba=[0.5, 0.48, 0.45, 1],
    )
    world.add_geom(
        name="table",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=list(table_half),
        pos=[table_x, 0, -table_half[2]],
        rgba=list(TABLE_RGBA),
        friction=[1.0, 0.01, 0.001],
    )
    for sx in (-1, 1):
        for sy in (-1, 1):
            world.add_geom(
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=[0.02, 0.02, (-FLOOR_Z - 2 * table_half[2]) / 2],
                pos=[
                    table_x + sx * (table_half[0] - 0.03),
                    sy * (table_half[1] - 0.03),
                    (FLOOR_Z - 2 * table_half[2]) / 2,
                ],
                rgba=list(TABLE_RGBA),
                contype=0,
                conaffinity=0,
            )
    world.add_light(
        name="key", pos=[0.3, -0.3, 1.2], dir=[0, 0.3, -1], diffuse=[0.6, 0.6, 0.6], castshadow=False
    )
    world.add_light(
        name="fill", pos=[-0.3, 0.5, 1.0], dir=[0.5, -0.5, -1], diffuse=[0.25, 0.25, 0.25], castshadow=False
    )
    world.add_camera(
        name=CAM_THIRD_PERSON,
        pos=list(place.third_person_pos),
        quat=list(look_at_quat(place.third_person_pos, place.third_person_lookat)),
        fovy=THIRD_PERSON_FOVY,
    )

    arm = add_arm(robot, spec, world)
    spec.body(arm.gripper_body).add_camera(
        name=CAM_WRIST, pos=list(arm.wrist_camera_pos), xyaxes=list(arm.wrist_camera_xyaxes), fovy=WRIST_FOVY
    )

    for name in (task.source, task.target, *distractors):
        add_object(spec, OBJECTS[name], name)
    return spec, arm
