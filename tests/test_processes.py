"""Worker pools die with their parent: `onevla eval` and `onevla generate` with 2 workers, killed with
SIGTERM (what `timeout`, schedulers and CI send) or SIGKILL, leave no worker running, and what they had
committed stays readable."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from onevla.processes import Terminated, stop_on_sigterm

ONEVLA = [sys.executable, "-c", "from onevla.tools.cli import main; main()"]
WAIT = 120.0  # [s] at most, for the workers to start and commit a first episode (2 slow cores)


def _alive(pid: int) -> bool:
    """Whether process `pid` exists and is not a zombie (a dead child nobody reaped yet)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def _children(pid: int) -> list[int]:
    kids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except (FileNotFoundError, ProcessLookupError):
                continue
            if int(fields[1]) == pid:
                kids.append(int(entry.name))
    return kids


def _eval_committed(out: Path) -> int:
    log = out / "episodes.jsonl"
    return len(log.read_text().splitlines()) if log.exists() else 0


def _generate_committed(out: Path) -> int:
    info = out / "meta" / "info.json"  # the dataset's commit record
    try:
        return int(json.loads(info.read_text())["total_episodes"])
    except (FileNotFoundError, json.JSONDecodeError):  # not written yet, or being replaced
        return 0


COMMANDS = {
    "eval": (
        ["eval", "--policy", "random", "--episodes", "24", "--workers", "2", "--image-size", "56"],
        _eval_committed,
    ),
    "generate": (
        ["generate", "--episodes", "24", "--workers", "2", "--image-size", "56", "--no-progress"],
        _generate_committed,
    ),
}


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
# Each verb once and each signal once (13 s a case): the pool and the SIGTERM handling are shared code.
@pytest.mark.parametrize("verb, sig", [("eval", signal.SIGKILL), ("generate", signal.SIGTERM)],
                         ids=["eval-SIGKILL", "generate-SIGTERM"])  # fmt: skip
def test_killing_the_parent_stops_its_workers_and_keeps_what_was_committed(tmp_path, verb, sig):
    args, committed = COMMANDS[verb]
    out = tmp_path / "out"
    env = {**os.environ, "MUJOCO_GL": "egl"}
    parent = subprocess.Popen([*ONEVLA, *args, "--out", str(out)], env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE)  # fmt: skip
    try:
        deadline = time.monotonic() + WAIT
        while committed(out) < 1 or len(_children(parent.pid)) < 2:
            assert parent.poll() is None, parent.stderr.read().decode()
            assert time.monotonic() < deadline, "the workers did not start and commit an episode in time"
            time.sleep(0.2)
        workers = _children(parent.pid)
        n_committed = committed(out)
        parent.send_signal(sig)
        assert parent.wait(timeout=60) == (143 if sig == signal.SIGTERM else -signal.SIGKILL)
        deadline = time.monotonic() + 20
        while any(_alive(pid) for pid in workers) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not [pid for pid in workers if _alive(pid)], "workers outlived their parent"
    finally:
        if parent.poll() is None:
            parent.kill()
    assert committed(out) >= n_committed  # nothing committed was lost
    if verb == "eval":
        from onevla.eval.report import EpisodeLog

        finished = EpisodeLog(out / "episodes.jsonl").finished()  # what a rerun would keep
        assert (
            len(finished) >= n_committed - 1
        )  # SIGKILL may cut the line being written, never an earlier one
        assert all(key[0] == "random" for key in finished)
    else:
        from onevla.sim.data.reader import DatasetReader

        assert DatasetReader(out).num_episodes == committed(out)


def test_stop_on_sigterm_raises_terminated_in_the_main_thread_and_restores_the_handler():
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(Terminated) as caught, stop_on_sigterm():
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)  # interrupted by the handler
    assert caught.value.code == 143
    assert signal.getsignal(signal.SIGTERM) is before
