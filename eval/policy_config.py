"""How a checkpoint is turned into actions: the options of `onevla eval --checkpoint.*` and `onevla serve`.

Kept apart from checkpoint_policy.py, which loads the model, so that the command line is built without
importing torch.
"""

from dataclasses import dataclass

from onevla.errors import ConfigError

WEIGHTS = ("ema", "raw")


@dataclass(frozen=True)
class PolicyConfig:
    """How a checkpoint is turned into actions. Checked here; `execute` also against the model's horizon."""

    # k: actions run from each chunk before replanning, 1..T (ignored with ensemble). 1: replan at every step,
    # which doubled the tiny model's Bridge success against 2 (docs/experiments.md, the acting study)
    execute: int = 1
    ensemble: bool = False  # ACT temporal ensembling: replan every step, average the overlapping chunks
    ensemble_decay: float = 0.1  # m >= 0: chunk i (0 = oldest covering the step) weighs exp(-m * i)
    binarize_gripper: bool = True  # manipulation: gripper -> -1 (closed) / +1 (open) by sign (0 -> open)
    stop_threshold: float | None = None  # navigation, in [0, 1]: STOP when p_stop >= it, else argmax of the
    # other three commands; None: plain argmax over dims 0-3
    cot: bool = False  # generate chain-of-thought text before each chunk (model.generate); kept in .texts
    weights: str = "ema"  # ema: ema.safetensors if present, else model.safetensors (warned); raw: the latter
    blind: bool = False  # every image (and history frame) zeroed before the model sees it: the blind baseline
    num_steps: int | None = None  # denoising (Euler) steps, >= 1; None: the model's (required with cot)
    # noise draws per model call, averaged (>= 1). Navigation's target is a one-hot, so one draw is a sampled
    # command (STOP at its base rate of about 1 in 50 at every step) and the mean of many estimates each
    # command's probability: its argmax is the most probable command and `stop_threshold` a probability
    draws: int = 1
    device: str = "cpu"  # torch device of the model
    threads: int = 1  # torch threads in this process (eval workers: 1), >= 1

    def __post_init__(self):
        if self.execute < 1:
            raise ConfigError(f"execute must be in 1..T (the model's chunk horizon); got {self.execute}")
        if not self.ensemble_decay >= 0:
            raise ConfigError(f"ensemble_decay must be >= 0 (0: plain mean); got {self.ensemble_decay}")
        if self.stop_threshold is not None and not 0 <= self.stop_threshold <= 1:
            raise ConfigError(f"stop_threshold must be None or in [0, 1]; got {self.stop_threshold}")
        if self.weights not in WEIGHTS:
            raise ConfigError(f"weights must be one of {', '.join(WEIGHTS)}; got {self.weights!r}")
        if self.draws < 1:
            raise ConfigError(f"draws must be >= 1 (noise draws averaged per model call); got {self.draws}")
        if self.num_steps is not None and self.num_steps < 1:
            raise ConfigError(f"num_steps must be None (the model's) or >= 1; got {self.num_steps}")
        if self.cot and self.num_steps is not None:
            raise ConfigError(
                "num_steps must be None with cot=True: model.generate always uses the model's own denoising "
                "steps (head.num_inference_steps)"
            )
        if self.threads < 1:
            raise ConfigError(f"threads must be >= 1; got {self.threads}")
        if not self.device:
            raise ConfigError("device must name a torch device (cpu, cuda, cuda:0)")
