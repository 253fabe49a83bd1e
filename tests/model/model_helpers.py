"""Helpers for the model tests: tiny configs, a normaliser from hand-made stats, samples of each kind."""

import numpy as np
import torch

from onevla.model.config import make_config
from onevla.model.normalizer import Normalizer
from onevla.model.processor import OneVLAProcessor, Sample

STATE_DIM, ACTION_DIM, HORIZON = 14, 11, 5
# A head this small keeps the tests quick; the tiny preset's own head is checked in test_model_config.
TEST_HEAD = {"hidden_size": 64, "num_layers": 2, "num_heads": 4}


def hand_stats() -> tuple[dict, dict]:
    """Action and state stats as `meta/stats.json` holds them (per-dim lists)."""
    q01 = [0.0] * 4 + [-0.02] * 3 + [-0.1] * 3 + [-1.0]
    q99 = [1.0] * 4 + [0.02] * 3 + [0.1] * 3 + [1.0]
    action = {"q01": q01, "q99": q99, "mean": [0.0] * ACTION_DIM, "std": [0.5] * ACTION_DIM, "count": [100]}
    state = {"q01": [0.0] * STATE_DIM, "q99": [1.0] * STATE_DIM, "mean": [0.1] * STATE_DIM,
             "std": [0.2] * STATE_DIM, "count": [100]}  # fmt: skip
    return action, state


def tiny_config(**overrides):
    return make_config("tiny", head={**TEST_HEAD, **overrides.pop("head", {})}, **overrides)


def normalizer_for(config) -> Normalizer:
    action, state = hand_stats()
    layout = config.layout
    pairs = [("mani", action, state)]
    return Normalizer.from_stats(pairs, layout.delta_dims, layout.nav_dims, layout.mani_dims)


def make_processor(config) -> OneVLAProcessor:
    return OneVLAProcessor(config, normalizer_for(config))


def image(seed: int, size: int = 112) -> np.ndarray:
    """A grey frame with mild noise and one coloured square whose place and colour depend on `seed`, so
    two seeds differ the way scenes do (an object elsewhere), not only in texture."""
    rng = np.random.default_rng(seed)
    frame = rng.integers(100, 140, (size, size, 3)).astype(np.uint8)
    side = size // 4
    y, x = rng.integers(0, size - side, 2)
    frame[y : y + side, x : x + side] = rng.integers(0, 256, 3)
    return frame


def mani_sample(seed: int = 0, text: str | None = None, cameras=("third_person",)) -> Sample:
    rng = np.random.default_rng(seed)
    actions = np.zeros((HORIZON, ACTION_DIM), np.float32)
    actions[:, 4:10] = rng.uniform(-0.02, 0.02, (HORIZON, 6))
    actions[:, 10] = rng.choice([-1.0, 1.0])
    return Sample(
        images={c: image(seed + i) for i, c in enumerate(cameras)},
        instruction="put the carrot on the plate",
        state=rng.uniform(0, 1, STATE_DIM).astype(np.float32),
        task="mani",
        text=text,
        actions=actions,
    )


def nav_sample(seed: int = 0, history: int = 3) -> Sample:
    rng = np.random.default_rng(seed)
    actions = np.zeros((HORIZON, ACTION_DIM), np.float32)
    actions[np.arange(HORIZON), rng.integers(0, 4, HORIZON)] = 1.0
    return Sample(
        images={"ego": image(100 + seed)},
        instruction="walk past the sofa and stop at the kitchen door",
        state=np.zeros(STATE_DIM, np.float32),
        task="navi",
        history=[image(200 + seed + i, 64) for i in range(history)],
        actions=actions,
    )


def vqa_sample(seed: int = 0) -> Sample:
    return Sample(
        images={"third_person": image(300 + seed)},
        instruction="put the carrot on the plate",
        state=np.zeros(STATE_DIM, np.float32),
        task="mani",
        question="What colour is the plate?",
        answer="white",
    )


def tiny_model(seed: int = 0, **overrides):
    """A tiny OneVLA (test-sized head) with random weights from `seed`."""
    from onevla.model.modeling import OneVLA

    config = tiny_config(**overrides)
    torch.manual_seed(seed)
    return OneVLA(config, make_processor(config))
