"""VQA from sim truth: every type applies somewhere, answers follow hand-placed poses and the expert's grasp,
borderline answers are skipped, and the items are a function of the rng and sim state alone."""

import numpy as np
import pytest

from onevla.errors import ConfigError
from onevla.sim import contracts as C
from onevla.sim.bridge import vqa
from onevla.sim.bridge.expert import BridgeExpert
from onevla.sim.bridge.language import object_words
from onevla.sim.bridge.objects import OBJECTS
from onevla.sim.bridge.tasks import TASKS
from onevla.sim.bridge.vqa import BRIDGE_VQA_TYPES
from onevla.sim.vqa import VQAItem, questions_for_frame

CARROT = TASKS["PutCarrotOnPlate"].env_id("WidowX")
YES_NO_TYPES = ("holding_source", "source_on_target", "object_present")
# The name each catalogue object's nominal colour goes by.
NOMINAL_COLOURS = {
    "spoon": "grey", "towel": "blue", "carrot": "orange", "plate": "white", "green_cube": "green",
    "yellow_cube": "yellow", "eggplant": "purple", "basket": "yellow", "red_can": "red", "blue_block": "blue",
    "white_cup": "white",
}  # fmt: skip


def _env(shared_env, env_id: str = CARROT, level: str = "none"):
    return shared_env(env_id, split="train", randomization=level).unwrapped


def _place(env, name: str, x: float, y: float, on: str | None = None) -> None:
    """Put `name` at rest on the table at base-frame (x, y), or on top of object `on`."""
    z = OBJECTS[name].rest_height
    if on is not None:
        z += env.object_pose(on)[0][2] + OBJECTS[on].half_extents[2]
    env.set_object_pose(name, (x, y, z + 0.001), 0.0)


def _items_of(env, type_name: str, n_rngs: int = 20) -> list[VQAItem]:
    """The items one type gives for this frame over several rng draws (its subjects vary with the rng)."""
    items = [BRIDGE_VQA_TYPES[type_name](env, np.random.default_rng(k)) for k in range(n_rngs)]
    return [i for i in items if i is not None]


def _step(env, n: int, gripper: float = C.GRIPPER_OPEN, **deltas: float) -> None:
    action = np.zeros(C.ACTION_DIM, dtype=np.float32)
    for name, value in deltas.items():
        action[C.ACTION_NAMES.index(name)] = value
    action[C.GRIPPER_INDEX] = gripper
    for _ in range(n):
        env.step(action)


def test_at_least_ten_question_types_exist():
    assert len(BRIDGE_VQA_TYPES) >= 10


@pytest.mark.parametrize("task_name", tuple(TASKS))
def test_every_type_gives_a_well_formed_item_on_a_fresh_reset_for_some_seed(shared_env, task_name):
    env = _env(shared_env, TASKS[task_name].env_id("WidowX"), level="full")
    missing = set(BRIDGE_VQA_TYPES)
    for seed in range(60):
        env.reset(seed=seed)
        for name in sorted(missing):
            item = BRIDGE_VQA_TYPES[name](env, np.random.default_rng(seed))
            if item is None:
                continue
            assert item.question_type == name
            assert item.question.endswith("?") and item.answer == item.answer.strip() != ""
            if name == "task_instruction":
                assert item.answer == env.layout.instruction
            else:
                assert len(item.answer.split()) <= 3, item
            if name in YES_NO_TYPES:
                assert item.answer in ("yes", "no")
            missing.discard(name)
        if not missing:
            break
    assert not missing, f"types that never applied in 60 seeds of {task_name}: {sorted(missing)}"


def test_left_right_and_closer_answers_follow_hand_placed_poses(shared_env):
    """The carrot 10 cm to the robot's left of the plate (base +y); then 12 cm nearer the robot."""
    env = _env(shared_env)
    env.reset(seed=0)  # level none: no distractors, only the carrot and the plate on the table
    _place(env, "plate", 0.32, -0.04)
    _place(env, "carrot", 0.32, 0.06)
    answers = {i.question: i.answer for i in _items_of(env, "left_or_right")}
    assert answers == {
        "From the robot's point of view, is the carrot to the left or to the right of the plate?": "left",
        "From the robot's point of view, is the plate to the left or to the right of the carrot?": "right",
    }
    assert _items_of(env, "closer_to_robot") == []  # the same x: no answer to give
    _place(env, "carrot", 0.20, 0.06)
    assert {i.answer for i in _items_of(env, "closer_to_robot")} == {"carrot"}


def test_side_of_gripper_follows_the_objects_base_frame_y(shared_env):
    env = _env(shared_env)
    env.reset(seed=0)
    tcp = env.tcp_pos()
    _place(env, "plate", 0.38, tcp[1] - 0.10)
    _place(env, "carrot", 0.22, tcp[1] + 0.10)
    answers = {
        i.question.split(" is the ")[1].split(" to ")[0]: i.answer for i in _items_of(env, "side_of_gripper")
    }
    assert answers == {"carrot": "left", "plate": "right"}


def test_carrot_resting_on_plate_is_on_target_at_zero_distance(shared_env):
    env = _env(shared_env)
    env.reset(seed=0)
    _place(env, "plate", 0.30, -0.05)
    _place(env, "carrot", 0.30, -0.05, on="plate")
    assert env.evaluate()["src_on_target"]
    rng = np.random.default_rng(0)
    on_target = BRIDGE_VQA_TYPES["source_on_target"](env, rng)
    assert (on_target.question, on_target.answer) == ("Is the carrot on the plate?", "yes")
    assert BRIDGE_VQA_TYPES["source_target_distance"](env, rng).answer == "about 0 cm"
    _place(env, "carrot", 0.30, 0.11)  # 16 cm away, beside the plate
    assert BRIDGE_VQA_TYPES["source_on_target"](env, rng).answer == "no"
    assert BRIDGE_VQA_TYPES["source_target_distance"](env, rng).answer == "about 16 cm"


def test_eggplant_question_says_in_the_basket(shared_env):
    env = _env(shared_env, TASKS["PutEggplantInBasket"].env_id("WidowX"))
    env.reset(seed=0)
    item = BRIDGE_VQA_TYPES["source_on_target"](env, np.random.default_rng(0))
    assert item.question == "Is the eggplant in the basket?"


def test_gripper_height_after_moving_down_matches_the_measured_tool_centre(shared_env):
    env = _env(shared_env)
    env.reset(seed=0)
    _place(env, "plate", 0.30, -0.20)  # nothing under the gripper on its way down
    _place(env, "carrot", 0.30, 0.20)
    heights = []
    for _ in range(5):  # 12.5 cm down to about 6 cm
        _step(env, 1, dz=-0.013)
        z_cm = env.tcp_pos()[2] * 100
        item = BRIDGE_VQA_TYPES["gripper_height"](env, np.random.default_rng(0))
        if item is None:
            assert abs(z_cm - np.floor(z_cm) - 0.5) < 0.1  # skipped only next to a rounding edge
        else:
            assert item.answer == f"about {round(z_cm)} cm"
            heights.append(round(z_cm))
    assert len(heights) >= 2 and heights[-1] <= 6 < 10 <= heights[0]


def test_gripper_is_open_at_reset_and_closed_after_closing_in_the_air(shared_env):
    env = _env(shared_env)
    env.reset(seed=0)
    assert BRIDGE_VQA_TYPES["gripper_open"](env, np.random.default_rng(0)).answer == "open"
    _step(env, 3, gripper=C.GRIPPER_CLOSED)
    assert BRIDGE_VQA_TYPES["gripper_open"](env, np.random.default_rng(0)).answer == "closed"


def test_counting_sees_placed_distractors_and_not_parked_ones(shared_env):
    env = _env(shared_env, level="full")
    seed = 0
    env.reset(seed=seed)
    while len(env.layout.distractors) < 2:  # a seed with two or more distractors placed
        seed += 1
        env.reset(seed=seed)
    count = BRIDGE_VQA_TYPES["object_count"](env, np.random.default_rng(0))
    assert count.answer == str(2 + len(env.layout.distractors))
    env = _env(shared_env, level="none")
    env.reset(seed=seed)
    assert BRIDGE_VQA_TYPES["object_count"](env, np.random.default_rng(0)).answer == "2"
    present = {i.question: i.answer for i in _items_of(env, "object_present", 40)}
    assert present["Is there a carrot on the table?"] == "yes"
    assert present["Is there a red can on the table?"] == "no"  # parked under the table


def test_holding_is_no_at_start_and_yes_while_the_expert_carries_the_source(shared_env):
    env = _env(shared_env, level="full")
    obs, _ = env.reset(seed=0)
    expert = BridgeExpert(env)
    expert.reset(0)
    assert BRIDGE_VQA_TYPES["holding_source"](env, np.random.default_rng(0)).answer == "no"
    carried = []
    for _ in range(80):
        step = expert.act(obs)
        obs, *_ = env.step(step.action)
        if expert.phase in ("lift", "carry") and env.evaluate()["is_src_obj_grasped"]:
            carried.append(BRIDGE_VQA_TYPES["holding_source"](env, np.random.default_rng(0)).answer)
            assert BRIDGE_VQA_TYPES["gripper_open"](env, np.random.default_rng(0)).answer == "closed"
        if expert.phase == "place":
            break
    assert len(carried) >= 3 and set(carried) == {"yes"}


def test_colour_names_the_current_rgba(shared_env):
    """Nominal colours at level none, and a repainted carrot is named by its new colour."""
    for task in TASKS.values():
        env = _env(shared_env, task.env_id("WidowX"))
        env.reset(seed=0)
        for item in _items_of(env, "object_colour"):
            name = next(
                n
                for n in (task.source, task.target)
                if item.question == f"What colour is the {object_words(n)}?"
            )
            assert item.answer == NOMINAL_COLOURS[name]
    env = _env(shared_env)
    env.reset(seed=0)
    carrot_geoms = [env.model.geom(f"carrot/{i}").id for i in range(len(OBJECTS["carrot"].parts))]
    env.model.geom_rgba[carrot_geoms, :3] = (0.1, 0.25, 0.8)
    answers = {i.question: i.answer for i in _items_of(env, "object_colour")}
    assert answers["What colour is the carrot?"] == "blue"
    env.reset(seed=0)  # the layout repaints the nominal colours
    assert vqa.colour_name(vqa.object_rgb(env, "carrot")) == "orange"


def test_borderline_values_are_skipped():
    assert vqa.whole_cm(0.0738) == 7 and vqa.whole_cm(0.0762) == 8
    assert vqa.whole_cm(0.0750) is None and vqa.whole_cm(0.0745) is None
    halfway = (np.array(vqa.PALETTE["red"]) + np.array(vqa.PALETTE["orange"])) / 2
    assert vqa.colour_name(halfway) is None
    assert vqa.colour_name(vqa.PALETTE["red"]) == "red"


def test_same_seed_and_rng_give_identical_items(shared_env):
    env = _env(shared_env, level="full")
    env.reset(seed=3)
    first = questions_for_frame(env, np.random.default_rng(5))
    first_n = questions_for_frame(env, np.random.default_rng(6), n=4)
    env.reset(seed=8)
    questions_for_frame(env, np.random.default_rng(5))
    env.reset(seed=3)
    assert questions_for_frame(env, np.random.default_rng(5)) == first
    assert questions_for_frame(env, np.random.default_rng(6), n=4) == first_n
    assert len({i.question_type for i in first}) == len(first) >= 10


def test_n_draws_that_many_distinct_types(shared_env):
    env = _env(shared_env, level="full")
    env.reset(seed=1)
    drawn = [
        tuple(i.question_type for i in questions_for_frame(env, np.random.default_rng(k), n=3))
        for k in range(5)
    ]
    assert all(len(set(types)) == 3 for types in drawn)
    assert len(set(drawn)) > 1  # the rng chooses which
    with pytest.raises(ConfigError, match="n must be"):
        questions_for_frame(env, np.random.default_rng(0), n=0)
