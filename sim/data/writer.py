"""Write a LeRobot v3.0 dataset, one episode at a time, atomically.

Two steps, so that the expensive one runs in worker processes:
1. `encode_episode(spec, frames)` (in a worker) validates every frame against the spec, PNG-encodes the
   images and computes the episode's stats from the raw arrays. It returns a picklable `EncodedEpisode`.
2. `DatasetWriter.write_episode(episode, meta, vqa)` (in the one parent process) adds the index columns and
   commits the episode: the data file (and VQA file) under a temporary name then `os.replace`, then the
   last meta/episodes file, meta/tasks.parquet, meta/stats.json and, last, meta/info.json, each replaced
   whole. meta/episodes holds `EPISODES_PER_META_FILE` rows per file (file-000 up to 1000 episodes), so a
   commit costs the same at 100 episodes as at 100 000 (rewriting one file of all rows grew to 0.1 s per
   commit at 1000 episodes, measured).
   meta/info.json is the commit record: a process killed at any point leaves a dataset whose info.json
   counts only complete episodes; readers ignore anything beyond its totals, and a writer resumed on the
   dataset deletes those leftovers and writes on. (Atomic against a killed process; we do not fsync, so a
   power cut may lose the last episodes.)

Conventions, LeRobot v3's unless noted: one data file per episode (v3 packs episodes into files of up to
`data_files_size_in_mb`; one per file keeps writes atomic and small, and readers follow each episode's
`data/chunk_index` / `data/file_index`); images as `{"bytes": PNG, "path": None}` structs; meta/stats.json
the aggregate of the per-episode stats that meta/episodes holds in "stats/<feature>/<stat>" columns;
meta/tasks.parquet with columns task_index and task, the task marked as the pandas index, as LeRobot reads
it (`pandas.read_parquet(...).index` holds the task strings); parquet page checksums on (our choice), so
the reader catches corrupted pages.
"""

import io
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from PIL import Image

from onevla import outdir
from onevla.errors import DataError
from onevla.sim import contracts as C
from onevla.sim.data import schema as S
from onevla.sim.data import stats as stats_lib
from onevla.sim.data.reader import (
    arrow_type,
    data_schema,
    decode_image,
    episodes_schema,
    read_info,
    read_parquet,
    stats_from_row,
)

PNG_COMPRESS_LEVEL = 1  # zlib level: 3x faster than 6 on a 112 px render (0.7 vs 2.3 ms), files 40% larger
DATA_FILES_SIZE_IN_MB = 100  # LeRobot's defaults, recorded in info.json (we write one episode per file)
VIDEO_FILES_SIZE_IN_MB = 200
EPISODES_PER_META_FILE = 1000  # rows per meta/episodes file: a commit rewrites only the last one
INDEX_FEATURES = (S.TIMESTAMP, S.FRAME_INDEX, S.EPISODE_INDEX, S.INDEX, S.TASK_INDEX)  # added by the writer


@dataclass(frozen=True)
class EncodedEpisode:
    """One validated, encoded episode: built in a worker process, committed by the parent (picklable)."""

    columns: dict[str, list | np.ndarray]  # feature -> per-frame values: PNG bytes, (T, n) arrays, str lists
    length: int  # frames
    instruction: str  # the task string all frames share
    stats: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)  # per-feature episode stats


# --- encoding (worker side) -------------------------------------------------------------------------------
def encode_episode(spec: S.DatasetSpec, frames: list[dict]) -> EncodedEpisode:
    """Validate every frame against `spec` and encode it (images -> PNG); a bad frame is a DataError naming
    the frame, the feature, what was expected and what was given."""
    if not frames:
        raise DataError("an episode needs at least one frame; got none")
    features = spec.features()
    keys = spec.frame_keys()
    frame_features = {k: features[k] for k in keys if k != S.INSTRUCTION}
    for t, frame in enumerate(frames):
        if not isinstance(frame, dict):
            raise DataError(f"frame {t}: expected a dict of feature -> value; got {type(frame).__name__}")
        missing = [k for k in keys if k not in frame]
        if missing:
            raise DataError(
                f"frame {t}: missing feature {missing[0]!r} (missing: {missing}); a frame holds "
                f"exactly {list(keys)}"
            )
        extra = sorted(set(frame) - set(keys))
        if extra:
            raise DataError(
                f"frame {t}: unexpected feature {extra[0]!r} (extra: {extra}); a frame holds "
                f"exactly {list(keys)}"
            )
        for key, ft in frame_features.items():
            _check_value(frame[key], ft, key, t)
    instruction = _episode_instruction(frames)

    arrays: dict[str, np.ndarray | list] = {}
    for key, ft in frame_features.items():
        values = [frame[key] for frame in frames]
        if ft["dtype"] == "string":
            arrays[key] = values
            continue
        arrays[key] = np.stack(values)
        if ft["dtype"].startswith("float") and not np.all(np.isfinite(arrays[key])):
            t, dim = np.argwhere(~np.isfinite(arrays[key]))[0][:2]
            raise DataError(
                f"frame {t}, feature {key!r}: non-finite value {arrays[key][t].ravel()[dim]} at "
                f"dim {dim}; float features must be finite"
            )
    stats = _feature_stats(frame_features, arrays)
    columns = {
        key: [_png(image) for image in arrays[key]] if ft["dtype"] == "image" else arrays[key]
        for key, ft in frame_features.items()
    }
    return EncodedEpisode(columns=columns, length=len(frames), instruction=instruction, stats=stats)


def _check_value(value, feature: dict, key: str, t: int) -> None:
    where = f"frame {t}, feature {key!r}"
    if feature["dtype"] == "string":
        if not isinstance(value, str):
            raise DataError(f"{where}: expected str; got {type(value).__name__}")
        if key == S.TASK_TYPE and value not in C.TASK_TYPES:
            raise DataError(f"{where}: expected one of {C.TASK_TYPES}; got {value!r}")
        return
    dtype = "uint8" if feature["dtype"] == "image" else feature["dtype"]
    shape = tuple(feature["shape"])
    if not isinstance(value, np.ndarray):
        raise DataError(f"{where}: expected a numpy array {dtype} {shape}; got {type(value).__name__}")
    if value.dtype != np.dtype(dtype) or value.shape != shape:
        raise DataError(f"{where}: expected {dtype} {shape}; got {value.dtype} {value.shape}")


def _episode_instruction(frames: list[dict]) -> str:
    instruction = frames[0][S.INSTRUCTION]
    for t, frame in enumerate(frames):
        if not isinstance(frame[S.INSTRUCTION], str) or not frame[S.INSTRUCTION]:
            raise DataError(
                f"frame {t}, {S.INSTRUCTION!r}: expected a non-empty str; got {frame[S.INSTRUCTION]!r}"
            )
        if frame[S.INSTRUCTION] != instruction:
            raise DataError(
                f"frame {t}, {S.INSTRUCTION!r}: {frame[S.INSTRUCTION]!r} differs from frame 0's "
                f"{instruction!r}; an episode has one task string"
            )
    return instruction


def _png(image: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="PNG", compress_level=PNG_COMPRESS_LEVEL)
    return buffer.getvalue()


def _feature_stats(features: dict[str, dict], arrays: dict) -> dict[str, dict[str, np.ndarray]]:
    """Episode stats of every numeric and image feature present in `arrays` (raw, images uint8)."""
    out = {}
    for key, ft in features.items():
        if key not in arrays or not stats_lib.has_stats(ft):
            continue
        values = arrays[key]
        out[key] = (
            stats_lib.image_stats(values) if ft["dtype"] == "image" else stats_lib.numeric_stats(values)
        )
    return out


# --- the dataset (parent side) ----------------------------------------------------------------------------
class DatasetWriter:
    """Creates a dataset at `root`, or resumes the one there (same spec, else DataError)."""

    def __init__(self, root: Path | str, spec: S.DatasetSpec):
        self.root = Path(root)
        self.spec = spec
        self.features = spec.features()
        self._data_features = {k: ft for k, ft in self.features.items() if k not in INDEX_FEATURES}
        self._data_schema = data_schema(self.features)
        self._episodes_schema = episodes_schema(self.features)
        self._meta: list[dict] = []  # our EP_* columns of each committed episode (JSON columns as str)
        self._shard = self._episodes_schema.empty_table()  # committed rows of the last meta/episodes file
        self._tasks: list[str] = []
        self._stats: dict | None = None  # aggregate over the committed episodes
        # Per-episode stats as stored in meta/episodes, in episode order: the aggregate is always recomputed
        # from all of them in that order, so a resumed run writes the same stats.json as an unbroken one.
        self._episode_stats: list[dict] = []
        self._num_frames = 0
        self._num_vqa = 0
        if (self.root / S.INFO_PATH).exists():
            self._resume()
        else:
            self._write_meta(0, self._shard, self._tasks, {}, self._info(0, 0, 0, 0))

    # --- state -----------------------------------------------------------------------------------------
    @property
    def num_episodes(self) -> int:
        return len(self._meta)

    @property
    def num_frames(self) -> int:
        return self._num_frames

    def committed_seeds(self) -> set[int]:
        """EP_SEED of the committed episodes."""
        return {int(row[S.EP_SEED]) for row in self._meta}

    def episodes_meta(self) -> list[dict]:
        """Our EP_* columns of each committed episode (EP_SCENE and EP_METRICS decoded)."""
        return [
            {k: (json.loads(row[k]) if k in S.EPISODES_JSON_COLUMNS else row[k]) for k in S.EPISODE_META_KEYS}
            for row in self._meta
        ]

    def _resume(self) -> None:
        info = read_info(self.root)
        self._check_compatible(info)
        total, n_tasks = int(info["total_episodes"]), int(info["total_tasks"])
        rows = []
        for path, table in self._episode_files():
            committed = table.filter(pc.less(table.column(S.EPISODES_EPISODE_INDEX), total))
            if committed.num_rows < table.num_rows:  # rows of the episode in flight when a writer was killed
                if committed.num_rows or path == self._episodes_file(0):
                    _write_parquet(committed, path)
                else:
                    path.unlink()
            rows += committed.to_pylist()
            if committed.num_rows and committed.column(S.EPISODES_EPISODE_INDEX)[0].as_py() == _shard_start(
                total
            ):
                self._shard = committed
        rows.sort(key=lambda r: r[S.EPISODES_EPISODE_INDEX])
        if [r[S.EPISODES_EPISODE_INDEX] for r in rows] != list(range(total)):
            raise DataError(
                f"{self.root / 'meta' / 'episodes'}: info.json counts {total} episodes; the files hold rows "
                f"for {[r[S.EPISODES_EPISODE_INDEX] for r in rows][:20]}"
            )
        tasks_path = self.root / S.TASKS_PATH
        tasks = read_parquet(tasks_path).column(S.TASKS_TASK).to_pylist() if tasks_path.exists() else []
        if len(tasks) < n_tasks:
            raise DataError(f"{tasks_path}: info.json counts {n_tasks} tasks; the file holds {len(tasks)}")
        self._tasks = tasks[:n_tasks]
        self._meta = [{k: r[k] for k in S.EPISODES_EXTRA_COLUMNS} for r in rows]
        self._num_frames = sum(r[S.EPISODES_LENGTH] for r in rows)
        if self._num_frames != info["total_frames"]:
            raise DataError(
                f"{self.root / 'meta' / 'episodes'}: episode lengths sum to {self._num_frames}; info.json "
                f"counts {info['total_frames']} frames"
            )
        self._num_vqa = sum(r[S.EP_NUM_VQA] for r in rows)
        self._episode_stats = [stats_from_row(r, self.features) for r in rows]
        self._stats = stats_lib.aggregate(self._episode_stats) if self._episode_stats else None
        self._remove_leftovers(total)
        # A killed commit (or a killed resume) may have replaced tasks and stats before info.json: always
        # write back those of the committed episodes (cheap, and idempotent).
        info = self._info(total, self._num_frames, len(self._tasks), self._num_vqa)
        self._write_summary(self._tasks, self._stats or {}, info)

    def _episodes_file(self, shard: int) -> Path:
        return self.root / S.episode_file(S.EPISODES_PATH, shard)

    def _episode_files(self):
        """(path, table) of every meta/episodes file."""
        for path in S.episodes_files(self.root):
            yield path, read_parquet(path)

    def _check_compatible(self, info: dict) -> None:
        path = self.root / S.INFO_PATH
        if info["fps"] != self.spec.fps:
            raise DataError(
                f"{path}: fps is {info['fps']}, the spec has {self.spec.fps}; one dataset has one fps"
            )
        if info.get("robot_type") != self.spec.robot:
            raise DataError(
                f"{path}: robot_type is {info.get('robot_type')!r}, the spec has {self.spec.robot!r}"
            )
        suite = info.get("onevla", {}).get("suite")
        if suite != self.spec.suite:
            raise DataError(f"{path}: suite is {suite!r}, the spec has {self.spec.suite!r}")
        want = json.loads(json.dumps(self.features))
        have = info["features"]
        diffs = [f"{k}: missing on disk" for k in want if k not in have]
        diffs += [f"{k}: on disk but not in the spec" for k in have if k not in want]
        diffs += [f"{k}: on disk {have[k]}, spec {want[k]}" for k in want if k in have and have[k] != want[k]]
        if diffs:
            raise DataError(f"{path}: features differ from the spec; " + "; ".join(diffs))

    def _remove_leftovers(self, total: int) -> bool:
        """Delete files of uncommitted episodes (index >= total) and temporary files of a killed write;
        whether there were any. (A commit writes the data file first, so a killed commit that got as far as
        the meta files always leaves one.)"""
        leftovers = list(self.root.rglob("*.tmp"))
        for template in (S.DATA_PATH, S.VQA_PATH):
            top = self.root / template.split("/")[0]
            for path in S.chunk_files(top):
                if S.episode_of_file(path) >= total:
                    leftovers.append(path)
        for path in leftovers:
            path.unlink()
        return bool(leftovers)

    # --- commit ----------------------------------------------------------------------------------------
    def write_episode(self, episode: EncodedEpisode, meta: dict, vqa: list[dict] | None = None) -> int:
        """Commit one episode (see the module docstring for the order); returns its episode_index."""
        self._check_episode(episode)
        _check_meta(meta, self.spec.suite)
        vqa = vqa or []
        _check_vqa(vqa, episode.length)
        episode_index = self.num_episodes
        start = self._num_frames
        tasks = list(self._tasks)
        if episode.instruction not in tasks:
            tasks.append(episode.instruction)
        task_index = tasks.index(episode.instruction)

        index_arrays = {
            S.TIMESTAMP: (np.arange(episode.length) / self.spec.fps).astype(np.float32),
            S.FRAME_INDEX: np.arange(episode.length, dtype=np.int64),
            S.EPISODE_INDEX: np.full(episode.length, episode_index, dtype=np.int64),
            S.INDEX: np.arange(start, start + episode.length, dtype=np.int64),
            S.TASK_INDEX: np.full(episode.length, task_index, dtype=np.int64),
        }
        columns = {**episode.columns, **index_arrays}
        table = pa.Table.from_arrays(
            [_arrow_column(columns[k], ft) for k, ft in self.features.items()], schema=self._data_schema
        )
        _write_parquet(table, self.root / S.episode_file(S.DATA_PATH, episode_index))
        vqa_path = self.root / S.episode_file(S.VQA_PATH, episode_index)
        if vqa:
            rows = [{S.EPISODE_INDEX: episode_index, S.INDEX: start + r[S.VQA_FRAME_INDEX], **r} for r in vqa]
            _write_parquet(pa.Table.from_pylist(rows, schema=S.VQA_SCHEMA), vqa_path)
        elif vqa_path.exists():  # a leftover of an uncommitted episode with this index
            vqa_path.unlink()

        shard = episode_index // EPISODES_PER_META_FILE
        episode_stats = {
            **(episode.stats or self._decoded_stats(episode)),
            **_feature_stats(self.features, index_arrays),
        }
        row = {
            S.EPISODES_EPISODE_INDEX: episode_index,
            S.EPISODES_TASKS: [episode.instruction],
            S.EPISODES_LENGTH: episode.length,
            S.EPISODES_DATA_CHUNK: episode_index // S.CHUNK_SIZE,
            S.EPISODES_DATA_FILE: episode_index % S.CHUNK_SIZE,
            S.EPISODES_FROM: start,
            S.EPISODES_TO: start + episode.length,
            S.EPISODES_META_CHUNK: shard // S.CHUNK_SIZE,
            S.EPISODES_META_FILE: shard % S.CHUNK_SIZE,
            **{
                f"{S.STATS_PREFIX}{k}/{name}": v.tolist()
                for k, s in episode_stats.items()
                for name, v in s.items()
            },
            **_meta_columns(meta),
            S.EP_NUM_VQA: len(vqa),
        }
        previous = (
            self._shard if episode_index % EPISODES_PER_META_FILE else self._episodes_schema.empty_table()
        )
        rows = pa.concat_tables([previous, pa.Table.from_pylist([row], schema=self._episodes_schema)])
        rows = rows.combine_chunks()
        all_stats = [*self._episode_stats, stats_from_row(row, self.features)]
        stats = stats_lib.aggregate(all_stats)
        n_frames, n_vqa = start + episode.length, self._num_vqa + len(vqa)
        info = self._info(episode_index + 1, n_frames, len(tasks), n_vqa)
        self._write_meta(shard, rows, tasks, stats, info)
        self._meta.append({k: row[k] for k in S.EPISODES_EXTRA_COLUMNS})
        self._shard, self._tasks, self._stats, self._num_frames, self._num_vqa = (
            rows,
            tasks,
            stats,
            n_frames,
            n_vqa,
        )
        self._episode_stats = all_stats
        return episode_index

    def _check_episode(self, episode: EncodedEpisode) -> None:
        if not isinstance(episode, EncodedEpisode):
            raise DataError(
                f"write_episode takes an EncodedEpisode (from encode_episode); got {type(episode)}"
            )
        missing = [k for k in self._data_features if k not in episode.columns]
        extra = [k for k in episode.columns if k not in self._data_features]
        if missing or extra:
            raise DataError(
                f"episode columns do not match the dataset's features: missing {missing}, "
                f"extra {extra}; encode it with this dataset's spec"
            )
        for key, values in episode.columns.items():
            if len(values) != episode.length:
                raise DataError(
                    f"episode column {key!r} has {len(values)} frames, length is {episode.length}"
                )

    def _decoded_stats(self, episode: EncodedEpisode) -> dict:
        """Stats of an EncodedEpisode built without them (decodes its PNGs)."""
        arrays = {}
        for key, values in episode.columns.items():
            image = self.features[key]["dtype"] == "image"
            arrays[key] = np.stack([decode_image(b, key) for b in values]) if image else values
        return _feature_stats(self._data_features, arrays)

    def _info(self, n_episodes: int, n_frames: int, n_tasks: int, n_vqa: int) -> dict:
        return {
            "codebase_version": S.CODEBASE_VERSION,
            "robot_type": self.spec.robot,
            "total_episodes": n_episodes,
            "total_frames": n_frames,
            "total_tasks": n_tasks,
            "chunks_size": S.CHUNK_SIZE,
            "data_files_size_in_mb": DATA_FILES_SIZE_IN_MB,
            "video_files_size_in_mb": VIDEO_FILES_SIZE_IN_MB,
            "fps": self.spec.fps,
            "splits": {"train": f"0:{n_episodes}"},
            "data_path": S.DATA_PATH,
            "video_path": None,  # images live in the data files (PNG); mp4 is a later option
            "features": self.features,
            "onevla": {
                "suite": self.spec.suite,
                "vqa_path": S.VQA_PATH,
                "total_vqa": n_vqa,
                "image_encoding": S.IMAGE_ENCODING,
            },
        }

    def _write_meta(self, shard: int, rows: pa.Table, tasks: list[str], stats: dict, info: dict) -> None:
        """The last meta/episodes file, meta/tasks.parquet, meta/stats.json, then meta/info.json (the commit
        record)."""
        _write_parquet(rows, self._episodes_file(shard))
        self._write_summary(tasks, stats, info)

    def _write_summary(self, tasks: list[str], stats: dict, info: dict) -> None:
        _write_parquet(_tasks_table(tasks), self.root / S.TASKS_PATH)
        _write_text(json.dumps(stats_lib.to_json(stats), indent=4), self.root / S.STATS_PATH)
        _write_text(json.dumps(info, indent=4), self.root / S.INFO_PATH)


def _shard_start(n_episodes: int) -> int:
    """Index of the first episode in the meta/episodes file the next episode goes to."""
    return n_episodes - n_episodes % EPISODES_PER_META_FILE


def _meta_columns(meta: dict) -> dict:
    """The EP_* column values of a checked episode meta: JSON columns encoded, ints as Python ints."""
    out = {}
    for key, kind in S.EPISODE_META_KEYS.items():
        value = meta[key]
        if key in S.EPISODES_JSON_COLUMNS:
            value = _to_json(value)
        elif kind is int:
            value = int(value)
        out[key] = value
    return out


def _check_meta(meta: dict, suite: str) -> None:
    keys = S.EPISODE_META_KEYS  # key -> Python type
    if not isinstance(meta, dict):
        raise DataError(f"episode meta must be a dict with {list(keys)}; got {type(meta).__name__}")
    missing = [k for k in keys if k not in meta]
    extra = [k for k in meta if k not in keys]
    if missing or extra:
        raise DataError(f"episode meta: missing {missing}, unexpected {extra}; it holds exactly {list(keys)}")
    for key, kind in keys.items():
        value = meta[key]
        if kind is int:
            ok = isinstance(value, (int, np.integer)) and not isinstance(value, bool)
        else:
            ok = isinstance(value, kind)
        if not ok:
            raise DataError(f"episode meta {key!r}: expected {kind.__name__}; got {type(value).__name__}")
    if meta[S.EP_SUITE] != suite:
        raise DataError(
            f"episode meta {S.EP_SUITE!r} is {meta[S.EP_SUITE]!r}; this dataset is suite {suite!r}"
        )


def _check_vqa(rows: list[dict], length: int) -> None:
    for i, row in enumerate(rows):
        if not isinstance(row, dict) or set(row) != set(S.VQA_ROW_COLUMNS):
            given = sorted(row) if isinstance(row, dict) else type(row).__name__
            raise DataError(f"VQA row {i}: expected exactly the keys {list(S.VQA_ROW_COLUMNS)}; got {given}")
        for key, (kind, _) in S.VQA_ROW_COLUMNS.items():
            if not isinstance(row[key], kind) or (kind is int and isinstance(row[key], bool)):
                raise DataError(
                    f"VQA row {i}, {key!r}: expected {kind.__name__}; got {type(row[key]).__name__}"
                )
        if not 0 <= row[S.VQA_FRAME_INDEX] < length:
            raise DataError(
                f"VQA row {i}: frame_index {row[S.VQA_FRAME_INDEX]} outside the episode [0, {length})"
            )


def _arrow_column(values, feature: dict) -> pa.Array:
    """Per-frame values of one feature -> an Arrow array of `arrow_type(feature)`."""
    t = arrow_type(feature)
    if feature["dtype"] == "image":
        return pa.StructArray.from_arrays(
            [pa.array(values, pa.binary()), pa.nulls(len(values), pa.string())], fields=list(t)
        )
    if feature["dtype"] == "string":
        return pa.array(values, pa.string())
    values = np.asarray(values, dtype=feature["dtype"])
    if pa.types.is_fixed_size_list(t):
        return pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1), t.value_type), t.list_size)
    return pa.array(values.reshape(-1), t)


def _tasks_table(tasks: list[str]) -> pa.Table:
    """meta/tasks.parquet: task_index, task; pandas metadata makes `task` the index, as LeRobot's
    `pandas.DataFrame({"task_index": ...}, index=tasks).to_parquet()` writes it."""
    pandas_meta = {
        "index_columns": [S.TASKS_TASK],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": {"encoding": "UTF-8"},
            }
        ],
        "columns": [
            {
                "name": S.TASKS_TASK_INDEX,
                "field_name": S.TASKS_TASK_INDEX,
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": S.TASKS_TASK,
                "field_name": S.TASKS_TASK,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }
    schema = pa.schema(
        [(S.TASKS_TASK_INDEX, pa.int64()), (S.TASKS_TASK, pa.string())],
        metadata={"pandas": json.dumps(pandas_meta)},
    )
    return pa.Table.from_arrays(
        [pa.array(range(len(tasks)), pa.int64()), pa.array(tasks, pa.string())], schema=schema
    )


def _to_json(value: dict) -> str:
    return json.dumps(value, sort_keys=True, default=_json_default)


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (tuple, set)):
        return list(value)
    raise DataError(f"episode meta value {value!r} of type {type(value).__name__} is not JSON-serialisable")


def _write_parquet(table: pa.Table, path: Path) -> None:
    outdir.write_atomic(path, lambda tmp: pq.write_table(table, tmp, write_page_checksum=True))


def _write_text(text: str, path: Path) -> None:
    outdir.write_atomic(path, text + "\n")
