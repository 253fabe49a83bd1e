"""`onevla study FILE`: one lever of the training recipe, measured under one protocol, from a small TOML file.

A study file (the shipped ones are in `studies/`) names the data, the budget every arm gets (the same
optimiser `steps`, or the same training `minutes`), the settings all arms share and what each arm changes:

    title = "The wrist camera as a second image"
    data = ["runs/study/data-widowx"]
    minutes = 15                    # or: steps = 850

    [train]                         # TrainConfig fields of every arm; `model` nested as OneVLAConfig's
    preset = "tiny"
    tasks = "mani"

    [acting]                        # PolicyConfig fields: how every arm's checkpoint acts when evaluated
    execute = 2
    num_steps = 5

    [eval]
    episodes = 24                   # per task: the benchmark's 24 configurations (Bridge), val_unseen
    protocol = "simpler"            # the manipulation suites' protocol (navigation has VLN-CE's only)
    generalisation = true           # also train-split layouts at randomisation full, and val_seen

    [arms.third-person]             # an arm that changes nothing: the reference
    [arms.wrist.train.model]        # an arm's `train`, `acting` and `data` go over the study's
    mani_cameras = ["third_person", "wrist"]

Each arm trains in OUT/<arm>/train with the study's seed; arms that would train alike (they differ only in
`acting`) share the first one's run. Each is evaluated closed loop on every suite whose task it trains
(`eval.suites` narrows them) into OUT/<arm>/eval-<suite>, with `eval.generalisation` also on drawn layouts
of the train split at randomisation `full` (Bridge; the data is usually recorded at `low`) or on val_seen
(navigation), into OUT/<arm>/eval-<suite>-<split>. OUT/study.md holds the table (success with 95 % Wilson
intervals over the pooled episodes, grasps, oracle success, and each arm's steps and measured training
minutes, and each arm's episodes won and lost against the first arm on the same configurations with the
exact sign test's p), OUT/study.png the success as bars, OUT/study.json both with the study.

Equal minutes: the seconds per step of each run's own recipe are measured on this machine by a short
calibration run (CALIBRATION_STEPS steps through the same curriculum, the first CALIBRATION_WARMUP not
counted), every run of the study in one phase before any trains, the first run timed again at its end; a
run gets minutes * 60 / the first run's seconds per step, times the ratio of the two step times measured
side by side (this machine's speed drifts between hours: 1.3 and 2.2 s for the same recipe).
A run that differs from the first only in STEP_FREE settings (learning rates, warm-up, ...) is not timed:
it gets the first run's steps. The planned steps are kept in OUT/plan.json, so a resumed study trains
what it planned; an arm added later is timed beside the first planned run again and scaled to its steps.
Calibrate on idle cores: a job beside it skews the plan (the table's minutes column shows what each arm
really got).

Against an earlier study: `reference = "runs/study/<file>/<arm>"` (an arm directory of another study, its
eval-<key>/ inside) pairs every arm against that arm's episodes instead of the first arm's, and its rates
head the table, so a lever measured in another session is compared on the same configurations. Its
evaluations must be this study's (suite, split, randomisation, episodes, protocol, cap, seed, acting): a
difference is a ConfigError before any training; an evaluation it lacks is left out of its row.

Everything resumes: rerunning the command after a kill, or with more arms, trains and evaluates only what
is not done. `onevla ablate` is the study of the paper's two ablations, with its arms fixed.
"""

import dataclasses
import json
import re
import shutil
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path

from onevla import outdir
from onevla.errors import ConfigError
from onevla.sim import contracts as C
from onevla.sim.registry import get_suite

CALIBRATION_STEPS = 30
CALIBRATION_WARMUP = 10  # steps of the calibration run not timed (model build, first batches)
PLAN_FILE = "plan.json"
ACTING = {"execute": 1, "num_steps": 5}  # the demo's acting, under a study's own [acting]
# TrainConfig fields a study sets itself (its data, budget, seed and directories), not an arm's `train`
STUDY_OWNED = ("data", "out", "steps", "seed", "resume", "extend_steps")
EVAL_FIELDS = ("episodes", "protocol", "max_steps", "generalisation", "suites")
GENERALISATION = {  # task type -> where `eval.generalisation` also evaluates
    C.TASK_MANI: {"split": "train", "randomization": "full"},
    C.TASK_NAVI: {"split": "val_seen"},
}
TYPES = {"title": str, "steps": int, "minutes": (int, float), "seed": int, "episodes": int, "max_steps": int,
         "protocol": str, "generalisation": bool, "reference": str}  # fmt: skip
# The fields of an evaluation's config.json that must agree for its episodes to pair with another's
COMPARABLE = ("suite", "split", "randomization", "episodes", "protocol", "max_steps_by_task", "turn_deg",
              "image_size", "seed", "checkpoint")  # fmt: skip
NOT_COMPARED = ("device", "threads")  # acting fields that do not change an episode
TYPE_NAMES = {str: "a string", int: "an integer", (int, float): "a number", bool: "true or false"}
ARM_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")


@dataclass(frozen=True)
class Arm:
    """One arm of a study: what it changes over the study's settings."""

    name: str  # its directory under the study's output, and its row in the table
    train: dict = field(default_factory=dict)  # TrainConfig fields over the study's `train`
    acting: dict = field(default_factory=dict)  # PolicyConfig fields over the study's `acting`
    data: tuple[str, ...] = ()  # dataset roots instead of the study's; empty: the study's


@dataclass(frozen=True)
class Study:
    """A comparison: every arm gets the same data (unless it changes it), budget, seed and protocol."""

    title: str
    data: tuple[str, ...]
    arms: tuple[Arm, ...]
    steps: int | None = None  # optimiser steps of every arm, or
    minutes: float | None = None  # training minutes of every arm (steps calibrated per run)
    seed: int = 0
    train: dict = field(default_factory=dict)  # TrainConfig fields of every arm (`model` nested)
    acting: dict = field(default_factory=dict)  # PolicyConfig fields of every arm, over ACTING
    episodes: int = 24  # closed-loop episodes per task
    protocol: str | None = None  # manipulation suites' protocol; None: each suite's default
    max_steps: int | None = None  # episode cap of every evaluation; None: the protocol's
    generalisation: bool = False  # also the train split at `full` (Bridge) and val_seen (navigation)
    suites: tuple[str, ...] = ()  # evaluate only these suites; empty: every suite an arm trains
    reference: str | None = None  # an earlier study's arm directory to pair against (None: the first arm)

    def __post_init__(self):
        for name, kind in TYPES.items():
            value = getattr(self, name)
            wrong = not isinstance(value, kind) or (isinstance(value, bool) and kind is not bool)
            if value is not None and wrong:
                raise ConfigError(f"{name} must be {TYPE_NAMES[kind]}; got {value!r}")
        lists = {"data": self.data, "suites": self.suites}
        lists.update({f"arms.{a.name}.data": a.data for a in self.arms})
        for name, value in lists.items():
            if not isinstance(value, tuple) or not all(isinstance(v, str) for v in value):
                raise ConfigError(f"{name} must be a list of strings; got {value!r}")
        tables = {"train": self.train, "acting": self.acting}
        tables.update({f"arms.{a.name}.{k}": getattr(a, k) for a in self.arms for k in ("train", "acting")})
        for name, value in tables.items():
            if not isinstance(value, dict):
                raise ConfigError(f"{name} must be a table of fields ([{name}]); got {value!r}")
        if not self.data and not all(arm.data for arm in self.arms):
            raise ConfigError("data must name the datasets to train on (or every arm its own)")
        if not self.arms:
            raise ConfigError("a study needs at least one arm ([arms.NAME] in its file)")
        names = [arm.name for arm in self.arms]
        for name in names:
            if not ARM_NAME.fullmatch(name):
                raise ConfigError(f"arm name {name!r} must be letters, digits, '.', '_' or '-' (a directory)")
        if len(set(names)) != len(names):
            raise ConfigError(f"arm names must differ; got {names}")
        if (self.steps is None) == (self.minutes is None):
            raise ConfigError("a study's budget is `steps` or `minutes` (the same for every arm): give one")
        for name in ("steps", "minutes", "episodes"):
            value = getattr(self, name)
            if value is not None and not value > 0:
                raise ConfigError(f"{name} must be positive; got {value}")
        if self.max_steps is not None and self.max_steps <= 0:
            raise ConfigError(f"max_steps must be positive, or unset (the protocol's); got {self.max_steps}")
        if self.protocol is not None and self.protocol not in C.MANI_PROTOCOLS:
            raise ConfigError(f"protocol must be one of {', '.join(C.MANI_PROTOCOLS)}; got {self.protocol!r}")
        for suite in self.suites:
            get_suite(suite)  # an unknown suite is a ConfigError naming the valid ones
        for arm in self.arms:  # every arm's settings checked now, before hours of training
            train_config(self, arm, "unchecked", steps=1)
            acting_config(self, arm)


def _listed(values):
    """TOML arrays as the tuples the configs take, all the way down."""
    if isinstance(values, dict):
        return {k: _listed(v) for k, v in values.items()}
    if isinstance(values, list):
        return tuple(_listed(v) for v in values)
    return values


def _unknown(values: dict, valid, where: str) -> None:
    unknown = sorted(set(values) - set(valid))
    if unknown:
        raise ConfigError(f"{where}: unknown field(s) {unknown}; valid: {', '.join(valid)}")


def _check_types(cls, values: dict, where: str) -> None:
    """Each of `values` of the type its field of dataclass `cls` declares (int, float, str, bool, tuple): a
    value of another type is a ConfigError naming the field, before the config compares it."""
    hints = typing.get_type_hints(cls)
    for name, value in values.items():
        kinds = [typing.get_origin(k) or k for k in typing.get_args(hints[name]) or (hints[name],)]
        kinds = tuple(k for k in kinds if k is not type(None)) + ((int,) if float in kinds else ())
        if not isinstance(value, kinds) or (isinstance(value, bool) and bool not in kinds):
            expected = " or ".join(dict.fromkeys(k.__name__ for k in kinds))
            raise ConfigError(f"{where}: {name} must be {expected}; got {value!r}")


def load_study(path: str | Path) -> Study:
    """The study a TOML file describes (the format in this module's docstring), checked."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"study file {path}: no such file; give a TOML study file (studies/*.toml)")
    try:
        values = _listed(tomllib.loads(path.read_text()))
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"study file {path} is not valid TOML: {e}") from None
    top = ("title", "data", "steps", "minutes", "seed", "reference", "train", "acting", "eval", "arms")
    _unknown(values, top, f"study file {path}")
    evaluation = values.get("eval", {})
    _unknown(evaluation, EVAL_FIELDS, f"study file {path}, [eval]")
    arms = []
    for name, arm in values.get("arms", {}).items():
        if not isinstance(arm, dict):
            raise ConfigError(f"study file {path}: arms.{name} must be a table ([arms.{name}])")
        _unknown(arm, ("train", "acting", "data"), f"study file {path}, [arms.{name}]")
        arms.append(Arm(name, arm.get("train", {}), arm.get("acting", {}), arm.get("data", ())))
    try:
        return Study(title=values.get("title", path.stem), data=values.get("data", ()), arms=tuple(arms),
                     steps=values.get("steps"), minutes=values.get("minutes"), seed=values.get("seed", 0),
                     reference=values.get("reference"), train=values.get("train", {}),
                     acting=values.get("acting", {}), **evaluation)  # fmt: skip
    except ConfigError as e:
        raise ConfigError(f"study file {path}: {e}") from None


def train_config(study: Study, arm: Arm, out: str | Path, steps: int):
    """The TrainConfig arm `arm` trains with (its `train` over the study's), at `steps` into `out`."""
    from onevla.train.config import TrainConfig, merged, model_overrides

    fields = merged(study.train, arm.train)
    owned = sorted(set(fields) & set(STUDY_OWNED))
    if owned:
        raise ConfigError(f"arm {arm.name}: train sets {owned}, which the study sets for every arm")
    names = [f.name for f in dataclasses.fields(TrainConfig) if f.name not in STUDY_OWNED]
    _unknown(fields, names, f"arm {arm.name}, train")
    _check_types(TrainConfig, {k: v for k, v in fields.items() if k != "model"}, f"arm {arm.name}, train")
    try:
        model = model_overrides(**fields.pop("model", {}))
        return TrainConfig(**fields, model=model, data=arm.data or study.data, out=str(out), steps=steps,
                           seed=study.seed)  # fmt: skip
    except ConfigError as e:
        raise ConfigError(f"arm {arm.name}: {e}") from None


def acting_config(study: Study, arm: Arm):
    """How arm `arm`'s checkpoint acts in evaluation: ACTING, the study's `acting`, then the arm's."""
    from onevla.eval.policy_config import PolicyConfig

    fields = {**ACTING, **study.acting, **arm.acting}
    _unknown(fields, [f.name for f in dataclasses.fields(PolicyConfig)], f"arm {arm.name}, acting")
    _check_types(PolicyConfig, fields, f"arm {arm.name}, acting")
    try:
        return PolicyConfig(**fields)
    except ConfigError as e:
        raise ConfigError(f"arm {arm.name}, acting: {e}") from None


def data_suites(roots: tuple[str, ...]) -> dict[str, list[str]]:
    """Task type -> the suites its datasets were recorded from, e.g. {"mani": ["bridge"], "navi": ["r2r",
    "rxr"]}, read from the datasets' episode records."""
    from onevla.sim.data.reader import DatasetReader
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


def trained_suites(tasks: str | None, suites: dict[str, list[str]]) -> list[str]:
    """The suites a run training `tasks` (mani, navi, both; None: what the data holds) is evaluated on: those
    of the tasks it trains that its data holds."""
    from onevla.train.config import BOTH_TASKS

    wanted = (C.TASK_MANI, C.TASK_NAVI) if tasks in (BOTH_TASKS, None) else (tasks,)
    return [s for task in wanted for s in suites.get(task, [])]


# TrainConfig fields that change no step's arithmetic: runs differing only in these cost the same per step.
STEP_FREE = ("lr_language_model", "lr_merger", "lr_vision", "lr_head", "weight_decay", "warmup_steps",
             "min_lr_ratio")  # fmt: skip


def _training_key(config, leave: tuple[str, ...] = ()) -> str:
    """What makes two arms' runs the same run: every setting but the directory (and those in `leave`)."""
    settings = {k: v for k, v in dataclasses.asdict(config).items() if k not in ("out", *leave)}
    return json.dumps(settings, sort_keys=True, default=str)


def differs(arm: Arm) -> str:
    """What an arm changes, as dotted settings: "model.mani_cameras=third_person,wrist; acting.execute=1"."""
    from onevla.train.config import dotted

    settings = {**dotted(arm.train), **dotted(arm.acting, "acting.")}
    parts = [f"{k}={','.join(map(str, v)) if isinstance(v, tuple) else v}" for k, v in settings.items()]
    if arm.data:
        parts.append(f"data={','.join(arm.data)}")
    return "; ".join(parts) or "(nothing: the study's settings)"


def seconds_per_step(config, scratch: Path) -> float:
    """Wall seconds per optimiser step of `config`'s recipe on this machine: a CALIBRATION_STEPS-step run of
    it through the same curriculum in `scratch` (removed after), timed past its first CALIBRATION_WARMUP."""
    from onevla.train.trainer import METRICS_FILE, train

    shutil.rmtree(scratch, ignore_errors=True)
    probe = dataclasses.replace(config, out=str(scratch), steps=CALIBRATION_STEPS, log_every=1, val_every=0,
                                save_every=CALIBRATION_STEPS, progress=False, tensorboard=False)  # fmt: skip
    train(probe)
    rows = [json.loads(line) for line in (scratch / METRICS_FILE).read_text().splitlines() if line.strip()]
    seconds = {row["step"]: row["train_s"] for row in rows if "train_s" in row}
    shutil.rmtree(scratch)
    timed = CALIBRATION_STEPS - CALIBRATION_WARMUP
    return (seconds[CALIBRATION_STEPS] - seconds[CALIBRATION_WARMUP]) / timed


def planned_steps(study: Study, configs: dict, plan: dict, plan_path: Path, scratch: Path) -> dict[str, int]:
    """The steps each run trains (`configs`: run key -> its TrainConfig): the study's, or at equal minutes the
    plan's. The runs not planned yet are timed in one calibration phase, side by side with a reference (the
    machine's speed drifts between hours, so step times taken hours apart are not comparable):
    the first run already planned, else the first new one, timed before and after them. The reference keeps
    its steps (new: minutes * 60 / its seconds per step) and each new run gets them times the reference's
    seconds per step / its own."""
    if study.steps is not None:
        return {key: study.steps for key in configs}
    for key in configs:
        if key in plan and plan[key]["minutes"] != study.minutes:
            raise ConfigError(
                f"{plan_path.parent} was planned for {plan[key]['minutes']:g} minutes per arm and the study "
                f"now gives {study.minutes:g}: give another --out (its runs trained to that plan)"
            )
    new = [key for key in configs if key not in plan]
    if not new:
        return {key: plan[key]["steps"] for key in configs}
    reference = next((key for key in configs if key in plan), new[0])
    # A run that changes only STEP_FREE settings costs the reference's step: it is not timed (two timings of
    # one recipe differ by up to 15 % here) and gets the reference's steps.
    cost = {key: _training_key(config, leave=STEP_FREE) for key, config in configs.items()}
    timed = [key for key in new if cost[key] != cost[reference]]
    per_step = {reference: plan[reference]["seconds_per_step"]} if reference in plan else {}
    if timed or reference not in plan:
        times: dict[str, list[float]] = {}
        for key in [reference, *timed, *([reference] if timed else [])]:
            print(f"study: calibrating {key}'s seconds per step ({CALIBRATION_STEPS} steps)", flush=True)
            times.setdefault(key, []).append(seconds_per_step(configs[key], scratch))
        per_step = {key: sum(values) / len(values) for key, values in times.items()}
    per_step.update({key: per_step[reference] for key in new if key not in timed})
    budget = plan[reference]["steps"] if reference in plan else study.minutes * 60 / per_step[reference]
    for key in new:
        plan[key] = {"minutes": study.minutes, "seconds_per_step": round(per_step[key], 4),
                     "steps": max(1, round(budget * per_step[reference] / per_step[key])),
                     "timed_beside": reference,
                     "reference_seconds_per_step": round(per_step[reference], 4)}  # fmt: skip
    outdir.write_atomic(plan_path, json.dumps(plan, indent=1) + "\n")
    return {key: plan[key]["steps"] for key in configs}


def suite_rates(summary: dict) -> dict:
    """The evaluated policy's rates on a suite, pooled over its tasks' episodes, each (rate, lo, hi) with
    the 95 % Wilson interval: success, and where the suite has them grasps and oracle success."""
    from onevla.eval.report import pooled_rate

    tasks = list(next(iter(summary["policies"].values()))["tasks"].values())
    keys = [k for k in ("success_rate", "grasp_rate", "oracle_success_rate") if k in tasks[0]]
    rates = {key: list(pooled_rate(tasks, key)) for key in keys}
    return {"episodes": sum(t["episodes"] for t in tasks), **rates}


def evaluations(study: Study, arm: Arm, tasks: str | None) -> list[tuple[str, str, dict]]:
    """What arm `arm` (training `tasks`) is judged on: (key, suite, EvalConfig fields) for each suite of its
    tasks that its data holds (those in `study.suites` when it names some), and with `generalisation` the
    same suite's GENERALISATION split after it (key "bridge-train-full", "r2r-val_seen"). No suite to judge
    it on is a ConfigError, raised before any training."""
    suites = data_suites(arm.data or study.data)
    names = [s for s in trained_suites(tasks, suites) if not study.suites or s in study.suites]
    if not names:
        held = ", ".join(s for v in suites.values() for s in v)
        raise ConfigError(f"arm {arm.name!r} trains {tasks} but the data holds no such dataset to "
                          f"evaluate it on (it holds {held})")  # fmt: skip
    out = []
    for suite in names:
        out.append((suite, suite, {}))
        if study.generalisation:
            where = GENERALISATION[get_suite(suite).task_type]
            out.append((f"{suite}-{'-'.join(where.values())}", suite, where))
    return out


def run_study(
    study: Study,
    out: str | Path,
    workers: int = 2,
    stem: str = "study",
    note: str = "",
    only: tuple[str, ...] = (),
) -> dict:
    """Train and evaluate every arm (of `only` when it names some) not yet done; write OUT/<stem>.md, .png and
    .json; return the record ({"arms": each arm's run, steps and minutes, "results": arm -> evaluation ->
    rates}). At equal minutes every arm is planned at the first call, `only` or not."""
    from onevla.eval.evaluate import evaluate
    from onevla.train.trainer import train_to_end

    out = Path(out)
    plan_path = out / PLAN_FILE
    plan = json.loads(plan_path.read_text()) if plan_path.is_file() else {}
    configs = {arm.name: train_config(study, arm, out / arm.name / "train", steps=1) for arm in study.arms}
    judged = {arm.name: evaluations(study, arm, configs[arm.name].tasks) for arm in study.arms}
    runs: dict[str, Path] = {}  # training key -> the run of the first arm that trains so
    run_of = {arm.name: runs.setdefault(_training_key(configs[arm.name]), out / arm.name / "train")
              for arm in study.arms}  # fmt: skip
    first = {run.parent.name: configs[run.parent.name] for run in runs.values()}
    reference = reference_record(study, judged)  # checked before anything trains
    steps_of = planned_steps(study, first, plan, plan_path, out / "calibration")
    record: dict = {"study": dataclasses.asdict(study), "arms": {}, "results": {}}
    if reference is not None:
        record["reference"] = reference
    for arm in (a for a in study.arms if not only or a.name in only):
        run, steps = run_of[arm.name], steps_of[run_of[arm.name].parent.name]
        config = dataclasses.replace(configs[arm.name], out=str(run), steps=steps)
        print(f"\nstudy: arm {arm.name}: {steps} steps in {run} (skipped when done)", flush=True)
        train_to_end(config)
        record["arms"][arm.name] = {"run": str(run), "steps": steps, "minutes": trained(run)[1],
                                    "samples": steps * config.resolved().batch_size,
                                    "differs": differs(arm)}  # fmt: skip
        results = record["results"][arm.name] = {}
        for key, suite, where in judged[arm.name]:
            print(f"\nstudy: evaluating arm {arm.name} on {_label(key)}", flush=True)
            evaluation = eval_config(study, arm, f"checkpoint:{run}", suite, where,
                                     eval_dir(out, arm.name, key), workers)  # fmt: skip
            results[key] = suite_rates(evaluate(evaluation))
    record["paired"] = paired_results(study, out, record["results"])
    table = study_table(study, record, note)
    outdir.write_atomic(out / f"{stem}.md", table)
    shown = {reference_label(study): reference["results"]} if reference is not None else {}
    plot_study({**shown, **record["results"]}, out / f"{stem}.png")
    outdir.write_atomic(out / f"{stem}.json", json.dumps(record, indent=1) + "\n")
    print("\n" + table)
    return record


def eval_config(study: Study, arm: Arm, policy: str, suite: str, where: dict, out: Path, workers: int):
    """The EvalConfig of `policy` (arm `arm`'s checkpoint) on `suite` at `where` (split, randomisation)."""
    from onevla.eval.evaluate import EvalConfig

    protocol = study.protocol if get_suite(suite).task_type == C.TASK_MANI else None
    return EvalConfig(policy=(policy,), suite=suite, episodes=study.episodes, max_steps=study.max_steps,
                      workers=workers, protocol=protocol, checkpoint=acting_config(study, arm), out=str(out),
                      **where)  # fmt: skip


def trained(run: Path) -> tuple[int | None, float | None]:
    """(steps, minutes) the run in `run` has trained by its last checkpoint; (None, None) without one."""
    from onevla.train import checkpoint_layout as layout

    last = layout.last_checkpoint(run)
    if last is None:
        return None, None
    state = layout.read_train_state(last)
    return state["step"], state[layout.TRAIN_SECONDS] / 60


def _compared(record: dict) -> dict:
    """The COMPARABLE fields of an evaluation's config.json, acting without its NOT_COMPARED fields."""
    out = {name: record.get(name) for name in COMPARABLE}
    out["checkpoint"] = {k: v for k, v in (out["checkpoint"] or {}).items() if k not in NOT_COMPARED}
    return out


def reference_record(study: Study, judged: dict) -> dict | None:
    """The study's reference arm (None without one): {"dir", "results": key -> its rates on each of this
    study's evaluations it has, "steps", "minutes"}. An evaluation of it that would not pair with this
    study's (another split, cap, seed, acting, ...: COMPARABLE) is a ConfigError naming the field."""
    from onevla.eval.report import EPISODES_FILE

    if study.reference is None:
        return None
    ref = Path(study.reference)
    if not ref.is_dir():
        raise ConfigError(f"reference {ref}: no such directory; give an arm directory of an earlier study "
                          "(runs/study/<file>/<arm>, its eval-<key>/ inside)")  # fmt: skip
    steps, minutes = trained(ref / "train")
    record: dict = {"dir": str(ref), "results": {}, "steps": steps, "minutes": minutes}
    wanted = {key: (suite, where) for evals in judged.values() for key, suite, where in evals}
    for key, (suite, where) in wanted.items():
        done = eval_dir(ref.parent, ref.name, key)
        if not all((done / name).is_file() for name in ("config.json", "summary.json", EPISODES_FILE)):
            continue  # not evaluated there: left out of its row
        expected = eval_config(study, Arm("reference"), "expert", suite, where, done, workers=1)  # never run
        ours = _compared(expected.record())
        theirs = _compared(json.loads((done / "config.json").read_text()))
        differ = [name for name in COMPARABLE if ours[name] != theirs[name]]
        if differ:
            name = differ[0]
            raise ConfigError(f"reference {ref}: its {done.name} has {name} {theirs[name]!r} where this "
                              f"study's has {ours[name]!r}: their episodes would not pair")  # fmt: skip
        record["results"][key] = suite_rates(json.loads((done / "summary.json").read_text()))
    return record


def eval_dir(out: Path, arm: str, key: str) -> Path:
    """Where arm `arm`'s evaluation `key` ("bridge", "bridge-train-full") writes its results."""
    return out / arm / f"eval-{key}"


def paired_results(study: Study, out: Path, results: dict) -> dict:
    """arm -> evaluation key -> `paired_sign_test` of its episodes against the reference's (the study's
    `reference` arm, else its first arm) on the same configurations, for every evaluation both have
    finished."""
    from onevla.eval.report import EPISODES_FILE, EpisodeLog, paired_sign_test

    def episodes(arm_dir: Path, key: str) -> list[dict]:
        path = eval_dir(arm_dir.parent, arm_dir.name, key) / EPISODES_FILE
        return list(EpisodeLog(path).finished().values()) if path.is_file() else []

    reference = Path(study.reference) if study.reference is not None else out / study.arms[0].name
    paired: dict = {}
    for arm, per_eval in results.items():
        for key in per_eval if out / arm != reference else ():
            first, other = episodes(reference, key), episodes(out / arm, key)
            if first and other:
                paired.setdefault(arm, {})[key] = paired_sign_test(first, other)
    return paired


def reference_label(study: Study) -> str | None:
    """The table's and plot's name of the study's reference arm: its study directory and arm
    ("hour-actions/actions-only"), never an arm's name (those hold no '/'); None without one."""
    return None if study.reference is None else "/".join(Path(study.reference).parts[-2:])


def _cell(rates: dict | None, key: str) -> str:
    if rates is None or key not in rates:
        return "-"
    rate, lo, hi = rates[key]
    return f"{100 * rate:.1f} [{100 * lo:.0f}-{100 * hi:.0f}]"


def _paired_cell(test: dict | None) -> str:
    return "-" if test is None else f"{test['won']} / {test['lost']} (p {test['p']:.2f})"


def _label(key: str) -> str:
    suite, _, where = key.partition("-")
    return f"{suite} ({where.replace('-', ' ')})" if where else suite


def study_table(study: Study, record: dict, note: str = "") -> str:
    """The study as Markdown: a row per arm, success [95 %] per evaluation, then grasps or oracle success,
    steps, training minutes and what the arm changes."""
    results = record["results"]
    keys = list(dict.fromkeys(k for per_arm in results.values() for k in per_arm))
    columns = [(k, "success_rate", f"{_label(k)} SR") for k in keys]
    for metric, name in (("oracle_success_rate", "OSR"), ("grasp_rate", "grasped")):
        columns += [(k, metric, f"{_label(k)} {name}") for k in keys
                    if any(metric in per_arm.get(k, {}) for per_arm in results.values())]  # fmt: skip
    paired = record.get("paired", {})
    paired_keys = [k for k in keys if any(k in per_arm for per_arm in paired.values())]
    reference = reference_label(study) or study.arms[0].name
    lines = [(arm, per_eval, record["arms"][arm]) for arm, per_eval in results.items()]
    if "reference" in record:  # an earlier study's arm heads the table
        ref = record["reference"]
        lines.insert(0, (reference, ref["results"], {**ref, "differs": f"the reference: {ref['dir']}"}))
    budget = f"{study.steps} steps each" if study.steps else f"{study.minutes:g} training minutes each"
    preset = study.train.get("preset", "tiny")
    protocol = f", protocol {study.protocol}" if study.protocol else ""
    header = ["Arm", *(label for _, _, label in columns), *(f"{_label(k)} won / lost" for k in paired_keys),
              "steps", "minutes", "changes"]  # fmt: skip
    rows = [
        f"**{study.title}** ({preset} preset, {budget}, seed {study.seed}; {study.episodes} episodes per "
        f"task{protocol})",
        "",
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
    ]
    for arm, per_eval, meta in lines:
        cells = [_cell(per_eval.get(k), metric) for k, metric, _ in columns]
        cells += [_paired_cell(paired.get(arm, {}).get(k)) for k in paired_keys]
        minutes = "-" if meta["minutes"] is None else f"{meta['minutes']:.1f}"
        cells += [str(meta["steps"] or "-"), minutes, meta["differs"]]
        rows.append(f"| {arm} | " + " | ".join(cells) + " |")
    legend = (
        "Success rates in %, closed loop (Bridge: the benchmark split; navigation: val_unseen; in brackets "
        "the split of a generalisation column); brackets after a rate: 95 % Wilson interval over the pooled "
        "episodes. minutes: measured training time."
    )
    if paired_keys:
        legend += (
            f" won / lost: episodes the arm succeeds in and {reference} fails, and the reverse, on the same "
            "configurations, with the exact sign test's two-sided p."
        )
    return "\n".join(rows) + "\n\n" + legend + (" " + note if note else "") + "\n"


def plot_study(results: dict[str, dict[str, dict]], path: Path) -> None:
    """Grouped bars: success per evaluation (groups) and arm (bars), the 95 % intervals as error bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = list(dict.fromkeys(k for per_arm in results.values() for k in per_arm))
    width = 0.8 / max(len(results), 1)
    fig, ax = plt.subplots(figsize=(1.8 + 1.6 * len(keys), 3.6))
    for i, (arm, per_eval) in enumerate(results.items()):
        xs = [j + (i - (len(results) - 1) / 2) * width for j, k in enumerate(keys) if k in per_eval]
        rates = [per_eval[k]["success_rate"] for k in keys if k in per_eval]
        ys = [100 * r for r, _, _ in rates]
        err = [[100 * (r - lo) for r, lo, _ in rates], [100 * (hi - r) for r, _, hi in rates]]
        ax.bar(xs, ys, width, yerr=err, capsize=3, label=arm)
    ax.set_xticks(range(len(keys)), [_label(k) for k in keys], fontsize=8)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    outdir.write_atomic(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)


@dataclass(frozen=True)
class StudyConfig:
    """Run a study file: train and evaluate every arm not done yet, then write its table and plot."""

    file: str  # the study's TOML file (studies/*.toml; the format: tools/study.py)
    # OUT/<arm>/train, OUT/<arm>/eval-*, OUT/study.{md,png,json}; None: runs/study/<the file's stem>
    out: str | None = None
    arms: tuple[str, ...] = ()  # run only these arms of the file; empty: all
    workers: int = 2  # evaluation processes (results do not depend on it)

    def __post_init__(self):
        if self.workers <= 0:
            raise ConfigError(f"workers must be positive; got {self.workers}")
        if self.out is not None:
            outdir.check_kind(self.out, "study directory")


def study_main(config: StudyConfig) -> None:
    study = load_study(config.file)
    names = [arm.name for arm in study.arms]
    unknown = [a for a in config.arms if a not in names]
    if unknown:
        raise ConfigError(f"arms {unknown} are not in {config.file}; its arms: {', '.join(names)}")
    out = config.out or f"runs/study/{Path(config.file).stem}"
    outdir.check_kind(out, "study directory")
    run_study(study, out, config.workers, only=config.arms)
