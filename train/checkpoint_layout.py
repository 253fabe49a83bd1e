"""The layout of a run's checkpoints and its torch-free read side: what evaluation, learning curves and the
command line need without the trainer (checkpoint.py writes, verifies and resumes them).

`RUN/checkpoints/step-0000500/` is one checkpoint (a model directory plus the trainer's state), and
`RUN/checkpoints/last` names the newest complete one.
"""

import re
from pathlib import Path

from onevla.errors import CheckpointError, ConfigError

CHECKPOINTS = "checkpoints"
LAST = "last"  # a text file holding the name of the newest complete checkpoint directory
TMP_PREFIX = ".tmp-"
EMA_FILE = "ema.safetensors"
TRAINER_STATE = "trainer_state.pt"
TRAIN_STATE = "train_state.json"
# train_state.json's record of what the checkpoint learned from (`trainer.trained_record`); checkpoints saved
# before it existed lack it, so it is read where present, never required
TRAINED = "trained"
TRAIN_SECONDS = "train_s"  # train_state.json and metrics rows: wall seconds in the training loop so far


STEP_DIR = re.compile(r"step-(\d+)")
# train_state.json: key -> (type, what it is); the trainer writes them, a resume reads them
TRAIN_STATE_KEYS = {"step": (int, "the optimiser steps done"), "order": (dict, "the data-order state"),
                    "world_size": (int, "the process count"), "batch_size": (int, "the global batch"),
                    "config": (dict, "the run's resolved TrainConfig")}  # fmt: skip


def step_dir_name(step: int) -> str:
    return f"step-{step:07d}"


def last_checkpoint(run: Path) -> Path | None:
    """The directory `last` points at, or None when the run has no complete checkpoint. Its files are not
    read: `verify_checkpoint` checks them (and `resume_checkpoint` falls back past a damaged one)."""
    root = Path(run) / CHECKPOINTS
    pointer = root / LAST
    if not pointer.is_file():
        return None
    path = root / pointer.read_text().strip()
    if not (path / TRAIN_STATE).is_file():
        raise ConfigError(f"{pointer} points at {path.name}, which is not a complete checkpoint")
    return path


def read_train_state(path: Path) -> dict:
    """train_state.json of a checkpoint, its keys and their types checked (a CheckpointError naming it)."""
    from onevla.model.config import read_checkpoint_json

    file = Path(path) / TRAIN_STATE
    state = read_checkpoint_json(file)
    for key, (kind, what) in TRAIN_STATE_KEYS.items():
        if key not in state:
            raise CheckpointError(f"{file} lacks {key!r} ({what})")
        value = state[key]
        if isinstance(value, bool) or not isinstance(value, kind) or (kind is int and value < 0):
            expected = "an int >= 0" if kind is int else "a JSON object"
            raise CheckpointError(f"{file}: {key} ({what}) must be {expected}; got {value!r}")
    prints = state.get("data_fingerprints", [])  # absent in checkpoints saved before they were recorded
    if not isinstance(prints, list) or not all(isinstance(p, str) for p in prints):
        raise CheckpointError(
            f"{file}: data_fingerprints must be a list of strings, one per dataset; got {prints!r}"
        )
    return state
