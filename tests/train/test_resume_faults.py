"""`--resume` against faults: a last checkpoint damaged after its save (named, then passed over for the newest
complete one), no complete checkpoint at all, a metrics line cut short by a kill, and the same data named by
other paths or a run moved elsewhere (accepted) against other data (refused). One 4-step run (checkpoints
at steps 2 and 4) is trained per module; each test works on a copy."""

import json
import os
import re
import shutil
from pathlib import Path

import pytest
from safetensors.torch import load_file
from train_helpers import train_config

from onevla.errors import CheckpointError, ConfigError
from onevla.train import checkpoint as ckpt
from onevla.train.trainer import METRICS_FILE, train

STEP2, STEP4 = ckpt.step_dir_name(2), ckpt.step_dir_name(4)


@pytest.fixture(scope="module")
def trained(datasets, tmp_path_factory):
    """A finished 4-step run with checkpoints at steps 2 and 4."""
    run = tmp_path_factory.mktemp("run") / "run"
    train(train_config(datasets, run))
    return run


def _copy_run(source: Path, target: Path) -> Path:
    """A copy of a run whose weight and optimiser files are hard links (the trainer and `_cut` only ever
    replace those, never write into them), so a copy costs no disk."""

    def link_or_copy(src, dst):
        return os.link(src, dst) if src.endswith((".safetensors", ".pt")) else shutil.copy2(src, dst)

    return shutil.copytree(source, target, copy_function=link_or_copy)


@pytest.fixture
def run(trained, tmp_path):
    return _copy_run(trained, tmp_path / "run")


def _cut(path: Path) -> None:
    """The file as a kill mid-write leaves it: its first half (a new file: the copy's links stay whole)."""
    data = path.read_bytes()
    path.unlink()
    path.write_bytes(data[: len(data) // 2])


def _pickled(path: Path) -> None:
    """trainer_state.pt holding a pickled object (a timedelta is no tensor nor plain value): what a file
    crafted to run code on load looks like to `torch.load(weights_only=True)`."""
    import datetime

    import torch

    path.unlink()  # a new file: the copy's links stay whole
    torch.save({"optimizer": {}, "scheduler": {}, "payload": datetime.timedelta(days=1)}, path)


def _mistype(path: Path, key: str, value) -> None:
    values = json.loads(path.read_text())
    values[key] = value
    path.write_text(json.dumps(values))


# damage to step 4 -> what the error (and the warning) must say about it
DAMAGE = {
    "model.safetensors": (_cut, r"model\.safetensors is not a whole safetensors file"),
    "ema.safetensors": (_cut, r"ema\.safetensors is not a whole safetensors file"),
    "config.json": (_cut, r"config\.json is not valid JSON"),
    "qwen2_5_vl_config.json": (_cut, r"qwen2_5_vl_config\.json is not valid JSON"),
    "normalizer.json": (_cut, r"normalizer\.json is not valid JSON"),
    "processor/tokenizer.json": (_cut, r"tokenizer\.json is not valid JSON"),
    "train_state.json": (_cut, r"train_state\.json is not valid JSON"),
    "trainer_state.pt": (_cut, r"trainer_state\.pt does not load with torch\.load\(weights_only=True\)"),
    "trainer_state.pt:pickled": (_pickled,
                                 r"trainer_state\.pt does not load with torch\.load\(weights_only=True\)"),
    "train_state.json:mistyped": (lambda p: _mistype(p, "step", "4"),
                                  r"train_state\.json: step \(the optimiser steps done\) must be an int"),
    "config.json:mistyped": (lambda p: _mistype(p, "max_history_frames", "8"),
                             r"config\.json: max_history_frames must be an int; got '8'"),
}  # fmt: skip


@pytest.mark.parametrize("kind", DAMAGE)
def test_a_damaged_last_checkpoint_is_named_and_the_previous_complete_one_is_resumed(run, kind):
    damage, match = DAMAGE[kind]
    damage(run / ckpt.CHECKPOINTS / STEP4 / kind.split(":")[0])
    with pytest.raises(CheckpointError, match=match):
        ckpt.verify_checkpoint(run / ckpt.CHECKPOINTS / STEP4)
    ckpt.verify_checkpoint(run / ckpt.CHECKPOINTS / STEP2)
    with pytest.warns(UserWarning, match=rf"(?s){STEP4}/.*{match}.*resuming from \S*{STEP2}"):
        assert ckpt.resume_checkpoint(run) == run / ckpt.CHECKPOINTS / STEP2


def test_train_resume_falls_back_past_a_damaged_checkpoint_and_continues_exactly(run, trained, datasets):
    _cut(run / ckpt.CHECKPOINTS / STEP4 / "model.safetensors")
    with pytest.warns(UserWarning, match=rf"resuming from \S*{STEP2}"):
        train(train_config(datasets, run, resume=True))
    resumed = load_file(run / ckpt.CHECKPOINTS / STEP4 / "model.safetensors")
    straight = load_file(trained / ckpt.CHECKPOINTS / STEP4 / "model.safetensors")
    assert resumed.keys() == straight.keys()
    assert all(resumed[k].equal(straight[k]) for k in straight)  # steps 3-4 redone exactly as the first time


def test_resume_with_no_complete_checkpoint_is_an_error_naming_each(run, datasets):
    _cut(run / ckpt.CHECKPOINTS / STEP4 / "model.safetensors")
    _cut(run / ckpt.CHECKPOINTS / STEP2 / "train_state.json")
    match = rf"(?s)holds no complete checkpoint: .*{STEP4}/model\.safetensors.*{STEP2}/train_state\.json"
    with pytest.raises(CheckpointError, match=match):
        train(train_config(datasets, run, resume=True))


def test_a_metrics_line_cut_short_by_a_kill_is_skipped_and_the_resume_continues(run, datasets):
    rows = (run / METRICS_FILE).read_text()
    with (run / METRICS_FILE).open("a") as f:
        f.write('{"step": 5, "loss": 0.')  # the kill came mid-write
    with pytest.warns(UserWarning, match="skipped 1 line"):
        summary = train(train_config(datasets, run, resume=True))
    assert summary["step"] == 4
    assert (run / METRICS_FILE).read_text() == rows  # the cut line is gone, every whole one kept


def test_resume_accepts_the_same_data_by_other_paths_and_a_moved_run(run, datasets, tmp_path, monkeypatch):
    (tmp_path / "elsewhere").mkdir()
    moved = shutil.move(run, tmp_path / "elsewhere" / "run")
    mani, navi = (Path(d) for d in datasets)
    monkeypatch.chdir(mani.parent)
    spelled = (f"./{mani.name}/", str(shutil.copytree(navi, tmp_path / "navi-copy")))  # relative; a copy
    summary = train(train_config(spelled, moved, resume=True))
    assert summary["step"] == 4 and summary["run"] == str(moved)


def test_resume_refuses_other_data_naming_the_dataset(run, datasets):
    swapped = (datasets[1], datasets[0])
    match = (
        rf"dataset 0 {re.escape(datasets[1])} is not the data the run trained on \({re.escape(datasets[0])}\)"
    )
    with pytest.raises(ConfigError, match=match):
        train(train_config(swapped, run, resume=True))


def test_resume_on_another_process_count_says_so_and_continues_exactly(run, trained, datasets, capsys):
    """The data order and the per-step results do not depend on the process count, so a run saved on 2
    processes resumes on 1 with a note (never silently), to the same parameters."""
    state = run / ckpt.CHECKPOINTS / STEP2 / ckpt.TRAIN_STATE
    shutil.rmtree(run / ckpt.CHECKPOINTS / STEP4)
    (run / ckpt.CHECKPOINTS / ckpt.LAST).write_text(STEP2)
    _mistype(state, "world_size", 2)
    train(train_config(datasets, run, resume=True))
    assert "note: resuming on 1 processes (saved on 2)" in capsys.readouterr().err
    resumed = load_file(run / ckpt.CHECKPOINTS / STEP4 / "model.safetensors")
    straight = load_file(trained / ckpt.CHECKPOINTS / STEP4 / "model.safetensors")
    assert all(resumed[k].equal(straight[k]) for k in straight)
