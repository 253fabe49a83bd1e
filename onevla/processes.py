"""Worker pools that die with their parent, and SIGTERM turned into an orderly stop.

`onevla generate` and `onevla eval` run episodes in spawned worker processes. Killed with SIGKILL, a parent
runs no cleanup at all, and with SIGTERM (what `timeout`, schedulers and CI send) Python's default is to
die just as abruptly; either way its workers were re-parented to init and went on, holding about a gigabyte
each. Here:
- every worker asks the kernel to SIGKILL it when its parent dies (Linux `prctl(PR_SET_PDEATHSIG)`; a
  watchdog thread polling the parent's pid elsewhere), and exits at once if the parent is already gone;
  workers hold nothing that needs saving (the parent commits every result), so SIGKILL is safe;
- `stop_on_sigterm()` makes SIGTERM raise `Terminated` (a `SystemExit`) in the main thread, so the parent
  unwinds like on Ctrl-C: `process_pool` kills its workers and what was committed stays committed.
"""

import contextlib
import ctypes
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

_PR_SET_PDEATHSIG = 1  # linux/prctl.h
_WATCHDOG_PERIOD = 0.5  # [s] parent-alive check where prctl is not available


class Terminated(SystemExit):
    """Raised in the main thread when the process receives SIGTERM (exit status 143, as the signal's)."""

    def __init__(self):
        super().__init__(128 + signal.SIGTERM)


def _die_with_parent(parent_pid: int) -> None:
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    else:

        def watch() -> None:
            while os.getppid() == parent_pid:
                time.sleep(_WATCHDOG_PERIOD)
            os._exit(1)

        threading.Thread(target=watch, daemon=True, name="parent-watchdog").start()
    if os.getppid() != parent_pid:  # the parent died before the request above took effect
        os._exit(1)


def _init_worker(parent_pid: int, initializer: Callable | None, initargs: tuple) -> None:
    _die_with_parent(parent_pid)
    # The parent handles Ctrl-C (a terminal sends SIGINT to the whole process group) and stops the pool.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if initializer is not None:
        initializer(*initargs)


@contextlib.contextmanager
def process_pool(workers: int, initializer: Callable | None = None, initargs: tuple = ()) -> Iterator:
    """A spawned `ProcessPoolExecutor` whose workers die with this process (fork was seen to hang with
    MuJoCo's GL contexts here). Leaving the block by an exception (Ctrl-C, `Terminated`, an error) kills
    the workers at once instead of waiting for the episodes they hold; a normal exit waits for them."""
    pool = ProcessPoolExecutor(workers, mp_context=get_context("spawn"), initializer=_init_worker,
                               initargs=(os.getpid(), initializer, initargs))  # fmt: skip
    try:
        yield pool
    except BaseException:
        # concurrent.futures has no public way to kill busy workers before Python 3.14; `_processes` is
        # the executor's own {pid: Process} table.
        for process in list((pool._processes or {}).values()):
            process.kill()
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown(wait=True)


@contextlib.contextmanager
def stop_on_sigterm() -> Iterator[None]:
    """Within the block, SIGTERM raises `Terminated` in the main thread (elsewhere this does nothing)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise Terminated()

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
