"""Validation on held-out episodes: loss terms, and open-loop action error per task.

The same val items every time (spread evenly over each kind's val items, no augmentation), so numbers from
different steps compare. Open-loop error compares `sample_actions` (seeded noise) with the recorded label
chunk over the steps inside the episode:
- manipulation: mean |predicted - label| over the six end-effector deltas, in env units (m and rad as they
  come; the model's normaliser is undone), and the share of steps whose gripper command has the label's sign;
- navigation: command accuracy (argmax over the four command dims) and STOP recall (of the label's STOP
  steps, the share predicted STOP).
`action_blind` is the action loss of the same samples and flow noise with every image zeroed: its gap to
`action` is how much the actions depend on the images (near zero: the model ignores them, as a blind policy).
Every action metric sees the prompt a policy acts on by default, without the chain of thought: the CoT names
where the objects are, so with it in the prompt `action_blind` could read their positions from the text.
`text` is the chain of thought's next-token loss on the same samples with their CoT.
"""

import dataclasses

import numpy as np
import torch

from onevla.sim import contracts as C
from onevla.train.order import KINDS

VAL_SEED = 12345  # flow noise of validation, fixed so that steps compare


def val_samples(data, kind: str, n: int) -> list:
    size = data.size("val", kind)
    items = sorted(set(np.linspace(0, size - 1, min(n, size)).round().astype(int).tolist()))
    rng = np.random.default_rng(VAL_SEED)  # unused without augmentation, required by the signature
    return [data.sample("val", kind, i, rng, with_text=True) for i in items]


@torch.no_grad()
def validate(model, data, batch_size: int, batches: int, device) -> dict[str, float]:
    """Validation metrics, keys `val/<kind>/<metric>`; kinds without val items are left out."""
    layout = model.config.layout
    out: dict[str, float] = {}
    model.eval()
    for kind in KINDS:
        if data.size("val", kind) == 0:
            continue
        samples = val_samples(data, kind, batch_size * batches)
        sums: dict[str, list[float]] = {}
        generator = torch.Generator(device=device).manual_seed(VAL_SEED)
        blind_generator = torch.Generator(device=device).manual_seed(VAL_SEED)  # the same noise, no images
        text_generator = torch.Generator(device=device).manual_seed(VAL_SEED)
        for start in range(0, len(samples), batch_size):
            chunk = samples[start : start + batch_size]  # with their chains of thought
            plain = [dataclasses.replace(s, text=None) for s in chunk]  # as the policy acts: no CoT
            batch = {k: v.to(device) for k, v in model.processor(plain).items()}
            _, metrics = model.compute_loss(batch, generator=generator)
            for key, value in metrics.items():
                sums.setdefault(key, []).append(value)
            if kind == "vqa":
                continue
            if any(s.text for s in chunk):
                texted = {k: v.to(device) for k, v in model.processor(chunk).items()}
                _, text_metrics = model.compute_loss(texted, generator=text_generator)
                sums.setdefault("loss/text", []).append(text_metrics["loss/text"])
            blind = model.processor([s.blanked() for s in plain])
            _, blind_metrics = model.compute_loss({k: v.to(device) for k, v in blind.items()},
                                                  generator=blind_generator)  # fmt: skip
            sums.setdefault("action_blind", []).append(blind_metrics["loss/action"])
            pred = model.sample_actions(plain, seed=VAL_SEED + start)  # (B, T, A) env units
            label = np.stack([s.actions for s in chunk])
            mask = np.stack([s.chunk_mask for s in chunk]).astype(bool)  # (B, T)
            if kind == C.TASK_MANI:
                deltas = list(layout.delta_dims)
                err = np.abs(pred[..., deltas] - label[..., deltas]).mean(-1)
                sums.setdefault("l1_delta", []).append(float(err[mask].mean()))
                g = layout.gripper_dim
                agree = np.sign(pred[..., g]) == np.sign(label[..., g])
                sums.setdefault("gripper_sign_acc", []).append(float(agree[mask].mean()))
            else:
                nav = list(layout.nav_dims)
                p_cmd, l_cmd = pred[..., nav].argmax(-1), label[..., nav].argmax(-1)
                sums.setdefault("command_acc", []).append(float((p_cmd == l_cmd)[mask].mean()))
                stop = nav.index(layout.stop_dim)
                is_stop = (l_cmd == stop) & mask
                if is_stop.any():
                    sums.setdefault("stop_recall", []).append(float((p_cmd[is_stop] == stop).mean()))
        for key, values in sums.items():
            out[f"val/{kind}/{key.removeprefix('loss/') if key != 'loss' else 'loss'}"] = float(
                np.mean(values)
            )
    return out
