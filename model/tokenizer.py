"""Tokenizers: the project's own byte-level BPE for the presets trained from scratch, and the special tokens
every preset adds.

The `tiny` and `small` presets do not use Qwen's 151k-token vocabulary (its embedding table alone would be
ten times the model). They use a byte-level BPE trained with `tokenizers` on the project's own language
(instructions, chain-of-thought, VQA), shipped in `onevla/assets/tokenizer/` and rebuilt deterministically
by `onevla tokenizer`. It carries Qwen-style chat and vision tokens with the same strings as Qwen2.5-VL
(`<|im_start|>`, `<|image_pad|>`, ...), so the real `Qwen2_5_VLProcessor` and language model work with it
unchanged; byte-level BPE encodes any text, so language it was not trained on only costs more tokens.

Every preset, the pretrained `paper` one included, then adds the four OneVLA tokens `<text> </text>
<action> </action>` (`add_onevla_tokens`) and the model resizes its embeddings to the tokenizer's length.
"""

from importlib import resources
from pathlib import Path

from onevla.errors import ConfigError

# Qwen2.5-VL's chat and vision tokens, by their Qwen strings. Ids 0.. in this order in our own tokenizer.
PAD_TOKEN = "<|endoftext|>"
IM_START = "<|im_start|>"
IM_END = "<|im_end|>"  # end of a chat turn: the eos of generation
VISION_START = "<|vision_start|>"
VISION_END = "<|vision_end|>"
IMAGE_PAD = "<|image_pad|>"  # one per visual token of an image
VIDEO_PAD = "<|video_pad|>"
QWEN_SPECIAL_TOKENS = (PAD_TOKEN, IM_START, IM_END, VISION_START, VISION_END, IMAGE_PAD, VIDEO_PAD)

# OneVLA's tokens: reasoning text before actions, `<text>...</text><action>`.
TEXT_START = "<text>"
TEXT_END = "</text>"
ACTION_START = "<action>"
ACTION_END = "</action>"
ONEVLA_TOKENS = (TEXT_START, TEXT_END, ACTION_START, ACTION_END)

BUILTIN = "builtin"  # BackboneConfig.tokenizer value naming the shipped tokenizer
BUILTIN_VOCAB_SIZE = 2048  # BPE merges stop here (before the OneVLA tokens are added)
TOKENIZER_FILE = "tokenizer.json"

# Our chat template, in Qwen2.5-VL's chat format: `<|im_start|>role\n...<|im_end|>\n` turns, each image as
# `<|vision_start|><|image_pad|><|vision_end|>` (the processor expands the pad to one token per visual
# token). Content items are {"type": "image"} or {"type": "text", "text": ...}.
CHAT_TEMPLATE = (
    "{% for message in messages %}"
    "<|im_start|>{{ message['role'] }}\n"
    "{% if message['content'] is string %}{{ message['content'] }}"
    "{% else %}{% for item in message['content'] %}"
    "{% if item['type'] == 'image' %}<|vision_start|><|image_pad|><|vision_end|>"
    "{% else %}{{ item['text'] }}{% endif %}"
    "{% endfor %}{% endif %}"
    "<|im_end|>\n"
    "{% endfor %}"
    "{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)


def builtin_tokenizer_dir() -> Path:
    """The shipped tokenizer's directory inside the installed package (`onevla/assets/tokenizer`)."""
    return Path(str(resources.files("onevla.assets"))) / "tokenizer"


def train_tokenizer(texts: list[str], vocab_size: int = BUILTIN_VOCAB_SIZE):
    """A byte-level BPE `PreTrainedTokenizerFast` trained on `texts`, with the Qwen special tokens at ids
    0-6. The same texts in the same order give the same tokenizer (the trainer is deterministic)."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    if vocab_size < 256 + len(QWEN_SPECIAL_TOKENS):
        raise ConfigError(f"vocab_size must cover the 256 bytes and the special tokens; got {vocab_size}")
    if not texts:
        raise ConfigError("train_tokenizer needs at least one text")
    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        special_tokens=list(QWEN_SPECIAL_TOKENS),
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tok.train_from_iterator(texts, trainer)
    # No bos (as Qwen); eos is the end of a turn; padding has its own id.
    return PreTrainedTokenizerFast(
        tokenizer_object=tok, eos_token=IM_END, pad_token=PAD_TOKEN, chat_template=CHAT_TEMPLATE
    )


def load_tokenizer(source: str):
    """The tokenizer named by a config: `builtin` (shipped) or a local directory with tokenizer files."""
    from transformers import AutoTokenizer, PreTrainedTokenizerFast

    if source == BUILTIN:
        path = builtin_tokenizer_dir() / TOKENIZER_FILE
        if not path.is_file():
            raise ConfigError(f"the shipped tokenizer {path} is missing; rebuild it with `onevla tokenizer`")
        return PreTrainedTokenizerFast(
            tokenizer_file=str(path), eos_token=IM_END, pad_token=PAD_TOKEN, chat_template=CHAT_TEMPLATE
        )
    if not Path(source).is_dir():
        raise ConfigError(f"tokenizer must be {BUILTIN!r} or a local directory; {source!r} is neither")
    return AutoTokenizer.from_pretrained(source, local_files_only=True)


def add_onevla_tokens(tokenizer) -> None:
    """Add `<text> </text> <action> </action>` as special tokens (idempotent); a chat template and the
    vision tokens must already be there."""
    missing = [t for t in QWEN_SPECIAL_TOKENS if t not in tokenizer.get_vocab()]
    if missing:
        raise ConfigError(f"tokenizer lacks the Qwen2.5-VL tokens {missing}; it cannot feed Qwen2.5-VL")
    new = [t for t in ONEVLA_TOKENS if t not in tokenizer.get_vocab()]
    if new:
        tokenizer.add_tokens(new, special_tokens=True)
    if getattr(tokenizer, "chat_template", None) is None:
        tokenizer.chat_template = CHAT_TEMPLATE


def token_id(tokenizer, token: str) -> int:
    """The id of a single token, which must be in the vocabulary."""
    ids = tokenizer.convert_tokens_to_ids([token])
    if ids[0] is None or ids[0] == tokenizer.unk_token_id or token not in tokenizer.get_vocab():
        raise ConfigError(f"token {token!r} is not in the tokenizer's vocabulary")
    return int(ids[0])
