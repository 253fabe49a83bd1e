"""`onevla demo`: the whole loop on the embedded default, as the README's main job.

1. record Bridge demonstrations with the scripted expert (DART-perturbed) into `OUT/data`;
2. train the tiny OneVLA on them through the manipulation stages (`--tasks mani`: stage 1 manipulation +
   VQA, stage 2 the same mix, stage 3 adds chain-of-thought) into `OUT/train`;
3. evaluate the trained checkpoint closed loop on the benchmark split (24 configurations per task), beside
   the blind policy (the same checkpoint, images blanked), the expert and random actions, under SimplerEnv's
   protocol (`--protocol simpler`: its caps 60/60/60/120 and grasp test; docs/protocols.md) into
   `OUT/eval` (`OUT/eval-onevla` under `--protocol onevla`, the OneVLA release's 120 steps for every task);
and print the table. Each phase is resumable: rerunning the command skips what is done (a recorded
dataset, a finished training run, finished episodes). Phase wall times go to `OUT/demo.json`.

The defaults fit 20 minutes on 2 CPU cores (15-18 measured, phases 1.5-2.9 / 9.5-10.5 / 4.0-4.7); the flags
scale every phase up.
"""

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path

from onevla.errors import ConfigError


@dataclass(frozen=True)
class DemoConfig:
    out: str = "runs/demo"  # everything goes under here: data/, train/, eval/, demo.json
    episodes: int = 100  # recording attempts per task (expert failures are not written)
    randomization: str = "low"  # training-split randomisation of the recorded scenes (none | low | full)
    steps: int = 500  # training steps of the tiny preset (batch 32): 9.5-10.5 min on 2 cores
    eval_episodes: int = 24  # benchmark episodes per task for the trained checkpoint
    baseline_episodes: int = 8  # per task for the blind, expert and random rows
    state_dropout: float = 0.0  # training: per-sample probability the state token is blanked
    execute: int = 2  # actions executed from each predicted chunk of 5
    denoise_steps: int = 5  # evaluation: Euler steps of the flow-matching head per chunk (the model's: 10)
    protocol: str = "simpler"  # evaluation protocol: simpler (comparable with SimplerEnv's numbers) | onevla
    max_steps: int | None = None  # evaluation episode cap; None: each task's under the protocol
    workers: int = 2  # processes for recording and for evaluation
    seed: int = 0  # recording seeds start here; the training seed

    def __post_init__(self):
        for name in (
            "episodes",
            "steps",
            "eval_episodes",
            "baseline_episodes",
            "execute",
            "denoise_steps",
            "workers",
        ):
            if getattr(self, name) <= 0:
                raise ConfigError(f"{name} must be positive; got {getattr(self, name)}")
        if self.max_steps is not None and self.max_steps <= 0:
            raise ConfigError(f"max_steps must be positive, or unset (the protocol's); got {self.max_steps}")
        from onevla.sim.contracts import MANI_PROTOCOLS

        if self.protocol not in MANI_PROTOCOLS:  # checked before the 12 minutes of recording and training
            raise ConfigError(f"protocol must be one of {', '.join(MANI_PROTOCOLS)}; got {self.protocol!r}")
        if self.baseline_episodes > self.eval_episodes:
            raise ConfigError("baseline_episodes must not exceed eval_episodes")


def demo(config: DemoConfig) -> dict:
    from onevla.eval.checkpoint_policy import PolicyConfig
    from onevla.eval.evaluate import EvalConfig, evaluate
    from onevla.sim.data.generate import GenerateConfig, generate
    from onevla.train import checkpoint as ckpt
    from onevla.train.config import TrainConfig
    from onevla.train.trainer import train

    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    times: dict[str, float] = {}

    t0 = time.perf_counter()
    data = out / "data"
    generate(GenerateConfig(suite="bridge", episodes=config.episodes, workers=config.workers,
                            seed=config.seed, out=str(data), randomization=config.randomization))  # fmt: skip
    times["generate_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    run = out / "train"
    train_config = TrainConfig(preset="tiny", data=(str(data),), out=str(run), tasks="mani",
                               steps=config.steps, state_dropout=config.state_dropout,
                               seed=config.seed)  # fmt: skip
    last = ckpt.last_checkpoint(run)
    if last is None or json.loads((last / ckpt.TRAIN_STATE).read_text())["step"] < config.steps:
        train(dataclasses.replace(train_config, resume=last is not None))
    times["train_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    evaluated = out / ("eval" if config.protocol == "simpler" else f"eval-{config.protocol}")
    policies = (f"checkpoint:{run}", f"blind:{run}", "expert", "random")
    acting = PolicyConfig(execute=config.execute, num_steps=config.denoise_steps)
    summary = evaluate(EvalConfig(policy=policies, suite="bridge", split="benchmark",
                                  episodes=config.eval_episodes, baseline_episodes=config.baseline_episodes,
                                  workers=config.workers, checkpoint=acting, protocol=config.protocol,
                                  max_steps=config.max_steps, out=str(evaluated)))  # fmt: skip
    times["eval_s"] = time.perf_counter() - t0
    record = {"config": dataclasses.asdict(config), **{k: round(v, 1) for k, v in times.items()}}
    (out / "demo.json").write_text(json.dumps(record, indent=1) + "\n")
    print(f"\ndemo phases: record {times['generate_s'] / 60:.1f} min, train {times['train_s'] / 60:.1f} min, "
          f"evaluate {times['eval_s'] / 60:.1f} min; table in {evaluated / 'table.md'}")  # fmt: skip
    return summary


def demo_main(config: DemoConfig) -> None:
    demo(config)
