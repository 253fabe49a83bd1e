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

How the order is deterministic. Held-out validation episodes are a seeded choice per dataset. A global batch
is a pure function of (seed, step, data-order state): the kinds of its samples are drawn i.i.d. from the
mix by a generator seeded by (seed, step); the n-th item of a kind is `perm_epoch[n % size]` with
`perm_epoch` a permutation seeded by (seed, kind, epoch = n // size) (`OrderState`, saved in checkpoints);
each sample's own randomness (the chain-of-thought coin, augmentation offsets) comes from a generator
seeded by (seed, step, position in the global batch). Nothing depends on the rank or the world size:
every rank builds the same global batch and keeps its contiguous slice (`shard`), so a 2-process run sees
exactly the samples of a 1-process run with the same global batch.

Why batches mix tasks. The paper samples tasks 6:4 navigation:manipulation; we draw each sample's kind
independently, so one batch holds navigation, manipulation and VQA samples together, and the model masks
its losses per sample (`task_is_nav`, `is_vqa`, `has_action` and the per-task action-dim weights). Mixed
batches keep every optimiser step's gradient an unbiased estimate of the whole mix (task-homogeneous batches
make the update alternate between tasks, which the per-module learning rates and AdamW's moments then
chase), and keep the batch size per task free of the world size.
"""

from collections.abc import Callable
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from onevla.errors import ConfigError, DataError
from onevla.model.config import OneVLAConfig
from onevla.model.normalizer import Normalizer
from onevla.model.processor import Sample, history_indices
from onevla.sim import contracts as C
from onevla.sim.data import schema as S
from onevla.sim.data.reader import DatasetReader, decode_image, geometry_mismatch, read_parquet

# What one training sample is: a manipulation frame, a navigation frame, a VQA row.
# Data files kept in memory per dataset: shuffled items jump between episodes, and re-reading an episode's
# file per frame cost about 85 % of a sample's time. The demo's datasets (~17 MB per 1000 frames) fit whole.
READER_CACHE_BYTES = 2 << 30  # [bytes]
# Decoded images kept in memory per process (`FrameCache`; TrainConfig.frame_cache_mb sets it for a run):
# a decoded camera frame is H * W * 3 bytes (37,632 at 112 px), so the demo's bridge dataset (two 112 px
# cameras, 13,106 frames of 398 episodes: 986 MB = 940 MiB) fits whole. A larger dataset trains the same,
# only decoding more often.
FRAME_CACHE_MB = 1024  # [MiB]
FRAME_CACHE_BYTES = FRAME_CACHE_MB << 20  # [bytes]
KINDS = ("mani", "navi", "vqa")
SPLITS = ("train", "val")
# Fixed small ints that stand for names in seeds (SeedSequence takes tuples of non-negative ints).
_KIND_IDS = {"mani": 0, "navi": 1, "vqa": 2}
# One stream tag per use, so that no two generators share a seed by accident.
_STREAM_VAL, _STREAM_KINDS, _STREAM_ORDER, _STREAM_SAMPLE = 1, 2, 3, 4


def _rng(*ints: int) -> np.random.Generator:
    if any(int(i) < 0 for i in ints):
        raise ConfigError(f"seeds must be non-negative integers; got {ints}")
    return np.random.default_rng([int(i) for i in ints])


def _check_choice(name: str, value: str, valid: tuple[str, ...]) -> None:
    if value not in valid:
        raise ConfigError(f"{name} must be one of {', '.join(valid)}; got {value!r}")


# --- decoded frames -----------------------------------------------------------------------------------------
FrameKey = tuple[int, int, str]  # (dataset index in TrainData.roots, global frame index, camera)


class FrameCache:
    """Decoded camera images kept in memory up to a byte budget: without it training decodes every PNG
    again each epoch, and a navigation sample decodes up to 1 + max_history_frames (9) of them.

    Images are stored as they are first decoded until the budget is full, and kept: items come in a new
    random order each epoch, so an image is next needed about an epoch later, and evicting (least recently
    used, say) would only swap the images held at a cost; holding a share of the data, fill-and-keep hits on
    about that share of lookups. A dataset larger than the budget trains exactly as without the cache (the
    budget decides how often an image is decoded, never what a sample holds). Values are read-only
    (`flags.writeable` False), so a consumer that wrote into a cached image would fail loudly: the
    augmentation's `random_shift` returns new arrays and the processor's resize copies. One process draws its
    samples on one thread, so there is no locking; each DDP rank has its own cache, the budget is per process.

    Measured on a busy 2-core machine (indicative): drawing a demo-data manipulation sample (two 112 px
    cameras) 2.4 ms decoding against 1.2 ms cached; a 28 px navigation sample with 8 history frames 6.4 ms
    against 1.9 ms. Batches are still prepared before each step rather than beside it: with the cache a batch
    of 32 costs about 40 ms of a step of seconds, and a thread preparing the next batch earlier saved nothing
    with torch keeping both cores busy.
    """

    def __init__(self, budget_bytes: int):
        if budget_bytes < 0:
            raise ConfigError(
                f"frame_cache_bytes is the decoded-frame cache's budget in bytes, >= 0 (0: no cache); "
                f"got {budget_bytes}"
            )
        self.budget_bytes = int(budget_bytes)
        self.nbytes = 0  # [bytes] of the images held
        self.hits = self.misses = 0
        self._images: dict[FrameKey, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self._images)

    def __contains__(self, key: FrameKey) -> bool:
        return key in self._images

    def get(self, key: FrameKey, decode: Callable[[], np.ndarray]) -> np.ndarray:
        """The image of `key`: the cached one, or `decode()`'s, made read-only and stored if it fits."""
        image = self._images.get(key)
        if image is not None:
            self.hits += 1
            return image
        self.misses += 1
        image = decode()
        image.flags.writeable = False
        if self.nbytes + image.nbytes <= self.budget_bytes:
            self._images[key] = image
            self.nbytes += image.nbytes
        return image

    def stats(self) -> dict[str, int | float]:
        """hits, misses (images decoded) since construction; entries and bytes held, budget_bytes, and
        hit_rate = hits / (hits + misses) (0.0 before any lookup)."""
        lookups = self.hits + self.misses
        rate = self.hits / lookups if lookups else 0.0
        return {"hits": self.hits, "misses": self.misses, "entries": len(self._images), "bytes": self.nbytes,
                "budget_bytes": self.budget_bytes, "hit_rate": rate}  # fmt: skip


# --- datasets -> samples ------------------------------------------------------------------------------------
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
            val = sorted(int(e) for e in _rng(seed, _STREAM_VAL, r).choice(n, size=n_val, replace=False))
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
                items[split]["vqa"].append(_pairs(r, rows))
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
                f"--{field.replace('_', '-')} naming cameras it has"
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
        _check_choice("split", split, SPLITS)
        _check_choice("kind", kind, KINDS)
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
    ) -> Sample:
        """The `item`-th item of a split and kind as a model `Sample` (unnormalised state and actions).

        with_text: carry the frame's chain of thought (None when the frame has none; ignored for VQA).
        augment_px: shift every image (history frames too) by its own random integer offset (dy, dx) in
        [-augment_px, augment_px] [px] drawn from `rng`, padding by edge replication and cropping back to
        the stored size (DrQ's random shift, `random_shift`); 0 draws nothing and returns stored pixels
        (the frame cache's read-only arrays themselves: copy before writing into them).
        Embodied samples of datasets with image keypoints carry them (when their camera is the model's first),
        moved with their image's shift."""
        n = self.size(split, kind)
        if not 0 <= item < n:
            raise IndexError(f"{split} {kind} item {item} out of range [0, {n})")
        if augment_px < 0:
            raise ConfigError(f"augment_px must be >= 0; got {augment_px}")
        r, index = (int(v) for v in self._items[split][kind][item])
        reader, task_type = self.readers[r], self.task_types[r]
        row = self._vqa[r][index] if kind == "vqa" else None
        frame_index = row[S.INDEX] if row is not None else index  # global frame index in the dataset
        frame = reader.frame(frame_index, decode_images=False)
        cameras = self.config.cameras(task_type)
        images = {cam: self._image(r, frame_index, cam, frame) for cam in cameras}
        sample = Sample(
            images=images,
            instruction=frame[S.INSTRUCTION],
            state=np.asarray(frame[S.STATE], np.float32),  # (STATE_DIM,)
            task=task_type,
        )
        if row is not None:
            sample.question, sample.answer = row[S.VQA_QUESTION], row[S.VQA_ANSWER]
        else:
            if task_type == C.TASK_NAVI:
                t = int(frame[S.FRAME_INDEX])
                first = cameras[0]
                sample.history = [  # earlier frames of this episode: global index = index - t + h
                    self._image(r, index - t + h, first)
                    for h in history_indices(t, self.config.max_history_frames)
                ]
            chunk, mask = reader.action_chunk(index, self.config.head.horizon)  # (T, A), (T,) bool
            sample.actions, sample.chunk_mask = chunk, mask.astype(np.float32)
            cot = frame.get(S.COT)
            sample.text = cot if with_text and cot else None
            if frame.get(S.KEYPOINTS) is not None and cameras[0] == C.KEYPOINT_CAMERA:
                sample.keypoints = np.asarray(frame[S.KEYPOINTS], np.float32)
        if augment_px:
            shifted = {cam: random_shift(img, augment_px, rng) for cam, img in sample.images.items()}
            sample.images = {cam: img for cam, (img, _) in shifted.items()}
            sample.history = [random_shift(img, augment_px, rng)[0] for img in sample.history]
            if sample.keypoints is not None:  # they move with the pixels of their camera's image
                (dy, dx), (h, w) = shifted[C.KEYPOINT_CAMERA][1], sample.images[C.KEYPOINT_CAMERA].shape[:2]
                move = np.tile([2 * dx / w, 2 * dy / h], C.KEYPOINT_DIM // 2)  # (x, y) per keypoint
                sample.keypoints = (sample.keypoints + move).astype(np.float32)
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


def random_shift(
    image: np.ndarray, pad_px: int, rng: np.random.Generator
) -> tuple[np.ndarray, tuple[int, int]]:
    """(H, W, 3) -> ((H, W, 3), (dy, dx)): the image moved by a random integer offset (dy, dx) in
    [-pad_px, pad_px] [px] (out[y, x] = image[y - dy, x - dx], edge pixels replicated where that falls
    outside), and that offset: DrQ's random shift (Kostrikov et al. 2020), +-4 px by default
    (`augment_px`). The result is always a new, writeable array: `image` (a cached, read-only one) is only
    read."""
    dy, dx = (int(v) for v in rng.integers(-pad_px, pad_px + 1, size=2))
    h, w = image.shape[:2]
    padded = np.pad(image, ((pad_px, pad_px), (pad_px, pad_px), (0, 0)), mode="edge")
    return padded[pad_px - dy : pad_px - dy + h, pad_px - dx : pad_px - dx + w].copy(), (dy, dx)


# --- the mix of kinds ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Mix:
    """Sampling weights per kind (relative; renormalised over the kinds with a positive weight)."""

    mani: float = 0.0  # manipulation frames
    navi: float = 0.0  # navigation frames
    vqa: float = 0.0  # VQA rows

    def __post_init__(self):
        weights = self.weights()
        if any(not np.isfinite(w) or w < 0 for w in weights.values()) or not any(weights.values()):
            raise ConfigError(f"mix weights must be finite, >= 0 and at least one > 0; got {weights}")

    def weights(self) -> dict[str, float]:
        return {f.name: float(getattr(self, f.name)) for f in fields(self)}


def draw_kinds(seed: int, step: int, batch_size: int, mix: Mix, available: dict[str, int]) -> list[str]:
    """The kinds of the `batch_size` samples of global batch `step`: i.i.d. by the mix's weights, from a
    generator seeded by (seed, step) only (not by rank or world size). A kind with a positive weight but
    no items (`available` counts items per kind) is a ConfigError."""
    if batch_size < 1:
        raise ConfigError(f"batch_size must be >= 1; got {batch_size}")
    weights = mix.weights()
    absent = [k for k, w in weights.items() if w > 0 and available.get(k, 0) <= 0]
    if absent:
        raise ConfigError(
            f"the mix gives weight to kind(s) {absent} but the data has no such items (items per kind: "
            f"{ {k: available.get(k, 0) for k in KINDS} }); set their weight to 0 or add datasets"
        )
    kinds = [k for k in KINDS if weights[k] > 0]
    p = np.array([weights[k] for k in kinds])
    drawn = _rng(seed, _STREAM_KINDS, step).choice(len(kinds), size=batch_size, p=p / p.sum())
    return [kinds[i] for i in drawn]


# --- the data order -----------------------------------------------------------------------------------------
class OrderState:
    """The data-order state of one split (the trainer keeps one for "train"), saved in checkpoints for an
    exact resume: per kind, how many items have been drawn so far.

    The n-th drawn item of a kind is perm(epoch = n // size)[n % size], perm a permutation of range(size)
    seeded by (seed, kind, epoch): without replacement within an epoch, deterministic in (seed, epoch)."""

    def __init__(self, seed: int, sizes: dict[str, int]):
        unknown = set(sizes) - set(KINDS)
        if unknown:
            raise ConfigError(f"OrderState kinds must be among {', '.join(KINDS)}; got {sorted(unknown)}")
        self.seed = int(seed)
        self.sizes = {k: int(v) for k, v in sizes.items()}
        self.taken = dict.fromkeys(self.sizes, 0)
        self._perm: dict[str, tuple[int, np.ndarray]] = {}  # kind -> (epoch, (size,) permutation)

    def take(self, kind: str) -> int:
        """The next item index of `kind`; advances its counter."""
        _check_choice("kind", kind, tuple(self.sizes))
        size = self.sizes[kind]
        if size <= 0:
            raise ConfigError(f"kind {kind!r} has no items to draw")
        n = self.taken[kind]
        epoch = n // size
        if kind not in self._perm or self._perm[kind][0] != epoch:
            perm = _rng(self.seed, _STREAM_ORDER, _KIND_IDS[kind], epoch).permutation(size)  # (size,)
            self._perm[kind] = (epoch, perm)
        self.taken[kind] = n + 1
        return int(self._perm[kind][1][n % size])

    def state_dict(self) -> dict:
        return {"seed": self.seed, "sizes": dict(self.sizes), "taken": dict(self.taken)}

    def load_state_dict(self, d: dict) -> None:
        seed, sizes, taken = d.get("seed"), d.get("sizes"), d.get("taken", {})
        if seed != self.seed or sizes != self.sizes or set(taken) != set(self.sizes):
            raise ConfigError(
                f"data-order state does not match this data: saved seed {seed} sizes {sizes} (kinds "
                f"{sorted(taken)}), now seed {self.seed} sizes {self.sizes}; resume with the same data, seed"
            )
        self.taken = {k: int(v) for k, v in d["taken"].items()}


# --- global batches -----------------------------------------------------------------------------------------
def global_batch(
    data: TrainData,
    order: OrderState,
    seed: int,
    step: int,
    batch_size: int,
    mix: Mix,
    cot_prob: float = 0.0,
    augment_px: int = 0,
    positions: range | None = None,
) -> list[Sample]:
    """The training batch of global step `step` (advances `order` by the whole batch), or only the samples
    at `positions` of it: every rank draws the same kinds and items and builds just its own contiguous
    share (`shard_range`), so no rank decodes another's images.

    Kinds from `draw_kinds(seed, step)`, items from `order.take` in batch order; sample i's randomness (a
    coin with probability `cot_prob` for carrying the chain of thought, for "mani"/"navi", then the
    augmentation offsets) from a generator seeded by (seed, step, i)."""
    if not 0.0 <= cot_prob <= 1.0:
        raise ConfigError(f"cot_prob must be in [0, 1]; got {cot_prob}")
    sizes = data.sizes("train")
    if {k: order.sizes.get(k, 0) for k in KINDS} != sizes:
        raise ConfigError(f"the order state's sizes {order.sizes} are not the data's train sizes {sizes}")
    kinds = draw_kinds(seed, step, batch_size, mix, sizes)
    wanted = range(batch_size) if positions is None else positions
    samples = []
    for i, kind in enumerate(kinds):
        item = order.take(kind)
        if i not in wanted:
            continue
        rng = _rng(seed, _STREAM_SAMPLE, step, i)
        with_text = kind != "vqa" and bool(rng.random() < cot_prob)
        samples.append(data.sample("train", kind, item, rng, with_text=with_text, augment_px=augment_px))
    return samples


def shard_range(batch_size: int, rank: int, world: int) -> range:
    """Positions of rank `rank`'s contiguous equal share of a global batch of `world` ranks."""
    if world < 1 or not 0 <= rank < world:
        raise ConfigError(f"need world >= 1 and 0 <= rank < world; got rank {rank}, world {world}")
    if batch_size % world:
        raise ConfigError(f"batch size {batch_size} is not divisible by world size {world}")
    per = batch_size // world
    return range(rank * per, (rank + 1) * per)


def shard(samples: list, rank: int, world: int) -> list:
    """Rank `rank`'s contiguous equal slice of a list (a global batch, or a rank's share of it)."""
    part = shard_range(len(samples), rank, world)
    return samples[part.start : part.stop]
