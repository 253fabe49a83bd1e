"""The processor's fast path (cached prompt ids, batched pixels) gives the reference's batch, bit for bit.

`OneVLAProcessor(fast=True)` is the default; `fast=False` calls the Qwen processor once per sample. Every
test compares the two on the same samples, and checks which path the fast processor really took (a fast
processor that quietly fell back to the reference would pass any equality test).
"""

import dataclasses

import numpy as np
import pytest
import torch
from model_helpers import image, mani_sample, nav_sample, normalizer_for, tiny_config, tiny_model, vqa_sample
from transformers import Qwen2_5_VLProcessor, Qwen2VLImageProcessor

from onevla.errors import ConfigError
from onevla.model import batch as B
from onevla.model.processor import OneVLAProcessor, Sample, _QwenPixels, build_qwen_processor

CAMERAS = ("third_person", "wrist")
TOWERS = {  # qwen_vit: 14 px patches, temporal patch 2; cnn: 8 px patches, temporal patch 1
    "cnn": {"tower": "cnn", "image_size": 112, "history_image_size": 48},
    "qwen_vit": {"tower": "qwen_vit", "image_size": 112, "history_image_size": 56},
}
COT = "Subtask: grasp the carrot. Next: close the gripper on it."


def _config(tower: str, **overrides):
    vision = {**TOWERS[tower], **overrides.pop("vision", {})}
    return tiny_config(vision=vision, mani_cameras=CAMERAS, **overrides)


def _pair(config, qwen=None) -> tuple[OneVLAProcessor, OneVLAProcessor]:
    """(fast, reference) processors of one config, each with its own Qwen processor unless one is given."""
    fast = OneVLAProcessor(config, normalizer_for(config), qwen)
    reference = OneVLAProcessor(config, normalizer_for(config), qwen, fast=False)
    return fast, reference


def _with_wrist(sample: Sample, seed: int, size: int = 112) -> Sample:
    return dataclasses.replace(sample, images={**sample.images, "wrist": image(seed, size)})


def _bad(sample: Sample, **changes) -> Sample:
    return dataclasses.replace(sample, **changes)


def _small_frames(sample: Sample, seed: int) -> Sample:
    """The sample with 28 px camera frames: the processor resizes them to 112 px."""
    return dataclasses.replace(sample, images={c: image(seed + i, 28) for i, c in enumerate(CAMERAS)})


def _cases(config) -> dict[str, list[Sample]]:
    """Samples of each kind for a two-camera config: frames at the config's sizes and frames to resize."""
    side = config.vision.history_image_size
    native_history = dataclasses.replace(
        nav_sample(3, history=0), history=[image(400 + i, side) for i in range(9)]
    )
    cases = {
        "mani": [mani_sample(0, cameras=CAMERAS), _small_frames(mani_sample(1, cameras=CAMERAS), 50)],
        "navi": [  # 0, 1, 3 and 9 history frames (9 > max_history_frames: the newest 8 are kept)
            _with_wrist(nav_sample(0, history=0), 10),
            _with_wrist(nav_sample(1, history=1), 11, 28),
            _with_wrist(nav_sample(2, history=3), 12),  # 64 px history frames: resized
            _with_wrist(native_history, 13),  # history frames at the history size: kept
        ],
        "vqa": [
            _with_wrist(vqa_sample(0), 20),
            _with_wrist(_bad(vqa_sample(1), question="Is the carrot on the plate?", answer="no"), 21, 28),
        ],
        "cot": [
            mani_sample(2, text=COT, cameras=CAMERAS),
            _small_frames(mani_sample(3, text="Subtask: open the gripper.", cameras=CAMERAS), 60),
        ],
    }
    c, n, v = cases["cot"], cases["navi"], cases["vqa"]
    cases["mixed"] = [c[0], n[0], v[0], cases["mani"][0], n[2], v[1], cases["mani"][1], c[1], n[3], n[1]]
    return cases


def assert_same_batch(fast: dict, reference: dict) -> None:
    """Same keys, dtypes, shapes and values. pixel_values too are compared exactly: the fast path does
    Qwen's float32 arithmetic, subtract then divide by the same fused numbers, element for element."""
    assert list(fast) == list(reference)
    for key in reference:
        a, b = fast[key], reference[key]
        assert (a.dtype, a.shape) == (b.dtype, b.shape), key
        assert torch.equal(a, b), key


def _count_reference_calls(monkeypatch, processor: OneVLAProcessor) -> list:
    """Record each sample the processor sends through the reference path (`_encode_prompt`)."""
    calls, original = [], processor._encode_prompt

    def recording(sample):
        calls.append(sample)
        return original(sample)

    monkeypatch.setattr(processor, "_encode_prompt", recording)
    return calls


@pytest.fixture(scope="module")
def pairs() -> dict:
    return {tower: _pair(_config(tower)) for tower in TOWERS}


@pytest.mark.parametrize("case", ["mani", "navi", "vqa", "cot", "mixed"])
@pytest.mark.parametrize("tower", list(TOWERS))
def test_fast_batch_is_the_reference_batch(pairs, monkeypatch, tower, case):
    fast, reference = pairs[tower]
    samples = _cases(fast.config)[case]
    calls = _count_reference_calls(monkeypatch, fast)
    assert_same_batch(fast(samples), reference(samples))
    assert not calls and None not in fast._prompts.values()  # every sample took the fast path


def test_generation_prompts_without_the_action_token_are_the_same(pairs):
    fast, reference = pairs["qwen_vit"]
    samples = _cases(fast.config)["mixed"]
    assert_same_batch(fast(samples, with_action_token=False), reference(samples, with_action_token=False))


def test_history_and_current_frames_of_one_size_share_a_group_and_keep_their_order(monkeypatch):
    fast, reference = _pair(_config("cnn", vision={"history_image_size": 112}, max_history_frames=3))
    samples = [_with_wrist(nav_sample(i, history=h), 30 + i) for i, h in enumerate((2, 0, 5))]
    samples = [
        dataclasses.replace(s, history=[image(500 + j, 112) for j in range(len(s.history))]) for s in samples
    ]
    calls = _count_reference_calls(monkeypatch, fast)
    assert_same_batch(fast(samples), reference(samples))
    assert not calls


@pytest.mark.parametrize("tower", list(TOWERS))
def test_the_model_loss_is_the_same_on_both_batches(tower):
    model = tiny_model(0, vision=TOWERS[tower], mani_cameras=CAMERAS).eval()
    samples = _cases(model.config)["mixed"]
    assert model.processor.fast
    reference = OneVLAProcessor(model.config, model.processor.normalizer, fast=False)
    results = []
    with torch.no_grad():
        for batch in (model.processor(samples), reference(samples)):
            torch.manual_seed(5)  # the same flow noise for both
            loss, metrics = model.compute_loss(batch)
            results.append((loss, metrics))
    (fast_loss, fast_metrics), (ref_loss, ref_metrics) = results
    assert torch.isfinite(ref_loss) and torch.equal(fast_loss, ref_loss)
    assert fast_metrics == ref_metrics


def test_a_prompt_seen_before_costs_no_qwen_processor_call(monkeypatch):
    fast, reference = _pair(_config("cnn"))
    cases = _cases(fast.config)
    fast(cases["mixed"])  # warm-up: one cache entry per (text, image sizes)
    entries = len(fast._prompts)
    # The same instructions and image counts, other images and states: only cached prompts are needed.
    later = [
        mani_sample(7, cameras=CAMERAS),
        _with_wrist(nav_sample(8, history=3), 70),
        _with_wrist(vqa_sample(9), 71),
    ]
    expected = reference(later)

    def refuse(*args, **kwargs):
        raise AssertionError("the fast path called the Qwen processor for a cached prompt")

    for cls in (Qwen2_5_VLProcessor, Qwen2VLImageProcessor):
        for name in ("__call__", "preprocess", "apply_chat_template"):
            if hasattr(cls, name):
                monkeypatch.setattr(cls, name, refuse)
    assert_same_batch(fast(later), expected)
    assert len(fast._prompts) == entries


def test_the_prompt_cache_is_bounded_and_drops_the_least_recently_used():
    fast, reference = _pair(_config("cnn"))
    fast.prompt_cache_size = 2
    samples = [
        dataclasses.replace(mani_sample(i, cameras=CAMERAS), instruction=f"task {i}") for i in range(3)
    ]
    fast(samples[:2])
    fast(samples[:1])  # task 0 is now the most recently used
    assert_same_batch(fast(samples[2:]), reference(samples[2:]))
    assert [key[0] for key in fast._prompts] == ["task 0", "task 2"]


def test_an_image_size_qwen_would_change_takes_the_reference_path(monkeypatch):
    """With a max_pixels below 112 x 112 Qwen's smart_resize shrinks the current frames (the history frames,
    48 px, it keeps): the fast path must not stand in for that, so every sample (each has a current frame)
    goes through the reference."""
    config = _config("cnn")
    qwens = [build_qwen_processor(config) for _ in range(2)]
    for qwen in qwens:
        qwen.image_processor = Qwen2VLImageProcessor(
            patch_size=8,
            merge_size=2,
            temporal_patch_size=1,
            size={"shortest_edge": 256, "longest_edge": 64 * 64},
        )
    fast = OneVLAProcessor(config, normalizer_for(config), qwens[0])
    reference = OneVLAProcessor(config, normalizer_for(config), qwens[1], fast=False)
    pixels = _QwenPixels.of(fast.qwen.image_processor)
    assert pixels.keeps(48, 48) and not pixels.keeps(112, 112)
    samples = _cases(config)["mixed"]
    calls = _count_reference_calls(monkeypatch, fast)
    batch = fast(samples)
    assert_same_batch(batch, reference(samples))
    assert len(calls) == len(samples)
    assert [1, 14, 14] not in batch[B.IMAGE_GRID_THW].tolist()  # Qwen did resize the 112 px frames


def test_settings_the_fast_path_does_not_replicate_take_the_reference_path(monkeypatch):
    fast, reference = _pair(_config("qwen_vit"))
    for processor in (fast, reference):
        processor.qwen.image_processor.do_normalize = False  # rescale only: not replicated
    samples = _cases(fast.config)["mixed"]
    calls = _count_reference_calls(monkeypatch, fast)
    assert_same_batch(fast(samples), reference(samples))
    assert len(calls) == len(samples)


def test_a_batch_partly_on_the_reference_path_keeps_every_image_in_sequence_order(monkeypatch):
    fast, reference = _pair(_config("cnn"))
    original = fast._build_prompt

    def navigation_on_the_reference_path(sizes, text, pixels):
        return None if text == nav_sample(0).instruction else original(sizes, text, pixels)

    monkeypatch.setattr(fast, "_build_prompt", navigation_on_the_reference_path)
    samples = _cases(fast.config)["mixed"]
    calls = _count_reference_calls(monkeypatch, fast)
    assert_same_batch(fast(samples), reference(samples))
    assert len(calls) == sum(s.task == "navi" for s in samples) > 0


def test_pixels_that_differ_from_qwens_on_the_probe_images_take_the_reference_path(monkeypatch):
    fast, reference = _pair(_config("cnn"))
    original = _QwenPixels.rows
    monkeypatch.setattr(_QwenPixels, "rows", lambda self, images: original(self, images) + 1.0)
    samples = _cases(fast.config)["mani"]
    calls = _count_reference_calls(monkeypatch, fast)
    with pytest.warns(UserWarning, match="reference path"):
        batch = fast(samples)
    assert_same_batch(batch, reference(samples))
    assert len(calls) == len(samples)


def _two(seed: int = 0) -> Sample:
    return mani_sample(seed, cameras=CAMERAS)


BAD_SAMPLES = {
    "missing camera": lambda: mani_sample(0),  # no wrist frame
    "float image": lambda: _bad(_two(), images={c: image(0).astype(np.float32) for c in CAMERAS}),
    "grey image": lambda: _bad(_two(), images={c: image(0)[..., 0] for c in CAMERAS}),
    "float history frame": lambda: _bad(_with_wrist(nav_sample(0), 1), history=[image(0, 48).astype(float)]),
    "task": lambda: _bad(_two(), task="fly"),
    "state": lambda: _bad(_two(), state=np.zeros(3, np.float32)),
    "actions": lambda: _bad(_two(), actions=np.zeros((2, 11), np.float32)),
}


@pytest.mark.parametrize("bad", list(BAD_SAMPLES))
def test_bad_samples_are_the_same_errors_on_both_paths(pairs, bad):
    messages = []
    for processor in pairs["cnn"]:
        good = mani_sample(1, cameras=CAMERAS)  # a good sample first: the error is the bad one's
        with pytest.raises(ConfigError) as error:
            processor([good, BAD_SAMPLES[bad]()])
        messages.append(str(error.value))
    assert messages[0] == messages[1]
    for processor in pairs["cnn"]:
        with pytest.raises(ConfigError, match="at least one sample"):
            processor([])


def test_a_processor_loaded_from_a_checkpoint_takes_the_fast_path(tmp_path, monkeypatch):
    config = _config("qwen_vit")
    OneVLAProcessor(config, normalizer_for(config)).save_pretrained(tmp_path)
    fast = OneVLAProcessor.from_pretrained(tmp_path, config)
    reference = OneVLAProcessor.from_pretrained(tmp_path, config, fast=False)
    assert fast.fast and not reference.fast
    samples = _cases(config)["mixed"]
    calls = _count_reference_calls(monkeypatch, fast)
    assert_same_batch(fast(samples), reference(samples))
    assert not calls
