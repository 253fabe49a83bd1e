"""The trainer's part of `onevla bench`: training throughput and how it scales over two processes.

A small bridge dataset is recorded into a scratch directory; then the tiny preset trains on it under
`torchrun` with 1 and then 2 processes, one torch thread each, on the same global batch (the 2-process run
computes half of every batch per process and DDP averages the gradients, gloo on a CPU).
- `train_samples_per_s`: samples per second of the 1-process run (one thread), the median over its steps
  after the first `SKIP` (start-up, allocator warm-up);
- `ddp_scaling_2p`: the 2-process rate over the 1-process rate (goal >= 1.6).
Rates come from each run's metrics.jsonl (the trainer times every step), so process start-up, data indexing
and the final validation are not counted.
"""

import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

SCALING_GOAL = 1.6
SKIP = 3  # first steps of each run left out of its rate
BATCH = 16  # global batch of both runs


def _rate(run: Path) -> float:
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    rates = [r["samples_per_s"] for r in rows if "samples_per_s" in r][SKIP:]
    return float(statistics.median(rates))


def _train(data: Path, out: Path, processes: int, steps: int) -> None:
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", str(processes),
           "--master_port", str(29600 + processes), "-m", "onevla.tools.cli", "train", "--preset", "tiny",
           "--data", str(data), "--out", str(out), "--tasks", "mani", "--steps", str(steps),
           "--batch-size", str(BATCH), "--log-every", "1", "--val-every", "0", "--save-every", "0",
           "--val-batches", "1", "--threads", "1", "--no-progress", "--no-tensorboard"]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if done.returncode != 0:
        raise RuntimeError(f"bench training with {processes} process(es) failed:\n{done.stderr[-3000:]}")


def train_metrics(steps: int) -> tuple[dict, dict]:
    """(metrics, raw rates) of `steps`-step tiny runs with 1 and 2 processes."""
    from onevla.sim.data.generate import GenerateConfig, generate

    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "bridge"
        generate(GenerateConfig(episodes=2, out=str(data), progress=False))
        rates = {}
        for processes in (1, 2):
            run = Path(tmp) / f"run{processes}"
            _train(data, run, processes, steps)
            rates[processes] = _rate(run)
    scaling = rates[2] / rates[1]
    metrics = {
        "train_samples_per_s": {"value": rates[1], "goal": None, "ok": True, "unit": "samples/s"},
        "ddp_scaling_2p": {"value": scaling, "goal": SCALING_GOAL, "ok": bool(scaling >= SCALING_GOAL),
                           "unit": "ratio", "direction": ">="},
    }  # fmt: skip
    return metrics, {"samples_per_s": {"1p": rates[1], "2p": rates[2]}, "steps": steps, "batch": BATCH}
