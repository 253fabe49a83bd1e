"""`onevla demo`: the whole loop on the embedded default, as the README's main job.

1. record demonstrations with the scripted experts: Bridge (DART-perturbed) into `OUT/data`, R2R and RxR
   (the shortest-path expert with random commands mixed in) into `OUT/data-r2r` and `OUT/data-rxr`;
2. train one tiny OneVLA on all of them through the paper's three stages with the tiny preset's recipe
   (stage 1 manipulation, stage 2 adds navigation at 6:4 navigation:manipulation, stage 3 the same mix: the
   preset trains no VQA or chain-of-thought samples, train/config.py) into `OUT/train`;
3. evaluate the one checkpoint closed loop on both suites beside the blind policy (the same checkpoint,
   images blanked), the expert and random actions: Bridge on the benchmark split (24 configurations per
   task) under SimplerEnv's protocol (`--protocol simpler`: its caps 60/60/60/120 and grasp test;
   docs/protocols.md) into `OUT/eval` (`OUT/eval-onevla` under `--protocol onevla`, the OneVLA release's
   120 steps for every task); R2R and RxR on val_unseen (unseen houses) under VLN-CE's rules into
   `OUT/eval-r2r` and `OUT/eval-rxr`;
and print the tables. `--suite bridge` or `--suite nav` runs the loop on one world alone (the single-task
recipe: `--tasks mani` or `--tasks navi`). Each phase is resumable: rerunning the command skips what is done
(a recorded dataset, a finished training run, finished episodes). Phase wall times go to `OUT/demo.json`.
The flags scale every phase.
"""

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path

from onevla import outdir
from onevla.errors import ConfigError
from onevla.sim import contracts as C
from onevla.train.config import BOTH_TASKS

SUITES = {"bridge": ("bridge",), "nav": ("r2r", "rxr"), "both": ("bridge", "r2r", "rxr")}  # --suite: recorded
TASKS = {
    "bridge": C.TASK_MANI,
    "nav": C.TASK_NAVI,
    "both": BOTH_TASKS,
}  # --suite -> the training run's --tasks


@dataclass(frozen=True)
class DemoConfig:
    out: str = "runs/demo"  # everything goes under here: data*/, train/, eval*/, demo.json
    suite: str = "both"  # bridge | nav (R2R and RxR) | both: the worlds recorded, trained and evaluated
    # 500 steps of 16 draw about 5100 manipulation and 2900 navigation samples, fewer than these episodes'
    # frames (about 6600 and 10900: 33 a Bridge episode, 54 a path); twice these episodes (the demo's until
    # 2026-12-25) cost 2.9 more of its 20 minutes, and at 850 steps twice the data changed nothing on Bridge.
    episodes: int = 50  # Bridge recording attempts per task (expert failures are not written)
    nav_episodes: int = 100  # navigation recording attempts per suite (R2R and RxR each)
    randomization: str = (
        "low"  # training-split randomisation of the recorded Bridge scenes (none | low | full)
    )
    steps: int = 500  # training steps of the tiny preset (batch 16)
    eval_episodes: int = 24  # episodes per task for the trained checkpoint (Bridge: of the benchmark)
    baseline_episodes: int = 4  # per task for the blind, expert and random rows
    state_dropout: float = 0.0  # training: per-sample probability the state token is blanked
    execute: int = 1  # actions executed from each predicted chunk of 5 (1: replan at every step)
    denoise_steps: int = 5  # evaluation: Euler steps of the flow-matching head per chunk (the model's: 10)
    protocol: str = "simpler"  # Bridge's evaluation protocol: simpler (comparable with SimplerEnv) | onevla
    max_steps: int | None = None  # evaluation episode cap; None: each task's under its protocol
    workers: int = 2  # processes for recording and for evaluation
    seed: int = 0  # recording seeds start here; the training seed

    def __post_init__(self):
        if self.suite not in SUITES:
            raise ConfigError(f"suite must be one of {', '.join(SUITES)}; got {self.suite!r}")
        for name in ("episodes", "nav_episodes", "steps", "eval_episodes", "baseline_episodes", "execute",
                     "denoise_steps", "workers"):  # fmt: skip
            if getattr(self, name) <= 0:
                raise ConfigError(f"{name} must be positive; got {getattr(self, name)}")
        if self.max_steps is not None and self.max_steps <= 0:
            raise ConfigError(f"max_steps must be positive, or unset (the protocol's); got {self.max_steps}")
        from onevla.sim.contracts import MANI_PROTOCOLS

        if self.protocol not in MANI_PROTOCOLS:  # checked before the minutes of recording and training
            raise ConfigError(f"protocol must be one of {', '.join(MANI_PROTOCOLS)}; got {self.protocol!r}")
        if self.baseline_episodes > self.eval_episodes:
            raise ConfigError("baseline_episodes must not exceed eval_episodes")


def data_dir(out: Path, suite: str) -> Path:
    """Where the demo records a suite: OUT/data for Bridge (as before navigation joined), OUT/data-<suite>."""
    return out / ("data" if suite == "bridge" else f"data-{suite}")


def eval_dir(out: Path, suite: str, protocol: str) -> Path:
    """Where the demo evaluates a suite: OUT/eval (Bridge, simpler), OUT/eval-onevla, OUT/eval-<nav suite>."""
    if suite == "bridge":
        return out / ("eval" if protocol == "simpler" else f"eval-{protocol}")
    return out / f"eval-{suite}"


def demo(config: DemoConfig) -> dict[str, dict]:
    """Record, train and evaluate; the evaluation summary of each suite, by suite name."""
    from onevla.eval.evaluate import EvalConfig, evaluate
    from onevla.eval.policy_config import PolicyConfig
    from onevla.sim.recording.generate import GenerateConfig, generate
    from onevla.train.config import TrainConfig, model_overrides
    from onevla.train.trainer import train_to_end

    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    suites = SUITES[config.suite]
    times: dict[str, float] = {}

    t0 = time.perf_counter()
    for suite in suites:
        bridge = suite == "bridge"
        generate(GenerateConfig(suite=suite, episodes=config.episodes if bridge else config.nav_episodes,
                                workers=config.workers, seed=config.seed, out=str(data_dir(out, suite)),
                                **({"randomization": config.randomization} if bridge else {})))  # fmt: skip
    times["generate_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    run = out / "train"
    data = tuple(str(data_dir(out, s)) for s in suites)
    # five checkpoints, so `onevla eval --policy "checkpoint:OUT/train/step-*"` draws its learning curve
    train_config = TrainConfig(preset="tiny", data=data, out=str(run), tasks=TASKS[config.suite],
                               steps=config.steps, seed=config.seed,
                               model=model_overrides(loss={"state_dropout": config.state_dropout}),
                               save_every=max(config.steps // 5, 1))  # fmt: skip
    train_to_end(train_config)
    times["train_s"] = time.perf_counter() - t0

    policies = (f"checkpoint:{run}", f"blind:{run}", "expert", "random")
    acting = PolicyConfig(execute=config.execute, num_steps=config.denoise_steps)
    summaries, tables = {}, []
    for suite in suites:
        t0 = time.perf_counter()
        evaluated = eval_dir(out, suite, config.protocol)
        protocol = {"protocol": config.protocol} if suite == "bridge" else {}  # navigation: VLN-CE's only
        summaries[suite] = evaluate(EvalConfig(
            policy=policies, suite=suite, episodes=config.eval_episodes,
            baseline_episodes=config.baseline_episodes, workers=config.workers, checkpoint=acting,
            max_steps=config.max_steps, out=str(evaluated), **protocol,
        ))  # fmt: skip
        times[f"eval_{suite}_s"] = time.perf_counter() - t0
        tables.append(str(evaluated / "table.md"))
    times["eval_s"] = sum(v for k, v in times.items() if k.startswith("eval_") and k != "eval_s")
    record = {"config": dataclasses.asdict(config), **{k: round(v, 1) for k, v in times.items()}}
    outdir.write_atomic(out / "demo.json", json.dumps(record, indent=1) + "\n")
    print(f"\ndemo phases: record {times['generate_s'] / 60:.1f} min, train {times['train_s'] / 60:.1f} min, "
          f"evaluate {times['eval_s'] / 60:.1f} min; tables in {', '.join(tables)}")  # fmt: skip
    return summaries


def demo_main(config: DemoConfig) -> None:
    demo(config)
