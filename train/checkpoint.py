"""Checkpoints of a run: atomic directories, a `last` pointer, and everything an exact resume needs.

Layout: `RUN/checkpoints/step-0000500/` holds the model as `OneVLA.save_pretrained` writes it (config.json,
model.safetensors, processor/, normalizer.json), `ema.safetensors` (the EMA weights, same keys), the
optimiser and scheduler in `trainer_state.pt` (tensors and plain values only: read back with
`torch.load(weights_only=True)`, so nothing pickled is ever executed) and `train_state.json` (step, data
order, world size, batch size, the resolved config). A checkpoint is written to `.tmp-step-...` and renamed
into place, then `last` is replaced atomically: a crash during a save leaves the previous checkpoint as
`last`, and the partial directory is ignored (and removed at the next start).
"""

import json
import os
import shutil
from pathlib import Path

import torch

from onevla.errors import ConfigError

CHECKPOINTS = "checkpoints"
LAST = "last"  # a text file holding the name of the newest complete checkpoint directory
TMP_PREFIX = ".tmp-"
EMA_FILE = "ema.safetensors"
TRAINER_STATE = "trainer_state.pt"
TRAIN_STATE = "train_state.json"


def step_dir_name(step: int) -> str:
    return f"step-{step:07d}"


def save_checkpoint(run: Path, step: int, model, ema, optimizer, scheduler, state: dict) -> Path:
    """Write checkpoint `step` atomically and point `last` at it; returns its directory."""
    from safetensors.torch import save_model

    root = Path(run) / CHECKPOINTS
    root.mkdir(parents=True, exist_ok=True)
    final = root / step_dir_name(step)
    tmp = root / (TMP_PREFIX + final.name)
    if tmp.exists():
        shutil.rmtree(tmp)
    model.save_pretrained(tmp)
    if ema is not None:
        save_model(ema.model, str(tmp / EMA_FILE))
    torch.save(
        {"optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict()}, tmp / TRAINER_STATE
    )
    (tmp / TRAIN_STATE).write_text(json.dumps(state, indent=1))
    if final.exists():  # a rerun of a step that was saved before (resume after a crash right after a save)
        shutil.rmtree(final)
    os.replace(tmp, final)
    pointer = root / (LAST + ".tmp")
    pointer.write_text(final.name)
    os.replace(pointer, root / LAST)
    return final


def last_checkpoint(run: Path) -> Path | None:
    """The directory `last` points at, or None when the run has no complete checkpoint."""
    root = Path(run) / CHECKPOINTS
    pointer = root / LAST
    if not pointer.is_file():
        return None
    path = root / pointer.read_text().strip()
    if not (path / TRAIN_STATE).is_file():
        raise ConfigError(f"{pointer} points at {path.name}, which is not a complete checkpoint")
    return path


def remove_partial(run: Path) -> None:
    """Delete checkpoint directories a crash left half-written."""
    root = Path(run) / CHECKPOINTS
    for tmp in root.glob(TMP_PREFIX + "*"):
        shutil.rmtree(tmp, ignore_errors=True)


def load_train_state(path: Path) -> tuple[dict, dict]:
    """(train_state.json, trainer_state.pt) of a checkpoint; the latter without unpickling objects."""
    state = json.loads((path / TRAIN_STATE).read_text())
    trainer = torch.load(path / TRAINER_STATE, map_location="cpu", weights_only=True)
    return state, trainer
