"""Checkpoints of a run: atomic directories, a `last` pointer, and everything an exact resume needs (the
names and the torch-free read side are checkpoint_layout.py's, which evaluation imports).

Layout: `RUN/checkpoints/step-0000500/` holds the model as `OneVLA.save_pretrained` writes it (config.json,
model.safetensors, processor/, normalizer.json), `ema.safetensors` (the EMA weights, same keys), the
optimiser and scheduler in `trainer_state.pt` (tensors and plain values only: read back with
`torch.load(weights_only=True)`, so nothing pickled is ever executed) and `train_state.json` (step, data
order, world size, batch size, the resolved config, the datasets' fingerprints). A checkpoint is written to
`.tmp-step-...` and renamed into place, then `last` is replaced atomically: a crash during a save leaves the
previous checkpoint as `last`, and the partial directory is ignored (and removed at the next start).

A checkpoint damaged after its save (a file cut short, its JSON edited or mistyped) is found by
`verify_checkpoint`, which names the file and what is wrong; `resume_checkpoint` then falls back, with a
warning naming both, to the newest earlier checkpoint whose files all load.
"""

import json
import os
import shutil
import warnings
from pathlib import Path

import torch

from onevla.errors import CheckpointError
from onevla.train.checkpoint_layout import (
    CHECKPOINTS,
    EMA_FILE,
    LAST,
    STEP_DIR,
    TMP_PREFIX,
    TRAIN_STATE,
    TRAINER_STATE,
    read_train_state,
    step_dir_name,
)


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


def verify_checkpoint(path: Path) -> None:
    """Check every file of checkpoint `path` without loading its weights; a CheckpointError names the first
    file that is missing, cut short, not valid JSON, mistyped or that does not fit the others. The model's
    files as `onevla.model.modeling.verify_model_files` checks them (`ema.safetensors` too when present);
    `train_state.json` and `trainer_state.pt` when either is there (a model directory without them, as
    `save_pretrained` writes it, passes). Costs about a tokenizer load, whatever the model's size."""
    from onevla.model.modeling import WEIGHTS_FILE, verify_model_files

    path = Path(path)
    weights = (WEIGHTS_FILE, EMA_FILE) if (path / EMA_FILE).exists() else (WEIGHTS_FILE,)
    verify_model_files(path, weights)
    if (path / TRAIN_STATE).exists() or (path / TRAINER_STATE).exists():
        read_train_state(path)
        _load_trainer_state(path / TRAINER_STATE, mmap=True)


def resume_checkpoint(run: Path) -> Path | None:
    """The checkpoint a `--resume` continues from: the one `last` points at when all its files load, else,
    with a warning naming the damaged one and what is wrong, the newest earlier one that does. None when
    the run has no `last` pointer (nothing was ever saved); a CheckpointError listing each checkpoint's
    problem when none is complete."""
    root = Path(run) / CHECKPOINTS
    pointer = root / LAST
    if not pointer.is_file():
        return None
    steps = sorted((p for p in root.iterdir() if p.is_dir() and STEP_DIR.fullmatch(p.name)),
                   key=lambda p: int(p.name.split("-")[1]), reverse=True)  # fmt: skip
    named = root / pointer.read_text().strip()
    problems = []
    if named in steps:
        steps = steps[steps.index(named) :]  # the newer ones were never pointed at
    else:
        problems.append(f"{pointer} names {named.name!r}, which is not a checkpoint directory")
    for path in steps:
        try:
            verify_checkpoint(path)
            for name in (TRAIN_STATE, TRAINER_STATE):
                if not (path / name).is_file():
                    raise CheckpointError(f"{path / name} is missing; a resume needs it")
        except CheckpointError as e:
            problems.append(str(e))
            continue
        if problems:
            damaged = "\n".join(problems)
            warnings.warn(
                f"--resume: {damaged}\nresuming from {path}, the newest complete checkpoint, instead",
                stacklevel=2,
            )
        return path
    damaged = "; ".join(problems)
    raise CheckpointError(
        f"--resume: {root} holds no complete checkpoint: {damaged}. Restore a checkpoint's files or start a "
        "new --out"
    )


def remove_partial(run: Path) -> None:
    """Delete checkpoint directories a crash left half-written."""
    root = Path(run) / CHECKPOINTS
    for tmp in root.glob(TMP_PREFIX + "*"):
        shutil.rmtree(tmp, ignore_errors=True)


def _load_trainer_state(file: Path, mmap: bool = False) -> dict:
    """trainer_state.pt without unpickling objects; a CheckpointError naming it when it does not load (cut
    short: a zip error; pickled objects: torch's refusal; missing: OSError)."""
    try:
        trainer = torch.load(file, map_location="cpu", weights_only=True, mmap=mmap)
    except Exception as e:
        raise CheckpointError(
            f"{file} does not load with torch.load(weights_only=True) ({type(e).__name__}: {e}); it is cut "
            "short, damaged or holds pickled objects: use another checkpoint"
        ) from e
    parts = ("optimizer", "scheduler")
    if not isinstance(trainer, dict) or not all(isinstance(trainer.get(k), dict) for k in parts):
        raise CheckpointError(f"{file} must hold the optimizer's and the scheduler's state dicts")
    return trainer


def load_train_state(path: Path) -> tuple[dict, dict]:
    """(train_state.json, trainer_state.pt) of a checkpoint; the latter without unpickling objects. A file
    that is missing, cut short or mistyped is a CheckpointError naming it."""
    return read_train_state(path), _load_trainer_state(Path(path) / TRAINER_STATE)
