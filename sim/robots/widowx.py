"""WidowX 250 6-DoF (Interbotix wx250s), the arm of Bridge and SimplerEnv, built with `mujoco.MjSpec`.

Kinematics and limits are the arm's published ones (`_CHAIN`). Collision geometry is made of primitives
(capsules and boxes); masses sum to about 2.2 kg. Gains follow SimplerEnv's tuned WidowX (stiffness about
1000) rather than Menagerie's kp 50, which sags about 25 mm under gravity; such gains need `implicitfast`,
which the scene sets. The two fingers are coupled by an equality constraint and driven by one position
actuator.
"""

import mujoco

from onevla.sim.robots.base import PAD_CONTACT, ArmInfo, add_coupled_gripper, add_finger_joint

NAME = "widowx"

# (body, offset from parent [m], joint, axis, range [rad], mass [kg], capsule end in body frame [m], radius)
_CHAIN = (
    ("shoulder_link", (0, 0, 0.072), "waist", (0, 0, 1), (-3.14158, 3.14158), 0.48, None, 0.04),
    (
        "upper_arm_link",
        (0, 0, 0.03865),
        "shoulder",
        (0, 1, 0),
        (-1.88496, 1.98968),
        0.54,
        (0.04975, 0, 0.25),
        0.025,
    ),
    (
        "upper_forearm_link",
        (0.04975, 0, 0.25),
        "elbow",
        (0, 1, 0),
        (-2.14675, 1.6057),
        0.36,
        (0.175, 0, 0),
        0.022,
    ),
    (
        "lower_forearm_link",
        (0.175, 0, 0),
        "forearm_roll",
        (1, 0, 0),
        (-3.14158, 3.14158),
        0.28,
        (0.075, 0, 0),
        0.02,
    ),
    ("wrist_link", (0.075, 0, 0), "wrist_angle", (0, 1, 0), (-1.74533, 2.14675), 0.12, (0.065, 0, 0), 0.018),
    ("gripper_link", (0.065, 0, 0), "wrist_rotate", (1, 0, 0), (-3.14158, 3.14158), 0.2, None, None),
)

HOME_ARM_Q = (0.0, -0.96, 1.16, 0.0, -0.3, 0.0)  # [rad] waist .. wrist_rotate: the arm's home configuration
# Where episodes start: SimplerEnv's Bridge reset pose, with the wrist angle trimmed so the gripper points
# straight down (shoulder + elbow + wrist angle = pi/2); the tool centre is about 0.12 m above the table.
READY_ARM_Q = (0.0, 0.04, 0.22, 0.0, 1.3108, 0.0)  # [rad]
FINGER_OFFSET_X = 0.066  # [m] finger bodies from gripper_link
FINGERTIP_X = 0.042  # [m] fingertip contact points from the finger bodies
FINGER_RANGE = (0.015, 0.037)  # [m] left finger; the right one mirrors it
PAD_INSET = 0.012  # [m] pad inner face from the finger joint origin: gap 6 mm closed, 50 mm open

# Position servo gains per joint: stiffness  [N m/rad], damping  [N m s/rad], force limit  [N m].
# Critically damped or more at the link inertias, settling well inside one 0.2 s control step.
_KP = (1500.0, 2500.0, 2000.0, 800.0, 800.0, 500.0)
_KV = (60.0, 100.0, 80.0, 25.0, 25.0, 15.0)
_FORCE = (100.0, 200.0, 150.0, 50.0, 50.0, 30.0)
_ARMATURE = 0.05  # [kg m^2] reflected rotor inertia of a geared servo; also keeps implicitfast stable
_VELOCITY_LIMIT = 3.14  # [rad/s] per joint, Dynamixel XM series about pi rad/s
_FINGER_KP = 1000.0  # [N/m]: 5 mm squeeze on a 1.5 cm spoon handle grips with about 5 N per pad
_FINGER_FORCE = 20.0  # [N]

LINK_RGBA = (0.12, 0.12, 0.13, 1.0)
PAD_RGBA = (0.35, 0.35, 0.38, 1.0)


def add_widowx(spec: mujoco.MjSpec, parent: mujoco.MjsBody, pos=(0, 0, 0), prefix: str = "") -> ArmInfo:
    """Add the arm to `spec` under `parent` at `pos`; return its names. Sets radians on the compiler."""
    # `_CHAIN` is in radians; MjSpec defaults to degrees, which would shrink every range to a fraction.
    spec.compiler.degree = False
    p = prefix
    base = parent.add_body(name=f"{p}base_link", pos=list(pos))
    base.add_geom(
        name=f"{p}base_geom",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[0.05, 0.05, 0.036],
        pos=[0, 0, 0.036],
        mass=1.0,
        rgba=LINK_RGBA,
    )
    body = base
    for i, (bname, offset, jname, axis, jrange, mass, cap_end, radius) in enumerate(_CHAIN):
        body = body.add_body(name=f"{p}{bname}", pos=list(offset))
        body.add_joint(
            name=f"{p}{jname}",
            type=mujoco.mjtJoint.mjJNT_HINGE,
            axis=list(axis),
            range=list(jrange),
            limited=mujoco.mjtLimited.mjLIMITED_TRUE,
            armature=_ARMATURE,
            damping=0.0,
        )
        if bname == "shoulder_link":
            body.add_geom(
                type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                size=[radius, 0.02, 0],
                pos=[0, 0, 0.02],
                mass=mass,
                rgba=LINK_RGBA,
            )
        elif bname == "gripper_link":
            body.add_geom(
                name=f"{p}palm",
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=[0.02, 0.03, 0.02],
                pos=[0.035, 0, 0],
                mass=mass,
                rgba=LINK_RGBA,
            )
        else:
            body.add_geom(
                type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                fromto=[0, 0, 0, *cap_end],
                size=[radius, 0, 0],
                mass=mass,
                rgba=LINK_RGBA,
            )
        act = spec.add_actuator(name=f"{p}{jname}", target=f"{p}{jname}", trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=_KP[i], kv=_KV[i])
        act.ctrlrange = list(jrange)
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcerange = [-_FORCE[i], _FORCE[i]]
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
    gripper = body
    gripper.add_site(
        name=f"{p}tcp", pos=[FINGER_OFFSET_X + FINGERTIP_X, 0, 0], size=[0.004, 0, 0], rgba=[1, 0, 0, 0.0]
    )
    for side, sign in (("left", 1.0), ("right", -1.0)):
        finger = gripper.add_body(name=f"{p}{side}_finger_link", pos=[FINGER_OFFSET_X, 0, 0])
        add_finger_joint(finger, f"{p}{side}_finger", sign, FINGER_RANGE)
        # The finger's stem (outside the pad) and its pad, whose inner face sits PAD_INSET inside the joint.
        finger.add_geom(
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.012, 0.004, 0.012],
            pos=[0.012, sign * -0.004, 0],
            mass=0.02,
            rgba=LINK_RGBA,
        )
        finger.add_geom(
            name=f"{p}{side}_pad",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.014, 0.004, 0.011],
            pos=[FINGERTIP_X, sign * -(PAD_INSET - 0.004), 0],
            mass=0.01,
            rgba=PAD_RGBA,
            **PAD_CONTACT,
        )
    add_coupled_gripper(
        spec, p, f"{p}left_finger", f"{p}right_finger", FINGER_RANGE, _FINGER_KP, _FINGER_FORCE
    )
    # The fingers' joints travel in the gripper link, so nothing collides between the links of one chain.
    for a, b in (
        ("gripper_link", "left_finger_link"),
        ("gripper_link", "right_finger_link"),
        ("left_finger_link", "right_finger_link"),
    ):
        spec.add_exclude(bodyname1=f"{p}{a}", bodyname2=f"{p}{b}")
    return widowx_info(prefix)


def widowx_info(prefix: str = "") -> ArmInfo:
    """The names and numbers of an arm added with `add_widowx(..., prefix=prefix)`."""
    p = prefix
    joints = tuple(f"{p}{c[2]}" for c in _CHAIN)
    return ArmInfo(
        name=NAME,
        base_body=f"{p}base_link",
        arm_joints=joints,
        finger_joints=(f"{p}left_finger", f"{p}right_finger"),
        arm_actuators=joints,
        gripper_actuator=f"{p}gripper",
        tcp_site=f"{p}tcp",
        gripper_body=f"{p}gripper_link",
        finger_bodies=(f"{p}left_finger_link", f"{p}right_finger_link"),
        home_arm_q=HOME_ARM_Q,
        ready_arm_q=READY_ARM_Q,
        finger_closed=FINGER_RANGE[0],
        finger_open=FINGER_RANGE[1],
        pad_inset=PAD_INSET,
        velocity_limits=(_VELOCITY_LIMIT,) * len(joints),
        # Behind the palm, above it, looking along the gripper's x axis and slightly toward the fingertips.
        wrist_camera_pos=(0.03, 0.0, 0.055),
        wrist_camera_xyaxes=(0.0, 1.0, 0.0, -0.34, 0.0, -0.94),
    )
