"""A damaged checkpoint (a file cut short, its JSON invalid or mistyped, its files out of step with each
other) is a CheckpointError naming the file and what is wrong, from `OneVLA.from_pretrained` and from
`verify_model_files` alike. One tiny model is saved per module; each test damages a copy."""

import json
import shutil

import pytest
from model_helpers import tiny_model

from onevla.errors import CheckpointError, ConfigError
from onevla.model.config import config_from_dict, config_to_dict, make_config
from onevla.model.modeling import OneVLA, verify_model_files

LOADERS = {"from_pretrained": OneVLA.from_pretrained, "verify_model_files": verify_model_files}


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    directory = tmp_path_factory.mktemp("model") / "ckpt"
    tiny_model(0).save_pretrained(directory)
    return directory


@pytest.fixture
def copy(saved, tmp_path):
    """A fresh copy of the saved model to damage."""
    return shutil.copytree(saved, tmp_path / "ckpt")


def _cut(path) -> None:
    """The file as a kill mid-write leaves it: its first half."""
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _edit_json(path, edit) -> None:
    values = json.loads(path.read_text())
    edit(values)
    path.write_text(json.dumps(values))


def _set(*keys_and_value):
    *keys, last, value = keys_and_value

    def edit(values):
        for key in keys:
            values = values[key]
        values[last] = value

    return edit


def _layers(n: int):
    """A Qwen config with `n` decoder layers (its per-layer attention types to match)."""

    def edit(values):
        values["text_config"]["num_hidden_layers"] = n
        values["text_config"]["layer_types"] = ["full_attention"] * n

    return edit


CUT_FILES = {
    "model.safetensors": r"model\.safetensors is not a whole safetensors file",
    "config.json": r"config\.json is not valid JSON",
    "qwen2_5_vl_config.json": r"qwen2_5_vl_config\.json is not valid JSON",
    "normalizer.json": r"normalizer\.json is not valid JSON",
    "processor/tokenizer.json": r"tokenizer\.json is not valid JSON",
    "processor/tokenizer_config.json": r"tokenizer_config\.json is not valid JSON",
    "processor/processor_config.json": r"processor_config\.json is not valid JSON",
    "processor/chat_template.jinja": r"processor: the chat template \(chat_template\.jinja\) does not render",
}


@pytest.mark.parametrize("loader", LOADERS)
@pytest.mark.parametrize("name", CUT_FILES)
def test_a_file_cut_short_is_an_error_naming_it(copy, name, loader):
    _cut(copy / name)
    with pytest.raises(CheckpointError, match=CUT_FILES[name]):
        LOADERS[loader](copy)


# (file, edit, what the error must say)
MISTYPED = {
    "number_as_string": ("config.json", _set("head", "hidden_size", "64"),
                         r"config\.json: head\.hidden_size must be an int; got '64' \(str\)"),
    "float_for_int": ("config.json", _set("backbone", "num_layers", 4.5),
                      r"config\.json: backbone\.num_layers must be an int; got 4\.5"),
    "invalid_value": ("config.json", _set("head", "horizon", 0), r"config\.json: .*horizon"),
    "not_onevla": ("config.json", _set("model_type", "qwen2_5_vl"), r"config\.json is not a OneVLA config"),
    "qwen_number_as_string": ("qwen2_5_vl_config.json", _set("text_config", "hidden_size", "256"),
                              r"qwen2_5_vl_config\.json is not a valid Qwen2.5-VL config.*hidden_size"),
    "stats_as_strings": ("normalizer.json", _set("state_mean", ["x"] * 14),
                         r"normalizer\.json: normaliser state_mean must be a list of numbers"),
    "stats_of_other_dims": ("normalizer.json", _set("state_std", [1.0] * 13),
                            r"normalizer\.json: .*state_mean and state_std one per state dim"),
}  # fmt: skip


@pytest.mark.parametrize("loader", LOADERS)
@pytest.mark.parametrize("kind", MISTYPED)
def test_a_mistyped_or_invalid_value_is_an_error_naming_the_file_and_field(copy, kind, loader):
    name, edit, match = MISTYPED[kind]
    _edit_json(copy / name, edit)
    with pytest.raises(CheckpointError, match=match):
        LOADERS[loader](copy)


@pytest.mark.parametrize("loader", LOADERS)
def test_backbone_sizes_that_disagree_with_the_qwen_config_are_refused_naming_both(copy, loader):
    """config.json's backbone sizes are not what builds the model (qwen2_5_vl_config.json is): an edit to
    them alone would misdescribe the model silently, so it is refused."""
    _edit_json(copy / "config.json", _set("backbone", "num_layers", 5))
    match = (r"config\.json and .*qwen2_5_vl_config\.json describe different backbones: backbone\."
             r"num_layers is 5 in config\.json but text_config\.num_hidden_layers is 4 in "
             r"qwen2_5_vl_config\.json")  # fmt: skip
    with pytest.raises(CheckpointError, match=match):
        LOADERS[loader](copy)


@pytest.mark.parametrize("loader", LOADERS)
def test_a_layer_count_that_the_weights_do_not_have_is_an_error_naming_the_weights(copy, loader):
    _edit_json(copy / "config.json", _set("backbone", "num_layers", 5))
    _edit_json(copy / "qwen2_5_vl_config.json", _layers(5))
    match = r"model\.safetensors does not hold the parameters .* lacks vlm\.model\.language_model\.layers\.4"
    with pytest.raises(CheckpointError, match=match):
        LOADERS[loader](copy)


def test_the_ema_weights_are_checked_like_the_raw_ones(copy):
    shutil.copy(copy / "model.safetensors", copy / "ema.safetensors")
    verify_model_files(copy, ("model.safetensors", "ema.safetensors"))
    _cut(copy / "ema.safetensors")
    with pytest.raises(CheckpointError, match=r"ema\.safetensors is not a whole safetensors file"):
        OneVLA.from_pretrained(copy, weights="ema.safetensors")


@pytest.mark.parametrize(
    ("section", "field", "value", "match"),
    [
        ("backbone", "num_layers", "4", r"backbone\.num_layers must be an int; got '4' \(str\)"),
        ("backbone", "mrope_section", [8, 12], r"backbone\.mrope_section must be a list of 3 ints"),
        ("backbone", "mrope_section", [8, "12", 12], r"backbone\.mrope_section\[1\] must be an int"),
        ("head", "mlp_ratio", "4", r"head\.mlp_ratio must be a finite number; got '4'"),
        ("loss", "lambda_text", float("nan"), r"loss\.lambda_text must be a finite number; got nan"),
        ("loss", "supervise_padded_chunk", 1, r"loss\.supervise_padded_chunk must be true or false; got 1"),
        (None, "nav_cameras", "ego", r"nav_cameras must be a list of strings; got 'ego'"),
        (None, "max_history_frames", True, r"max_history_frames must be an int; got True"),
    ],
)
def test_config_values_are_type_checked_naming_field_value_and_type(section, field, value, match):
    values = json.loads(json.dumps(config_to_dict(make_config("tiny"))))
    (values[section] if section else values)[field] = value
    with pytest.raises(ConfigError, match=match):
        config_from_dict(values)


def test_a_pretrained_backbone_records_its_own_sizes_in_the_saved_config(tmp_path):
    """The backbone's sizes come from its directory, not the preset's defaults, so the saved config.json
    describes the model that qwen2_5_vl_config.json builds (and the checkpoint loads)."""
    from transformers import Qwen2_5_VLForConditionalGeneration

    from onevla.model.backbone import qwen_config
    from onevla.model.processor import build_qwen_processor

    small = make_config("tiny", backbone={"num_layers": 2, "intermediate_size": 512})
    tokenizer = build_qwen_processor(small).tokenizer
    Qwen2_5_VLForConditionalGeneration(qwen_config(small, tokenizer)).save_pretrained(tmp_path / "qwen")
    model = tiny_model(0, backbone={"source": "pretrained", "path": str(tmp_path / "qwen")})
    assert (model.config.backbone.num_layers, model.config.backbone.intermediate_size) == (2, 512)
    model.save_pretrained(tmp_path / "ckpt")
    assert json.loads((tmp_path / "ckpt" / "config.json").read_text())["backbone"]["num_layers"] == 2
    assert OneVLA.from_pretrained(tmp_path / "ckpt").config == model.config
