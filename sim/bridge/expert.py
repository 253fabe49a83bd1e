"""A privileged scripted expert for the Bridge tasks (approach, descend, grasp, lift, carry, place,
release, retreat), emitting unified actions through the same controller a model uses.

It reads object poses from the simulator (privileged), steers the controller's *target* pose toward
waypoints (so its deltas are exactly what the env accumulates), and moves on when the measured tool centre
has arrived. Each episode draws small variations (grasp point, heights, speeds) from the expert's own seed.
With DART-style perturbation (Laskey et al. 2017) the executed action carries Gaussian noise while the
returned label is the clean action; the expert corrects the drift on the next step because it always
plans from the current target.
"""

from dataclasses import dataclass

import mink
import numpy as np

from onevla.sim import contracts as C
from onevla.sim.bridge.language import chain_of_thought
from onevla.sim.bridge.objects import OBJECTS
from onevla.sim.rotations import euler_xyz_from_matrix, euler_xyz_matrix, rotation_angle, wrap_angle

# Top-down gripper: tool x along base -z, tool y (the closing direction) along base y at yaw 0.
R_DOWN = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
LIFT_HEIGHT = 0.11  # [m] tool-centre height while carrying (clears the basket walls with the object)
HOVER = 0.07  # [m] above the grasp height before descending
ARRIVE_TOL = 0.006  # [m] measured tool centre to waypoint, to move on
ROT_TOL = 0.05  # [rad]
GRIPPER_WAIT = 3  # control steps for the fingers to close or open (0.6 s)
# DART noise per phase, as a fraction of the configured std: full in free space, a little near contact
# (errors there are the ones worth recovering from, but a centimetre each step would never settle), none
# while the fingers close or open (the arm is meant to be still), and none once done: shaking the arm over a
# placed object only knocks it off.
NOISE_SCALE = {"approach": 1.0, "descend": 0.25, "grasp": 0.0, "lift": 1.0, "carry": 1.0, "place": 0.25,
               "release": 0.0, "retreat": 0.5, "done": 0.0}  # fmt: skip


@dataclass(frozen=True)
class ExpertConfig:
    """How the expert moves and how it is perturbed while recording."""

    max_step: float = 0.03  # [m] largest translation per control step in free space
    fine_step: float = 0.015  # [m] largest translation per step near objects (descend, place)
    max_rot_step: float = 0.3  # [rad] largest rotation per step
    noise_pos: float = 0.0  # [m] std of DART noise on executed translations (about 0.01 when recording)
    noise_rot: float = 0.0  # [rad] std of DART noise on executed rotations
    variation: bool = True  # draw small per-episode variations of grasp point, heights and speed

    def __post_init__(self):
        from onevla.errors import ConfigError

        for name in ("max_step", "fine_step", "max_rot_step"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"ExpertConfig.{name} must be positive; got {getattr(self, name)}")
        for name in ("noise_pos", "noise_rot"):
            if getattr(self, name) < 0:
                raise ConfigError(f"ExpertConfig.{name} must be >= 0; got {getattr(self, name)}")


@dataclass
class ExpertStep:
    """One step of the expert: the action to execute, the clean label, its phase and its reasoning."""

    action: np.ndarray  # (11,) float32, executed (perturbed when DART noise is on)
    label: np.ndarray  # (11,) float32, the clean expert action
    phase: str
    cot: str


class BridgeExpert:
    """Scripted pick-and-place on a `BridgeEnv` (pass `env.unwrapped`)."""

    def __init__(self, env, config: ExpertConfig = ExpertConfig()):
        self.env = env
        self.config = config
        self.task = env.task
        self.reset(0)

    def reset(self, seed: int) -> None:
        """Start a new episode; `seed` (usually the env's episode seed) fixes variations and noise."""
        self.rng = np.random.default_rng([seed, 7919])
        v = self.config.variation
        self._grasp_jitter = self.rng.uniform(-0.004, 0.004, 2) if v else np.zeros(2)
        self._lift = LIFT_HEIGHT + (self.rng.uniform(-0.01, 0.015) if v else 0.0)
        self._speed = self.rng.uniform(0.85, 1.15) if v else 1.0
        self.phase = "approach"
        self._wait = 0
        self._grasp_yaw = None

    # --- geometry -------------------------------------------------------------------------------------
    def _grasp_point(self) -> tuple[np.ndarray, float]:
        """Tool-centre grasp position  [m] and yaw  [rad] for the source as it lies now."""
        obj = OBJECTS[self.task.source]
        pos, yaw = self.env.object_pose(self.task.source)
        c, s = np.cos(yaw), np.sin(yaw)
        offset = np.array(obj.grasp_offset) + self._grasp_jitter
        xy = pos[:2] + np.array([c * offset[0] - s * offset[1], s * offset[0] + c * offset[1]])
        z = pos[2] - obj.rest_height + obj.grasp_height  # the grasp height is measured from the table
        # Fingers close across the object's short (y) axis; a half turn is the same grasp, and a quarter
        # turn too for a cube.
        period = np.pi / 2 if obj.half_extents[0] == obj.half_extents[1] else np.pi
        return np.array([xy[0], xy[1], z]), wrap_angle(yaw, period)

    def _place_point(self) -> np.ndarray:
        """Tool-centre position  [m] from which the held source drops `place_clearance` onto the target."""
        tgt_pos, _ = self.env.object_pose(self.task.target)
        tgt_top = tgt_pos[2] + OBJECTS[self.task.target].half_extents[2]
        src = OBJECTS[self.task.source]
        return np.array([tgt_pos[0], tgt_pos[1], tgt_top + src.grasp_height + self.task.place_clearance])

    # --- policy ---------------------------------------------------------------------------------------
    def act(self, obs: dict | None = None) -> ExpertStep:
        """The next action. `obs` is unused (the expert is privileged) but accepted like a policy's."""
        ctrl = self.env.controller
        tcp = self.env.tcp_pos()
        grasp, yaw_now = self._grasp_point()
        if self._grasp_yaw is None:  # the wrist turns once, to the yaw the source had at the start
            self._grasp_yaw = yaw_now
        R_goal = euler_xyz_matrix((0.0, 0.0, self._grasp_yaw)) @ R_DOWN
        place = self._place_point()
        gripper = C.GRIPPER_OPEN
        step = self.config.max_step * self._speed
        fine_step = self.config.fine_step * self._speed

        # Each phase sets its goal and may hand over to the next one within the same step.
        if self.phase == "approach":
            goal = grasp + np.array([0, 0, HOVER])
            if self._arrived(tcp, goal, R_goal):
                self._enter("descend")
        if self.phase == "descend":
            goal, step = grasp, fine_step
            if self._arrived(tcp, goal, R_goal, tol=0.004):
                self._enter("grasp")
        if self.phase == "grasp":
            goal, gripper = ctrl.pos_target.copy(), C.GRIPPER_CLOSED
            if self._gripper_settled():
                self._enter("lift")
        if self.phase == "lift":
            goal, gripper = np.array([*ctrl.pos_target[:2], self._lift]), C.GRIPPER_CLOSED
            if tcp[2] > self._lift - 0.02:
                self._enter("carry")
        if self.phase == "carry":
            goal, gripper = np.array([place[0], place[1], self._lift]), C.GRIPPER_CLOSED
            if self._arrived(tcp, goal, R_goal, tol=0.01):
                self._enter("place")
        if self.phase == "place":
            goal, gripper, step = place, C.GRIPPER_CLOSED, fine_step
            if self._arrived(tcp, goal, R_goal):
                self._enter("release")
        if self.phase == "release":
            goal, gripper = ctrl.pos_target.copy(), C.GRIPPER_OPEN
            if self._gripper_settled():
                self._enter("retreat")
        if self.phase == "retreat":
            goal = np.array([*ctrl.pos_target[:2], place[2] + 0.06])
            if tcp[2] > place[2] + 0.05:
                self._enter("done")
        if self.phase == "done":
            goal = ctrl.pos_target.copy()
        phase = self.phase

        label = np.zeros(C.ACTION_DIM, dtype=np.float32)
        delta = goal - ctrl.pos_target
        norm = np.linalg.norm(delta)
        label[C.MANI_POS_SLICE] = delta if norm <= step else delta * (step / norm)
        label[C.MANI_ROT_SLICE] = self._rotation_step(ctrl.R_target, R_goal)
        label[C.GRIPPER_INDEX] = gripper
        label = np.clip(label, C.ACTION_LOW, C.ACTION_HIGH)
        action = label.copy()
        scale = NOISE_SCALE[phase]
        if self.config.noise_pos > 0:
            action[C.MANI_POS_SLICE] += self.rng.normal(0, scale * self.config.noise_pos, 3)
        if self.config.noise_rot > 0:
            action[C.MANI_ROT_SLICE] += self.rng.normal(0, scale * self.config.noise_rot, 3)
        action = np.clip(action, C.ACTION_LOW, C.ACTION_HIGH).astype(np.float32)

        focus = self.task.source if phase in ("approach", "descend", "grasp") else self.task.target
        focus_pos, _ = self.env.object_pose(focus)
        cot = chain_of_thought(phase, self.task.source, self.task.target, focus, focus_pos - tcp)
        return ExpertStep(action=action, label=label, phase=phase, cot=cot)

    def _enter(self, phase: str) -> None:
        self.phase, self._wait = phase, 0

    def _gripper_settled(self) -> bool:
        """Count a step of waiting for the fingers; True once they have had GRIPPER_WAIT steps."""
        self._wait += 1
        return self._wait > GRIPPER_WAIT

    def _arrived(
        self, tcp: np.ndarray, goal: np.ndarray, R_goal: np.ndarray, tol: float = ARRIVE_TOL
    ) -> bool:
        # Under DART noise the tool centre jitters by about the phase's noise each step: widen the tolerance
        # by twice that, or the phase would wait for a coincidence.
        tol += 2.0 * NOISE_SCALE[self.phase] * self.config.noise_pos
        rot_tol = ROT_TOL + 2.0 * NOISE_SCALE[self.phase] * self.config.noise_rot
        R_tgt = self.env.controller.R_target
        return bool(np.linalg.norm(tcp - goal) < tol and rotation_angle(R_tgt.T @ R_goal) < rot_tol)

    def _rotation_step(self, R_target: np.ndarray, R_goal: np.ndarray) -> np.ndarray:
        """Extrinsic x-y-z angles of the base-frame rotation from the target toward the goal, capped."""
        rotvec = mink.SO3.from_matrix(R_goal @ R_target.T).log()  # axis * angle, base frame
        angle = np.linalg.norm(rotvec)
        cap = self.config.max_rot_step
        if angle > cap:  # go part of the way along the geodesic
            rotvec = rotvec * (cap / angle)
        return euler_xyz_from_matrix(mink.SO3.exp(rotvec).as_matrix())
