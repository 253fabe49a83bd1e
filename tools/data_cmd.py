"""`onevla data check|info|stats DIR`: validate, summarise or repair the stats of a dataset on disk.

Each sub-verb is its own config (so `onevla data check --help` is the help of `check`); `data_main` runs the
one that was parsed. Problems with the dataset are `DataError`s naming the dataset and what is wrong, except
for `check`, whose job is to list them: it prints each and exits with status 1.
"""

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro

from onevla import outdir
from onevla.sim.data import schema as S
from onevla.sim.data import stats as stats_lib
from onevla.sim.data.check import check_dataset, dataset_info, episodes_stats

DatasetRoot = tyro.conf.Positional[Annotated[str, tyro.conf.arg(metavar="DIR")]]  # holds meta/info.json


@dataclass(frozen=True)
class CheckConfig:
    """Validate a dataset: schema, totals, timestamps, stats and every file it references (reads them all;
    decodes the first image of each camera per episode). Prints "ok", or each problem and exits 1."""

    path: DatasetRoot  # the dataset root


@dataclass(frozen=True)
class InfoConfig:
    """Summarise a dataset: episodes per env id and task, frames, VQA rows, sizes on disk, features. Checks
    the metadata it reads (as `check` does); the data files' contents are not checked."""

    path: DatasetRoot  # the dataset root


@dataclass(frozen=True)
class StatsConfig:
    """Rewrite meta/stats.json as the writer writes it: the aggregate of the per-episode stats in
    meta/episodes (computed from the frames when each episode was written), for a stats.json that is
    missing, damaged or edited. Refuses when info.json or meta/episodes do not check."""

    path: DatasetRoot  # the dataset root


@dataclass(frozen=True)
class DataConfig:
    """Validate (check), summarise (info) or rewrite the stats (stats) of a dataset on disk."""

    command: tyro.conf.OmitSubcommandPrefixes[
        Annotated[CheckConfig, tyro.conf.subcommand("check")]
        | Annotated[InfoConfig, tyro.conf.subcommand("info")]
        | Annotated[StatsConfig, tyro.conf.subcommand("stats")]
    ]  # the sub-verb and its dataset


def data_main(config: DataConfig) -> None:
    command = config.command
    if isinstance(command, CheckConfig):
        data_check(command)
    elif isinstance(command, InfoConfig):
        data_info(command)
    else:
        data_stats(command)


def data_check(config: CheckConfig) -> None:
    """Print every problem `check_dataset` finds and exit 1, or print "ok"."""
    problems = check_dataset(config.path)
    for problem in problems:
        print(f"- {problem}")
    if problems:
        print(f"{config.path}: {len(problems)} problem(s)")
        raise SystemExit(1)
    print(f"{config.path}: ok")


def data_info(config: InfoConfig) -> None:
    """Print the summary as JSON. The metadata it summarises is checked first (meta/info.json with its
    codebase_version, tasks, meta/episodes, meta/stats.json present and consistent with the episodes'
    stats; the data files exist): a dataset `check` would reject there is a DataError listing the problems,
    not a summary. The data files' contents are not read (that is `check`, which takes far longer); the
    summary's "checked" entry says so."""
    print(json.dumps(dataset_info(config.path), indent=2))


def data_stats(config: StatsConfig) -> None:
    """Write meta/stats.json from meta/episodes, atomically (a temporary file, then a rename), holding the
    dataset's lock: never while `onevla generate` writes the dataset."""
    root = Path(config.path)
    episodes_stats(root)  # a DataError for what is not a sound dataset, before the lock makes a file there
    with outdir.lock(root):
        stats = episodes_stats(root)  # again, under the lock: the episodes committed by now
        path = outdir.write_atomic(root / S.STATS_PATH, json.dumps(stats_lib.to_json(stats), indent=4) + "\n")
    print(f"{path}: rewritten from the per-episode stats of meta/episodes ({len(stats)} features)")
