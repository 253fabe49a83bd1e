import dataclasses
import json
import math
import os
import socket
from pathlib import Path

import numpy as np
import pytest
import torch
from model_helpers import image, make_processor, mani_sample, nav_sample, tiny_config, tiny_model, vqa_sample

from onevla.errors import CheckpointError, ConfigError
from onevla.model import batch as B
from onevla.model.modeling import OneVLA, keypoint_target, parameter_table
from onevla.model.processor import Sample
from onevla.model.vision import cell_centres

GOLDEN = Path(__file__).parent / "golden" / "tiny_forward.json"
COT = "Subtask: grasp the carrot. Next: close the gripper on it."


def _train(model, samples, steps: int, lr_head: float = 3e-3, lr_backbone: float = 3e-4) -> list[float]:
    """Adam with a cosine decay on one fixed batch; the losses of each step. The backbone takes a tenth of
    the head's rate: at the head's rate the random-init language model's features move faster than the
    head can follow, and samples that differ only in their images are not told apart."""
    batch = model.processor(samples)
    backbone = [p for name, p in model.named_parameters() if not name.startswith("head.")]
    opt = torch.optim.Adam(
        [{"params": model.head.parameters(), "lr": lr_head}, {"params": backbone, "lr": lr_backbone}]
    )
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    model.train()
    losses = []
    for _ in range(steps):
        loss, _ = model.compute_loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        schedule.step()
        losses.append(float(loss.detach()))
    return losses


def _eval_loss(model, samples, seed: int = 123, repeats: int = 1) -> dict[str, float]:
    """The loss terms on a batch with fixed flow noise, averaged over `repeats` noise seeds (the flow-matching
    loss of one (t, eps) draw is heavy-tailed: a t near 1 leaves little of eps in x_t to predict)."""
    batch = model.processor(samples)
    runs = []
    with torch.no_grad():
        for r in range(repeats):
            torch.manual_seed(seed + r)
            runs.append(model.compute_loss(batch)[1])
    return {k: float(np.mean([run[k] for run in runs])) for k in runs[0]}


@pytest.fixture(scope="module")
def text_model():
    """A tiny model overfitted on one chain of thought (and its action chunk)."""
    torch.set_num_threads(1)
    model = tiny_model(1)
    _train(model, [mani_sample(0, text=COT)], steps=80)
    return model.eval()


def _with_keypoints(sample: Sample, seed: int) -> Sample:
    return dataclasses.replace(
        sample, keypoints=np.random.default_rng(seed).uniform(-0.8, 0.8, 6).astype(np.float32)
    )


OVERFIT_CASES = {
    "mani": ([mani_sample(0), mani_sample(1)], "loss/action"),
    "keypoints": ([_with_keypoints(mani_sample(0), 0), _with_keypoints(mani_sample(1), 1)], "loss/keypoints"),
    "navi": ([nav_sample(0), nav_sample(1)], "loss/action"),
    "vqa": ([vqa_sample(0)], "loss/vlm"),
    "text": ([mani_sample(0, text=COT)], "loss/text"),
}


@pytest.mark.parametrize("case", list(OVERFIT_CASES))
def test_model_overfits_one_small_batch_of_each_task_type(case):
    samples, term = OVERFIT_CASES[case]
    model = tiny_model(0, loss={"noise_draws": 4, "lambda_keypoints": 10.0},
                       vision={"image_size": 64, "history_image_size": 32})  # fmt: skip
    before = _eval_loss(model, samples, repeats=16)[term]
    _train(model, samples, steps=300)
    after = _eval_loss(model, samples, repeats=16)[term]
    assert after < before / 10, f"{term}: {before:.4f} -> {after:.4f}"


def test_text_generation_stops_at_the_end_of_text_token(text_model):
    text, actions = text_model.generate(mani_sample(0), seed=0)
    assert text == COT  # greedy decoding reproduces the learnt text and stops at </text>
    assert actions.shape == (5, 11) and np.isfinite(actions).all()


def test_generation_is_forced_to_close_its_text_after_the_token_limit(text_model):
    text, _ = text_model.generate(mani_sample(0), seed=0, max_new_tokens=3)
    assert text == text_model.processor.tokenizer.decode(
        text_model.processor.tokenizer(COT, add_special_tokens=False)["input_ids"][:3]
    )


def test_generate_conditions_the_action_pass_on_prompt_and_generated_text(text_model):
    """The hidden states gathered while decoding with the KV cache equal one forward over prompt + text."""
    text, actions = text_model.generate(mani_sample(0), seed=5)
    with_text = mani_sample(0, text=text)
    np.testing.assert_allclose(actions, text_model.sample_actions(with_text, seed=5), atol=1e-4)
    assert not np.allclose(actions, text_model.sample_actions(mani_sample(0), seed=5), atol=1e-4)


def test_sample_actions_is_reproducible_with_a_seed_and_varies_with_it():
    model = tiny_model(0).eval()
    obs = mani_sample(0)
    a, b, c = (model.sample_actions(obs, seed=s) for s in (7, 7, 8))
    assert a.shape == (5, 11)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    batch = model.sample_actions([obs, mani_sample(1)], seed=7)
    assert batch.shape == (2, 5, 11)


def test_draws_average_that_many_noise_draws_from_one_backbone_pass():
    model = tiny_model(0).eval()
    obs = mani_sample(0)
    one = model.sample_actions(obs, seed=7, draws=1)
    np.testing.assert_array_equal(one, model.sample_actions(obs, seed=7))
    # three draws: the noise a batch of three copies gets from the same seed, averaged
    copies = model.sample_actions([obs] * 3, seed=7)
    np.testing.assert_allclose(model.sample_actions(obs, seed=7, draws=3), copies.mean(0), atol=1e-5)
    other = mani_sample(1)
    both = model.sample_actions([obs, other], seed=7, draws=3)
    assert both.shape == (2, 5, 11)  # each sequence's draws are consecutive rows of the noise
    rows = model.sample_actions([obs, obs, obs, other, other, other], seed=7)
    np.testing.assert_allclose(both, rows.reshape(2, 3, 5, 11).mean(1), atol=1e-5)
    with pytest.raises(ConfigError, match="draws"):
        model.sample_actions(obs, draws=0)


def test_batch_without_text_has_no_text_loss_and_stays_finite():
    model = tiny_model(0)
    loss, metrics = model.compute_loss(model.processor([mani_sample(0), nav_sample(0)]))
    assert "loss/text" not in metrics and "loss/vlm" not in metrics
    assert math.isfinite(float(loss.detach())) and {"loss/action/mani", "loss/action/navi"} <= set(metrics)
    loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


def test_vqa_batch_has_no_action_loss():
    model = tiny_model(0)
    loss, metrics = model.compute_loss(model.processor([vqa_sample(0)]))
    assert "loss/action" not in metrics and metrics["loss/vlm"] > 0
    loss.backward()
    assert all(p.grad is None or not p.grad.any() for p in model.head.parameters())


def test_keypoints_are_supervised_with_their_weight_on_action_samples_only():
    samples = [_with_keypoints(mani_sample(0), 0), mani_sample(1), _with_keypoints(vqa_sample(0), 2)]
    model = tiny_model(0, loss={"lambda_keypoints": 10.0})
    batch = model.processor(samples)
    assert batch[B.HAS_KEYPOINTS].tolist() == [True, False, False]  # the second has none; VQA supervises none
    loss, metrics = model.compute_loss(batch)
    loss.backward()
    assert metrics["loss/keypoints"] > 0
    assert all(p.grad is not None and p.grad.any() for p in model.keypoint_head.parameters())
    assert "loss/keypoints" not in tiny_model(0).compute_loss(batch)[1]  # weight 0 (the default): off
    assert "loss/keypoints" not in model.compute_loss(model.processor(samples[1:]))[1]
    with pytest.raises(ConfigError, match="keypoints must have shape"):
        model.processor([dataclasses.replace(samples[0], keypoints=np.zeros(4, np.float32))])
    # A navigation sample with history frames supervises its keypoints on its current frame, beside others.
    mixed = model.processor([vqa_sample(1), mani_sample(2), _with_keypoints(nav_sample(0, history=3), 3)])
    assert mixed[B.HAS_KEYPOINTS].tolist() == [False, False, True]
    assert model.compute_loss(mixed)[1]["loss/keypoints"] > 0


def _image_runs(row: torch.Tensor, image_token: int) -> list[list[int]]:
    """The positions of each image's tokens in one sequence, images in sequence order."""
    positions = (row == image_token).nonzero().squeeze(1).tolist()
    runs: list[list[int]] = []
    for p in positions:
        if runs and p == runs[-1][-1] + 1:
            runs[-1].append(p)
        else:
            runs.append([p])
    return runs


def test_keypoint_maps_read_the_current_image_of_the_first_camera_after_any_history():
    model = tiny_model(0, mani_cameras=("third_person", "wrist"))
    samples = [mani_sample(0, cameras=("third_person", "wrist")), nav_sample(1, history=3), nav_sample(2, 0)]
    batch = model.processor(samples)
    chosen = model._keypoint_tokens(batch[B.INPUT_IDS], batch[B.TASK_IS_NAV])
    image_token = model.vlm.config.image_token_id
    # The first camera's current image: after its history frames, before any other camera.
    for row, ids, first_current in zip(chosen, batch[B.INPUT_IDS], (0, 3, 0), strict=True):
        runs = _image_runs(ids, image_token)
        assert row.nonzero().squeeze(1).tolist() == runs[first_current]


def test_keypoint_target_is_a_map_centred_on_the_keypoint_over_the_image_cells():
    side = 7
    xy = (torch.arange(side) + 0.5) / side * 2 - 1
    centres = cell_centres(side, side)  # row-major, as the image tokens
    keypoints = torch.tensor([[xy[2], xy[5], 0.1, -0.33, 3.0, -3.0]])  # on a centre, between, outside
    target = keypoint_target(keypoints, centres)  # (1, 49, 3)
    torch.testing.assert_close(target.sum(1), torch.ones(1, 3))
    assert int(target[0, :, 0].argmax()) == 5 * side + 2  # row y = 5, column x = 2
    expected = OneVLA._keypoints_from_maps(target.log(), centres).view(3, 2)
    assert torch.allclose(expected[0], keypoints[0, :2], atol=1e-3)  # a keypoint on a cell centre
    assert torch.allclose(expected[1], keypoints[0, 2:4], atol=0.25 / side)  # within an eighth of a cell
    assert int(target[0, :, 2].argmax()) == side - 1  # outside the image: at the nearest corner cell


def test_task_masks_weight_own_dims_stop_and_padding_dims():
    model = tiny_model(0)
    w = model.dim_weights(torch.tensor([True, False]))[:, 0]
    loss = model.config.loss
    assert w[0, :3].tolist() == [1, 1, 1] and w[0, 3] == loss.stop_weight
    assert torch.allclose(w[0, 4:], torch.tensor(loss.other_dims_weight))
    assert w[1, 4:].tolist() == [1] * 7 and torch.allclose(w[1, :4], torch.tensor(loss.other_dims_weight))


def test_state_dropout_blanks_whole_samples_in_training_only(monkeypatch):
    model = tiny_model(0, loss={"state_dropout": 0.5})
    batch = model.processor([mani_sample(i) for i in range(16)])
    seen, original = [], model.head.loss

    def recording(actions, weights, ctx, state, *rest, **kwargs):
        seen.append(state)
        return original(actions, weights, ctx, state, *rest, **kwargs)

    monkeypatch.setattr(model.head, "loss", recording)
    model.train().compute_loss(batch, generator=torch.Generator().manual_seed(3))
    model.eval().compute_loss(batch, generator=torch.Generator().manual_seed(3))
    dropped = (seen[0] == 0).all(dim=1)
    kept = (seen[0] == batch[B.STATE]).all(dim=1)
    assert bool((dropped | kept).all()) and 0 < int(dropped.sum()) < 16  # whole rows, some of each
    assert torch.equal(seen[1], batch[B.STATE])  # validation and inference see the state
    with pytest.raises(ConfigError, match="state_dropout"):
        tiny_config(loss={"state_dropout": 1.0})


def test_image_tokens_that_do_not_match_the_image_features_are_a_clear_error():
    model = tiny_model(0)
    batch = model.processor([mani_sample(0)])
    pad = model.processor.tokenizer.convert_tokens_to_ids("<|image_pad|>")
    ids = batch[B.INPUT_IDS]
    ids[0, int((ids[0] == pad).nonzero()[0])] = model.processor.pad_id  # one image token fewer
    with pytest.raises(ConfigError, match="48 image tokens but the vision tower gives 49"):
        model.compute_loss(batch)


def test_save_then_load_gives_identical_outputs_without_network(tmp_path, monkeypatch):
    model = tiny_model(0).eval()
    model.save_pretrained(tmp_path / "ckpt")

    def no_network(*args, **kwargs):
        raise AssertionError("loading a checkpoint tried to open a network connection")

    monkeypatch.setattr(socket.socket, "connect", no_network)
    loaded = OneVLA.from_pretrained(tmp_path / "ckpt")
    obs = mani_sample(3, text=COT)
    np.testing.assert_array_equal(loaded.sample_actions(obs, seed=1), model.sample_actions(obs, seed=1))
    assert _eval_loss(loaded, [obs, vqa_sample(0)]) == _eval_loss(model, [obs, vqa_sample(0)])
    files = {p.name for p in (tmp_path / "ckpt").rglob("*") if p.is_file()}
    assert {"config.json", "model.safetensors", "normalizer.json", "tokenizer.json"} <= files
    assert not [f for f in files if f.endswith((".bin", ".pt", ".pth", ".pkl", ".pickle"))]  # nothing pickled


def test_loading_something_that_is_not_a_checkpoint_is_a_clear_error(tmp_path):
    with pytest.raises(CheckpointError, match=r"is not a OneVLA checkpoint: config\.json is missing"):
        OneVLA.from_pretrained(tmp_path)


@pytest.mark.parametrize("position", ["fourier", "none"])
def test_cnn_tokens_of_a_uniform_image_differ_by_cell_only_with_the_position_code(position):
    """A uniform image has the same content in every cell: with the Fourier code every token still differs
    (it says where its cell is); without it the interior cells, away from the convs' zero padding, agree."""
    from onevla.model.vision import CNNTower

    torch.manual_seed(0)
    tower = CNNTower((8, 8, 8, 8), 16, patch=8, position=position)
    grid = torch.tensor([[1, 28, 28]])  # 224 px: 14 x 14 tokens; the convs see about 3 cells either side
    pixels = torch.full((28 * 28, 3 * 2 * 8 * 8), 0.3)  # Qwen's patch rows (C, temporal, p, p) of one image
    with torch.no_grad():
        tokens = tower(pixels, grid)[0].view(14, 14, 16)
    interior = tokens[5:9, 5:9].reshape(16, 16)
    distinct = torch.cdist(interior, interior)[~torch.eye(16, dtype=torch.bool)]
    if position == "fourier":
        assert distinct.min() > 1e-3
    else:
        assert distinct.max() < 1e-5


def test_vit_tower_is_selectable_on_a_scratch_preset():
    model = tiny_model(0, vision={"tower": "qwen_vit", "history_image_size": 56})
    assert model.cnn is None and model.vlm.model.visual is not None
    loss, metrics = model.compute_loss(model.processor([nav_sample(0, history=2), mani_sample(0)]))
    assert math.isfinite(float(loss.detach())) and "loss/action/navi" in metrics


def test_pretrained_backbone_loads_from_a_local_directory(tmp_path):
    """The paper preset's path, with a tiny random Qwen2.5-VL saved locally standing in for the 3B."""
    from transformers import Qwen2_5_VLForConditionalGeneration

    from onevla.model.backbone import qwen_config
    from onevla.model.config import make_config
    from onevla.model.processor import build_qwen_processor
    from onevla.model.tokenizer import BUILTIN, load_tokenizer

    scratch = tiny_config(vision={"tower": "qwen_vit", "history_image_size": 56})
    base_tokenizer = load_tokenizer(BUILTIN)  # as a Qwen checkpoint ships it: no OneVLA tokens yet
    torch.manual_seed(0)
    qwen = Qwen2_5_VLForConditionalGeneration(qwen_config(scratch, base_tokenizer))
    qwen.save_pretrained(tmp_path / "qwen")
    processor = build_qwen_processor(scratch)
    processor.tokenizer = base_tokenizer
    processor.save_pretrained(tmp_path / "qwen")

    backbone = {"path": str(tmp_path / "qwen"), "gradient_checkpointing": False}
    head = {"hidden_size": 64, "num_layers": 2, "num_heads": 4}
    config = make_config("paper", backbone=backbone, vision={"image_size": 112}, head=head)
    model = OneVLA(config, make_processor(config))
    embed = model.vlm.get_input_embeddings().weight
    assert embed.shape[0] == len(base_tokenizer) + 4  # the OneVLA tokens were added and embeddings resized
    torch.testing.assert_close(embed[: len(base_tokenizer)], qwen.get_input_embeddings().weight)
    torch.testing.assert_close(
        model.vlm.model.visual.patch_embed.proj.weight, qwen.model.visual.patch_embed.proj.weight
    )
    assert math.isfinite(model.compute_loss(model.processor([mani_sample(0, text=COT)]))[1]["loss"])


def test_tiny_preset_is_a_few_million_parameters():
    from onevla.model.config import make_config

    config = make_config("tiny")
    model = OneVLA(config, make_processor(config))
    table = parameter_table(model)
    assert 0.5e6 < table["language_model"] < 8e6 and 2e6 < table["total"] < 15e6
    assert 0 < table["keypoint_head"] < 1e5 and table["total"] == sum(table.values()) - table["total"]


def test_golden_seeded_forward():
    """A seeded tiny forward must not move silently. After an intended change, regenerate with
    `ONEVLA_REGENERATE_GOLDEN=1 .venv/bin/python -m pytest tests/model/test_modeling.py -k golden`
    and commit tests/model/golden/tiny_forward.json with a note on why it moved."""
    model = tiny_model(0).eval()
    samples = [mani_sample(0, text=COT), nav_sample(1), vqa_sample(2)]
    got = {
        "metrics": _eval_loss(model, samples, seed=0),
        "actions": model.sample_actions(mani_sample(0), seed=0).round(6).tolist(),
    }
    if os.environ.get("ONEVLA_REGENERATE_GOLDEN"):
        GOLDEN.parent.mkdir(exist_ok=True)
        GOLDEN.write_text(json.dumps(got, indent=1))
    want = json.loads(GOLDEN.read_text())
    assert set(got["metrics"]) == set(want["metrics"])
    for key, value in want["metrics"].items():
        assert got["metrics"][key] == pytest.approx(value, rel=1e-4, abs=1e-5), key
    np.testing.assert_allclose(got["actions"], want["actions"], atol=1e-4)


def test_trained_model_sees_state_and_images(text_model):
    """At init the head ignores its conditions (AdaLN-zero gates start at zero, so other inputs give exactly
    the same actions for the same noise); once trained it must not. The model saw one sample, so how much
    an input moves its actions is arbitrary: 1e-5 is far above float noise and far below what it moves."""
    obs = mani_sample(0)
    other = Sample(**{**obs.__dict__, "state": obs.state + 0.5})
    untrained = tiny_model(1).eval()
    assert np.array_equal(untrained.sample_actions(obs, seed=0), untrained.sample_actions(other, seed=0))
    a = text_model.sample_actions(obs, seed=0)
    assert not np.allclose(a, text_model.sample_actions(other, seed=0), atol=1e-5)
    blank = Sample(**{**obs.__dict__, "images": {"third_person": image(99)}})
    assert not np.allclose(a, text_model.sample_actions(blank, seed=0), atol=1e-5)
