"""Output directories: a verb refuses a file or another verb's directory as its --out, and one writer at a
time holds a directory (the lock dies with its holder)."""

import subprocess
import sys
import time

import pytest

from onevla import outdir
from onevla.errors import ConfigError
from onevla.sim.recording.generate import GenerateConfig


@pytest.mark.parametrize("kind", ["file", "eval directory", "training run"])
def test_generate_out_onto_a_file_or_another_verbs_directory_is_refused(tmp_path, kind):
    target = tmp_path / "out"
    if kind == "file":
        target.write_text("notes")
    else:
        target.mkdir()
        (target / outdir.MARKERS[kind]).write_text("")
    with pytest.raises(ConfigError, match="is a file" if kind == "file" else f"is a {kind}"):
        GenerateConfig(episodes=1, out=str(target))


def test_a_second_generate_into_a_dataset_in_use_is_refused(tmp_path):
    from onevla.sim.recording.generate import generate

    config = GenerateConfig(episodes=1, tasks=("PutCarrotOnPlate",), out=str(tmp_path / "d"), progress=False)
    with outdir.lock(config.out), pytest.raises(ConfigError, match=r"in use by pid \d+ on "):
        generate(config)


def test_the_lock_of_a_killed_holder_is_free(tmp_path):
    code = f"from onevla import outdir; import time\nwith outdir.lock({str(tmp_path)!r}):\n    time.sleep(60)"
    holder = subprocess.Popen([sys.executable, "-c", code])
    try:
        deadline = time.monotonic() + 30
        while not (tmp_path / outdir.LOCK_FILE).exists() or not (tmp_path / outdir.LOCK_FILE).read_text():
            assert time.monotonic() < deadline and holder.poll() is None
            time.sleep(0.05)
        with pytest.raises(ConfigError, match=f"pid {holder.pid}"), outdir.lock(tmp_path):
            pass
    finally:
        holder.kill()
        holder.wait()
    with outdir.lock(tmp_path):  # no stale lock to clear by hand
        pass


def test_a_second_training_run_into_a_run_directory_in_use_is_refused(tmp_path):
    from onevla.train.config import TrainConfig
    from onevla.train.trainer import train

    config = TrainConfig(preset="tiny", data=(str(tmp_path / "data"),), out=str(tmp_path / "run"), steps=1)
    with outdir.lock(config.out), pytest.raises(ConfigError, match=r"in use by pid \d+ on "):
        train(config)


def test_train_out_onto_a_dataset_is_refused(tmp_path):
    from onevla.train.config import TrainConfig

    (tmp_path / "d" / "meta").mkdir(parents=True)
    (tmp_path / "d" / "meta" / "info.json").write_text("{}")
    with pytest.raises(ConfigError, match="is a dataset"):
        TrainConfig(preset="tiny", out=str(tmp_path / "d"))


def test_write_atomic_replaces_the_file_whole_and_a_failed_write_keeps_the_old_one(tmp_path):
    path = outdir.write_atomic(tmp_path / "sub" / "summary.json", "old\n")
    assert path.read_text() == "old\n"

    def half_written(tmp):
        tmp.write_text("ne")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        outdir.write_atomic(path, half_written)
    assert path.read_text() == "old\n" and sorted(p.name for p in path.parent.iterdir()) == ["summary.json"]
    outdir.write_atomic(path, lambda tmp: tmp.write_bytes(b"new\n"))
    assert path.read_text() == "new\n"


def test_changed_fields_compares_as_saved_and_treats_a_setting_added_since_as_unchanged():
    previous = {"split": "benchmark", "cameras": ["wrist"], "image_size": 112}
    now = {"split": "train", "cameras": ("wrist",), "image_size": 112, "protocol": "simpler"}
    assert outdir.changed_fields(previous, now) == {"split": ("benchmark", "train")}
    assert outdir.changed_fields(previous, now, fields=["image_size", "cameras"]) == {}
    assert outdir.changed_fields(previous, now, lacking_changed=True) == {
        "split": ("benchmark", "train"),
        "protocol": (None, "simpler"),
    }
