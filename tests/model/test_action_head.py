"""The flow-matching DiT action head: shapes, config checks, masking, the prepared context, the flow-time
sampler, the loss, seeded sampling, and that it can fit a handful of chunks."""

import dataclasses

import pytest
import torch

from onevla.errors import ConfigError
from onevla.model.action_head import ActionHeadConfig, FlowMatchingActionHead, sample_flow_time

COND_DIM = 32  # backbone hidden size in these tests
COND_LEN = 9  # L, backbone tokens per sample
SMALL = ActionHeadConfig(hidden_size=64, num_layers=2, num_heads=4)


def _head(config: ActionHeadConfig = SMALL, seed: int = 0) -> FlowMatchingActionHead:
    torch.manual_seed(seed)
    return FlowMatchingActionHead(config, COND_DIM)


def _inputs(config: ActionHeadConfig = SMALL, batch: int = 3, seed: int = 1):
    """cond (B, L, C), cond_mask (B, L) with a different amount of right padding per row, state (B, S),
    noisy chunk (B, T, A) and t (B,)."""
    g = torch.Generator().manual_seed(seed)
    cond = torch.randn(batch, COND_LEN, COND_DIM, generator=g)
    lengths = torch.tensor([COND_LEN - 2 * i for i in range(batch)])
    cond_mask = torch.arange(COND_LEN)[None] < lengths[:, None]
    state = torch.randn(batch, config.state_dim, generator=g)
    noisy = torch.randn(batch, config.horizon, config.action_dim, generator=g)
    t = torch.rand(batch, generator=g)
    return cond, cond_mask, state, noisy, t


def _open_gates(head: FlowMatchingActionHead, seed: int = 2) -> None:
    """AdaLN-zero makes every block the identity at init; random modulation weights make each sub-layer
    (and so the cross-attention) act on the output, as after some training."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for module in [*(block.modulation for block in head.blocks), head.final_modulation]:
            module.weight.copy_(0.1 * torch.randn(module.weight.shape, generator=g))
            module.bias.copy_(0.1 * torch.randn(module.bias.shape, generator=g))


@pytest.mark.parametrize("interleave", [False, True])
@pytest.mark.parametrize("use_state_token", [False, True])
def test_velocity_loss_and_sample_have_the_documented_shapes(interleave, use_state_token):
    config = dataclasses.replace(
        SMALL, interleave_self_attention=interleave, use_state_token=use_state_token, num_layers=3
    )
    head = _head(config)
    cond, cond_mask, state, noisy, t = _inputs(config)
    ctx = head.prepare(cond, cond_mask)
    assert head.velocity(noisy, t, ctx, state).shape == (3, config.horizon, config.action_dim)
    weights = torch.ones_like(noisy)
    assert head.loss(noisy, weights, ctx, state).shape == (3,)
    assert head.sample(ctx, state, generator=torch.Generator().manual_seed(0)).shape == noisy.shape
    blocks = head.blocks
    if interleave:  # GR00T N1 layout: cross-attention in even blocks, self-attention in odd ones
        assert [(b.has_self_attention, b.has_cross_attention) for b in blocks] == [
            (False, True),
            (True, False),
            (False, True),
        ]
    else:
        assert all(b.has_self_attention and b.has_cross_attention for b in blocks)


@pytest.mark.parametrize(
    ("field", "value"),
    [("horizon", 0), ("horizon", 17), ("num_heads", 3), ("num_inference_steps", 0), ("hidden_size", 63)],
)
def test_invalid_config_raises_config_error_naming_the_field(field, value):
    with pytest.raises(ConfigError, match=field):
        dataclasses.replace(SMALL, **{field: value})


def test_state_token_without_state_raises_config_error():
    head = _head()
    cond, cond_mask, _, noisy, t = _inputs()
    with pytest.raises(ConfigError, match="use_state_token"):
        head.velocity(noisy, t, head.prepare(cond, cond_mask), None)


def test_padded_cond_positions_do_not_change_velocity_loss_or_gradient():
    head = _head()
    _open_gates(head)
    cond, cond_mask, state, noisy, t = _inputs()
    changed = torch.where(cond_mask[..., None], cond, 100.0 * torch.randn_like(cond))
    assert not torch.equal(changed, cond)

    v = head.velocity(noisy, t, head.prepare(cond, cond_mask), state)
    v_changed = head.velocity(noisy, t, head.prepare(changed, cond_mask), state)
    torch.testing.assert_close(v_changed, v, rtol=0, atol=1e-6)

    actions, weights = noisy.clamp(-1, 1), torch.ones_like(noisy)
    cond.requires_grad_(True)
    loss = head.loss(
        actions, weights, head.prepare(cond, cond_mask), state, generator=torch.Generator().manual_seed(3)
    )
    loss_changed = head.loss(
        actions, weights, head.prepare(changed, cond_mask), state, generator=torch.Generator().manual_seed(3)
    )
    torch.testing.assert_close(loss_changed, loss, rtol=0, atol=1e-6)
    loss.sum().backward()
    grad_norm = cond.grad.norm(dim=-1)  # (B, L)
    assert torch.all(grad_norm[~cond_mask] == 0)
    assert torch.all(grad_norm[cond_mask] > 0)


def test_prepared_context_reused_over_euler_steps_equals_a_fresh_context_per_step():
    head = _head(dataclasses.replace(SMALL, interleave_self_attention=True, num_layers=3))
    _open_gates(head)
    cond, cond_mask, state, noise, _ = _inputs()
    with torch.inference_mode():
        sampled = head.sample(head.prepare(cond, cond_mask), state, noise=noise, num_steps=4)
        x = noise.clone()
        for i in range(4):  # the un-cached reference: forward() prepares the context again every step
            x = x + head(x, torch.full((3,), i / 4), cond, cond_mask, state) / 4
    # The same arithmetic; some CPUs' kernels order the sums differently for the two call shapes (1 ulp seen).
    torch.testing.assert_close(sampled, x, rtol=0, atol=1e-6)


def test_flow_time_sampler_weights_the_noisy_end_with_mean_0_4():
    t = sample_flow_time(200_000, 1.5, 1.0, generator=torch.Generator().manual_seed(0))
    assert t.shape == (200_000,)
    assert t.min() >= 0 and t.max() < 1
    # E[t] = (0.999 - E[Beta(1.5, 1)]) / 0.999 = (0.999 - 0.6) / 0.999 ~ 0.3994; the standard error is 0.0006.
    assert abs(t.mean().item() - 0.3994) < 0.005
    assert (t < 0.5).float().mean() > 0.5  # more draws near the noise (t = 0) than near the data
    again = sample_flow_time(200_000, 1.5, 1.0, generator=torch.Generator().manual_seed(0))
    assert torch.equal(t, again)


def test_all_zero_weights_give_zero_loss_and_finite_gradients():
    head = _head()
    cond, cond_mask, state, noisy, _ = _inputs()
    weights = torch.ones_like(noisy)
    weights[1] = 0.0
    loss = head.loss(noisy, weights, head.prepare(cond, cond_mask), state)
    assert loss[1] == 0 and loss[0] > 0 and loss[2] > 0
    head.zero_grad()
    loss[1].backward()
    grads = [p.grad for p in head.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() and (g == 0).all() for g in grads)


def test_several_noise_draws_give_one_loss_per_sample_from_one_context():
    head = _head()
    cond, cond_mask, state, noisy, _ = _inputs()
    ctx = head.prepare(cond, cond_mask)
    loss = head.loss(noisy, torch.ones_like(noisy), ctx, state, noise_draws=4)
    assert loss.shape == (3,) and torch.isfinite(loss).all()
    loss.mean().backward()
    assert head.cond_proj.weight.grad is not None


def test_velocity_and_loss_run_under_bf16_autocast_with_gradients():
    head = _head()
    cond, cond_mask, state, noisy, _ = _inputs()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        ctx = head.prepare(cond, cond_mask)
        loss = head.loss(noisy, torch.ones_like(noisy), ctx, state, noise_draws=2)
        sampled = head.sample(ctx, state, generator=torch.Generator().manual_seed(0), num_steps=2)
    assert loss.dtype == torch.float32 and torch.isfinite(loss).all()
    assert sampled.dtype == torch.float32 and torch.isfinite(sampled).all()
    loss.mean().backward()
    assert all(torch.isfinite(p.grad).all() for p in head.parameters() if p.grad is not None)


def test_sample_is_reproducible_with_a_seeded_generator_and_differs_with_another_seed():
    head = _head()
    _open_gates(head)
    cond, cond_mask, state, _, _ = _inputs()
    ctx = head.prepare(cond, cond_mask)
    first = head.sample(ctx, state, generator=torch.Generator().manual_seed(7))
    again = head.sample(ctx, state, generator=torch.Generator().manual_seed(7))
    other = head.sample(ctx, state, generator=torch.Generator().manual_seed(8))
    assert torch.equal(first, again)
    assert not torch.allclose(first, other)


def test_head_overfits_four_chunks_and_sampling_reproduces_them():
    torch.manual_seed(0)
    config = dataclasses.replace(SMALL, num_inference_steps=10)
    head = _head(config)
    g = torch.Generator().manual_seed(11)
    cond = torch.randn(4, COND_LEN, COND_DIM, generator=g)
    cond_mask = torch.ones(4, COND_LEN, dtype=torch.bool)
    state = torch.randn(4, config.state_dim, generator=g)
    targets = 2 * torch.rand(4, config.horizon, config.action_dim, generator=g) - 1  # in [-1, 1]
    weights = torch.ones_like(targets)

    def eval_loss() -> float:
        with torch.no_grad():
            ctx = head.prepare(cond, cond_mask)
            gen = torch.Generator().manual_seed(5)
            return head.loss(targets, weights, ctx, state, noise_draws=16, generator=gen).mean().item()

    initial = eval_loss()
    # Measured over 4 seeds: the loss falls 58-65x and the sample error is 0.016-0.019 (bounds: 10x, 0.1).
    optimizer = torch.optim.Adam(head.parameters(), lr=5e-3)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=300)
    train_gen = torch.Generator().manual_seed(6)
    for _ in range(300):
        loss = head.loss(
            targets, weights, head.prepare(cond, cond_mask), state, noise_draws=8, generator=train_gen
        )
        optimizer.zero_grad()
        loss.mean().backward()
        optimizer.step()
        schedule.step()
    final = eval_loss()
    assert final < initial / 10, (initial, final)

    with torch.inference_mode():
        sampled = head.sample(
            head.prepare(cond, cond_mask), state, generator=torch.Generator().manual_seed(9)
        )
    error = (sampled - targets).abs().mean().item()
    assert error < 0.1, error
