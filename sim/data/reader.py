"""Read a LeRobot v3.0 dataset with numpy, pyarrow and Pillow only.

Also the one definition of how features map to Arrow columns (`arrow_type`, `data_schema`,
`episodes_schema`), which the writer and the checker import:
- shape `[1]` numeric or string features are scalar columns (LeRobot: `datasets.Value`),
- shape `[n]` numeric features are fixed-size lists (`pa.list_(type, n)`, LeRobot: `Sequence(length=n)`),
- images are structs `{"bytes": binary, "path": string}` holding PNG bytes (Hugging Face's `Image`).

The reader trusts `meta/info.json` for what is committed: episode rows, tasks and files beyond its totals
(left by a writer killed mid-episode) are ignored. Every file problem is a `DataError` naming the file.
Episodes are located by their `data/chunk_index`, `data/file_index` and `dataset_from_index`, so files
that pack several episodes (as LeRobot's own writer makes them) read as well as ours (one per file).
"""

import io
import json
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

from onevla.errors import DataError
from onevla.sim import contracts as C
from onevla.sim.data import schema as S
from onevla.sim.data.stats import IMAGE_STATS_SHAPE, from_json, has_stats

_ARROW_DTYPES = {
    "float32": pa.float32(),
    "float64": pa.float64(),
    "int64": pa.int64(),
    "int32": pa.int32(),
    "bool": pa.bool_(),
    "string": pa.string(),
}
IMAGE_ARROW_TYPE = pa.struct([("bytes", pa.binary()), ("path", pa.string())])


# --- the format: features -> Arrow ----------------------------------------------------------------------
def arrow_type(feature: dict) -> pa.DataType:
    """The Arrow type of a feature's column (see the module docstring)."""
    dtype, shape = feature["dtype"], list(feature["shape"])
    if dtype == "image":
        return IMAGE_ARROW_TYPE
    if dtype not in _ARROW_DTYPES:
        raise DataError(
            f"feature dtype {dtype!r} is not supported; supported: image, {', '.join(_ARROW_DTYPES)}"
        )
    if shape == [1]:
        return _ARROW_DTYPES[dtype]
    if len(shape) == 1:
        return pa.list_(_ARROW_DTYPES[dtype], shape[0])
    raise DataError(f"feature shape {shape} is not supported (scalars [1] and vectors [n] are)")


def _hf_feature(feature: dict) -> dict:
    """The Hugging Face `datasets` feature description of a column (for the schema metadata)."""
    if feature["dtype"] == "image":
        return {"_type": "Image"}
    value = {"dtype": feature["dtype"], "_type": "Value"}
    if list(feature["shape"]) == [1]:
        return value
    return {"feature": value, "length": int(feature["shape"][0]), "_type": "Sequence"}


def data_schema(features: dict[str, dict]) -> pa.Schema:
    """Schema of a data file: one column per feature, in the features' order. The metadata carries the
    Hugging Face features, as `datasets` writes them, so `datasets.load_dataset("parquet")` decodes images."""
    hf = {"info": {"features": {key: _hf_feature(ft) for key, ft in features.items()}}}
    return pa.schema(
        [pa.field(key, arrow_type(ft)) for key, ft in features.items()],
        metadata={"huggingface": json.dumps(hf)},
    )


def _nested_list(inner: pa.DataType, depth: int) -> pa.DataType:
    for _ in range(depth):
        inner = pa.list_(inner)
    return inner


def stats_columns(features: dict[str, dict]) -> dict[str, pa.DataType]:
    """Per-episode stats columns of meta/episodes: "stats/<feature>/<stat>" -> type (nested lists, as LeRobot
    flattens them: vectors [n], images [3][1][1], count [1])."""
    cols = {}
    for key, ft in features.items():
        if not has_stats(ft):
            continue
        depth = len(IMAGE_STATS_SHAPE) if ft["dtype"] == "image" else 1
        for name in S.STAT_NAMES:
            inner, d = (pa.int64(), 1) if name == "count" else (pa.float64(), depth)
            cols[f"{S.STATS_PREFIX}{key}/{name}"] = _nested_list(inner, d)
    return cols


def episodes_schema(features: dict[str, dict]) -> pa.Schema:
    """Schema of meta/episodes: LeRobot v3's columns, the per-episode stats, then our EP_* columns."""
    fields = [
        pa.field(S.EPISODES_EPISODE_INDEX, pa.int64()),
        pa.field(S.EPISODES_TASKS, pa.list_(pa.string())),
    ]
    fields += [pa.field(name, pa.int64()) for name in S.EPISODES_INDEX_COLUMNS[1:]]
    fields += [pa.field(name, t) for name, t in stats_columns(features).items()]
    fields += [pa.field(name, t) for name, (_, t, _) in S.EPISODES_EXTRA_COLUMNS.items()]
    return pa.schema(fields)


def stats_from_row(row: dict, features: dict[str, dict]) -> dict[str, dict[str, np.ndarray]]:
    """The per-episode stats in an episodes row, as numpy arrays (features without stats columns skipped)."""
    flat = {}
    for column in stats_columns(features):
        if column in row and row[column] is not None:
            key, name = column[len(S.STATS_PREFIX) :].rsplit("/", 1)
            flat.setdefault(key, {})[name] = row[column]
    return from_json(flat)


# --- files ------------------------------------------------------------------------------------------------
def read_info(root: Path | str) -> dict:
    """meta/info.json, checked for a compatible codebase_version and the keys the reader needs."""
    path = Path(root) / S.INFO_PATH
    if not path.is_file():
        raise DataError(f"{path}: no such file; a LeRobot {S.CODEBASE_VERSION} dataset has {S.INFO_PATH}")
    try:
        info = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(info, dict):
        raise DataError(f"{path}: expected a JSON object, got {type(info).__name__}")
    version = info.get("codebase_version")
    if version is None:
        raise DataError(
            f"{path} has no codebase_version; this reader needs codebase_version {S.CODEBASE_VERSION!r} "
            f"(LeRobotDataset {S.CODEBASE_VERSION})"
        )
    if version != S.CODEBASE_VERSION:
        raise DataError(
            f"{path}: codebase_version is {version!r}, this reader needs {S.CODEBASE_VERSION!r}; convert the "
            f"dataset (LeRobot's convert_dataset_v21_to_v30 for v2.1) or regenerate it"
        )
    missing = [k for k in S.INFO_REQUIRED_KEYS if k not in info]
    if missing:
        raise DataError(f"{path}: missing {', '.join(missing)}")
    return info


def read_parquet(path: Path, columns: list[str] | None = None) -> pa.Table:
    """A parquet file as a table; a missing, truncated or corrupted file is a DataError naming it.
    Page checksums (our writer writes them) are verified, so flipped bytes in a data page are caught."""
    if not path.is_file():
        raise DataError(f"{path}: no such file")
    try:
        return pq.read_table(path, columns=columns, page_checksum_verification=True)
    except (pa.ArrowException, OSError) as exc:
        raise DataError(f"{path}: unreadable parquet, truncated or corrupted ({exc})") from exc


def decode_image(data: bytes, where: str) -> np.ndarray:
    """PNG (or any Pillow format) bytes -> (H, W, 3) uint8."""
    try:
        with Image.open(io.BytesIO(data)) as img:
            img.load()
            return np.asarray(img if img.mode == "RGB" else img.convert("RGB"))
    except Exception as exc:  # Pillow raises several kinds (OSError, SyntaxError, ValueError, zlib.error)
        raise DataError(f"{where}: image bytes do not decode ({exc})") from exc


def column_values(table: pa.Table, key: str, feature: dict, decode_images: bool = True, where: str = ""):
    """One feature's column as numpy: (T, n) vectors, (T,) scalars, (T, H, W, 3) uint8 images (or a list of
    PNG bytes when `decode_images` is False), a list of str for strings."""
    column = table.column(key)
    dtype = feature["dtype"]
    if dtype == "image":
        data = column.combine_chunks().field("bytes").to_pylist()
        if not decode_images:
            return data
        shape = tuple(feature["shape"])
        images = np.empty((len(data), *shape), dtype=np.uint8)
        for t, item in enumerate(data):
            image = decode_image(item, f"{where} feature {key!r} row {t}")
            if image.shape != shape:
                raise DataError(
                    f"{where} feature {key!r} row {t}: image shape {image.shape}, expected {shape}"
                )
            images[t] = image
        return images
    if dtype == "string":
        return column.to_pylist()
    np_dtype = np.dtype(dtype)
    if list(feature["shape"]) == [1]:
        return column.to_numpy().astype(np_dtype, copy=False)
    flat = column.combine_chunks().flatten().to_numpy(zero_copy_only=False)  # flatten honours slices
    return flat.reshape(len(column), int(feature["shape"][0])).astype(np_dtype, copy=False)


class DatasetReader:
    """Episodes, frames and action chunks of one dataset on disk.

    `info` (meta/info.json), `stats` (meta/stats.json as numpy arrays; {} when the file is absent, the
    normaliser refuses that), `tasks` (task_index -> instruction), `episodes` (one dict per committed
    episode: LeRobot's columns and ours, EP_SCENE and EP_METRICS decoded, the per-episode stats columns
    left out).
    """

    def __init__(self, root: Path | str, cache_bytes: int = 0):
        """`cache_bytes`: keep recently read data files in memory up to this size (always the last one), so
        random access across episodes (training) does not re-read a file per frame."""
        self.root = Path(root)
        self.info = read_info(self.root)
        self.features: dict[str, dict] = self.info["features"]
        self.fps = self.info["fps"]
        self.tasks = self._read_tasks()
        self.episodes = [_decode_row(row, self.root / S.EPISODES_DIR) for row in self._read_episode_rows()]
        self.stats = self._read_stats()
        self._from = np.array([ep[S.EPISODES_FROM] for ep in self.episodes], dtype=np.int64)
        self._to = np.array([ep[S.EPISODES_TO] for ep in self.episodes], dtype=np.int64)
        self._cache: OrderedDict[Path, pa.Table] = OrderedDict()  # data files read, least recent first
        self._cache_bytes = cache_bytes
        self._actions: dict[int, tuple[np.ndarray, str]] = {}  # episode -> ((T, A) actions, task type)

    # --- totals ------------------------------------------------------------------------------------------
    @property
    def num_episodes(self) -> int:
        return len(self.episodes)

    @property
    def num_frames(self) -> int:
        return int(self._to[-1]) if len(self._to) else 0

    def __len__(self) -> int:
        return self.num_frames

    # --- meta ------------------------------------------------------------------------------------------
    def _read_tasks(self) -> list[str]:
        total = int(self.info["total_tasks"])
        path = self.root / S.TASKS_PATH
        if total == 0 and not path.exists():
            return []
        table = read_parquet(path)
        for col in (S.TASKS_TASK, S.TASKS_TASK_INDEX):
            if col not in table.column_names:
                raise DataError(f"{path}: no column {col!r}; columns: {table.column_names}")
        by_index = dict(
            zip(
                table.column(S.TASKS_TASK_INDEX).to_pylist(),
                table.column(S.TASKS_TASK).to_pylist(),
                strict=True,
            )
        )
        if any(i not in by_index for i in range(total)):
            raise DataError(f"{path}: total_tasks is {total} but task indices are {sorted(by_index)}")
        return [by_index[i] for i in range(total)]

    def _read_episode_rows(self) -> list[dict]:
        total = int(self.info["total_episodes"])
        files = S.episodes_files(self.root)
        if not files:
            if total:
                raise DataError(f"{self.root / 'meta' / 'episodes'}: no episode files, info counts {total}")
            return []
        rows = []
        for path in files:
            # The per-episode stats stay on disk: check.py reads them, training needs only stats.json.
            table = read_parquet(path)
            keep = [c for c in table.column_names if not c.startswith(S.STATS_PREFIX)]
            rows += table.select(keep).to_pylist()
        rows = sorted(rows, key=lambda r: r[S.EPISODES_EPISODE_INDEX])
        rows = [r for r in rows if r[S.EPISODES_EPISODE_INDEX] < total]  # beyond: an interrupted write
        where = self.root / "meta" / "episodes"
        if [r[S.EPISODES_EPISODE_INDEX] for r in rows] != list(range(total)):
            raise DataError(
                f"{where}: info counts {total} episodes, the rows hold "
                f"episode indices {[r[S.EPISODES_EPISODE_INDEX] for r in rows][:20]}"
            )
        end = 0  # episodes are contiguous in global frame index, and their lengths add up to the total
        for r in rows:
            if r[S.EPISODES_FROM] != end or r[S.EPISODES_TO] - r[S.EPISODES_FROM] != r[S.EPISODES_LENGTH]:
                raise DataError(
                    f"{where}: episode {r[S.EPISODES_EPISODE_INDEX]} spans frames {r[S.EPISODES_FROM]}.."
                    f"{r[S.EPISODES_TO]} with length {r[S.EPISODES_LENGTH]}; it should start at {end}"
                )
            end = r[S.EPISODES_TO]
        if end != int(self.info["total_frames"]):
            raise DataError(
                f"{where}: episode lengths sum to {end}; {S.INFO_PATH} counts {self.info['total_frames']}"
            )
        return rows

    def _read_stats(self) -> dict:
        path = self.root / S.STATS_PATH
        if not path.is_file():
            return {}
        try:
            stats = from_json(json.loads(path.read_text()))
        except (json.JSONDecodeError, UnicodeDecodeError, TypeError, ValueError, AttributeError) as exc:
            raise DataError(f"{path}: not a stats file of feature -> stat -> list ({exc})") from exc
        counts = set()
        for key, s in stats.items():
            if self.features.get(key, {}).get("dtype") == "image":
                continue
            if "count" not in s or s["count"].shape != (1,):
                raise DataError(
                    f"{path}: feature {key!r}: count {s.get('count', 'absent')}, expected [total_frames]; "
                    f"`onevla data check {self.root}` lists what is wrong, `onevla data stats {self.root}` "
                    f"rewrites it"
                )
            counts.add(int(s["count"][0]))
        if counts and counts != {int(self.info["total_frames"])}:
            # A writer killed between stats.json and info.json: stats.json already holds the lost episode.
            # Never serve it: aggregate the committed episodes' own stats instead.
            return self._committed_stats()
        return stats

    def _committed_stats(self) -> dict:
        from onevla.sim.data.stats import aggregate

        total = int(self.info["total_episodes"])
        per_episode = []
        for path in S.episodes_files(self.root):
            for row in read_parquet(path).to_pylist():
                if row[S.EPISODES_EPISODE_INDEX] < total:
                    per_episode.append(stats_from_row(row, self.features))
        return aggregate(per_episode) if per_episode else {}

    # --- frames ------------------------------------------------------------------------------------------
    def data_path(self, episode_index: int) -> Path:
        ep = self.episodes[episode_index]
        return self.root / self.info["data_path"].format(
            chunk_index=ep[S.EPISODES_DATA_CHUNK], file_index=ep[S.EPISODES_DATA_FILE]
        )

    def _table(self, path: Path) -> pa.Table:
        if path in self._cache:
            self._cache.move_to_end(path)
            return self._cache[path]
        table = self._cache[path] = read_parquet(path)
        total = sum(t.nbytes for t in self._cache.values())
        while len(self._cache) > 1 and total > self._cache_bytes:
            _, dropped = self._cache.popitem(last=False)
            total -= dropped.nbytes
        return table

    def _episode_rows(self, episode_index: int, table: pa.Table, path: Path) -> pa.Table:
        """The rows of one episode in a data file (contiguous by global index, as v3 packs them)."""
        ep = self.episodes[episode_index]
        start, length = ep[S.EPISODES_FROM], ep[S.EPISODES_LENGTH]
        if S.INDEX not in table.column_names or table.num_rows == 0:
            raise DataError(f"{path}: no {S.INDEX!r} column or no rows (episode {episode_index})")
        offset = start - table.column(S.INDEX)[0].as_py()
        rows = table.slice(max(offset, 0), length)
        index = rows.column(S.INDEX).to_numpy()
        if offset < 0 or len(index) != length or index[0] != start or index[-1] != start + length - 1:
            raise DataError(
                f"{path}: episode {episode_index} should hold global indices {start}.."
                f"{start + length - 1}; the file does not"
            )
        return rows

    def _check_index(self, index: int) -> int:
        if not 0 <= index < self.num_frames:
            raise IndexError(f"frame index {index} out of range [0, {self.num_frames})")
        return int(np.searchsorted(self._to, index, side="right"))

    def episode(self, episode_index: int, decode_images: bool = True) -> dict[str, np.ndarray | list]:
        """All frames of one episode: feature -> (T, ...) arrays, images (T, H, W, 3) uint8 (PNG bytes if not
        `decode_images`), strings as lists; plus INSTRUCTION, the task string of each frame."""
        if not 0 <= episode_index < self.num_episodes:
            raise IndexError(f"episode {episode_index} out of range [0, {self.num_episodes})")
        path = self.data_path(episode_index)
        rows = self._episode_rows(episode_index, self._table(path), path)
        return self._to_numpy(rows, path, decode_images)

    def frame(self, index: int, decode_images: bool = True) -> dict:
        """One frame by global index: feature -> value (vectors (n,), images (H, W, 3), scalars, str)."""
        episode_index = self._check_index(index)
        path = self.data_path(episode_index)
        rows = self._episode_rows(episode_index, self._table(path), path)
        row = rows.slice(index - int(self._from[episode_index]), 1)
        return {key: value[0] for key, value in self._to_numpy(row, path, decode_images).items()}

    def _to_numpy(self, rows: pa.Table, path: Path, decode_images: bool) -> dict:
        out = {}
        for key, ft in self.features.items():
            if key not in rows.column_names:
                raise DataError(f"{path}: no column for feature {key!r}")
            out[key] = column_values(rows, key, ft, decode_images, where=str(path))
        out[S.INSTRUCTION] = [self._task(int(i), path) for i in out[S.TASK_INDEX]]
        return out

    def _task(self, task_index: int, path: Path) -> str:
        if not 0 <= task_index < len(self.tasks):
            raise DataError(
                f"{path}: task_index {task_index} not in meta/tasks.parquet ({len(self.tasks)} tasks)"
            )
        return self.tasks[task_index]

    # --- action chunks -----------------------------------------------------------------------------------
    def _episode_actions(self, episode_index: int) -> tuple[np.ndarray, str]:
        """(T, A) float32 actions and the task type of an episode, read once (only those columns)."""
        if episode_index not in self._actions:
            path = self.data_path(episode_index)
            table = read_parquet(path, columns=[S.ACTION, S.TASK_TYPE, S.INDEX])
            rows = self._episode_rows(episode_index, table, path)
            actions = column_values(rows, S.ACTION, self.features[S.ACTION]).astype(np.float32)
            self._actions[episode_index] = (actions, rows.column(S.TASK_TYPE)[-1].as_py())
        return self._actions[episode_index]

    def action_chunk(self, index: int, horizon: int) -> tuple[np.ndarray, np.ndarray]:
        """Actions of frames index .. index + horizon - 1 of the frame's episode, padded past its end with the
        terminal action: STOP for "navi", zero deltas and the episode's last gripper command
        for "mani".  -> (horizon, A) float32 actions, (horizon,) bool mask (True: a real frame)."""
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1; got {horizon}")
        episode_index = self._check_index(index)
        actions, task_type = self._episode_actions(episode_index)
        t = index - int(self._from[episode_index])
        real = actions[t : t + horizon]
        chunk = np.empty((horizon, actions.shape[1]), dtype=np.float32)
        chunk[: len(real)] = real
        chunk[len(real) :] = terminal_action(task_type, actions[-1], where=str(self.data_path(episode_index)))
        mask = np.arange(horizon) < len(real)
        return chunk, mask

    # --- VQA ---------------------------------------------------------------------------------------------
    def vqa_path(self, episode_index: int) -> Path:
        template = self.info.get("onevla", {}).get("vqa_path", S.VQA_PATH)
        return self.root / S.episode_file(template, episode_index)

    def vqa(self, episode_index: int | None = None) -> list[dict]:
        """VQA rows (episode_index, index, frame_index, camera, question_type, question, answer) of one
        episode, or of all committed episodes."""
        indices = range(self.num_episodes) if episode_index is None else [episode_index]
        rows = []
        for i in indices:
            if not 0 <= i < self.num_episodes:
                raise IndexError(f"episode {i} out of range [0, {self.num_episodes})")
            n = self.episodes[i].get(S.EP_NUM_VQA)
            path = self.vqa_path(i)
            if n == 0 or (n is None and not path.exists()):
                continue
            rows += read_parquet(path).to_pylist()
        return rows


def geometry_mismatch(episodes: list[dict]) -> str | None:
    """What is wrong with a dataset recorded with another scene geometry than this code builds, in one
    sentence; None when every episode matches (contracts.SCENE_GEOMETRY_VERSION). `episodes`: episode
    rows, decoded (`DatasetReader.episodes`, `DatasetWriter.episodes_meta()`) or as stored. A scene
    description without the version field is version 1; an episode of an unknown suite is left to the
    format checks."""
    from onevla.sim.registry import SUITES

    old: dict[tuple[str, int], list[int]] = {}  # (suite, recorded version) -> episode indices
    for index, ep in enumerate(episodes):
        suite, scene = SUITES.get(ep.get(S.EP_SUITE)), ep.get(S.EP_SCENE)
        if isinstance(scene, str):  # a raw meta/episodes row
            try:
                scene = json.loads(scene)
            except json.JSONDecodeError:
                continue  # the format checks report it
        recorded = scene.get(C.SCENE_GEOMETRY_VERSION, 1) if isinstance(scene, dict) else 1
        if suite is not None and recorded != suite.geometry_version:
            old.setdefault((suite.name, recorded), []).append(ep.get(S.EPISODES_EPISODE_INDEX, index))
    if not old:
        return None
    found = "; ".join(
        f"{len(idx)} of {len(episodes)} episodes (the first: episode {idx[0]}) were recorded with {name} "
        f"geometry version {version}, and this code builds version {SUITES[name].geometry_version}"
        for (name, version), idx in sorted(old.items())
    )
    return (
        f"{found}: their images and states show other objects than the envs now build (docs/protocols.md, "
        "object sizes); record the dataset again with `onevla generate --out NEW_DIR`"
    )


def terminal_action(task_type: str, last_action: np.ndarray, where: str = "") -> np.ndarray:
    """The action that pads a chunk past an episode's end.  (A,) float32 in the unified
    layout: the STOP one-hot for navigation, zero deltas and the last gripper command for manipulation."""
    if last_action.shape != (C.ACTION_DIM,):
        raise DataError(
            f"{where}: chunk padding needs the unified {C.ACTION_DIM}-dim action; "
            f"got shape {last_action.shape}"
        )
    pad = np.zeros(C.ACTION_DIM, dtype=np.float32)
    if task_type == C.TASK_NAVI:
        pad[C.NAV_STOP_INDEX] = 1.0
    elif task_type == C.TASK_MANI:
        pad[C.GRIPPER_INDEX] = last_action[C.GRIPPER_INDEX]
    else:
        raise DataError(f"{where}: task_type {task_type!r}, expected one of {C.TASK_TYPES}")
    return pad


def _decode_row(row: dict, where: Path) -> dict:
    """An episodes row with the JSON columns decoded (`where`: its meta/episodes folder, for errors)."""
    out = dict(row)
    for key in S.EPISODES_JSON_COLUMNS:
        if isinstance(out.get(key), str):
            try:
                out[key] = json.loads(out[key])
            except json.JSONDecodeError as exc:
                raise DataError(
                    f"{where}: episode {row.get(S.EPISODES_EPISODE_INDEX)}: {key} is not JSON ({exc})"
                ) from exc
    return out
