"""`onevla ablate`: the paper's two ablations on our benchmark, one command.

Arms, each trained for the same total steps on the same datasets with the same seed (only the curriculum
differs) and with the paper's co-training (VQA in every stage, chain of thought in stage 3, whatever the
preset's own recipe: the curriculum Table 3 ablates is the paper's), then evaluated closed loop on every
suite whose task it trained:
- `mani`: manipulation only (`--tasks mani`), evaluated on Bridge;
- `navi`: navigation only (`--tasks navi`), evaluated on the navigation suites in the data (r2r, rxr);
- `both`: the joint model through the three stages (stage 2's 6:4 navigation:manipulation mix), on all;
- `single-stage`: the joint model trained on the last stage's mix from the first step, on all.
`both` against `mani` and `navi` is the paper's Table 2 (joint vs single-task); `both` against
`single-stage` its Table 3 (three stages vs one). OUT/<arm>/train is each run, OUT/<arm>/eval-<suite> each
evaluation; `OUT/ablation.md` holds the table (success rates with 95 % Wilson intervals; navigation SR and
OSR) and `OUT/ablation.png` the same as bars. It is a study (`onevla study`, tools/study.py) with
these arms fixed: every training run and evaluation resumes, so rerunning the command (after a kill, or with
more arms) trains and evaluates only what is not done yet.
"""

from dataclasses import dataclass

from onevla import outdir
from onevla.errors import ConfigError
from onevla.sim import contracts as C
from onevla.train.config import BOTH_TASKS, PAPER_CO_TRAINING

ARMS = {  # arm -> (TrainConfig.tasks, single_stage)
    C.TASK_MANI: (C.TASK_MANI, False),
    C.TASK_NAVI: (C.TASK_NAVI, False),
    BOTH_TASKS: (BOTH_TASKS, False),
    "single-stage": (BOTH_TASKS, True),
}
STEM = "ablation"  # OUT/ablation.md, .png, .json
TABLE_FILE, PLOT_FILE = f"{STEM}.md", f"{STEM}.png"
NOTE = "both vs mani/navi: the paper's Table 2 (joint vs single-task); both vs single-stage: its Table 3."


@dataclass(frozen=True)
class AblateConfig:
    data: tuple[str, ...] = ()  # dataset roots every arm trains on (a Bridge dataset and navigation ones)
    out: str = "runs/ablate"  # OUT/<arm>/train, OUT/<arm>/eval-<suite>, OUT/ablation.md, OUT/ablation.png
    arms: tuple[str, ...] = tuple(ARMS)  # which arms to run (all four by default)
    preset: str = "tiny"  # model and recipe preset of every arm
    steps: int = 500  # training steps of every arm
    seed: int = 0  # the training seed of every arm
    episodes: int = 24  # closed-loop episodes per task (Bridge: of the benchmark; navigation: val_unseen)
    protocol: str = "simpler"  # Bridge's evaluation protocol, as the demo's: simpler | onevla
    max_steps: int | None = None  # evaluation episode cap; None: each suite's protocol
    execute: int = 1  # actions executed from each predicted chunk (1: replan at every step)
    denoise_steps: int = 5  # Euler steps of the flow-matching head per chunk
    workers: int = 2  # evaluation processes

    def __post_init__(self):
        if not self.data:
            raise ConfigError(
                "data must name the datasets to train on (a Bridge dataset and navigation ones)"
            )
        unknown = [a for a in self.arms if a not in ARMS]
        if unknown or not self.arms:
            raise ConfigError(f"arms must be some of {', '.join(ARMS)}; got {list(self.arms)}")
        for name in ("steps", "episodes", "execute", "denoise_steps", "workers"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"{name} must be positive; got {getattr(self, name)}")
        if self.max_steps is not None and self.max_steps <= 0:
            raise ConfigError(f"max_steps must be positive, or unset (the protocol's); got {self.max_steps}")
        outdir.check_kind(self.out, "ablation directory")


def ablate(config: AblateConfig) -> dict:
    """Train and evaluate every arm not yet done; write and return the table's numbers (arm -> suite ->
    rates)."""
    from onevla.tools.study import Arm, Study, run_study

    arms = tuple(Arm(arm, train={"tasks": ARMS[arm][0], "single_stage": ARMS[arm][1]}) for arm in config.arms)
    train = {"preset": config.preset, **PAPER_CO_TRAINING}
    study = Study(title="Ablations", data=config.data, arms=arms, steps=config.steps, seed=config.seed,
                  train=train, episodes=config.episodes, protocol=config.protocol,
                  max_steps=config.max_steps,
                  acting={"execute": config.execute, "num_steps": config.denoise_steps})  # fmt: skip
    return run_study(study, config.out, config.workers, stem=STEM, note=NOTE)["results"]


def ablate_main(config: AblateConfig) -> None:
    ablate(config)
