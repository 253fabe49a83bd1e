"""The Qwen2.5-VL backbone: a real `transformers.Qwen2_5_VLForConditionalGeneration`, built from a config
(random init) or loaded from a local directory (the paper preset), with embeddings sized to the tokenizer.
"""

import torch
from torch import nn

from onevla.errors import ConfigError
from onevla.model.config import OneVLAConfig
from onevla.model.tokenizer import IM_END, IMAGE_PAD, PAD_TOKEN, VIDEO_PAD, VISION_END, VISION_START, token_id


def qwen_config(config: OneVLAConfig, tokenizer):
    """The `Qwen2_5_VLConfig` of a preset trained from scratch; its token ids come from the tokenizer and
    are checked to lie inside the vocabulary."""
    from transformers import Qwen2_5_VLConfig

    b, v = config.backbone, config.vision
    vocab = len(tokenizer)
    ids = {
        "image_token_id": token_id(tokenizer, IMAGE_PAD),
        "video_token_id": token_id(tokenizer, VIDEO_PAD),
        "vision_start_token_id": token_id(tokenizer, VISION_START),
        "vision_end_token_id": token_id(tokenizer, VISION_END),
    }
    eos, pad = token_id(tokenizer, IM_END), token_id(tokenizer, PAD_TOKEN)
    check_token_ids({**ids, "eos_token_id": eos, "pad_token_id": pad}, vocab)
    text = dict(
        vocab_size=vocab,
        hidden_size=b.hidden_size,
        intermediate_size=b.intermediate_size,
        num_hidden_layers=b.num_layers,
        num_attention_heads=b.num_heads,
        num_key_value_heads=b.num_kv_heads,
        max_position_embeddings=b.max_position_embeddings,
        rope_parameters={
            "rope_type": "default",
            "rope_theta": b.rope_theta,
            "mrope_section": list(b.mrope_section),
        },
        bos_token_id=None,
        eos_token_id=eos,
        pad_token_id=pad,
        tie_word_embeddings=True,
    )
    # With the CNN tower this ViT is built and then dropped (build_vlm); keep it minimal then.
    vit = v.tower == "qwen_vit"
    vision = dict(
        depth=b.vit_depth if vit else 1,
        hidden_size=b.vit_hidden_size if vit else 16,
        intermediate_size=4 * b.vit_hidden_size if vit else 16,
        num_heads=b.vit_heads if vit else 1,
        out_hidden_size=b.hidden_size,
        patch_size=v.patch_size,
        temporal_patch_size=2 if vit else 1,
        spatial_merge_size=2,
        window_size=112,
        fullatt_block_indexes=list(range(b.vit_depth if vit else 1)),
    )
    return Qwen2_5_VLConfig(text_config=text, vision_config=vision, tie_word_embeddings=True, **ids)


def check_token_ids(ids: dict[str, int | None], vocab_size: int) -> None:
    """Every special token id must index the embedding table."""
    bad = {k: i for k, i in ids.items() if i is not None and not 0 <= i < vocab_size}
    if bad:
        raise ConfigError(
            f"token ids {bad} lie outside the vocabulary of {vocab_size}; they must be in [0, {vocab_size})"
        )


def build_vlm(config: OneVLAConfig, tokenizer, qwen_cfg=None) -> nn.Module:
    """The Qwen2.5-VL model: from `qwen_cfg` (a checkpoint's saved architecture, weights loaded later),
    pretrained from `backbone.path`, or random init from the preset's sizes. Embeddings cover the tokenizer
    (the OneVLA tokens included); with the CNN tower, Qwen's ViT is dropped."""
    from transformers import Qwen2_5_VLForConditionalGeneration

    if qwen_cfg is not None:
        vlm = Qwen2_5_VLForConditionalGeneration(qwen_cfg)
    elif config.backbone.source == "pretrained":
        vlm = Qwen2_5_VLForConditionalGeneration.from_pretrained(
            config.backbone.path, local_files_only=True, dtype=torch.float32
        )
    else:
        vlm = Qwen2_5_VLForConditionalGeneration(qwen_config(config, tokenizer))
    if vlm.get_input_embeddings().num_embeddings != len(tokenizer):
        vlm.resize_token_embeddings(len(tokenizer), mean_resizing=False)
    text = vlm.config.text_config
    check_token_ids(
        {"image_token_id": vlm.config.image_token_id, "video_token_id": vlm.config.video_token_id,
         "vision_start_token_id": vlm.config.vision_start_token_id,
         "vision_end_token_id": vlm.config.vision_end_token_id,
         "eos_token_id": text.eos_token_id if isinstance(text.eos_token_id, int) else None,
         "pad_token_id": text.pad_token_id, "bos_token_id": text.bos_token_id},
        vlm.get_input_embeddings().num_embeddings,
    )  # fmt: skip
    if vlm.config.image_token_id != token_id(tokenizer, IMAGE_PAD):
        raise ConfigError(
            f"the backbone's image_token_id ({vlm.config.image_token_id}) is not the tokenizer's {IMAGE_PAD} "
            f"({token_id(tokenizer, IMAGE_PAD)}): tokenizer and backbone do not belong together"
        )
    if config.vision.tower == "cnn":
        vlm.model.visual = None
    if config.backbone.gradient_checkpointing:
        vlm.gradient_checkpointing_enable()
    return vlm
