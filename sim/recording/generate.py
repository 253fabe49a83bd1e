"""`onevla generate`: record expert demonstrations of a suite into one LeRobot v3 dataset.

Work items are (env_id, seed) pairs in a fixed order (tasks in suite order, then seeds). Workers (spawned
processes, `workers > 1`) take items round-robin, run the DART-perturbed expert, render, PNG-encode and
draw VQA items; the parent commits finished episodes to the dataset strictly in item order, so the dataset
is the same whatever the worker count or timing, and a kill leaves a dataset holding a prefix of the items
that loads. Rerunning the same command skips committed items and the ones recorded as failed in
`meta/generation.json`, and completes the dataset. Failed episodes (the expert missed) are counted and
reported, never written.

Recording: at each control step the frame holds the observation *before* the step, the simulator state
(`mj_getState`, full physics) at that moment, the clean expert label (`action`), the executed perturbed
action (`action.executed`), the expert's native action, its chain of thought and the instruction. Recording
stops `frames_after_done` frames after the expert reports "done" (or at the env's cap), and the episode is
kept if the env judges it a success at that last frame.
"""

import dataclasses
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from onevla import outdir
from onevla.errors import ConfigError
from onevla.processes import process_pool, stop_on_sigterm
from onevla.sim import contracts as C
from onevla.sim.data import schema as S
from onevla.sim.registry import get_suite

GENERATION_META = "meta/generation.json"  # our sidecar: the command's config and the failed items


@dataclass(frozen=True)
class GenerateConfig:
    """What to record and where; the resolved config is saved in the dataset's meta/generation.json."""

    suite: str = "bridge"  # a suite in onevla.sim.registry.SUITES; one dataset per suite and robot
    tasks: tuple[str, ...] = ()  # restrict to these tasks (env ids or task names); empty: the whole suite
    episodes: int = 50  # attempts per task (seeds seed .. seed + episodes - 1); failures are not written
    workers: int = 1  # recording processes (spawned); 1 records in this process
    seed: int = 0  # first episode seed
    out: str | None = None  # dataset root; None: runs/data/<suite>
    # env split to record from (bridge: train | benchmark; navigation: train | val_seen | val_unseen)
    split: str = "train"
    randomization: str = "full"  # bridge: none | low | full
    image_size: int = 112  # [px] a multiple of 28
    max_steps: int | None = None  # env cap in control steps; None: the suite's (bridge 120, navigation 500)
    noise_pos: float = 0.01  # [m] bridge: DART noise std on executed translations (labels stay clean)
    noise_rot: float = 0.0  # [rad] bridge: DART noise std on executed rotations
    p_random: float = 0.1  # navigation: probability of executing a random command (labels stay clean)
    turn_deg: float = 15.0  # [deg] navigation: the TURN angle (15, or 30 as the OneVLA release)
    frames_after_done: int = 2  # frames kept once the expert is done (its terminal, zero-delta labels)
    vqa_per_frame: int = 1  # VQA items drawn per recorded frame (0: none)
    progress: bool = True  # show a progress bar (episodes/s and ETA) on stderr
    # DAgger (Ross et al. 2011): a trained policy (checkpoint:RUN) drives each step with probability
    # 1 - beta, the expert otherwise; the expert's label is recorded at every visited state, and episodes
    # are kept whatever their outcome. Recorded by onevla.eval.dagger (the policy needs torch; sim/ does
    # not load it). Empty: the expert alone, as always.
    policy: str = ""
    beta: float = 0.0  # with `policy`: probability the expert's action is executed at a step

    def __post_init__(self):
        suite = get_suite(self.suite)
        suite.select(self.tasks)
        if self.out is None:  # resolved here, so meta/generation.json records what was used
            object.__setattr__(self, "out", f"runs/data/{self.suite}")
        outdir.check_kind(self.out, "dataset")
        if self.max_steps is None:
            object.__setattr__(self, "max_steps", suite.max_steps)
        if self.episodes <= 0:
            raise ConfigError(f"episodes must be positive; got {self.episodes}")
        if self.workers <= 0:
            raise ConfigError(f"workers must be positive; got {self.workers}")
        self.env_kwargs()  # split, image_size, max_steps, ...: the env's own checks
        if not 0 <= self.p_random < 1:
            raise ConfigError(f"p_random must be in [0, 1); got {self.p_random}")
        if not 0 <= self.beta <= 1:
            raise ConfigError(
                f"beta must be a probability in [0, 1] (the expert's share of steps); got {self.beta}"
            )
        for name in ("noise_pos", "noise_rot", "frames_after_done", "vqa_per_frame"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name} must be >= 0; got {getattr(self, name)}")
        from onevla.sim.vqa import vqa_types

        types = vqa_types(suite.task_type)
        if self.vqa_per_frame > len(types):
            raise ConfigError(f"vqa_per_frame must be at most {len(types)} (the question types); got "
                              f"{self.vqa_per_frame}")  # fmt: skip

    def items(self) -> list[tuple[str, int]]:
        """The (env_id, seed) work items in commit order."""
        env_ids = get_suite(self.suite).select(self.tasks)
        return [(env_id, self.seed + i) for env_id in env_ids for i in range(self.episodes)]

    def env_kwargs(self) -> dict:
        return get_suite(self.suite).env_kwargs(self)


def dataset_spec(config: GenerateConfig) -> S.DatasetSpec:
    """The schema of the suite's dataset at this config's image size (from a real env, so it cannot drift)."""
    import mujoco

    from onevla.sim.registry import make

    suite = get_suite(config.suite)
    env = make(suite.env_ids[0], **config.env_kwargs())
    try:
        base = env.unwrapped
        n_state = mujoco.mj_stateSize(base.model, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        cameras = tuple(base.config.cameras)
    finally:
        env.close()
    return S.DatasetSpec(
        suite=suite.name, robot=suite.robot, fps=suite.fps, cameras=cameras, image_size=config.image_size,
        state_dim=C.STATE_DIM, action_dim=C.ACTION_DIM, native_action_dim=suite.native_action_dim,
        sim_state_dim=n_state, action_names=C.ACTION_NAMES,
        keypoint_names=C.TASK_KEYPOINT_NAMES[suite.task_type],
    )  # fmt: skip


# --- recording (runs in the worker processes) ------------------------------------------------------------
_ENVS: dict[tuple, object] = {}  # per process: (env id, env kwargs) -> env, built once


def record_episode(config: GenerateConfig, spec: S.DatasetSpec, env_id: str, seed: int, driver=None) -> dict:
    """Record one expert episode. Returns {"ok", "episode" (EncodedEpisode), "meta", "vqa", "reason"}.

    `driver` (DAgger): an object with `reset(env, seed)` and `act(obs, expert_step) -> (action, driven)`,
    called at every step, whose action is executed instead of the expert's; `driven` says whether its own
    policy chose it. The frames keep the expert's labels; the episode is kept whatever its outcome, and its
    metrics record the round (`policy`, `beta`), the share of steps the policy drove (`policy_share`) and why
    it ended (`end`): the env ended it ("terminated": a STOP, a forced stop, a failure; "truncated": the cap),
    or the loop did, `frames_after_done` frames after the expert's phase turned done ("expert_done": on
    navigation, a policy that drives on at the goal instead of stopping)."""
    from onevla.sim.data.writer import encode_episode
    from onevla.sim.registry import make
    from onevla.sim.vqa import questions_for_frame

    suite = get_suite(config.suite)
    key = (env_id, *sorted(config.env_kwargs().items()))
    if key not in _ENVS:
        _ENVS[key] = make(env_id, **config.env_kwargs())
    env = _ENVS[key]
    base = env.unwrapped
    obs, info = env.reset(seed=seed)
    expert = suite.make_expert(base, config.noise_pos, config.noise_rot, p_random=config.p_random)
    expert.reset(seed)
    rng = np.random.default_rng([seed, 31337])
    if driver is not None:
        driver.reset(base, seed)
    frames, vqa = [], []
    after_done = driven = 0
    terminated = truncated = False
    while not (terminated or truncated) and after_done <= config.frames_after_done:
        step = expert.act(obs)
        executed = step.action
        if driver is not None:
            executed, by_policy = driver.act(obs, step)
            driven += by_policy
        frame = {S.IMAGE_PREFIX + cam: image for cam, image in obs[C.OBS_IMAGES].items()}
        frame.update({
            S.STATE: obs[C.OBS_STATE],
            S.SIM_STATE: base.physics_state(),
            S.ACTION: step.label,
            S.ACTION_EXECUTED: executed,
            S.ACTION_NATIVE: suite.native_action(step),
            S.TASK_TYPE: obs[C.OBS_TASK],
            S.COT: step.cot,
            S.INSTRUCTION: obs[C.OBS_INSTRUCTION],
        })  # fmt: skip
        if spec.keypoint_names:
            frame[S.KEYPOINTS] = base.image_keypoints()
        items = questions_for_frame(base, rng, n=config.vqa_per_frame) if config.vqa_per_frame else []
        # The questions are about the scene; the first camera (third-person) is the frame they are asked on.
        vqa += [{S.VQA_FRAME_INDEX: len(frames), S.VQA_CAMERA: spec.cameras[0], **dataclasses.asdict(item)}
                for item in items]  # fmt: skip
        frames.append(frame)
        after_done += step.phase == "done"
        obs, _, terminated, truncated, info = env.step(executed)
    if not info[C.INFO_SUCCESS] and driver is None:
        return {
            "ok": False,
            "reason": info[C.INFO_FAILURE_REASON] or f"{C.FAIL_NOT_ON_TARGET} ({step.phase})",
        }
    if suite.task_type == C.TASK_NAVI:
        keys = (*suite.result_flags, *suite.result_values, C.INFO_ELAPSED_STEPS)
    else:
        keys = (C.INFO_SUCCESS, C.INFO_RELEASED_SUCCESS, C.INFO_GRASPED_EVER, C.INFO_MOVED_CORRECT,
                C.INFO_IK_FAILURES, C.INFO_ELAPSED_STEPS)  # fmt: skip
    metrics = {k: info[k] for k in keys}
    if driver is not None:  # which round recorded it, how much of it the policy drove, and why it ended
        end = "terminated" if terminated else "truncated" if truncated else "expert_done"
        metrics.update(policy=config.policy, beta=config.beta, policy_share=driven / max(len(frames), 1),
                       end=end)  # fmt: skip
    meta = {S.EP_SEED: seed, S.EP_SUITE: suite.name, S.EP_ENV_ID: env_id, S.EP_SPLIT: config.split,
            S.EP_SCENE: base.layout_dict(), S.EP_METRICS: metrics}  # fmt: skip
    return {"ok": True, "episode": encode_episode(spec, frames), "meta": meta, "vqa": vqa}


# --- the parent: ordered commits --------------------------------------------------------------------------
def generate(config: GenerateConfig, record=record_episode) -> dict:
    """Record every item not yet committed or known to fail; return a report of the run. One generator at
    a time writes a dataset (a second is refused, naming the first). `record` records one item in a worker
    (`record_episode`'s signature, picklable): onevla.eval.dagger passes its policy-driven one."""
    if config.policy and record is record_episode:
        raise ConfigError(f"policy {config.policy!r}: a policy-driven (DAgger) recording is made by "
                          "onevla.eval.dagger (`onevla generate --policy` runs it); sim/ records the expert "
                          "alone")  # fmt: skip
    with outdir.lock(config.out):
        return _generate(config, record)


def _generate(config: GenerateConfig, record) -> dict:
    from onevla.sim.data.reader import geometry_mismatch
    from onevla.sim.data.writer import DatasetWriter

    spec = dataset_spec(config)
    root = Path(config.out)
    writer = DatasetWriter(root, spec)
    sidecar = root / GENERATION_META
    previous = json.loads(sidecar.read_text()) if sidecar.exists() else {}
    _check_same_recording(previous.get("config"), config, sidecar)
    failed: dict[str, str] = previous.get("failed", {})  # "env_id|seed" -> reason
    episodes = writer.episodes_meta()
    mismatch = geometry_mismatch(episodes)
    if mismatch:  # a resumed recording would mix two geometries in one dataset
        raise ConfigError(f"{root}: {mismatch}")
    committed = {(ep[S.EP_ENV_ID], int(ep[S.EP_SEED])) for ep in episodes}
    todo = [it for it in config.items() if it not in committed and f"{it[0]}|{it[1]}" not in failed]

    def save_sidecar() -> None:
        outdir.write_atomic(
            sidecar, json.dumps({"config": dataclasses.asdict(config), "failed": failed}, indent=2) + "\n"
        )

    save_sidecar()
    bar = _progress(len(todo), config.progress)
    started = time.perf_counter()
    written = 0
    finished_at = []  # [s] perf_counter at each finished item, for the steady-state rate
    # SIGTERM stops the run like Ctrl-C: the workers are killed, the committed episodes stay (a write is
    # atomic per episode), and the same command completes the dataset later.
    with stop_on_sigterm(), bar:  # tqdm closes its bar on leaving the block
        for (env_id, seed), result in _ordered_results(config, spec, todo, record):
            finished_at.append(time.perf_counter())
            if result["ok"]:
                writer.write_episode(result["episode"], result["meta"], result["vqa"])
                written += 1
            else:
                failed[f"{env_id}|{seed}"] = result["reason"]
                save_sidecar()
            bar.update(1)
    elapsed = time.perf_counter() - started
    report = {
        "dataset": str(root),
        "attempted": len(todo),
        "written": written,
        "failed_this_run": len(todo) - written,
        "failed_total": len(failed),
        "episodes": writer.num_episodes,
        "frames": writer.num_frames,
        "seconds": round(elapsed, 1),
        "episodes_per_s": round(len(todo) / elapsed, 3) if elapsed > 0 and todo else 0.0,
        # From the first finished item to the last: without the workers' start-up (imports, env builds).
        "steady_episodes_per_s": (
            round((len(finished_at) - 1) / (finished_at[-1] - finished_at[0]), 3)
            if len(finished_at) > 2
            else 0.0
        ),
    }
    print(json.dumps(report, indent=2))
    return report


# Fields a rerun may change: they do not change how an episode is recorded (more episodes, tasks, a dataset
# moved or copied to another --out, ...), or they are a DAgger round's, appended to the expert's dataset
# (the policy and beta; each episode's metrics record the share of its steps the policy drove).
_RUN_FIELDS = ("out", "tasks", "episodes", "workers", "seed", "progress", "policy", "beta")


def _check_same_recording(previous: dict | None, config: GenerateConfig, sidecar: Path) -> None:
    """A rerun into a dataset must record the way its episodes were recorded, or the dataset would mix."""
    if previous is None:
        return
    current = dataclasses.asdict(config)
    differ = outdir.changed_fields(previous, current, [k for k in current if k not in _RUN_FIELDS])
    if differ:
        was = ", ".join(f"{k}={before!r}" for k, (before, _) in differ.items())
        raise ConfigError(f"{sidecar.parent.parent} was recorded with {was}; rerun with those settings to "
                          "complete it, or write a new dataset with another --out")  # fmt: skip


def _ordered_results(config: GenerateConfig, spec: S.DatasetSpec, todo: list[tuple[str, int]], record):
    """Yield ((env_id, seed), result) in `todo` order, recording with `config.workers` processes."""
    if config.workers == 1:
        for env_id, seed in todo:
            yield (env_id, seed), record(config, spec, env_id, seed)
        return
    in_flight = 2 * config.workers  # bounded look-ahead: finished episodes wait in memory for their turn
    with process_pool(config.workers) as pool:
        futures = {}
        next_submit = 0
        for position, item in enumerate(todo):
            while next_submit < len(todo) and next_submit < position + in_flight:
                futures[next_submit] = pool.submit(record, config, spec, *todo[next_submit])
                next_submit += 1
            yield item, futures.pop(position).result()


def _progress(total: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, unit="ep", desc="generate", disable=not enabled, file=sys.stderr,
                smoothing=0.1)  # fmt: skip
