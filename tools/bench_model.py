"""The model's part of `onevla bench`: what an action chunk costs against one backbone forward.

`chunk_vs_backbone` (per preset) = a full action chunk (the backbone once, then the head's N Euler steps on
its cached context) / one backbone forward, on the same prepared batch of one 2-camera manipulation
observation, with torch on one thread and random weights (speed does not depend on their values). The two
are timed alternately and the metric is the median of the per-repetition ratios. The goal (<= 1.3, on the
`small` preset) says the head must stay cheap beside the backbone: pi0 reaches 1.59 on a GPU, GR00T 2.07.
"""

import statistics
import time

import numpy as np

CHUNK_GOAL = {"small": 1.3}  # preset -> goal; other presets are reported without one
WARMUP = 3  # untimed repetitions


def _observation(image_size: int, cameras: tuple[str, ...]):
    from onevla.model.processor import Sample

    rng = np.random.default_rng(0)
    images = {c: rng.integers(0, 256, (image_size, image_size, 3), dtype=np.uint8) for c in cameras}
    return Sample(images=images, instruction="put the carrot on the plate", state=np.zeros(14, np.float32),
                  task="mani")  # fmt: skip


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


def chunk_vs_backbone(preset: str, reps: int) -> tuple[dict, dict]:
    """(metric, raw timings) of one preset."""
    import torch

    from onevla.model import batch as B
    from onevla.model.config import make_config

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        config = make_config(preset, cameras=("third_person", "wrist"))
        head = config.head
        model = untrained_model(config)
        batch = model.processor([_observation(config.vision.image_size, config.cameras)])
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
    finally:
        torch.set_num_threads(threads)
    ratio = float(statistics.median(c / b for c, b in zip(t_chunk, t_backbone, strict=True)))
    goal = CHUNK_GOAL.get(preset)
    metric = {"value": ratio, "goal": goal, "ok": goal is None or ratio <= goal, "unit": "ratio"}
    raw = {"backbone_ms": [1e3 * t for t in t_backbone], "chunk_ms": [1e3 * t for t in t_chunk],
           "tokens": int(batch[B.INPUT_IDS].shape[1]), "denoise_steps": head.num_inference_steps}  # fmt: skip
    return metric, raw


def model_metrics(presets: tuple[str, ...], reps: int) -> tuple[dict, dict]:
    """`chunk_vs_backbone` for each preset (metric names `chunk_vs_backbone` for small, else suffixed)."""
    metrics, raw = {}, {}
    for preset in presets:
        name = "chunk_vs_backbone" if preset == "small" else f"chunk_vs_backbone_{preset}"
        metrics[name], raw[name] = chunk_vs_backbone(preset, reps)
    return metrics, raw
