"""Optimiser pieces: AdamW with one parameter group per module, the warm-up + cosine schedule, EMA weights."""

import copy
import math

import torch
from torch import nn

GROUPS = ("language_model", "merger", "vision", "head")  # the per-module learning-rate groups


def module_groups(model) -> dict[str, list[tuple[str, nn.Parameter]]]:
    """Named parameters of a OneVLA model per group. The language model includes its embeddings and the
    (tied) lm_head; the merger is Qwen's patch merger or the CNN tower's projection to the LM width; the head
    group holds the action head and the keypoint head."""
    groups: dict[str, list] = {g: [] for g in GROUPS}
    for name, p in model.named_parameters():  # tied parameters appear once
        if name.startswith(("head.", "keypoint_head.")):
            group = "head"
        elif name.startswith("cnn.proj.") or name.startswith("vlm.model.visual.merger."):
            group = "merger"
        elif name.startswith("cnn.") or name.startswith("vlm.model.visual."):
            group = "vision"
        else:
            group = "language_model"
        groups[group].append((name, p))
    return groups


def make_optimizer(model, rates: dict[str, float], weight_decay: float) -> torch.optim.AdamW:
    """AdamW with a decay and a no-decay group per module (biases, norms and other vectors take no weight
    decay). Group order is fixed, so optimiser state dicts line up across runs."""
    param_groups = []
    for group, named in module_groups(model).items():
        for decay in (True, False):
            params = [p for _, p in named if p.requires_grad and (p.ndim >= 2) == decay]
            if params:
                param_groups.append({"params": params, "lr": rates[group], "name": group,
                                     "weight_decay": weight_decay if decay else 0.0})  # fmt: skip
    return torch.optim.AdamW(param_groups, betas=(0.9, 0.95), eps=1e-8)


def warmup_cosine(warmup: int, total: int, floor: float):
    """Multiplier of each group's rate at a step: linear from 1/warmup to 1 over `warmup` steps, then a
    cosine to `floor` at `total`."""

    def factor(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        progress = min(1.0, (step - warmup) / max(1, total - warmup))
        return floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * progress))

    return factor


class EMA:
    """An exponential moving average of a model's weights, as a second model (evaluation uses it)."""

    def __init__(self, model: nn.Module, decay: float):
        self.decay = decay
        self.model = copy.deepcopy(model).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)

    @torch.no_grad()
    def update(self, model: nn.Module, step: int) -> None:
        """ema = d * ema + (1 - d) * w, with d ramped up as min(decay, (1 + step) / (10 + step)) so the
        average does not remember the random init for thousands of steps."""
        d = min(self.decay, (1 + step) / (10 + step))
        for e, p in zip(self.model.parameters(), model.parameters(), strict=True):
            e.lerp_(p.detach(), 1 - d)
