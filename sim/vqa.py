"""Visual question answering from simulator truth, for the vision-language loss to mix in (every stage of
the curriculum, `train/config.py`): what the two worlds share.

Each world has its question types, functions `(env, rng) -> VQAItem | None` in one registry per world
(`BRIDGE_VQA_TYPES` in bridge/vqa.py, `NAV_VQA_TYPES` in nav/vqa.py), each returning None where its answer
would not be clear. This module holds the item and picks an env's registry by its task type; the worlds'
modules are imported on first use (they import this one for `VQAItem`).
"""

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from onevla.errors import ConfigError, DataError
from onevla.sim import contracts as C


def vqa_types(task_type: str) -> dict[str, Callable]:
    """The question-type registry of the envs of `task_type` (contracts.TASK_MANI or TASK_NAVI)."""
    if task_type == C.TASK_NAVI:
        from onevla.sim.nav.vqa import NAV_VQA_TYPES

        return NAV_VQA_TYPES
    from onevla.sim.bridge.vqa import BRIDGE_VQA_TYPES

    return BRIDGE_VQA_TYPES


@dataclass(frozen=True)
class VQAItem:
    """One question about one frame and its answer from sim truth."""

    question_type: str  # a key of a world's registry (vqa_types)
    question: str  # ends with "?"
    answer: str  # short: "yes"/"no", a colour word, a number with unit ("about 7 cm"), an object name

    def __post_init__(self):
        types = {**vqa_types(C.TASK_MANI), **vqa_types(C.TASK_NAVI)}
        if self.question_type not in types:
            raise DataError(f"unknown VQA question type {self.question_type!r}; types: {', '.join(types)}")
        if not self.question.endswith("?") or not self.answer:
            raise DataError(f"a VQA item needs a question ending in '?' and an answer; got {self!r}")


def questions_for_frame(env, rng: np.random.Generator, n: int | None = None) -> list[VQAItem]:
    """Questions about the env's current frame. `n=None`: one item of every type that applies, in registry
    order; else `n` distinct types drawn with `rng` (fewer where fewer apply). Deterministic given the rng
    state and the sim state. `env` is a OneVLA env (sim/env.py) or a wrapper of one."""
    env = env.unwrapped
    registry = vqa_types(env.task_type)
    names = list(registry)
    if n is not None:
        if not 1 <= n <= len(names):
            raise ConfigError(f"n must be None or in [1, {len(names)}] (the number of VQA types); got {n}")
        names = [names[i] for i in rng.permutation(len(names))]
    items: list[VQAItem] = []
    for name in names:
        item = registry[name](env, rng)
        if item is not None:
            items.append(item)
        if n is not None and len(items) == n:
            break
    return items
