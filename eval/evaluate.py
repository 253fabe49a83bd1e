"""`onevla eval`: closed-loop evaluation of policies on a suite, written as the report of report.py."""

import contextlib
import dataclasses
import json
import subprocess
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

from onevla import outdir
from onevla.errors import ConfigError, EvalError
from onevla.eval.curve import expand_checkpoints, write_curve
from onevla.eval.gate import gate, parse_requirements
from onevla.eval.parallel import Item, Setup, run_items
from onevla.eval.policies import (
    POLICY_FORMS,
    _checkpoint_name,
    is_valid_policy,
    load_policies,
    policy_identity,
)
from onevla.eval.policy_config import PolicyConfig
from onevla.eval.report import EPISODES_FILE, EpisodeLog, summarize, write_summary
from onevla.processes import stop_on_sigterm
from onevla.sim import contracts as C
from onevla.sim.bridge.layouts import N_BENCHMARK
from onevla.sim.registry import SUITES, get_suite


@dataclass(frozen=True)
class EvalConfig:
    """Closed-loop evaluation of policies on a suite: what to evaluate and where to write the report."""

    # Policies to roll out; the first is the one under evaluation. Built-ins (expert, random), a trained
    # checkpoint: checkpoint:RUN[/STEP], blind:RUN[/STEP] for the same checkpoint with blanked images, or
    # remote:ws://HOST:PORT for the policy a server serves there (onevla serve; docs/serving.md).
    policy: tuple[str, ...] = ("expert",)
    suite: str = "bridge"  # a suite in onevla.sim.registry.SUITES
    # None: the suite's default. Bridge: benchmark (the 24 fixed configurations per task) or train (drawn
    # layouts); navigation (r2r, rxr): val_unseen (default), val_seen or train.
    split: str | None = None
    episodes: int = N_BENCHMARK  # episodes per task; on the benchmark split episode i is configuration i % 24
    tasks: tuple[str, ...] = ()  # restrict to these tasks (env ids or task names); empty: the whole suite
    randomization: str = "full"  # randomisation level on the train split (none | low | full)
    # Evaluation protocol (docs/protocols.md); None: the suite's default. Bridge: onevla (the default: the
    # OneVLA release's 120-step cap, a grasp is both fingers touching, success on body origins) or simpler
    # (SimplerEnv's caps 60/60/60/120 by task, its impulse grasp test, success on centres of mass).
    # Navigation (r2r, rxr): vln-ce, its only one (any other is an error).
    protocol: str | None = None
    # Episode cap in control steps for every task, overriding the protocol's. None: each task's cap under
    # the protocol (bridge onevla 120; simpler 60, the eggplant 120; navigation 500), resolved here to that
    # number when the run's tasks share one and left None when they differ; config.json's
    # max_steps_by_task records each task's cap either way.
    max_steps: int | None = None
    turn_deg: float = 15.0  # [deg] navigation suites: the TURN angle (15, or 30 as the OneVLA release)
    image_size: int = 112  # [px] rendered observation size
    seed: int = 0  # episode i of every task uses seed + i
    media: int = 0  # the first `media` episodes of each policy and task also go to out/media/ as HTML pages
    baseline_episodes: int | None = None  # episodes per task of the policies after the first (None: episodes)
    workers: int = 1  # rollout processes (spawned, one torch thread each); results do not depend on it
    # How checkpoint and blind policies act (chunks, ensembling, gripper, CoT, weights).
    checkpoint: PolicyConfig = field(default_factory=PolicyConfig)
    out: str = "runs/eval"  # output directory (episodes.jsonl, summary.json, table.md, config.json)
    # Requirements on the summary, each "[POLICY@]TASK.METRIC OP NUMBER" (eval/gate.py), e.g.
    # "PutCarrotOnPlate.success_rate>=0.9" or "random@average.success_rate<=0.1" (POLICY: the first if left
    # out; OP: >= <= > < ==). Checked once summary.json is written: a failed one fails the run, naming it.
    require: tuple[str, ...] = ()
    junit: str | None = None  # a JUnit XML report to write (a test case per policy and task); None: none

    def __post_init__(self):
        object.__setattr__(self, "policy", expand_checkpoints(tuple(self.policy)))  # RUN/step-*: each saved
        valid = ", ".join(POLICY_FORMS)
        if not self.policy:
            raise ConfigError(f"policy needs at least one of {valid}")
        for name in self.policy:
            if not is_valid_policy(name):
                raise ConfigError(f"unknown policy {name!r}; valid policies: {valid}")
        if self.baseline_episodes is not None and not 0 < self.baseline_episodes <= self.episodes:
            raise ConfigError(
                f"baseline_episodes must be in [1, episodes={self.episodes}]; got {self.baseline_episodes}"
            )
        if self.workers <= 0:
            raise ConfigError(f"workers must be positive; got {self.workers}")
        outdir.check_kind(self.out, "eval directory")
        suite = get_suite(self.suite)
        if self.split is None:  # resolved here, so config.json records the split, protocol and cap used
            object.__setattr__(self, "split", suite.eval_split)
        if self.protocol is None:
            object.__setattr__(self, "protocol", suite.protocols[0])
        if self.protocol not in suite.protocols:
            owners = [name for name, other in SUITES.items() if self.protocol in other.protocols]
            hint = f" ({self.protocol!r} is a protocol of suite {', '.join(owners)})" if owners else ""
            raise ConfigError(
                f"protocol {self.protocol!r} is not one of suite {self.suite!r}'s: "
                f"{', '.join(suite.protocols)}{hint}"
            )
        if self.episodes <= 0:
            raise ConfigError(f"episodes must be positive; got {self.episodes}")
        if self.media < 0:
            raise ConfigError(
                f"media must be >= 0 (episodes per policy and task written as HTML); got {self.media}"
            )
        if self.split == "benchmark" and self.episodes > N_BENCHMARK:
            warnings.warn(
                f"episodes={self.episodes} > {N_BENCHMARK} on the benchmark split repeats configurations "
                "(episode i is configuration i % 24); the 95 % intervals count repeats as independent",
                stacklevel=2,
            )
        if isinstance(self.require, str):  # one requirement given from Python as a bare string
            object.__setattr__(self, "require", (self.require,))
        parse_requirements(self.require, self.policy, suite, self.env_ids())  # validates `tasks`, `require`
        if self.junit is not None and (not self.junit or Path(self.junit).is_dir()):
            raise ConfigError(f"junit must be a file to write (e.g. runs/eval/junit.xml); got {self.junit!r}")
        self.env_kwargs()  # validates the env fields
        caps = set(self.max_steps_by_task().values())
        if self.max_steps is None and len(caps) == 1:
            object.__setattr__(self, "max_steps", caps.pop())

    def env_kwargs(self) -> dict:
        """Keyword arguments of every env of the run, validated by the env's own config."""
        return get_suite(self.suite).env_kwargs(self)

    def env_ids(self) -> list[str]:
        return list(get_suite(self.suite).select(self.tasks))

    def max_steps_by_task(self) -> dict[str, int]:
        """env id -> the episode cap  [control steps] its env resolves for this run (the protocol's cap of
        the task, unless `max_steps` is given)."""
        suite = get_suite(self.suite)
        return {env_id: suite.env_config(env_id, self).max_steps for env_id in self.env_ids()}

    def record(self) -> dict:
        """The config as config.json holds it: its fields, plus each task's resolved cap."""
        return {**dataclasses.asdict(self), "max_steps_by_task": self.max_steps_by_task()}


def code_revision() -> str:
    """The git commit of the code (with '+dirty' when the tree has changes), or 'unknown'."""
    root = Path(__file__).resolve().parents[1]
    try:
        rev = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10
        )
        dirty = subprocess.run(
            ["git", "status", "--porcelain"], cwd=root, capture_output=True, text=True, timeout=10
        )
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"
    if rev.returncode != 0:
        return "unknown"
    return rev.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")


# Fields that decide what an episode is: a rerun into the same directory must keep them, or its finished
# episodes (keyed by policy, env id and seed) would be counted under settings they were not run with. The
# episode cap is compared task by task (max_steps_by_task), since a protocol's caps differ by task.
EPISODE_FIELDS = ("suite", "split", "randomization", "protocol", "image_size", "turn_deg")


def _check_same_settings(path: Path, config: EvalConfig) -> None:
    if not path.exists():
        return
    previous = json.loads(path.read_text())
    if "protocol" not in previous:  # written before protocols existed: run as the suite's default is now
        previous["protocol"] = get_suite(previous.get("suite", config.suite)).protocols[0]
    changed = outdir.changed_fields(previous, {name: getattr(config, name) for name in EPISODE_FIELDS})
    if changed:
        name, (before, now) = next(iter(changed.items()))
        raise ConfigError(
            f"{path.parent} holds episodes run with {name}={before!r}, not {now!r}; use another --out, or "
            f"the same {name} to resume"
        )
    by_task = previous.get("max_steps_by_task")
    for env_id, cap in config.max_steps_by_task().items():
        # A config.json written before max_steps_by_task held one cap for every task.
        before = by_task.get(env_id) if by_task is not None else previous.get("max_steps")
        if before is not None and before != cap:
            raise ConfigError(
                f"{path.parent} holds episodes of {env_id} run with max_steps={before!r}, not {cap!r}; use "
                "another --out, or the same max_steps and protocol to resume"
            )


def _check_same_policies(log: EpisodeLog, identities: dict[str, dict], out: Path) -> None:
    """Refuse a rerun whose policy (a checkpoint replaced at the same path, other --checkpoint.* settings)
    differs from the one that ran the directory's finished episodes of the same name."""
    # a --checkpoint.* setting added since those episodes ran (`draws`) acted as its default then
    defaults = {f.name: f.default for f in dataclasses.fields(PolicyConfig)}
    for r in log.finished().values():
        now = identities.get(r["policy"])
        before = r.get("policy_identity", {"policy": r["policy"]})  # built-ins before identities were kept
        if now is not None and "config" in before and "config" in now:
            added = {k: defaults[k] for k in now["config"].keys() - before["config"].keys() if k in defaults}
            before = {**before, "config": {**added, **before["config"]}}
        if now is None or before == now:
            continue
        differ = sorted(k for k in before.keys() | now.keys() if before.get(k) != now.get(k))
        was = ", ".join(f"{k}: {before.get(k)!r} -> {now.get(k)!r}" for k in differ)
        raise ConfigError(
            f"{out} holds episodes of {r['policy']} made by another policy ({was}); give another --out, or "
            "the same checkpoint and --checkpoint.* settings to resume"
        )


def _progress(total: int):
    """A callback printing one line per finished episode (count, policy, task, seed, outcome)."""
    count = 0

    def report(item: Item, result: dict) -> None:
        nonlocal count
        count += 1
        outcome = "success" if result[C.INFO_SUCCESS] else result[C.INFO_FAILURE_REASON]
        print(f"[{count}/{total}] {item.policy} {item.env_id} seed {item.seed}: {outcome}", flush=True)

    return report


def _crash_error(crashed: list[dict], out: Path) -> EvalError:
    first = crashed[0]
    last_line = first["traceback"].strip().splitlines()[-1]
    return EvalError(
        f"{len(crashed)} episode(s) crashed and were not counted, e.g. {first['policy']} on "
        f"{first['env_id']} seed {first['seed']}: {last_line} (tracebacks in {out / 'episodes.jsonl'}); "
        "the finished episodes are kept: fix the cause and rerun the same command to retry the crashed ones"
    )


def evaluate(config: EvalConfig) -> dict:
    """Run each (policy, task, seed) episode not yet finished in `out/episodes.jsonl`; write and return the
    summary. One evaluation at a time writes a directory (a second is refused, naming the first); SIGTERM
    stops it like Ctrl-C, keeping the finished episodes. Every policy is loaded and tried on one
    observation here, before any episode runs, so one that cannot load or act fails the run and records
    nothing. A crashed episode is logged (with its traceback) but never counted: the run then fails
    without a summary, and a rerun retries it."""
    out = Path(config.out)
    with outdir.lock(out), stop_on_sigterm(), _torch_threads_kept(config.policy):
        return _evaluate(config, out)


@contextlib.contextmanager
def _torch_threads_kept(policies: tuple[str, ...]):
    """Leave this process's torch thread count as the evaluation found it: loading a checkpoint policy sets
    it (PolicyConfig.threads, 1 by default), and a job that evaluates and then trains in one process (a
    study's next arm) would otherwise train on one thread."""
    if not any(_checkpoint_name(name) for name in policies):
        yield  # no checkpoint: torch is neither loaded nor set
        return
    import torch

    threads = torch.get_num_threads()
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def _evaluate(config: EvalConfig, out: Path) -> dict:
    if config.junit is not None:  # a failed run leaves none: CI must never show an earlier run's report
        Path(config.junit).unlink(missing_ok=True)
    _check_same_settings(out / "config.json", config)
    env_ids = config.env_ids()
    policies = load_policies(config.policy, config.checkpoint, env_ids[0], config.env_kwargs(), config.seed)
    identities = {name: policy_identity(p) for name, p in policies.items()}
    log = EpisodeLog(out / EPISODES_FILE)
    _check_same_policies(log, identities, out)
    outdir.write_atomic(out / "config.json", json.dumps(config.record(), indent=2) + "\n")
    for stale in ("summary.json", "table.md"):  # rewritten at the end; a failed run leaves none
        (out / stale).unlink(missing_ok=True)
    done = log.finished()
    seeds = [config.seed + i for i in range(config.episodes)]
    started = time.perf_counter()
    n_baseline = config.baseline_episodes or config.episodes
    policy_seeds = {name: seeds if i == 0 else seeds[:n_baseline] for i, name in enumerate(config.policy)}
    items = [Item(name, env_id, seed, seed < config.seed + config.media)
             for name in config.policy for env_id in env_ids for seed in policy_seeds[name]
             if (name, env_id, seed) not in done]  # fmt: skip
    setup = Setup(config.suite, config.env_kwargs(), config.checkpoint, str(out))
    progress = _progress(len(items))
    crashed: list[dict] = []

    def on_result(item: Item, result: dict) -> None:
        row = {"policy": item.policy, "env_id": item.env_id, "split": config.split,
               "policy_identity": identities[item.policy], **result}  # fmt: skip
        log.append(row)
        if result[C.INFO_FAILURE_REASON] == C.FAIL_CRASHED:
            crashed.append(row)
        progress(item, result)

    if config.workers > 1 and len(items) > 1:
        policies = {}  # the workers load their own; the parent's copies would only hold memory
    run_items(items, config.workers, setup, on_result, policies)
    if crashed:
        raise _crash_error(crashed, out)
    finished = log.finished()
    wanted = [(name, env_id, seed) for name, ss in policy_seeds.items() for env_id in env_ids for seed in ss]
    results = [finished[key] for key in wanted]
    for name in config.policy:
        for env_id in env_ids:
            rs = [r for r in results if r["policy"] == name and r["env_id"] == env_id]
            rate = sum(r[C.INFO_SUCCESS] for r in rs) / max(len(rs), 1)
            print(f"{env_id:42s} {name:8s} {len(rs):3d} episodes  success {100 * rate:5.1f} %", flush=True)
    meta = {
        "suite": config.suite,
        "split": config.split,
        "randomization": config.randomization if config.split == "train" else "none",
        "protocol": config.protocol,
        "max_steps": config.max_steps,  # the cap of every task, or None where the protocol's caps differ
        "max_steps_by_task": config.max_steps_by_task(),  # env id -> the cap its episodes ran to
        "seeds": seeds,
        "checkpoints": {name: identity for name, identity in identities.items() if ":" in name},
        "code_revision": code_revision(),
        "wall_time_s": round(time.perf_counter() - started, 1),
    }
    suite = get_suite(config.suite)
    if suite.task_type == C.TASK_NAVI:  # one protocol for the suite's envs: they differ only in style
        meta["nav_rules"] = suite.env_config(env_ids[0], config).rules()
    summary = summarize(results, list(config.policy), env_ids, meta, suite)
    table = write_summary(out, summary)
    print("\n" + table)
    curve = write_curve(summary, out)
    if curve is not None:
        print(f"learning curve: {curve}")
    gate(summary, parse_requirements(config.require, config.policy, suite, env_ids), config.junit, out)
    return summary
