import pytest

from onevla.errors import ConfigError
from onevla.model.config import (
    PRESETS,
    TASK_MANI,
    TASK_NAVI,
    TASKS,
    config_from_dict,
    config_to_dict,
    make_config,
)
from onevla.sim import contracts as C


@pytest.mark.parametrize("preset", ["tiny", "small"])
def test_scratch_presets_build_valid_configs_that_round_trip_through_a_dict(preset):
    config = make_config(preset)
    assert config.preset == preset
    assert config_from_dict(config_to_dict(config)) == config


def test_paper_preset_needs_a_local_directory():
    with pytest.raises(ConfigError, match=r"backbone\.path"):
        make_config("paper")


def test_paper_preset_takes_its_tokenizer_from_the_checkpoint_directory(tmp_path):
    config = make_config("paper", backbone={"path": str(tmp_path)})
    assert config.backbone.source == "pretrained" and config.backbone.tokenizer == str(tmp_path)
    assert config.vision.tower == "qwen_vit" and config.vision.image_size == 224
    assert (config.head.hidden_size, config.head.num_layers) == (768, 12)  # DiT-B


def test_unknown_preset_lists_the_valid_ones():
    with pytest.raises(ConfigError, match="tiny, small, paper"):
        make_config("huge")


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"backbone": {"hidden_size": 129}}, "multiple of backbone.num_heads"),
        ({"backbone": {"num_kv_heads": 3}}, "multiple of backbone.num_kv_heads"),
        ({"backbone": {"mrope_section": (8, 8, 8)}}, "mrope_section"),
        ({"vision": {"image_size": 100}}, "vision.image_size must be a positive multiple of 16"),
        ({"vision": {"tower": "resnet"}}, "vision.tower must be one of cnn, qwen_vit"),
        ({"head": {"horizon": 0}}, "horizon"),
        ({"loss": {"noise_draws": 0}}, "loss.noise_draws"),
        ({"mani_cameras": ()}, "mani_cameras must name observation images"),
        ({"nav_cameras": ("ego", "ego")}, "nav_cameras must name observation images, each once"),
        ({"use_state": False}, "use_state_token"),
    ],
)
def test_config_that_does_not_fit_is_a_clear_error(overrides, match):
    with pytest.raises(ConfigError, match=match):
        make_config("tiny", **overrides)


def test_cameras_are_chosen_per_task_type():
    config = make_config("tiny", mani_cameras=("third_person", "wrist"))
    assert config.cameras(TASK_MANI) == ("third_person", "wrist") and config.cameras(TASK_NAVI) == ("ego",)
    with pytest.raises(ConfigError, match="task must be one of navi, mani"):
        config.cameras("vqa")


def test_a_config_of_one_camera_list_reads_it_as_manipulation_cameras():
    """config.json files written before cameras were per task hold one list, `cameras`."""
    values = config_to_dict(make_config("tiny"))
    del values["mani_cameras"], values["nav_cameras"]
    values["cameras"] = ["wrist"]
    config = config_from_dict(values)
    assert config.mani_cameras == ("wrist",) and config.nav_cameras == ("ego",)


def test_unknown_config_fields_are_errors_naming_the_valid_ones():
    with pytest.raises(ConfigError, match="unknown backbone fields"):
        config_from_dict({"backbone": {"hiden_size": 3}})


def test_vit_tower_needs_images_in_28_px_cells():
    assert make_config("tiny", vision={"tower": "qwen_vit", "history_image_size": 56}).vision.cell == 28
    with pytest.raises(ConfigError, match="multiple of 28"):
        make_config("tiny", vision={"tower": "qwen_vit"})  # history 48 px is not a whole 28 px cell


def test_action_layout_is_the_unified_contract():
    """The model knows the action layout only through its config; it must be the sim's contract."""
    config = make_config("tiny")
    layout = config.layout
    assert config.head.action_dim == C.ACTION_DIM and config.head.state_dim == C.STATE_DIM
    assert config.keypoint_dim == C.KEYPOINT_DIM
    assert layout.nav_dims == tuple(range(C.NAV_SLICE.start, C.NAV_SLICE.stop))
    assert layout.mani_dims == tuple(range(C.MANI_SLICE.start, C.MANI_SLICE.stop))
    assert layout.stop_dim == C.NAV_STOP_INDEX and layout.gripper_dim == C.GRIPPER_INDEX
    assert layout.delta_dims == tuple(range(C.MANI_POS_SLICE.start, C.MANI_ROT_SLICE.stop))
    assert set(config.mani_cameras) <= set(C.CAMERAS)
    assert set(config.nav_cameras) <= set(C.NAV_CAMERAS)


def test_task_types_are_the_sims():
    """model/ names the task types itself (it never imports sim/); they must be the contract's."""
    assert (TASK_NAVI, TASK_MANI) == (C.TASK_NAVI, C.TASK_MANI) and set(TASKS) == set(C.TASK_TYPES)


def test_presets_are_all_listed_in_one_place():
    assert set(PRESETS) == {"tiny", "small", "paper"}
