"""End-effector delta control through mink differential IK.

SimplerEnv's `arm_pd_ee_target_delta_pose_align2` convention: each action's translation is added in
base-frame axes and its rotation applied in base-frame axes about the end-effector origin, both onto the
previous *target* pose (`p_tgt += d`, `R_tgt = R(droll, dpitch, dyaw) @ R_tgt`, R extrinsic x-y-z). Each
control step solves IK on a robot-only model (its world frame is the robot base frame) starting from the
previous joint command, and writes joint position targets. A solve that reaches the target within
tolerance, or at least brings the tool closer ("ik_partial"), is taken; one that does not (an unreachable
target) or has no solution (an infeasible QP) holds the previous command and flags the step.

Where this deviates from ManiSkill's controller behind that mode (docs/protocols.md lists them all):
- The target is clamped to stay within CLAMP_RADIUS and CLAMP_ANGLE of the measured tool pose; ManiSkill
  accumulates `use_target` deltas without bound. Why: while the arm is blocked (pressed on the table or an
  object, or at the edge of its reach) an unbounded target runs away, and the arm, once free, lunges at it;
  with the clamp the target stays within 4 cm and 0.5 rad of the arm. The scripted expert does not show
  it: its targets never lead that far (its 4 x 24 benchmark episodes succeed with the clamp off too).
- The caller (env.py) ramps the joint targets linearly over the control period's physics substeps;
  ManiSkill sets them at once in this mode (its PD controllers interpolate only with `interpolate=True`).
  Why: our servos are damped less than SimplerEnv's tuned drives, and a step of the target shakes a held
  object loose (measured in docs/protocols.md).
- One differential-IK step per control step from the previous command (the residual carries over);
  ManiSkill solves IK to convergence (up to 100 iterations) from the measured joints and, on failure,
  holds the measured joints.
"""

from dataclasses import dataclass

import mink
import mujoco
import numpy as np

from onevla.sim.robots.base import ArmInfo
from onevla.sim.rotations import euler_xyz_matrix, rotation_angle

CLAMP_RADIUS = 0.04  # [m] how far the target may lead the measured tool centre
CLAMP_ANGLE = 0.5  # [rad] how far the target orientation may lead the measured one
IK_ITERATIONS = 1  # differential IK solves per control step (the residual carries over to the next step)
IK_POS_TOL = 0.01  # [m] residual above which a target counts as unreachable and the command is held
IK_ROT_TOL = 0.1  # [rad]
POSTURE_COST = 1e-3  # keeps the redundant directions near home without pulling the tool centre
SOLVER = "daqp"  # 7x faster than osqp here (measured on a CPU)


@dataclass
class IKResult:
    """What one control step's IK did."""

    ok: bool  # True: the new command reaches the target within IK_POS_TOL and IK_ROT_TOL
    # None, "ik_partial" (moved toward the target without reaching it), "ik_unreachable" (the solve brought
    # the tool no closer: the previous command was held) or "ik_infeasible" (no QP solution: held)
    reason: str | None
    pos_residual: float  # [m] tool centre to target at the command written
    rot_residual: float  # [rad]


class EEDeltaController:
    """Turns unified-action manipulation deltas into joint position targets for one arm."""

    def __init__(self, arm: ArmInfo, ik_model: mujoco.MjModel, control_dt: float):
        self.arm = arm
        self.control_dt = control_dt  # [s]
        self.ik_model = ik_model
        self.configuration = mink.Configuration(ik_model)
        # Every IK configuration starts from this fixed vector with the arm joints overwritten, so nothing of
        # an earlier episode (the fingers, which no task drives) leaks into the next one.
        self._q_base = np.clip(ik_model.qpos0, ik_model.jnt_range[:, 0], ik_model.jnt_range[:, 1])
        self._arm_qadr = np.array([ik_model.joint(j).qposadr[0] for j in arm.arm_joints])
        self._tcp_id = ik_model.site(arm.tcp_site).id
        self.frame_task = mink.FrameTask(arm.tcp_site, "site", position_cost=1.0, orientation_cost=0.5)
        self.posture_task = mink.PostureTask(ik_model, cost=POSTURE_COST)
        self.limits = [
            mink.ConfigurationLimit(ik_model),
            mink.VelocityLimit(ik_model, dict(zip(arm.arm_joints, arm.velocity_limits, strict=True))),
        ]
        self.q_cmd = np.zeros(len(arm.arm_joints))  # [rad] joint targets written to the actuators
        self.pos_target = np.zeros(3)  # [m] target tool-centre position in the base frame
        self.R_target = np.eye(3)  # target tool-centre orientation in the base frame
        self.gripper_cmd = 1.0

    def reset(self, arm_q: np.ndarray, gripper_cmd: float) -> None:
        """Start from joint configuration `arm_q`  [rad]; the target becomes its tool-centre pose."""
        self.q_cmd = np.array(arm_q, dtype=float)
        q_full = self._ik_q(self.q_cmd)
        self.configuration.update(q_full)
        self.posture_task.set_target(q_full)
        self.pos_target, self.R_target = self.fk(self.q_cmd)
        self.gripper_cmd = float(gripper_cmd)

    def fk(self, arm_q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tool-centre position  [m] and rotation in the base frame at arm configuration `arm_q`."""
        self.configuration.update(self._ik_q(arm_q))
        data = self.configuration.data
        return data.site_xpos[self._tcp_id].copy(), data.site_xmat[self._tcp_id].reshape(3, 3).copy()

    def apply(
        self,
        delta_pos: np.ndarray,
        delta_rpy: np.ndarray,
        gripper_cmd: float,
        tcp_pos_measured: np.ndarray,
        R_measured: np.ndarray | None = None,
    ) -> IKResult:
        """Accumulate one action onto the target, clamp it near the measured tool pose (position, and
        orientation when `R_measured` is given), and solve IK for new joint targets."""
        self.pos_target = self.pos_target + delta_pos
        self.R_target = euler_xyz_matrix(delta_rpy) @ self.R_target
        lead = self.pos_target - tcp_pos_measured
        dist = np.linalg.norm(lead)
        if dist > CLAMP_RADIUS:
            self.pos_target = tcp_pos_measured + lead * (CLAMP_RADIUS / dist)
        if R_measured is not None:
            rot_lead = mink.SO3.from_matrix(R_measured.T @ self.R_target).log()  # measured frame
            angle = np.linalg.norm(rot_lead)
            if angle > CLAMP_ANGLE:
                self.R_target = R_measured @ mink.SO3.exp(rot_lead * (CLAMP_ANGLE / angle)).as_matrix()
        self.gripper_cmd = float(np.clip(gripper_cmd, -1.0, 1.0))
        return self.solve()

    def solve(self) -> IKResult:
        """Differential IK from the previous command toward the target; on failure the command is held."""
        self.frame_task.set_target(
            mink.SE3.from_rotation_and_translation(mink.SO3.from_matrix(self.R_target), self.pos_target)
        )
        self.configuration.update(self._ik_q(self.q_cmd))
        before = self._residual_now()
        tasks = [self.frame_task, self.posture_task]
        try:
            for _ in range(IK_ITERATIONS):
                v = mink.solve_ik(
                    self.configuration, tasks, self.control_dt, SOLVER, damping=1e-6, limits=self.limits
                )
                if not np.all(np.isfinite(v)):
                    raise mink.NoSolutionFound(SOLVER)
                self.configuration.integrate_inplace(v, self.control_dt)
        except (mink.MinkError, AssertionError, ValueError):
            # mink raises NoSolutionFound for an infeasible QP; an assertion or value error from the solver
            # stack must not escape either: the arm keeps its previous command.
            return IKResult(False, "ik_infeasible", *before)
        q_new = self.configuration.q[self._arm_qadr].copy()
        after = self._residual_now()  # integrate_inplace left the kinematics at q_new
        if not np.all(np.isfinite(q_new)):
            return IKResult(False, "ik_infeasible", *before)
        if _error(*after) <= 1.0:
            self.q_cmd = q_new
            return IKResult(True, None, *after)
        if _error(*after) < _error(*before) - 1e-3:  # progress: take it, the next step continues
            self.q_cmd = q_new
            return IKResult(False, "ik_partial", *after)
        return IKResult(False, "ik_unreachable", *before)

    def _residual_now(self) -> tuple[float, float]:
        """Tool centre to target  [m], [rad] at the configuration's current kinematics."""
        data = self.configuration.data
        pos, R = data.site_xpos[self._tcp_id], data.site_xmat[self._tcp_id].reshape(3, 3)
        return float(np.linalg.norm(pos - self.pos_target)), rotation_angle(R.T @ self.R_target)

    def _ik_q(self, arm_q: np.ndarray) -> np.ndarray:
        q = self._q_base.copy()
        q[self._arm_qadr] = arm_q
        return q


def _error(pos_residual: float, rot_residual: float) -> float:
    """Distance to the target in units of the tolerances: <= 1 means reached."""
    return max(pos_residual / IK_POS_TOL, rot_residual / IK_ROT_TOL)
