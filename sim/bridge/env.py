"""The manipulation environment: one Bridge task, one arm (the WidowX, or the Franka Panda), the unified
action.

Control at 5 Hz: each `step` accumulates the action's end-effector deltas onto the target pose, solves
mink IK once per step (see controller.py) and runs 100 physics substeps at 500 Hz toward the joint targets.
Success is SimplerEnv's `put_on_in_scene` rule, evaluated every step and judged by the caller at the last
one; episodes are truncated at `max_steps` and terminate early only when the physics diverges. Once a step
has returned terminated or truncated, `step` raises EpisodeEndedError until `reset` (nothing moves and no
metric changes after the end). The evaluation protocol (config `protocol`, docs/protocols.md) sets the cap,
the grasp test and the reference points of the success rule.
"""

from dataclasses import asdict, dataclass, field
from typing import ClassVar

import mujoco
import numpy as np

from onevla.errors import ConfigError
from onevla.sim import contracts as C
from onevla.sim.bridge.controller import EEDeltaController, IKResult
from onevla.sim.bridge.layouts import (
    N_BENCHMARK,
    EpisodeLayout,
    benchmark_layout,
    check_split_and_level,
    sample_layout,
)
from onevla.sim.bridge.objects import DISTRACTORS, OBJECTS
from onevla.sim.bridge.scene import PARK_Z, build_scene, look_at_quat, mount
from onevla.sim.bridge.tasks import get_task
from onevla.sim.divergence import diverged, warning_counts
from onevla.sim.env import SimEnv
from onevla.sim.registry import env_config
from onevla.sim.robots.arms import add_keyframes, check_robot, robot_only_spec

CONTROL_HZ = 5
PHYSICS_HZ = 500
SUBSTEPS = PHYSICS_HZ // CONTROL_HZ
SETTLE_STEPS = 100  # physics steps after placing objects, before the first observation (0.2 s)
MOVED_THRESHOLD = 0.03  # [m] SimplerEnv's xy displacement for "moved an object"
SUCCESS_XY_MARGIN = 0.003  # [m] SimplerEnv's slack on the xy rule
# SimplerEnv's WidowX grasp test (ManiSkill2_real2sim `WidowX.check_grasp`, as `put_on_in_scene` calls it).
SIMPLER_GRASP_MIN_IMPULSE = 1e-6  # [N s] least contact impulse on a finger over one physics step
SIMPLER_GRASP_MAX_ANGLE = 60.0  # [deg] largest angle between that impulse and the finger's opening direction


@dataclass(frozen=True)
class BridgeEnvConfig:
    """How one manipulation env is built; every field can be passed to `gymnasium.make` as a keyword."""

    task: str = "PutCarrotOnPlate"  # a name in onevla.sim.bridge.tasks.TASKS
    robot: str = "widowx"  # the arm: a name in onevla.sim.robots.arms.ARMS ("widowx" or "franka")
    split: str = "train"  # "train" (drawn layouts) or "benchmark" (24 fixed configurations)
    randomization: str = "full"  # training randomisation level: none | low | full
    image_size: int = 112  # [px] square images; a multiple of 28 (Qwen2.5-VL merges 14 px patches 2x2)
    cameras: tuple[str, ...] = (C.CAM_THIRD_PERSON, C.CAM_WRIST)  # which cameras are observed
    # Evaluation protocol (C.MANI_PROTOCOLS, docs/protocols.md): "onevla" (120-step cap, a grasp is both
    # fingers touching, success on body origins) or "simpler" (SimplerEnv's cap of the task, its impulse
    # grasp test, success on centres of mass).
    protocol: str = C.PROTOCOL_ONEVLA
    # Episode cap in control steps; None: the protocol's cap for the task (onevla 120; simpler 60, or 120 for
    # the eggplant). A value given overrides the protocol's cap. Resolved here, so the config (and the
    # scene description and `info`) record the cap used.
    max_steps: int | None = None
    render_mode: str | None = None  # None or "rgb_array" (the third-person view)

    def __post_init__(self):
        task = get_task(self.task)
        check_robot(self.robot)
        if self.protocol not in C.MANI_PROTOCOLS:
            raise ConfigError(f"protocol must be one of {', '.join(C.MANI_PROTOCOLS)}; got {self.protocol!r}")
        if self.max_steps is None:
            object.__setattr__(self, "max_steps", task.max_steps(self.protocol))
        check_split_and_level(self.split, self.randomization)
        if self.image_size <= 0 or self.image_size % 28:
            raise ConfigError(
                f"image_size must be a positive multiple of 28 (Qwen2.5-VL's merged patch); "
                f"got {self.image_size}"
            )
        if not self.cameras or any(c not in C.CAMERAS for c in self.cameras):
            raise ConfigError(f"cameras must be a non-empty subset of {C.CAMERAS}; got {self.cameras}")
        if self.max_steps <= 0:
            raise ConfigError(f"max_steps must be positive; got {self.max_steps}")
        if self.render_mode not in (None, "rgb_array"):
            raise ConfigError(f"render_mode must be None or 'rgb_array'; got {self.render_mode!r}")


@dataclass
class _EpisodeTrack:
    """Per-episode quantities the metrics need (reset with the episode)."""

    source_start: np.ndarray = field(default_factory=lambda: np.zeros(3))  # [m] after settling
    target_start: np.ndarray = field(default_factory=lambda: np.zeros(3))
    # [m] reference-box half extents. SimplerEnv rotates the box by the object's pose and takes the norm of
    # its xy half vector, which does not depend on the yaw, so the object-frame values serve.
    source_half: np.ndarray = field(default_factory=lambda: np.zeros(3))
    target_half: np.ndarray = field(default_factory=lambda: np.zeros(3))
    grasped_ever: bool = False
    consecutive_grasp: int = 0
    closest_approach: float = float("inf")  # [m] TCP to the source object's centre
    ik_failures: int = 0
    steps: int = 0
    diverged: bool = False
    ended: str | None = None  # "terminated" or "truncated" once a step returned it: step refuses until reset


class BridgeEnv(SimEnv):
    """A Bridge pick-and-place task with the 11-dim unified action; navigation dims are ignored."""

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}
    task_type = C.TASK_MANI
    view_camera = C.CAM_THIRD_PERSON

    def __init__(self, **kwargs):
        self.config = env_config(BridgeEnvConfig, kwargs)
        super().__init__()
        self.task = get_task(self.config.task)
        self.mount = mount(self.config.robot)
        spec, self.arm = build_scene(self.task, robot=self.config.robot)
        self.mj_spec = spec  # (gymnasium's Env.spec is the registration's EnvSpec)
        self.model = add_keyframes(spec, self.arm)
        self.data = mujoco.MjData(self.model)
        ik_spec, _ = robot_only_spec(self.config.robot)
        self.controller = EEDeltaController(self.arm, ik_spec.compile(), 1.0 / CONTROL_HZ)
        self._index_model()
        self._nominal = {
            "geom_rgba": self.model.geom_rgba.copy(),
            "light_pos": self.model.light_pos.copy(),
            "light_diffuse": self.model.light_diffuse.copy(),
        }
        self._track = _EpisodeTrack(ended=C.EPISODE_NOT_STARTED)

    # --- construction helpers ---------------------------------------------------------------------------
    def _index_model(self) -> None:
        m, arm = self.model, self.arm
        self._arm_qadr = np.array([m.joint(j).qposadr[0] for j in arm.arm_joints])
        self._finger_qadr = np.array([m.joint(j).qposadr[0] for j in arm.finger_joints])
        self._arm_act = np.array([m.actuator(a).id for a in arm.arm_actuators])
        self._grip_act = m.actuator(arm.gripper_actuator).id
        self._tcp = m.site(arm.tcp_site).id
        self._base = m.body(arm.base_body).id
        self._body = {n: m.body(n).id for n in (self.task.source, self.task.target, *DISTRACTORS)}
        self._free_qadr = {n: m.joint(f"{n}/free").qposadr[0] for n in self._body}
        self._free_dadr = {n: m.joint(f"{n}/free").dofadr[0] for n in self._body}
        robot_root = m.body(arm.base_body).id
        self._robot_bodies = {b for b in range(m.nbody) if self._is_descendant(b, robot_root)}
        self._left_finger, self._right_finger = (m.body(b).id for b in arm.finger_bodies)
        self._cam_third = m.camera(C.CAM_THIRD_PERSON).id
        self._key_light = m.light("key").id
        self._table_geom = m.geom("table").id
        self._ready_key = m.key("ready").id
        self._ramp = np.arange(1, SUBSTEPS + 1) / SUBSTEPS  # fraction of the way to the new joint targets
        # SimplerEnv's metrics (evaluate): success on centres of mass and its impulse grasp test; the
        # onevla protocol keeps body origins and the contact test.
        self._simpler_metrics = self.config.protocol == C.PROTOCOL_SIMPLER

    def _is_descendant(self, body: int, root: int) -> bool:
        while body != 0:
            if body == root:
                return True
            body = self.model.body_parentid[body]
        return False

    # --- gymnasium API ----------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        # The episode is a function of its seed alone; without one, the next seed comes from np_random.
        self.episode_seed = int(seed) if seed is not None else int(self.np_random.integers(2**31 - 1))
        rng = np.random.default_rng(self.episode_seed)
        if self.config.split == "benchmark":
            index = int(options.get("config_index", self.episode_seed % N_BENCHMARK))
            layout = benchmark_layout(self.task, index, self.mount.workspace)
        else:
            layout = sample_layout(self.task, self.config.randomization, rng, self.mount.workspace)
        self._apply_layout(layout)
        return self.observation(), self._info(IKResult(True, None, 0.0, 0.0))

    def step(self, action):
        if self._track.ended is not None:
            raise C.episode_ended_error(self._track.ended, self._track.steps)
        action = C.validate_action(action)
        m, d = self.model, self.data
        q_from = self.controller.q_cmd
        ik = self.controller.apply(
            action[C.MANI_POS_SLICE].astype(float),
            action[C.MANI_ROT_SLICE].astype(float),
            float(action[C.GRIPPER_INDEX]),
            *self.tcp_pose(),
        )
        self._track.ik_failures += not ik.ok
        self._write_ctrl()
        warnings_before = warning_counts(d)
        # The joint targets move linearly from the previous command to the new one over the control period.
        # A deviation from SimplerEnv: its arm_pd_ee_target_delta_pose_align2 sets the new joint targets at
        # once (ManiSkill's PD controllers interpolate only with `interpolate=True`, which that mode leaves
        # off). Our servos are damped far less than SimplerEnv's tuned drives (kv 15-100 against 150-330
        # N m s/rad, sim/robots/widowx.py), so a jump of the target kicks the wrist hard enough to shake a
        # grasped object out of the fingers or shift it in them. Measured (docs/protocols.md): with the
        # targets set at once the scripted expert's benchmark success falls from 100 % to 83 % (spoon, drops)
        # and 54 % (stack, the cube slides 2 cm in the grip and misses the yellow one).
        ramp = q_from + np.outer(self._ramp, self.controller.q_cmd - q_from)  # (SUBSTEPS, n_arm)
        for q_substep in ramp:
            d.ctrl[self._arm_act] = q_substep
            mujoco.mj_step(m, d)
        # mj_step computes the kinematics before it integrates: bring poses, contacts and sensors up to the
        # final state, so the observation, the metrics and the recorded mj_getState describe one instant.
        mujoco.mj_forward(m, d)
        if diverged(d, warnings_before):  # mj_step may have reset the data: never mistaken for a fresh start
            self._track.diverged = True
        self._track.steps += 1
        info = self._info(ik)
        terminated = self._track.diverged
        truncated = not terminated and self._track.steps >= self.config.max_steps
        if terminated or truncated:
            self._track.ended = "terminated" if terminated else "truncated"
        reward = float(info[C.INFO_SUCCESS])
        return self.observation(), reward, terminated, truncated, info

    # --- episode setup ----------------------------------------------------------------------------------
    def _apply_layout(self, layout: EpisodeLayout) -> None:
        """Put the model and data into the state `layout` describes, whatever came before."""
        m, d = self.model, self.data
        self.layout = layout
        m.geom_rgba[:] = self._nominal["geom_rgba"]
        m.light_pos[:] = self._nominal["light_pos"]
        m.light_diffuse[:] = self._nominal["light_diffuse"]
        for name, scale in layout.rgb_scale.items():
            geoms = m.body_geomadr[self._body[name]] + np.arange(m.body_geomnum[self._body[name]])
            m.geom_rgba[geoms, :3] = np.clip(m.geom_rgba[geoms, :3] * np.array(scale), 0, 1)
        if layout.table_rgb is not None:
            m.geom_rgba[self._table_geom, :3] = layout.table_rgb
        m.light_diffuse[self._key_light] *= layout.light_scale
        m.light_pos[self._key_light] += layout.light_offset
        cam_pos = np.array(self.mount.third_person_pos) + layout.camera_offset
        m.cam_pos[self._cam_third] = cam_pos
        m.cam_quat[self._cam_third] = look_at_quat(
            cam_pos, np.array(self.mount.third_person_lookat) + layout.lookat_offset
        )

        # the arm at its start pose (the WidowX's is SimplerEnv's), the gripper open
        mujoco.mj_resetDataKeyframe(m, d, self._ready_key)
        placed = {self.task.source: layout.source, self.task.target: layout.target, **layout.distractors}
        for k, name in enumerate(self._body):
            obj = OBJECTS[name]
            if name in placed:
                pose = placed[name]
                pos = (pose.x, pose.y, obj.rest_height + 0.001)
            else:  # parked on the floor, spread out, out of every camera's view
                pose = None
                pos = (-0.6 - 0.2 * k, 0.0, PARK_Z)
            self._set_free_pose(name, np.array(pos), pose.yaw if pose is not None else 0.0)
        self.controller.reset(np.array(self.arm.ready_arm_q), C.GRIPPER_OPEN)
        self._write_ctrl()
        mujoco.mj_forward(m, d)
        for _ in range(SETTLE_STEPS):
            mujoco.mj_step(m, d)
        d.time = 0.0
        mujoco.mj_forward(m, d)
        self._track = _EpisodeTrack(
            source_start=self._body_pos_base(self.task.source),
            target_start=self._body_pos_base(self.task.target),
            source_half=np.array(OBJECTS[self.task.source].half_extents),
            target_half=np.array(OBJECTS[self.task.target].half_extents),
        )

    def _set_free_pose(self, name: str, pos_world: np.ndarray, yaw: float) -> None:
        qadr, dadr = self._free_qadr[name], self._free_dadr[name]
        self.data.qpos[qadr : qadr + 3] = pos_world
        self.data.qpos[qadr + 3 : qadr + 7] = (np.cos(yaw / 2), 0, 0, np.sin(yaw / 2))
        self.data.qvel[dadr : dadr + 6] = 0.0

    def set_object_pose(self, name: str, pos_base, yaw: float = 0.0) -> None:
        """Place an object by hand (tests, viewers): position  [m] and yaw  [rad] in the base frame, at rest.

        Runs `mj_forward`, so contacts and the metrics of `evaluate()` reflect the new pose at once."""
        if name not in self._body:
            raise ConfigError(f"no object {name!r} in this scene; objects: {', '.join(self._body)}")
        pos_base = np.asarray(pos_base, dtype=float)
        if pos_base.shape != (3,) or not np.all(np.isfinite(pos_base)) or not np.isfinite(yaw):
            raise ConfigError(f"object pose must be a finite 3-vector and finite yaw; got {pos_base}, {yaw}")
        p, R = self._T_base()
        self._set_free_pose(name, p + R @ pos_base, yaw)
        mujoco.mj_forward(self.model, self.data)

    # --- per step ---------------------------------------------------------------------------------------
    def _write_ctrl(self) -> None:
        self.data.ctrl[self._arm_act] = self.controller.q_cmd
        self.data.ctrl[self._grip_act] = self.arm.finger_target(self.controller.gripper_cmd)

    def _T_base(self) -> tuple[np.ndarray, np.ndarray]:
        return self.data.xpos[self._base], self.data.xmat[self._base].reshape(3, 3)

    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Measured tool-centre position  [m] and rotation, base frame."""
        p, R = self._T_base()
        return R.T @ (self.data.site_xpos[self._tcp] - p), R.T @ self.data.site_xmat[self._tcp].reshape(3, 3)

    def object_pose(self, name: str) -> tuple[np.ndarray, float]:
        """Privileged truth for experts and language: an object's position  [m] and yaw  [rad], base frame."""
        _, R = self._T_base()
        R_obj = R.T @ self.data.xmat[self._body[name]].reshape(3, 3)
        return self._body_pos_base(name), float(np.arctan2(R_obj[1, 0], R_obj[0, 0]))

    def tcp_pos(self) -> np.ndarray:
        """Measured tool-centre position  [m], base frame."""
        return self.tcp_pose()[0]

    def _body_pos_base(self, name: str) -> np.ndarray:
        p, R = self._T_base()
        return R.T @ (self.data.xpos[self._body[name]] - p)

    def _com_pos_base(self, name: str) -> np.ndarray:
        """An object's centre of mass  [m], base frame (SimplerEnv's `source_obj_pose` / `target_obj_pose`
        transform the actor's pose by its `cmass_local_pose`)."""
        p, R = self._T_base()
        return R.T @ (self.data.xipos[self._body[name]] - p)

    def image_keypoints(self) -> np.ndarray:
        """Privileged truth for training: the source's, the target's and the tool centre's (x, y) in the
        KEYPOINT_CAMERA image, normalised to [-1, 1] (x rightward, y downward), in C.KEYPOINT_NAMES order.
        Pinhole projection with the camera's pose and vertical field of view (the images are square).
        (KEYPOINT_DIM,) float32"""
        m, d = self.model, self.data
        cam = m.camera(C.KEYPOINT_CAMERA).id
        R = d.cam_xmat[cam].reshape(3, 3)  # camera axes in world: x right, y up, looking along -z
        points = (d.xpos[self._body[self.task.source]], d.xpos[self._body[self.task.target]],
                  d.site_xpos[self._tcp])  # fmt: skip
        focal = 1.0 / np.tan(np.radians(m.cam_fovy[cam]) / 2)
        out = []
        for p in points:
            x, y, z = R.T @ (p - d.cam_xpos[cam])
            out += [focal * x / -z, -focal * y / -z]
        return np.array(out, np.float32)

    def state(self) -> np.ndarray:
        """The state vector laid out in `contracts` (float32, base frame)."""
        s = np.zeros(C.STATE_DIM, dtype=np.float32)
        s[C.STATE_EE_TARGET_POS] = self.controller.pos_target
        s[C.STATE_EE_TARGET_ROT6D] = C.rot6d_from_matrix(self.controller.R_target)
        s[C.STATE_GRIPPER_CMD] = self.controller.gripper_cmd
        s[C.STATE_EE_POS] = self.tcp_pos()
        s[C.STATE_GRIPPER_OPENING] = self.arm.opening(self.data.qpos[self._finger_qadr[0]])
        return s

    # --- metrics ----------------------------------------------------------------------------------------
    def _contacts_of(self, body: int) -> set[int]:
        """Bodies touching `body` now."""
        d = self.data
        bodies = self.model.geom_bodyid[d.contact.geom[: d.ncon]]  # (ncon, 2)
        return {int(b) for b in bodies[bodies[:, 0] == body, 1]} | {
            int(b) for b in bodies[bodies[:, 1] == body, 0]
        }

    def fingers_touching(self, name: str) -> int:
        """How many of the two fingers touch object `name` now (a grasp is both)."""
        touching = self._contacts_of(self._body[name])
        return (self._left_finger in touching) + (self._right_finger in touching)

    def finger_impulses(self, name: str) -> np.ndarray:
        """The contact impulses ON the left and the right finger from object `name` over one physics step, in
        world axes  [N s]: SimplerEnv's `get_pairwise_contact_impulse(contacts, finger_link, actor)`.
        MuJoCo's contact force acts on geom2 along the contact normal (frame row 0, from geom1 to geom2), so
        the force on a finger is +f where the finger is geom2 and -f where it is geom1.  -> (2, 3)"""
        m, d = self.model, self.data
        bodies = m.geom_bodyid[d.contact.geom[: d.ncon]]  # (ncon, 2)
        source, left, right = self._body[name], self._left_finger, self._right_finger
        source_first = bodies[:, 0] == source  # then the finger, if any, is geom2
        other = np.where(source_first, bodies[:, 1], bodies[:, 0])
        touching = source_first | (bodies[:, 1] == source)
        pairs = np.flatnonzero(
            touching & ((other == left) | (other == right)) & (d.contact.efc_address[: d.ncon] >= 0)
        )
        impulses = np.zeros((2, 3))  # an excluded contact (efc_address -1) has no force
        if pairs.size == 0:
            return impulses
        force = np.zeros((pairs.size, 6))  # contact frame: normal, two tangents, then torques
        for row, i in enumerate(pairs):
            mujoco.mj_contactForce(m, d, int(i), force[row])
        frames = d.contact.frame[pairs].reshape(-1, 3, 3)  # rows: the normal and tangents in world axes
        force_world = np.einsum("kij,ki->kj", frames, force[:, :3])  # frame.T @ f, contact by contact
        on_finger = (
            force_world * np.where(source_first[pairs], 1.0, -1.0)[:, None]
        )  # + if the finger is geom2
        impulses[0] = on_finger[other[pairs] == left].sum(axis=0)
        impulses[1] = on_finger[other[pairs] == right].sum(axis=0)
        return impulses * m.opt.timestep

    def simpler_grasp(self, name: str) -> bool:
        """SimplerEnv's WidowX grasp test (ManiSkill2_real2sim `WidowX.check_grasp(actor, min_impulse=1e-6,
        max_angle=60)`): each finger's contact impulse from the object is at least
        SIMPLER_GRASP_MIN_IMPULSE and within SIMPLER_GRASP_MAX_ANGLE of that finger's opening direction,
        which is its body's +y axis for the left finger and -y for the right one (the fingers slide along
        their body y axes, the left to +y and the right to -y as they open; sim/robots/widowx.py). The object
        pushing a finger open is a grasp; fingertips pressing down on it are not (their impulse is about 90
        degrees from the opening direction), though both fingers touch it."""
        d = self.data
        openings = (
            d.xmat[self._left_finger].reshape(3, 3)[:, 1],
            -d.xmat[self._right_finger].reshape(3, 3)[:, 1],
        )
        for impulse, opening in zip(self.finger_impulses(name), openings, strict=True):
            norm = np.linalg.norm(impulse)
            if norm < SIMPLER_GRASP_MIN_IMPULSE:
                return False
            angle = np.degrees(np.arccos(np.clip(impulse @ opening / norm, -1.0, 1.0)))  # opening: unit
            if angle > SIMPLER_GRASP_MAX_ANGLE:
                return False
        return True

    def evaluate(self) -> dict:
        """SimplerEnv's put-on metrics for the current state (docs/protocols.md), under the config's protocol:
        the success rule's reference points are the body origins (onevla) or the centres of mass (simpler),
        and a grasp is both fingers touching the source (onevla) or SimplerEnv's impulse test (simpler). The
        moved-object metrics use body origins under both (SimplerEnv's `obj.pose.p`)."""
        t, track = self.task, self._track
        src, tgt = self._body_pos_base(t.source), self._body_pos_base(t.target)
        if self._simpler_metrics:
            src_ref, tgt_ref = self._com_pos_base(t.source), self._com_pos_base(t.target)
        else:
            src_ref, tgt_ref = src, tgt
        touching = self._contacts_of(self._body[t.source])
        xy_dist = np.linalg.norm(src_ref[:2] - tgt_ref[:2])
        xy_ok = xy_dist <= np.linalg.norm(track.target_half[:2]) + SUCCESS_XY_MARGIN
        dz = src_ref[2] - tgt_ref[2]
        z_ok = 0 < dz and dz - track.target_half[2] - track.source_half[2] <= t.z_tolerance
        contact_ok = not t.exclusive_contact or touching <= {self._body[t.target], *self._robot_bodies}
        on_target = bool(xy_ok and z_ok and contact_ok)
        if self._simpler_metrics:
            grasped = self.simpler_grasp(t.source)
        else:
            grasped = self._left_finger in touching and self._right_finger in touching  # fingers_touching 2
        src_moved = float(np.linalg.norm(src[:2] - track.source_start[:2]))
        tgt_moved = float(np.linalg.norm(tgt[:2] - track.target_start[:2]))
        return {
            "src_on_target": on_target,
            "is_src_obj_grasped": bool(grasped),
            "touching_robot": bool(touching & self._robot_bodies),
            C.INFO_MOVED_CORRECT: src_moved > MOVED_THRESHOLD and tgt_moved < src_moved,
            C.INFO_MOVED_WRONG: tgt_moved > MOVED_THRESHOLD and tgt_moved > src_moved,
        }

    def _info(self, ik: IKResult) -> dict:
        track = self._track
        metrics = self.evaluate()
        if metrics["is_src_obj_grasped"]:
            track.grasped_ever = True
            track.consecutive_grasp += 1
        else:
            track.consecutive_grasp = 0
        reach = float(np.linalg.norm(self.tcp_pos() - self._body_pos_base(self.task.source)))
        track.closest_approach = min(track.closest_approach, reach)
        diverged = track.diverged
        success = metrics["src_on_target"] and not diverged
        return {
            C.INFO_SUCCESS: success,
            # Our stricter metric: on target and let go (SimplerEnv does not require the release).
            C.INFO_RELEASED_SUCCESS: success and not metrics["touching_robot"],
            **metrics,
            C.INFO_GRASPED_EVER: track.grasped_ever,
            C.INFO_CLOSEST_APPROACH: track.closest_approach,
            "consecutive_grasp": track.consecutive_grasp,
            "ik_ok": ik.ok,
            "ik_flag": ik.reason,
            C.INFO_IK_FAILURES: track.ik_failures,
            C.INFO_ELAPSED_STEPS: track.steps,
            C.INFO_FAILURE_REASON: C.FAIL_DIVERGED if diverged else None,
            C.INFO_EPISODE_SEED: self.episode_seed,
            C.INFO_PROTOCOL: self.config.protocol,
            C.INFO_MAX_STEPS: self.config.max_steps,
            C.INFO_CONFIG_INDEX: self.layout.config_index if self.layout else None,
            C.INFO_INSTRUCTION: self.layout.instruction if self.layout else "",
        }

    def layout_dict(self) -> dict:
        """The current episode's scene description (JSON-able), with the env config."""
        return {
            "config": asdict(self.config),
            "layout": self.layout.to_dict() if self.layout else None,
            "episode_seed": self.episode_seed,
            C.SCENE_GEOMETRY_VERSION: C.BRIDGE_GEOMETRY_VERSION,
        }
