"""Episode layouts: the 24 fixed benchmark configurations and the drawn training layouts."""

import itertools

import numpy as np
import pytest

from onevla.errors import SceneError
from onevla.sim.bridge import layouts
from onevla.sim.bridge.layouts import (
    FOOTPRINT_MARGIN,
    GRID_HALF,
    MAX_TRIES,
    N_BENCHMARK,
    TARGET_HALF,
    TRAIN_HALF,
    footprints_overlap,
    sample_layout,
)
from onevla.sim.bridge.scene import MOUNTS
from onevla.sim.bridge.tasks import TASKS

WORKSPACE = MOUNTS["widowx"].workspace  # the layouts the WidowX envs draw
WORKSPACE_CENTER = np.array(WORKSPACE.center)

TASK_NAMES = tuple(TASKS)
TRAIN_SEEDS = range(30)


def _env_id(task_name: str) -> str:
    return TASKS[task_name].env_id("WidowX")


def _in_training_square(pose, half: float = TRAIN_HALF) -> bool:
    return bool(np.all(np.abs(np.array([pose.x, pose.y]) - WORKSPACE_CENTER) <= half + 1e-12))


@pytest.mark.parametrize("task_name", TASK_NAMES)
def test_benchmark_has_24_configurations_identical_across_constructions(shared_env, make_env, task_name):
    env_a, env_b = (
        shared_env(_env_id(task_name), split="benchmark"),
        make_env(_env_id(task_name), split="benchmark"),
    )
    layouts = []
    for seed in range(N_BENCHMARK):
        env_a.reset(seed=seed)
        env_b.reset(seed=seed)
        assert env_a.unwrapped.layout_dict() == env_b.unwrapped.layout_dict()
        layouts.append(env_a.unwrapped.layout)
    assert N_BENCHMARK == 24
    assert [layout.config_index for layout in layouts] == list(range(24))
    configs = {(lo.source.x, lo.source.y, lo.source.yaw, lo.target.x, lo.target.y) for lo in layouts}
    assert len(configs) == 24


@pytest.mark.parametrize("task_name", TASK_NAMES)
def test_benchmark_configurations_are_corner_pairs_of_the_simplerenv_squares(shared_env, task_name):
    """Every ordered pair of distinct corners of each of the task's squares (+-7.5 cm; +-5 and +-10 cm for
    the stack, as SimplerEnv's), with each of its source yaws, once: plain arithmetic, the same on every
    machine."""
    task = TASKS[task_name]
    env = shared_env(_env_id(task_name), split="benchmark")
    expected = set()
    for half in task.benchmark_grid_halves:
        corners = [tuple(np.round(WORKSPACE_CENTER + half * np.array(c), 9))
                   for c in itertools.product((-1, 1), repeat=2)]  # fmt: skip
        expected |= {(s, t, yaw) for s in corners for t in corners if s != t for yaw in task.source_yaws}
    assert len(expected) == N_BENCHMARK
    seen = []
    for seed in range(N_BENCHMARK):
        env.reset(seed=seed)
        lo = env.unwrapped.layout
        assert lo.target.yaw == 0.0
        seen.append((tuple(np.round((lo.source.x, lo.source.y), 9)),
                     tuple(np.round((lo.target.x, lo.target.y), 9)), lo.source.yaw))  # fmt: skip
    assert sorted(seen) == sorted(expected)


def test_stack_benchmark_is_simplerenvs_two_squares_and_the_others_its_one():
    assert TASKS["StackGreenOnYellow"].benchmark_grid_halves == (0.05, 0.1)
    assert TASKS["StackGreenOnYellow"].source_yaws == (0.0,)
    for name in ("PutSpoonOnTowel", "PutCarrotOnPlate", "PutEggplantInBasket"):
        assert TASKS[name].benchmark_grid_halves == (GRID_HALF,) and len(TASKS[name].source_yaws) == 2


@pytest.mark.parametrize("task_name", TASK_NAMES)
def test_benchmark_footprints_never_overlap_and_lie_inside_training_ranges(shared_env, task_name):
    task = TASKS[task_name]
    env = shared_env(_env_id(task_name), split="benchmark")
    for seed in range(N_BENCHMARK):
        env.reset(seed=seed)
        lo = env.unwrapped.layout
        # Margin 0, not the sampler's FOOTPRINT_MARGIN: the spoon turned a quarter turn ends exactly 1 cm
        # from the towel, on that margin's boundary.
        assert not footprints_overlap(task.source, lo.source, task.target, lo.target, margin=0.0)
        assert _in_training_square(lo.source) and _in_training_square(lo.target, TARGET_HALF)
        assert -np.pi / 2 <= lo.source.yaw <= np.pi / 2  # the training yaw range of the source
        for name, pose in ((task.source, lo.source), (task.target, lo.target)):  # not pushed while settling
            pos, _ = env.unwrapped.object_pose(name)
            assert np.linalg.norm(pos[:2] - (pose.x, pose.y)) < 0.005, (seed, name)


@pytest.mark.parametrize("task_name", TASK_NAMES)
def test_full_training_layouts_never_overlap_and_are_reproducible(shared_env, make_env, task_name):
    """30 seeds at level full: no two placed objects overlap (also after the physics settles them), and a
    second env draws the same layout from the same seed."""
    task = TASKS[task_name]
    kwargs = {"split": "train", "randomization": "full"}
    env_a, env_b = shared_env(_env_id(task_name), **kwargs), make_env(_env_id(task_name), **kwargs)
    n_distractors = 0
    for seed in TRAIN_SEEDS:
        env_a.reset(seed=seed)
        env_b.reset(seed=seed)
        assert env_a.unwrapped.layout_dict() == env_b.unwrapped.layout_dict()
        lo = env_a.unwrapped.layout
        placed = {task.source: lo.source, task.target: lo.target, **lo.distractors}
        n_distractors += len(lo.distractors)
        for (name_a, pose_a), (name_b, pose_b) in itertools.combinations(placed.items(), 2):
            assert not footprints_overlap(name_a, pose_a, name_b, pose_b, FOOTPRINT_MARGIN), (
                seed,
                name_a,
                name_b,
            )
        assert _in_training_square(lo.source) and _in_training_square(lo.target, TARGET_HALF)
        for name, pose in placed.items():  # nothing was pushed aside while settling
            pos, _ = env_a.unwrapped.object_pose(name)
            assert np.linalg.norm(pos[:2] - (pose.x, pose.y)) < 0.005, (seed, name)
    assert n_distractors > 0  # level full does place distractors, so their checks ran


@pytest.mark.parametrize("task_name", TASK_NAMES)
def test_where_the_target_stands_says_nothing_about_which_way_the_source_is(task_name):
    """Over 600 drawn layouts the unit directions of source and target from the centre (where the gripper
    starts) are uncorrelated per axis. Drawing both uniformly in one square and rejecting overlaps gave
    -0.6 to -0.7 for the large targets, and a trained model learnt to move away from the target."""
    task = TASKS[task_name]
    src, tgt = [], []
    for seed in range(600):
        lo = sample_layout(task, "low", np.random.default_rng(seed), WORKSPACE)
        src.append((lo.source.x, lo.source.y))
        tgt.append((lo.target.x, lo.target.y))
    u_src, u_tgt = (np.array(v) - WORKSPACE_CENTER for v in (src, tgt))
    u_src /= np.linalg.norm(u_src, axis=1, keepdims=True)
    u_tgt /= np.linalg.norm(u_tgt, axis=1, keepdims=True)
    for axis in range(2):
        assert abs(np.corrcoef(u_src[:, axis], u_tgt[:, axis])[0, 1]) < 0.15, axis
    # Sources still reach the benchmark's corners (both offsets at least 6 cm) in a share of the layouts.
    assert np.mean(np.min(np.abs(np.array(src) - WORKSPACE_CENTER), axis=1) >= 0.06) > 0.03


@pytest.mark.parametrize("task_name", TASK_NAMES)
def test_layout_with_no_room_for_source_and_target_is_a_scene_error_naming_the_task(monkeypatch, task_name):
    """With both placement squares shrunk to the centre, the source always lands on the target: every one of
    the MAX_TRIES draws overlaps, and the sampler says so instead of returning an overlapping layout."""
    monkeypatch.setattr(layouts, "TRAIN_HALF", 0.0)
    monkeypatch.setattr(layouts, "TARGET_HALF", 0.0)
    with pytest.raises(SceneError) as exc:
        sample_layout(TASKS[task_name], "none", np.random.default_rng(0), WORKSPACE)
    message = str(exc.value)
    assert "no non-overlapping layout" in message
    assert task_name in message and f"in {MAX_TRIES} draws" in message


FRANKA = MOUNTS["franka"].workspace


@pytest.mark.parametrize("task_name", TASK_NAMES)
def test_the_franka_benchmark_is_the_widowx_one_scaled_about_its_workspace_centre(task_name):
    task = TASKS[task_name]
    for index in range(N_BENCHMARK):
        w, f = layouts.benchmark_layout(task, index, WORKSPACE), layouts.benchmark_layout(task, index, FRANKA)
        for pose_w, pose_f in ((w.source, f.source), (w.target, f.target)):
            offset_w = np.array([pose_w.x, pose_w.y]) - WORKSPACE_CENTER
            offset_f = np.array([pose_f.x, pose_f.y]) - np.array(FRANKA.center)
            np.testing.assert_allclose(offset_f, FRANKA.scale * offset_w, atol=1e-12)
            assert pose_f.yaw == pose_w.yaw


@pytest.mark.parametrize("task_name", TASK_NAMES)
def test_franka_training_layouts_keep_every_other_object_out_of_the_hand_s_footprint(task_name):
    """The Franka's hand is 20 cm along the fingers' line: nothing stands under it at the grasp."""
    task = TASKS[task_name]
    assert FRANKA.hand_half is not None and WORKSPACE.hand_half is None
    for seed in TRAIN_SEEDS:
        lay = sample_layout(task, "full", np.random.default_rng(seed), FRANKA)
        others = {task.target: lay.target, **lay.distractors}
        assert not any(layouts.hand_blocked(FRANKA, lay.source, n, p) for n, p in others.items()), seed


def test_hand_footprint_lies_along_the_source_s_closing_line():
    """An object 12 cm from the source along its y axis is under the hand; the same 12 cm along x is not."""
    source = layouts.Pose2D(0.5, 0.0, 0.0)
    beside_y, beside_x = layouts.Pose2D(0.5, 0.12, 0.0), layouts.Pose2D(0.62, 0.0, 0.0)
    assert layouts.hand_blocked(FRANKA, source, "blue_block", beside_y)
    assert not layouts.hand_blocked(FRANKA, source, "blue_block", beside_x)
    assert not layouts.hand_blocked(WORKSPACE, source, "blue_block", beside_y)  # the WidowX: no footprint
