"""Training data: datasets on disk (through `onevla.sim.data.reader`) -> model `Sample`s, deterministically.

What one sample is. A training sample is one of three kinds (`KINDS`):
- "mani": one frame of a manipulation dataset: the model's manipulation cameras (`mani_cameras`),
  instruction, state, and the action chunk of the next `head.horizon` frames (padded past the episode's
  end with the terminal action, with its mask);
- "navi": the same for a navigation dataset with its navigation cameras (`nav_cameras`), plus earlier
  frames of the first of them chosen by the model's one history rule
  (`onevla.model.processor.history_indices`);
- "vqa": one VQA row of any dataset: the row frame's images, the question and the answer; no actions.
With `with_text` a frame also carries its chain of thought (stage 3's L_text).

The order the samples are drawn in is train/order.py's; the decoded-frame cache and the augmentation are
train/frames.py's. Held-out validation episodes are a seeded choice per dataset.
"""

from pathlib import Path

import numpy as np

from onevla.errors import ConfigError, DataError
from onevla.model.config import OneVLAConfig
from onevla.model.normalizer import Normalizer
from onevla.model.processor import Sample, observation_sample
from onevla.sim import contracts as C
from onevla.sim.data import schema as S
from onevla.sim.data.reader import DatasetReader, decode_image, geometry_mismatch, read_parquet
from onevla.train.frames import FRAME_CACHE_BYTES, FrameCache, colour_factors, colour_jitter, random_shift
from onevla.train.order import KINDS, SPLITS, STREAM_VAL, VQA, check_choice, seeded_rng

# Data files kept in memory per dataset: shuffled items jump between episodes, and re-reading an episode's
# file per frame cost about 85 % of a sample's time. The demo's datasets (~17 MB per 1000 frames) fit whole.
READER_CACHE_BYTES = 2 << 30  # [bytes]


class TrainData:
    """The training and validation items of several datasets, and the `Sample` of each item.

    Items per split and kind are int64 arrays (N, 2): (root index, global frame index) for "mani"/"navi",
    (root index, VQA row number in that dataset) for "vqa". Images are decoded from PNG when first drawn and
    kept, decoded, in a `FrameCache` of `frame_cache_bytes` [bytes] (0: decoded on every draw); besides them
    only the VQA rows (short strings), the item tables and the readers' data-file caches are in memory.
    """

    def __init__(
        self,
        roots: list[str | Path],
        model_config: OneVLAConfig,
        val_episodes: float = 0.05,
        seed: int = 0,
        min_val_episodes: int = 1,
        frame_cache_bytes: int = FRAME_CACHE_BYTES,
    ):
        if not roots:
            raise ConfigError("TrainData needs at least one dataset root (a directory with meta/info.json)")
        if not 0.0 <= val_episodes < 1.0:
            raise ConfigError(
                f"val_episodes is a fraction of each dataset's episodes, in [0, 1); got {val_episodes}"
            )
        if min_val_episodes < 0:
            raise ConfigError(f"min_val_episodes must be >= 0; got {min_val_episodes}")
        self.frames = FrameCache(frame_cache_bytes)  # decoded images of every split and kind
        self.roots = [Path(r) for r in roots]
        self.config = model_config
        self.seed = seed
        self.readers: list[DatasetReader] = []
        self.task_types: list[str] = []  # per root: "mani" or "navi"
        self.val_episodes: list[list[int]] = []  # per root: held-out episode indices, sorted
        self._vqa: list[list[dict]] = []  # per root: every VQA row of the dataset
        items: dict[str, dict[str, list[np.ndarray]]] = {s: {k: [] for k in KINDS} for s in SPLITS}
        for r, root in enumerate(self.roots):
            if not root.is_dir():
                raise DataError(
                    f"data root {root}: no such directory; give a dataset that `onevla generate` wrote"
                )
            reader = DatasetReader(root, cache_bytes=READER_CACHE_BYTES)
            if reader.num_episodes == 0:
                raise DataError(f"data root {root}: the dataset has no episodes")
            mismatch = geometry_mismatch(reader.episodes)
            if mismatch:
                raise DataError(f"data root {root}: {mismatch}")
            task_type = _task_type(reader)
            self._check_features(reader, task_type)
            n = reader.num_episodes
            n_val = 0 if n == 1 else min(n - 1, max(min_val_episodes, round(val_episodes * n)))
            val = sorted(int(e) for e in seeded_rng(seed, STREAM_VAL, r).choice(n, size=n_val, replace=False))
            vqa = reader.vqa()
            vqa_episode = np.array([row[S.EPISODE_INDEX] for row in vqa], dtype=np.int64)  # (R,)
            is_val_ep = np.isin(np.arange(n), val)  # (n,) bool
            for split in SPLITS:
                episodes = np.flatnonzero(is_val_ep == (split == "val"))
                frames = [np.arange(reader.episodes[e][S.EPISODES_FROM], reader.episodes[e][S.EPISODES_TO])
                          for e in episodes]  # fmt: skip
                frames_all = np.concatenate(frames) if frames else np.zeros(0, np.int64)
                items[split][task_type].append(_pairs(r, frames_all))
                rows = np.flatnonzero(np.isin(vqa_episode, episodes))
                items[split][VQA].append(_pairs(r, rows))
            self.readers.append(reader)
            self.task_types.append(task_type)
            self.val_episodes.append(val)
            self._vqa.append(vqa)
        self._items = {
            split: {k: np.concatenate(v) if v else np.zeros((0, 2), np.int64) for k, v in by_kind.items()}
            for split, by_kind in items.items()
        }

    def _check_features(self, reader: DatasetReader, task_type: str) -> None:
        """The cameras the model takes for the dataset's task type, and its state and action sizes, must be
        in the dataset (checked once, here)."""
        cameras = [k[len(S.IMAGE_PREFIX) :] for k in reader.features if k.startswith(S.IMAGE_PREFIX)]
        wanted = self.config.cameras(task_type)
        missing = [c for c in wanted if c not in cameras]
        if missing:
            field = "nav_cameras" if task_type == C.TASK_NAVI else "mani_cameras"
            raise DataError(
                f"data root {reader.root}: no camera(s) {missing}; the model's {task_type} samples use "
                f"{list(wanted)} ({field}), the dataset has {cameras}: train with "
                f"--model.{field.replace('_', '-')} naming cameras it has"
            )
        head = self.config.head
        for key, dim in ((S.STATE, head.state_dim), (S.ACTION, head.action_dim)):
            shape = list(reader.features.get(key, {}).get("shape", []))
            if shape != [dim]:
                raise DataError(
                    f"data root {reader.root}: feature {key!r} has shape {shape}; the model needs {[dim]}"
                )

    # --- sizes ----------------------------------------------------------------------------------------------
    def size(self, split: str, kind: str) -> int:
        check_choice("split", split, SPLITS)
        check_choice("kind", kind, KINDS)
        return len(self._items[split][kind])

    def items(self, split: str, kind: str) -> np.ndarray:
        """(N, 2) int64, a copy: (root index, global frame index) for "mani"/"navi", (root index, VQA row
        number of that dataset's `reader.vqa()`) for "vqa"."""
        self.size(split, kind)
        return self._items[split][kind].copy()

    def sizes(self, split: str) -> dict[str, int]:
        """Items per kind of a split (what `OrderState` takes)."""
        return {kind: self.size(split, kind) for kind in KINDS}

    def frame_cache_stats(self) -> dict[str, int | float]:
        """The decoded-frame cache's counters (`FrameCache.stats`): hits, misses, evictions, entries, bytes,
        budget_bytes, hit_rate."""
        return self.frames.stats()

    # --- samples --------------------------------------------------------------------------------------------
    def _image(self, r: int, index: int, camera: str, frame: dict | None = None) -> np.ndarray:
        """Camera `camera`'s decoded image of global frame `index` of dataset `r`, read-only, through the
        frame cache; `frame`: that frame undecoded when the caller has it (else read only on a miss)."""

        def decode() -> np.ndarray:
            reader = self.readers[r]
            undecoded = frame if frame is not None else reader.frame(index, decode_images=False)
            return _decode(reader, undecoded, camera)

        return self.frames.get((r, index, camera), decode)

    def sample(
        self,
        split: str,
        kind: str,
        item: int,
        rng: np.random.Generator,
        with_text: bool = False,
        augment_px: int = 0,
        augment_colour: float = 0.0,
    ) -> Sample:
        """The `item`-th item of a split and kind as a model `Sample` (unnormalised state and actions).

        with_text: carry the frame's chain of thought (None when the frame has none; ignored for VQA).
        augment_px: shift every image (history frames too) by its own random integer offset (dy, dx) in
        [-augment_px, augment_px] [px] drawn from `rng`, padding by edge replication and cropping back to
        the stored size (DrQ's random shift, `random_shift`); 0 draws nothing and returns stored pixels
        (the frame cache's read-only arrays themselves: copy before writing into them).
        augment_colour: jitter brightness, contrast and saturation of every image by factors in
        [1 - augment_colour, 1 + augment_colour], one draw from `rng` for the whole sample (after the
        shifts'; `colour_jitter`); 0 draws nothing.
        Embodied samples of datasets with image keypoints carry them (when their task's keypoint camera,
        contracts.TASK_KEYPOINT_CAMERA, is the model's first for the task), moved with their image's shift."""
        n = self.size(split, kind)
        if not 0 <= item < n:
            raise IndexError(f"{split} {kind} item {item} out of range [0, {n})")
        if augment_px < 0:
            raise ConfigError(f"augment_px must be >= 0; got {augment_px}")
        r, index = (int(v) for v in self._items[split][kind][item])
        reader, task_type = self.readers[r], self.task_types[r]
        row = self._vqa[r][index] if kind == VQA else None
        frame_index = row[S.INDEX] if row is not None else index  # global frame index in the dataset
        frame = reader.frame(frame_index, decode_images=False)
        cameras = self.config.cameras(task_type)
        images = {cam: self._image(r, frame_index, cam, frame) for cam in cameras}
        t = int(frame[S.FRAME_INDEX])  # the frame's step in its episode, whose frame h is index - t + h

        def frame_at(h: int) -> np.ndarray:
            return self._image(r, index - t + h, cameras[0])

        sample = observation_sample(self.config, task_type, images, frame[S.INSTRUCTION], frame[S.STATE], t,
                                    frame_at=frame_at if row is None else None)  # fmt: skip
        if row is not None:
            sample.question, sample.answer = row[S.VQA_QUESTION], row[S.VQA_ANSWER]
        else:
            chunk, mask = reader.action_chunk(index, self.config.head.horizon)  # (T, A), (T,) bool
            sample.actions, sample.chunk_mask = chunk, mask.astype(np.float32)
            cot = frame.get(S.COT)
            sample.text = cot if with_text and cot else None
            if frame.get(S.KEYPOINTS) is not None and cameras[0] == C.TASK_KEYPOINT_CAMERA[task_type]:
                sample.keypoints = np.asarray(frame[S.KEYPOINTS], np.float32)
        if augment_px:
            shifted = {cam: random_shift(img, augment_px, rng) for cam, img in sample.images.items()}
            sample.images = {cam: img for cam, (img, _) in shifted.items()}
            sample.history = [random_shift(img, augment_px, rng)[0] for img in sample.history]
            if sample.keypoints is not None:  # they move with the pixels of their camera's image
                (dy, dx), (h, w) = shifted[cameras[0]][1], sample.images[cameras[0]].shape[:2]
                move = np.tile([2 * dx / w, 2 * dy / h], len(sample.keypoints) // 2)  # (x, y) per keypoint
                sample.keypoints = (sample.keypoints + move).astype(np.float32)
        if augment_colour:
            factors = colour_factors(augment_colour, rng)
            sample.images = {cam: colour_jitter(img, factors) for cam, img in sample.images.items()}
            sample.history = [colour_jitter(img, factors) for img in sample.history]
        return sample

    # --- stats and records ----------------------------------------------------------------------------------
    def normalizer_stats(self) -> list[tuple[str, dict, dict]]:
        """(task type, action stats, state stats) per dataset from its meta/stats.json, as
        `Normalizer.from_stats` takes them; each stat a (nested) list of floats."""
        out = []
        for reader, task_type in zip(self.readers, self.task_types, strict=True):
            missing = [key for key in (S.ACTION, S.STATE) if key not in reader.stats]
            if missing:
                raise DataError(
                    f"data root {reader.root}: {S.STATS_PATH} is missing or lacks {missing}; the normaliser "
                    f"needs the stats of {S.ACTION!r} and {S.STATE!r} (`onevla data stats {reader.root}` "
                    "rewrites them from meta/episodes)"
                )
            action, state = ({name: np.asarray(v).tolist() for name, v in reader.stats[key].items()}
                             for key in (S.ACTION, S.STATE))  # fmt: skip
            out.append((task_type, action, state))
        return out

    def normalizer(self) -> Normalizer:
        """The model's normaliser from the datasets' stats, for the model config's action layout; its errors
        name the dataset's stats file."""
        layout = self.config.layout
        labels = [str(reader.root / S.STATS_PATH) for reader in self.readers]
        return Normalizer.from_stats(self.normalizer_stats(), layout.delta_dims, layout.nav_dims,
                                     layout.mani_dims, labels=labels)  # fmt: skip

    def describe(self) -> dict:
        """A JSON-able record of the data (saved in the run directory)."""
        datasets = []
        for r, (root, reader) in enumerate(zip(self.roots, self.readers, strict=True)):
            counts = {s: {k: int(np.sum(self._items[s][k][:, 0] == r)) for k in KINDS} for s in SPLITS}
            n_val = len(self.val_episodes[r])
            datasets.append(
                {
                    "root": str(root),
                    "task_type": self.task_types[r],
                    "episodes": {"train": reader.num_episodes - n_val, "val": n_val},
                    "val_episodes": list(self.val_episodes[r]),
                    "items": counts,
                    **recorded_with(reader),
                }
            )
        return {
            "seed": self.seed,
            "datasets": datasets,
            "items": {s: self.sizes(s) for s in SPLITS},
        }


RECORDED_SETTINGS = ("image_size", "turn_deg")  # env settings a policy is tied to, as recorded per episode


def recorded_with(reader: DatasetReader) -> dict:
    """What a dataset was recorded with, from its episodes' scene records: its suite(s) and the distinct
    values of the env settings in RECORDED_SETTINGS (sorted; a setting its env does not have is left out),
    e.g. {"suites": ["r2r"], "image_size": [112], "turn_deg": [15.0]}."""
    suites, settings = set(), {name: set() for name in RECORDED_SETTINGS}
    for episode in reader.episodes:
        suites.add(episode.get(S.EP_SUITE))
        env_config = (episode.get(S.EP_SCENE) or {}).get("config") or {}
        for name in RECORDED_SETTINGS:
            if env_config.get(name) is not None:
                settings[name].add(env_config[name])
    return {"suites": sorted(s for s in suites if s), **{k: sorted(v) for k, v in settings.items() if v}}


def _pairs(root_index: int, values: np.ndarray) -> np.ndarray:
    """(N,) ints -> (N, 2) int64 items (root index, value)."""
    values = np.asarray(values, np.int64)
    return np.stack([np.full(len(values), root_index, np.int64), values], axis=1)


def _task_type(reader: DatasetReader) -> str:
    """The dataset's task type, from its frames' task_type column (a dataset holds one suite, so one type)."""
    found: set[str] = set()
    paths = sorted({reader.data_path(e) for e in range(reader.num_episodes)})
    for path in paths:
        table = read_parquet(path, columns=[S.TASK_TYPE, S.INDEX])
        committed = table.column(S.INDEX).to_numpy() < reader.num_frames  # rows beyond: a killed write
        found |= set(np.asarray(table.column(S.TASK_TYPE).to_pylist(), dtype=object)[committed])
    if len(found) != 1 or next(iter(found)) not in C.TASK_TYPES:
        raise DataError(
            f"data root {reader.root}: frames have task types {sorted(found)}; a training dataset holds one "
            f"of {C.TASK_TYPES} (one dataset per suite): split it"
        )
    return found.pop()


def _decode(reader: DatasetReader, frame: dict, camera: str) -> np.ndarray:
    """One camera's PNG of an undecoded frame -> (H, W, 3) uint8, checked against the feature's shape."""
    key = S.IMAGE_PREFIX + camera
    where = f"{reader.root} frame {frame[S.INDEX]} feature {key!r}"
    image = decode_image(frame[key], where)
    shape = tuple(reader.features[key]["shape"])
    if image.shape != shape:
        raise DataError(f"{where}: image shape {image.shape}, expected {shape}")
    return image
