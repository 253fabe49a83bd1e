"""The model's part of `onevla bench`: what an action chunk costs, and what a training sample computes.

`chunk_vs_backbone` (per preset) = a full action chunk (the backbone once, then the head's N Euler steps on
its cached context) / one backbone forward, on the same prepared batch of one 2-camera manipulation
observation, with torch on one thread and random weights (speed does not depend on their values). The two
are timed alternately and the metric is the median of the per-repetition ratios. The goal (<= 1.3, on the
`small` preset) says the head must stay cheap beside the backbone: pi0 reaches 1.59 on a GPU, GR00T 2.07.

`cached_speedup` (per preset; goal >= 6 on `small`) = the time of one action chunk with the backbone rerun
before every one of the N denoising steps (`recomputed_chunk`: what a policy without the cached context
would pay) / the time of the chunk as the model predicts it (`cached_chunk`: `model.encode` once, the head's
`prepare` once, `head.sample`'s N steps on that context). Same batch as `chunk_vs_backbone`, one thread,
timed alternately, the median of the per-repetition ratios. Both integrate the same noise (drawn from a
generator seeded the same before each) with the same batched time conditioning, so they differ only in how
often the backbone runs; their chunks must agree within `CHUNK_TOLERANCE` at every repetition (else a
`ChunkMismatch`), which is also what shows that reusing the hidden states changes nothing.

`flops_per_sample` (presets `tiny`, `small`): the FLOPs of one training sample's forward and backward of the
trainer's loss (`TrainConfig.model_config` of onevla.train.config: its noise draws, keypoint loss and loss
weights), counted by `onevla.tools.flops.count` (FlopCounterMode) on a batch of one, per kind of sample: a
manipulation frame (the preset's camera, its keypoints and action chunk), a navigation frame with the full
history (`max_history_frames` earlier frames) and a VQA row (question and answer, no action). With their
token counts, they are a record (goal None), not a verdict: they say where a training step's work goes.
"""

import statistics
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch

from onevla.sim import contracts as C

CHUNK_GOAL = {"small": 1.3}  # preset -> goal; other presets are reported without one
CACHED_GOAL = {"small": 6.0}  # preset -> goal of cached_speedup (value >= goal is ok)
CHUNK_TOLERANCE = 1e-5  # max |recomputed - cached| of a chunk's (normalised) actions
WARMUP = 3  # untimed repetitions
NOISE_SEED = 0  # the flow noise of both chunks of cached_speedup
# What the FLOP samples say: a Bridge instruction, an R2R-style one, a VQA question and its answer.
MANI_INSTRUCTION = "put the carrot on the plate"
NAV_INSTRUCTION = ("Walk out of the bedroom and turn left. Go down the hallway past the sofa and stop in "
                   "front of the kitchen table.")  # fmt: skip
VQA_QUESTION, VQA_ANSWER = "Is the carrot to the left of the plate?", "yes"


@contextmanager
def torch_threads(n: int):
    """torch on `n` thread(s) inside the block, its thread count restored after (the bench times one
    thread, as `train_samples_per_s` does, so timings do not depend on the machine's core count)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def _observation(image_size: int, cameras: tuple[str, ...]):
    from onevla.model.processor import Sample

    rng = np.random.default_rng(0)
    images = {c: rng.integers(0, 256, (image_size, image_size, 3), dtype=np.uint8) for c in cameras}
    return Sample(images=images, instruction="put the carrot on the plate", state=np.zeros(14, np.float32),
                  task=C.TASK_MANI)  # fmt: skip


def untrained_model(config):
    """A OneVLA of `config` with seeded random weights and a plausible normaliser (deltas of +-2 cm or
    rad per step, unit state): what timing needs, since speed does not depend on the values."""
    import torch

    from onevla.model.modeling import OneVLA
    from onevla.model.normalizer import Normalizer
    from onevla.model.processor import OneVLAProcessor

    head = config.head
    bound = 0.02 * np.ones(head.action_dim)
    normalizer = Normalizer(-bound, bound, config.layout.delta_dims, np.zeros(head.state_dim),
                            np.ones(head.state_dim))  # fmt: skip
    torch.manual_seed(0)
    return OneVLA(config, OneVLAProcessor(config, normalizer)).eval()


def _preset_model(preset: str):
    """(config, untrained model, the batch of one two-camera observation) of `preset`."""
    from onevla.model.config import make_config

    config = make_config(preset, cameras=("third_person", "wrist"))
    model = untrained_model(config)
    return config, model, model.processor([_observation(config.vision.image_size, config.mani_cameras)])


def chunk_vs_backbone(preset: str, reps: int) -> tuple[dict, dict]:
    """(metric, raw timings) of one preset."""
    from onevla.model import batch as B

    with torch_threads(1):
        config, model, batch = _preset_model(preset)
        head = config.head
        mask = batch[B.ATTENTION_MASK].bool()

        def backbone() -> float:
            t0 = time.perf_counter()
            model.encode(batch)
            return time.perf_counter() - t0

        def chunk() -> float:
            t0 = time.perf_counter()
            hidden, _ = model.encode(batch)
            model.head.sample(model.head.prepare(hidden, mask), batch[B.STATE])
            return time.perf_counter() - t0

        t_backbone, t_chunk = [], []
        with torch.inference_mode():
            for i in range(WARMUP + reps):
                if i % 2 == 0:  # alternate which goes first, so drifting machine load hits both alike
                    b, c = backbone(), chunk()
                else:
                    c, b = chunk(), backbone()
                if i >= WARMUP:
                    t_backbone.append(b)
                    t_chunk.append(c)
    ratio = float(statistics.median(c / b for c, b in zip(t_chunk, t_backbone, strict=True)))
    goal = CHUNK_GOAL.get(preset)
    metric = {"value": ratio, "goal": goal, "ok": goal is None or ratio <= goal, "unit": "ratio"}
    raw = {"backbone_ms": [1e3 * t for t in t_backbone], "chunk_ms": [1e3 * t for t in t_chunk],
           "tokens": int(batch[B.INPUT_IDS].shape[1]), "denoise_steps": head.num_inference_steps}  # fmt: skip
    return metric, raw


class ChunkMismatch(RuntimeError):
    """The chunk with the backbone recomputed at every step is not the cached one."""


def cached_chunk(model, batch: dict, noise):
    """(B, T, A) normalised chunk as the model predicts it: the backbone once, `head.sample` on its
    context."""
    from onevla.model import batch as B

    hidden, _ = model.encode(batch)
    ctx = model.head.prepare(hidden, batch[B.ATTENTION_MASK].bool())
    state = batch[B.STATE] if model.config.head.use_state_token else None
    return model.head.sample(ctx, state, noise=noise)


def recomputed_chunk(model, batch: dict, noise):
    """The same chunk with the backbone (and the head's `prepare`) rerun before every Euler step: `sample`'s
    loop (x += v(x, i / N) / N from the given noise, the time conditioning of all N steps in one batched
    call), each velocity on a context made afresh from a new `model.encode(batch)`."""
    from onevla.model import batch as B

    head = model.head
    n = head.config.num_inference_steps
    mask = batch[B.ATTENTION_MASK].bool()
    state = batch[B.STATE] if model.config.head.use_state_token else None
    x = noise.float()
    b = x.shape[0]
    times = (torch.arange(n, dtype=torch.float32, device=x.device) / n).repeat_interleave(b)
    t_code, block_mods, final_mod = head.time_conditioning(times)
    for i in range(n):
        hidden, _ = model.encode(batch)
        ctx = head.prepare(hidden, mask)
        step = slice(i * b, (i + 1) * b)
        conditioning = (t_code[step], [m[step] for m in block_mods], final_mod[step])
        x = x + head.velocity(x, i / n, ctx, state, conditioning).float() / n
    return x


def cached_speedup(preset: str, reps: int) -> tuple[dict, dict]:
    """(metric, raw timings) of one preset: recomputed-backbone chunk time / cached chunk time."""
    from onevla.model import batch as B

    with torch_threads(1):
        config, model, batch = _preset_model(preset)
        head = config.head
        shape = (batch[B.INPUT_IDS].shape[0], head.horizon, head.action_dim)

        def noise():
            return torch.randn(shape, generator=torch.Generator().manual_seed(NOISE_SEED))

        def timed(chunk) -> tuple[float, torch.Tensor]:
            eps = noise()  # seeded before each: both chunks start from the same noise
            t0 = time.perf_counter()
            out = chunk(model, batch, eps)
            return time.perf_counter() - t0, out

        t_cached, t_recomputed, worst = [], [], 0.0
        with torch.inference_mode():
            for i in range(WARMUP + reps):
                if i % 2 == 0:  # alternate which goes first
                    (c, x_c), (r, x_r) = timed(cached_chunk), timed(recomputed_chunk)
                else:
                    (r, x_r), (c, x_c) = timed(recomputed_chunk), timed(cached_chunk)
                diff = float((x_c - x_r).abs().max()) if x_c.shape == x_r.shape else float("inf")
                if not diff <= CHUNK_TOLERANCE:  # NaN fails too
                    raise ChunkMismatch(
                        f"{preset}: the chunk with the backbone recomputed at every step differs from the "
                        f"cached one by {diff:.3g} (max |difference|; tolerance {CHUNK_TOLERANCE:g})"
                    )
                worst = max(worst, diff)
                if i >= WARMUP:
                    t_cached.append(c)
                    t_recomputed.append(r)
    ratio = float(statistics.median(r / c for r, c in zip(t_recomputed, t_cached, strict=True)))
    goal = CACHED_GOAL.get(preset)
    metric = {"value": ratio, "goal": goal, "ok": goal is None or ratio >= goal, "unit": "ratio",
              "direction": ">="}  # fmt: skip
    raw = {"cached_ms": [1e3 * t for t in t_cached], "recomputed_ms": [1e3 * t for t in t_recomputed],
           "max_abs_difference": worst, "denoise_steps": head.num_inference_steps,
           "tokens": int(batch[B.INPUT_IDS].shape[1])}  # fmt: skip
    return metric, raw


def flop_samples(config) -> dict:
    """kind -> one training `Sample` of that kind for a model of `config` (random pixels)."""
    from onevla.model.processor import Sample

    rng = np.random.default_rng(0)
    size, history = config.vision.image_size, config.vision.history_image_size

    def image(side: int) -> np.ndarray:
        return rng.integers(0, 256, (side, side, 3), dtype=np.uint8)

    head = config.head
    actions = np.zeros((head.horizon, head.action_dim), np.float32)
    state = np.zeros(head.state_dim, np.float32)
    keypoints = np.zeros(config.keypoint_dim, np.float32) if config.keypoint_dim else None
    return {
        C.TASK_MANI: Sample(images={c: image(size) for c in config.mani_cameras},
                            instruction=MANI_INSTRUCTION, state=state, task=C.TASK_MANI, actions=actions,
                            keypoints=keypoints),
        C.TASK_NAVI: Sample(images={c: image(size) for c in config.nav_cameras}, instruction=NAV_INSTRUCTION,
                            state=state, task=C.TASK_NAVI, actions=actions,
                            history=[image(history) for _ in range(config.max_history_frames)]),
        "vqa": Sample(images={c: image(size) for c in config.mani_cameras}, instruction=MANI_INSTRUCTION,
                      state=state, task=C.TASK_MANI, question=VQA_QUESTION, answer=VQA_ANSWER),
    }  # fmt: skip


def trainer_config(preset: str):
    """The resolved `TrainConfig` of `onevla train --preset PRESET` (its recipe's defaults)."""
    from onevla.train.config import TrainConfig

    unused = Path(tempfile.gettempdir()) / "onevla-bench-no-run"  # TrainConfig checks its out; none is made
    return TrainConfig(preset=preset, out=str(unused)).resolved()


def trainer_model_config(preset: str):
    """The OneVLA config `onevla train --preset PRESET` builds (the preset's cameras and sizes, and the
    training recipe's loss: noise draws, keypoint loss)."""
    return trainer_config(preset).model_config()


def flops_per_sample(preset: str) -> dict[str, dict]:
    """kind -> {"flops", "tokens", "matmul_share", "by_op"} of one training sample's forward + backward."""
    from onevla.model import batch as B
    from onevla.tools.flops import count

    config = trainer_model_config(preset)
    with torch_threads(1):  # as the timed parts: counting does not depend on it, only its cost does
        model = untrained_model(config).train()
        out = {}
        for kind, sample in flop_samples(config).items():
            batch = model.processor([sample])

            def step(batch=batch):
                loss, _ = model(batch, config.loss, torch.Generator().manual_seed(0))
                loss.backward()

            report = count(step)
            model.zero_grad(set_to_none=True)
            out[kind] = {"flops": report.total, "tokens": int(batch[B.INPUT_IDS].shape[1]),
                         "matmul_share": report.matmul_share, "by_op": report.by_op}  # fmt: skip
    return out


def flops_metrics(presets: tuple[str, ...]) -> tuple[dict, dict]:
    """`train_gflop_<kind>_<preset>` [GFLOP per sample] and `tokens_<kind>_<preset>` for each preset."""
    metrics, raw = {}, {}
    for preset in presets:
        raw[preset] = flops_per_sample(preset)
        for kind, r in raw[preset].items():
            metrics[f"train_gflop_{kind}_{preset}"] = {"value": r["flops"] / 1e9, "goal": None, "ok": True,
                                                       "unit": "GFLOP"}  # fmt: skip
            metrics[f"tokens_{kind}_{preset}"] = {"value": r["tokens"], "goal": None, "ok": True,
                                                  "unit": "tokens"}  # fmt: skip
    return metrics, raw


def model_metrics(presets: tuple[str, ...], reps: int) -> tuple[dict, dict]:
    """`chunk_vs_backbone` and `cached_speedup` for each preset (names unsuffixed for small, else suffixed
    with the preset)."""
    metrics, raw = {}, {}
    for preset in presets:
        suffix = "" if preset == "small" else f"_{preset}"
        for name, measure in (("chunk_vs_backbone", chunk_vs_backbone), ("cached_speedup", cached_speedup)):
            metrics[name + suffix], raw[name + suffix] = measure(preset, reps)
    return metrics, raw
