"""The trainer's part of `onevla bench`: training throughput, how it scales over two processes, how much
of the machine a step uses, and what the fast batch path saves.

A small bridge dataset is recorded into a scratch directory (and, for `train_speedup`, small r2r and rxr
ones: the demo's navigation mixes both, RxR's instructions being the longest sequences);
then the tiny preset trains on it under `torchrun` with 1 and then 2 processes, one torch thread each, on
the same global batch (the 2-process run computes half of every batch per process and DDP averages the
gradients, gloo on a CPU).
- `train_samples_per_s`: samples per second of the 1-process run (one thread), the median over its steps
  after the first `SKIP` (start-up, allocator warm-up);
- `ddp_scaling_2p`: the 2-process rate over the 1-process rate (goal >= 1.6).
Rates come from each run's metrics.jsonl (the trainer times every step), so process start-up, data indexing
and the final validation are not counted.

In this process, on `PERF_THREADS` torch thread(s), the tiny preset as `onevla train` builds it (its loss:
4 noise draws, keypoints) with random weights, on batches drawn from the recorded data as the trainer
draws them (`TrainData.sample`: decoding, +-4 px shifts):
- `train_mfu` (goal >= 0.6): the model FLOP/s of a training step (forward and backward of the training loss
  on `PERF_BATCH` manipulation samples; FLOPs counted by FlopCounterMode, `onevla.tools.flops`) over the
  FLOP/s of bare matrix products of the same shapes: every product the step ran (forward and backward,
  attention's included, each with its operands' layout) run again back to back on random float32 tensors
  (`MatmulReplay`). The step and the replay alternate, block by block, and the metric is the median of the
  blocks' ratios. Both sides count the same products at the same thread count, so the ratio is the share
  of what the machine does for these shapes that the step reaches: the rest is what runs between the
  products (norms, activations, the convolutions' lower rate, autograd and Python). The optimiser's update
  (no products) is in neither side. Raw: the step's FLOPs, seconds, the replay's seconds, and the
  products' share of the step's FLOPs (the rest are the CNN tower's convolutions).
- `train_speedup_mani` and `train_speedup_mixed` (goal >= 1.5): samples/s of the default training step
  (the processor's fast path, the frame cache on, the batch in `length_groups` groups of similar length)
  over samples/s of the reference step (`fast=False`, the per-sample Qwen processor; the frame cache off:
  every image decoded at every draw; one batch padded to its longest sample), for a manipulation
  batch and a 6:4 navigation:manipulation batch. A step is the trainer's: draw the batch's samples, run the
  processor, forward, backward, clip, AdamW, EMA. One model serves both paths (the processor's `fast` is
  switched), each path draws from its own `TrainData` the same samples in the same order, so both steps of
  a pair see the same batch (checked equal on the first pair); pairs alternate which path goes first, and
  the metric is the median of the pairs' time ratios. The fast path is measured in its steady state: one
  untimed pass over the data first fills the frame cache and the prompt cache, as the first epoch of a run
  whose data fits them does (the demo's does); the same pass warms the reference's file cache.
"""

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from onevla.sim import contracts as C

SCALING_GOAL = 1.6
SKIP = 3  # first steps of each run left out of its rate
BATCH = 16  # global batch of both runs
NAV_EPISODES = 2  # episodes of each navigation suite (r2r, rxr) recorded for train_speedup's mixed batch
NAV_SUITES = ("r2r", "rxr")
# train_mfu and train_speedup
MFU_GOAL = 0.6  # value >= goal is ok
SPEEDUP_GOAL = 1.5  # value >= goal is ok
PERF_PRESET = "tiny"
PERF_BATCH = 32  # samples per step: the tiny recipe's batch
PERF_THREADS = 1  # torch threads, as for train_samples_per_s
PERF_WARMUP = 1  # untimed blocks / step pairs first
PERF_SEED = 0
NAV_SHARE = 0.6  # navigation's share of the mixed batch (the paper's 6:4)
PHASES = ("", "_draw", "_processor", "_model")  # a speedup step and its phases (model: forward to EMA)


def _rate(run: Path) -> float:
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    rates = [r["samples_per_s"] for r in rows if "samples_per_s" in r][SKIP:]
    return float(statistics.median(rates))


def _train(data: Path, out: Path, processes: int, steps: int) -> None:
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", str(processes),
           "--master_port", str(29600 + processes), "-m", "onevla.tools.cli", "train", "--preset", "tiny",
           "--data", str(data), "--out", str(out), "--tasks", C.TASK_MANI, "--steps", str(steps),
           "--batch-size", str(BATCH), "--log-every", "1", "--val-every", "0", "--save-every", "0",
           "--val-batches", "1", "--threads", "1", "--no-progress", "--no-tensorboard"]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if done.returncode != 0:
        raise RuntimeError(f"bench training with {processes} process(es) failed:\n{done.stderr[-3000:]}")


def train_metrics(steps: int, mfu_blocks: int = 0, speedup_steps: int = 0) -> tuple[dict, dict]:
    """(metrics, raw) of `steps`-step tiny runs with 1 and 2 processes (0: skipped), `train_mfu` over
    `mfu_blocks` blocks and `train_speedup_*` over `speedup_steps` pairs (0: skipped), on one recording."""
    from onevla.sim.recording.generate import GenerateConfig, generate

    metrics, raw = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "bridge"
        generate(GenerateConfig(episodes=2, out=str(data), progress=False))
        if steps:
            rates = {}
            for processes in (1, 2):
                run = Path(tmp) / f"run{processes}"
                _train(data, run, processes, steps)
                rates[processes] = _rate(run)
            scaling = rates[2] / rates[1]
            metrics = {
                "train_samples_per_s": {"value": rates[1], "goal": None, "ok": True, "unit": "samples/s"},
                "ddp_scaling_2p": {"value": scaling, "goal": SCALING_GOAL,
                                   "ok": bool(scaling >= SCALING_GOAL), "unit": "ratio", "direction": ">="},
            }  # fmt: skip
            raw = {"samples_per_s": {"1p": rates[1], "2p": rates[2]}, "steps": steps, "batch": BATCH}
        if mfu_blocks:
            metrics["train_mfu"], raw["mfu"] = train_mfu(data, mfu_blocks)
        if speedup_steps:
            nav = [Path(tmp) / suite for suite in NAV_SUITES]
            for suite, root in zip(NAV_SUITES, nav, strict=True):
                generate(GenerateConfig(suite=suite, episodes=NAV_EPISODES, out=str(root), progress=False))
            speedup, raw["speedup"] = train_speedup([data], nav, speedup_steps)
            metrics.update(speedup)
    return metrics, raw


# --- train_mfu and train_speedup ----------------------------------------------------------------------------
class _Source:
    """One kind's samples as the trainer draws them from datasets: their `TrainData` and its data order."""

    def __init__(self, roots: list[Path], kind: str, mconfig, cache_bytes: int):
        from onevla.tools.bench_model import trainer_config
        from onevla.train.data import TrainData
        from onevla.train.order import OrderState

        recipe = trainer_config(PERF_PRESET)
        self.kind = kind
        self.augment_px, self.augment_colour = recipe.augment_px, recipe.augment_colour
        self.data = TrainData(roots, mconfig, recipe.val_episodes, PERF_SEED, frame_cache_bytes=cache_bytes)
        self.order = OrderState(PERF_SEED, {kind: self.data.size("train", kind)})

    def sample(self, item: int, rng: np.random.Generator):
        """Train item `item` as the trainer draws it (the recipe's shifts and colour jitter from `rng`)."""
        return self.data.sample("train", self.kind, item, rng, augment_px=self.augment_px,
                                augment_colour=self.augment_colour)  # fmt: skip


def _draw(sources: dict, mix, step: int, batch: int) -> list:
    """The `batch` samples of step `step`: kinds from `draw_kinds(seed, step)`, items in each source's data
    order, each sample's shifts from a generator of (seed, step, position): as `train.order.global_batch`
    (without the chain of thought: stages 1 and 2)."""
    from onevla.train.order import draw_kinds

    available = {kind: src.data.size("train", kind) for kind, src in sources.items()}
    kinds = draw_kinds(PERF_SEED, step, batch, mix, available)
    samples = []
    for i, kind in enumerate(kinds):
        src = sources[kind]
        samples.append(src.sample(src.order.take(kind), np.random.default_rng([PERF_SEED, step, i])))
    return samples


class _Trainer:
    """A tiny OneVLA with random weights and the trainer's optimiser, clipping and EMA."""

    def __init__(self):
        from onevla.tools.bench_model import trainer_config, trainer_model_config, untrained_model
        from onevla.train.optim import EMA, GROUPS, make_optimizer

        self.config = trainer_model_config(PERF_PRESET)
        recipe = trainer_config(PERF_PRESET)
        self.model = untrained_model(self.config).train()
        rates = {g: getattr(recipe, f"lr_{g}") for g in GROUPS}
        self.optimizer = make_optimizer(self.model, rates, recipe.weight_decay)
        self.ema = EMA(self.model, recipe.ema_decay)
        self.grad_clip = recipe.grad_clip
        self.length_groups = recipe.length_groups
        self.steps = 0

    def forward_backward(self, batch: dict | list[dict], positions: list | None = None) -> None:
        loss, _ = self.model(batch, self.config.loss, torch.Generator().manual_seed(self.steps), positions)
        loss.backward()

    def update(self) -> None:
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.grad_clip)
        self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=True)
        self.ema.update(self.model, self.steps)
        self.steps += 1


def _one_thread(fn):
    """`fn()` with torch on `PERF_THREADS` thread(s), the thread count restored after."""
    from onevla.tools.bench_model import torch_threads

    with torch_threads(PERF_THREADS):
        return fn()


def train_mfu(bridge: Path, blocks: int, batch: int = PERF_BATCH) -> tuple[dict, dict]:
    """(metric, raw) of `train_mfu` on `batch` manipulation samples of the dataset `bridge`."""
    return _one_thread(lambda: _train_mfu(bridge, blocks, batch))


def _train_mfu(bridge: Path, blocks: int, batch: int) -> tuple[dict, dict]:
    from onevla.model import batch as B
    from onevla.tools.flops import MatmulReplay, count
    from onevla.train.frames import FRAME_CACHE_BYTES
    from onevla.train.order import Mix

    trainer = _Trainer()
    model = trainer.model
    source = _Source([bridge], C.TASK_MANI, trainer.config, FRAME_CACHE_BYTES)
    prepared = model.processor(_draw({C.TASK_MANI: source}, Mix(mani=1.0), 0, batch))
    report = count(lambda: trainer.forward_backward(prepared))
    model.zero_grad(set_to_none=True)
    replay = MatmulReplay(report.matmuls)

    def step() -> float:
        t0 = time.perf_counter()
        trainer.forward_backward(prepared)
        seconds = time.perf_counter() - t0
        model.zero_grad(set_to_none=True)  # every step starts without gradients, as the counted one did
        return seconds

    t_step, t_matmul, ratios = [], [], []
    for block in range(PERF_WARMUP + blocks):
        if block % 2 == 0:  # alternate which goes first, so drifting machine load hits both alike
            s, m = step(), replay.run()
        else:
            m, s = replay.run(), step()
        if block >= PERF_WARMUP:
            t_step.append(s)
            t_matmul.append(m)
            ratios.append((report.total / s) / (replay.flops / m))
    value = float(statistics.median(ratios))
    metric = {"value": value, "goal": MFU_GOAL, "ok": bool(value >= MFU_GOAL), "unit": "ratio",
              "direction": ">="}  # fmt: skip
    raw = {"step_flops": report.total, "matmul_flops": replay.flops, "matmul_share": report.matmul_share,
           "flops_by_op": report.by_op, "matmuls": len(replay.calls), "step_s": t_step, "matmul_s": t_matmul,
           "step_gflop_per_s": [report.total / 1e9 / s for s in t_step],
           "matmul_gflop_per_s": [replay.flops / 1e9 / m for m in t_matmul], "ratios": ratios,
           "batch": batch, "tokens": int(prepared[B.INPUT_IDS].shape[1]),
           "threads": PERF_THREADS}  # fmt: skip
    return metric, raw


def train_speedup(
    mani: list[Path], nav: list[Path], steps: int, batch: int = PERF_BATCH
) -> tuple[dict, dict]:
    """(metrics `train_speedup_mani` and `train_speedup_mixed`, raw) over `steps` timed pairs each."""
    return _one_thread(lambda: _train_speedup(mani, nav, steps, batch))


def _train_speedup(mani: list[Path], nav: list[Path], steps: int, batch: int) -> tuple[dict, dict]:
    from onevla.train.order import Mix

    trainer = _Trainer()
    metrics, raw = {}, {}
    for name, mix in (("mani", Mix(mani=1.0)), ("mixed", Mix(navi=NAV_SHARE, mani=1 - NAV_SHARE))):
        times = _speedup_pairs(
            trainer, f"train_speedup_{name}", mix, {C.TASK_MANI: mani, C.TASK_NAVI: nav}, steps, batch
        )
        ratios = [r / f for r, f in zip(times["reference"], times["fast"], strict=True)]
        value = float(statistics.median(ratios))
        metrics[f"train_speedup_{name}"] = {"value": value, "goal": SPEEDUP_GOAL,
                                            "ok": bool(value >= SPEEDUP_GOAL), "unit": "ratio",
                                            "direction": ">="}  # fmt: skip
        raw[name] = {"reference_samples_per_s": batch / statistics.median(times["reference"]),
                     "fast_samples_per_s": batch / statistics.median(times["fast"]), "ratios": ratios,
                     **{f"{key}_s": seconds for key, seconds in times.items()}}  # fmt: skip
    raw.update(batch=batch, threads=PERF_THREADS, nav_share=NAV_SHARE)
    return metrics, raw


def _speedup_pairs(trainer: "_Trainer", name: str, mix, roots: dict, steps: int, batch: int) -> dict:
    """Seconds of `steps` timed pairs of whole training steps on batches of `mix` from the datasets `roots`
    (kind -> root), after `PERF_WARMUP` untimed pairs: per path ("reference", "fast") the steps' and, with
    the suffixes of `PHASES`, their phases'."""
    from onevla.train.frames import FRAME_CACHE_BYTES

    processor = trainer.model.processor
    paths = {}  # "reference" / "fast" -> (sources, the processor's fast flag)
    for path, cache, fast in (("reference", 0, False), ("fast", FRAME_CACHE_BYTES, True)):
        sources = {k: _Source(roots[k], k, trainer.config, cache) for k, w in mix.weights().items() if w}
        paths[path] = (sources, fast)
        _warm(sources, processor if fast else None, batch)

    def step(path: str, k: int) -> tuple[list[float], list]:
        """Seconds of the whole step and of its phases (draw, processor, model and update), and its
        samples. The default path groups the batch by length as the trainer does (`length_groups`)."""
        sources, fast = paths[path]
        t0 = time.perf_counter()
        samples = _draw(sources, mix, k, batch)
        t1 = time.perf_counter()
        processor.fast = fast
        if fast:
            groups = processor.groups(samples, trainer.length_groups)
            prepared, positions = [b for _, b in groups], [p for p, _ in groups]
        else:
            prepared, positions = processor(samples), None
        t2 = time.perf_counter()
        trainer.forward_backward(prepared, positions)
        trainer.update()
        t3 = time.perf_counter()
        return [t3 - t0, t1 - t0, t2 - t1, t3 - t2], samples

    times: dict[str, list[float]] = {f"{path}{phase}": [] for path in paths for phase in PHASES}
    try:
        for k in range(PERF_WARMUP + steps):
            order = ("reference", "fast") if k % 2 == 0 else ("fast", "reference")
            done = {path: step(path, k) for path in order}
            if k == 0:  # the same samples through both paths, and both processors make the same batch of them
                processor.fast = False
                a = processor(done["reference"][1])
                processor.fast = True
                b = processor(done["fast"][1])
                if a.keys() != b.keys() or not all(torch.equal(a[key], b[key]) for key in a):
                    raise RuntimeError(f"{name}: the reference and the fast path made different batches")
            if k >= PERF_WARMUP:
                for path in order:
                    for phase, seconds in zip(PHASES, done[path][0], strict=True):
                        times[path + phase].append(seconds)
    finally:
        processor.fast = True
    return times


def _warm(sources: dict, processor, batch: int) -> None:
    """Draw every train item of every source once (filling a frame cache and the readers' file caches) and,
    given a processor, run its fast path over them (filling its prompt cache): the steady state of a run
    past its first epoch."""
    rng = np.random.default_rng(PERF_SEED)
    for src in sources.values():
        samples = [src.sample(item, rng) for item in range(src.data.size("train", src.kind))]
        if processor is not None:
            processor.fast = True
            for start in range(0, len(samples), batch):
                processor(samples[start : start + batch])
