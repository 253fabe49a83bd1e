"""What the controller, the expert and the env need to know about an arm, whatever arm it is, and the parts
every arm's gripper is built of the same way."""

from dataclasses import dataclass

import mujoco
import numpy as np

# Finger pads win the contact parameters (priority): stiff contact (time constant 5 ms, 2.5 physics steps)
# so that light objects do not creep out of the grasp, which MuJoCo's default 20 ms allows.
PAD_CONTACT = {"friction": [1.5, 0.02, 0.002], "condim": 4, "priority": 1, "solref": [0.005, 1.0],
               "solimp": [0.95, 0.99, 0.001, 0.5, 2.0]}  # fmt: skip


@dataclass(frozen=True)
class ArmInfo:
    """Names and numbers of one arm as built into a scene (all names carry the scene's prefix)."""

    name: str  # e.g. "widowx"
    base_body: str  # the robot base frame: every action and state is expressed in it
    arm_joints: tuple[str, ...]  # revolute joints driven by IK, in chain order
    finger_joints: tuple[str, ...]  # slide joints of the gripper (coupled)
    arm_actuators: tuple[str, ...]  # position actuators, one per arm joint, same order
    gripper_actuator: str  # one position actuator for the coupled fingers
    tcp_site: str  # tool centre point between the fingertips
    gripper_body: str  # the body the fingers slide in (the wrist camera rides on it)
    finger_bodies: tuple[str, str]  # left and right finger bodies (a grasp touches both)
    home_arm_q: tuple[float, ...]  # [rad] home configuration of the arm joints
    ready_arm_q: tuple[float, ...]  # [rad] where tabletop episodes start: gripper down over the workspace
    finger_closed: float  # [m] finger joint position at gripper command -1
    finger_open: float  # [m] finger joint position at gripper command +1
    pad_inset: float  # [m] distance from a finger's joint origin to its pad's inner face
    velocity_limits: tuple[float, ...]  # [rad/s] per arm joint, used by the IK
    wrist_camera_pos: tuple[float, float, float]  # [m] the wrist camera in the gripper body's frame
    wrist_camera_xyaxes: tuple[float, ...]  # its image x and y axes in that frame (MuJoCo's `xyaxes`)

    def finger_target(self, gripper_cmd: float) -> float:
        """Map an absolute gripper command in [-1, 1] linearly to the finger range (-1 closed, +1 open)."""
        g = float(np.clip(gripper_cmd, -1.0, 1.0))
        return self.finger_closed + 0.5 * (g + 1.0) * (self.finger_open - self.finger_closed)

    def opening(self, finger_q: float) -> float:
        """Gap between the two pads' inner faces  [m] for a (left) finger joint position."""
        return 2.0 * (finger_q - self.pad_inset)


def add_finger_joint(
    finger: mujoco.MjsBody, name: str, sign: float, finger_range: tuple[float, float]
) -> None:
    """A finger's slide joint along its body's y axis: the left finger's (sign +1) over `finger_range`, the
    right one's (sign -1) over its mirror image, so both open toward their sides."""
    lo, hi = finger_range if sign > 0 else (-finger_range[1], -finger_range[0])
    finger.add_joint(
        name=name,
        type=mujoco.mjtJoint.mjJNT_SLIDE,
        axis=[0, 1, 0],
        range=[lo, hi],
        limited=mujoco.mjtLimited.mjLIMITED_TRUE,
        armature=0.01,
        damping=5.0,
    )


def add_coupled_gripper(
    spec: mujoco.MjSpec, prefix: str, left: str, right: str, finger_range: tuple[float, float], kp: float,
    force: float,
) -> None:  # fmt: skip
    """Couple the right finger joint to the left one (right = -left, an equality constraint) and drive the
    left one with one position actuator, `{prefix}gripper` (stiffness `kp` [N/m], force limit `force` [N])."""
    eq = spec.add_equality(name=f"{prefix}finger_coupling", type=mujoco.mjtEq.mjEQ_JOINT)
    eq.name1, eq.name2 = right, left
    eq.data[:5] = [0.0, -1.0, 0.0, 0.0, 0.0]  # right = -left
    eq.solref = [0.005, 1.0]
    grip = spec.add_actuator(name=f"{prefix}gripper", target=left, trntype=mujoco.mjtTrn.mjTRN_JOINT)
    grip.set_to_position(kp=kp, kv=20.0)
    grip.ctrlrange = list(finger_range)
    grip.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
    grip.forcerange = [-force, force]
    grip.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
