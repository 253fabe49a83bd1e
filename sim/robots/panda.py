"""Franka Emika Panda (7-DoF) with its parallel hand, built with `mujoco.MjSpec` from the published
kinematics: the standard (Craig) Denavit-Hartenberg table, the joint ranges and the velocity limits
(`_DH`, `_RANGES`, `VELOCITY_LIMITS`), the hand on the flange turned -pi/4 about z, the tool centre 0.1034 m
beyond the flange and each finger sliding 0 .. 0.04 m (opening 0 .. 80 mm).

A Craig DH row (a_{i-1}, d_i, alpha_{i-1}) places link i at Rot_x(alpha) Trans_x(a) Trans_z(d) in its
parent with the joint about the new z axis; the translation along z commutes with the joint's rotation, so
each body sits at (a, -sin(alpha) d, cos(alpha) d) turned by alpha about x. Link masses are the published
identified values (16.8 kg moving, with the hand); collision geometry is capsules and boxes (group 3, not
drawn), the look is a trimesh surface per link (visual only).

Drives: position servos with Menagerie's gains (kp 4500 .. 2000) and the published torque limits (87 N m on
joints 1-4, 12 N m on 5-7) under `implicitfast`, and the links gravity-compensated (`gravcomp`), as the real
arm's controller compensates gravity in its joint impedance loop. The fingers are coupled by an equality
constraint and driven by one position actuator, like the WidowX's.

The tool-centre site is turned so its axes follow the WidowX's convention: x along the approach direction
(the hand's z), y along the fingers' closing line (the hand's -y). An end-effector pose and the expert's
top-down grasp orientation then mean the same on both arms.
"""

import mujoco
import numpy as np
import trimesh

from onevla.sim.robots.base import PAD_CONTACT, ArmInfo, add_coupled_gripper, add_finger_joint

NAME = "franka"

# Craig DH rows (a_{i-1} [m], d_i [m], alpha_{i-1} [rad]) for joints 1..7, then the flange.
_DH = (
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -np.pi / 2),
    (0.0, 0.316, np.pi / 2),
    (0.0825, 0.0, np.pi / 2),
    (-0.0825, 0.384, -np.pi / 2),
    (0.0, 0.0, np.pi / 2),
    (0.088, 0.0, np.pi / 2),
)
FLANGE_D = 0.107  # [m] flange along link 7's z
_RANGES = (
    (-2.8973, 2.8973),
    (-1.7628, 1.7628),
    (-2.8973, 2.8973),
    (-3.0718, -0.0698),
    (-2.8973, 2.8973),
    (-0.0175, 3.7525),
    (-2.8973, 2.8973),
)  # [rad]
VELOCITY_LIMITS = (2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61)  # [rad/s]
_MASSES = (4.97, 0.646, 3.228, 3.587, 1.226, 1.666, 0.735)  # [kg] links 1..7 (identified values)
BASE_MASS = 2.9  # [kg] link 0
BASE_TOP = 0.14  # [m] link 0's height
HAND_MASS = 0.73  # [kg]
HAND_HALF = (0.025, 0.1, 0.03)  # [m] the hand's collision box: 20 cm along the fingers' line (its y)
FINGER_MASS = 0.015  # [kg] each

HOME_ARM_Q = (0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785)  # [rad] the arm's common home configuration
# Where tabletop episodes start: the tool centre 0.5 m in front of the base and 0.12 m above the table,
# pointing straight down with the fingers closing across the base's y axis (the WidowX's start: 0.12 m over
# its workspace centre). Solved once by IK from home (tests/sim/test_panda.py checks the pose it reaches).
READY_ARM_Q = (0.0, 0.2221, 0.0, -2.4011, 0.0, 2.6232, 0.7854)  # [rad]

HAND_YAW = -np.pi / 4  # [rad] the hand on the flange
TCP_OFFSET = 0.1034  # [m] tool centre beyond the flange, along the hand's z
FINGER_Z = 0.0584  # [m] finger bodies along the hand's z
FINGER_RANGE = (0.0, 0.04)  # [m] left finger; the right one mirrors it
PAD_INSET = 0.0  # [m] the pads' inner faces lie on the finger joints' origins: the gap is 2 q

# Position servo gains per joint: stiffness [N m/rad], damping [N m s/rad], torque limit [N m].
_KP = (4500.0, 4500.0, 3500.0, 3500.0, 2000.0, 2000.0, 2000.0)
_KV = (450.0, 450.0, 350.0, 350.0, 200.0, 200.0, 200.0)
_FORCE = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)
_ARMATURE = 0.1  # [kg m^2] reflected rotor inertia
_FINGER_KP = 1000.0  # [N/m]: a 1.5 cm spoon handle is squeezed with about 7 N per pad
_FINGER_FORCE = 70.0  # [N] the hand's continuous grasp force

# Collision shapes per link (body frame): capsule radius [m] around the segment to the next joint, and the
# joint housing's radius and half length along the joint axis.
_LINK_RADIUS = (0.06, 0.06, 0.055, 0.055, 0.05, 0.045, 0.04)
_HOUSING = (
    (0.06, 0.07),
    (0.06, 0.07),
    (0.055, 0.06),
    (0.055, 0.06),
    (0.05, 0.05),
    (0.045, 0.05),
    (0.04, 0.05),
)
COLLISION_GROUP = 3  # not drawn: the visual meshes show the arm
VISUAL_GROUP = 1
# Arm geoms collide with the world and the objects (contype 1) but not with each other (contype 2 against
# conaffinity 1): neighbouring links' shells overlap at the joints, which the real arm's do not.
_ARM_CONTYPE, _ARM_CONAFFINITY = 2, 1

WHITE = (0.93, 0.93, 0.92, 1.0)
DARK = (0.15, 0.15, 0.16, 1.0)
PAD_RGBA = (0.25, 0.25, 0.27, 1.0)


def _link_frames() -> list[tuple[np.ndarray, np.ndarray]]:
    """(position, quaternion w-first) of links 1..7 in their parents, from the DH table."""
    frames = []
    for a, d, alpha in _DH:
        pos = np.array([a, -np.sin(alpha) * d, np.cos(alpha) * d])
        quat = np.array([np.cos(alpha / 2), np.sin(alpha / 2), 0.0, 0.0])
        frames.append((pos, quat))
    return frames


def _segment_mesh(end, radius: float, housing: tuple[float, float]) -> trimesh.Trimesh:
    """A link's look: a housing around the joint axis (z) and a capsule to the next joint at `end`."""
    r_h, half_h = housing
    parts = [trimesh.creation.cylinder(radius=r_h, height=2 * half_h, sections=32)]
    length = float(np.linalg.norm(end))
    if length > 1e-6:
        cap = trimesh.creation.capsule(height=length, radius=radius * 0.92, count=[24, 12])
        cap.apply_translation([0, 0, length / 2])
        cap.apply_transform(trimesh.geometry.align_vectors([0, 0, 1], np.asarray(end) / length))
        parts.append(cap)
    return trimesh.util.concatenate(parts)


def _hand_mesh() -> trimesh.Trimesh:
    """The hand's look: a rounded body across the fingers' line and the flange disc under it."""
    body = trimesh.creation.capsule(height=0.15, radius=0.028, count=[24, 12])
    body.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    body.apply_translation([0, 0, 0.03])
    disc = trimesh.creation.cylinder(radius=0.04, height=0.012, sections=32)
    disc.apply_translation([0, 0, 0.006])
    return trimesh.util.concatenate([body, disc])


def _add_mesh_geom(spec: mujoco.MjSpec, body: mujoco.MjsBody, name: str, mesh: trimesh.Trimesh, rgba) -> None:
    spec.add_mesh(name=name, uservert=mesh.vertices.ravel().tolist(), userface=mesh.faces.ravel().tolist())
    body.add_geom(
        name=f"{name}_visual",
        type=mujoco.mjtGeom.mjGEOM_MESH,
        meshname=name,
        rgba=list(rgba),
        contype=0,
        conaffinity=0,
        group=VISUAL_GROUP,
        mass=0.0,
        density=0.0,
    )


def _add_collision(body: mujoco.MjsBody, mass: float, **geom) -> None:
    body.add_geom(
        contype=_ARM_CONTYPE,
        conaffinity=_ARM_CONAFFINITY,
        group=COLLISION_GROUP,
        mass=mass,
        rgba=[0.5, 0.5, 0.5, 1.0],
        **geom,
    )


def add_panda(spec: mujoco.MjSpec, parent: mujoco.MjsBody, pos=(0, 0, 0), prefix: str = "") -> ArmInfo:
    """Add the arm to `spec` under `parent` at `pos`; return its names. Sets radians on the compiler."""
    spec.compiler.degree = False  # the tables are in radians; MjSpec defaults to degrees
    p = prefix
    base = parent.add_body(name=f"{p}link0", pos=list(pos))
    _add_collision(
        base,
        BASE_MASS,
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[0.07, BASE_TOP / 2, 0],
        pos=[0, 0, BASE_TOP / 2],
    )
    _add_mesh_geom(spec, base, f"{p}link0", _segment_mesh([0, 0, BASE_TOP], 0.07, (0.075, 0.0)), WHITE)
    frames = _link_frames()
    # Each link's shell runs to the next joint; link 1's runs down to the base's top, link 7's to the flange.
    ends = [
        np.array([0.0, 0.0, BASE_TOP - _DH[0][1]]),
        *(frames[i][0] for i in range(2, 7)),
        np.array([0, 0, FLANGE_D]),
    ]
    body = base
    for i, ((link_pos, link_quat), end) in enumerate(zip(frames, ends, strict=True)):
        name = f"{p}link{i + 1}"
        body = body.add_body(name=name, pos=link_pos.tolist(), quat=link_quat.tolist(), gravcomp=1.0)
        body.add_joint(
            name=f"{p}joint{i + 1}",
            type=mujoco.mjtJoint.mjJNT_HINGE,
            axis=[0, 0, 1],
            range=list(_RANGES[i]),
            limited=mujoco.mjtLimited.mjLIMITED_TRUE,
            armature=_ARMATURE,
            damping=0.0,
        )
        r_h, half_h = _HOUSING[i]
        has_shell = np.linalg.norm(end) > 1e-6  # link 5 has none: joint 6 sits on joint 5's axis
        # The housing carries the link's mass where it has no shell.
        housing_mass = 0.4 * _MASSES[i] if has_shell else _MASSES[i]
        _add_collision(body, housing_mass, type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[r_h, half_h, 0])
        if has_shell:
            _add_collision(
                body,
                0.6 * _MASSES[i],
                type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                fromto=[0, 0, 0, *end],
                size=[_LINK_RADIUS[i], 0, 0],
            )
        _add_mesh_geom(
            spec, body, name, _segment_mesh(end, _LINK_RADIUS[i], _HOUSING[i]), DARK if i % 2 else WHITE
        )
        act = spec.add_actuator(
            name=f"{p}actuator{i + 1}", target=f"{p}joint{i + 1}", trntype=mujoco.mjtTrn.mjTRN_JOINT
        )
        act.set_to_position(kp=_KP[i], kv=_KV[i])
        act.ctrlrange = list(_RANGES[i])
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcerange = [-_FORCE[i], _FORCE[i]]
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE

    hand = body.add_body(
        name=f"{p}hand",
        pos=[0, 0, FLANGE_D],
        quat=[np.cos(HAND_YAW / 2), 0, 0, np.sin(HAND_YAW / 2)],
        gravcomp=1.0,
    )
    _add_collision(
        hand, HAND_MASS, type=mujoco.mjtGeom.mjGEOM_BOX, size=list(HAND_HALF), pos=[0, 0, HAND_HALF[2]]
    )
    _add_mesh_geom(spec, hand, f"{p}hand", _hand_mesh(), WHITE)
    # Site x = hand z (approach), y = -hand y (along the closing line), z = hand x: a half turn about the
    # hand's (x + z) axis. With y this way round the home wrist (joint 7 at pi/4) is the expert's yaw 0, and
    # joint 7 has a quarter turn of room either way for the grasp yaws.
    hand.add_site(
        name=f"{p}tcp",
        pos=[0, 0, TCP_OFFSET],
        quat=[0, np.sqrt(0.5), 0, np.sqrt(0.5)],
        size=[0.004, 0, 0],
        rgba=[1, 0, 0, 0],
    )
    pad_z = TCP_OFFSET - FINGER_Z  # the pads centre on the tool centre's height
    for side, sign in (("left", 1.0), ("right", -1.0)):
        finger = hand.add_body(name=f"{p}{side}_finger", pos=[0, 0, FINGER_Z], gravcomp=1.0)
        add_finger_joint(finger, f"{p}finger_joint_{side}", sign, FINGER_RANGE)
        # The finger's stem, outside the pad's line, and its pad, whose inner face is the joint's origin.
        finger.add_geom(
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.011, 0.006, 0.017],
            pos=[0, sign * 0.012, 0.017],
            mass=FINGER_MASS * 0.6,
            rgba=list(WHITE),
            contype=_ARM_CONTYPE,
            conaffinity=_ARM_CONAFFINITY,
        )
        finger.add_geom(
            name=f"{p}{side}_pad",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.011, 0.006, 0.013],
            pos=[0, sign * 0.006, pad_z],
            mass=FINGER_MASS * 0.4,
            rgba=list(PAD_RGBA),
            contype=_ARM_CONTYPE,
            conaffinity=_ARM_CONAFFINITY,
            **PAD_CONTACT,
        )
    add_coupled_gripper(
        spec, p, f"{p}finger_joint_left", f"{p}finger_joint_right", FINGER_RANGE, _FINGER_KP, _FINGER_FORCE
    )
    return panda_info(prefix)


def panda_info(prefix: str = "") -> ArmInfo:
    """The names and numbers of an arm added with `add_panda(..., prefix=prefix)`."""
    p = prefix
    return ArmInfo(
        name=NAME,
        base_body=f"{p}link0",
        arm_joints=tuple(f"{p}joint{i}" for i in range(1, 8)),
        finger_joints=(f"{p}finger_joint_left", f"{p}finger_joint_right"),
        arm_actuators=tuple(f"{p}actuator{i}" for i in range(1, 8)),
        gripper_actuator=f"{p}gripper",
        tcp_site=f"{p}tcp",
        gripper_body=f"{p}hand",
        finger_bodies=(f"{p}left_finger", f"{p}right_finger"),
        home_arm_q=HOME_ARM_Q,
        ready_arm_q=READY_ARM_Q,
        finger_closed=FINGER_RANGE[0],
        finger_open=FINGER_RANGE[1],
        pad_inset=PAD_INSET,
        velocity_limits=VELOCITY_LIMITS,
        # On the hand's side, looking along the approach direction and slightly toward the fingers: the
        # WidowX's wrist camera in this hand's axes (its gripper z is this hand's -x).
        wrist_camera_pos=(-0.07, 0.0, 0.04),
        wrist_camera_xyaxes=(0.0, 1.0, 0.0, 0.94, 0.0, -0.34),
    )
