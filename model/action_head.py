"""The unified flow-matching DiT action head, after GR00T N1's action head.

One head predicts 11-dim unified action chunks (B, T, 11) for navigation and manipulation alike: a small
diffusion transformer (DiT) over T noisy action tokens (plus an optional state token), conditioned on the flow
time t through AdaLN and on the backbone's last hidden states through cross-attention.

Flow matching as in GR00T N1 (Bjorck et al. 2025, sec. 2.2):
    x_t = (1 - t) eps + t a,   target velocity v = a - eps,   t = (0.999 - s) / 0.999,  s ~ Beta(1.5, 1),
so t = 0 is pure noise and the sampler weights the noisy end. Inference integrates with Euler from t = 0 to 1
in N steps, x += v(x, i / N) / N.

The backbone runs once per chunk and only the head runs N times, so the head has two verbs for inference:
`prepare(cond, cond_mask)` computes what does not depend on t or the noisy chunk (the projected condition and
every block's cross-attention keys and values) and `velocity(noisy, t, ctx, state)` reuses it. `loss` and
`sample` are built on these two.

Followed from GR00T N1: the action encoder (W1 on the noisy chunk, concatenated with a sinusoidal code of the
scaled timestep, W2 -> SiLU -> W3), learned position embeddings, an MLP state encoder giving one token
prepended to the action tokens, AdaLN with a final AdaLN before the output, a non-causal transformer, the
interleaved layout (even blocks cross-attention, odd blocks self-attention) as an option, noise_s = 0.999, and
the masked-MSE loss on the velocity.

Chosen where the paper is silent or where we deviate:
- AdaLN-zero as in DiT (Peebles & Xie 2023): each sub-layer gets shift, scale and a gate from the timestep
  embedding, all initialised to zero, so every block starts as the identity. GR00T's AdaLN has no gates.
- The default block is self-attention + cross-attention + MLP (as PixArt-alpha); GR00T's interleaved
  layout is `interleave_self_attention=True`.
- The timestep is scaled by `timestep_scale` (1000) but not rounded to GR00T's 1000 integer buckets: the
  code stays a smooth function of t.
- GR00T's t can reach -0.001 (when s > 0.999); we clamp s to [1e-6, 0.999], so t lies in [0, 1).
- The backbone states go through a LayerNorm (GR00T's `vlln`) and one linear projection to the head width;
  GR00T's extra self-attention over the backbone features and its learned "future tokens" are left out.
- The MLPs inside the DiT blocks use tanh-GELU (as DiT and GR00T); the encoders and decoder use SiLU.
- Per-sample loss: sum(w (v_pred - v)^2) / max(sum(w), 1e-8) over (T, A), so a sample whose weights are all
  zero contributes exactly 0; with K noise draws per sample, the K losses are averaged.
- Every cond_mask row needs at least one real token (a row of padding alone gives NaN attention).
"""

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from onevla.errors import ConfigError
from onevla.model.config import ActionHeadConfig

NOISE_S = 0.999  # GR00T N1's noise_s: t = (NOISE_S - s) / NOISE_S, s ~ Beta
_MIN_BETA_SAMPLE = 1e-6  # keeps t = (NOISE_S - s) / NOISE_S strictly below 1 in float32
_MIN_WEIGHT_SUM = 1e-8  # denominator floor of the weighted MSE: all-zero weights give a loss of 0, not NaN


def sample_flow_time(
    batch_size: int,
    alpha: float = 1.5,
    beta: float = 1.0,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Training flow times t = (0.999 - s) / 0.999, s ~ Beta(alpha, beta), in [0, 1); float32 (batch_size,).

    With Beta(1.5, 1) the mean of t is 1 - 0.6 / 0.999 ~ 0.4: most draws lie at the noisy end (t near 0).
    Drawn from `generator` when given (on the generator's device), so a seeded call is reproducible.
    """
    draw_device = generator.device if generator is not None else device
    concentration = torch.tensor([alpha, beta], dtype=torch.float32, device=draw_device)
    # torch.distributions.Beta.sample takes no generator, so Beta = X / (X + Y) with X ~ Gamma(alpha) and
    # Y ~ Gamma(beta), drawn by torch._standard_gamma (the sampler behind torch.distributions.Gamma).
    gammas = torch._standard_gamma(concentration.expand(batch_size, 2).contiguous(), generator=generator)
    s = (gammas[:, 0] / (gammas[:, 0] + gammas[:, 1])).clamp(_MIN_BETA_SAMPLE, NOISE_S)
    return ((NOISE_S - s) / NOISE_S).to(device)


def sinusoidal_code(x: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal code (..., dim) of x (...,): [sin(x f_k), cos(x f_k)], f_k = 10000^(-k / (dim / 2)).

    The transformer position code GR00T uses for its action encoder; computed in float32.
    """
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=x.device) / half)
    angles = x.float()[..., None] * freqs
    return torch.cat([torch.sin(angles), torch.cos(angles)], dim=-1)


def _mlp(in_dim: int, hidden_dim: int, out_dim: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_dim, hidden_dim), nn.SiLU(), nn.Linear(hidden_dim, out_dim))


def _modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale) + shift


def _split_heads(x: torch.Tensor, num_heads: int) -> torch.Tensor:
    """(B, N, H) -> (B, heads, N, H / heads)."""
    b, n, h = x.shape
    return x.view(b, n, num_heads, h // num_heads).transpose(1, 2)


def _merge_heads(x: torch.Tensor) -> torch.Tensor:
    """(B, heads, N, d) -> (B, N, heads * d)."""
    b, heads, n, d = x.shape
    return x.transpose(1, 2).reshape(b, n, heads * d)


@dataclass(frozen=True)
class HeadContext:
    """What the head needs of one backbone pass, computed once per chunk by `FlowMatchingActionHead.prepare`
    and reused by every Euler step (and every noise draw in training)."""

    # Per DiT block: cross-attention keys and values, each (B, heads, L, H / heads); None for a block without
    # cross-attention.
    cross_kv: tuple[tuple[torch.Tensor, torch.Tensor] | None, ...]
    attn_mask: torch.Tensor  # (B, 1, 1, L) bool, True = real backbone token (may be attended to)

    @property
    def batch_size(self) -> int:
        return self.attn_mask.shape[0]

    @property
    def device(self) -> torch.device:
        return self.attn_mask.device

    def repeat_interleave(self, repeats: int) -> "HeadContext":
        """Each sample's context `repeats` times in a row, (B, ...) -> (B * repeats, ...): K noise draws per
        sample in one batched pass without rerunning the backbone (gradients flow back to the one pass)."""
        cross_kv = tuple(
            None if kv is None else (kv[0].repeat_interleave(repeats, 0), kv[1].repeat_interleave(repeats, 0))
            for kv in self.cross_kv
        )
        return HeadContext(cross_kv=cross_kv, attn_mask=self.attn_mask.repeat_interleave(repeats, 0))


class _DiTBlock(nn.Module):
    """One DiT block with AdaLN-zero: [self-attention] [cross-attention] MLP, each sub-layer as
    x += gate * sublayer(LayerNorm(x) * (1 + scale) + shift), with (shift, scale, gate) from the timestep."""

    def __init__(
        self, hidden: int, num_heads: int, mlp_ratio: float, self_attention: bool, cross_attention: bool
    ):
        super().__init__()
        self.num_heads = num_heads
        self.has_self_attention = self_attention
        self.has_cross_attention = cross_attention
        self.norm = nn.LayerNorm(hidden, elementwise_affine=False, eps=1e-6)  # no parameters: one serves all
        num_sublayers = int(self_attention) + int(cross_attention) + 1
        # AdaLN-zero (DiT): zero init makes the block the identity at the start of training.
        self.modulation = nn.Linear(hidden, 3 * num_sublayers * hidden)
        nn.init.zeros_(self.modulation.weight)
        nn.init.zeros_(self.modulation.bias)
        if self_attention:
            self.self_qkv = nn.Linear(hidden, 3 * hidden)
            self.self_out = nn.Linear(hidden, hidden)
        if cross_attention:
            self.cross_q = nn.Linear(hidden, hidden)
            self.cross_kv = nn.Linear(hidden, 2 * hidden)
            self.cross_out = nn.Linear(hidden, hidden)
        mlp_hidden = int(hidden * mlp_ratio)
        self.mlp = nn.Sequential(
            nn.Linear(hidden, mlp_hidden), nn.GELU(approximate="tanh"), nn.Linear(mlp_hidden, hidden)
        )

    def keys_values(self, cond_h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Cross-attention keys and values (B, heads, L, d) of the projected condition cond_h (B, L, H)."""
        k, v = self.cross_kv(cond_h).chunk(2, dim=-1)
        return _split_heads(k, self.num_heads), _split_heads(v, self.num_heads)

    def forward(
        self,
        x: torch.Tensor,  # (B, N, H) tokens
        modulation: torch.Tensor,  # (B, 3 * sublayers * H) this block's AdaLN terms, self.modulation(temb)
        kv: tuple[torch.Tensor, torch.Tensor] | None,
        attn_mask: torch.Tensor,  # (B, 1, 1, L) bool
    ) -> torch.Tensor:
        num_sublayers = int(self.has_self_attention) + int(self.has_cross_attention) + 1
        mods = iter(modulation[:, None].chunk(3 * num_sublayers, dim=-1))  # each (B, 1, H)
        if self.has_self_attention:
            shift, scale, gate = next(mods), next(mods), next(mods)
            q, k, v = self.self_qkv(_modulate(self.norm(x), shift, scale)).chunk(3, dim=-1)
            heads = [_split_heads(z, self.num_heads) for z in (q, k, v)]
            x = x + gate * self.self_out(_merge_heads(F.scaled_dot_product_attention(*heads)))
        if self.has_cross_attention:
            shift, scale, gate = next(mods), next(mods), next(mods)
            q = _split_heads(self.cross_q(_modulate(self.norm(x), shift, scale)), self.num_heads)
            k, v = kv[0].to(q.dtype), kv[1].to(q.dtype)  # prepared outside autocast, used inside: match q
            attended = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)
            x = x + gate * self.cross_out(_merge_heads(attended))
        shift, scale, gate = next(mods), next(mods), next(mods)
        return x + gate * self.mlp(_modulate(self.norm(x), shift, scale))


class FlowMatchingActionHead(nn.Module):
    """Flow-matching DiT head: velocity v(x_t, t | backbone states, state) over (B, T, A) action chunks.

    Training: `loss(actions, weights, head.prepare(cond, cond_mask), state)`. Inference:
    `sample(head.prepare(cond, cond_mask), state)` runs the N Euler steps on the one prepared context.
    `forward(noisy, t, cond, cond_mask, state)` is `velocity` with a fresh context (the un-cached reference).
    """

    def __init__(self, config: ActionHeadConfig, cond_dim: int):
        super().__init__()
        if cond_dim < 1:
            raise ConfigError(
                f"cond_dim = {cond_dim} is invalid; it must be the backbone's hidden size (>= 1)"
            )
        self.config = config
        self.cond_dim = cond_dim
        hidden = config.hidden_size
        # GR00T N1 action encoder: W1 on the noisy chunk; W2 on [W1 x, sinusoid(t)], SiLU, W3.
        self.action_in = nn.Linear(config.action_dim, hidden)
        self.action_mix = _mlp(2 * hidden, hidden, hidden)
        self.state_encoder = _mlp(config.state_dim, hidden, hidden) if config.use_state_token else None
        self.pos_embedding = nn.Parameter(0.02 * torch.randn(config.num_tokens, hidden))  # (N, H)
        self.time_embedding = _mlp(hidden, hidden, hidden)  # sinusoid(t * scale) -> MLP, conditions AdaLN
        self.cond_norm = nn.LayerNorm(cond_dim)  # GR00T's vlln on the backbone features
        self.cond_proj = nn.Linear(cond_dim, hidden)
        self.blocks = nn.ModuleList(
            _DiTBlock(
                hidden,
                config.num_heads,
                config.mlp_ratio,
                self_attention=not config.interleave_self_attention or i % 2 == 1,
                cross_attention=not config.interleave_self_attention or i % 2 == 0,
            )
            for i in range(config.num_layers)
        )
        self.final_norm = nn.LayerNorm(hidden, elementwise_affine=False, eps=1e-6)
        self.final_modulation = nn.Linear(hidden, 2 * hidden)  # final AdaLN (shift, scale), zero init
        nn.init.zeros_(self.final_modulation.weight)
        nn.init.zeros_(self.final_modulation.bias)
        self.decoder = _mlp(hidden, hidden, config.action_dim)

    def prepare(self, cond: torch.Tensor, cond_mask: torch.Tensor) -> HeadContext:
        """Everything that does not depend on t or the noisy chunk, once per backbone pass.

        cond: (B, L, cond_dim) the backbone's last hidden states; cond_mask: (B, L) bool, True = real token
        (padded positions get zero attention weight). Every row needs at least one real token.
        """
        cond_h = self.cond_proj(self.cond_norm(cond))  # (B, L, H)
        cross_kv = tuple(
            block.keys_values(cond_h) if block.has_cross_attention else None for block in self.blocks
        )
        return HeadContext(cross_kv=cross_kv, attn_mask=cond_mask.bool()[:, None, None, :])

    def time_conditioning(self, t: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor], torch.Tensor]:
        """Everything that depends on t alone, (B,) -> the sinusoidal code (B, H), each block's AdaLN terms
        and the final AdaLN's. `sample` computes them for all N step times in one batched call: at B = 1
        the modulation weights would otherwise be read once per step, a third of the head's cost."""
        t_code = sinusoidal_code(t * self.config.timestep_scale, self.config.hidden_size)  # (B, H)
        temb_act = F.silu(self.time_embedding(t_code))  # (B, H)
        return t_code, [block.modulation(temb_act) for block in self.blocks], self.final_modulation(temb_act)

    def velocity(
        self,
        noisy: torch.Tensor,  # (B, T, A) x_t
        t: torch.Tensor | float,  # (B,) or a scalar, flow time in [0, 1]
        ctx: HeadContext,
        state: torch.Tensor | None = None,  # (B, S); required when use_state_token
        conditioning: tuple | None = None,  # time_conditioning(t), when the caller computed it already
    ) -> torch.Tensor:
        """Predicted velocity (B, T, A) at x_t, using the prepared context."""
        cfg = self.config
        b = noisy.shape[0]
        if tuple(noisy.shape[1:]) != (cfg.horizon, cfg.action_dim):
            raise ConfigError(
                f"the noisy chunk has shape {tuple(noisy.shape)}; ActionHeadConfig wants "
                f"(B, horizon={cfg.horizon}, action_dim={cfg.action_dim})"
            )
        if conditioning is None:
            t = torch.as_tensor(t, dtype=torch.float32, device=noisy.device)
            conditioning = self.time_conditioning(t.expand(b) if t.ndim == 0 else t)
        t_code, block_mods, final_mod = conditioning

        action_emb = self.action_in(noisy)  # (B, T, H)
        t_code_tokens = t_code[:, None].expand(-1, cfg.horizon, -1).to(action_emb.dtype)
        x = self.action_mix(torch.cat([action_emb, t_code_tokens], dim=-1))  # (B, T, H)
        if self.state_encoder is not None:
            if state is None:
                raise ConfigError(
                    f"ActionHeadConfig.use_state_token = True needs a state (B, state_dim={cfg.state_dim})"
                )
            x = torch.cat([self.state_encoder(state)[:, None].to(x.dtype), x], dim=1)  # (B, 1 + T, H)
        x = x + self.pos_embedding

        for block, mods, kv in zip(self.blocks, block_mods, ctx.cross_kv, strict=True):
            x = block(x, mods, kv, ctx.attn_mask)
        shift, scale = final_mod[:, None].chunk(2, dim=-1)
        x = _modulate(self.final_norm(x), shift, scale)
        return self.decoder(x[:, -cfg.horizon :])  # action tokens only -> (B, T, A)

    def forward(
        self,
        noisy: torch.Tensor,
        t: torch.Tensor | float,
        cond: torch.Tensor,
        cond_mask: torch.Tensor,
        state: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """`velocity` with a context prepared for this call alone (B, T, A)."""
        return self.velocity(noisy, t, self.prepare(cond, cond_mask), state)

    def loss(
        self,
        actions: torch.Tensor,  # (B, T, A) target chunk, normalised
        weights: torch.Tensor,  # (B, T, A) loss weights: task dim masks x chunk mask (x STOP weight)
        ctx: HeadContext,
        state: torch.Tensor | None = None,  # (B, S)
        noise_draws: int = 1,
        generator: torch.Generator | None = None,
        draws: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """Per-sample flow-matching loss (B,): weighted MSE between predicted and target velocity a - eps,
        averaged over `noise_draws` independent (eps, t) draws evaluated in one batched pass. `draws`, when
        given, are those (eps, t) (`draw` of B samples, or their rows); else they are drawn here."""
        if noise_draws < 1:
            raise ConfigError(f"noise_draws = {noise_draws} is invalid; it must be >= 1")
        b = actions.shape[0]
        if noise_draws > 1:
            actions = actions.repeat_interleave(noise_draws, 0)
            weights = weights.repeat_interleave(noise_draws, 0)
            state = None if state is None else state.repeat_interleave(noise_draws, 0)
            ctx = ctx.repeat_interleave(noise_draws)
        actions = actions.float()
        noise, t = draws if draws is not None else self.draw(b, noise_draws, generator, actions.device)
        t_ = t[:, None, None]
        noisy = (1 - t_) * noise + t_ * actions  # x_t = (1 - t) eps + t a
        target = actions - noise
        sq_err = (self.velocity(noisy, t, ctx, state).float() - target).square()
        w = weights.float()
        per_draw = (w * sq_err).sum(dim=(1, 2)) / w.sum(dim=(1, 2)).clamp(min=_MIN_WEIGHT_SUM)
        return per_draw.view(b, noise_draws).mean(dim=1)

    def draw(self, n: int, noise_draws: int, generator: torch.Generator | None, device) -> tuple:
        """The random part of `loss` for n samples: noise eps (n * noise_draws, T, A) and flow times t
        (n * noise_draws,), sample i's draws in rows i * noise_draws onwards."""
        cfg = self.config
        noise = _randn((n * noise_draws, cfg.horizon, cfg.action_dim), generator, device)
        return noise, sample_flow_time(n * noise_draws, cfg.beta_alpha, cfg.beta_beta, generator, device)

    @torch.no_grad()
    def sample(
        self,
        ctx: HeadContext,
        state: torch.Tensor | None = None,  # (B, S)
        noise: torch.Tensor | None = None,  # (B, T, A) x at t = 0; drawn from `generator` when None
        generator: torch.Generator | None = None,
        num_steps: int | None = None,  # N; config.num_inference_steps when None
    ) -> torch.Tensor:
        """Action chunk (B, T, A), float32: Euler from t = 0 (noise) to 1, x += v(x, i / N) / N."""
        cfg = self.config
        n = cfg.num_inference_steps if num_steps is None else num_steps
        if n < 1:
            raise ConfigError(f"num_steps = {n} is invalid; it must be >= 1")
        if noise is None:
            noise = _randn((ctx.batch_size, cfg.horizon, cfg.action_dim), generator, ctx.device)
        x = noise.float()
        b = x.shape[0]
        # The time conditioning of all N steps in one batched pass, (N * B, ...), then sliced per step.
        times = (torch.arange(n, dtype=torch.float32, device=x.device) / n).repeat_interleave(b)
        t_code, block_mods, final_mod = self.time_conditioning(times)
        for i in range(n):
            step = slice(i * b, (i + 1) * b)
            conditioning = (t_code[step], [m[step] for m in block_mods], final_mod[step])
            x = x + self.velocity(x, i / n, ctx, state, conditioning).float() / n
        return x


def _randn(shape: tuple[int, ...] | torch.Size, generator: torch.Generator | None, device: torch.device):
    """Standard normal float32 on `device`, drawn on the generator's device when one is given."""
    draw_device = generator.device if generator is not None else device
    return torch.randn(shape, generator=generator, device=draw_device).to(device)
