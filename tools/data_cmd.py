"""`onevla data check DIR` and `onevla data info DIR`: validate or summarise a dataset on disk."""

import json
import sys
from dataclasses import dataclass
from typing import Literal

import tyro

from onevla.errors import DataError
from onevla.sim.data.check import check_dataset, dataset_info


@dataclass(frozen=True)
class DataConfig:
    """Validate a dataset (check: schema, totals, timestamps, stats, files) or summarise it (info)."""

    action: tyro.conf.Positional[Literal["check", "info"]]  # what to do
    path: tyro.conf.Positional[str]  # the dataset root (holding meta/info.json)


def data_main(config: DataConfig) -> None:
    if config.action == "info":
        try:
            print(json.dumps(dataset_info(config.path), indent=2))
        except DataError as exc:  # a broken dataset: say what and where, no traceback
            print(f"{config.path}: {exc}")
            sys.exit(1)
        return
    problems = check_dataset(config.path)
    for problem in problems:
        print(f"- {problem}")
    if problems:
        print(f"{config.path}: {len(problems)} problem(s)")
        sys.exit(1)
    print(f"{config.path}: ok")
