"""TrainConfig refuses what it cannot train on at parse time, naming the field and what is wrong; the model's
config is part of it, a flag per OneVLAConfig field over the preset's values."""

import dataclasses
import re

import pytest
import tyro

from onevla.errors import ConfigError
from onevla.model.config import config_to_dict, make_config
from onevla.train.config import TRAIN_PRESETS, TrainConfig, dotted, model_overrides, stages


@pytest.mark.parametrize("second", ["runs/d", "./runs/d/", "runs/x/../d"])
def test_the_same_dataset_twice_is_refused_naming_it(tmp_path, monkeypatch, second):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ConfigError, match=r"data lists the dataset .*runs/d twice") as exc:
        TrainConfig(data=("runs/d", "runs/e", second))
    assert repr(second) in str(exc.value) and str(tmp_path / "runs" / "d") in str(exc.value)


def test_a_symlink_to_a_listed_dataset_is_the_same_dataset(tmp_path):
    (tmp_path / "d").mkdir()
    (tmp_path / "link").symlink_to(tmp_path / "d")
    with pytest.raises(ConfigError, match="twice"):
        TrainConfig(data=(str(tmp_path / "d"), str(tmp_path / "link")))


def test_duplicate_data_fails_when_the_command_line_is_parsed(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        tyro.cli(TrainConfig, args=["--data", str(tmp_path / "d"), f"{tmp_path}/./d/"])
    assert exc.value.code == 2
    assert "twice" in capsys.readouterr().err


def test_distinct_datasets_are_accepted(tmp_path):
    config = TrainConfig(data=(str(tmp_path / "mani"), str(tmp_path / "navi")))
    assert config.data == (str(tmp_path / "mani"), str(tmp_path / "navi"))


def _flag(name: str, value) -> list[str]:
    """The `onevla train` arguments that set model field `name` (dotted) to `value`."""
    words = [str(v) for v in value] if isinstance(value, tuple) else [str(value)]
    return [f"--model.{name.replace('_', '-')}", *words]


def test_every_model_field_is_a_flag_of_onevla_train(tmp_path):
    """Each OneVLAConfig field (nested sections included) is set by `--model.<section>.<field>`: every one
    given the small preset's value builds the small preset's model exactly, on the tiny preset."""
    small = config_to_dict(make_config("small"))
    del small["preset"]  # the run's --preset names it
    args = [word for name, value in dotted(small).items() for word in _flag(name, value)]
    config = tyro.cli(TrainConfig, args=["--out", str(tmp_path / "run"), *args])
    assert config.preset == "tiny"
    assert config.model_config() == dataclasses.replace(make_config("small"), preset="tiny")


def test_unset_model_fields_take_the_presets_values(tmp_path):
    args = ["--preset", "small", "--model.head.horizon", "8", "--model.loss.noise-draws", "2"]
    config = tyro.cli(TrainConfig, args=["--out", str(tmp_path / "run"), *args])
    model = config.model_config()
    assert model.head.horizon == 8 and model.loss.noise_draws == 2  # set
    assert model.backbone == make_config("small").backbone and model.head.hidden_size == 256  # the preset's
    recipe = TRAIN_PRESETS["small"]["model"]["loss"]
    assert model.loss.lambda_keypoints == recipe["lambda_keypoints"]  # the training recipe's
    resolved = config.resolved()  # every field filled
    assert resolved.model.head.horizon == 8 and resolved.model.backbone.hidden_size == 512
    assert resolved.model_config() == model


def test_the_tiny_preset_trains_only_action_samples_and_the_paper_preset_co_trains(tmp_path):
    """tiny: no VQA and no chain of thought (the recipe study's hour); small and paper: the paper's mix. Each
    is the preset's default, and a flag on the command line sets it back."""
    out = ["--out", str(tmp_path / "run")]
    tiny = tyro.cli(TrainConfig, args=out).resolved()
    assert (tiny.vqa_share, tiny.cot_prob) == (0.0, 0.0)
    assert [s.name for s in stages(dataclasses.replace(tiny, tasks="mani"))] == ["1-mani", "2-mani", "3-mani"]
    small = tyro.cli(TrainConfig, args=[*out, "--preset", "small"]).resolved()
    assert (small.vqa_share, small.cot_prob) == (0.1, 0.5)
    paper = TRAIN_PRESETS["paper"]  # its config needs the 3B weights' directory
    assert (paper["vqa_share"], paper["cot_prob"]) == (0.1, 0.5)
    tiny_cot = tyro.cli(TrainConfig, args=[*out, "--vqa-share", "0.1", "--cot-prob", "0.5"]).resolved()
    assert (tiny_cot.vqa_share, tiny_cot.cot_prob) == (0.1, 0.5)
    with pytest.raises(ConfigError, match="cot_prob must be in"):
        TrainConfig(out=str(tmp_path / "run"), cot_prob=1.5)


def test_the_tiny_preset_is_the_hour_of_a_128_wide_language_model_and_flags_give_the_old_one_back(tmp_path):
    """tiny: the recipe study's best hour (studies/hour-narrow.toml): the language model 128 wide for 8710
    steps; the 256-wide one of the studies before it is four flags away."""
    out = ["--out", str(tmp_path / "run")]
    tiny = tyro.cli(TrainConfig, args=out).resolved()
    backbone = tiny.model_config().backbone
    assert (backbone.hidden_size, backbone.num_heads, backbone.num_kv_heads, backbone.intermediate_size) == (
        128, 2, 1, 512)  # fmt: skip
    assert backbone.num_layers == 4 and tiny.steps == 8710 and tiny.batch_size == 16
    wide = ["--model.backbone.hidden-size", "256", "--model.backbone.num-heads", "4",
            "--model.backbone.num-kv-heads", "2", "--model.backbone.intermediate-size", "1024"]  # fmt: skip
    old = tyro.cli(TrainConfig, args=[*out, *wide]).resolved().model_config().backbone
    assert old == make_config("tiny", backbone={"hidden_size": 256, "num_heads": 4, "num_kv_heads": 2,
                                                "intermediate_size": 1024}).backbone  # fmt: skip
    assert (old.hidden_size, old.intermediate_size) == (256, 1024)


def test_onevla_train_builds_qwens_vit_on_the_tiny_preset_when_asked(monkeypatch, tmp_path):
    """`--model.vision.tower qwen_vit` (its 28 px cells want 56 px history frames) on `onevla train`'s command
    line gives a model whose vision tower is Qwen's ViT; built, not trained."""
    from onevla.model.modeling import OneVLA
    from onevla.tools.cli import main
    from onevla.train import trainer

    parsed = []
    monkeypatch.setattr(trainer, "train_main", parsed.append)  # the verb's run: keep the config, no training
    main(["train", "--preset", "tiny", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "run"),
          "--model.vision.tower", "qwen_vit", "--model.vision.history-image-size", "56"])  # fmt: skip
    (config,) = parsed
    model = OneVLA(config.model_config())
    assert model.config.vision.tower == "qwen_vit" and model.cnn is None
    assert type(model.vlm.model.visual).__name__ == "Qwen2_5_VisionTransformerPretrainedModel"
    assert model.config.head == make_config("tiny").head  # the rest is the tiny preset's


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (["--model.vision.tower", "resnet"], r"vision\.tower must be one of cnn, qwen_vit; got 'resnet'"),
        (["--model.vision.tower", "qwen_vit"], r"vision\.history_image_size must be a positive multiple"),
        (["--model.head.horizon", "0"], r"horizon = 0 is invalid; it must be in 1\.\.16"),
        (["--model.loss.state-dropout", "1.5"], r"loss\.state_dropout must be a probability in \[0, 1\)"),
        (["--model.vision.towr", "cnn"], r"--model\.vision\.tower"),  # unknown: tyro names the flag it knows
        (["--model.vision.image-size", "big"], r"--model\.vision\.image-size"),
        (["--preset", "paper"], r"give backbone\.path"),
        (["--extend-steps", "0"], r"extend_steps must be positive"),
        (["--extend-steps", "-2"], r"extend_steps must be positive"),
        (["--augment-colour", "1"], r"augment_colour must be in \[0, 1\) \(0: off\); got 1\.0"),
    ],
)
def test_invalid_model_or_extension_values_fail_when_parsed_naming_the_field(args, match, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        tyro.cli(TrainConfig, args=["--out", str(tmp_path / "run"), *args])
    assert exc.value.code == 2
    assert re.search(match, " ".join(capsys.readouterr().err.replace("│", " ").split()))


def test_model_overrides_name_an_unknown_field_and_the_valid_ones(tmp_path):
    with pytest.raises(ConfigError, match=r"unknown model\.vision fields \['towr'\]; valid: tower, image_"):
        model_overrides(vision={"towr": "cnn"})
    with pytest.raises(ConfigError, match=r"model\.vision must be an object of fields"):
        model_overrides(vision="qwen_vit")
    with pytest.raises(ConfigError, match=r"vision\.image_size must be an int; got '32' \(str\)"):
        TrainConfig(out=str(tmp_path / "run"), model=model_overrides(vision={"image_size": "32"}))
