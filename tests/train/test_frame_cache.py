"""The decoded-frame cache of training data: samples drawn through it are the samples drawn without it (over
several passes, with and without augmentation, with a budget smaller than the data), it stays within its
byte budget, keeping the first images that fit, its arrays are never written into, and a negative budget
is refused naming the field."""

import dataclasses
import json

import numpy as np
import pytest
import tyro
from train_helpers import assert_same_samples, tiny_config, write_dataset

from onevla.errors import ConfigError
from onevla.images import resize_square
from onevla.sim import contracts as C
from onevla.train.config import TrainConfig
from onevla.train.data import TrainData
from onevla.train.frames import FRAME_CACHE_BYTES, FRAME_CACHE_MB, FrameCache
from onevla.train.order import KINDS, SPLITS
from onevla.train.trainer import _check_resume

MANI_LENGTHS = (5, 7, 4, 6)
NAVI_LENGTHS = (12, 3, 9)  # 12 frames: the last ones have the full 8 history frames
IMAGE_BYTES = 28 * 28 * 3  # one decoded camera image of the tiny datasets


@pytest.fixture(scope="module")
def roots(tmp_path_factory):
    """A manipulation dataset with image keypoints and a navigation-shaped one (every third frame without
    chain of thought); both hold global frame indices 0.., so only the dataset index tells their frames
    apart in the cache's keys."""
    mani, navi = tmp_path_factory.mktemp("mani"), tmp_path_factory.mktemp("navi")
    write_dataset(mani, MANI_LENGTHS, C.TASK_MANI, keypoints=True)
    write_dataset(navi, NAVI_LENGTHS, C.TASK_NAVI, seed=100, empty_cot_every=3)
    return [str(mani), str(navi)]


@pytest.fixture(scope="module")
def config():
    return tiny_config()


def _data(roots, config, frame_cache_bytes: int) -> TrainData:
    return TrainData(roots, config, val_episodes=0.25, seed=0, frame_cache_bytes=frame_cache_bytes)


def _draw_all(data: TrainData, augment_px: int, passes: int = 2) -> list:
    """Every item of every split and kind, `passes` times, each with its own seeded generator (so augmented
    draws differ between passes but not between two TrainData)."""
    samples = []
    for p in range(passes):
        for s, split in enumerate(SPLITS):
            for k, kind in enumerate(KINDS):
                for item in range(data.size(split, kind)):
                    rng = np.random.default_rng([p, s, k, item])
                    samples.append(data.sample(split, kind, item, rng, with_text=True, augment_px=augment_px))
    return samples


def _lookups(samples: list) -> int:
    """Images a list of samples looked up in the cache: each camera's image and each history frame."""
    return sum(len(s.images) + len(s.history) for s in samples)


# --- the same samples ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("augment_px", [0, 4])
def test_cached_samples_equal_uncached_over_two_passes(roots, config, augment_px):
    uncached, cached = _data(roots, config, 0), _data(roots, config, FRAME_CACHE_BYTES)
    first = _draw_all(cached, augment_px, passes=1)
    after_first = cached.frame_cache_stats()
    again = _draw_all(cached, augment_px, passes=2)  # pass 0 again, then pass 1: all from the cache
    reference = _draw_all(uncached, augment_px, passes=2)
    assert_same_samples(first, reference[: len(first)])
    assert_same_samples(again, reference)
    kinds = {s.task for s in first} | {"vqa" for s in first if s.question is not None}
    assert kinds == {"mani", "navi", "vqa"}
    assert any(len(s.history) == config.max_history_frames for s in first)
    assert any(s.keypoints is not None for s in first)

    # Every image is decoded once, in the first pass: the later passes only hit.
    stats = cached.frame_cache_stats()
    assert after_first["misses"] == after_first["entries"] < _lookups(first)
    assert stats["misses"] == after_first["misses"]
    assert stats["hits"] + stats["misses"] == _lookups(first) + _lookups(again)
    assert stats["bytes"] == stats["entries"] * IMAGE_BYTES <= stats["budget_bytes"] == FRAME_CACHE_BYTES
    assert 0 < stats["hit_rate"] < 1
    # The cache off decodes every lookup and holds nothing.
    off = uncached.frame_cache_stats()
    assert (off["hits"], off["entries"], off["bytes"], off["misses"]) == (0, 0, 0, _lookups(reference))


def _recorded(data: TrainData, monkeypatch) -> list:
    """The keys `data`'s cache is asked for, in order, from now on."""
    keys, get = [], data.frames.get
    monkeypatch.setattr(data.frames, "get", lambda key, decode: keys.append(key) or get(key, decode))
    return keys


@pytest.mark.parametrize("augment_px", [0, 4])
def test_a_budget_below_the_data_keeps_the_first_images_that_fit_and_the_samples(
    roots, config, augment_px, monkeypatch
):
    capacity = 25  # images; the data's are several times more (2 cameras x 46 frames, 2 splits)
    budget = capacity * IMAGE_BYTES + IMAGE_BYTES // 2  # room for 25.5 images holds 25
    cached = _data(roots, config, budget)
    keys = _recorded(cached, monkeypatch)
    samples = []
    for p in range(2):  # like _draw_all, checking the budget after every sample
        for s, split in enumerate(SPLITS):
            for k, kind in enumerate(KINDS):
                for item in range(cached.size(split, kind)):
                    rng = np.random.default_rng([p, s, k, item])
                    samples.append(
                        cached.sample(split, kind, item, rng, with_text=True, augment_px=augment_px)
                    )
                    stats = cached.frame_cache_stats()
                    assert stats["bytes"] == stats["entries"] * IMAGE_BYTES <= budget
    assert_same_samples(samples, _draw_all(_data(roots, config, 0), augment_px))
    first = list(dict.fromkeys(keys))[:capacity]  # the first distinct images asked for
    assert set(cached.frames._images) == set(first) and len(set(keys)) > 2 * capacity
    stats = cached.frame_cache_stats()
    assert stats["hits"] == sum(key in first for key in keys) - capacity  # each held one decoded once
    assert stats["hits"] + stats["misses"] == len(keys) == _lookups(samples)


def test_frame_cache_keeps_within_its_budget():
    """Images stored until the budget is full, then kept; one that does not fit is returned, not stored;
    a budget of 0 stores nothing."""
    cache = FrameCache(30)  # two 12-byte images
    decoded = []

    def decode(value):
        return lambda: decoded.append(value) or np.full((2, 2, 3), value, np.uint8)

    cache.get((0, 0, "a"), decode(0))
    cache.get((0, 1, "a"), decode(1))
    cache.get((1, 1, "a"), decode(2))  # another dataset's frame 1 is another image; no room for it
    assert cache.get((0, 0, "a"), decode(9))[0, 0, 0] == 0  # a hit
    assert cache.get((1, 1, "a"), decode(3))[0, 0, 0] == 3  # decoded again, still not stored
    assert decoded == [0, 1, 2, 3] and (1, 1, "a") not in cache and len(cache) == 2
    assert cache.stats() == {"hits": 1, "misses": 4, "entries": 2, "bytes": 24, "budget_bytes": 30,
                             "hit_rate": 0.2}  # fmt: skip
    assert not cache.get((0, 2, "a"), lambda: np.zeros((4, 4, 3), np.uint8)).flags.writeable
    off = FrameCache(0)
    assert off.get((0, 0, "a"), decode(0)).shape == (2, 2, 3) and len(off) == 0 and off.nbytes == 0
    assert off.stats()["misses"] == 1 and off.stats()["hit_rate"] == 0.0


# --- nothing writes into a cached image ---------------------------------------------------------------------
def test_cached_images_are_read_only_and_augmentation_leaves_them_intact(roots, config):
    data = _data(roots, config, FRAME_CACHE_BYTES)
    plain = _draw_all(data, augment_px=0, passes=1)
    cached = {key: image for key, image in data.frames._images.items()}
    before = {key: image.copy() for key, image in cached.items()}
    assert cached and all(not image.flags.writeable for image in cached.values())
    with pytest.raises(ValueError, match="read-only"):
        plain[0].images[config.mani_cameras[0]][0, 0, 0] = 1  # unaugmented samples carry the cached arrays

    for sample in _draw_all(data, augment_px=4, passes=2):
        for image in [*sample.images.values(), *sample.history]:
            assert image.flags.writeable and not any(np.shares_memory(image, c) for c in cached.values())
            image += 1  # whatever a consumer does to its augmented images
    assert data.frame_cache_stats()["misses"] == len(cached)  # the augmented passes decoded nothing
    for key, image in data.frames._images.items():
        assert image is cached[key] and not image.flags.writeable
        np.testing.assert_array_equal(image, before[key])


def test_the_processor_resize_copies_read_only_images(roots, config):
    """The processor's resize hands torch a writeable copy of a cached image, at its own size or another."""
    data = _data(roots, config, FRAME_CACHE_BYTES)
    image = data.sample("train", "mani", 0, np.random.default_rng(0)).images[config.mani_cameras[0]]
    assert not image.flags.writeable
    for size in (image.shape[0], config.vision.image_size):
        out = resize_square(image, size)
        assert out.shape == (size, size, 3) and out.flags.writeable and not np.shares_memory(out, image)


# --- configuration ------------------------------------------------------------------------------------------
def test_a_negative_budget_is_refused_naming_the_field(tmp_path, roots, config, capsys):
    with pytest.raises(ConfigError, match=r"frame_cache_mb .*MiB, >= 0 .*0: decode every image.*got -1"):
        TrainConfig(out=str(tmp_path / "run"), frame_cache_mb=-1)
    with pytest.raises(SystemExit) as exc:
        tyro.cli(TrainConfig, args=["--out", str(tmp_path / "run"), "--frame-cache-mb", "-5"])
    assert exc.value.code == 2 and "frame_cache_mb" in capsys.readouterr().err
    with pytest.raises(ConfigError, match=r"frame_cache_bytes .*bytes, >= 0 \(0: no cache\); got -1"):
        _data(roots, config, -1)
    assert TrainConfig(out=str(tmp_path / "run"), frame_cache_mb=0).frame_cache_mb == 0
    assert TrainConfig(out=str(tmp_path / "run")).frame_cache_mb == FRAME_CACHE_MB == FRAME_CACHE_BYTES >> 20


def test_a_resume_may_change_the_budget_or_predate_it(tmp_path):
    """The budget decides how often images are decoded, not what a step computes: a resume with another
    one, or of a run saved before the field existed, is not refused."""
    config = TrainConfig(out=str(tmp_path / "run"), frame_cache_mb=0)
    saved = json.loads(json.dumps(dataclasses.asdict(TrainConfig(out=str(tmp_path / "run")))))
    _check_resume(tmp_path / "run", config, {"config": saved, "world_size": 1}, 1, [])
    del saved["frame_cache_mb"]
    _check_resume(tmp_path / "run", config, {"config": saved, "world_size": 1}, 1, [])
    with pytest.raises(ConfigError, match="augment_px"):  # what does change a step is still refused
        _check_resume(tmp_path / "run", dataclasses.replace(config, augment_px=0),
                      {"config": saved, "world_size": 1}, 1, [])  # fmt: skip


def test_a_run_saved_before_colour_jitter_resumes_without_it_and_refuses_it_turned_on(tmp_path):
    """A run whose saved config predates `augment_colour` trained without colour jitter: resuming it with
    the default (off) is accepted, with jitter on it is refused naming the field."""
    config = TrainConfig(out=str(tmp_path / "run"))
    saved = json.loads(json.dumps(dataclasses.asdict(config)))
    del saved["augment_colour"]
    _check_resume(tmp_path / "run", config, {"config": saved, "world_size": 1}, 1, [])
    with pytest.raises(ConfigError, match=r"augment_colour 0\.0 -> 0\.3"):
        _check_resume(tmp_path / "run", dataclasses.replace(config, augment_colour=0.3),
                      {"config": saved, "world_size": 1}, 1, [])  # fmt: skip
