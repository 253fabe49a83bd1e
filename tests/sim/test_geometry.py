"""The objects at SimplerEnv's Bridge sizes (geometry version 2), and what those sizes decide at the rim of
the success discs: hand-placed poses under both protocols."""

import mujoco
import numpy as np
import pytest

from onevla.sim import contracts as C
from onevla.sim.bridge.env import SUCCESS_XY_MARGIN
from onevla.sim.bridge.expert import BridgeExpert
from onevla.sim.bridge.objects import OBJECTS, add_object
from onevla.sim.bridge.tasks import TASKS

# [m] full sizes of SimplerEnv's models (ManiSkill2_real2sim info_bridge_custom_v0.json bounding boxes);
# the basket is the eggplant task's target plane, dummy_sink_target_plane (13 x 8 cm; its height is ours).
SIMPLER_SIZES = {
    "spoon": (0.14, 0.0346, 0.026),
    "towel": (0.10, 0.10, 0.01),
    "carrot": (0.115, 0.032, 0.038),
    "plate": (0.11, 0.11, 0.006),
    "green_cube": (0.03, 0.03, 0.03),
    "yellow_cube": (0.03, 0.03, 0.03),
    "eggplant": (0.078, 0.0374, 0.038),
}
SETTLE = 250  # physics steps (0.5 s) for a hand-placed object to come to rest


def _bounding_box(name: str) -> tuple[np.ndarray, np.ndarray]:
    """Lowest and highest corner  [m] of every geom of object `name` (visual ones too), in its frame."""
    spec = mujoco.MjSpec()
    add_object(spec, OBJECTS[name], name)
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
    points = []
    for g in range(model.ngeom):
        centre, half = model.geom_aabb[g, :3], model.geom_aabb[g, 3:]
        points.append((corners * half + centre) @ data.geom_xmat[g].reshape(3, 3).T + data.geom_xpos[g])
    points = np.concatenate(points) - data.xpos[1]
    return points.min(axis=0), points.max(axis=0)


@pytest.mark.parametrize("name", sorted(SIMPLER_SIZES))
def test_reference_boxes_are_simplerenvs_sizes_and_the_bodies_fill_them(name):
    """The success rule's box is SimplerEnv's to 1 mm, and the built object fills it to 2 mm a side."""
    half = np.array(OBJECTS[name].half_extents)
    np.testing.assert_allclose(2 * half, SIMPLER_SIZES[name], atol=0.001)
    low, high = _bounding_box(name)
    np.testing.assert_allclose(low, -half, atol=0.002)
    np.testing.assert_allclose(high, half, atol=0.002)


def test_target_discs_have_simplerenvs_radii():
    """The xy radius of each target's success disc, ||half_xy|| + 3 mm: towel 7.4, plate 8.1, the
    eggplant's plane 7.9 cm, the yellow cube 2.4 cm (they were 10.2, 11.6, 9.5 and 2.4 cm in version 1)."""
    radius = {t.target: np.linalg.norm(OBJECTS[t.target].half_extents[:2]) + SUCCESS_XY_MARGIN
              for t in TASKS.values()}  # fmt: skip
    np.testing.assert_allclose(
        [radius["towel"], radius["plate"], radius["basket"], radius["yellow_cube"]],
        [0.0737, 0.0808, 0.0793, 0.0242],
        atol=0.0002,
    )
    assert C.BRIDGE_GEOMETRY_VERSION == 2


@pytest.mark.parametrize("name", sorted(SIMPLER_SIZES))
def test_each_object_rests_where_it_is_placed(shared_env, name):
    """Set down on the table at its rest height, an object stays put and level: no part of the new shapes
    (the spoon's arch, the carrot's raised leaves) tips it."""
    task = next(t for t in TASKS.values() if name in (t.source, t.target))
    u = shared_env(task.env_id(), split="benchmark").unwrapped
    u.reset(seed=0)
    other = task.target if name == task.source else task.source
    u.set_object_pose(other, [0.30, 0.20, OBJECTS[other].rest_height + 0.001])  # out of the way
    u.set_object_pose(name, [0.30, -0.02, OBJECTS[name].rest_height + 0.001], 0.3)
    for _ in range(SETTLE):
        mujoco.mj_step(u.model, u.data)
    pos, yaw = u.object_pose(name)
    np.testing.assert_allclose(pos, [0.30, -0.02, OBJECTS[name].rest_height], atol=0.002)
    assert abs(yaw - 0.3) < 0.02
    body = u.model.body(name).id
    assert u.data.xmat[body].reshape(3, 3)[2, 2] > np.cos(np.radians(2))  # level to 2 degrees


@pytest.mark.parametrize("protocol", C.MANI_PROTOCOLS)
@pytest.mark.parametrize("beyond", [False, True])
def test_spoon_on_the_table_beside_the_towel_counts_only_within_the_disc(make_env, protocol, beyond):
    """SimplerEnv's rule has no contact test for the spoon, so a spoon lying on the table beside the towel,
    its centre inside the towel's 7.4 cm disc, counts under both protocols, in SimplerEnv as here; 1.5 cm
    further out, where the 10.2 cm disc of the first geometry still reached, it does not."""
    u = make_env(TASKS["PutSpoonOnTowel"].env_id(), split="benchmark", protocol=protocol).unwrapped
    u.reset(seed=0)
    towel, _ = u.object_pose("towel")
    # Along the towel's +x side, the spoon's long axis parallel to it (so origin and centre of mass are
    # equally far from the towel's centre), 3 mm clear of the cloth.
    gap = OBJECTS["towel"].half_extents[0] + OBJECTS["spoon"].half_extents[1] + (0.018 if beyond else 0.003)
    u.set_object_pose("spoon", [towel[0] + gap, towel[1], OBJECTS["spoon"].rest_height + 0.001], np.pi / 2)
    for _ in range(SETTLE):
        mujoco.mj_step(u.model, u.data)
    spoon, _ = u.object_pose("spoon")
    assert spoon[2] < OBJECTS["spoon"].rest_height + 0.002  # on the table, not on the towel
    radius = np.linalg.norm(OBJECTS["towel"].half_extents[:2]) + SUCCESS_XY_MARGIN
    assert (np.linalg.norm(spoon[:2] - towel[:2]) > radius) == beyond
    assert u.evaluate()["src_on_target"] == (not beyond)


@pytest.mark.parametrize("protocol", C.MANI_PROTOCOLS)
def test_carrot_held_above_the_plate_is_on_target_only_within_the_z_gap_and_never_released(
    make_env, mani_action, protocol
):
    """The expert carries the carrot over the plate and stops where it would let go (about 2 cm above it);
    from there the arm lifts it 1.2 cm and lowers it in 4 mm steps, still held. It is judged on target
    exactly when the z gap is at most 2 cm, and released_success stays False while it is held."""
    env = make_env(TASKS["PutCarrotOnPlate"].env_id(), split="benchmark", protocol=protocol)
    u = env.unwrapped
    obs, _ = env.reset(seed=3)
    expert = BridgeExpert(u)
    expert.reset(u.episode_seed)
    for _ in range(80):
        step = expert.act(obs)
        if step.phase == "release":  # not executed: the carrot stays in the fingers
            break
        obs, *_ = env.step(step.action)
    judged = []
    for dz in (0.006, 0.006, *[-0.004] * 6):
        obs, _, _, _, info = env.step(mani_action(dz=dz, gripper=C.GRIPPER_CLOSED))
        src, plate = u.object_pose("carrot")[0], u.object_pose("plate")[0]
        gap = src[2] - plate[2] - OBJECTS["plate"].half_extents[2] - OBJECTS["carrot"].half_extents[2]
        assert info["is_src_obj_grasped"] and not info["released_success"]
        assert np.linalg.norm(src[:2] - plate[:2]) < 0.01
        judged.append((gap, bool(u.evaluate()["src_on_target"])))
    assert judged[1][0] > 0.02 + 0.003 and judged[-1][0] < 0.02 - 0.003, judged  # it crossed the bound
    # Judged on origins (onevla) or centres of mass (simpler; the carrot's lies 3 mm below its origin).
    slack = 0.0 if protocol == C.PROTOCOL_ONEVLA else 0.003
    assert all(on == (gap <= 0.02) for gap, on in judged if abs(gap - 0.02) > slack), judged


def test_scene_descriptions_record_the_geometry_version_of_their_suite(shared_env):
    bridge = shared_env(TASKS["PutSpoonOnTowel"].env_id(), split="benchmark").unwrapped
    bridge.reset(seed=0)
    assert bridge.layout_dict()[C.SCENE_GEOMETRY_VERSION] == C.BRIDGE_GEOMETRY_VERSION == 2
    nav = shared_env("OneVLA/Nav-R2R-v0", cameras=(C.CAM_EGO,)).unwrapped
    nav.reset(seed=0)
    assert nav.layout_dict()[C.SCENE_GEOMETRY_VERSION] == C.NAV_GEOMETRY_VERSION == 1


def test_geometry_mismatch_names_each_suites_old_episodes_and_passes_current_ones():
    from onevla.sim.data import schema as S
    from onevla.sim.data.reader import geometry_mismatch

    def row(suite, scene):
        return {S.EP_SUITE: suite, S.EP_SCENE: scene}

    current = [row("bridge", {C.SCENE_GEOMETRY_VERSION: 2}), row("r2r", {C.SCENE_GEOMETRY_VERSION: 1})]
    assert geometry_mismatch(current) is None
    assert geometry_mismatch([row("rxr", {"config": {}})]) is None  # navigation without the field: version 1
    old = [row("bridge", {C.SCENE_GEOMETRY_VERSION: 2}), row("bridge", {"config": {}}), row("bridge", "{}")]
    message = geometry_mismatch(old)
    assert "2 of 3 episodes (the first: episode 1) were recorded with bridge geometry version 1" in message
    assert "this code builds version 2" in message and "onevla generate" in message
