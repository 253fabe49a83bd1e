"""`--resume` against faults: a last checkpoint damaged after its save (named, then passed over for the newest
complete one), no complete checkpoint at all, a metrics line cut short by a kill, and the same data named by
other paths or a run moved elsewhere (accepted) against other data (refused). And `--extend-steps`, which
trains the finished run further: what it keeps, what it trains, and what it refuses. One 4-step run
(checkpoints at steps 2 and 4) is trained per module; each test works on a copy."""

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
from onevla.train import checkpoint_layout as layout
from onevla.train.config import stages
from onevla.train.trainer import METRICS_FILE, train

STEP2, STEP4, STEP5, STEP6 = (layout.step_dir_name(step) for step in (2, 4, 5, 6))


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
    damage(run / layout.CHECKPOINTS / STEP4 / kind.split(":")[0])
    with pytest.raises(CheckpointError, match=match):
        ckpt.verify_checkpoint(run / layout.CHECKPOINTS / STEP4)
    ckpt.verify_checkpoint(run / layout.CHECKPOINTS / STEP2)
    with pytest.warns(UserWarning, match=rf"(?s){STEP4}/.*{match}.*resuming from \S*{STEP2}"):
        assert ckpt.resume_checkpoint(run) == run / layout.CHECKPOINTS / STEP2


def test_train_resume_falls_back_past_a_damaged_checkpoint_and_continues_exactly(run, trained, datasets):
    _cut(run / layout.CHECKPOINTS / STEP4 / "model.safetensors")
    with pytest.warns(UserWarning, match=rf"resuming from \S*{STEP2}"):
        train(train_config(datasets, run, resume=True))
    resumed = load_file(run / layout.CHECKPOINTS / STEP4 / "model.safetensors")
    straight = load_file(trained / layout.CHECKPOINTS / STEP4 / "model.safetensors")
    assert resumed.keys() == straight.keys()
    assert all(resumed[k].equal(straight[k]) for k in straight)  # steps 3-4 redone exactly as the first time


def test_resume_with_no_complete_checkpoint_is_an_error_naming_each(run, datasets):
    _cut(run / layout.CHECKPOINTS / STEP4 / "model.safetensors")
    _cut(run / layout.CHECKPOINTS / STEP2 / "train_state.json")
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
    state = run / layout.CHECKPOINTS / STEP2 / layout.TRAIN_STATE
    shutil.rmtree(run / layout.CHECKPOINTS / STEP4)
    (run / layout.CHECKPOINTS / layout.LAST).write_text(STEP2)
    _mistype(state, "world_size", 2)
    train(train_config(datasets, run, resume=True))
    assert "note: resuming on 1 processes (saved on 2)" in capsys.readouterr().err
    resumed = load_file(run / layout.CHECKPOINTS / STEP4 / "model.safetensors")
    straight = load_file(trained / layout.CHECKPOINTS / STEP4 / "model.safetensors")
    assert all(resumed[k].equal(straight[k]) for k in straight)


def _step_dirs(run: Path) -> list[str]:
    return sorted(p.name for p in (run / layout.CHECKPOINTS).iterdir() if layout.STEP_DIR.fullmatch(p.name))


def _weights(run: Path, step_dir: str, name: str = "model.safetensors") -> dict:
    return load_file(run / layout.CHECKPOINTS / step_dir / name)


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(a[k].equal(b[k]) for k in a)


def test_extending_a_finished_run_trains_its_last_stage_at_the_floor_rate_and_keeps_what_it_did(
    run, trained, datasets
):
    """`--extend-steps 2` on the finished 4-step run: steps 5 and 6 train the last stage at the cosine's
    floor (min_lr_ratio x each rate), saved as step 6 beside the untouched checkpoints 2 and 4; the metrics
    go on."""
    config = train_config(datasets, run, extend_steps=2)
    summary = train(config)
    last_stage = stages(config.resolved())[-1].name
    assert summary["step"] == 6 and summary["stage"] == last_stage
    assert _step_dirs(run) == [STEP2, STEP4, STEP6] and layout.last_checkpoint(run).name == STEP6
    for step_dir in (STEP2, STEP4):  # kept as they were
        assert _same(_weights(run, step_dir), _weights(trained, step_dir))
        assert (run / layout.CHECKPOINTS / step_dir / layout.TRAIN_STATE).read_text() == (
            trained / layout.CHECKPOINTS / step_dir / layout.TRAIN_STATE
        ).read_text()
    rows = [json.loads(line) for line in (run / METRICS_FILE).read_text().splitlines()]
    steps = [r for r in rows if "loss" in r]
    assert [r["step"] for r in steps] == [1, 2, 3, 4, 5, 6]
    resolved = config.resolved()
    for row in steps[4:]:
        assert row["stage"] == last_stage
        for group in ("head", "language_model"):
            floor = resolved.min_lr_ratio * getattr(resolved, f"lr_{group}")
            assert row[f"lr/{group}"] == pytest.approx(floor, rel=1e-9)
    state = layout.read_train_state(run / layout.CHECKPOINTS / STEP6)
    assert state["step"] == 6 and state["config"]["extend_steps"] == 2 and state["config"]["steps"] == 4


def test_an_extension_is_reproducible_in_one_go_or_two_and_a_rerun_when_done_changes_nothing(
    run, trained, datasets, tmp_path
):
    """Extending to 6 at once equals extending to 5, then to 6 (a constant rate, everything else by step):
    identical weights and EMA. The same command rerun on the done extension trains and writes nothing; a plain
    --resume of the extended run is refused, naming the --extend-steps that resumes it."""
    other = _copy_run(trained, tmp_path / "other")
    train(train_config(datasets, run, extend_steps=2))
    train(train_config(datasets, other, extend_steps=1))
    assert _step_dirs(other) == [STEP2, STEP4, STEP5]
    train(train_config(datasets, other, extend_steps=2))
    for name in ("model.safetensors", layout.EMA_FILE):
        assert _same(_weights(run, STEP6, name), _weights(other, STEP6, name)), name

    saved = (run / layout.CHECKPOINTS / STEP6 / "model.safetensors").stat().st_mtime_ns
    assert train(train_config(datasets, run, extend_steps=2))["step"] == 6
    assert (run / layout.CHECKPOINTS / STEP6 / "model.safetensors").stat().st_mtime_ns == saved
    with pytest.raises(ConfigError, match=r"trained to step 6, past the 4 asked for \(--steps 4\): pass "
                                          r"--extend-steps 2 to resume it where it is"):  # fmt: skip
        train(train_config(datasets, run, resume=True))


def test_resume_with_more_steps_is_refused_naming_extend_steps(run, datasets):
    match = r"steps 4 -> 6; --steps plans the run's curriculum .* keep --steps 4 and add --extend-steps 2"
    with pytest.raises(ConfigError, match=match):
        train(train_config(datasets, run, steps=6, resume=True))


def test_extending_an_unfinished_run_or_none_is_refused(run, datasets, tmp_path):
    shutil.rmtree(run / layout.CHECKPOINTS / STEP4)  # the run as a kill after step 3 leaves it
    (run / layout.CHECKPOINTS / layout.LAST).write_text(STEP2)
    unfinished = r"--extend-steps trains a finished run further, and \S+ is at step 2 of its --steps 4"
    with pytest.raises(ConfigError, match=unfinished):
        train(train_config(datasets, run, extend_steps=2))
    assert _step_dirs(run) == [STEP2]  # nothing trained
    with pytest.raises(ConfigError, match=r"--extend-steps \(it trains a finished run further\): \S+ has no"):
        train(train_config(datasets, tmp_path / "new", extend_steps=2))


def test_a_run_saved_before_its_config_held_the_model_is_checked_against_its_checkpoints_model(run, datasets):
    """train_config.json files written before the model config was part of the run's hold model fields at
    the top level (`image_size`, `noise_draws`) and no `model`: the resumed checkpoint's config.json is the
    model config such a run trained, so it resumes, and a model field changed against it is still refused."""
    state = run / layout.CHECKPOINTS / STEP4 / layout.TRAIN_STATE
    values = json.loads(state.read_text())
    del values["config"]["model"]
    values["config"].update(image_size=32, mani_cameras=["third_person", "wrist"], noise_draws=4)
    state.write_text(json.dumps(values))
    assert train(train_config(datasets, run, resume=True))["step"] == 4
    with pytest.raises(ConfigError, match=r"with a different config: model\.vision\.image_size 32 -> 64;"):
        train(train_config(datasets, run, model={"vision": {"image_size": 64}}, resume=True))
