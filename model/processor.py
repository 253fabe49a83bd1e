"""The processor: everything between an observation and the network, for training and inference alike.

`OneVLAProcessor(samples) -> batch` turns `Sample`s (images, instruction, state, task, navigation history,
and for training the chain-of-thought text, a VQA answer, an action chunk) into the tensors of
`onevla.model.batch`, through a real `transformers.Qwen2_5_VLProcessor` (image processor, video processor,
tokenizer, chat template). Training (train/) and evaluation (eval/'s policy) both call it, so they cannot
preprocess differently.

Sequence layout, in Qwen2.5-VL's chat format:
    <|im_start|>user\n [history images] [current images] instruction <|im_end|>\n<|im_start|>assistant\n
    then, for an embodied sample:  [<text> chain of thought </text>] <action>
    or, for a VQA sample:          answer <|im_end|>
The action head cross-attends to the last hidden states of the whole sequence up to `<action>`. L_text is
supervised on the chain of thought and `</text>` (given `<text>`), L_vlm on the answer and `<|im_end|>`.
The prompt goes through the Qwen processor (it expands each image pad to one token per visual token, from
`image_grid_thw`); the assistant part is tokenized on its own and appended, so label positions are exact.

Images: current frames are resized to `vision.image_size` if they differ; navigation history frames (chosen
by `history_indices`) to `vision.history_image_size`. Qwen's image processor then keeps those sizes (both
are multiples of its 28 px, or for the CNN tower 16 px, cell).
"""

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from onevla.errors import CheckpointError, ConfigError
from onevla.model import batch as B
from onevla.model.config import OneVLAConfig, read_checkpoint_json
from onevla.model.normalizer import STATS_FILE, Normalizer
from onevla.model.tokenizer import (
    ACTION_START,
    IM_END,
    TEXT_END,
    TEXT_START,
    add_onevla_tokens,
    load_tokenizer,
)

NAV, MANI = "navi", "mani"
PROCESSOR_DIR = "processor"  # in a checkpoint directory


@dataclass
class Sample:
    """One observation as the model sees it, with the training targets when there are any.

    The field names match the env's observation keys (DESIGN.md 3.2); `history` holds earlier frames of the
    first camera (navigation), oldest first, already chosen by `history_indices`.
    """

    images: dict[str, np.ndarray]  # camera -> uint8 (H, W, 3)
    instruction: str
    state: np.ndarray  # float32 (S,), unnormalised
    task: str  # "navi" or "mani"
    history: list[np.ndarray] = field(default_factory=list)  # uint8 (H, W, 3) earlier frames
    text: str | None = None  # chain of thought to supervise (or to prefix the action pass with)
    question: str | None = None  # VQA: asked instead of the instruction
    answer: str | None = None  # VQA: the answer to supervise
    actions: np.ndarray | None = None  # float32 (T, A) unnormalised chunk target
    chunk_mask: np.ndarray | None = None  # float32 (T,): 0 for steps padded past the episode's end
    keypoints: np.ndarray | None = None  # float32 (K,): (x, y)s in the first camera's image (training only)

    def blanked(self) -> "Sample":
        """The same sample with every image (and history frame) zeroed: what a blind policy sees, and how
        validation measures how much the model's actions depend on its images."""
        return dataclasses.replace(
            self,
            images={c: np.zeros_like(im) for c, im in self.images.items()},
            history=[np.zeros_like(f) for f in self.history],
        )


def history_indices(t: int, k: int) -> list[int]:
    """The one rule for navigation history (DESIGN.md 3.6): at step t, up to k earlier frames at indices
    round(linspace(0, t - 1, k)), oldest first; min(k, t) distinct frames, none at t = 0."""
    if t <= 0 or k <= 0:
        return []
    k = min(k, t)
    return [int(i) for i in np.round(np.linspace(0, t - 1, k))]


class OneVLAProcessor:
    """Builds the Qwen2.5-VL processor for a config and turns `Sample`s into model batches."""

    def __init__(self, config: OneVLAConfig, normalizer: Normalizer | None = None, qwen_processor=None):
        self.config = config
        self.normalizer = normalizer
        self.qwen = qwen_processor if qwen_processor is not None else build_qwen_processor(config)
        self.tokenizer = self.qwen.tokenizer
        self.pad_id = self.tokenizer.pad_token_id
        self._text_start = self.tokenizer.convert_tokens_to_ids(TEXT_START)
        self._action_start = self.tokenizer.convert_tokens_to_ids(ACTION_START)

    # --- files --------------------------------------------------------------------------------------------
    def save_pretrained(self, directory: Path) -> None:
        """The Qwen processor's files (tokenizer, image/video processor configs, chat template) in
        `directory/processor/` (beside the model's own config.json they would be read as the model's), and
        `normalizer.json`."""
        self.qwen.save_pretrained(str(Path(directory) / PROCESSOR_DIR))
        if self.normalizer is not None:
            self.normalizer.save(directory)

    @classmethod
    def from_pretrained(cls, directory: Path, config: OneVLAConfig) -> "OneVLAProcessor":
        """The processor a checkpoint saved. A missing, cut-short or mistyped file (the tokenizer's, the
        processor configs, the chat template, `normalizer.json`), or a normaliser whose dims are not the
        config's, is a CheckpointError naming the file."""
        from transformers import Qwen2_5_VLProcessor

        path = Path(directory) / PROCESSOR_DIR
        if not path.is_dir():
            raise CheckpointError(f"{path} is missing: a OneVLA checkpoint carries its processor files there")
        for file in sorted(path.glob("*.json")):  # transformers' own errors on these name no file
            read_checkpoint_json(file)
        try:
            qwen = Qwen2_5_VLProcessor.from_pretrained(str(path), local_files_only=True)
        except Exception as e:  # whatever transformers raises: say which files did not load
            raise CheckpointError(
                f"{path}: the Qwen processor files do not load ({type(e).__name__}: {e})"
            ) from e
        try:  # the template is compiled on first use: render one turn now, so a damaged one fails at load
            qwen.apply_chat_template(
                [{"role": "user", "content": [{"type": "text", "text": "a"}]}], tokenize=False
            )
        except Exception as e:
            raise CheckpointError(
                f"{path}: the chat template (chat_template.jinja) does not render ({type(e).__name__}: {e}); "
                "the file was cut short or edited"
            ) from e
        if not (Path(directory) / STATS_FILE).is_file():
            raise CheckpointError(
                f"{Path(directory) / STATS_FILE} is missing: a checkpoint carries its stats"
            )
        normalizer = Normalizer.load(directory)
        _check_normalizer_dims(normalizer, config, Path(directory) / STATS_FILE)
        return cls(config, normalizer, qwen)

    # --- prompts ------------------------------------------------------------------------------------------
    def prompt(self, sample: Sample) -> tuple[str, list[np.ndarray]]:
        """The chat-formatted prompt up to the assistant turn, and its images in sequence order."""
        if sample.task not in (NAV, MANI):
            raise ConfigError(f"sample task must be {NAV!r} or {MANI!r}; got {sample.task!r}")
        missing = [c for c in self.config.cameras if c not in sample.images]
        if missing:
            raise ConfigError(
                f"observation lacks camera(s) {missing}; the model uses {list(self.config.cameras)}, the "
                f"observation has {sorted(sample.images)}"
            )
        vision = self.config.vision
        history = sample.history[-self.config.max_history_frames :] if self.config.max_history_frames else []
        images = [_resize(f, vision.history_image_size) for f in history]
        images += [_resize(sample.images[c], vision.image_size) for c in self.config.cameras]
        text = sample.question if sample.question is not None else sample.instruction
        content = [{"type": "image"} for _ in images] + [{"type": "text", "text": text}]
        messages = [{"role": "user", "content": content}]
        if self.config.system_prompt:
            messages.insert(0, {"role": "system", "content": self.config.system_prompt})
        return self.qwen.apply_chat_template(messages, add_generation_prompt=True, tokenize=False), images

    def _encode_prompt(self, sample: Sample) -> dict:
        text, images = self.prompt(sample)
        out = self.qwen(text=[text], images=images, return_tensors="pt")
        return {k: out[k] for k in (B.INPUT_IDS, B.MM_TOKEN_TYPE_IDS, B.PIXEL_VALUES, B.IMAGE_GRID_THW)}

    def _ids(self, text: str) -> list[int]:
        return self.tokenizer(text, add_special_tokens=False)["input_ids"]

    # --- batches ------------------------------------------------------------------------------------------
    def __call__(self, samples: list[Sample], with_action_token: bool = True) -> dict[str, torch.Tensor]:
        """Samples -> a batch (keys of onevla.model.batch). Embodied samples end at `<action>` (unless
        `with_action_token` is False: generation appends it itself); VQA samples at the answer's end."""
        if not samples:
            raise ConfigError("the processor needs at least one sample")
        rows, labels, prompts = [], [], []
        for s in samples:
            enc = self._encode_prompt(s)
            prompts.append(enc)
            ids = enc[B.INPUT_IDS][0].tolist()
            supervised: list[int] = []  # token ids whose positions are labelled
            if s.answer is not None:  # VQA
                supervised = [*self._ids(s.answer), self.tokenizer.convert_tokens_to_ids(IM_END)]
                suffix: list[int] = supervised
                prefix_len = len(ids)
            else:
                suffix = []
                if s.text is not None:
                    supervised = [*self._ids(s.text), self.tokenizer.convert_tokens_to_ids(TEXT_END)]
                    suffix = [self._text_start, *supervised]
                if with_action_token:
                    suffix = [*suffix, self._action_start]
                prefix_len = len(ids) + (1 if s.text is not None else 0)
            full = ids + suffix
            label = [B.IGNORE_INDEX] * len(full)
            label[prefix_len : prefix_len + len(supervised)] = supervised
            rows.append(full)
            labels.append(label)
        length = max(len(r) for r in rows)
        n = len(samples)
        input_ids = torch.full((n, length), self.pad_id, dtype=torch.long)
        attention = torch.zeros((n, length), dtype=torch.long)
        mm_types = torch.zeros((n, length), dtype=torch.long)
        label_t = torch.full((n, length), B.IGNORE_INDEX, dtype=torch.long)
        for i, (r, lab, enc) in enumerate(zip(rows, labels, prompts, strict=True)):
            input_ids[i, : len(r)] = torch.tensor(r)
            attention[i, : len(r)] = 1
            prompt_types = enc[B.MM_TOKEN_TYPE_IDS][0]
            mm_types[i, : len(prompt_types)] = prompt_types
            label_t[i, : len(lab)] = torch.tensor(lab)
        batch = {
            B.INPUT_IDS: input_ids,
            B.ATTENTION_MASK: attention,
            B.MM_TOKEN_TYPE_IDS: mm_types,
            B.PIXEL_VALUES: torch.cat([e[B.PIXEL_VALUES] for e in prompts]),
            B.IMAGE_GRID_THW: torch.cat([e[B.IMAGE_GRID_THW] for e in prompts]),
            B.LABELS: label_t,
            B.IS_VQA: torch.tensor([s.answer is not None for s in samples]),
            B.TASK_IS_NAV: torch.tensor([s.task == NAV for s in samples]),
        }
        batch.update(self._state_and_actions(samples))
        return batch

    def _state_and_actions(self, samples: list[Sample]) -> dict[str, torch.Tensor]:
        head = self.config.head
        n, horizon, dim = len(samples), head.horizon, head.action_dim
        state = np.zeros((n, head.state_dim), np.float32)
        actions = np.zeros((n, horizon, dim), np.float32)
        chunk = np.zeros((n, horizon), np.float32)
        has_action = np.zeros(n, bool)
        for i, s in enumerate(samples):
            st = np.asarray(s.state, np.float32)
            if st.shape != (head.state_dim,):
                raise ConfigError(f"sample state must have shape ({head.state_dim},); got {st.shape}")
            state[i] = self._norm().normalize_state(st) if self.config.use_state else 0.0
            if s.actions is None or s.answer is not None:
                continue
            a = np.asarray(s.actions, np.float32)
            if a.shape != (horizon, dim):
                raise ConfigError(f"sample actions must have shape ({horizon}, {dim}); got {a.shape}")
            actions[i] = self._norm().normalize_action(a)
            chunk[i] = 1.0 if s.chunk_mask is None else np.asarray(s.chunk_mask, np.float32)
            has_action[i] = True
        return {
            B.STATE: torch.from_numpy(state),
            B.ACTIONS: torch.from_numpy(actions),
            B.CHUNK_MASK: torch.from_numpy(chunk),
            B.HAS_ACTION: torch.from_numpy(has_action),
            **self._keypoints(samples, has_action),
        }

    def _keypoints(self, samples: list[Sample], has_action: np.ndarray) -> dict[str, torch.Tensor]:
        """The keypoint targets of the action samples that carry them (VQA samples supervise none)."""
        k = self.config.keypoint_dim
        keypoints = np.zeros((len(samples), k), np.float32)
        has = np.zeros(len(samples), bool)
        for i, s in enumerate(samples):
            if s.keypoints is None or not has_action[i] or not k:
                continue
            kp = np.asarray(s.keypoints, np.float32)
            if kp.shape != (k,):
                raise ConfigError(f"sample keypoints must have shape ({k},) (keypoint_dim); got {kp.shape}")
            if s.history:
                raise ConfigError(
                    "a sample with keypoints must have no history frames: the keypoint maps read the "
                    "prompt's first image, which would be a history frame"
                )
            keypoints[i], has[i] = kp, True
        return {B.KEYPOINTS: torch.from_numpy(keypoints), B.HAS_KEYPOINTS: torch.from_numpy(has)}

    def _norm(self) -> Normalizer:
        if self.normalizer is None:
            raise ConfigError(
                "the processor has no normaliser: build it from the training datasets' stats "
                "(Normalizer.from_stats) before processing states or actions"
            )
        return self.normalizer

    def unnormalize_actions(self, actions: np.ndarray) -> np.ndarray:
        """(..., A) model output -> actions in env units (unclipped: the policy clips)."""
        return self._norm().unnormalize_action(actions)


def _check_normalizer_dims(normalizer: Normalizer, config: OneVLAConfig, path: Path) -> None:
    """A saved normaliser must map the config's action and state vectors, with the layout's delta dims."""
    head, layout = config.head, config.layout
    saved = (len(normalizer.action_low), len(normalizer.state_mean), normalizer.delta_dims)
    if saved != (head.action_dim, head.state_dim, tuple(layout.delta_dims)):
        raise CheckpointError(
            f"{path} holds stats of {saved[0]} action dims, {saved[1]} state dims and delta dims {saved[2]}; "
            f"the config has head.action_dim {head.action_dim}, head.state_dim {head.state_dim} and "
            f"layout.delta_dims {tuple(layout.delta_dims)}: the files come from different models"
        )


def build_qwen_processor(config: OneVLAConfig):
    """A real `Qwen2_5_VLProcessor` for the config: the tokenizer (with the OneVLA tokens added), Qwen's
    image and video processors with the tower's patch size, and the chat template."""
    from transformers import Qwen2_5_VLProcessor, Qwen2VLImageProcessor, Qwen2VLVideoProcessor

    backbone, vision = config.backbone, config.vision
    tokenizer = load_tokenizer(backbone.tokenizer)
    add_onevla_tokens(tokenizer)
    # The CNN tower reads still images: one temporal patch. Qwen's ViT expects its pretrained 2.
    temporal = 1 if vision.tower == "cnn" else 2
    # Sizes are kept as given: min / max pixels bracket every image the config allows.
    small, large = vision.cell**2, max(vision.image_size, vision.history_image_size) ** 2
    kwargs = dict(patch_size=vision.patch_size, merge_size=2, temporal_patch_size=temporal,
                  size={"shortest_edge": small, "longest_edge": large})  # fmt: skip
    if backbone.source == "pretrained" and vision.tower == "qwen_vit":
        pretrained = Qwen2_5_VLProcessor.from_pretrained(backbone.path, local_files_only=True)
        image_processor, video_processor = pretrained.image_processor, pretrained.video_processor
        template = pretrained.chat_template or tokenizer.chat_template
    else:
        image_processor = Qwen2VLImageProcessor(**kwargs)
        video_processor = Qwen2VLVideoProcessor(**kwargs)
        template = tokenizer.chat_template
    return Qwen2_5_VLProcessor(
        image_processor=image_processor,
        tokenizer=tokenizer,
        video_processor=video_processor,
        chat_template=template,
    )


def _resize(image: np.ndarray, size: int) -> np.ndarray:
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ConfigError(f"images must be uint8 (H, W, 3); got {image.dtype} {image.shape}")
    if image.shape[:2] == (size, size):
        return image if image.flags.writeable else image.copy()  # torch warns on read-only arrays
    return np.array(Image.fromarray(image).resize((size, size), Image.BILINEAR))
