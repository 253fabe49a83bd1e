"""Length-grouped batches: a mixed batch split into groups padded to their own length gives the loss, the
metrics and the gradients of the one padded batch (the random draws handed out by sample position), and
the partition minimises the padded tokens."""

import dataclasses

import numpy as np
import pytest
import torch
from model_helpers import mani_sample, nav_sample, tiny_model, vqa_sample

from onevla.model import batch as B
from onevla.model.processor import partition_by_length

COT = "the carrot is left of the plate; reach it, grasp, lift, move right, release"


def _keypoints(sample, seed: int):
    return dataclasses.replace(
        sample, keypoints=np.random.default_rng(seed).uniform(-0.8, 0.8, 6).astype(np.float32)
    )


def _mixed() -> list:
    """Every kind of training sample, long and short ones interleaved."""
    return [
        nav_sample(0, history=6),
        _keypoints(mani_sample(1), 1),
        vqa_sample(2),
        nav_sample(3, history=1),
        mani_sample(4, text=COT),
        _keypoints(mani_sample(5), 5),
        nav_sample(6, history=4),
        vqa_sample(7),
    ]


def _loss_and_grads(model, batch, positions=None):
    model.zero_grad(set_to_none=True)
    loss, metrics = model.compute_loss(batch, generator=torch.Generator().manual_seed(3), positions=positions)
    loss.backward()
    grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    return loss.detach(), metrics, grads


@pytest.mark.parametrize("max_groups", [2, 3])
def test_grouped_batches_give_the_one_batchs_loss_metrics_and_gradients(max_groups):
    torch.set_num_threads(1)
    model = tiny_model(0, loss={"lambda_keypoints": 0.5, "state_dropout": 0.3, "noise_draws": 2}).train()
    samples = _mixed()
    whole = model.processor(samples)
    groups = model.processor.groups(samples, max_groups, min_size=2)
    assert len(groups) == max_groups
    assert sorted(i for part, _ in groups for i in part) == list(range(len(samples)))
    padded = sum(b[B.INPUT_IDS].numel() for _, b in groups)
    assert padded < whole[B.INPUT_IDS].numel()  # fewer tokens computed than in the one padded batch
    loss, metrics, grads = _loss_and_grads(model, whole)
    g_loss, g_metrics, g_grads = _loss_and_grads(model, [b for _, b in groups], [p for p, _ in groups])
    assert {"loss/text", "loss/vlm", "loss/action", "loss/keypoints", "loss/action/navi"} <= set(metrics)
    assert metrics.keys() == g_metrics.keys()
    for key, value in metrics.items():
        assert g_metrics[key] == pytest.approx(value, rel=1e-4, abs=1e-6), key
    torch.testing.assert_close(g_loss, loss, rtol=1e-5, atol=1e-6)
    assert grads.keys() == g_grads.keys()
    for name, grad in grads.items():
        torch.testing.assert_close(g_grads[name], grad, rtol=1e-3, atol=1e-5, msg=name)


def test_the_draws_follow_the_samples_not_their_group():
    """Reordering the groups (and so the order the model meets the samples in) changes nothing."""
    torch.set_num_threads(1)
    model = tiny_model(1).train()
    groups = model.processor.groups(_mixed(), 3, min_size=2)
    forward, _, _ = _loss_and_grads(model, [b for _, b in groups], [p for p, _ in groups])
    backward, _, _ = _loss_and_grads(model, [b for _, b in groups[::-1]], [p for p, _ in groups[::-1]])
    torch.testing.assert_close(forward, backward, rtol=1e-5, atol=1e-6)


def test_one_group_is_the_whole_batch_itself():
    torch.set_num_threads(1)
    model = tiny_model(0)
    samples = [mani_sample(i) for i in range(4)]
    (positions, batch), = model.processor.groups(samples, 3, min_size=4)  # fmt: skip
    assert positions == [0, 1, 2, 3]
    assert all(torch.equal(batch[k], v) for k, v in model.processor(samples).items())


def test_partition_minimises_padded_tokens_and_group_costs_within_its_bounds():
    lengths = [72] * 13 + [183] * 10 + [300] * 9
    parts = partition_by_length(lengths, 3, 4)
    assert [sorted({lengths[i] for i in p}) for p in parts] == [[72], [183], [300]]
    assert partition_by_length(lengths, 1, 4) == [list(range(32))]
    assert partition_by_length([5, 1, 3, 2, 9, 9, 1, 1], 2, 2) == [[1, 6, 7, 3, 2], [0, 4, 5]]  # cost 15 + 27
    assert partition_by_length([7, 7, 7], 3, 4) == [[0, 1, 2]]  # too few samples for two groups of 4
    close = [72] * 8 + [74] * 8  # a split saves 16 padded tokens: worth it only if a group costs less
    assert len(partition_by_length(close, 2, 4)) == 2
    assert len(partition_by_length(close, 2, 4, overhead=16)) == 1  # a tie: the fewest groups
    rng = np.random.default_rng(0)
    for _ in range(20):  # never worse than one group, never a group below min_size
        lengths = rng.integers(50, 300, int(rng.integers(8, 40))).tolist()
        parts = partition_by_length(lengths, 3, 4)
        assert all(len(p) >= 4 for p in parts)
        assert sorted(i for p in parts for i in p) == list(range(len(lengths)))
        assert sum(len(p) * max(lengths[i] for i in p) for p in parts) <= len(lengths) * max(lengths)
