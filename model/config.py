"""OneVLA's configuration and its named presets, in one place.

A config is frozen dataclasses all the way down, saved as `config.json` in every checkpoint and rebuilt from
it (`config_from_dict`). The action layout is known to the model only through this config (`model/` never
imports `sim/`): its defaults are the unified 11-dim layout of `onevla.sim.contracts`, and `tests/model`
checks them against it.

Presets (`PRESETS`, `make_config`):
- `tiny`: random init, a 1.1M-parameter language model (128 wide, 4 layers), tests, the demo and the hour.
- `small`: random init, tens of millions of parameters.
- `paper`: Qwen2.5-VL-3B-Instruct from a local directory (`backbone.path`), its pretrained ViT, a DiT-B
  head, 224 px images.
The presets trained from scratch use a small CNN vision tower (a ViT trained from random init on a few
hundred demonstrations did not localise objects); the tower is a field on every preset, so the ViT
comparison can be rerun with `vision.tower=qwen_vit` (its 28 px cells need `vision.history_image_size=56`
on the scratch presets). `onevla train` sets every field here as a flag (`--model.vision.tower qwen_vit`,
train/config.py), over the preset's values.
"""

import dataclasses
import json
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path

from onevla.errors import CheckpointError, ConfigError
from onevla.model.tokenizer import BUILTIN

TOWERS = ("cnn", "qwen_vit")
CNN_POSITIONS = ("fourier", "none")  # how CNN tokens carry where in the image they are
SOURCES = ("scratch", "pretrained")
# The task types of observations (the env's `task` key; onevla.sim.contracts.TASK_NAVI / TASK_MANI, which
# `model/` does not import: tests/model checks they are equal).
TASK_NAVI = "navi"
TASK_MANI = "mani"
TASKS = (TASK_NAVI, TASK_MANI)


# The action head's shape (model/action_head.py builds the head from it; kept here, beside the other configs,
# so that a config is read and checked without importing torch).
MAX_HORIZON = 16  # chunks of horizon 1-16


def _require(ok: bool, field: str, value: object, valid: str) -> None:
    if not ok:
        raise ConfigError(f"ActionHeadConfig.{field} = {value!r} is invalid; it must be {valid}")


@dataclass(frozen=True)
class ActionHeadConfig:
    """Shape of the unified action head. The defaults give 7.25M parameters with cond_dim 256 (2.5M of them in
    the AdaLN-zero modulation), about 3.3 ms per velocity call at B = 1 on one CPU thread."""

    action_dim: int = 11  # A, the unified action
    horizon: int = 5  # T, chunk length, 1..16
    state_dim: int = 14  # S, length of the proprioceptive state vector fed to the state token
    hidden_size: int = 256  # H, DiT width; even (sinusoidal codes) and a multiple of num_heads
    num_layers: int = 4  # number of DiT blocks
    num_heads: int = 4  # attention heads; hidden_size % num_heads == 0
    mlp_ratio: float = 4.0  # width of the blocks' MLPs as a multiple of hidden_size
    # False: every block is self-attn + cross-attn + MLP. True (GR00T N1): even blocks cross-attn + MLP, odd
    # blocks self-attn + MLP.
    interleave_self_attention: bool = False
    use_state_token: bool = True  # prepend one token encoding the state (B, S) to the action tokens
    num_inference_steps: int = 10  # N, Euler steps from t = 0 (noise) to 1 at sampling, >= 1
    beta_alpha: float = 1.5  # training flow time t = (0.999 - Beta(beta_alpha, beta_beta)) / 0.999
    beta_beta: float = 1.0  # second Beta parameter, > 0
    timestep_scale: float = 1000.0  # t in [0, 1] is scaled by this before its sinusoidal code (GR00T: 1000)

    def __post_init__(self):
        _require(self.action_dim >= 1, "action_dim", self.action_dim, ">= 1")
        _require(1 <= self.horizon <= MAX_HORIZON, "horizon", self.horizon, f"in 1..{MAX_HORIZON}")
        _require(self.state_dim >= 1, "state_dim", self.state_dim, ">= 1")
        _require(
            self.hidden_size >= 2 and self.hidden_size % 2 == 0,
            "hidden_size",
            self.hidden_size,
            "even and >= 2",
        )
        _require(self.num_layers >= 1, "num_layers", self.num_layers, ">= 1")
        _require(
            self.num_heads >= 1 and self.hidden_size % self.num_heads == 0,
            "num_heads",
            self.num_heads,
            f">= 1 and divide hidden_size = {self.hidden_size}",
        )
        _require(self.mlp_ratio > 0, "mlp_ratio", self.mlp_ratio, "> 0")
        _require(self.num_inference_steps >= 1, "num_inference_steps", self.num_inference_steps, ">= 1")
        _require(self.beta_alpha > 0, "beta_alpha", self.beta_alpha, "> 0")
        _require(self.beta_beta > 0, "beta_beta", self.beta_beta, "> 0")
        _require(self.timestep_scale > 0, "timestep_scale", self.timestep_scale, "> 0")

    @property
    def num_tokens(self) -> int:
        """Tokens the DiT runs over: the optional state token, then the T action tokens."""
        return self.horizon + int(self.use_state_token)


@dataclass(frozen=True)
class BackboneConfig:
    """The Qwen2.5-VL language model (and, for the ViT tower, its vision encoder sizes when from scratch).

    The sizes build a scratch backbone; a pretrained one has its own, which the model records here, so a
    saved config.json always describes the backbone in qwen2_5_vl_config.json (see modeling.QWEN_FIELDS)."""

    source: str = "scratch"  # scratch: random init from the sizes below; pretrained: from_pretrained(path)
    path: str = ""  # local directory of a Qwen2.5-VL checkpoint (source=pretrained); nothing downloads
    tokenizer: str = BUILTIN  # "builtin" (the shipped byte-level BPE) or a local directory
    hidden_size: int = 256  # width of the language model
    num_layers: int = 4  # decoder layers
    num_heads: int = 4  # attention heads (hidden_size % num_heads == 0)
    num_kv_heads: int = 2  # key/value heads, grouped-query attention (num_heads % num_kv_heads == 0)
    intermediate_size: int = 1024  # MLP width
    rope_theta: float = 10000.0  # rotary base
    mrope_section: tuple[int, int, int] = (8, 12, 12)  # M-RoPE split of head_dim / 2 into (t, h, w)
    max_position_embeddings: int = 4096  # longest sequence
    vit_depth: int = 3  # scratch Qwen ViT (vision.tower=qwen_vit): blocks
    vit_hidden_size: int = 128  # scratch Qwen ViT width
    vit_heads: int = 4  # scratch Qwen ViT heads
    gradient_checkpointing: bool = False  # recompute activations in backward (the paper preset on GPUs)

    def __post_init__(self):
        _choice("backbone.source", self.source, SOURCES)
        if self.source == "pretrained" and not self.path:
            raise ConfigError("backbone.path must name a local Qwen2.5-VL directory when source=pretrained")
        for name in ("hidden_size", "num_layers", "num_heads", "num_kv_heads", "intermediate_size"):
            _positive(f"backbone.{name}", getattr(self, name))
        if self.hidden_size % self.num_heads:
            raise ConfigError(
                f"backbone.hidden_size ({self.hidden_size}) must be a multiple of backbone.num_heads "
                f"({self.num_heads})"
            )
        if self.num_heads % self.num_kv_heads:
            raise ConfigError(
                f"backbone.num_heads ({self.num_heads}) must be a multiple of backbone.num_kv_heads "
                f"({self.num_kv_heads})"
            )
        head_dim = self.hidden_size // self.num_heads
        if self.source == "scratch" and sum(self.mrope_section) * 2 != head_dim:
            raise ConfigError(
                f"backbone.mrope_section {self.mrope_section} must sum to head_dim / 2 = {head_dim // 2} "
                f"(hidden_size {self.hidden_size} / num_heads {self.num_heads} / 2)"
            )
        if self.vit_hidden_size % self.vit_heads:
            raise ConfigError(
                f"backbone.vit_hidden_size ({self.vit_hidden_size}) must be a multiple of backbone.vit_heads"
            )


@dataclass(frozen=True)
class VisionConfig:
    """The vision tower and the image sizes the processor prepares for it."""

    tower: str = "cnn"  # cnn: small CNN whose token grid fills the image-pad positions; qwen_vit: Qwen's ViT
    image_size: int = 112  # [px] side of the current frames (rendered at this size; multiple of the cell)
    history_image_size: int = 48  # [px] side of navigation history frames (56 gives 4 ViT tokens)
    cnn_channels: tuple[int, ...] = (32, 64, 128, 256)  # CNN stages; four stride-2 stages: 16 px per token
    # fourier: each CNN token gets a learned projection of Fourier features of its cell's normalised (x, y),
    # so the head's cross-attention can read where an object is; none: position only through M-RoPE
    cnn_position: str = "fourier"

    def __post_init__(self):
        _choice("vision.tower", self.tower, TOWERS)
        _choice("vision.cnn_position", self.cnn_position, CNN_POSITIONS)
        cell = self.cell
        for name in ("image_size", "history_image_size"):
            size = getattr(self, name)
            if size <= 0 or size % cell:
                raise ConfigError(
                    f"vision.{name} must be a positive multiple of {cell} px for the {self.tower} tower "
                    f"(one visual token per {cell} px cell); got {size}"
                )
        if self.tower == "cnn" and len(self.cnn_channels) != 4:
            raise ConfigError(f"vision.cnn_channels needs 4 stages (16 px cells); got {self.cnn_channels}")

    @property
    def patch_size(self) -> int:
        """[px] the processor's patch: 14 for Qwen's ViT; 8 for the CNN, so a merged 2x2 cell is 16 px."""
        return 14 if self.tower == "qwen_vit" else 8

    @property
    def cell(self) -> int:
        """[px] side of the image area behind one visual token (patch x the 2x2 merge)."""
        return 2 * self.patch_size


@dataclass(frozen=True)
class LossConfig:
    """L = lambda_action L_action + lambda_text L_text + lambda_vlm L_vlm."""

    lambda_action: float = 1.0  # flow-matching loss on the unified action
    lambda_text: float = 0.1  # next-token cross-entropy over the <text>...</text> span of embodied samples
    lambda_vlm: float = 0.1  # cross-entropy over the answers of VQA samples
    stop_weight: float = 5.0  # weight of the STOP dim in navigation samples (STOP is ~1 label in 50)
    other_dims_weight: float = 0.01  # weight of the other task's (padding) dims: near zero, keeps them ~0
    supervise_padded_chunk: bool = True  # supervise chunk steps padded past an episode's end
    noise_draws: int = 1  # flow-noise draws per sample per step (the backbone runs once for all of them)
    # Auxiliary keypoint maps: where the sample's objects and the tool centre (manipulation), or the way on
    # along its path (navigation), are in its first camera's current image (OneVLAConfig.keypoint_dim
    # numbers), supervised on the language model's states at that image's tokens (OneVLA.compute_loss).
    lambda_keypoints: float = 0.0
    # Training only: per-sample probability that the head's state token gets the mean state (0 after
    # normalisation), so the actions cannot be read off the proprioception and the instruction alone.
    state_dropout: float = 0.0

    def __post_init__(self):
        for name in ("lambda_action", "lambda_text", "lambda_vlm", "lambda_keypoints", "stop_weight",
                     "other_dims_weight"):  # fmt: skip
            if getattr(self, name) < 0:
                raise ConfigError(f"loss.{name} must be >= 0; got {getattr(self, name)}")
        _positive("loss.noise_draws", self.noise_draws)
        if not 0 <= self.state_dropout < 1:
            raise ConfigError(f"loss.state_dropout must be a probability in [0, 1); got {self.state_dropout}")


@dataclass(frozen=True)
class ActionLayout:
    """The unified action as the model knows it (11 dims): which dims are whose."""

    nav_dims: tuple[int, ...] = (0, 1, 2, 3)  # p_forward, p_turn_left, p_turn_right, p_stop: one-hot
    mani_dims: tuple[int, ...] = (4, 5, 6, 7, 8, 9, 10)  # dx dy dz droll dpitch dyaw gripper
    stop_dim: int = 3  # navigation STOP
    delta_dims: tuple[int, ...] = (4, 5, 6, 7, 8, 9)  # normalised from [q01, q99] to [-1, 1]
    gripper_dim: int = 10  # absolute command in [-1, 1], left as is


@dataclass(frozen=True)
class OneVLAConfig:
    """Everything that determines a OneVLA model and its processor."""

    preset: str = "tiny"  # the preset it was made from (a record; fields below are what count)
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    vision: VisionConfig = field(default_factory=VisionConfig)
    head: ActionHeadConfig = field(default_factory=ActionHeadConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    layout: ActionLayout = field(default_factory=ActionLayout)
    # Observation images each task type feeds the model, in this order (checked against every dataset at
    # load time and every observation): each task's first camera carries its keypoint maps, navigation's
    # first gives the history frames. A config.json of one camera list (`cameras`, written before cameras
    # were per task) reads as manipulation's.
    mani_cameras: tuple[str, ...] = ("third_person",)
    nav_cameras: tuple[str, ...] = ("ego",)  # navigation's observation images (see mani_cameras)
    max_history_frames: int = 8  # navigation: earlier frames shown, chosen by history_indices
    use_state: bool = True  # feed the proprioceptive state to the head as a token
    keypoint_dim: int = 6  # (x, y) per keypoint: one map each (loss.lambda_keypoints; 0: no keypoint head)
    max_new_text_tokens: int = 96  # generate(): text tokens before </text> is forced
    system_prompt: str = ""  # optional system turn before the user's (empty: none)

    def __post_init__(self):
        _choice("preset", self.preset, (*PRESETS, "custom"))
        for name in ("mani_cameras", "nav_cameras"):
            cameras = getattr(self, name)
            if not cameras or len(set(cameras)) != len(cameras):
                raise ConfigError(f"{name} must name observation images, each once; got {cameras}")
        if self.max_history_frames < 0:
            raise ConfigError(f"max_history_frames must be >= 0; got {self.max_history_frames}")
        if self.keypoint_dim < 0:
            raise ConfigError(f"keypoint_dim must be >= 0; got {self.keypoint_dim}")
        _positive("max_new_text_tokens", self.max_new_text_tokens)
        nav, mani = self.layout.nav_dims, self.layout.mani_dims
        if max(nav + mani) >= self.head.action_dim or len(set(nav) | set(mani)) != len(nav + mani):
            raise ConfigError(
                f"layout dims must be disjoint and inside head.action_dim={self.head.action_dim}; got "
                f"nav {self.layout.nav_dims}, mani {self.layout.mani_dims}"
            )
        if self.head.use_state_token and not self.use_state:
            raise ConfigError("head.use_state_token needs use_state=True (the token is made from the state)")

    def cameras(self, task: str) -> tuple[str, ...]:
        """The observation images a sample of task type `task` (TASK_MANI or TASK_NAVI) feeds the model."""
        _choice("task", task, TASKS)
        return self.nav_cameras if task == TASK_NAVI else self.mani_cameras


def _choice(name: str, value, valid: tuple) -> None:
    if value not in valid:
        raise ConfigError(f"{name} must be one of {', '.join(map(str, valid))}; got {value!r}")


def _positive(name: str, value) -> None:
    if value <= 0:
        raise ConfigError(f"{name} must be positive; got {value}")


PRESETS: dict[str, dict] = {
    # A few million parameters: trains on a laptop CPU in minutes. The language model is half the default
    # width: at the hour's minutes it trains 1.6 times the samples of the 256-wide one and scored 59.4 % on
    # Bridge against 49.0 (studies/hour-narrow.toml; docs/experiments.md).
    "tiny": {
        "backbone": {"hidden_size": 128, "num_heads": 2, "num_kv_heads": 1, "intermediate_size": 512},
        "head": {"hidden_size": 192, "num_layers": 3, "num_heads": 4},
    },
    # Tens of millions of parameters, still from scratch.
    "small": {
        "backbone": {
            "hidden_size": 512,
            "num_layers": 8,
            "num_heads": 8,
            "num_kv_heads": 4,
            "intermediate_size": 2048,
            "mrope_section": (8, 12, 12),
        },
        # At batch 1 the head's N = 10 steps are bound by reading its weights: a head much bigger than
        # this makes a chunk cost more than 1.3 backbone forwards (`onevla bench` chunk_vs_backbone).
        "head": {"hidden_size": 256, "num_layers": 4, "num_heads": 4, "interleave_self_attention": True},
    },
    # The paper's model: Qwen2.5-VL-3B-Instruct (its ViT, tokenizer and sizes from the local directory) and
    # a DiT-B head (768 wide, 12 layers, 12 heads). `backbone.path` must be given.
    "paper": {
        "backbone": {"source": "pretrained", "path": "", "tokenizer": "", "gradient_checkpointing": True},
        "vision": {"tower": "qwen_vit", "image_size": 224, "history_image_size": 56},
        "head": {"hidden_size": 768, "num_layers": 12, "num_heads": 12, "interleave_self_attention": True},
    },
}

_SECTIONS = {"backbone": BackboneConfig, "vision": VisionConfig, "head": ActionHeadConfig,
             "loss": LossConfig, "layout": ActionLayout}  # fmt: skip


def config_from_dict(values: dict) -> OneVLAConfig:
    """A config from nested plain values (config.json, a preset plus overrides). Unknown keys are errors, and
    so is a value of the wrong type (a string where a number belongs, a float for an int, a number for a
    bool): the error names the field, the value and the type the field takes. JSON lists become tuples and
    an int is taken for a float field."""
    if not isinstance(values, dict):
        raise ConfigError(f"a OneVLA config must be an object of fields; got {values!r}")
    values = dict(values)
    if "cameras" in values and "mani_cameras" not in values:  # a config.json of one camera list
        values["mani_cameras"] = values.pop("cameras")
    kwargs = {}
    for key, cls in _SECTIONS.items():
        section = values.pop(key, None) or {}
        if not isinstance(section, dict):
            raise ConfigError(f"{key} must be an object of {cls.__name__} fields; got {section!r}")
        kwargs[key] = cls(**_typed_fields(key, cls, section))
    return OneVLAConfig(**kwargs, **_typed_fields("config", OneVLAConfig, values))


def _typed_fields(where: str, cls, values: dict) -> dict:
    """`values` for dataclass `cls`, each checked against its field's annotation (unknown names refused)."""
    hints = typing.get_type_hints(cls)
    unknown = set(values) - set(hints)
    if unknown:
        raise ConfigError(f"unknown {where} fields {sorted(unknown)}; valid: {', '.join(hints)}")
    prefix = "" if where == "config" else f"{where}."
    return {name: _typed(prefix + name, value, hints[name]) for name, value in values.items()}


def _typed(name: str, value, kind):
    """`value` if it has the annotated type `kind` (tuples from lists, floats from ints), else a ConfigError
    naming the field, the value and the expected type."""
    if typing.get_origin(kind) is tuple:
        args = typing.get_args(kind)
        if not isinstance(value, list | tuple):
            raise _type_error(name, value, kind)
        if len(args) == 2 and args[1] is Ellipsis:
            args = (args[0],) * len(value)
        elif len(value) != len(args):
            raise _type_error(name, value, kind)
        return tuple(_typed(f"{name}[{i}]", v, a) for i, (v, a) in enumerate(zip(value, args, strict=True)))
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise _type_error(name, value, kind)
        return float(value)
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise _type_error(name, value, kind)
        return value
    if kind in (str, bool) and not isinstance(value, kind):
        raise _type_error(name, value, kind)
    return value


# annotation -> (one value, several values), as the type errors name them
_TYPE_NAMES = {int: ("an int", "ints"), float: ("a finite number", "finite numbers"),
               str: ("a string", "strings"), bool: ("true or false", "bools")}  # fmt: skip


def _type_name(kind) -> str:
    """How a message names an annotation: "an int", "a list of 3 ints" (the config's tuples hold one type)."""
    if typing.get_origin(kind) is tuple:
        args = typing.get_args(kind)
        count = "" if args[-1] is Ellipsis else f"{len(args)} "
        return f"a list of {count}{_TYPE_NAMES.get(args[0], ('', str(args[0])))[1]}"
    return _TYPE_NAMES.get(kind, (f"a {kind}",))[0]


def _type_error(name: str, value, kind) -> ConfigError:
    return ConfigError(f"{name} must be {_type_name(kind)}; got {value!r} ({type(value).__name__})")


def read_checkpoint_json(path: str | Path) -> dict:
    """The JSON object a checkpoint file holds (config.json, normalizer.json, train_state.json, ...); a
    CheckpointError naming the file when it is missing, unreadable, cut short or not an object."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path} is missing; a complete checkpoint has it")
    try:
        values = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(
            f"{path} is not valid JSON ({e.msg} at line {e.lineno} column {e.colno}): the file was cut short "
            "or damaged; restore it, or use another checkpoint"
        ) from e
    except (OSError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{path} cannot be read as JSON text: {e}") from e
    if not isinstance(values, dict):
        kind = type(values).__name__
        raise CheckpointError(f"{path} must hold a JSON object; it holds a {kind}: {str(values)[:80]}")
    return values


def config_to_dict(config: OneVLAConfig) -> dict:
    return dataclasses.asdict(config)


def make_config(preset: str, **overrides) -> OneVLAConfig:
    """The named preset with `overrides` merged in: `make_config("paper", backbone={"path": d})`."""
    _choice("preset", preset, tuple(PRESETS))
    merged = {"preset": preset}
    for key, value in {**PRESETS[preset], **overrides}.items():
        if key in _SECTIONS:
            merged[key] = {**PRESETS[preset].get(key, {}), **(value or {})}
        else:
            merged[key] = value
    if preset == "paper" and not merged["backbone"].get("path"):
        raise ConfigError(
            "the paper preset loads Qwen2.5-VL-3B-Instruct from a local directory: give backbone.path"
        )
    if preset == "paper" and not merged["backbone"].get("tokenizer"):
        merged["backbone"]["tokenizer"] = merged["backbone"]["path"]
    return config_from_dict(merged)
