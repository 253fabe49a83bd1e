"""The Bridge-like tabletop scene: a table, the arm at its back edge, the task's objects, distractors,
lights and two cameras (third-person over the arm's shoulder, and one on the wrist).

Frames: the robot base sits at the world origin on the table top (z = 0), x pointing across the table.
The workspace centre is `WORKSPACE_CENTER` in front of the base.
"""

import mujoco
import numpy as np

from onevla.sim.bridge.objects import DISTRACTORS, OBJECTS, add_object
from onevla.sim.bridge.tasks.base import BridgeTask
from onevla.sim.contracts import CAM_THIRD_PERSON, CAM_WRIST
from onevla.sim.robots.base import ArmInfo
from onevla.sim.robots.widowx import add_widowx

WORKSPACE_CENTER = np.array([0.30, 0.0])  # [m] base frame
TABLE_HALF = (0.36, 0.45, 0.02)  # [m] table top half sizes
TABLE_CENTER_X = 0.28  # [m] the table's back edge is 0.08 m behind the base
TABLE_RGBA = (0.55, 0.42, 0.3, 1.0)
FLOOR_Z = -0.75  # [m]
PARK_Z = FLOOR_Z + 0.1  # [m] unused distractors rest on the floor under the table, out of view

THIRD_PERSON_POS = (-0.05, -0.38, 0.50)  # [m] above and to the right of the arm's shoulder
THIRD_PERSON_LOOKAT = (0.32, 0.0, 0.0)
THIRD_PERSON_FOVY = 45.0  # [deg] MuJoCo's camera fovy is always in degrees
WRIST_FOVY = 75.0  # [deg]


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
    task: BridgeTask, distractors: tuple[str, ...] = DISTRACTORS
) -> tuple[mujoco.MjSpec, ArmInfo]:
    """The scene of `task` as an MjSpec (compile it once per env; episodes only move and repaint things)."""
    spec = mujoco.MjSpec()
    spec.modelname = f"bridge_{task.name}"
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
        size=list(TABLE_HALF),
        pos=[TABLE_CENTER_X, 0, -TABLE_HALF[2]],
        rgba=list(TABLE_RGBA),
        friction=[1.0, 0.01, 0.001],
    )
    for sx in (-1, 1):
        for sy in (-1, 1):
            world.add_geom(
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=[0.02, 0.02, (-FLOOR_Z - 2 * TABLE_HALF[2]) / 2],
                pos=[
                    TABLE_CENTER_X + sx * (TABLE_HALF[0] - 0.03),
                    sy * (TABLE_HALF[1] - 0.03),
                    (FLOOR_Z - 2 * TABLE_HALF[2]) / 2,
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
        pos=list(THIRD_PERSON_POS),
        quat=list(look_at_quat(THIRD_PERSON_POS, THIRD_PERSON_LOOKAT)),
        fovy=THIRD_PERSON_FOVY,
    )

    arm = add_widowx(spec, world)
    gripper = spec.body(arm.gripper_body)
    # Behind the palm, above it, looking along the gripper's x axis and slightly toward the fingertips.
    gripper.add_camera(
        name=CAM_WRIST, pos=[0.03, 0, 0.055], xyaxes=[0, 1, 0, -0.34, 0, -0.94], fovy=WRIST_FOVY
    )

    for name in (task.source, task.target, *distractors):
        add_object(spec, OBJECTS[name], name)
    return spec, arm
