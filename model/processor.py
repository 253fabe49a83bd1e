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

Two paths give the same batch. The reference (`fast=False`) calls the Qwen processor once per sample. The
fast path (`fast=True`, the default) caches each prompt's token ids by (instruction, image sizes, system
prompt), built once through the Qwen processor itself, and computes the pixel values of the whole batch in
a few tensor ops per image size, with the Qwen image processor's own settings; a sample whose images or
settings it does not replicate (a size Qwen would resize, say) takes the reference path. Each new prompt
also checks the fast pixel values against Qwen's on probe images of its sizes.
tests/model/test_fast_processor.py proves the two batches identical, bit for bit.
"""

import dataclasses
import warnings
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from onevla.errors import CheckpointError, ConfigError
from onevla.images import resize_square
from onevla.model import batch as B
from onevla.model.config import TASK_MANI, TASK_NAVI, OneVLAConfig, read_checkpoint_json
from onevla.model.normalizer import STATS_FILE, Normalizer
from onevla.model.tokenizer import (
    ACTION_START,
    IM_END,
    TEXT_END,
    TEXT_START,
    add_onevla_tokens,
    load_tokenizer,
)

PROCESSOR_DIR = "processor"  # in a checkpoint directory
# Prompts the fast path keeps (least recently used dropped first). The datasets have a few hundred distinct
# instructions and questions, times at most max_history_frames + 1 image counts: a few thousand keys. The
# bound only keeps a stream of free-form questions from growing the cache without end.
PROMPT_CACHE_SIZE = 4096

# What one more group costs, in tokens: measured 5-20 ms per extra forward and backward of the tiny preset
# on one thread, beside 0.8 s for 16 manipulation samples of 72 tokens (about 0.7 ms a token).
GROUP_OVERHEAD_TOKENS = 16


@dataclass
class Sample:
    """One observation as the model sees it, with the training targets when there are any.

    The field names match the env's observation keys (`onevla.sim.contracts`); `history` holds earlier
    frames of the first camera (navigation), oldest first, already chosen by `history_indices`.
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
    """The one rule for navigation history, shared by training and eval: at step t, up to k earlier frames
    at indices round(linspace(0, t - 1, k)), oldest first; min(k, t) distinct frames, none at t = 0."""
    if t <= 0 or k <= 0:
        return []
    k = min(k, t)
    return [int(i) for i in np.round(np.linspace(0, t - 1, k))]


def observation_sample(
    config: OneVLAConfig,
    task: str,
    images: dict[str, np.ndarray],
    instruction: str,
    state: np.ndarray,
    step: int = 0,
    frame_at: Callable[[int], np.ndarray] | None = None,
) -> Sample:
    """The `Sample` the model sees for one observation, the one conversion training (a recorded frame) and
    evaluation (a live observation) share: the cameras the model takes for `task` (`config.cameras`) from
    `images` (each present), the instruction, the state as float32. A navigation observation at episode
    step `step` also carries the first camera's earlier frames at `history_indices(step,
    max_history_frames)`, `frame_at(h)` giving the frame of step h (None: no history, as for a VQA row)."""
    sample = Sample(
        images={c: np.asarray(images[c]) for c in config.cameras(task)},
        instruction=str(instruction),
        state=np.asarray(state, np.float32),
        task=task,
    )
    if task == TASK_NAVI and frame_at is not None:
        sample.history = [frame_at(h) for h in history_indices(step, config.max_history_frames)]
    return sample


class OneVLAProcessor:
    """Builds the Qwen2.5-VL processor for a config and turns `Sample`s into model batches.

    `fast` (an attribute, may be changed at any time) picks the path of the module docstring: True, the
    default, caches prompts and batches the pixels; False calls the Qwen processor once per sample (the
    reference). Both give the same batch."""

    def __init__(
        self,
        config: OneVLAConfig,
        normalizer: Normalizer | None = None,
        qwen_processor=None,
        fast: bool = True,
    ):
        self.config = config
        self.normalizer = normalizer
        self.qwen = qwen_processor if qwen_processor is not None else build_qwen_processor(config)
        self.tokenizer = self.qwen.tokenizer
        self.pad_id = self.tokenizer.pad_token_id
        self._text_start = self.tokenizer.convert_tokens_to_ids(TEXT_START)
        self._text_end = self.tokenizer.convert_tokens_to_ids(TEXT_END)
        self._action_start = self.tokenizer.convert_tokens_to_ids(ACTION_START)
        self._im_end = self.tokenizer.convert_tokens_to_ids(IM_END)
        self.fast = fast
        self.prompt_cache_size = PROMPT_CACHE_SIZE
        self._prompts: OrderedDict[tuple, _Prompt | None] = OrderedDict()  # the fast path's prompt cache

    # --- files --------------------------------------------------------------------------------------------
    def save_pretrained(self, directory: Path) -> None:
        """The Qwen processor's files (tokenizer, image/video processor configs, chat template) in
        `directory/processor/` (beside the model's own config.json they would be read as the model's), and
        `normalizer.json`."""
        self.qwen.save_pretrained(str(Path(directory) / PROCESSOR_DIR))
        if self.normalizer is not None:
            self.normalizer.save(directory)

    @classmethod
    def from_pretrained(cls, directory: Path, config: OneVLAConfig, fast: bool = True) -> "OneVLAProcessor":
        """The processor a checkpoint saved (`fast` as in the constructor). A missing, cut-short or mistyped
        file (the tokenizer's, the processor configs, the chat template, `normalizer.json`), or a normaliser
        whose dims are not the config's, is a CheckpointError naming the file."""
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
        return cls(config, normalizer, qwen, fast=fast)

    # --- prompts ------------------------------------------------------------------------------------------
    def prompt(self, sample: Sample) -> tuple[str, list[np.ndarray]]:
        """The chat-formatted prompt up to the assistant turn, and its images in sequence order."""
        images, text = self._prompt_inputs(sample)
        return self._render(len(images), text), images

    def _prompt_inputs(self, sample: Sample) -> tuple[list[np.ndarray], str]:
        """What a prompt is made of: its images in sequence order (the newest `max_history_frames` history
        frames at the history size, then the task's cameras in config order at the image size, each checked
        and resized) and its text (the question of a VQA sample, else the instruction)."""
        if sample.task not in (TASK_NAVI, TASK_MANI):
            raise ConfigError(f"sample task must be {TASK_NAVI!r} or {TASK_MANI!r}; got {sample.task!r}")
        cameras = self.config.cameras(sample.task)
        missing = [c for c in cameras if c not in sample.images]
        if missing:
            raise ConfigError(
                f"observation lacks camera(s) {missing}; the model's {sample.task} samples use "
                f"{list(cameras)}, the observation has {sorted(sample.images)}"
            )
        vision = self.config.vision
        history = sample.history[-self.config.max_history_frames :] if self.config.max_history_frames else []
        images = [resize_square(f, vision.history_image_size) for f in history]
        images += [resize_square(sample.images[c], vision.image_size) for c in cameras]
        text = sample.question if sample.question is not None else sample.instruction
        return images, text

    def _render(self, n_images: int, text: str) -> str:
        """The chat template rendered for a user turn of `n_images` images then `text` (after the system
        turn when the config has one), up to the assistant's turn."""
        content = [{"type": "image"} for _ in range(n_images)] + [{"type": "text", "text": text}]
        messages = [{"role": "user", "content": content}]
        if self.config.system_prompt:
            messages.insert(0, {"role": "system", "content": self.config.system_prompt})
        return self.qwen.apply_chat_template(messages, add_generation_prompt=True, tokenize=False)

    def _encode_prompt(self, sample: Sample) -> dict:
        text, images = self.prompt(sample)
        out = self.qwen(text=[text], images=images, return_tensors="pt")
        return {k: out[k] for k in (B.INPUT_IDS, B.MM_TOKEN_TYPE_IDS, B.PIXEL_VALUES, B.IMAGE_GRID_THW)}

    def _ids(self, text: str) -> list[int]:
        return self.tokenizer(text, add_special_tokens=False)["input_ids"]

    # --- the fast path ------------------------------------------------------------------------------------
    def _encode_prompts_fast(
        self, samples: list[Sample]
    ) -> tuple[list[list[int]], list[torch.Tensor], torch.Tensor, torch.Tensor]:
        """The prompts of `samples` as `_encode_prompt` encodes them one by one: per sample its token ids
        and mm token types, and for the batch the pixel values and image grids (images in sequence order).
        A prompt seen before costs no Qwen processor call; the pixels are computed once per image size for
        the whole batch. A sample the fast path cannot stand in for goes through `_encode_prompt`."""
        pixels = _QwenPixels.of(self.qwen.image_processor)
        ids, types, grids = [], [], []
        pieces: list = []  # per image, in sequence order: (size, index in its size group); or reference rows
        groups: dict[tuple[int, int], list[np.ndarray]] = {}  # (H, W) -> images of that size
        for s in samples:
            images, text = self._prompt_inputs(s)  # the reference's checks (and errors) and resizes
            entry = self._cached_prompt(images, text, pixels) if pixels is not None else None
            if entry is None:
                enc = self._encode_prompt(s)
                ids.append(enc[B.INPUT_IDS][0].tolist())
                types.append(enc[B.MM_TOKEN_TYPE_IDS][0])
                grids.append(enc[B.IMAGE_GRID_THW])
                pieces.append(enc[B.PIXEL_VALUES])
                continue
            ids.append(entry.input_ids)
            types.append(entry.mm_token_type_ids)
            grids.append(entry.image_grid_thw)
            for im in images:
                group = groups.setdefault(im.shape[:2], [])
                pieces.append((im.shape[:2], len(group)))
                group.append(im)
        rows = {size: pixels.rows(np.stack(group)) for size, group in groups.items()}
        return ids, types, _rows_in_order(pieces, rows), torch.cat(grids)

    def _cached_prompt(self, images: list[np.ndarray], text: str, pixels: "_QwenPixels") -> "_Prompt | None":
        """The encoded prompt of `text` after images of these sizes, from the cache or built once (an LRU of
        `prompt_cache_size` entries); None where the fast path cannot stand in for the reference."""
        sizes = tuple(im.shape[:2] for im in images)
        key = (text, sizes, self.config.system_prompt, pixels.key)
        entry = self._prompts.get(key, _MISSING)
        if entry is not _MISSING:
            self._prompts.move_to_end(key)
            return entry
        entry = self._build_prompt(sizes, text, pixels)
        self._prompts[key] = entry
        while len(self._prompts) > self.prompt_cache_size:
            self._prompts.popitem(last=False)
        return entry

    def _build_prompt(self, sizes: tuple, text: str, pixels: "_QwenPixels") -> "_Prompt | None":
        """One prompt through the real Qwen processor (template, tokenizer, image-pad expansion), with probe
        images of the prompt's sizes, which also check the fast pixel path against Qwen's own on these
        sizes and settings. None, the reference path for this prompt, where Qwen would resize an image or
        its grids or pixels are not what the fast path computes."""
        if not all(pixels.keeps(h, w) for h, w in sizes):
            return None
        probes = [_probe_image(h, w) for h, w in sizes]
        out = self.qwen(text=[self._render(len(sizes), text)], images=probes, return_tensors="pt")
        grids = torch.tensor([[1, h // pixels.patch, w // pixels.patch] for h, w in sizes], dtype=torch.long)
        mine = torch.cat([pixels.rows(p[None])[0] for p in probes])
        if not (torch.equal(out[B.IMAGE_GRID_THW], grids) and torch.equal(out[B.PIXEL_VALUES], mine)):
            warnings.warn(
                f"OneVLAProcessor's fast path does not reproduce the Qwen image processor on images of "
                f"sizes {sorted(set(sizes))}; prompts with them take the reference path (slower)",
                stacklevel=5,  # the caller of OneVLAProcessor.__call__
            )
            return None
        return _Prompt(out[B.INPUT_IDS][0].tolist(), out[B.MM_TOKEN_TYPE_IDS][0], out[B.IMAGE_GRID_THW])

    # --- batches ------------------------------------------------------------------------------------------
    def __call__(self, samples: list[Sample], with_action_token: bool = True) -> dict[str, torch.Tensor]:
        """Samples -> a batch (keys of onevla.model.batch). Embodied samples end at `<action>` (unless
        `with_action_token` is False: generation appends it itself); VQA samples at the answer's end."""
        if not samples:
            raise ConfigError("the processor needs at least one sample")
        # The text each sample supervises: its answer (VQA), else its chain of thought.
        spans = [s.answer if s.answer is not None else s.text for s in samples]
        if self.fast:
            prompt_ids, prompt_types, pixel_values, grids = self._encode_prompts_fast(samples)
            given = [t for t in spans if t is not None]  # tokenized in one call, as `_ids` would each
            tokenized = iter(self.tokenizer(given, add_special_tokens=False)["input_ids"] if given else [])
            span_ids = [None if t is None else next(tokenized) for t in spans]
        else:  # the reference: one Qwen processor call per sample
            prompts = [self._encode_prompt(s) for s in samples]
            prompt_ids = [e[B.INPUT_IDS][0].tolist() for e in prompts]
            prompt_types = [e[B.MM_TOKEN_TYPE_IDS][0] for e in prompts]
            pixel_values = torch.cat([e[B.PIXEL_VALUES] for e in prompts])
            grids = torch.cat([e[B.IMAGE_GRID_THW] for e in prompts])
            span_ids = [None if t is None else self._ids(t) for t in spans]
        rows, labels = [], []
        for s, ids, span in zip(samples, prompt_ids, span_ids, strict=True):
            supervised: list[int] = []  # token ids whose positions are labelled
            if s.answer is not None:  # VQA
                supervised = [*span, self._im_end]
                suffix: list[int] = supervised
                prefix_len = len(ids)
            else:
                suffix = []
                if s.text is not None:
                    supervised = [*span, self._text_end]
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
        for i, (r, lab, types) in enumerate(zip(rows, labels, prompt_types, strict=True)):
            input_ids[i, : len(r)] = torch.tensor(r)
            attention[i, : len(r)] = 1
            mm_types[i, : len(types)] = types
            label_t[i, : len(lab)] = torch.tensor(lab)
        batch = {
            B.INPUT_IDS: input_ids,
            B.ATTENTION_MASK: attention,
            B.MM_TOKEN_TYPE_IDS: mm_types,
            B.PIXEL_VALUES: pixel_values,
            B.IMAGE_GRID_THW: grids,
            B.LABELS: label_t,
            B.IS_VQA: torch.tensor([s.answer is not None for s in samples]),
            B.TASK_IS_NAV: torch.tensor([s.task == TASK_NAVI for s in samples]),
        }
        batch.update(self._state_and_actions(samples))
        return batch

    def groups(self, samples: list[Sample], max_groups: int, min_size: int = 4) -> list[tuple[list, dict]]:
        """The batch of `samples` as up to `max_groups` batches of samples of similar length, each padded to
        its own longest sequence: [(positions of its samples in `samples`, batch)], for
        `OneVLA.compute_loss`, which gives them the one batch's loss. A mixed batch pads a 72-token
        manipulation sample to a 300-token RxR one; grouped, the model computes about the tokens that are
        there. The lengths come from one pass of the processor over all samples (about 9 ms per 32 on the
        fast path, under 1 % of a training step); groups hold at least `min_size` samples, a split must save
        more padded tokens than the group costs (`GROUP_OVERHEAD_TOKENS`), and one group (nothing to gain,
        or `max_groups` 1) is that first batch itself."""
        whole = self(samples)
        lengths = whole[B.ATTENTION_MASK].sum(1).tolist()
        parts = partition_by_length(lengths, max_groups, min_size, GROUP_OVERHEAD_TOKENS)
        if len(parts) == 1:
            return [(list(range(len(samples))), whole)]
        return [(part, self([samples[i] for i in part])) for part in parts]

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


def partition_by_length(lengths: list, max_groups: int, min_size: int = 1, overhead: int = 0) -> list[list]:
    """Positions 0..n-1 split into at most `max_groups` groups of at least `min_size` (unless n is
    smaller), minimising the padded tokens sum(len(group) * longest in group) plus `overhead` tokens per
    group (what one more forward pass costs): the positions sorted by length, cut where a dynamic
    programme over the sorted order finds it cheapest. Each group is in ascending length (ties in position
    order)."""
    n = len(lengths)
    order = sorted(range(n), key=lambda i: (lengths[i], i))
    sorted_lengths = [lengths[i] for i in order]
    k_max = max(1, min(max_groups, n // max(min_size, 1)))
    inf = float("inf")
    # best[k][j]: least cost of the first j sorted samples in k groups; cut[k][j]: where the last group starts
    best = [[inf] * (n + 1) for _ in range(k_max + 1)]
    cut = [[0] * (n + 1) for _ in range(k_max + 1)]
    best[0][0] = 0
    for k in range(1, k_max + 1):
        for j in range(1, n + 1):
            for i in range(k - 1, j):
                if j - i < min(min_size, n) or best[k - 1][i] == inf:
                    continue
                cost = best[k - 1][i] + (j - i) * sorted_lengths[j - 1] + overhead
                if cost < best[k][j]:
                    best[k][j], cut[k][j] = cost, i
    k = min(range(1, k_max + 1), key=lambda k: (best[k][n], k))  # the fewest groups among the cheapest
    groups, j = [], n
    while k > 0:
        i = cut[k][j]
        groups.append(order[i:j])
        j, k = i, k - 1
    return groups[::-1]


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


# --- the fast path's pieces ---------------------------------------------------------------------------------
_MISSING = object()  # a prompt not in the cache (None there means: the reference path for that prompt)


@dataclass(frozen=True)
class _Prompt:
    """A prompt as the Qwen processor encodes it, for any images of its sizes."""

    input_ids: list[int]  # each <|image_pad|> expanded to its image's merged cells
    mm_token_type_ids: torch.Tensor  # int64 (L,): Qwen's own (1 on image pads, 0 on text)
    image_grid_thw: torch.Tensor  # int64 (images, 3): (t, h, w) in patches


@dataclass(frozen=True)
class _QwenPixels:
    """What `Qwen2VLImageProcessor` does to uint8 (H, W, 3) images whose size it keeps, on a stack of them.

    For each image Qwen (transformers 5.27's torchvision backend) converts to float32 (C, H, W), subtracts
    `image_mean / rescale_factor` and divides by `image_std / rescale_factor` (its fused rescale-and-
    normalise: the same float32 numbers, so the same rounding), then cuts (H/P, W/P) patches of P px,
    ordered by merge window (m x m patches that merge into one visual token are consecutive rows), each
    row (C, T, P, P) with the still image repeated over the T temporal frames. The grid is (1, H/P, W/P).
    (Its RGB conversion does nothing to the (H, W, 3) uint8 frames of `resize_square`.) Every number comes
    from the image processor; `of` refuses settings this does not replicate, and each new prompt checks
    these rows against Qwen's own on probe images (`OneVLAProcessor._build_prompt`)."""

    patch: int  # [px] P
    merge: int  # m: patches per side merged into one visual token
    temporal: int  # T: frames per temporal patch (1 for the CNN tower, 2 for Qwen's ViT)
    mean: torch.Tensor  # float32 (3,) or (): the fused mean per channel, in uint8 units
    std: torch.Tensor  # float32 (3,) or (): the fused std per channel, in uint8 units
    resize: bool  # Qwen's do_resize: sizes smart_resize would change are not kept
    min_pixels: int | None  # [px^2] smart_resize's bounds (Qwen's size shortest_edge / longest_edge)
    max_pixels: int | None
    key: tuple  # the raw settings: prompts cached under other settings are not reused

    @classmethod
    def of(cls, ip) -> "_QwenPixels | None":
        """The settings of image processor `ip`, or None where it is not exactly a `Qwen2VLImageProcessor`
        (a subclass or the PIL backend may differ) or does something not replicated here (no rescale or no
        normalisation, a device to process on)."""
        from transformers import Qwen2VLImageProcessor

        if type(ip) is not Qwen2VLImageProcessor or not (ip.do_rescale and ip.do_normalize):
            return None
        if getattr(ip, "device", None) is not None:
            return None
        size = ip.size
        edge = size.get if isinstance(size, dict) else lambda name: getattr(size, name, None)
        # As Qwen's kwargs standardisation: min_pixels / max_pixels, when set, override the size's edges.
        low = ip.min_pixels if getattr(ip, "min_pixels", None) is not None else edge("shortest_edge")
        high = ip.max_pixels if getattr(ip, "max_pixels", None) is not None else edge("longest_edge")
        if ip.do_resize and not (low and high):
            return None  # Qwen refuses these settings: the reference path raises its error
        if ip.image_mean is None or ip.image_std is None or not isinstance(ip.rescale_factor, int | float):
            return None  # likewise
        # Qwen's fusion, number for number: tensor(mean) * (1 / rescale_factor), then float32.
        mean, std = (torch.tensor(v) * (1.0 / ip.rescale_factor) for v in (ip.image_mean, ip.image_std))
        mean, std = (torch.as_tensor(v, dtype=torch.float32) for v in (mean, std))
        if mean.numel() not in (1, 3) or std.numel() not in (1, 3):
            return None  # not one value per RGB channel (or one for all): the reference decides
        mean, std = (v.reshape(-1) if v.numel() == 3 else v.reshape(()) for v in (mean, std))
        raw = (ip.patch_size, ip.merge_size, ip.temporal_patch_size, ip.image_mean, ip.image_std,
               ip.rescale_factor, bool(ip.do_resize), low, high)  # fmt: skip
        key = tuple(tuple(v) if isinstance(v, list) else v for v in raw)
        return cls(ip.patch_size, ip.merge_size, ip.temporal_patch_size, mean, std, bool(ip.do_resize),
                   low, high, key)  # fmt: skip

    def keeps(self, height: int, width: int) -> bool:
        """Whether Qwen processes an image of this size at this size (transformers' own smart_resize)."""
        from transformers.models.qwen2_vl.image_processing_qwen2_vl import smart_resize

        factor = self.patch * self.merge
        if height % factor or width % factor:
            return False
        if not self.resize:
            return True
        kept = smart_resize(height, width, factor, min_pixels=self.min_pixels, max_pixels=self.max_pixels)
        return tuple(kept) == (height, width)

    def rows(self, images: np.ndarray) -> torch.Tensor:
        """uint8 (N, H, W, C) images of one size -> float32 (N, (H/P) * (W/P), C * T * P * P) pixel rows,
        each image's rows as Qwen's pixel_values holds them.

        The rows are laid out on the uint8 pixels (a quarter of the bytes to move) and normalised after, in
        their final contiguous layout: each number is still float32(pixel) - mean[c], then / std[c], as
        Qwen computes it, so the values are the same to the bit; only the order of the work differs."""
        x = torch.from_numpy(images)
        n, h, w, c = x.shape
        p, m, t = self.patch, self.merge, self.temporal
        # Each side as (merge windows, patches in a window, pixels in a patch), channels last.
        x = x.reshape(n, h // (p * m), m, p, w // (p * m), m, p, c)
        # Rows: window row, window column, patch row and column inside the window; columns: channel, time
        # (the still image repeated over the temporal patch), pixel row, pixel column.
        x = x.permute(0, 1, 4, 2, 5, 7, 3, 6).unsqueeze(6).expand(-1, -1, -1, -1, -1, -1, t, -1, -1)
        x = x.reshape(n, (h // p) * (w // p), c * t * p * p).to(torch.float32)
        per_column = t * p * p  # the columns of one channel
        mean, std = (v.repeat_interleave(per_column) if v.ndim else v for v in (self.mean, self.std))
        return x.sub_(mean).div_(std)  # Qwen's order: subtract, then divide


def _probe_image(height: int, width: int) -> np.ndarray:
    """A fixed uint8 noise image: with every value drawn at random, a wrong row order or temporal repeat in
    the fast path cannot match Qwen's pixel values by chance."""
    rng = np.random.default_rng(height * 100_003 + width)
    return rng.integers(0, 256, (height, width, 3), dtype=np.uint8)


def _rows_in_order(pieces: list, rows: dict[tuple[int, int], torch.Tensor]) -> torch.Tensor:
    """The batch's pixel rows, image after image in sequence order. `pieces` holds per image its (size,
    index) in `rows` (the size groups' (N, rows, D) tensors), or the reference path's rows of a whole sample.
    Consecutive images of one group are taken as one slice, so a batch of one image size (manipulation)
    copies nothing."""
    chunks, run = [], None  # run: [size, first, last + 1] of the group's images being gathered
    for piece in pieces:
        if run is not None and not isinstance(piece, torch.Tensor) and piece == (run[0], run[2]):
            run[2] += 1
            continue
        if run is not None:
            chunks.append(rows[run[0]][run[1] : run[2]].flatten(0, 1))
            run = None
        if isinstance(piece, torch.Tensor):
            chunks.append(piece)
        else:
            run = [piece[0], piece[1], piece[1] + 1]
    if run is not None:
        chunks.append(rows[run[0]][run[1] : run[2]].flatten(0, 1))
    return chunks[0] if len(chunks) == 1 else torch.cat(chunks)
