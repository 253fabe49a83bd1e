"""Helpers for the training tests: small manipulation and navigation-shaped datasets written with the
project's own writer (through tests/data/tiny_dataset.py), and a tiny two-camera model config."""

import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parents[1] / "data"))  # tiny_dataset lives beside the dataset tests

from tiny_dataset import TINY_SPEC, episode_meta, random_frames, vqa_rows

from onevla.model.config import make_config
from onevla.sim import contracts as C
from onevla.sim.data import schema as S
from onevla.sim.data.writer import DatasetWriter, encode_episode

CAMERAS = (C.CAM_THIRD_PERSON, C.CAM_WRIST)
TEST_HEAD = {"hidden_size": 64, "num_layers": 2, "num_heads": 4}  # small head: quick processor/model tests


def tiny_config(**overrides):
    """The tiny preset with both tiny-dataset cameras at 112 px (the 28 px images are resized)."""
    defaults = {"mani_cameras": CAMERAS, "vision": {"image_size": 112}, "head": TEST_HEAD}
    return make_config("tiny", **{**defaults, **overrides})


def write_dataset(
    root, lengths, task_type: str, seed: int = 0, empty_cot_every: int = 0, keypoints: bool = False
) -> list[list[dict]]:
    """A dataset of episodes of `lengths` frames, all of `task_type`, episode i from seed `seed + i`, with
    VQA rows on every other frame. `empty_cot_every` > 0 blanks the chain of thought of every n-th frame;
    `keypoints` adds random image keypoints (the task's) to every frame. A navigation dataset is r2r's and
    records the egocentric camera, as the navigation suites do; a manipulation one is Bridge's, with two
    cameras.
    Returns the frames written, one list per episode."""
    spec = TINY_SPEC
    if keypoints:
        spec = dataclasses.replace(spec, keypoint_names=C.TASK_KEYPOINT_NAMES[task_type])
    if task_type == C.TASK_NAVI:
        spec = dataclasses.replace(spec, suite="r2r", robot="diffdrive", cameras=(C.CAM_EGO,))
    writer = DatasetWriter(root, spec)
    written = []
    for i, length in enumerate(lengths):
        frames = random_frames(length, seed=seed + i, task_type=task_type, spec=spec)
        rng = np.random.default_rng([seed + i, 5])
        for t, frame in enumerate(frames):
            if empty_cot_every and t % empty_cot_every == 0:
                frame[S.COT] = ""
            if keypoints:
                frame[S.KEYPOINTS] = rng.uniform(-0.8, 0.8, C.KEYPOINT_DIM).astype(np.float32)
        meta = episode_meta(seed + i, spec.suite)
        writer.write_episode(encode_episode(spec, frames), meta, vqa_rows(length))
        written.append(frames)
    return written


def train_config(datasets, out, model: dict | None = None, **overrides):
    """A 4-step tiny training run on `datasets` into `out` (32 px images of both tiny-dataset cameras,
    checkpoints every 2 steps, one thread, no validation or TensorBoard), with the paper's co-training (VQA
    and chain of thought, which the tiny preset leaves out) so every kind of sample trains: the trainer tests'
    baseline, with `overrides` and the model fields `model` (nested as make_config takes them, each section
    whole)."""
    from onevla.train.config import TrainConfig, model_overrides

    base = dict(
        preset="tiny", data=datasets, out=str(out), steps=4, batch_size=4, save_every=2, val_every=0,
        log_every=1, val_episodes=0.25, warmup_steps=1, progress=False, tensorboard=False, threads=1,
        vqa_share=0.1, cot_prob=0.5,
    )  # fmt: skip
    fields = {"vision": {"image_size": 32}, "mani_cameras": ("third_person", "wrist"), **(model or {})}
    return TrainConfig(**{**base, **overrides}, model=model_overrides(**fields))


def assert_same_samples(a: list, b: list) -> None:
    """Two lists of `Sample`s hold the same texts, uint8 images, history, state, actions, masks, keypoints."""
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert (x.task, x.instruction, x.text, x.question, x.answer) == (y.task, y.instruction, y.text,
                                                                         y.question, y.answer)  # fmt: skip
        assert x.images.keys() == y.images.keys()
        for cam in x.images:
            assert x.images[cam].dtype == y.images[cam].dtype == np.uint8
            np.testing.assert_array_equal(x.images[cam], y.images[cam])
        assert len(x.history) == len(y.history)
        for hx, hy in zip(x.history, y.history, strict=True):
            np.testing.assert_array_equal(hx, hy)
        np.testing.assert_array_equal(x.state, y.state)
        for name in ("actions", "chunk_mask", "keypoints"):
            if getattr(x, name) is None:
                assert getattr(y, name) is None, name
            else:
                np.testing.assert_array_equal(getattr(x, name), getattr(y, name))
