"""`onevla eval`: closed-loop evaluation of policies on a suite, written as the report of report.py."""

import dataclasses
import json
import subprocess
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym

from onevla.errors import ConfigError
from onevla.eval.policies import POLICIES, make_policy
from onevla.eval.report import EpisodeLog, summarize, write_summary
from onevla.eval.rollout import run_episode
from onevla.sim import contracts as C
from onevla.sim.layouts import N_BENCHMARK
from onevla.sim.suites import get_suite


@dataclass(frozen=True)
class EvalConfig:
    """Closed-loop evaluation of policies on a suite: what to evaluate and where to write the report."""

    policy: tuple[str, ...] = ("expert",)  # policies to roll out; the first is the one under evaluation
    suite: str = "bridge"  # a suite in onevla.sim.suites.SUITES
    # None: the suite's default. Bridge: benchmark (the 24 fixed configurations per task) or train (drawn
    # layouts); navigation (r2r, rxr): val_unseen (default), val_seen or train.
    split: str | None = None
    episodes: int = N_BENCHMARK  # episodes per task; on the benchmark split episode i is configuration i % 24
    tasks: tuple[str, ...] = ()  # restrict to these tasks (env ids or task names); empty: the whole suite
    randomization: str = "full"  # randomisation level on the train split (none | low | full)
    # episode cap; None: the suite's (bridge 120 as the OneVLA release, SimplerEnv uses 60; navigation 500)
    max_steps: int | None = None
    turn_deg: float = 15.0  # [deg] navigation suites: the TURN angle (15, or 30 as the OneVLA release)
    image_size: int = 112  # [px] rendered observation size
    seed: int = 0  # episode i of every task uses seed + i
    media: int = 0  # the first `media` episodes of each policy and task also go to out/media/ as HTML pages
    out: str = "runs/eval"  # output directory (episodes.jsonl, summary.json, table.md, config.json)

    def __post_init__(self):
        if not self.policy:
            raise ConfigError(f"policy needs at least one of {', '.join(POLICIES)}")
        for name in self.policy:
            if name not in POLICIES:
                raise ConfigError(f"unknown policy {name!r}; valid policies: {', '.join(POLICIES)}")
        suite = get_suite(self.suite)
        if self.split is None:  # resolved here, so config.json records the split and cap actually used
            object.__setattr__(self, "split", suite.eval_split)
        if self.max_steps is None:
            object.__setattr__(self, "max_steps", suite.max_steps)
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
        self.env_ids()  # validates `tasks`
        self.env_kwargs()  # validates the env fields

    def env_kwargs(self) -> dict:
        """Keyword arguments of every env of the run, validated by the env's own config."""
        return get_suite(self.suite).env_kwargs(self)

    def env_ids(self) -> list[str]:
        return list(get_suite(self.suite).select(self.tasks))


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
# episodes (keyed by policy, env id and seed) would be counted under settings they were not run with.
EPISODE_FIELDS = ("suite", "split", "randomization", "max_steps", "image_size", "turn_deg")


def _check_same_settings(path: Path, config: EvalConfig) -> None:
    if not path.exists():
        return
    previous = json.loads(path.read_text())
    for name in EPISODE_FIELDS:
        if name in previous and previous[name] != getattr(config, name):
            raise ConfigError(
                f"{path.parent} holds episodes run with {name}={previous.get(name)!r}, not "
                f"{getattr(config, name)!r}; use another --out, or the same {name} to resume"
            )


def _write_media(out: Path, env, policy: str, env_id: str, seed: int, states: list) -> None:
    """The episode as a self-contained meshcat page: out/media/<policy>/<task>-seed<seed>.html."""
    import numpy as np

    from onevla.sim.meshcat_scene import export_html
    from onevla.sim.suites import task_name

    base = env.unwrapped
    path = out / "media" / policy / f"{task_name(env_id)}-seed{seed}.html"
    path.parent.mkdir(parents=True, exist_ok=True)
    title = f"{env_id} seed {seed} ({policy})"
    export_html(base.model, np.stack(states), path, fps=env.metadata["render_fps"], title=title,
                instruction=base.layout.instruction)  # fmt: skip


def evaluate(config: EvalConfig) -> dict:
    """Run each (policy, task, seed) episode not yet in `out/episodes.jsonl`; write and return the summary."""
    out = Path(config.out)
    _check_same_settings(out / "config.json", config)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(dataclasses.asdict(config), indent=2) + "\n")
    log = EpisodeLog(out / "episodes.jsonl")
    done = log.done()
    env_ids = config.env_ids()
    seeds = [config.seed + i for i in range(config.episodes)]
    started = time.perf_counter()
    for env_id in env_ids:
        env = gym.make(env_id, **config.env_kwargs())
        try:
            for name in config.policy:
                policy = make_policy(name)
                todo = [s for s in seeds if (name, env_id, s) not in done]
                for seed in todo:
                    states = [] if seed < config.seed + config.media else None
                    result = run_episode(env, policy, seed, states=states, suite=get_suite(config.suite))
                    if states is not None:
                        _write_media(out, env, name, env_id, seed, states)
                    log.append({"policy": name, "env_id": env_id, "split": config.split, **result})
                rs = [
                    r
                    for r in log.results
                    if r["policy"] == name and r["env_id"] == env_id and r["seed"] in seeds
                ]
                rate = sum(r[C.INFO_SUCCESS] for r in rs) / max(len(rs), 1)
                print(
                    f"{env_id:42s} {name:8s} {len(rs):3d} episodes  success {100 * rate:5.1f} %", flush=True
                )
        finally:
            env.close()
    results = [
        r
        for r in log.results
        if r["seed"] in seeds and r["env_id"] in env_ids and r["policy"] in config.policy
    ]
    meta = {
        "suite": config.suite,
        "split": config.split,
        "randomization": config.randomization if config.split == "train" else "none",
        "max_steps": config.max_steps,
        "seeds": seeds,
        "code_revision": code_revision(),
        "wall_time_s": round(time.perf_counter() - started, 1),
    }
    summary = summarize(results, list(config.policy), env_ids, meta, get_suite(config.suite))
    table = write_summary(out, summary)
    print("\n" + table)
    return summary
