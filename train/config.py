"""Training configuration: one frozen dataclass for a run, named training presets, and the curriculum.

The paper's three stages are data, built by `stages(config)`:
1. manipulation + VQA (L_action on manipulation samples, L_vlm on VQA answers);
2. + navigation (task sampling navigation:manipulation = `nav_share` : 1 - `nav_share`, 6:4 by default);
3. + chain-of-thought (embodied samples carry their CoT with probability `cot_prob`; L_text).
VQA is mixed into every stage at `vqa_share` of the samples. `single_stage` trains the same total steps on
the last stage's mix from the start (the paper's ablation); `tasks` restricts the embodied tasks (the
single-task ablation; `mani` is also what a run on manipulation data alone needs).

Learning rates per module (language model, vision-language merger, vision tower, action head): the paper's
fine-tuning rates for the pretrained `paper` preset; rates that train from random init for `tiny`/`small`
(a randomly initialised tower is never frozen). `TRAIN_PRESETS` holds them, with the rest of
each preset's recipe (batch, steps, warm-up, EMA, noise draws); any field can be overridden on the command
line, and the resolved config is saved as `RUN/train_config.json`.

The model is part of the run's config. `TrainConfig.model` has a flag for every field of the model's config,
`onevla.model.config.OneVLAConfig`, which defines and documents each one: `--model.vision.tower qwen_vit`,
`--model.head.horizon 8`, `--model.backbone.path DIR`. A field left unset takes the preset's value: the
model preset's (`onevla.model.config.PRESETS`), then the training recipe's model settings over it
(`TRAIN_PRESETS[preset]["model"]`). The flags are a form made from OneVLAConfig (`_unset_form`: the same
fields, each `None` until set), not a second list of fields: a command line parsed in one pass cannot
default its flags to the values of a preset named on the same line, so an unset field stays None until
`resolved()` fills it from the preset.
"""

import dataclasses
import inspect
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import tyro

from onevla import outdir
from onevla.errors import ConfigError
from onevla.model.config import OneVLAConfig, config_to_dict, make_config
from onevla.sim import contracts as C
from onevla.train.frames import FRAME_CACHE_MB, check_colour_strength
from onevla.train.order import Mix

PRESETS = ("tiny", "small", "paper")
BOTH_TASKS = "both"  # `tasks`: manipulation and navigation
TASK_CHOICES = (BOTH_TASKS, C.TASK_NAVI, C.TASK_MANI)
DEVICES = ("auto", "cpu", "cuda")
UNSET = "(default: the preset's)"  # how `onevla train --help` shows a model flag's default


def _field_comments(cls) -> dict[str, str]:
    """Each field's comment in `cls`'s source: the comment lines right above the field, then the one after it
    on its line (how the configs document their fields; tyro reads them so from the classes themselves)."""
    names = {f.name for f in dataclasses.fields(cls)}
    comments, above = {}, []
    for line in inspect.getsource(cls).splitlines():
        code, _, trailing = line.partition("  # ")
        name = code.strip().split(":")[0]
        if line.startswith("    # "):
            above.append(line.strip()[2:])
        elif line.startswith("    ") and not line.startswith("     ") and name in names and ":" in code:
            comments[name] = " ".join([*above, trailing.strip()]).strip()
            above = []
        else:
            above = []
    return comments


def _unset_form(cls, omit: tuple[str, ...] = ()) -> type:
    """`cls` as the command line sets it: a frozen dataclass of the same fields (its dataclass sections nested
    alike, fields in `omit` left out), each field `T | None` and None until set, its help `cls`'s comment.
    Made from `cls`, so each field stays defined and documented once, in `cls`."""
    hints = typing.get_type_hints(cls)
    comments = _field_comments(cls)
    fields = []
    for f in dataclasses.fields(cls):
        if f.name in omit:
            continue
        kind = hints[f.name]
        if dataclasses.is_dataclass(kind):
            section = _unset_form(kind)
            fields.append((f.name, section, field(default_factory=section)))
        else:
            flag = tyro.conf.arg(help=comments.get(f.name), help_behavior_hint=UNSET)
            fields.append((f.name, Annotated[kind | None, flag], None))
    form = dataclasses.make_dataclass(f"{cls.__name__}Flags", fields, frozen=True,
                                      namespace={"__doc__": cls.__doc__})  # fmt: skip
    form.__module__ = __name__
    return form


# `TrainConfig.model`: every OneVLAConfig field but `preset` (the run's `preset` names it), None until set
ModelOverrides = _unset_form(OneVLAConfig, omit=("preset",))


def model_overrides(**values) -> ModelOverrides:
    """`TrainConfig.model` from nested values, as `make_config` takes its overrides (the Python form of the
    `--model.*` flags): `model_overrides(vision={"image_size": 32}, mani_cameras=("third_person", "wrist"))`.
    An unknown field is a ConfigError listing the valid ones; the values are checked when the model config
    is made (at the latest when the TrainConfig is)."""
    return _overrides(ModelOverrides, values, "model")


def _overrides(form: type, values: dict, where: str):
    names = [f.name for f in dataclasses.fields(form)]
    unknown = sorted(set(values) - set(names))
    if unknown:
        raise ConfigError(f"unknown {where} fields {unknown}; valid: {', '.join(names)}")
    kwargs = {}
    for f in dataclasses.fields(form):
        if f.name not in values:
            continue
        value = values[f.name]
        if dataclasses.is_dataclass(f.type):  # a section: its fields by name
            if not isinstance(value, dict):
                raise ConfigError(f"{where}.{f.name} must be an object of fields; got {value!r}")
            value = _overrides(f.type, value, f"{where}.{f.name}")
        kwargs[f.name] = value
    return form(**kwargs)


def _set_fields(overrides) -> dict:
    """The fields of a ModelOverrides (or of one of its sections) that are set, nested as make_config takes
    them."""
    values = {}
    for f in dataclasses.fields(overrides):
        value = getattr(overrides, f.name)
        if dataclasses.is_dataclass(value):
            value = _set_fields(value) or None
        if value is not None:
            values[f.name] = value
    return values


def dotted(values: dict, prefix: str = "") -> dict:
    """Nested config values by dotted name: {"model.vision.tower": "cnn", ...} (how a resume names what
    changed, and the `--model.*` flags' spelling)."""
    flat = {}
    for key, value in values.items():
        if isinstance(value, dict):
            flat.update(dotted(value, f"{prefix}{key}."))
        else:
            flat[prefix + key] = value
    return flat


def merged(base: dict, top: dict) -> dict:
    """Nested config values `top` over `base`, section by section (as make_config merges a preset)."""
    out = dict(base)
    for key, value in top.items():
        old = out.get(key)
        out[key] = merged(old, value) if isinstance(value, dict) and isinstance(old, dict) else value
    return out


@dataclass(frozen=True)
class TrainConfig:
    """One training run. Fields left at None take the preset's value (TRAIN_PRESETS), and so do the model's
    (`model`); `resolved()` fills them all."""

    preset: str = "tiny"  # model and recipe preset: tiny | small | paper
    # The model: a flag for every field of onevla.model.config.OneVLAConfig, which documents them
    # (`--model.vision.tower qwen_vit`, `--model.head.horizon 8`, `--model.backbone.path DIR` for the paper
    # preset). Unset: the preset's value (the model preset, then TRAIN_PRESETS' model settings over it).
    model: ModelOverrides = field(default_factory=ModelOverrides)
    data: tuple[str, ...] = ()  # dataset roots (LeRobot v3, written by `onevla generate`), each once
    out: str = "runs/train"  # run directory: checkpoints, metrics.jsonl, tb/, train_config.json
    # Total optimiser steps over all stages: the curriculum and the learning-rate schedule are planned over
    # them, so a resume keeps them (`extend_steps` trains a finished run further).
    steps: int | None = None
    resume: bool = False  # continue the run in `out` from its last complete checkpoint
    # Train a finished run further (implies `resume`): continue the run in `out` from its last checkpoint,
    # which must have reached `steps`, to step steps + extend_steps. The count is past `steps` in all, not
    # per command: the same command rerun continues the same extension after a kill and leaves it as it is
    # once done. The extra steps train the last stage's mix (stage 3, with chain-of-thought; or the single
    # stage) at the cosine's floor, min_lr_ratio x each group's rate, held constant: no new warm-up and no
    # new decay, so extending by 2 and then to 4 equals extending to 4 at once. The EMA, the data order,
    # augmentation and flow noise continue by step as in a longer run (the same seed); checkpoints continue
    # the step numbering (every save_every steps and the new last one) and the earlier ones stay. Every other
    # setting must be the run's own, as for --resume. None: train to `steps`.
    extend_steps: int | None = None
    single_stage: bool = False  # all steps on the final stage's mix (the paper's ablation)
    # both | navi | mani: which embodied tasks train (mani or navi alone: the single-task ablation); None:
    # the tasks the --data datasets hold (both when there are manipulation and navigation datasets).
    tasks: str | None = None
    batch_size: int | None = None  # global batch (all ranks and accumulation steps together)
    grad_accum: int = 1  # micro-batches per rank per step
    # Each micro-batch runs as up to this many groups of samples of similar length, each padded to its own
    # longest (OneVLAProcessor.groups; the loss is the whole micro-batch's). 1: one padded batch.
    length_groups: int = 3
    lr_language_model: float | None = None  # AdamW rate of the Qwen2.5-VL language model (and tied lm_head)
    lr_merger: float | None = None  # the vision-language merger (Qwen's patch merger; the CNN's projection)
    lr_vision: float | None = None  # the vision tower (ViT blocks or the CNN's convolutions)
    lr_head: float | None = None  # the flow-matching action head
    weight_decay: float = 0.01  # AdamW decoupled weight decay (not on biases and norms)
    warmup_steps: int | None = None  # linear warm-up, then cosine decay to min_lr_ratio * rate
    min_lr_ratio: float = 0.1  # the cosine's floor as a fraction of each group's rate
    grad_clip: float = 1.0  # max global grad norm (0: off)
    ema_decay: float | None = None  # EMA of the weights, saved beside the raw ones (0: off)
    nav_share: float = 0.6  # navigation's share of embodied samples when both tasks train (6:4)
    # VQA's share of all samples in every stage (0: none), and stage 3's probability that an embodied sample
    # carries its chain of thought; None: the preset's (tiny 0 and 0, small and paper the paper's mix).
    vqa_share: float | None = None
    cot_prob: float | None = None
    stage_fractions: tuple[float, float, float] = (0.4, 0.3, 0.3)  # share of steps of stages 1, 2, 3
    augment_px: int = 4  # +-px random shift of every training image (DrQ); 0: off
    # Colour jitter of every training image: brightness, contrast and saturation each scaled by a factor in
    # [1 - s, 1 + s], one draw per sample for all its images (train/frames.py); 0: off (0.3 at the hour: no
    # success gained on the benchmark or on `full` layouts, docs/experiments.md, studies/hour-colour.toml).
    augment_colour: float = 0.0
    frame_cache_mb: int = FRAME_CACHE_MB  # [MiB] decoded images held per process (fits the demo); 0: off
    # Batches through the processor's fast path (cached prompts, batched pixels); False: the per-sample Qwen
    # processor, the reference it equals bit for bit (model/processor.py), for comparison.
    fast_processor: bool = True
    val_episodes: float = 0.05  # held-out share of each dataset's episodes (at least one each)
    val_every: int | None = None  # validate every K steps (and at the end); 0: only at the end
    val_batches: int = 2  # validation batches of batch_size samples per kind
    save_every: int | None = None  # checkpoint every K steps (and at the end)
    log_every: int = 10  # metrics.jsonl / TensorBoard every K steps
    seed: int = 0  # data order, augmentation, flow noise and init all follow from it
    device: str = "auto"  # auto (cuda if available) | cpu | cuda
    threads: int = 0  # torch threads per process (0: torch's default)
    bf16: bool = True  # bf16 autocast on CUDA (ignored on a CPU)
    progress: bool = True  # progress bar with loss, samples/s and ETA
    tensorboard: bool = True  # TensorBoard scalars in out/tb

    def __post_init__(self):
        outdir.check_kind(self.out, "training run")
        if self.preset not in PRESETS:
            raise ConfigError(f"preset must be one of {', '.join(PRESETS)}; got {self.preset!r}")
        if self.tasks is not None and self.tasks not in TASK_CHOICES:
            raise ConfigError(f"tasks must be one of {', '.join(TASK_CHOICES)}; got {self.tasks!r}")
        if self.device not in DEVICES:
            raise ConfigError(f"device must be one of {', '.join(DEVICES)}; got {self.device!r}")
        for name in ("steps", "batch_size"):
            value = getattr(self, name)
            if value is not None and value <= 0:
                raise ConfigError(f"{name} must be positive; got {value}")
        if self.extend_steps is not None and self.extend_steps <= 0:
            raise ConfigError(
                f"extend_steps must be positive: the steps a finished run trains past --steps (leave it out "
                f"to train to --steps); got {self.extend_steps}"
            )
        for name in ("grad_accum", "length_groups", "log_every", "val_batches"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"{name} must be positive; got {getattr(self, name)}")
        for name in ("lr_language_model", "lr_merger", "lr_vision", "lr_head", "warmup_steps", "ema_decay",
                     "val_every", "save_every"):  # fmt: skip
            value = getattr(self, name)
            if value is not None and value < 0:
                raise ConfigError(f"{name} must be >= 0; got {value}")
        for name in ("nav_share", "vqa_share", "cot_prob", "min_lr_ratio"):
            if getattr(self, name) is not None and not 0 <= getattr(self, name) <= 1:
                raise ConfigError(f"{name} must be in [0, 1]; got {getattr(self, name)}")
        if self.vqa_share == 1:
            raise ConfigError("vqa_share must be below 1: some samples must train actions")
        if self.ema_decay is not None and self.ema_decay >= 1:
            raise ConfigError(f"ema_decay must be in [0, 1); got {self.ema_decay}")
        if len(self.stage_fractions) != 3 or min(self.stage_fractions) < 0 or sum(self.stage_fractions) <= 0:
            raise ConfigError(f"stage_fractions must be 3 non-negative shares; got {self.stage_fractions}")
        if self.grad_clip < 0 or self.weight_decay < 0 or self.augment_px < 0 or self.threads < 0:
            raise ConfigError("grad_clip, weight_decay, augment_px and threads must be >= 0")
        check_colour_strength(self.augment_colour)
        if self.frame_cache_mb < 0:
            raise ConfigError(
                f"frame_cache_mb is the decoded-frame cache's size in MiB, >= 0 ({FRAME_CACHE_MB} "
                f"holds the demo's dataset; 0: decode every image on every draw); got {self.frame_cache_mb}"
            )
        if not 0 < self.val_episodes < 1:
            raise ConfigError(f"val_episodes must be a share in (0, 1); got {self.val_episodes}")
        seen: dict[Path, str] = {}  # resolved root -> as given: `runs/d`, `./runs/d/` and a link are one
        for root in self.data:
            resolved = Path(root).resolve()
            if resolved in seen:
                raise ConfigError(
                    f"data lists the dataset {resolved} twice (as {seen[resolved]!r} and {root!r}); give "
                    f"each dataset once (one listed twice would be sampled twice as often, silently)"
                )
            seen[resolved] = root
        self.model_config()  # a model field that does not fit fails here, at parse time

    def model_config(self) -> OneVLAConfig:
        """The OneVLA config this run trains: the preset's, the recipe's model settings over it, then the
        fields set in `model`. One that does not fit is a ConfigError naming the field."""
        overrides = merged(TRAIN_PRESETS[self.preset]["model"], _set_fields(self.model))
        try:
            return make_config(self.preset, **overrides)
        except ConfigError as e:
            raise ConfigError(f"model config (--model.*): {e}") from None

    def resolved(self) -> "TrainConfig":
        """The config with every None replaced by its preset's value, every model field included."""
        recipe = TRAIN_PRESETS[self.preset]
        filled = {k: recipe[k] for k, v in dataclasses.asdict(self).items() if v is None and k in recipe}
        model = config_to_dict(self.model_config())
        del model["preset"]  # the run's own `preset`
        return dataclasses.replace(self, **filled, model=model_overrides(**model))

    @property
    def total_steps(self) -> int:
        """The step a resolved config trains to: `steps`, and `extend_steps` past them when given."""
        return self.steps + (self.extend_steps or 0)


# The recipe of each preset. tiny/small: from random init (the recipe that trained a from-scratch prototype
# on a CPU: 4 noise draws, 100 warm-up steps, EMA, grad clip 1); the backbone trains at a
# lower rate than the head (at the head's rate the random-init language model's features move faster than
# the head can follow). tiny's batch 16: at equal minutes half of batch 32 won on Bridge at 25 and at 40
# minutes (docs/experiments.md, the recipe study). tiny trains only action samples (no VQA, no chain of
# thought): at the hour's minutes they scored 49.0 % on Bridge against the paper's co-training's 42.7
# (studies/hour-actions.toml); small and paper keep the paper's mix (PAPER_CO_TRAINING), which
# `--vqa-share 0.1 --cot-prob 0.5` gives tiny. tiny's 8710 steps are the hour on 2 cores of its model (the
# 128-wide language model, timed side by side with the 256-wide one's 5450 steps: studies/hour-narrow.toml).
# paper: the OneVLA paper's fine-tuning rates for a pretrained backbone. lambda_keypoints: tiny/small learn
# to find objects from a direct signal (a KL divergence per keypoint map, a few nats at init, so weight 1
# puts it beside the action loss); the paper preset trains as the paper does, without it.
# `model`: values for the model's fields (loss.noise_draws, loss.lambda_keypoints), over the model preset's
# and under the command line's.
PAPER_CO_TRAINING = dict(vqa_share=0.1, cot_prob=0.5)  # the paper's VQA share and stage 3's chain of thought
TRAIN_PRESETS: dict[str, dict] = {
    "tiny": dict(steps=8710, batch_size=16, lr_language_model=5e-4, lr_merger=1e-3, lr_vision=1e-3,
                 lr_head=1e-3, warmup_steps=100, ema_decay=0.999, val_every=500, save_every=500,
                 vqa_share=0.0, cot_prob=0.0, model={"loss": {"noise_draws": 4, "lambda_keypoints": 1.0}}),
    "small": dict(steps=10000, batch_size=64, lr_language_model=3e-4, lr_merger=6e-4, lr_vision=6e-4,
                  lr_head=6e-4, warmup_steps=300, ema_decay=0.999, val_every=1000, save_every=1000,
                  **PAPER_CO_TRAINING, model={"loss": {"noise_draws": 4, "lambda_keypoints": 1.0}}),
    "paper": dict(steps=30000, batch_size=256, lr_language_model=4e-5, lr_merger=1e-5, lr_vision=1e-5,
                  lr_head=1e-4, warmup_steps=1000, ema_decay=0.9999, val_every=2000, save_every=2000,
                  **PAPER_CO_TRAINING, model={"loss": {"noise_draws": 4, "lambda_keypoints": 0.0}}),
}  # fmt: skip


@dataclass(frozen=True)
class Stage:
    """One curriculum stage: its steps, its sampling mix, whether CoT rides along, and its loss weights."""

    name: str
    steps: int  # optimiser steps of this stage
    mix: Mix  # sampling weights per kind
    cot_prob: float  # probability an embodied sample carries its chain of thought
    lambda_text: float  # weight of L_text (0 when no CoT is shown)
    lambda_vlm: float  # weight of L_vlm


def tasks_held(task_types: list[str]) -> str:
    """The `tasks` value that trains every task type in `task_types` (the datasets' types)."""
    held = set(task_types)
    return BOTH_TASKS if len(held) > 1 else held.pop()


def stages(config: TrainConfig, lambda_text: float = 0.1, lambda_vlm: float = 0.1) -> list[Stage]:
    """The curriculum of a resolved config: three stages (or one with `single_stage`), steps summing to
    `config.steps`. Stage 2 adds navigation and stage 3 chain-of-thought; with `tasks=mani` stage 2 has the
    first stage's mix (there is nothing to add), with `tasks=navi` stage 1 trains navigation + VQA."""
    total = config.steps
    tasks = config.tasks or BOTH_TASKS  # None: the trainer sets it from the datasets before it calls this
    nav = {BOTH_TASKS: config.nav_share, C.TASK_NAVI: 1.0, C.TASK_MANI: 0.0}[tasks]
    embodied = 1 - config.vqa_share
    first_nav = 1.0 if tasks == C.TASK_NAVI else 0.0
    mix1 = Mix(mani=embodied * (1 - first_nav), navi=embodied * first_nav, vqa=config.vqa_share)
    mix2 = Mix(mani=embodied * (1 - nav), navi=embodied * nav, vqa=config.vqa_share)
    if config.single_stage:
        return [Stage(_stage_name("single", mix2, config.cot_prob), total, mix2, config.cot_prob, lambda_text,
                      lambda_vlm)]  # fmt: skip
    shares = [f / sum(config.stage_fractions) for f in config.stage_fractions]
    steps = [round(total * s) for s in shares[:2]]
    steps.append(total - sum(steps))
    return [
        Stage(_stage_name("1", mix1, 0.0), steps[0], mix1, 0.0, 0.0, lambda_vlm),
        Stage(_stage_name("2", mix2, 0.0), steps[1], mix2, 0.0, 0.0, lambda_vlm),
        Stage(
            _stage_name("3", mix2, config.cot_prob), steps[2], mix2, config.cot_prob, lambda_text, lambda_vlm
        ),
    ]


def _stage_name(prefix: str, mix: Mix, cot_prob: float) -> str:
    """What a stage trains, as logs and the progress bar name it: "1-mani+vqa", "2-mani+navi+vqa",
    "3-mani+navi+vqa+cot" (the kinds of its mix, then chain-of-thought when it rides along)."""
    kinds = [kind for kind, weight in mix.weights().items() if weight > 0]
    return f"{prefix}-" + "+".join(kinds + (["cot"] if cot_prob > 0 else []))


def stage_at(plan: list[Stage], step: int) -> tuple[int, Stage]:
    """(index, stage) that trains optimiser step `step` (0-based)."""
    end = 0
    for i, stage in enumerate(plan):
        end += stage.steps
        if step < end:
            return i, stage
    return len(plan) - 1, plan[-1]
