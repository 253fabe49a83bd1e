"""What the controller, the expert and the env need to know about an arm, whatever arm it is."""

from dataclasses import dataclass

import numpy as np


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
