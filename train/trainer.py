"""`onevla train`: the training loop, read top to bottom.

One optimiser step = one global batch (`batch_size` samples drawn by `train.order.global_batch` from the
stage's mix: the same list whatever the number of processes) split into `world_size * grad_accum`
micro-batches; this process computes its `grad_accum` of them, DDP averages the gradients. Flow noise is
drawn per (seed, step, micro-batch), so a 2-process run equals a 1-process run with twice the accumulation.

Resume is exact: the model, EMA, optimiser, scheduler and data-order state come from the last complete
checkpoint, and everything else random is a function of (seed, step). A killed run resumed with `--resume`
continues the same losses; metrics.jsonl lines past the checkpoint (logged before the kill) are dropped, and
so is a line the kill cut short. A last checkpoint damaged after its save is named and passed over for the
newest complete one (`checkpoint.resume_checkpoint`). The resumed run may have moved (another `--out`) and
may name its datasets by other paths: they are compared by the fingerprint of their `meta/` files.

A finished run is trained further with `--extend-steps N` (`TrainConfig.extend_steps`): the same loop resumed
past `steps`, where `stage_at` gives the last stage and the warm-up + cosine schedule stays at its floor.

Processes: under `torchrun`, each rank trains on its share; only rank 0 writes (checkpoints, logs,
TensorBoard) and validates. gloo on a CPU, NCCL on GPUs.
"""

import dataclasses
import hashlib
import json
import os
import sys
import time
import warnings
from contextlib import nullcontext
from pathlib import Path

import numpy as np
import torch

from onevla import outdir
from onevla.errors import CheckpointError, ConfigError
from onevla.model.config import config_from_dict, config_to_dict, read_checkpoint_json
from onevla.sim import contracts as C
from onevla.sim.data import schema as S
from onevla.train import checkpoint as ckpt
from onevla.train import checkpoint_layout as layout
from onevla.train.config import TrainConfig, dotted, stage_at, stages, tasks_held
from onevla.train.data import RECORDED_SETTINGS, TrainData
from onevla.train.optim import EMA, GROUPS, make_optimizer, warmup_cosine
from onevla.train.order import KINDS, OrderState, draw_kinds, global_batch, shard, shard_range
from onevla.train.validation import validate

CONFIG_FILE = "train_config.json"
METRICS_FILE = "metrics.jsonl"
DATA_FILE = "data.json"
TERMS = ("loss", "loss/action", "loss/text", "loss/vlm", "loss/keypoints", "loss/action/mani",
         "loss/action/navi")  # fmt: skip
# Fields a resume may change; any other difference from the saved config is refused (fields are compared by
# their dotted names, `model.vision.tower`). `out`: a run may be moved, it is wherever its checkpoints are.
# `frame_cache_mb` and `fast_processor` decide how a batch is made, never what it holds (and runs saved
# before they existed lack them). `extend_steps` may grow (`_check_extension` checks it against the step
# reached). `data` is compared by fingerprint, the backbone's directories as paths, not strings.
RESUMABLE_CHANGES = {"resume", "progress", "tensorboard", "threads", "device", "out", "frame_cache_mb",
                     "fast_processor", "extend_steps"}  # fmt: skip
# Settings added since runs were first saved, at the value every run saved before trained with: a resume of
# such a run compares them so, rather than refusing what it never set.
ADDED_SINCE = {"augment_colour": 0.0}
BACKBONE_PATHS = ("model.backbone.path", "model.backbone.tokenizer")
PATH_FIELDS = {"data", *BACKBONE_PATHS}


def trained_record(plan: list, described: dict) -> dict:
    """What a checkpoint learned from, saved in its train_state.json so a checkpoint copied out of its run
    still tells it (eval warns on a mismatch): the embodied tasks its stages trained ("mani", "navi"), and
    per dataset its task type, suite(s) and the env settings it was recorded with (`TrainData.describe`)."""
    kinds = {kind for stage in plan for kind, w in stage.mix.weights().items() if w > 0}
    tasks = kinds & set(C.TASK_TYPES)
    keys = ("task_type", "suites", *RECORDED_SETTINGS)
    return {
        "tasks": sorted(tasks),
        "datasets": [{k: d[k] for k in keys if k in d} for d in described["datasets"]],
    }


def _step_seed(seed: int, step: int, micro: int) -> int:
    return int(np.random.SeedSequence([seed, step, micro, 7]).generate_state(1)[0])


class _Distributed:
    """Rank, world size and the collective calls; a single process without torchrun."""

    def __init__(self, device: torch.device):
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        if self.world > 1 and not torch.distributed.is_initialized():
            torch.distributed.init_process_group("nccl" if device.type == "cuda" else "gloo")

    @property
    def main(self) -> bool:
        return self.rank == 0

    def mean_metrics(self, sums: torch.Tensor) -> torch.Tensor:
        if self.world > 1:
            torch.distributed.all_reduce(sums)
        return sums

    def close(self) -> None:
        if self.world > 1 and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()


def _device(config: TrainConfig) -> torch.device:
    if config.device == "cuda" or (config.device == "auto" and torch.cuda.is_available()):
        if not torch.cuda.is_available():
            raise ConfigError("device=cuda but torch sees no CUDA device; use --device cpu")
        return torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
    return torch.device("cpu")


def dataset_fingerprint(root: str | Path) -> str:
    """A short hash of a dataset's `meta/` files (info, stats, tasks, the episode table): equal for the same
    dataset wherever it lies and however its path is spelled, different when its episodes differ."""
    meta = Path(root) / Path(S.INFO_PATH).parent
    h = hashlib.sha256()
    for path in sorted(p for p in meta.rglob("*") if p.is_file()):
        h.update(path.relative_to(meta).as_posix().encode() + b"\0")
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


def _data_difference(saved: list[str], now: list[str], saved_prints: list[str] | None, prints: list[str]):
    """Why the datasets of a resume are not the run's (None when they are): compared by fingerprint, or, for a
    checkpoint saved before fingerprints were recorded, by resolved path."""
    if len(saved) != len(now):
        return f"{len(saved)} datasets -> {len(now)}"
    for i, (before, root) in enumerate(zip(saved, now, strict=True)):
        if saved_prints is not None and saved_prints[i] != prints[i]:
            return (f"dataset {i} {root} is not the data the run trained on ({before}): its meta/ "
                    f"fingerprint is {prints[i]}, the run's {saved_prints[i]}")  # fmt: skip
        if saved_prints is None and Path(before).resolve() != Path(root).resolve():
            return f"dataset {i} {before} -> {root}"
    return None


def _checkpoint_model(last: Path) -> dict:
    """The model config of checkpoint `last` (its config.json) as `TrainConfig.model` holds it: for a run
    saved before the model's config was part of the run's, whose train_config.json lacks `model`."""
    from onevla.model.modeling import CONFIG_FILE as MODEL_CONFIG_FILE

    values = read_checkpoint_json(last / MODEL_CONFIG_FILE)
    values.pop("model_type", None)
    model = config_to_dict(config_from_dict(values))
    del model["preset"]
    return model


def _check_resume(run: Path, config: TrainConfig, state: dict, world: int, fingerprints: list[str],
                  checkpoint: Path | None = None) -> None:  # fmt: skip
    """Refuse a resume whose config differs from the run's in what a step computes, naming each field. The
    model config of a run saved before train_config.json held it is the `checkpoint`'s (resumed from)."""
    saved = {**ADDED_SINCE, **state["config"]}
    if "model" not in saved and checkpoint is not None:
        saved["model"] = _checkpoint_model(checkpoint)
    before, now = dotted(saved), dotted(dataclasses.asdict(config))
    ignored = RESUMABLE_CHANGES | PATH_FIELDS
    changed = outdir.changed_fields(before, now, [k for k in now if k not in ignored], lacking_changed=True)
    diffs = [f"{k} {was!r} -> {new!r}" for k, (was, new) in changed.items()]
    for k in BACKBONE_PATHS:
        if Path(before.get(k) or ".").resolve() != Path(now[k] or ".").resolve():
            diffs.append(f"{k} {before.get(k)!r} -> {now[k]!r}")
    saved_prints = state.get("data_fingerprints")
    if not (isinstance(saved_prints, list) and len(saved_prints) == len(saved.get("data") or ())):
        saved_prints = None
    data = _data_difference(list(saved.get("data") or ()), list(now["data"]), saved_prints, fingerprints)
    if data is not None:
        diffs.append(f"data {list(saved.get('data') or ())!r} -> {list(now['data'])!r} ({data})")
    if diffs:
        raise ConfigError(
            f"--resume of {run} with a different config: {', '.join(diffs)}; {_further(before, now)}resume "
            "with the run's own settings (train_config.json) or start a new --out"
        )
    if state["world_size"] != world:
        print(f"note: resuming on {world} processes (saved on {state['world_size']}); the data order and the "
              "per-step results do not depend on the process count", file=sys.stderr)  # fmt: skip


def _further(before: dict, now: dict) -> str:
    """For a resume with other --steps: how to train the finished run further instead ("" for any other)."""
    if before.get("steps") == now["steps"]:
        return ""
    more = now["steps"] - before["steps"] if isinstance(before.get("steps"), int) else 0
    return (
        f"--steps plans the run's curriculum and learning-rate schedule, so a resume keeps it: to train the "
        f"finished run further, keep --steps {before.get('steps')} and add --extend-steps "
        f"{more if more > 0 else 'N'} (the extra steps train its last stage at the cosine's floor rate); "
        "otherwise "
    )


def _check_extension(run: Path, config: TrainConfig, done: int) -> None:
    """The step `done` a resume starts from against the steps asked for: `--extend-steps` trains a finished
    run only, and a run trained past the steps asked for is resumed only with `--extend-steps` that far."""
    if config.extend_steps is not None and done < config.steps:
        raise ConfigError(
            f"--extend-steps trains a finished run further, and {run} is at step {done} of its --steps "
            f"{config.steps}: finish it first (--resume without --extend-steps), then extend it"
        )
    if done > config.total_steps:
        extension = f" + --extend-steps {config.extend_steps}" if config.extend_steps else ""
        raise ConfigError(
            f"{run} has trained to step {done}, past the {config.total_steps} asked for (--steps "
            f"{config.steps}{extension}): pass --extend-steps {done - config.steps} to resume it where it "
            "is, or more to train it further"
        )


def train(config: TrainConfig, until_step: int | None = None) -> dict:
    """Train as configured. `until_step` stops after that many steps as if the process were killed there
    (tests use it to check resume). Returns a summary (last step, last logged metrics, run dir). One run at
    a time writes a run directory: rank 0 holds its lock (a second run into it is refused, naming the
    first)."""
    config = config.resolved()
    main = int(os.environ.get("RANK", "0")) == 0  # the process that writes (torchrun sets RANK)
    with outdir.lock(config.out) if main else nullcontext():
        return _train(config, until_step)


def _train(config: TrainConfig, until_step: int | None) -> dict:
    from onevla.model.modeling import OneVLA
    from onevla.model.processor import OneVLAProcessor

    if not config.data:
        raise ConfigError(
            "no training data: give --data DIR [DIR ...] (datasets written by `onevla generate`)"
        )
    if config.threads:
        torch.set_num_threads(config.threads)
    device = _device(config)
    dist = _Distributed(device)
    run = Path(config.out)
    if config.batch_size % (dist.world * config.grad_accum):
        raise ConfigError(f"batch_size {config.batch_size} must split evenly over {dist.world} processes x "
                          f"grad_accum {config.grad_accum}")  # fmt: skip

    # --- data, model, optimiser ---------------------------------------------------------------------
    mconfig = config.model_config()
    data = TrainData(list(config.data), mconfig, config.val_episodes, config.seed,
                     frame_cache_bytes=config.frame_cache_mb << 20)  # fmt: skip
    if config.tasks is None:  # what the datasets hold (recorded so in train_config.json)
        config = dataclasses.replace(config, tasks=tasks_held(data.task_types))
    plan = stages(config)
    available = {k: data.size("train", k) for k in KINDS}
    for stage in plan:  # a stage that asks for a kind the data lacks fails now, not hours in
        try:
            draw_kinds(config.seed, 0, 1, stage.mix, available)
        except ConfigError as exc:
            held = ", ".join(sorted(set(data.task_types)))
            raise ConfigError(f"--tasks {config.tasks} trains a task the datasets do not hold (they hold "
                              f"{held}): leave --tasks out to train what they hold, or add datasets ({exc})"
                              ) from None  # fmt: skip
    fingerprints = [dataset_fingerprint(root) for root in config.data]
    described = data.describe()
    trained = trained_record(plan, described)
    resuming = config.resume or config.extend_steps is not None  # an extension continues a finished run
    last = ckpt.resume_checkpoint(run) if resuming else None
    if resuming and last is None:
        flag = "--extend-steps (it trains a finished run further)" if config.extend_steps else "--resume"
        raise ConfigError(f"{flag}: {run} has no complete checkpoint to resume from")
    if not resuming and layout.last_checkpoint(run) is not None:
        raise ConfigError(
            f"{run} already holds a run; pass --resume to continue it (--extend-steps N to train it further "
            "once it has finished) or choose another --out"
        )
    if last is not None:
        state, trainer_state = ckpt.load_train_state(last)
        _check_resume(run, config, state, dist.world, fingerprints, last)
        _check_extension(run, config, state["step"])
        model = OneVLA.from_pretrained(last, device=device)
        model.processor.fast = config.fast_processor
    else:
        torch.manual_seed(config.seed)
        processor = OneVLAProcessor(mconfig, data.normalizer(), fast=config.fast_processor)
        model = OneVLA(mconfig, processor).to(device)
        state, trainer_state = None, None
    model.train()
    rates = {g: getattr(config, f"lr_{g}") for g in GROUPS}
    optimizer = make_optimizer(model, rates, config.weight_decay)
    schedule = torch.optim.lr_scheduler.LambdaLR(
        optimizer, warmup_cosine(config.warmup_steps, config.steps, config.min_lr_ratio)
    )
    ema = EMA(model, config.ema_decay) if config.ema_decay else None
    order = OrderState(config.seed, available)
    start = 0
    if state is not None:
        optimizer.load_state_dict(trainer_state["optimizer"])
        schedule.load_state_dict(trainer_state["scheduler"])
        order.load_state_dict(state["order"])
        if ema is not None:
            from safetensors.torch import load_model

            if not (last / layout.EMA_FILE).is_file():
                raise CheckpointError(
                    f"{last / layout.EMA_FILE} is missing; this run keeps EMA weights (ema_decay "
                    f"{config.ema_decay}): restore it or resume from another checkpoint"
                )
            load_model(ema.model, str(last / layout.EMA_FILE), device=str(device))
        start = state["step"]
    net = model
    if dist.world > 1:
        net = torch.nn.parallel.DistributedDataParallel(model, find_unused_parameters=True)

    # --- run directory and logs (rank 0) ---------------------------------------------------------------
    log = _Log(run, config, start) if dist.main else None
    if dist.main:
        ckpt.remove_partial(run)
        outdir.write_atomic(run / CONFIG_FILE, json.dumps(dataclasses.asdict(config), indent=1))
        outdir.write_atomic(run / DATA_FILE, json.dumps(described, indent=1))
    autocast = (torch.autocast("cuda", dtype=torch.bfloat16) if device.type == "cuda" and config.bf16
                else nullcontext())  # fmt: skip
    total = config.total_steps  # `steps`, and past them when a finished run is extended
    end = total if until_step is None else min(total, until_step)
    bar = _progress(config, start, dist.main)
    summary: dict = {"run": str(run), "step": start}
    clock, before_s = time.perf_counter(), float(state.get(layout.TRAIN_SECONDS, 0.0)) if state else 0.0

    def train_s() -> float:
        """Wall seconds in the training loop so far, over every resume (logged; learning curves read it)."""
        return round(before_s + time.perf_counter() - clock, 1)

    def save(step: int) -> None:
        if not dist.main:
            return
        train_state = {"step": step, "order": order.state_dict(), "world_size": dist.world,
                       "batch_size": config.batch_size, "config": dataclasses.asdict(config),
                       "data_fingerprints": fingerprints, layout.TRAINED: trained,
                       layout.TRAIN_SECONDS: train_s()}  # fmt: skip
        ckpt.save_checkpoint(run, step, model, ema, optimizer, schedule, train_state)

    # --- the loop --------------------------------------------------------------------------------------
    for step in range(start, end):
        t0 = time.perf_counter()
        stage_index, stage = stage_at(plan, step)
        loss_cfg = dataclasses.replace(
            mconfig.loss, lambda_text=stage.lambda_text, lambda_vlm=stage.lambda_vlm
        )
        mine = shard_range(config.batch_size, dist.rank, dist.world)  # this process's share of the batch
        samples = global_batch(data, order, config.seed, step, config.batch_size, stage.mix, stage.cot_prob,
                               config.augment_px, config.augment_colour, positions=mine)  # fmt: skip
        sums = torch.zeros(2 * len(TERMS), dtype=torch.float64)
        for a in range(config.grad_accum):
            index = dist.rank * config.grad_accum + a  # this micro-batch's place in the global batch
            micro = shard(samples, a, config.grad_accum)
            groups = model.processor.groups(micro, config.length_groups)
            batches = [{k: v.to(device) for k, v in batch.items()} for _, batch in groups]
            positions = [part for part, _ in groups]
            generator = torch.Generator(device=device).manual_seed(_step_seed(config.seed, step, index))
            sync = net.no_sync() if dist.world > 1 and a < config.grad_accum - 1 else nullcontext()
            with sync, autocast:
                loss, metrics = net(batches, loss_cfg, generator, positions)
                (loss / config.grad_accum).backward()
            for i, term in enumerate(TERMS):
                if term in metrics:
                    sums[2 * i] += metrics[term]
                    sums[2 * i + 1] += 1
        if config.grad_clip:
            torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        schedule.step()
        if ema is not None:
            ema.update(model, step)
        sums = dist.mean_metrics(sums)
        done = step + 1
        values = {t: float(sums[2 * i] / sums[2 * i + 1]) for i, t in enumerate(TERMS) if sums[2 * i + 1] > 0}
        rate = config.batch_size / (time.perf_counter() - t0)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{values['loss']:.4f}", samples_s=f"{rate:.1f}", stage=stage.name)
        if log is not None and (done % config.log_every == 0 or done == total):
            lrs = {f"lr/{g['name']}": g["lr"] for g in optimizer.param_groups}
            log.write({"step": done, "stage": stage.name, "stage_index": stage_index, **values, **lrs,
                       "samples_per_s": rate, layout.TRAIN_SECONDS: train_s()})  # fmt: skip
        val_due = config.val_every and done % config.val_every == 0
        if dist.main and (val_due or done == total):
            val = validate(ema.model if ema is not None else model, data, config.batch_size,
                           config.val_batches, device)  # fmt: skip
            model.train()
            if val:
                log.write({"step": done, "stage": stage.name, **val})
        if (config.save_every and done % config.save_every == 0) or done == total:
            save(done)
        summary = {"run": str(run), "step": done, "metrics": values, "stage": stage.name}
    summary = {"rank": dist.rank, "param_digest": parameter_digest(model), **summary}
    if bar is not None:
        bar.close()
    if log is not None:
        log.close()
    dist.close()
    return summary


def parameter_digest(model) -> str:
    """A hash of every parameter's bytes: equal on all ranks of a DDP run, else a bug."""
    h = hashlib.sha256()
    for name, p in model.named_parameters():
        h.update(name.encode())
        h.update(p.detach().float().cpu().numpy().tobytes())
    return h.hexdigest()[:16]


def _progress(config: TrainConfig, start: int, main: bool):
    if not (config.progress and main):
        return None
    from tqdm import tqdm

    return tqdm(total=config.total_steps, initial=start, desc="train", unit="step", dynamic_ncols=True)


class _Log:
    """RUN/metrics.jsonl (one JSON object per logged step) and TensorBoard scalars; rank 0 only."""

    def __init__(self, run: Path, config: TrainConfig, start: int):
        run.mkdir(parents=True, exist_ok=True)
        self.path = run / METRICS_FILE
        if self.path.exists():  # drop what a killed run logged past its last checkpoint
            lines = [line for line in self.path.read_text().splitlines() if line.strip()]
            records = [_record(line) for line in lines]
            cut = sum(r is None for r in records)
            if cut:
                warnings.warn(
                    f"{self.path}: skipped {cut} line(s) cut short (a kill mid-write); the resume continues",
                    stacklevel=2,
                )
            kept = [
                line for line, r in zip(lines, records, strict=True) if r is not None and r["step"] <= start
            ]
            self.path.write_text("".join(line + "\n" for line in kept))
        self.file = self.path.open("a")
        self.tb = None
        if config.tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(run / "tb"), purge_step=start + 1 if start else None)

    def write(self, record: dict) -> None:
        self.file.write(json.dumps(record) + "\n")
        self.file.flush()
        if self.tb is not None:
            for key, value in record.items():
                if isinstance(value, int | float) and key not in ("step", "stage_index"):
                    self.tb.add_scalar(key, value, record["step"])

    def close(self) -> None:
        self.file.close()
        if self.tb is not None:
            self.tb.close()


def _record(line: str) -> dict | None:
    """A metrics.jsonl line's record, or None for a line a kill cut short (not JSON, or no step)."""
    try:
        record = json.loads(line)
    except json.JSONDecodeError:
        return None
    ok = isinstance(record, dict) and isinstance(record.get("step"), int)
    return record if ok else None


def train_to_end(config: TrainConfig) -> bool:
    """Train the run at `config.out` to `config.steps` (and its `extend_steps`): from scratch, by resuming it,
    or not at all when its last checkpoint already has them (the demo and the ablations rerun this way).
    Whether it trained."""
    last = layout.last_checkpoint(config.out)
    if last is not None and layout.read_train_state(last)["step"] >= config.resolved().total_steps:
        return False
    train(dataclasses.replace(config, resume=last is not None))
    return True


def train_main(config: TrainConfig) -> None:
    """Train, then print the summary as one JSON line (one per process under torchrun)."""
    print(json.dumps(train(config)), flush=True)
