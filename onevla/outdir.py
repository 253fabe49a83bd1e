"""Output directories of the verbs: what kind each is, one writer at a time, atomic writes, and what a rerun
changed of the settings the directory was made with.

`onevla generate` writes a dataset, `onevla eval` an eval directory, `onevla train` a run. Each refuses an
`--out` that is a file or a directory of another kind (a dataset recorded into an eval directory would mix
the two for good), and `lock` keeps a second process from writing into a directory while one is at it (two
evals into one directory once counted every episode twice).
"""

import contextlib
import fcntl
import json
import os
import socket
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

from onevla.errors import ConfigError

# A file that marks each kind of output directory (the verbs' own file names).
MARKERS = {
    "dataset": "meta/info.json",
    "eval directory": "episodes.jsonl",
    "training run": "train_config.json",
    "ablation directory": "ablation.json",
    "study directory": "study.json",
}
LOCK_FILE = ".lock"
TMP_SUFFIX = ".tmp"  # a file being written; one left behind is an interrupted write (`onevla data check`)


def check_kind(path: str | Path, kind: str, field: str = "--out") -> None:
    """Refuse `path` as the output of a `kind` (a key of MARKERS) when it is a file or holds another kind."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{field} {path} is a file; give a directory (new, or a {kind} to continue)")
    for other, marker in MARKERS.items():
        if other != kind and (path / marker).is_file():
            raise ConfigError(
                f"{field} {path} is a {other} (it holds {marker}), not a {kind}; give another directory"
            )


@contextlib.contextmanager
def lock(path: str | Path) -> Iterator[None]:
    """Hold an exclusive lock on directory `path` (created if missing) for the block; a second holder is
    refused with a ConfigError naming the first. The lock is the kernel's (`flock` on `path/.lock`), so a
    killed holder releases it; the file's text (pid, host, start time) only names the holder."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    fd = os.open(path / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 512, 0).decode(errors="replace").strip() or "another process"
            raise ConfigError(
                f"{path} is in use by {holder}; wait for it to finish, or write to another directory"
            ) from None
        os.ftruncate(fd, 0)
        started = time.strftime("%Y-%m-%d %H:%M:%S")
        os.pwrite(fd, f"pid {os.getpid()} on {socket.gethostname()} since {started}\n".encode(), 0)
        yield
    finally:
        os.close(fd)  # closing the descriptor releases the lock


def write_atomic(path: str | Path, content: str | Callable[[Path], None]) -> Path:
    """Write `path` so that a reader finds the old file or the new one, never part of one (a kill mid-write
    leaves the old): under a hidden temporary name beside it (`.NAME.tmp`), then `os.replace`. `content` is
    the text, or a function that writes the file at the path it is given (a parquet table, a figure: give
    such writers the format, the temporary name has no telling extension)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}{TMP_SUFFIX}")
    try:
        if callable(content):
            content(tmp)
        else:
            tmp.write_text(content)
    except BaseException:  # the old file stays as it was; an exception leaves no temporary file either
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)
    return path


def changed_fields(
    previous: dict, current: dict, fields: Iterable[str] | None = None, lacking_changed: bool = False
) -> dict[str, tuple]:
    """What a rerun into an output directory changes of the settings its earlier run recorded (its resolved
    config): {field: (before, now)} for each field of `current` (those in `fields` when given) whose value
    differs from `previous`'s, compared as JSON (a tuple equals the list it was saved as). A field `previous`
    lacks (a setting added since) counts as unchanged, at its default then, unless `lacking_changed`."""
    names = current if fields is None else fields
    return {
        k: (previous.get(k), current[k])
        for k in names
        if (k in previous or lacking_changed) and json.dumps(previous.get(k)) != json.dumps(current[k])
    }
