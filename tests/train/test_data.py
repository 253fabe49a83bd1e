"""Training data: held-out episodes, samples equal to the reader's frames, augmentation, a deterministic data
order that resumes exactly, global batches independent of the world size, and clear errors."""

import json
import re
import shutil

import numpy as np
import pytest
from tiny_dataset import strip_geometry_version
from train_helpers import assert_same_samples, tiny_config, write_dataset

from onevla.errors import ConfigError, DataError
from onevla.model import batch as B
from onevla.model.processor import OneVLAProcessor, history_indices
from onevla.sim import contracts as C
from onevla.sim.data import schema as S
from onevla.sim.data.reader import DatasetReader
from onevla.train.data import TrainData
from onevla.train.frames import colour_factors, colour_jitter
from onevla.train.order import KINDS, Mix, OrderState, draw_kinds, global_batch, shard

MANI_LENGTHS = (5, 7, 4, 6, 5, 4, 6, 5)
NAVI_LENGTHS = (12, 3, 9, 6)  # 12 frames: the last ones have the full 8 history frames


@pytest.fixture(scope="module")
def roots(tmp_path_factory):
    """A manipulation dataset and a navigation-shaped one (every third frame without chain of thought)."""
    mani, navi = tmp_path_factory.mktemp("mani"), tmp_path_factory.mktemp("navi")
    write_dataset(mani, MANI_LENGTHS, C.TASK_MANI)
    write_dataset(navi, NAVI_LENGTHS, C.TASK_NAVI, seed=100, empty_cot_every=3)
    return mani, navi


@pytest.fixture(scope="module")
def config():
    return tiny_config()


@pytest.fixture(scope="module")
def data(roots, config):
    return TrainData(list(roots), config, val_episodes=0.25, seed=0)


def _episode_of(reader: DatasetReader, kind: str, index: int) -> int:
    if kind == "vqa":
        return reader.vqa()[index][S.EPISODE_INDEX]
    return int(np.searchsorted([ep[S.EPISODES_TO] for ep in reader.episodes], index, side="right"))


# --- splits -------------------------------------------------------------------------------------------------
def test_val_episodes_are_held_out_from_train(data):
    assert data.task_types == ["mani", "navi"]
    assert [len(v) for v in data.val_episodes] == [2, 1]  # round(0.25 * 8), max(1, round(0.25 * 4))
    for r, reader in enumerate(data.readers):
        episodes = {}
        for split in ("train", "val"):
            episodes[split] = set()
            for kind in KINDS:
                for root_index, index in data.items(split, kind):
                    if root_index == r:
                        episodes[split].add(_episode_of(reader, kind, int(index)))
        assert episodes["val"] == set(data.val_episodes[r])
        assert episodes["train"] == set(range(reader.num_episodes)) - set(data.val_episodes[r])
    # Every frame of its task's kind and every VQA row is an item of exactly one split.
    mani_frames, navi_frames = (r.num_frames for r in data.readers)
    assert data.size("train", "mani") + data.size("val", "mani") == mani_frames
    assert data.size("train", "navi") + data.size("val", "navi") == navi_frames
    assert data.size("train", "vqa") + data.size("val", "vqa") == sum(len(r.vqa()) for r in data.readers)


def test_val_choice_is_fixed_by_the_seed(roots, config, data):
    again = TrainData(list(roots), config, val_episodes=0.25, seed=0)
    other = TrainData(list(roots), config, val_episodes=0.25, seed=1)
    assert again.val_episodes == data.val_episodes
    assert other.val_episodes != data.val_episodes


def test_a_one_episode_dataset_has_no_val_episode_and_a_task_absent_has_no_items(tmp_path, config):
    write_dataset(tmp_path, (4,), C.TASK_MANI)
    data = TrainData([tmp_path], config, val_episodes=0.5, min_val_episodes=3)
    assert data.val_episodes == [[]]
    assert data.sizes("train") == {"mani": 4, "navi": 0, "vqa": 2}
    assert data.sizes("val") == {"mani": 0, "navi": 0, "vqa": 0}
    described = json.loads(json.dumps(data.describe()))
    assert described["datasets"][0]["episodes"] == {"train": 1, "val": 0}
    assert described["items"]["train"]["mani"] == 4


def test_a_dataset_recorded_with_other_object_geometry_is_refused_naming_it(tmp_path, config):
    write_dataset(tmp_path, (4, 5), C.TASK_MANI)
    strip_geometry_version(tmp_path)
    expected = r"2 of 2 episodes \(the first: episode 0\) were recorded with bridge geometry version 1, and "
    with pytest.raises(DataError, match=rf"data root {tmp_path}: {expected}this code builds version 2"):
        TrainData([tmp_path], config)


# --- samples ------------------------------------------------------------------------------------------------
def test_frame_samples_equal_the_readers_frame_and_chunk(data, config):
    rng = np.random.default_rng(0)
    before = rng.bit_generator.state
    for kind in ("mani", "navi"):
        for item, (r, index) in enumerate(data.items("train", kind)):
            reader, frame = data.readers[r], data.readers[r].frame(int(index))
            s = data.sample("train", kind, item, rng, with_text=True)
            assert s.task == kind and s.instruction == frame[S.INSTRUCTION]
            cameras = config.cameras(kind)
            assert list(s.images) == list(cameras)
            for cam in cameras:  # augment_px = 0: the stored pixels exactly
                np.testing.assert_array_equal(s.images[cam], frame[S.IMAGE_PREFIX + cam])
            np.testing.assert_array_equal(s.state, frame[S.STATE])
            assert s.state.dtype == np.float32
            chunk, mask = reader.action_chunk(int(index), config.head.horizon)
            np.testing.assert_array_equal(s.actions, chunk)
            np.testing.assert_array_equal(s.chunk_mask, mask.astype(np.float32))
            assert s.chunk_mask.dtype == np.float32
            assert s.text == (frame[S.COT] or None)
            assert s.question is None and s.answer is None
            t = int(frame[S.FRAME_INDEX])
            expected = history_indices(t, config.max_history_frames) if kind == "navi" else []
            assert len(s.history) == len(expected)
            for h, image in zip(expected, s.history, strict=True):
                earlier = reader.frame(int(index) - t + h)
                assert earlier[S.EPISODE_INDEX] == frame[S.EPISODE_INDEX] and earlier[S.FRAME_INDEX] == h
                np.testing.assert_array_equal(image, earlier[S.IMAGE_PREFIX + cameras[0]])
            assert data.sample("train", kind, item, rng).text is None  # without with_text
    assert rng.bit_generator.state == before  # augment_px = 0 draws nothing
    navi_histories = [
        len(data.sample("train", "navi", i, rng).history) for i in range(data.size("train", "navi"))
    ]
    assert max(navi_histories) == config.max_history_frames and min(navi_histories) == 0
    navi_texts = [
        data.sample("train", "navi", i, rng, with_text=True).text for i in range(data.size("train", "navi"))
    ]
    assert None in navi_texts  # frames with an empty chain of thought carry none


def test_vqa_samples_carry_the_rows_question_answer_and_frame(data, config):
    rng = np.random.default_rng(0)
    for item, (r, row_index) in enumerate(data.items("train", "vqa")):
        reader = data.readers[r]
        row = reader.vqa()[int(row_index)]
        frame = reader.frame(row[S.INDEX])
        s = data.sample("train", "vqa", item, rng, with_text=True)
        assert (s.question, s.answer) == (row[S.VQA_QUESTION], row[S.VQA_ANSWER])
        assert s.task == data.task_types[r] and s.instruction == frame[S.INSTRUCTION]
        assert list(s.images) == list(config.cameras(s.task))  # the cameras of the dataset's task type
        for cam in s.images:
            np.testing.assert_array_equal(s.images[cam], frame[S.IMAGE_PREFIX + cam])
        assert s.actions is None and s.chunk_mask is None and s.history == [] and s.text is None


def _offset(shifted: np.ndarray, stored: np.ndarray, pad: int) -> tuple[int, int] | None:
    """The (dy, dx) with shifted[y, x] == stored[y - dy, x - dx] on the overlap, if any."""
    h, w = stored.shape[:2]
    for dy in range(-pad, pad + 1):
        for dx in range(-pad, pad + 1):
            out = shifted[max(dy, 0) : h + min(dy, 0), max(dx, 0) : w + min(dx, 0)]
            src = stored[max(-dy, 0) : h + min(-dy, 0), max(-dx, 0) : w + min(-dx, 0)]
            if np.array_equal(out, src):
                return dy, dx
    return None


def test_augmentation_shifts_each_image_by_its_own_offset_within_the_bound(data):
    rng = np.random.default_rng(1)
    navi_item = int(np.argmax([len(data.sample("train", "navi", i, rng).history)
                               for i in range(data.size("train", "navi"))]))  # fmt: skip
    offsets = []
    for kind, item in (("mani", 0), ("mani", 1), ("navi", navi_item), ("vqa", 0)):
        stored = data.sample("train", kind, item, rng)
        shifted = data.sample("train", kind, item, rng, augment_px=4)
        pairs = [(shifted.images[c], stored.images[c]) for c in stored.images]
        pairs += list(zip(shifted.history, stored.history, strict=True))
        for out, src in pairs:
            assert out.shape == src.shape and out.dtype == np.uint8
            offset = _offset(out, src, 4)
            assert offset is not None
            assert (offset == (0, 0)) == np.array_equal(out, src)
            offsets.append(offset)
        np.testing.assert_array_equal(shifted.state, stored.state)  # only the pixels move
    assert len(set(offsets)) > 3  # independent offsets per image (history frames too)


def test_colour_jitter_scales_brightness_contrast_and_saturation():
    image = np.random.default_rng(0).integers(0, 256, size=(6, 5, 3), dtype=np.uint8)
    image.flags.writeable = False  # as the frame cache's: only read
    np.testing.assert_array_equal(colour_jitter(image, np.ones(3)), image)
    halved = colour_jitter(image, np.array([0.5, 1.0, 1.0]))
    np.testing.assert_array_equal(halved, np.rint(image * 0.5).astype(np.uint8))
    grey = colour_jitter(image, np.array([1.0, 1.0, 0.0])).astype(int)  # no saturation: R = G = B
    assert np.abs(grey - grey[..., :1]).max() <= 1
    flat = colour_jitter(image, np.array([1.0, 0.0, 1.0])).astype(int)  # no contrast: the mean grey
    assert flat.max() - flat.min() <= 1
    assert abs(flat.mean() - (image.astype(np.float32) @ np.array([0.299, 0.587, 0.114])).mean()) <= 1
    bright = colour_jitter(np.full((2, 2, 3), 200, np.uint8), np.array([1.9, 1.0, 1.0]))
    assert bright.dtype == np.uint8 and (bright == 255).all()  # clipped, not wrapped


def test_colour_factors_lie_within_the_strength_and_refuse_one_outside_0_1():
    factors = np.stack([colour_factors(0.3, np.random.default_rng(i)) for i in range(200)])
    assert factors.min() >= 0.7 and factors.max() <= 1.3 and factors.std() > 0.1
    for bad in (1.0, -0.1):
        with pytest.raises(ConfigError, match=r"augment_colour must be in \[0, 1\)"):
            colour_factors(bad, np.random.default_rng(0))


def test_colour_augmentation_gives_every_image_of_a_sample_one_look(data):
    rng = np.random.default_rng(1)
    navi_item = int(np.argmax([len(data.sample("train", "navi", i, rng).history)
                               for i in range(data.size("train", "navi"))]))  # fmt: skip
    for seed, (kind, item) in enumerate((("mani", 0), ("navi", navi_item), ("vqa", 0))):
        stored = data.sample("train", kind, item, rng)
        jittered = data.sample("train", kind, item, np.random.default_rng(seed), augment_colour=0.4)
        factors = colour_factors(0.4, np.random.default_rng(seed))  # the sample's one draw
        pairs = [(jittered.images[c], stored.images[c]) for c in stored.images]
        pairs += list(zip(jittered.history, stored.history, strict=True))
        assert len(pairs) > 1 or kind != "navi"
        for out, src in pairs:
            np.testing.assert_array_equal(out, colour_jitter(src, factors))
            assert not np.array_equal(out, src)
        np.testing.assert_array_equal(jittered.state, stored.state)  # only the pixels change
        if stored.actions is not None:
            np.testing.assert_array_equal(jittered.actions, stored.actions)


@pytest.mark.parametrize("task", [C.TASK_MANI, C.TASK_NAVI])
def test_keypoints_ride_with_embodied_samples_and_move_with_their_image(tmp_path, config, data, task):
    written = write_dataset(tmp_path, (5, 6, 4), task, keypoints=True)
    with_keypoints = TrainData([tmp_path], config, val_episodes=0.3, seed=0)
    reader = with_keypoints.readers[0]
    camera = C.TASK_KEYPOINT_CAMERA[task]
    rng = np.random.default_rng(3)
    for item in range(with_keypoints.size("train", task)):
        index = int(with_keypoints.items("train", task)[item, 1])
        episode = _episode_of(reader, task, index)
        frame = written[episode][index - reader.episodes[episode][S.EPISODES_FROM]]
        stored = with_keypoints.sample("train", task, item, rng)
        np.testing.assert_array_equal(stored.keypoints, frame[S.KEYPOINTS])
        shifted = with_keypoints.sample("train", task, item, rng, augment_px=4)
        dy, dx = _offset(shifted.images[camera], stored.images[camera], 4)
        h, w = stored.images[camera].shape[:2]
        want = stored.keypoints.reshape(-1, 2) + np.array([2 * dx / w, 2 * dy / h])
        np.testing.assert_allclose(shifted.keypoints.reshape(-1, 2), want, atol=1e-6)
    assert with_keypoints.sample("train", "vqa", 0, rng).keypoints is None  # VQA supervises no keypoints


def test_keypoints_need_a_dataset_with_them_and_their_camera_first(tmp_path, data):
    write_dataset(tmp_path, (5, 6, 4), C.TASK_MANI, keypoints=True)
    rng = np.random.default_rng(3)
    assert data.sample("train", "mani", 0, rng).keypoints is None  # a dataset without them
    wrist_first = tiny_config(mani_cameras=(C.CAM_WRIST, C.CAM_THIRD_PERSON))  # the maps read the first one
    assert (
        TrainData([tmp_path], wrist_first, val_episodes=0.3, seed=0).sample("train", "mani", 0, rng).keypoints
        is None
    )


# --- order --------------------------------------------------------------------------------------------------
def test_each_epoch_visits_every_item_exactly_once():
    order = OrderState(seed=3, sizes={"mani": 7, "navi": 0, "vqa": 3})
    mani = [order.take("mani") for _ in range(21)]
    for epoch in range(3):
        assert sorted(mani[7 * epoch : 7 * epoch + 7]) == list(range(7))
    assert mani[:7] != mani[7:14]  # a new permutation each epoch
    assert sorted(order.take("vqa") for _ in range(3)) == [0, 1, 2]
    assert OrderState(seed=3, sizes={"mani": 7}).take("mani") == mani[0]  # deterministic in the seed
    with pytest.raises(ConfigError, match="no items"):
        order.take("navi")


def test_order_state_round_trip_continues_the_same_sequence():
    sizes = {"mani": 5, "navi": 4, "vqa": 3}
    straight = OrderState(seed=0, sizes=sizes)
    expected = [straight.take(k) for k in ["mani", "vqa"] * 6]
    first = OrderState(seed=0, sizes=sizes)
    got = [first.take(k) for k in ["mani", "vqa", "mani", "vqa", "mani", "vqa", "mani"]]
    saved = json.loads(json.dumps(first.state_dict()))
    resumed = OrderState(seed=0, sizes=sizes)
    resumed.load_state_dict(saved)
    got += [resumed.take(k) for k in ["vqa", "mani", "vqa", "mani", "vqa"]]
    assert got == expected
    with pytest.raises(ConfigError, match="sizes"):
        OrderState(seed=0, sizes={**sizes, "mani": 6}).load_state_dict(saved)
    with pytest.raises(ConfigError, match="kinds"):
        OrderState(seed=0, sizes={"images": 3})


# --- global batches -----------------------------------------------------------------------------------------
MIX = Mix(mani=0.4, navi=0.6, vqa=0.2)


def _batches(data, order, steps, batch_size=8):
    return [global_batch(data, order, 7, step, batch_size, MIX, cot_prob=0.5, augment_px=4) for step in steps]


def test_global_batch_is_a_pure_function_of_seed_step_and_order(data):
    sizes = data.sizes("train")
    one, two = OrderState(7, sizes), OrderState(7, sizes)
    a, b = _batches(data, one, range(3)), _batches(data, two, range(3))
    for x, y in zip(a, b, strict=True):
        assert_same_samples(x, y)
    assert one.state_dict() == two.state_dict()
    assert sum(one.state_dict()["taken"].values()) == 3 * 8
    # Resuming from a saved order state gives the batches of the straight run.
    resumed = OrderState(7, sizes)
    _batches(data, resumed, range(2))
    saved = resumed.state_dict()
    fresh = OrderState(7, sizes)
    fresh.load_state_dict(saved)
    assert_same_samples(_batches(data, fresh, [2])[0], a[2])
    assert {s.task for s in a[0] + a[1] + a[2]} == {"mani", "navi"}
    assert any(s.text is not None for b in a for s in b) and any(s.text is None for b in a for s in b)


def test_two_ranks_shards_concatenate_to_the_one_process_batch(data):
    sizes = data.sizes("train")
    (full,) = _batches(data, OrderState(7, sizes), [4])
    ranks = [shard(_batches(data, OrderState(7, sizes), [4])[0], rank, 2) for rank in range(2)]
    assert [len(r) for r in ranks] == [4, 4]
    assert_same_samples(ranks[0] + ranks[1], full)
    assert shard(full, 0, 1) == full
    with pytest.raises(ConfigError, match="divisible"):
        shard(full, 0, 3)


def test_draw_kinds_follows_the_mix_and_refuses_absent_kinds(data):
    available = data.sizes("train")
    draws = [k for step in range(100) for k in draw_kinds(0, step, 32, Mix(mani=0.4, navi=0.6), available)]
    assert set(draws) == {"mani", "navi"}  # vqa weight 0: never drawn
    assert abs(draws.count("navi") / len(draws) - 0.6) < 0.03
    assert set(draw_kinds(0, 0, 64, Mix(navi=1.0), available)) == {"navi"}
    assert draw_kinds(5, 9, 16, MIX, available) == draw_kinds(5, 9, 16, MIX, available)
    assert draw_kinds(5, 9, 16, MIX, available) != draw_kinds(5, 10, 16, MIX, available)
    with pytest.raises(ConfigError, match="navi"):
        draw_kinds(0, 0, 4, Mix(mani=0.4, navi=0.6), {"mani": 10, "navi": 0, "vqa": 3})
    with pytest.raises(ConfigError, match="at least one > 0"):
        Mix()
    with pytest.raises(ConfigError, match=">= 0"):
        Mix(mani=-1.0, navi=1.0)


def test_a_global_batch_is_model_ready(data, config):
    processor = OneVLAProcessor(config, data.normalizer())
    samples = global_batch(data, OrderState(0, data.sizes("train")), 0, 0, 6, Mix(mani=1, navi=1, vqa=1),
                           cot_prob=1.0, augment_px=4)  # fmt: skip
    batch = processor(samples)
    assert batch[B.ACTIONS].shape == (6, config.head.horizon, config.head.action_dim)
    assert batch[B.IS_VQA].tolist() == [s.answer is not None for s in samples]
    assert batch[B.TASK_IS_NAV].tolist() == [s.task == "navi" for s in samples]
    assert batch[B.HAS_ACTION].tolist() == [s.actions is not None for s in samples]
    stats = json.loads(json.dumps(data.normalizer_stats()))
    assert [task for task, _, _ in stats] == ["mani", "navi"]


# --- errors -------------------------------------------------------------------------------------------------
def test_a_root_that_is_not_a_dataset_is_an_error_naming_it(tmp_path, config):
    with pytest.raises(DataError, match="nowhere"):
        TrainData([tmp_path / "nowhere"], config)
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match="empty"):
        TrainData([tmp_path / "empty"], config)
    with pytest.raises(ConfigError, match="at least one"):
        TrainData([], config)


def test_a_dataset_lacking_a_model_camera_is_an_error_naming_both(roots):
    config = tiny_config(mani_cameras=(C.CAM_THIRD_PERSON, "top"))
    with pytest.raises(DataError, match=r"'top'.*wrist"):
        TrainData([roots[0]], config)


def test_each_dataset_is_checked_against_the_cameras_of_its_task_type(roots):
    """Manipulation and navigation datasets record different cameras; each is held to its own list."""
    assert TrainData(list(roots), tiny_config()).task_types == ["mani", "navi"]  # third_person+wrist; ego
    wrong = tiny_config(nav_cameras=(C.CAM_THIRD_PERSON,))
    with pytest.raises(DataError, match=r"navi samples use \['third_person'\] \(nav_cameras\), the dataset "
                       r"has \['ego'\]: train with --model\.nav-cameras"):  # fmt: skip
        TrainData([roots[1]], wrong)
    TrainData([roots[0]], wrong)  # the manipulation dataset is not held to the navigation cameras


def test_a_dataset_mixing_task_types_is_an_error(tmp_path, config):
    write_dataset(tmp_path / "a", (3, 3), C.TASK_MANI)
    write_dataset(tmp_path / "b", (3,), C.TASK_NAVI)
    shutil.copytree(tmp_path / "a", tmp_path / "mixed")
    shutil.copy(
        tmp_path / "b" / S.episode_file(S.DATA_PATH, 0), tmp_path / "mixed" / S.episode_file(S.DATA_PATH, 0)
    )
    with pytest.raises(DataError, match="task types"):
        TrainData([tmp_path / "mixed"], config)


def test_missing_stats_are_an_error_naming_the_dataset(tmp_path, roots, config):
    root = tmp_path / "nostats"
    shutil.copytree(roots[0], root)
    (root / S.STATS_PATH).unlink()
    with pytest.raises(DataError, match="nostats"):
        TrainData([root], config).normalizer_stats()


def test_stats_that_are_not_finite_are_an_error_naming_the_datasets_stats_file(tmp_path, roots, config):
    root = tmp_path / "nanstats"
    shutil.copytree(roots[0], root)
    stats = json.loads((root / S.STATS_PATH).read_text())
    stats[S.ACTION]["q99"] = [float("nan")] * len(stats[S.ACTION]["q99"])
    (root / S.STATS_PATH).write_text(json.dumps(stats))
    with pytest.raises(DataError, match=rf"{re.escape(str(root / S.STATS_PATH))}: the action stats q99"):
        TrainData([root], config).normalizer()


def test_bad_split_or_kind_names_list_the_valid_ones(data):
    with pytest.raises(ConfigError, match="train, val"):
        data.size("test", "mani")
    with pytest.raises(ConfigError, match="mani, navi, vqa"):
        data.sample("train", "nav", 0, np.random.default_rng(0))
    with pytest.raises(IndexError):
        data.sample("train", "mani", data.size("train", "mani"), np.random.default_rng(0))


def test_a_ranks_share_of_the_batch_is_built_alone_and_equals_its_slice(tmp_path):
    """Each rank builds only its positions of the global batch; the order state advances the same."""
    from onevla.train.order import shard_range

    roots = [tmp_path / "mani"]
    write_dataset(roots[0], [5, 6, 4, 7], "mani", seed=0)
    data = TrainData(roots, tiny_config(), val_episodes=0.25, seed=0)
    mix = Mix(mani=0.7, vqa=0.3)
    full_order, part_order = OrderState(0, data.sizes("train")), OrderState(0, data.sizes("train"))
    full = global_batch(data, full_order, 0, 3, 8, mix, cot_prob=0.5, augment_px=2)
    part = global_batch(
        data, part_order, 0, 3, 8, mix, cot_prob=0.5, augment_px=2, positions=shard_range(8, 1, 2)
    )
    assert part_order.state_dict() == full_order.state_dict()
    for a, b in zip(part, full[4:], strict=True):
        assert a.task == b.task and a.text == b.text and a.answer == b.answer
        for camera in a.images:
            np.testing.assert_array_equal(a.images[camera], b.images[camera])
