"""Check a dataset on disk against the format (`check_dataset`, or `check_metadata` for meta/ alone),
summarise it (`dataset_info`), and recompute its meta/stats.json (`episodes_stats`).

`check_dataset` reads every file the dataset references and reports each problem as one line that says
what is wrong where (file, episode, feature). It decodes only the first image of each camera per episode
(decoding all of them would take as long as training on them); every parquet page is checksum-verified.
`check_metadata` runs the same checks on meta/ only (info.json, tasks, episodes, stats.json): a fraction
of the time, and what `dataset_info` relies on.
"""

import json
from collections import Counter
from pathlib import Path

import numpy as np

from onevla.errors import DataError
from onevla.sim.data import schema as S
from onevla.sim.data import stats as stats_lib
from onevla.sim.data.reader import (
    DatasetReader,
    arrow_type,
    column_values,
    geometry_mismatch,
    read_info,
    read_parquet,
    stats_columns,
    stats_from_row,
)

TIMESTAMP_TOLERANCE = 1e-4  # [s] LeRobot's tolerance for timestamps against frame_index / fps
STATS_RTOL, STATS_ATOL = 1e-5, 1e-7  # stats.json against a recomputation from the episodes' stats
TOTAL_KEYS = ("total_episodes", "total_frames", "total_tasks")  # counts of meta/info.json


def check_dataset(root: Path | str) -> list[str]:
    """Every problem found in the dataset at `root`; empty when it is consistent."""
    root = Path(root)
    problems, info, tasks, rows = _check_meta(root)
    if rows is None:
        return problems
    _check_data_files(root, info, rows, tasks, problems)
    _check_vqa(root, info, rows, problems)
    _check_orphans(root, info, rows, problems)
    return problems


def check_metadata(root: Path | str) -> list[str]:
    """The problems `check_dataset` finds in meta/ alone (info.json, tasks.parquet, episodes, stats.json);
    no data or VQA file is read."""
    return _check_meta(Path(root))[0]


def _check_meta(root: Path, stats: bool = True) -> tuple[list[str], dict, list | None, list[dict] | None]:
    """(problems, info, tasks, committed episode rows) of meta/; rows is None when the checks of the data
    files cannot go on (info.json or meta/episodes unusable). `stats`: check meta/stats.json too."""
    try:
        info = read_info(root)
    except DataError as exc:
        return [str(exc)], {}, None, None
    problems = _check_info(info)
    if problems:
        return problems, info, None, None
    features = info["features"]
    n_episodes, n_frames = info["total_episodes"], info["total_frames"]
    if info["splits"] != {"train": f"0:{n_episodes}"}:
        problems.append(f"{S.INFO_PATH}: splits is {info['splits']}, expected {{'train': '0:{n_episodes}'}}")
    tasks = _check_tasks(root, info["total_tasks"], problems)
    rows = _check_episode_rows(root, features, n_episodes, n_frames, problems)
    if rows is not None and stats:
        _check_stats(root, features, rows, n_frames, problems)
    return problems, info, tasks, rows


def _check_info(info: dict) -> list[str]:
    """What the other checks rely on in meta/info.json: its keys, features, totals, fps and data_path."""
    problems = [f"{S.INFO_PATH}: missing key {k!r}" for k in S.INFO_KEYS if k not in info]
    features = info["features"]
    if not isinstance(features, dict) or not features:
        what = "an empty object" if isinstance(features, dict) else f"a {type(features).__name__}"
        return [
            *problems,
            f"{S.INFO_PATH}: features is {what}, expected an object of feature -> {{dtype, shape, ...}}",
        ]
    for key, ft in features.items():
        try:
            arrow_type(ft)
        except (DataError, KeyError, TypeError) as exc:
            problems.append(f"{S.INFO_PATH}: feature {key!r}: {exc}")
    for key in TOTAL_KEYS:
        value = info[key]
        if not isinstance(value, int) or isinstance(value, bool) or value < 0:
            problems.append(f"{S.INFO_PATH}: {key} is {value!r}, expected a non-negative integer")
    fps = info["fps"]
    if not isinstance(fps, int | float) or isinstance(fps, bool) or not fps > 0:
        problems.append(f"{S.INFO_PATH}: fps is {fps!r}, expected a positive number of frames per second")
    try:
        info["data_path"].format(chunk_index=0, file_index=0)
    except (AttributeError, KeyError, IndexError, ValueError):
        problems.append(
            f"{S.INFO_PATH}: data_path {info['data_path']!r} is not a template of chunk_index and "
            f"file_index (LeRobot's is {S.DATA_PATH!r})"
        )
    return problems


def _check_tasks(root: Path, total: int, problems: list[str]) -> list[str] | None:
    path = root / S.TASKS_PATH
    try:
        table = read_parquet(path)
    except DataError as exc:
        problems.append(str(exc))
        return None
    if not {S.TASKS_TASK_INDEX, S.TASKS_TASK} <= set(table.column_names):
        problems.append(f"{S.TASKS_PATH}: columns {table.column_names}, expected task_index and task")
        return None
    index = table.column(S.TASKS_TASK_INDEX).to_pylist()
    tasks = table.column(S.TASKS_TASK).to_pylist()
    if index != list(range(len(index))):
        problems.append(f"{S.TASKS_PATH}: task_index is {index[:20]}, expected 0..{len(index) - 1} in order")
    if len(tasks) != total:
        problems.append(f"{S.TASKS_PATH}: {len(tasks)} tasks, info.json counts total_tasks {total}")
    if len(set(tasks)) != len(tasks):
        dup = [t for t, n in Counter(tasks).items() if n > 1]
        problems.append(f"{S.TASKS_PATH}: duplicate tasks {dup[:5]}")
    return tasks[:total]


def _check_episode_rows(root, features, n_episodes, n_frames, problems) -> list[dict] | None:
    files = S.episodes_files(root)
    if not files:
        if n_episodes:
            problems.append(f"meta/episodes: no files, info.json counts {n_episodes} episodes")
        return [] if not n_episodes else None
    rows = []
    for path in files:
        try:
            table = read_parquet(path)
        except DataError as exc:
            problems.append(str(exc))
            return None
        missing = [
            c
            for c in (
                S.EPISODES_EPISODE_INDEX,
                S.EPISODES_TASKS,
                *S.EPISODES_DATA_INDEX_COLUMNS,
                *stats_columns(features),
            )
            if c not in table.column_names
        ]
        if missing:
            problems.append(f"{path.relative_to(root)}: missing columns {missing[:8]}")
            return None
        rows += table.to_pylist()
    rows.sort(key=lambda r: r[S.EPISODES_EPISODE_INDEX])
    indices = [r[S.EPISODES_EPISODE_INDEX] for r in rows]
    if indices[:n_episodes] != list(range(n_episodes)):
        problems.append(f"meta/episodes: episode_index is {indices[:20]}, expected 0..{n_episodes - 1}")
        return None
    if len(rows) > n_episodes:
        problems.append(
            f"meta/episodes: {len(rows) - n_episodes} rows beyond total_episodes {n_episodes} "
            f"(an interrupted write; a resumed writer replaces them)"
        )
    rows = rows[:n_episodes]
    null = {r[S.EPISODES_EPISODE_INDEX]: [c for c in stats_columns(features) if r[c] is None] for r in rows}
    null = {i: columns for i, columns in null.items() if columns}
    for i, columns in null.items():
        problems.append(f"meta/episodes: episode {i}: no per-episode stats in {columns[:4]}")
    if null:  # stats.json, their aggregate, cannot be recomputed
        return None
    expected_from = 0
    for r in rows:
        i, length = r[S.EPISODES_EPISODE_INDEX], r[S.EPISODES_LENGTH]
        if length <= 0:
            problems.append(f"meta/episodes: episode {i}: length {length}, expected > 0")
        if r[S.EPISODES_FROM] != expected_from or r[S.EPISODES_TO] != r[S.EPISODES_FROM] + length:
            problems.append(
                f"meta/episodes: episode {i}: dataset_from/to_index {r[S.EPISODES_FROM]}.."
                f"{r[S.EPISODES_TO]}, expected {expected_from}..{expected_from + length} "
                f"(contiguous, to - from = length)"
            )
        if not r[S.EPISODES_TASKS]:
            problems.append(f"meta/episodes: episode {i}: no tasks")
        expected_from += length
    if expected_from != n_frames:
        problems.append(
            f"meta/episodes: lengths sum to {expected_from} frames, info.json counts total_frames {n_frames}"
        )
    mismatch = geometry_mismatch(rows)
    if mismatch:
        problems.append(f"meta/episodes: {mismatch}")
    return rows


def _data_file(info: dict, row: dict) -> str:
    return info["data_path"].format(
        chunk_index=row[S.EPISODES_DATA_CHUNK], file_index=row[S.EPISODES_DATA_FILE]
    )


def _check_data_files(root, info, rows, tasks, problems) -> None:
    features, fps = info["features"], info["fps"]
    by_file: dict[str, list[dict]] = {}
    for r in rows:
        by_file.setdefault(_data_file(info, r), []).append(r)
    for rel, episodes in by_file.items():
        try:
            table = read_parquet(root / rel)
        except DataError as exc:
            problems.append(f"{exc} (episodes {[r[S.EPISODES_EPISODE_INDEX] for r in episodes][:10]})")
            continue
        schema_ok = True
        for key, ft in features.items():
            if key not in table.column_names:
                problems.append(f"{rel}: feature {key!r}: no column")
                schema_ok = False
            elif table.schema.field(key).type != arrow_type(ft):
                problems.append(
                    f"{rel}: feature {key!r}: column type {table.schema.field(key).type}, "
                    f"expected {arrow_type(ft)} (info.json: {ft['dtype']} {ft['shape']})"
                )
                schema_ok = False
        extra = [c for c in table.column_names if c not in features]
        if extra:
            problems.append(f"{rel}: columns not in info.json features: {extra}")
        if not schema_ok:
            continue
        index0 = table.column(S.INDEX)[0].as_py() if table.num_rows else 0
        for r in episodes:
            _check_episode_frames(rel, table, index0, r, features, fps, tasks, problems)


def _check_episode_frames(rel, table, index0, row, features, fps, tasks, problems) -> None:
    i, start, length = row[S.EPISODES_EPISODE_INDEX], row[S.EPISODES_FROM], row[S.EPISODES_LENGTH]
    where = f"{rel}: episode {i}"
    offset = start - index0
    rows = table.slice(max(offset, 0), length)
    if offset < 0 or rows.num_rows != length:
        problems.append(f"{where}: the file holds {rows.num_rows} of its {length} frames (global {start}..)")
        return
    frame_index = rows.column(S.FRAME_INDEX).to_numpy()
    if not np.array_equal(frame_index, np.arange(length)):
        problems.append(f"{where}: frame_index is not 0..{length - 1}")
    if not np.all(rows.column(S.EPISODE_INDEX).to_numpy() == i):
        problems.append(f"{where}: episode_index column is not {i} throughout")
    if not np.array_equal(rows.column(S.INDEX).to_numpy(), np.arange(start, start + length)):
        problems.append(f"{where}: index is not {start}..{start + length - 1} (contiguous)")
    ts = rows.column(S.TIMESTAMP).to_numpy().astype(np.float64)
    bad = np.flatnonzero(np.abs(ts - np.arange(length) / fps) > TIMESTAMP_TOLERANCE)
    if len(bad):
        t = bad[0]
        problems.append(
            f"{where}: feature 'timestamp': frame {t} has {ts[t]:.6f} s, expected frame_index / fps = "
            f"{t / fps:.6f} s ({len(bad)} frames off)"
        )
    task_index = rows.column(S.TASK_INDEX).to_numpy()
    if tasks is not None:
        invalid = sorted({int(k) for k in task_index if not 0 <= k < len(tasks)})
        if invalid:
            problems.append(f"{where}: task_index {invalid} not in meta/tasks.parquet ({len(tasks)} tasks)")
        elif any(tasks[int(k)] not in row[S.EPISODES_TASKS] for k in set(task_index.tolist())):
            problems.append(
                f"{where}: frames' tasks {[tasks[int(k)] for k in set(task_index.tolist())]} are "
                f"not the episode's tasks {row[S.EPISODES_TASKS]}"
            )
    for key, ft in features.items():
        try:
            if ft["dtype"] == "image":
                column_values(rows.slice(0, 1), key, ft, where=where)  # decodes and checks the shape
            elif ft["dtype"].startswith("float") and not np.all(np.isfinite(column_values(rows, key, ft))):
                problems.append(f"{where}: feature {key!r}: non-finite values")
        except DataError as exc:
            problems.append(str(exc))


def _check_vqa(root, info, rows, problems) -> None:
    template = info.get("onevla", {}).get("vqa_path", S.VQA_PATH)
    total = 0
    for r in rows:
        i, n = r[S.EPISODES_EPISODE_INDEX], r.get(S.EP_NUM_VQA) or 0
        total += n
        if not n:
            continue
        rel = S.episode_file(template, i)
        try:
            table = read_parquet(root / rel)
        except DataError as exc:
            problems.append(f"{exc} (episode {i}, {n} VQA rows)")
            continue
        if not table.schema.equals(S.VQA_SCHEMA, check_metadata=False):
            problems.append(f"{rel}: schema {table.schema.names}, expected {S.VQA_SCHEMA.names}")
            continue
        frame_index = table.column(S.VQA_FRAME_INDEX).to_numpy()
        if table.num_rows != n:
            problems.append(f"{rel}: {table.num_rows} VQA rows, meta/episodes counts {n} (episode {i})")
        if not np.all(table.column(S.EPISODE_INDEX).to_numpy() == i):
            problems.append(f"{rel}: episode_index is not {i} throughout")
        if np.any((frame_index < 0) | (frame_index >= r[S.EPISODES_LENGTH])):
            problems.append(f"{rel}: frame_index outside episode {i}'s 0..{r[S.EPISODES_LENGTH] - 1}")
        if not np.array_equal(table.column(S.INDEX).to_numpy(), r[S.EPISODES_FROM] + frame_index):
            problems.append(f"{rel}: index is not dataset_from_index + frame_index (episode {i})")
    counted = info.get("onevla", {}).get("total_vqa")
    if counted is not None and counted != total:
        problems.append(f"{S.INFO_PATH}: onevla.total_vqa is {counted}, the episodes hold {total} VQA rows")


def _check_orphans(root, info, rows, problems) -> None:
    """Data and VQA files no committed episode references (left by a writer killed mid-episode)."""
    template = info.get("onevla", {}).get("vqa_path", S.VQA_PATH)
    referenced = {_data_file(info, r) for r in rows}
    referenced |= {S.episode_file(template, r[S.EPISODES_EPISODE_INDEX]) for r in rows if r.get(S.EP_NUM_VQA)}
    for top in ("data", template.split("/")[0]):
        for path in sorted((root / top).glob("**/*.parquet")):
            rel = path.relative_to(root).as_posix()
            if rel not in referenced:
                problems.append(
                    f"{rel}: orphan file beyond the totals of info.json (an interrupted write; a "
                    f"resumed writer removes it)"
                )
    for path in sorted(root.rglob("*.tmp")):
        problems.append(f"{path.relative_to(root).as_posix()}: temporary file of an interrupted write")


def _check_stats(root, features, rows, n_frames, problems) -> None:
    """meta/stats.json against the aggregate of the committed episodes' stats. Its problems name the file
    with the dataset's root: stats are what the normaliser of every later run is built from."""
    path = root / S.STATS_PATH
    if not path.is_file():
        problems.append(f"{path}: missing; `onevla data stats {root}` rewrites it from meta/episodes")
        return
    try:
        stats = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        problems.append(f"{path}: not valid JSON ({exc}); `onevla data stats {root}` rewrites it")
        return
    if not isinstance(stats, dict):
        problems.append(
            f"{path}: a {type(stats).__name__}, expected an object of feature -> stat -> list "
            f"(`onevla data stats {root}` rewrites it from the episodes' stats)"
        )
        return
    recomputed = _aggregate(rows, features)
    first = len(problems)
    for key, ft in features.items():
        if not stats_lib.has_stats(ft) or not rows:
            continue
        entry = stats.get(key)
        if not isinstance(entry, dict):
            problems.append(f"{path}: feature {key!r}: no stats")
            continue
        for name in S.STAT_NAMES:
            where = f"{path}: feature {key!r}: {name!r}"
            if name not in entry:
                problems.append(f"{where}: missing")
                continue
            try:
                value = np.asarray(entry[name], dtype=np.float64)
            except (TypeError, ValueError):
                problems.append(f"{where}: not numeric")
                continue
            shape = (1,) if name == "count" else stats_lib.expected_shape(ft)
            if value.shape != shape:
                problems.append(f"{where}: shape {value.shape}, expected {shape}")
                continue
            if not np.all(np.isfinite(value)):
                problems.append(f"{where}: non-finite values")
                continue
            want = recomputed[key][name]
            if not np.allclose(value, want, rtol=STATS_RTOL, atol=STATS_ATOL):
                dim = int(np.argmax(np.abs(value - want).ravel()))
                problems.append(
                    f"{where}: {value.ravel()[dim]} at dim {dim}, the episodes' stats give "
                    f"{np.asarray(want).ravel()[dim]}"
                )
        if "count" in entry and np.ravel(entry["count"]).tolist() != [n_frames]:
            problems.append(f"{path}: feature {key!r}: count {entry['count']}, total_frames {n_frames}")
    if len(problems) > first:
        problems[first] += f" (`onevla data stats {root}` rewrites {S.STATS_PATH} from the episodes' stats)"


def _aggregate(rows: list[dict], features: dict[str, dict]) -> dict[str, dict[str, np.ndarray]]:
    """stats.json as the writer makes it: the aggregate of the committed episodes' own stats."""
    return stats_lib.aggregate([stats_from_row(r, features) for r in rows]) if rows else {}


def episodes_stats(root: Path | str) -> dict[str, dict[str, np.ndarray]]:
    """meta/stats.json recomputed as the writer writes it (and `check_dataset` expects it): the aggregate of
    the per-episode stats that meta/episodes holds for the committed episodes. Those were computed from
    the frames when each episode was written, so this reads meta/ only. A DataError names the dataset and
    lists the problems when info.json or meta/episodes do not check, or when the stats are not finite."""
    root = Path(root)
    problems, info, _, rows = _check_meta(root, stats=False)
    if problems or rows is None:
        raise DataError(_problems_message(root, problems, f"{S.STATS_PATH} not rewritten"))
    stats = _aggregate(rows, info["features"])
    bad = sorted(key for key, s in stats.items() if not all(np.all(np.isfinite(v)) for v in s.values()))
    if bad:
        raise DataError(
            f"{root / S.EPISODES_DIR}: the per-episode stats of {bad} are not finite, and so would be "
            f"{S.STATS_PATH}; the data holds non-finite values (`onevla data check {root}` names where)"
        )
    return stats


def _problems_message(root: Path, problems: list[str], outcome: str) -> str:
    """One error for the problems `_check_meta` found: the dataset, what was not done, each problem."""
    lines = "".join(f"\n- {p}" for p in problems[:20])
    more = f"\n- ... and {len(problems) - 20} more" if len(problems) > 20 else ""
    return f"{root}: {outcome}; {len(problems)} problem(s) in its metadata (meta/):{lines}{more}"


def dataset_info(root: Path | str) -> dict:
    """A summary: episodes per env id and task, frames, VQA rows, sizes on disk, fps, features.

    The metadata it summarises is checked first (`check_metadata`, and that every data file exists): a
    DataError naming the dataset and listing the problems when that fails. The data files' contents are
    not read (`check_dataset` does that, at the cost of reading them all); the summary's "checked" says so.
    """
    root = Path(root)
    problems = check_metadata(root)
    if problems:
        raise DataError(
            _problems_message(root, problems, f"not summarised (`onevla data check {root}` checks it all)")
        )
    reader = DatasetReader(root)
    data_files = sorted({reader.data_path(i) for i in range(reader.num_episodes)})
    missing = [path for path in data_files if not path.is_file()]
    if missing:
        raise DataError(
            f"{missing[0]}: no such file ({len(missing)} of the {len(data_files)} data files meta/episodes "
            f"references are missing; `onevla data check {root}` lists them)"
        )
    data_bytes = sum(path.stat().st_size for path in data_files)
    vqa_bytes = sum(
        p.stat().st_size for i in range(reader.num_episodes) if (p := reader.vqa_path(i)).exists()
    )
    meta_bytes = sum(p.stat().st_size for p in (root / "meta").rglob("*") if p.is_file())
    frames = reader.num_frames
    per_env = Counter(ep.get(S.EP_ENV_ID) for ep in reader.episodes)
    return {
        "root": str(root),
        "checked": "meta/ only (info.json, tasks, episodes, stats.json); the data files' contents were not "
        f"read: `onevla data check {root}` checks them",
        "fps": reader.fps,
        "episodes": reader.num_episodes,
        "frames": frames,
        "tasks": len(reader.tasks),
        "vqa_rows": int(reader.info.get("onevla", {}).get("total_vqa", 0)),
        "episodes_per_env_id": dict(sorted(per_env.items(), key=lambda kv: str(kv[0]))),
        "episodes_per_task": dict(
            sorted(Counter(t for ep in reader.episodes for t in ep[S.EPISODES_TASKS]).items())
        ),
        "frames_per_episode": {
            "mean": frames / reader.num_episodes if reader.num_episodes else 0.0,
            "min": min((ep[S.EPISODES_LENGTH] for ep in reader.episodes), default=0),
            "max": max((ep[S.EPISODES_LENGTH] for ep in reader.episodes), default=0),
        },
        "bytes": {
            "data": data_bytes,
            "vqa": vqa_bytes,
            "meta": meta_bytes,
            "total": data_bytes + vqa_bytes + meta_bytes,
        },
        "bytes_per_1000_frames": round(1000 * data_bytes / frames) if frames else 0,
        "features": {
            k: {"dtype": ft["dtype"], "shape": list(ft["shape"])} for k, ft in reader.features.items()
        },
    }
