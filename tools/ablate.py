"""`onevla ablate`: the paper's two ablations on our benchmark, one command.

Arms, each trained for the same total steps on the same datasets with the same seed (only the curriculum
differs), then evaluated closed loop on every suite whose task it trained:
- `mani`: manipulation only (`--tasks mani`), evaluated on Bridge;
- `navi`: navigation only (`--tasks navi`), evaluated on the navigation suites in the data (r2r, rxr);
- `both`: the joint model through the three stages (stage 2's 6:4 navigation:manipulation mix), on all;
- `single-stage`: the joint model trained on the last stage's mix from the first step, on all.
`both` against `mani` and `navi` is the paper's Table 2 (joint vs single-task); `both` against
`single-stage` its Table 3 (three stages vs one). OUT/<arm>/train is each run, OUT/<arm>/eval-<suite> each
evaluation; `OUT/ablation.md` holds the table (success rates with 95 % Wilson intervals; navigation SR and
OSR) and `OUT/ablation.png` the same as bars. Every training run and evaluation resumes: rerunning the
command (after a kill, or with more arms) trains and evaluates only what is not done yet.
"""

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

from onevla import outdir
from onevla.errors import ConfigError
from onevla.sim import contracts as C
from onevla.train.config import BOTH_TASKS

ARMS = {  # arm -> (TrainConfig.tasks, single_stage)
    C.TASK_MANI: (C.TASK_MANI, False),
    C.TASK_NAVI: (C.TASK_NAVI, False),
    BOTH_TASKS: (BOTH_TASKS, False),
    "single-stage": (BOTH_TASKS, True),
}
TABLE_FILE = "ablation.md"
PLOT_FILE = "ablation.png"


@dataclass(frozen=True)
class AblateConfig:
    data: tuple[str, ...] = ()  # dataset roots every arm trains on (a Bridge dataset and navigation ones)
    out: str = "runs/ablate"  # OUT/<arm>/train, OUT/<arm>/eval-<suite>, OUT/ablation.md, OUT/ablation.png
    arms: tuple[str, ...] = tuple(ARMS)  # which arms to run (all four by default)
    preset: str = "tiny"  # model and recipe preset of every arm
    steps: int = 500  # training steps of every arm
    seed: int = 0  # the training seed of every arm
    episodes: int = 24  # closed-loop episodes per task (Bridge: of the benchmark; navigation: val_unseen)
    max_steps: int | None = None  # evaluation episode cap; None: each suite's protocol
    execute: int = 2  # actions executed from each predicted chunk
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


def data_suites(roots: tuple[str, ...]) -> dict[str, list[str]]:
    """Task type -> the suites its datasets were recorded from, e.g. {"mani": ["bridge"], "navi": ["r2r",
    "rxr"]}, read from the datasets' episode records."""
    from onevla.sim.data.reader import DatasetReader
    from onevla.sim.registry import get_suite
    from onevla.train.data import recorded_with

    out: dict[str, list[str]] = {}
    for root in roots:
        if not Path(root).is_dir():
            raise ConfigError(
                f"data root {root}: no such directory; give a dataset that `onevla generate` wrote"
            )
        for suite in recorded_with(DatasetReader(root))["suites"]:
            task_type = get_suite(suite).task_type
            out.setdefault(task_type, [])
            if suite not in out[task_type]:
                out[task_type].append(suite)
    return out


def arm_suites(arm: str, suites: dict[str, list[str]]) -> list[str]:
    """The suites arm `arm` is evaluated on: those of the tasks it trains that the data holds."""
    tasks = ARMS[arm][0]
    wanted = (C.TASK_MANI, C.TASK_NAVI) if tasks == BOTH_TASKS else (tasks,)
    return [s for task in wanted for s in suites.get(task, [])]


def ablate(config: AblateConfig) -> dict:
    """Train and evaluate every arm not yet done; write and return the table's numbers."""
    from onevla.eval.evaluate import EvalConfig, evaluate
    from onevla.eval.policy_config import PolicyConfig
    from onevla.train.config import TrainConfig
    from onevla.train.trainer import train_to_end

    out = Path(config.out)
    suites = data_suites(config.data)
    for arm in config.arms:  # checked before hours of training: an arm whose task has no data cannot run
        if not arm_suites(arm, suites):
            raise ConfigError(f"arm {arm!r} trains {ARMS[arm][0]} but the data holds no such dataset "
                              f"(it holds {', '.join(s for v in suites.values() for s in v)})")  # fmt: skip
    acting = PolicyConfig(execute=config.execute, num_steps=config.denoise_steps)
    results: dict[str, dict[str, dict]] = {}
    for arm in config.arms:
        tasks, single = ARMS[arm]
        run = out / arm / "train"
        train_config = TrainConfig(preset=config.preset, data=config.data, out=str(run), tasks=tasks,
                                   single_stage=single, steps=config.steps, seed=config.seed)  # fmt: skip
        print(f"\nablate: arm {arm}: {config.steps} steps in {run} (skipped when done)", flush=True)
        train_to_end(train_config)
        results[arm] = {}
        for suite in arm_suites(arm, suites):
            print(f"\nablate: evaluating arm {arm} on {suite}", flush=True)
            evaluation = EvalConfig(policy=(f"checkpoint:{run}",), suite=suite, episodes=config.episodes,
                                    max_steps=config.max_steps, workers=config.workers, checkpoint=acting,
                                    out=str(out / arm / f"eval-{suite}"))  # fmt: skip
            results[arm][suite] = suite_rates(evaluate(evaluation))
    table = ablation_table(results, config)
    outdir.write_atomic(out / TABLE_FILE, table)
    plot_ablation(results, out / PLOT_FILE)
    record = {"config": dataclasses.asdict(config), "results": results}
    outdir.write_atomic(out / "ablation.json", json.dumps(record, indent=1) + "\n")
    print("\n" + table)
    return results


def suite_rates(summary: dict) -> dict:
    """The evaluated policy's rates on a suite, pooled over its tasks' episodes, each (rate, lo, hi) with
    the 95 % Wilson interval: success (every suite) and oracle success (navigation)."""
    from onevla.eval.report import pooled_rate

    tasks = list(next(iter(summary["policies"].values()))["tasks"].values())
    keys = ["success_rate"] + (["oracle_success_rate"] if "oracle_success_rate" in tasks[0] else [])
    rates = {key: list(pooled_rate(tasks, key)) for key in keys}
    return {"episodes": sum(t["episodes"] for t in tasks), **rates}


def _cell(rates: dict | None, key: str) -> str:
    if rates is None or key not in rates:
        return "-"
    rate, lo, hi = rates[key]
    return f"{100 * rate:.1f} [{100 * lo:.0f}-{100 * hi:.0f}]"


def ablation_table(results: dict[str, dict[str, dict]], config: AblateConfig) -> str:
    from onevla.sim.registry import get_suite

    suites = list(dict.fromkeys(s for per_arm in results.values() for s in per_arm))
    columns = [(s, "success_rate", f"{s} SR") for s in suites]
    navigation = [s for s in suites if get_suite(s).task_type == C.TASK_NAVI]
    columns += [(s, "oracle_success_rate", f"{s} OSR") for s in navigation]
    rows = [
        f"**Ablations** ({config.preset} preset, {config.steps} steps each, seed {config.seed}; "
        f"{config.episodes} episodes per task)",
        "",
        "| Arm | " + " | ".join(label for _, _, label in columns) + " |",
        "|---|" + "---|" * len(columns),
    ]
    for arm, per_suite in results.items():
        rows.append(f"| {arm} | " + " | ".join(_cell(per_suite.get(s), k) for s, k, _ in columns) + " |")
    note = (
        "Success rates in %, closed loop (Bridge: the benchmark under its default protocol; navigation: "
        "val_unseen); brackets: 95 % Wilson interval over the pooled episodes. both vs mani/navi: the "
        "paper's Table 2 (joint vs single-task); both vs single-stage: its Table 3 (three stages vs one)."
    )
    return "\n".join(rows) + "\n\n" + note + "\n"


def plot_ablation(results: dict[str, dict[str, dict]], path: Path) -> None:
    """Grouped bars: success per suite (groups) and arm (bars), with the 95 % intervals as error bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    suites = list(dict.fromkeys(s for per_arm in results.values() for s in per_arm))
    width = 0.8 / max(len(results), 1)
    fig, ax = plt.subplots(figsize=(1.8 + 1.6 * len(suites), 3.6))
    for i, (arm, per_suite) in enumerate(results.items()):
        xs = [j + (i - (len(results) - 1) / 2) * width for j, s in enumerate(suites) if s in per_suite]
        rates = [per_suite[s]["success_rate"] for s in suites if s in per_suite]
        ys = [100 * r for r, _, _ in rates]
        err = [[100 * (r - lo) for r, lo, _ in rates], [100 * (hi - r) for r, _, hi in rates]]
        ax.bar(xs, ys, width, yerr=err, capsize=3, label=arm)
    ax.set_xticks(range(len(suites)), suites)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    outdir.write_atomic(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)


def ablate_main(config: AblateConfig) -> None:
    ablate(config)
