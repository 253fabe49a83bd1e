"""Evaluation protocols of the Bridge envs (docs/protocols.md): the episode cap, the grasp test and the
reference point of the success rule, onevla (the default) against simpler (SimplerEnv's)."""

import mujoco
import numpy as np
import pytest

from onevla.sim import contracts as C
from onevla.sim.bridge.env import SIMPLER_GRASP_MAX_ANGLE, SIMPLER_GRASP_MIN_IMPULSE, SUCCESS_XY_MARGIN
from onevla.sim.bridge.expert import BridgeExpert
from onevla.sim.bridge.objects import OBJECTS
from onevla.sim.bridge.tasks import TASKS

TASK_NAMES = tuple(TASKS)
# SimplerEnv's max_episode_steps of each task's env (put_on_in_scene); the OneVLA release caps all at 120.
SIMPLER_CAPS = {
    "PutSpoonOnTowel": 60,
    "PutCarrotOnPlate": 60,
    "StackGreenOnYellow": 60,
    "PutEggplantInBasket": 120,
}
PROTOCOL_KWARGS = {
    C.PROTOCOL_ONEVLA: {},
    C.PROTOCOL_SIMPLER: {"protocol": C.PROTOCOL_SIMPLER},
}  # onevla: default
SETTLE = 150  # physics steps (0.3 s) for a hand-placed object to come to rest


def _env(shared_env, task_name: str, protocol: str, **kwargs):
    """The task's env on the benchmark split under `protocol` (onevla through the default), reset to
    configuration 0."""
    env = shared_env(
        TASKS[task_name].env_id("WidowX"), split="benchmark", **PROTOCOL_KWARGS[protocol], **kwargs
    )
    env.reset(seed=0)
    return env


def _action(gripper: float = C.GRIPPER_OPEN, dz: float = 0.0) -> np.ndarray:
    a = np.zeros(C.ACTION_DIM, dtype=np.float32)
    a[C.ACTION_NAMES.index("dz")] = dz
    a[C.GRIPPER_INDEX] = gripper
    return a


def _opening_directions(u) -> tuple[np.ndarray, np.ndarray]:
    """World directions in which the left and the right finger open (SimplerEnv: +y and -y of their links)."""
    d = u.data
    return d.xmat[u._left_finger].reshape(3, 3)[:, 1], -d.xmat[u._right_finger].reshape(3, 3)[:, 1]


def _angles_to_opening(u, name: str) -> list[float]:
    """[deg] each finger's contact impulse from `name` against its opening direction (nan without one)."""
    out = []
    for impulse, opening in zip(u.finger_impulses(name), _opening_directions(u), strict=True):
        norm = np.linalg.norm(impulse)
        out.append(float(np.degrees(np.arccos(impulse @ opening / norm))) if norm > 0 else float("nan"))
    return out


# --- episode caps --------------------------------------------------------------------------------------
@pytest.mark.parametrize("protocol", C.MANI_PROTOCOLS)
@pytest.mark.parametrize("task_name", TASK_NAMES)
def test_episode_cap_is_the_protocols_cap_of_the_task(shared_env, task_name, protocol):
    env = _env(shared_env, task_name, protocol)
    _, info = env.reset(seed=0)
    expected = SIMPLER_CAPS[task_name] if protocol == C.PROTOCOL_SIMPLER else 120
    assert info[C.INFO_PROTOCOL] == protocol  # the default is onevla
    assert info[C.INFO_MAX_STEPS] == expected == env.unwrapped.config.max_steps
    assert env.unwrapped.layout_dict()["config"]["max_steps"] == expected  # what a dataset's scene records


def test_simpler_episode_truncates_at_its_cap(shared_env):
    env = _env(shared_env, "PutSpoonOnTowel", C.PROTOCOL_SIMPLER)
    truncated, steps = False, 0
    while not truncated:
        _, _, terminated, truncated, info = env.step(_action())
        steps += 1
        assert not terminated
    assert steps == info[C.INFO_ELAPSED_STEPS] == 60


@pytest.mark.parametrize("protocol", C.MANI_PROTOCOLS)
def test_explicit_max_steps_overrides_the_protocols_cap(make_env, protocol):
    env = make_env(TASKS["PutEggplantInBasket"].env_id("WidowX"), max_steps=5, **PROTOCOL_KWARGS[protocol])
    _, info = env.reset(seed=0)
    assert info[C.INFO_MAX_STEPS] == 5
    for step in range(1, 6):
        _, _, _, truncated, info = env.step(_action())
        assert truncated == (step == 5)


# --- grasp test ----------------------------------------------------------------------------------------
def test_each_finger_opens_along_its_body_y_axis_left_plus_right_minus(shared_env):
    """The sign convention SimplerEnv's test relies on: opening moves the left finger along +y of its body
    and the right one along -y of its body."""
    env = _env(shared_env, "StackGreenOnYellow", C.PROTOCOL_SIMPLER)
    u = env.unwrapped
    for _ in range(2):
        env.step(_action(C.GRIPPER_CLOSED))
    closed = u.data.xpos[u._left_finger].copy(), u.data.xpos[u._right_finger].copy()
    for _ in range(2):
        env.step(_action(C.GRIPPER_OPEN))
    left_open, right_open = _opening_directions(u)
    assert (u.data.xpos[u._left_finger] - closed[0]) @ left_open > 0.015  # [m] (the travel is 22 mm)
    assert (u.data.xpos[u._right_finger] - closed[1]) @ right_open > 0.015


@pytest.mark.parametrize("task_name", TASK_NAMES)
def test_expert_grasp_is_a_grasp_under_both_tests(shared_env, task_name):
    """Through the expert's lift and carry: at every step SimplerEnv's impulse test (the simpler env's info)
    agrees with the contact test (both fingers touching, the onevla protocol's), and both hold."""
    env = _env(shared_env, task_name, C.PROTOCOL_SIMPLER)
    u = env.unwrapped
    obs, _ = env.reset(seed=0)
    expert = BridgeExpert(u)
    expert.reset(0)
    held = set()
    for _ in range(40):
        step = expert.act(obs)
        obs, _, _, _, info = env.step(step.action)
        if step.phase in ("lift", "carry"):
            assert info["is_src_obj_grasped"] and u.fingers_touching(u.task.source) == 2, step.phase
            # [deg] the object pushes the fingers open (the spoon's arched handle tilts its impulses most,
            # to 31 degrees on this configuration; the other sources stay under 8)
            assert max(_angles_to_opening(u, u.task.source)) < 0.7 * SIMPLER_GRASP_MAX_ANGLE
            held.add(step.phase)
    assert held == {"lift", "carry"}


def _press_down(env, source: str, gripper: float) -> dict:
    """The source on the table right under the gripper (its long axis along the fingers' axis, so an open
    gripper's fingertips land on it too), then the gripper, closed or open, pushed down onto it until both
    fingertips touch it and two steps more. -> the last info"""
    u = env.unwrapped
    env.reset(seed=0)
    for _ in range(2):  # the fingers reach their command
        env.step(_action(gripper))
    tcp, R_tcp = u.tcp_pose()
    u.set_object_pose(
        source, [tcp[0], tcp[1], OBJECTS[source].rest_height + 0.001], np.arctan2(R_tcp[1, 1], R_tcp[0, 1])
    )
    for _ in range(SETTLE):
        mujoco.mj_step(u.model, u.data)
    mujoco.mj_forward(u.model, u.data)
    more = None
    for _ in range(16):
        _, _, _, _, info = env.step(_action(gripper, dz=-0.01))
        if more is None and u.fingers_touching(source) == 2:
            more = 2
        elif more is not None:
            more -= 1
            if more == 0:
                return info
    raise AssertionError("the fingertips never both touched the source")


@pytest.mark.parametrize("gripper", [C.GRIPPER_CLOSED, C.GRIPPER_OPEN], ids=["closed", "open"])
@pytest.mark.parametrize("task_name", ["PutCarrotOnPlate", "PutEggplantInBasket"])
def test_fingertips_pressing_down_are_a_grasp_only_under_the_contact_test(shared_env, task_name, gripper):
    """The same pushes in an onevla and a simpler env (the protocol changes no dynamics): both fingertips
    press on the source, so the contact test calls it a grasp; their impulses point up, about 90 degrees
    from the opening directions, so SimplerEnv's test does not."""
    source = TASKS[task_name].source
    onevla, simpler = (_env(shared_env, task_name, p) for p in C.MANI_PROTOCOLS)
    info_onevla, info_simpler = _press_down(onevla, source, gripper), _press_down(simpler, source, gripper)
    np.testing.assert_array_equal(onevla.unwrapped.physics_state(), simpler.unwrapped.physics_state())
    assert simpler.unwrapped.fingers_touching(source) == 2
    assert info_onevla["is_src_obj_grasped"]
    assert not info_simpler["is_src_obj_grasped"]
    assert min(_angles_to_opening(simpler.unwrapped, source)) > SIMPLER_GRASP_MAX_ANGLE


@pytest.mark.parametrize("side", ["left", "right"])
def test_one_finger_touching_is_not_a_grasp_under_either_test(shared_env, side):
    """The cube hand-placed between the open fingers, pressed 1 mm into one pad: that finger's impulse is
    along its opening direction (its half of SimplerEnv's test holds), the other finger has none."""
    for protocol in C.MANI_PROTOCOLS:
        env = _env(shared_env, "StackGreenOnYellow", protocol)
        u = env.unwrapped
        tcp, R_tcp = u.tcp_pose()  # the ready pose: gripper open, pointing down, 12 cm above the table
        opening_base = {"left": R_tcp[:, 1], "right": -R_tcp[:, 1]}[side]  # the fingers slide along tcp y
        pad_face = u.arm.finger_open - u.arm.pad_inset  # [m] from the tcp to each pad's inner face
        into_pad = pad_face - OBJECTS["green_cube"].half_extents[1] + 0.001
        faces_pads = np.arctan2(R_tcp[1, 1], R_tcp[0, 1])  # the cube's x axis along the fingers' axis
        u.set_object_pose("green_cube", tcp + into_pad * opening_base, faces_pads)
        assert u.fingers_touching("green_cube") == 1
        impulses = u.finger_impulses("green_cube")
        pushed = 0 if side == "left" else 1
        assert np.linalg.norm(impulses[pushed]) >= SIMPLER_GRASP_MIN_IMPULSE
        assert _angles_to_opening(u, "green_cube")[pushed] < SIMPLER_GRASP_MAX_ANGLE / 2
        assert not impulses[1 - pushed].any()
        assert not u.evaluate()["is_src_obj_grasped"], protocol


# --- success reference point ---------------------------------------------------------------------------
@pytest.mark.parametrize("com_outside", [True, False], ids=["com-outside", "origin-outside"])
def test_source_at_the_rim_succeeds_by_the_protocols_reference_point(shared_env, com_outside):
    """The spoon's centre of mass lies 5 mm from its body origin, toward the bowl. Laid radially across the
    edge of the towel's success disc with the two points 2.7 mm either side of the rim: the onevla protocol
    judges the origin and the simpler one the centre of mass."""
    results = {}
    for protocol in C.MANI_PROTOCOLS:
        u = _env(shared_env, "PutSpoonOnTowel", protocol).unwrapped
        spoon = u._body["spoon"]
        com_obj = u.model.body_ipos[spoon][:2]  # [m] centre of mass in the spoon's frame
        offset = float(np.linalg.norm(com_obj))
        assert offset > 0.005  # 5.2 mm
        towel, _ = u.object_pose("towel")
        radius = np.linalg.norm(OBJECTS["towel"].half_extents[:2]) + SUCCESS_XY_MARGIN
        direction = np.array([np.cos(0.3), np.sin(0.3)])  # base frame, from the towel's centre
        yaw = np.arctan2(direction[1], direction[0]) - np.arctan2(com_obj[1], com_obj[0])  # com outward
        origin_at = radius - offset / 2 if com_outside else radius + offset / 2
        z = towel[2] + OBJECTS["towel"].half_extents[2] + OBJECTS["spoon"].half_extents[2]
        xy = towel[:2] + origin_at * direction
        u.set_object_pose("spoon", [xy[0], xy[1], z], yaw if com_outside else yaw + np.pi)
        origin_dist = np.linalg.norm(u.object_pose("spoon")[0][:2] - towel[:2])
        com_dist = np.linalg.norm(u._com_pos_base("spoon")[:2] - u._com_pos_base("towel")[:2])
        assert (origin_dist < radius < com_dist) if com_outside else (com_dist < radius < origin_dist)
        results[protocol] = u.evaluate()["src_on_target"]
    assert results == {C.PROTOCOL_ONEVLA: com_outside, C.PROTOCOL_SIMPLER: not com_outside}


@pytest.mark.parametrize("task_name", TASK_NAMES)
def test_source_resting_on_target_is_on_target_under_the_simpler_protocol(shared_env, task_name):
    """The centres of mass serve as well as the origins where the source lies on the target (the basket's
    sits 1 cm above its floor, inside the 6 cm tolerance)."""
    u = _env(shared_env, task_name, C.PROTOCOL_SIMPLER).unwrapped
    task = u.task
    tgt, _ = u.object_pose(task.target)
    top = tgt[2] + OBJECTS[task.target].half_extents[2]
    u.set_object_pose(task.source, [tgt[0], tgt[1], top + OBJECTS[task.source].rest_height + 0.001])
    for _ in range(SETTLE):
        mujoco.mj_step(u.model, u.data)
    mujoco.mj_forward(u.model, u.data)
    assert u.evaluate()["src_on_target"]


# --- recording -----------------------------------------------------------------------------------------
def test_generate_records_under_the_default_protocol(tmp_path):
    """`onevla generate` has no protocol field: its envs take the default, onevla, at generate's own cap."""
    from onevla.sim.recording.generate import GenerateConfig
    from onevla.sim.registry import get_suite

    config = GenerateConfig(tasks=("PutEggplantInBasket",), out=str(tmp_path / "data"))
    env_config = get_suite("bridge").env_config(config.items()[0][0], config)
    assert "protocol" not in config.env_kwargs()
    assert env_config.protocol == C.PROTOCOL_ONEVLA and env_config.max_steps == C.MANI_MAX_STEPS
