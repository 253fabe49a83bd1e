import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from train_helpers import train_config

from onevla.errors import ConfigError
from onevla.model.config import config_to_dict
from onevla.train import checkpoint_layout as layout
from onevla.train.config import stages
from onevla.train.trainer import CONFIG_FILE, METRICS_FILE, train

ROOT = Path(__file__).resolve().parents[2]


def _params(run: Path, step: int) -> dict[str, torch.Tensor]:
    return load_file(run / layout.CHECKPOINTS / layout.step_dir_name(step) / "model.safetensors")


def _train_rows(run: Path) -> list[dict]:
    rows = [json.loads(line) for line in (run / METRICS_FILE).read_text().splitlines()]
    return [r for r in rows if "loss" in r]


def _assert_same_params(a: dict, b: dict, atol: float = 0.0) -> None:
    assert a.keys() == b.keys()
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=atol, msg=key)


def test_killed_and_resumed_run_equals_a_straight_run(datasets, tmp_path):
    straight = train_config(datasets, tmp_path / "straight")
    train(straight)
    broken = train_config(datasets, tmp_path / "broken")
    train(broken, until_step=3)  # killed after step 3: the last checkpoint is step 2
    assert layout.last_checkpoint(tmp_path / "broken").name == layout.step_dir_name(2)
    train(dataclasses.replace(broken, resume=True))
    _assert_same_params(_params(tmp_path / "straight", 4), _params(tmp_path / "broken", 4))
    a, b = _train_rows(tmp_path / "straight"), _train_rows(tmp_path / "broken")
    assert [r["step"] for r in b] == [1, 2, 3, 4]  # step 3 logged before the kill was replaced, not doubled
    assert [r["loss"] for r in a] == [r["loss"] for r in b]
    ema_a = load_file(tmp_path / "straight" / layout.CHECKPOINTS / layout.step_dir_name(4) / layout.EMA_FILE)
    ema_b = load_file(tmp_path / "broken" / layout.CHECKPOINTS / layout.step_dir_name(4) / layout.EMA_FILE)
    _assert_same_params(ema_a, ema_b)


def test_fast_and_reference_processor_paths_train_the_same_run(datasets, tmp_path):
    """The default fast path (cached prompts, batched pixels) and the per-sample Qwen processor give the
    same loss at every step and the same weights: the batches are the same, bit for bit."""
    train(train_config(datasets, tmp_path / "fast"))
    train(train_config(datasets, tmp_path / "reference", fast_processor=False))
    fast, reference = _train_rows(tmp_path / "fast"), _train_rows(tmp_path / "reference")
    assert [r["loss"] for r in fast] == [r["loss"] for r in reference] and len(fast) == 4
    _assert_same_params(_params(tmp_path / "fast", 4), _params(tmp_path / "reference", 4))


def test_crash_during_save_leaves_the_previous_checkpoint_usable(datasets, tmp_path, monkeypatch):
    config = train_config(datasets, tmp_path / "run")
    real_save = torch.save
    calls = []

    def failing_save(obj, path, *args, **kwargs):
        calls.append(path)
        if len(calls) == 2:  # the second checkpoint (step 4) dies half-written
            raise OSError("disk full")
        return real_save(obj, path, *args, **kwargs)

    monkeypatch.setattr(torch, "save", failing_save)
    with pytest.raises(OSError, match="disk full"):
        train(config)
    monkeypatch.setattr(torch, "save", real_save)
    run = tmp_path / "run"
    assert layout.last_checkpoint(run).name == layout.step_dir_name(2)
    assert list((run / layout.CHECKPOINTS).glob(layout.TMP_PREFIX + "*"))  # the partial one is there...
    train(dataclasses.replace(config, resume=True))  # ...and ignored, then removed
    assert layout.last_checkpoint(run).name == layout.step_dir_name(4)
    assert not list((run / layout.CHECKPOINTS).glob(layout.TMP_PREFIX + "*"))


def test_stages_switch_mixes_and_losses_at_their_steps(datasets, tmp_path):
    shares = dict(stage_fractions=(1, 1, 1), cot_prob=1.0, vqa_share=0.5)
    config = train_config(datasets, tmp_path / "run", steps=6, batch_size=8, save_every=0, **shares)
    plan = stages(config.resolved())
    assert [s.steps for s in plan] == [2, 2, 2] and plan[0].mix.navi == 0 and plan[1].mix.navi > 0
    train(config)
    rows = _train_rows(tmp_path / "run")
    assert [r["stage_index"] for r in rows] == [0, 0, 1, 1, 2, 2]

    def seen(term: str, stage: int) -> bool:
        return any(term in r for r in rows if r["stage_index"] == stage)

    assert not seen("loss/action/navi", 0) and seen("loss/action/navi", 1) and seen("loss/action/navi", 2)
    assert not seen("loss/text", 0) and not seen("loss/text", 1) and seen("loss/text", 2)  # CoT in stage 3
    assert all(seen("loss/vlm", i) for i in range(3)) and seen("loss/action/mani", 0)  # VQA throughout
    # every checkpoint records what it learned from, so eval can warn when it is asked for another task
    state = json.loads((layout.last_checkpoint(tmp_path / "run") / layout.TRAIN_STATE).read_text())
    assert state[layout.TRAINED] == {
        "tasks": ["mani", "navi"],
        "datasets": [{"task_type": "mani", "suites": ["bridge"], "image_size": [28]},
                     {"task_type": "navi", "suites": ["r2r"], "image_size": [28]}],
    }  # fmt: skip


def test_tasks_default_to_what_the_datasets_hold_and_a_task_they_lack_is_named(datasets, tmp_path):
    train(train_config(datasets[:1], tmp_path / "mani", steps=1))  # Bridge data alone, no --tasks
    assert json.loads((tmp_path / "mani" / "train_config.json").read_text())["tasks"] == "mani"
    train(train_config(datasets, tmp_path / "both", steps=1))
    assert json.loads((tmp_path / "both" / "train_config.json").read_text())["tasks"] == "both"
    with pytest.raises(
        ConfigError, match=r"--tasks navi trains a task the datasets do not hold \(they hold mani\)"
    ):
        train(train_config(datasets[:1], tmp_path / "navi", steps=1, tasks="navi"))


def test_single_stage_and_single_task_ablations(datasets):
    base = train_config(datasets, "unused", steps=10, tasks="both")
    single = stages(dataclasses.replace(base, single_stage=True).resolved())
    assert len(single) == 1 and single[0].steps == 10 and single[0].mix.navi > 0 and single[0].cot_prob > 0
    mani_only = stages(dataclasses.replace(base, tasks="mani").resolved())
    assert all(s.mix.navi == 0 for s in mani_only) and sum(s.steps for s in mani_only) == 10
    both = stages(base.resolved())
    assert both[1].mix.navi / (both[1].mix.navi + both[1].mix.mani) == pytest.approx(0.6)  # 6:4


def test_stage_names_say_what_each_stage_trains(datasets):
    base = train_config(datasets, "unused", steps=10, tasks="both")
    names = {tasks: [s.name for s in stages(dataclasses.replace(base, tasks=tasks).resolved())]
             for tasks in ("both", "navi", "mani")}  # fmt: skip
    assert names["both"] == ["1-mani+vqa", "2-mani+navi+vqa", "3-mani+navi+vqa+cot"]
    assert names["navi"] == ["1-navi+vqa", "2-navi+vqa", "3-navi+vqa+cot"]
    assert names["mani"] == ["1-mani+vqa", "2-mani+vqa", "3-mani+vqa+cot"]
    single = stages(dataclasses.replace(base, single_stage=True, vqa_share=0.0).resolved())
    assert [s.name for s in single] == ["single-mani+navi+cot"]


@pytest.mark.parametrize("tower", ["cnn", "qwen_vit"])
def test_learning_rate_groups_hold_the_configured_rates(tower):
    from onevla.model.config import make_config
    from onevla.model.modeling import OneVLA
    from onevla.train.optim import make_optimizer, module_groups

    model = OneVLA(
        make_config("tiny", vision={"tower": tower, "history_image_size": 56 if tower == "qwen_vit" else 48})
    )
    names = {g: {n for n, _ in named} for g, named in module_groups(model).items()}
    merger, vision = (
        ("cnn.proj.", ("cnn.convs.", "cnn.position."))
        if tower == "cnn"
        else ("vlm.model.visual.merger.", "vlm.model.visual.")
    )
    assert all(n.startswith(("head.", "keypoint_head.")) for n in names["head"]) and names["head"]
    assert any(n.startswith("keypoint_head.") for n in names["head"])
    assert all(n.startswith(merger) for n in names["merger"]) and names["merger"]
    assert all(n.startswith(vision) and not n.startswith(merger) for n in names["vision"]) and names["vision"]
    assert "vlm.model.language_model.embed_tokens.weight" in names["language_model"]
    rates = {"language_model": 1e-4, "merger": 2e-4, "vision": 3e-4, "head": 4e-4}
    optimizer = make_optimizer(model, rates, weight_decay=0.05)
    grouped = [p for g in optimizer.param_groups for p in g["params"]]
    assert len(grouped) == len(set(map(id, grouped))) == len(list(model.parameters()))  # each exactly once
    for group in optimizer.param_groups:
        assert group["lr"] == rates[group["name"]]
        decays = {p.ndim >= 2 for p in group["params"]}
        assert decays == {group["weight_decay"] > 0}  # biases and norms take no weight decay


def test_resume_without_a_checkpoint_or_with_another_batch_size_or_model_is_refused(datasets, tmp_path):
    with pytest.raises(ConfigError, match="no complete checkpoint"):
        train(train_config(datasets, tmp_path / "empty", resume=True))
    config = train_config(datasets, tmp_path / "run", steps=2)
    train(config)
    with pytest.raises(ConfigError, match="batch_size 4 -> 8"):
        train(dataclasses.replace(config, batch_size=8, resume=True))
    # the resolved model config is part of the run's: saved whole, and any field of it is checked on resume
    model = config_to_dict(config.model_config())
    del model["preset"]
    assert json.loads((tmp_path / "run" / CONFIG_FILE).read_text())["model"] == json.loads(json.dumps(model))
    assert model["loss"]["noise_draws"] == 4 and model["vision"]["image_size"] == 32  # recipe's, and set
    horizon = dataclasses.replace(config.model, head=dataclasses.replace(config.model.head, horizon=4))
    with pytest.raises(ConfigError, match=r"with a different config: model\.head\.horizon 5 -> 4;"):
        train(dataclasses.replace(config, model=horizon, resume=True))
    with pytest.raises(ConfigError, match="already holds a run"):
        train(config)


def test_checkpoint_state_loads_without_unpickling(datasets, tmp_path):
    config = train_config(datasets, tmp_path / "run", steps=2)
    train(config)
    last = layout.last_checkpoint(tmp_path / "run")
    state = torch.load(last / layout.TRAINER_STATE, weights_only=True)  # raises on any pickled object
    assert {"optimizer", "scheduler"} <= set(state)


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (["--preset", "huge"], "tiny, small, paper"),
        (["--tasks", "all"], "both, navi, mani"),
        (["--steps", "-3"], "steps must be positive"),
        (["--preset", "paper"], "give backbone.path"),
        (["--model.vision.tower", "resnet"], "vision.tower must be one of cnn, qwen_vit"),
    ],
)
def test_invalid_train_configs_fail_at_parse_time_listing_valid_choices(args, match, capsys):
    from onevla.tools.cli import main

    with pytest.raises(SystemExit):  # tyro prints the config's error and exits before anything runs
        main(["train", "--data", "x", *args])
    assert match in " ".join(capsys.readouterr().err.split())


def test_two_gloo_processes_keep_identical_parameters_equal_to_one_process(datasets, tmp_path):
    """torchrun with 2 processes (one thread each) against 1 process accumulating 2 micro-batches: the
    same global batches, so the same parameters after every step (up to the order of the gradient sums),
    identical on both ranks; only rank 0 writes (the two run directories hold the same files, each metrics
    row once)."""
    one = train_config(datasets, tmp_path / "one", steps=2, grad_accum=2, save_every=1)
    train(one)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29517",
           "-m", "onevla.tools.cli", "train", "--preset", "tiny", "--data", *datasets, "--out",
           str(tmp_path / "two"), "--steps", "2", "--batch-size", "4", "--model.vision.image-size", "32",
           "--model.mani-cameras", "third_person", "wrist", "--save-every", "1", "--val-every", "0",
           "--log-every", "1", "--val-episodes", "0.25", "--warmup-steps", "1", "--no-progress",
           "--no-tensorboard", "--threads", "1"]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-3000:]
    digests = [json.loads(line) for line in out.stdout.splitlines() if line.startswith('{"rank"')]
    assert sorted(d["rank"] for d in digests) == [0, 1]
    assert digests[0]["param_digest"] == digests[1]["param_digest"]  # identical on both ranks
    for step in (1, 2):
        _assert_same_params(_params(tmp_path / "one", step), _params(tmp_path / "two", step), atol=1e-6)
    files = [sorted(p.relative_to(run).as_posix() for p in run.rglob("*")) for run in (tmp_path / "one",
             tmp_path / "two")]  # fmt: skip
    assert files[0] == files[1]
    assert [r["step"] for r in _train_rows(tmp_path / "two")] == [1, 2]


def _val_model(datasets):
    """A tiny model whose head reads its context (at init AdaLN-zero ignores it: its zeroed gates are woken),
    and the training data of the test datasets."""
    from onevla.model.modeling import OneVLA
    from onevla.model.processor import OneVLAProcessor
    from onevla.train.data import TrainData

    config = train_config(datasets, "unused").resolved()
    mconfig = config.model_config()
    data = TrainData(list(config.data), mconfig, config.val_episodes, config.seed)
    torch.manual_seed(0)
    model = OneVLA(mconfig, OneVLAProcessor(mconfig, data.normalizer()))
    with torch.no_grad():
        for p in model.head.parameters():
            if not p.any():
                p.normal_(0, 0.05)
    return model, data


def test_blind_validation_loss_differs_only_through_the_images(datasets, monkeypatch):
    """`val/<kind>/action_blind` is the same samples and noise with images zeroed: equal to `action` when the
    images already are zero, different when they are not."""
    from onevla.train import validation

    model, data = _val_model(datasets)
    seeing = validation.validate(model, data, 4, 1, torch.device("cpu"))
    for kind in ("mani", "navi"):
        assert seeing[f"val/{kind}/action_blind"] != pytest.approx(seeing[f"val/{kind}/action"], abs=1e-6)

    sample = validation.val_samples
    monkeypatch.setattr(validation, "val_samples", lambda *a: [s.blanked() for s in sample(*a)])
    blank = validation.validate(model, data, 4, 1, torch.device("cpu"))
    for kind in ("mani", "navi"):
        assert blank[f"val/{kind}/action_blind"] == pytest.approx(blank[f"val/{kind}/action"], abs=1e-6)


def test_validation_actions_see_the_prompt_without_the_chain_of_thought(datasets, monkeypatch):
    """The CoT names where the objects are, so the action metrics (`action`, `action_blind`, the open-loop
    errors) are measured without it, as the policy acts; `text` is measured on the same samples with it."""
    from onevla.train import validation

    model, data = _val_model(datasets)
    assert any(s.text for s in validation.val_samples(data, "mani", 4))  # the recorded frames carry CoT
    with_cot = validation.validate(model, data, 4, 1, torch.device("cpu"))

    sample = validation.val_samples
    monkeypatch.setattr(
        validation, "val_samples", lambda *a: [dataclasses.replace(s, text=None) for s in sample(*a)]
    )
    without = validation.validate(model, data, 4, 1, torch.device("cpu"))
    assert "val/mani/text" in with_cot and "val/mani/text" not in without
    for key in ("action", "action_blind", "l1_delta", "gripper_sign_acc"):
        assert with_cot[f"val/mani/{key}"] == pytest.approx(without[f"val/mani/{key}"], abs=1e-6)


def test_state_dropout_reaches_the_models_loss_and_is_checked_there(datasets):
    config = train_config(datasets, "unused", model={"loss": {"state_dropout": 0.25}}).resolved()
    assert config.model_config().loss.state_dropout == 0.25
    with pytest.raises(ConfigError, match=r"loss\.state_dropout must be a probability"):
        train_config(datasets, "unused", model={"loss": {"state_dropout": -0.1}})
