"""OneVLA: a Qwen2.5-VL backbone and a unified flow-matching DiT action head, with two verbs.

- `compute_loss(batch) -> (loss, metrics)`: L = lambda_action L_action + lambda_text L_text + lambda_vlm
  L_vlm + lambda_keypoints L_keypoints. L_action is the head's flow-matching loss,
  weighted per dim by the sample's task (its own dims 1, STOP `stop_weight`, the other task's padding dims
  `other_dims_weight`) and by the chunk mask; L_text the next-token cross-entropy over the
  `<text>...</text>` span of embodied samples; L_vlm over the answers of VQA samples, which carry no action
  loss. L_keypoints supervises where the sample's image keypoints are (manipulation: its source, target and
  tool centre; navigation: where its path goes; `contracts.TASK_KEYPOINT_NAMES`) in its first camera's
  current image: a linear map of the language model's last hidden state at each image token of that image
  gives one logit per keypoint (one head for both tasks), and the softmax over the image's cells is pulled
  toward a Gaussian around the true position (KL divergence, sigma half a cell). It is a direct signal to
  find the objects (or the way on), which the action loss gives only through the few steps that depend on
  them, and it lands on the very states the action head cross-attends to. The keypoint estimate is the
  softmax's expected cell centre. A term with nothing to supervise in a batch is absent (0, never NaN).
- `sample_actions(obs) -> (T, A)`: the backbone runs once on the prompt ending in `<action>`, the head
  integrates N Euler steps on its cached context. Noise comes from `seed`, so a call is reproducible.
- `generate(obs) -> (text, actions)`: greedy decoding with the KV cache after `<text>` until `</text>`,
  then `<action>`; the head conditions on the hidden states of prompt *and* generated text. The OneVLA
  release instead runs its action pass on the prompt alone, dropping the text; keeping the text is what a
  model trained with chain-of-thought before `<action>` (stage 3) saw in training. The hidden states are
  gathered during decoding (a causal model's earlier states do not change), so no second forward runs.

Actions in and out of the verbs are in env units: the processor normalises targets and `sample_actions`
unnormalises its output (unclipped; the policy clips to the action bounds).
"""

import dataclasses
import json
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from onevla.errors import CheckpointError, ConfigError
from onevla.model import batch as B
from onevla.model.action_head import FlowMatchingActionHead
from onevla.model.backbone import build_vlm
from onevla.model.config import (
    TASK_MANI,
    TASK_NAVI,
    LossConfig,
    OneVLAConfig,
    config_from_dict,
    config_to_dict,
    read_checkpoint_json,
)
from onevla.model.processor import OneVLAProcessor, Sample
from onevla.model.tokenizer import ACTION_START, TEXT_END, TEXT_START
from onevla.model.vision import MERGE, CNNTower, cell_centres

CONFIG_FILE = "config.json"
QWEN_CONFIG_FILE = "qwen2_5_vl_config.json"  # the backbone's architecture, to rebuild it without weights
WEIGHTS_FILE = "model.safetensors"
MODEL_TYPE = "onevla"

# Where the Qwen2.5-VL config holds each BackboneConfig size. The language model is built from the Qwen config
# (qwen2_5_vl_config.json in a checkpoint), so config.json's sizes are a record of it: they are taken from the
# built backbone (a pretrained one's come from its directory) and a checkpoint whose two files disagree is
# refused at load. The ViT sizes count only for the qwen_vit tower; with the CNN tower the ViT is dropped.
QWEN_FIELDS = {
    "hidden_size": ("text_config", "hidden_size"),
    "num_layers": ("text_config", "num_hidden_layers"),
    "num_heads": ("text_config", "num_attention_heads"),
    "num_kv_heads": ("text_config", "num_key_value_heads"),
    "intermediate_size": ("text_config", "intermediate_size"),
    "rope_theta": ("text_config", "rope_parameters", "rope_theta"),
    "mrope_section": ("text_config", "rope_parameters", "mrope_section"),
    "max_position_embeddings": ("text_config", "max_position_embeddings"),
}
VIT_FIELDS = {
    "vit_depth": ("vision_config", "depth"),
    "vit_hidden_size": ("vision_config", "hidden_size"),
    "vit_heads": ("vision_config", "num_heads"),
}


class OneVLA(nn.Module):
    def __init__(self, config: OneVLAConfig, processor: OneVLAProcessor | None = None, qwen_cfg=None):
        super().__init__()
        self.processor = processor if processor is not None else OneVLAProcessor(config)
        self.vlm = build_vlm(config, self.processor.tokenizer, qwen_cfg)
        sizes = backbone_sizes(self.vlm.config, config.vision.tower)
        if any(getattr(config.backbone, name) != value for name, value in sizes.items()):
            # A pretrained backbone's sizes are its own, not the preset's defaults: config.json records them.
            config = dataclasses.replace(config, backbone=dataclasses.replace(config.backbone, **sizes))
        self.config = config
        hidden = self.vlm.config.text_config.hidden_size
        v = config.vision
        cnn = v.tower == "cnn"
        self.cnn = CNNTower(v.cnn_channels, hidden, v.patch_size, v.cnn_position) if cnn else None
        self.head = FlowMatchingActionHead(config.head, cond_dim=hidden)
        k = config.keypoint_dim
        self.keypoint_head = nn.Linear(hidden, k // 2) if k else None  # one logit per keypoint per cell
        tok = self.processor.tokenizer
        self._text_start, self._text_end, self._action_start = tok.convert_tokens_to_ids(
            [TEXT_START, TEXT_END, ACTION_START]
        )

    # --- backbone -----------------------------------------------------------------------------------------
    def image_features(self, pixel_values: torch.Tensor, grid_thw: torch.Tensor) -> list[torch.Tensor]:
        """One (tokens, hidden) tensor per image, from the configured tower."""
        if self.cnn is not None:
            return self.cnn(pixel_values, grid_thw)
        visual = self.vlm.model.visual
        merged = visual(pixel_values.to(visual.dtype), grid_thw=grid_thw).pooler_output
        return list(torch.split(merged, (grid_thw.prod(-1) // MERGE**2).tolist()))

    def encode(self, batch: dict, cache=None, use_cache: bool = False):
        """The language model's last hidden states (B, L, hidden) over the batch's sequences (and the KV
        cache when `use_cache`). A mismatch of image tokens and image features is a ConfigError."""
        from transformers.modeling_outputs import BaseModelOutputWithPooling

        feats = self.image_features(batch[B.PIXEL_VALUES], batch[B.IMAGE_GRID_THW])
        n_tokens = int((batch[B.INPUT_IDS] == self.vlm.config.image_token_id).sum())
        n_feats = sum(f.shape[0] for f in feats)
        if n_tokens != n_feats:
            raise ConfigError(
                f"the sequences hold {n_tokens} image tokens but the vision tower gives {n_feats} image "
                f"features; image_grid_thw and the image-pad tokens must agree"
            )
        out = self.vlm.model(
            input_ids=batch[B.INPUT_IDS],
            attention_mask=batch[B.ATTENTION_MASK],
            mm_token_type_ids=batch[B.MM_TOKEN_TYPE_IDS],
            image_grid_thw=batch[B.IMAGE_GRID_THW],
            mm_encoder_outputs={"image": BaseModelOutputWithPooling(pooler_output=tuple(feats))},
            cache=cache,
            use_cache=use_cache,
        )
        return out.last_hidden_state, out.cache

    # --- losses -------------------------------------------------------------------------------------------
    def dim_weights(self, task_is_nav: torch.Tensor, loss: LossConfig | None = None) -> torch.Tensor:
        """(B,) -> (B, 1, A): the task's dims 1 (navigation STOP `stop_weight`), the other task's dims
        `other_dims_weight` (they are padding: zeros the model should learn to leave alone)."""
        loss, layout, dim = loss or self.config.loss, self.config.layout, self.config.head.action_dim
        nav = torch.full((dim,), loss.other_dims_weight)
        nav[list(layout.nav_dims)] = 1.0
        nav[layout.stop_dim] = loss.stop_weight
        mani = torch.full((dim,), loss.other_dims_weight)
        mani[list(layout.mani_dims)] = 1.0
        return torch.where(task_is_nav[:, None], nav, mani)[:, None, :].to(task_is_nav.device)

    def compute_loss(
        self,
        batch: dict | list[dict],
        loss: LossConfig | None = None,
        generator: torch.Generator | None = None,
        positions: list[list[int]] | None = None,
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """(loss, metrics) of a batch. `loss` overrides the config's weights (a curriculum stage's);
        `generator` draws the flow noise and times (the trainer seeds it per step, so a step's loss does
        not depend on how the global batch was split over processes).

        `batch` may be a list of batches: groups of one batch's samples, each padded to its own longest
        sequence (`OneVLAProcessor.groups`), `positions[g]` the places of group g's samples in the whole
        (default: one after the other). The loss is then the whole batch's: every term is a mean over all
        the groups' tokens or samples, and the random draws (state dropout, flow noise and times) are made
        for the whole batch in sample order and handed out by position, so grouping changes no number but
        by float rounding."""
        cfg = loss or self.config.loss
        batches = batch if isinstance(batch, list) else [batch]
        if positions is None:
            sizes = [len(b[B.INPUT_IDS]) for b in batches]
            positions = [list(range(sum(sizes[:g]), sum(sizes[: g + 1]))) for g in range(len(batches))]
        draws = self._action_draws(batches, positions, cfg, generator)
        sums: dict[str, list] = {}  # term -> [sum, count] over the groups
        for group, group_draws in zip(batches, draws, strict=True):
            for name, (total, count) in self._loss_sums(group, cfg, group_draws).items():
                entry = sums.setdefault(name, [0.0, 0])
                entry[0], entry[1] = entry[0] + total, entry[1] + count
        means = {name: total / count for name, (total, count) in sums.items()}
        weights = {"text": cfg.lambda_text, "vlm": cfg.lambda_vlm, "action": cfg.lambda_action,
                   "keypoints": cfg.lambda_keypoints}  # fmt: skip
        total = batches[0][B.INPUT_IDS].new_zeros((), dtype=torch.float32)
        for name, weight in weights.items():
            if name in means:
                total = total + weight * means[name]
        metrics = {(name if name == "keypoints_mse" else f"loss/{name}"): float(value.detach())
                   for name, value in means.items()}  # fmt: skip
        metrics["loss"] = float(total.detach())
        return total, metrics

    def _action_draws(self, batches: list[dict], positions: list[list[int]], cfg: LossConfig,
                      generator: torch.Generator | None) -> list[dict]:  # fmt: skip
        """Per group, the random draws of its action samples: {"keep": (n, 1) state-dropout draws or None,
        "noise": (eps, t)}, made once for the action samples of every group in sample order."""
        owners = sorted((positions[g][int(j)], g, k) for g, b in enumerate(batches)
                        for k, j in enumerate(b[B.HAS_ACTION].nonzero().squeeze(1).tolist()))  # fmt: skip
        n, d = len(owners), cfg.noise_draws
        device = batches[0][B.INPUT_IDS].device
        keep = None
        if n and self.config.head.use_state_token and self.training and cfg.state_dropout > 0:
            draw_device = generator.device if generator is not None else device
            keep = torch.rand(n, 1, generator=generator, device=draw_device).to(device)
        noise, t = self.head.draw(n, d, generator, device) if n else (None, None)
        out = []
        rank = {(g, k): i for i, (_, g, k) in enumerate(owners)}  # a group's k-th action sample -> its draw
        for g, b in enumerate(batches):
            rows = [rank[(g, k)] for k in range(int(b[B.HAS_ACTION].sum()))]  # in the group's own row order
            if not rows:
                out.append({})
                continue
            index = torch.tensor(rows, device=device)
            draw_rows = (index[:, None] * d + torch.arange(d, device=device)).reshape(-1)
            out.append({"keep": None if keep is None else keep[index],
                        "noise": (noise[draw_rows], t[draw_rows])})  # fmt: skip
        return out

    def _loss_sums(self, batch: dict, cfg: LossConfig, draws: dict) -> dict[str, tuple[torch.Tensor, int]]:
        """Each loss term of one batch as (sum, count): its mean is sum / count, and the sums of several
        groups add up to those of their union. Terms: text and vlm (next-token cross-entropy per supervised
        token), action (flow matching per sample; action/navi and action/mani for the metrics), keypoints
        (KL per map) and keypoints_mse (per coordinate)."""
        hidden, _ = self.encode(batch)
        out: dict[str, tuple[torch.Tensor, int]] = {}

        # Text: next-token cross-entropy where labels are set (label at i is predicted from position i-1).
        labels = batch[B.LABELS][:, 1:]
        supervised = labels != B.IGNORE_INDEX
        if supervised.any():
            logits = self.vlm.lm_head(hidden[:, :-1][supervised])
            ce = F.cross_entropy(logits.float(), labels[supervised], reduction="none")
            is_vqa = batch[B.IS_VQA][:, None].expand_as(labels)[supervised]
            for name, select in (("text", ~is_vqa), ("vlm", is_vqa)):
                if select.any():
                    out[name] = (ce[select].sum(), int(select.sum()))

        # Actions: flow matching on the samples that carry a chunk.
        has_action = batch[B.HAS_ACTION]
        if has_action.any():
            idx = has_action.nonzero().squeeze(1)
            ctx = self.head.prepare(hidden[idx], batch[B.ATTENTION_MASK][idx].bool())
            task_is_nav = batch[B.TASK_IS_NAV][idx]
            weights = self.dim_weights(task_is_nav, cfg).expand(-1, self.config.head.horizon, -1)
            if not cfg.supervise_padded_chunk:
                weights = weights * batch[B.CHUNK_MASK][idx][:, :, None]
            state = batch[B.STATE][idx] if self.config.head.use_state_token else None
            if state is not None and draws.get("keep") is not None:
                state = state * (draws["keep"] >= cfg.state_dropout).to(state.device, state.dtype)
            actions = batch[B.ACTIONS][idx]
            per_sample = self.head.loss(actions, weights, ctx, state, cfg.noise_draws, draws=draws["noise"])
            out["action"] = (per_sample.sum(), len(idx))
            for task, select in ((TASK_NAVI, task_is_nav), (TASK_MANI, ~task_is_nav)):
                if select.any():
                    out[f"action/{task}"] = (per_sample[select].sum().detach(), int(select.sum()))
        has_keypoints = batch[B.HAS_KEYPOINTS]
        if self.keypoint_head is not None and cfg.lambda_keypoints > 0 and has_keypoints.any():
            idx = has_keypoints.nonzero().squeeze(1)
            tokens, is_nav = batch[B.INPUT_IDS][idx], batch[B.TASK_IS_NAV][idx]
            log_p, centres = self._keypoint_maps(hidden[idx], tokens, is_nav)  # (n, cells, K/2)
            target = keypoint_target(batch[B.KEYPOINTS][idx], centres)
            kl = (target * (target.clamp_min(1e-12).log() - log_p.float())).sum(1)  # KL per map (n, K/2)
            out["keypoints"] = (kl.sum(), kl.numel())
            pred = self._keypoints_from_maps(log_p.detach(), centres)
            err = (pred - batch[B.KEYPOINTS][idx]).square()
            out["keypoints_mse"] = (err.sum().detach(), err.numel())
        return out

    def forward(self, batch, loss=None, generator=None, positions=None):
        """`compute_loss`, so that DistributedDataParallel (which calls forward) wraps the training verb."""
        return self.compute_loss(batch, loss, generator, positions)

    # --- inference ----------------------------------------------------------------------------------------
    def _noise_generator(self, seed: int | None) -> torch.Generator | None:
        if seed is None:
            return None
        return torch.Generator(device=self._device()).manual_seed(int(seed))

    def _device(self) -> torch.device:
        return next(self.parameters()).device

    def _to_device(self, batch: dict) -> dict:
        device = self._device()
        return {k: v.to(device) for k, v in batch.items()}

    def _head_sample(self, hidden, mask, state, seed, num_steps, draws: int = 1) -> np.ndarray:
        """(B, T, A) env units: the mean of `draws` noise draws per sequence (one backbone pass for all)."""
        if draws > 1:
            hidden, mask, state = (t.repeat_interleave(draws, 0) for t in (hidden, mask, state))
        ctx = self.head.prepare(hidden, mask)
        state = state if self.config.head.use_state_token else None
        gen = self._noise_generator(seed)
        actions = self.head.sample(ctx, state, generator=gen, num_steps=num_steps)
        actions = self.processor.unnormalize_actions(actions.float().cpu().numpy())
        return actions.reshape(-1, draws, *actions.shape[1:]).mean(1)

    @torch.inference_mode()
    def predict_keypoints(self, obs: Sample | list[Sample]) -> np.ndarray:
        """(K,) for one observation, (B, K) for a list: the keypoint maps' expected cell centres (image
        units, as `Sample.keypoints`) from the prompt the action pass sees. Needs a keypoint head
        (keypoint_dim > 0)."""
        if self.keypoint_head is None:
            raise ConfigError("this model has no keypoint head (keypoint_dim = 0)")
        samples = [obs] if isinstance(obs, Sample) else list(obs)
        batch = self._to_device(self.processor(samples))
        hidden, _ = self.encode(batch)
        maps = self._keypoint_maps(hidden, batch[B.INPUT_IDS], batch[B.TASK_IS_NAV])
        out = self._keypoints_from_maps(*maps).cpu().numpy()
        return out[0] if isinstance(obs, Sample) else out

    def _keypoint_maps(self, hidden: torch.Tensor, input_ids: torch.Tensor, is_nav: torch.Tensor):
        """(log-softmax over the cells (B, cells, K/2), cell centres (cells, 2) as (x, y) in [-1, 1]) from
        the states at the tokens of each sequence's keypoint image (`_keypoint_tokens`)."""
        side = self.config.vision.image_size // self.config.vision.cell
        states = hidden[self._keypoint_tokens(input_ids, is_nav)].view(hidden.shape[0], side * side, -1)
        log_p = self.keypoint_head(states).float().log_softmax(1)
        return log_p, cell_centres(side, side).to(hidden.device)

    def _keypoint_tokens(self, input_ids: torch.Tensor, is_nav: torch.Tensor) -> torch.Tensor:
        """(B, L) bool: the image tokens of each sequence's current image of its first camera, the `cells`
        image tokens after the history frames'. Those are all but the last `cells` per camera of the
        sample's task: the processor puts the history first and every current image at `image_size`."""
        cfg = self.config
        cells = (cfg.vision.image_size // cfg.vision.cell) ** 2
        is_image = input_ids == self.vlm.config.image_token_id
        n_cameras = torch.where(is_nav, len(cfg.cameras(TASK_NAVI)), len(cfg.cameras(TASK_MANI)))
        start = is_image.sum(1) - n_cameras * cells  # (B,) image tokens before the current first camera's
        rank = is_image.cumsum(1) - start[:, None]  # 1 at that image's first token
        return is_image & (rank >= 1) & (rank <= cells)

    @staticmethod
    def _keypoints_from_maps(log_p: torch.Tensor, centres: torch.Tensor) -> torch.Tensor:
        """(B, K) in image units, (x, y) per keypoint: each map's expected cell centre."""
        return torch.einsum("bck,cd->bkd", log_p.exp(), centres).flatten(1)

    @torch.inference_mode()
    def sample_actions(self, obs: Sample | list[Sample], seed: int | None = None, num_steps=None, draws=1):
        """(T, A) for one observation, (B, T, A) for a list: env units, unclipped. `seed` fixes the noise.
        `draws` > 1: the mean of that many noise draws (for a one-hot navigation target, each command's
        probability under the model rather than one sample of it)."""
        if draws < 1:
            raise ConfigError(f"draws must be >= 1; got {draws}")
        samples = [obs] if isinstance(obs, Sample) else list(obs)
        batch = self._to_device(self.processor(samples))
        hidden, _ = self.encode(batch)
        mask = batch[B.ATTENTION_MASK].bool()
        out = self._head_sample(hidden, mask, batch[B.STATE], seed, num_steps, draws)
        return out[0] if isinstance(obs, Sample) else out

    @torch.inference_mode()
    def generate(self, obs: Sample, seed: int | None = None, max_new_tokens: int | None = None):
        """(chain-of-thought text, (T, A) actions): greedy text after `<text>` until `</text>` (forced after
        `max_new_tokens`), then the action pass on prompt + text + `<action>`."""
        limit = max_new_tokens or self.config.max_new_text_tokens
        prompt = Sample(**{**obs.__dict__, "text": None, "answer": None, "question": None, "actions": None})
        batch = self._to_device(self.processor([prompt], with_action_token=False))
        start = torch.tensor([[self._text_start]], device=self._device())
        batch[B.INPUT_IDS] = torch.cat([batch[B.INPUT_IDS], start], 1)
        batch[B.ATTENTION_MASK] = torch.cat([batch[B.ATTENTION_MASK], torch.ones_like(start)], 1)
        batch[B.MM_TOKEN_TYPE_IDS] = torch.cat([batch[B.MM_TOKEN_TYPE_IDS], torch.zeros_like(start)], 1)
        hidden, cache = self.encode(batch, use_cache=True)
        rope_delta = self.vlm.model.rope_deltas  # (1, 1): M-RoPE position minus sequence index for text
        states, generated = [hidden], []
        position = hidden.shape[1]  # sequence index of the next token
        while not generated or generated[-1] != self._action_start:
            if generated and generated[-1] == self._text_end:
                token = self._action_start
            elif len(generated) >= limit:
                token = self._text_end
            else:
                token = int(self.vlm.lm_head(states[-1][:, -1]).argmax(-1))
                if token == self._action_start:  # the text is closed before acting
                    token = self._text_end
            generated.append(token)
            pos = (torch.tensor([[position]], device=self._device()) + rope_delta).expand(3, 1, 1)
            out = self.vlm.model(
                input_ids=torch.tensor([[token]], device=self._device()),
                position_ids=pos,
                cache=cache,
                use_cache=True,
            )
            cache = out.cache
            states.append(out.last_hidden_state)
            position += 1
        hidden = torch.cat(states, 1)
        mask = torch.ones(hidden.shape[:2], dtype=torch.bool, device=hidden.device)
        actions = self._head_sample(hidden, mask, batch[B.STATE], seed, None)[0]
        text_ids = [t for t in generated if t not in (self._text_end, self._action_start)]
        return self.processor.tokenizer.decode(text_ids), actions

    # --- files --------------------------------------------------------------------------------------------
    def save_pretrained(self, directory: str | Path) -> None:
        """`config.json`, `model.safetensors` (shared tensors such as tied embeddings handled by
        safetensors' save_model), the Qwen processor's files and `normalizer.json`. Nothing pickled."""
        from safetensors.torch import save_model

        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        payload = {"model_type": MODEL_TYPE, **config_to_dict(self.config)}
        (directory / CONFIG_FILE).write_text(json.dumps(payload, indent=1))
        (directory / QWEN_CONFIG_FILE).write_text(self.vlm.config.to_json_string())
        save_model(self, str(directory / WEIGHTS_FILE))
        self.processor.save_pretrained(directory)

    @classmethod
    def from_pretrained(
        cls, directory: str | Path, device: str | torch.device = "cpu", weights: str = WEIGHTS_FILE
    ) -> "OneVLA":
        """The model saved in `directory` by `save_pretrained`, on `device`; never touches the network.
        `weights` names another safetensors file of the same parameters in the directory (the trainer's
        EMA weights, `ema.safetensors`). A damaged checkpoint is a CheckpointError naming the file and what
        is wrong with it (`verify_model_files` lists the checks)."""
        from safetensors.torch import load_model

        directory = Path(directory)
        config, processor, qwen_cfg = _read_checkpoint(directory, (weights,))
        model = _build(config, processor, qwen_cfg, directory)
        _check_weights(model, directory / weights)
        load_model(model, str(directory / weights), device=str(device))
        return model.to(device).eval()


def verify_model_files(directory: str | Path, weights: tuple[str, ...] = (WEIGHTS_FILE,)) -> OneVLAConfig:
    """Check every file of a saved model without loading its weights, and return its config; a CheckpointError
    names the first file that is missing, cut short or damaged, not valid JSON, mistyped, or that does not
    fit the others:
    - config.json: JSON, model_type, every field's type and value (`config_from_dict`);
    - qwen2_5_vl_config.json: a valid Qwen2.5-VL config whose sizes are config.json's backbone sizes;
    - processor/: its JSON files, the Qwen processor, the chat template; normalizer.json: finite stats of
      the config's action and state dims;
    - each of `weights` (safetensors): a whole file holding exactly the parameters, shape for shape, of the
      model the config files describe (built on PyTorch's meta device: no memory, no init, so this costs
      about a tokenizer load even for the paper preset)."""
    directory = Path(directory)
    config, processor, qwen_cfg = _read_checkpoint(directory, tuple(weights))
    with torch.device("meta"):
        model = _build(config, processor, qwen_cfg, directory)
    for name in weights:
        _check_weights(model, directory / name)
    return config


def backbone_sizes(qwen_cfg, tower: str) -> dict:
    """The BackboneConfig fields that a Qwen2.5-VL config determines (QWEN_FIELDS; VIT_FIELDS for the
    qwen_vit tower), with the config's values; fields it does not hold are left out."""
    table = {**QWEN_FIELDS, **(VIT_FIELDS if tower == "qwen_vit" else {})}
    sizes = {}
    for name, where in table.items():
        value = qwen_cfg
        for key in where:
            value = value.get(key) if isinstance(value, dict) else getattr(value, key, None)
        if isinstance(value, list):
            value = tuple(value)
        if value is not None:
            sizes[name] = float(value) if name == "rope_theta" else value
    return sizes


def _read_checkpoint(directory: Path, weights: tuple[str, ...]):
    """(config, processor, Qwen config) of a saved model, each file checked (a CheckpointError naming it)."""
    from transformers import Qwen2_5_VLConfig

    for name in (CONFIG_FILE, QWEN_CONFIG_FILE, *weights):
        if not (directory / name).is_file():
            raise CheckpointError(f"{directory} is not a OneVLA checkpoint: {name} is missing")
    config_path, qwen_path = directory / CONFIG_FILE, directory / QWEN_CONFIG_FILE
    values = read_checkpoint_json(config_path)
    if values.pop("model_type", None) != MODEL_TYPE:
        raise CheckpointError(f"{config_path} is not a OneVLA config (model_type {MODEL_TYPE!r})")
    try:
        config = config_from_dict(values)
    except ConfigError as e:
        raise CheckpointError(f"{config_path}: {e}") from e
    qwen_values = read_checkpoint_json(qwen_path)
    try:
        qwen_cfg = Qwen2_5_VLConfig.from_dict(qwen_values)
    except Exception as e:  # transformers' validation errors are of several types, none naming the file
        raise CheckpointError(
            f"{qwen_path} is not a valid Qwen2.5-VL config ({type(e).__name__}: {e})"
        ) from e
    _check_backbone(config, qwen_cfg, config_path, qwen_path)
    return config, OneVLAProcessor.from_pretrained(directory, config), qwen_cfg


def _check_backbone(config: OneVLAConfig, qwen_cfg, config_path: Path, qwen_path: Path) -> None:
    """config.json's backbone sizes must be those of the Qwen config the backbone is built from."""
    diffs = [
        f"backbone.{name} is {getattr(config.backbone, name)!r} in {config_path.name} but "
        f"{'.'.join(QWEN_FIELDS.get(name) or VIT_FIELDS[name])} is {value!r} in {qwen_path.name}"
        for name, value in backbone_sizes(qwen_cfg, config.vision.tower).items()
        if getattr(config.backbone, name) != value
    ]
    if diffs:
        raise CheckpointError(
            f"{config_path} and {qwen_path} describe different backbones: {'; '.join(diffs)}. The backbone "
            f"is built from {qwen_path.name}; both files must describe the saved weights (restore the edited "
            "one)"
        )


def _build(config: OneVLAConfig, processor: OneVLAProcessor, qwen_cfg, directory: Path) -> "OneVLA":
    try:
        return OneVLA(config, processor, qwen_cfg=qwen_cfg)
    except ConfigError as e:  # e.g. a tokenizer whose special-token ids are not the backbone's
        raise CheckpointError(f"{directory}: the checkpoint's files do not fit together: {e}") from e


def _check_weights(model: nn.Module, path: Path) -> None:
    """`path` must be a whole safetensors file holding exactly the model's parameters, shape for shape
    (tied ones, such as the language model's embeddings and head, under either name)."""
    from safetensors import SafetensorError, safe_open

    try:
        with safe_open(str(path), "pt") as f:
            shapes = {name: tuple(f.get_slice(name).get_shape()) for name in f.keys()}
    except (SafetensorError, OSError) as e:
        raise CheckpointError(
            f"{path} is not a whole safetensors file ({e}): it was cut short or damaged; restore it, or use "
            "another checkpoint"
        ) from e
    tensors = model.state_dict(keep_vars=True)
    tied: dict[int, list[str]] = {}
    for name, tensor in tensors.items():
        tied.setdefault(id(tensor), []).append(name)
    missing = [names[0] for names in tied.values() if not any(n in shapes for n in names)]
    unexpected = sorted(set(shapes) - set(tensors))
    wrong = [f"{n} {shapes[n]} (the model's is {tuple(t.shape)})" for n, t in tensors.items()
             if n in shapes and shapes[n] != tuple(t.shape)]  # fmt: skip
    found = (("lacks", missing), ("has unknown", unexpected), ("has wrong shapes:", wrong))
    problems = [f"{what} {_few(names)}" for what, names in found if names]
    if problems:
        raise CheckpointError(
            f"{path} does not hold the parameters of the model that {CONFIG_FILE} and {QWEN_CONFIG_FILE} "
            f"describe: it {'; it '.join(problems)}. Weights and config files must come from the same save"
        )


def _few(names: list[str], shown: int = 3) -> str:
    more = f" and {len(names) - shown} more" if len(names) > shown else ""
    return ", ".join(names[:shown]) + more


def keypoint_target(keypoints: torch.Tensor, centres: torch.Tensor) -> torch.Tensor:
    """(B, K) keypoints, (cells, 2) centres -> (B, cells, K/2): per keypoint a Gaussian over the cell
    centres around it (sigma half a cell), normalised to sum 1; a keypoint outside the image counts at
    the nearest edge."""
    side = round(centres.shape[0] ** 0.5)
    xy = keypoints.float().view(keypoints.shape[0], 1, -1, 2).clamp(-1, 1)  # (B, 1, K/2, 2)
    d2 = ((xy - centres[None, :, None, :]) ** 2).sum(-1)  # (B, cells, K/2)
    sigma = 1.0 / side  # half a cell of the (-1, 1) side
    return (-d2 / (2 * sigma**2)).softmax(1)


def parameter_table(model: OneVLA) -> dict[str, int]:
    """Parameters per module: language model (embeddings included, tied head once), vision tower, action
    head and, when there is one, keypoint head."""
    tower = model.cnn if model.cnn is not None else model.vlm.model.visual
    modules = {"language_model": model.vlm.model.language_model, "vision_tower": tower,
               "action_head": model.head, "keypoint_head": model.keypoint_head}  # fmt: skip
    table = {name: sum(p.numel() for p in m.parameters()) for name, m in modules.items() if m is not None}
    return {**table, "total": sum(table.values())}
