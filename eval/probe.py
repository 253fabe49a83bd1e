"""`onevla probe`: why a checkpoint fails, per task. Bridge: where its first action goes and what it finds in
its first frame; navigation: whether it names its expert's commands along the expert's own paths.

Closed-loop success says whether a policy works; this says why a manipulation policy does not reach its
object. On the first frame of each of the first `episodes` configurations of a split (the gripper over the
workspace centre, nothing moved yet):
- the first predicted action (the mean of `draws` noise draws, env units) is fitted over the episodes as
      (dx, dy) = a * u_source + b * u_target + c,
  u being the unit direction in the base frame from the tool centre to the source's and to the target's
  centre, by least squares pooled over x and y. The expert's first action gives a of about 28 mm (its step
  toward the source) and b of about 0; a model that goes for its object has a > 0, one that moves away
  from the target b < 0.
- where the checkpoint has a keypoint head, the RMS error of its maps' estimates against the env's
  `image_keypoints()` over the episodes, per keypoint (source, target, tool centre), in pixels of the
  model's image.

Navigation (`--suite r2r|rxr`) says whether a policy fails to imitate its expert or fails on the states its
own mistakes lead to (compounding errors, which DAgger rounds address). The shortest-path expert drives each
of the first `episodes` episodes of the split while the checkpoint, replanning at every step and keeping its
own frame history, names its command at every state; the probe reports how often it names the expert's
(over all steps, and per expert command with the 4 x 4 confusion counts), and what its STOP does: in how many
episodes it would stop at the expert's stop step and how many earlier, and its raw STOP score at the goal
against its largest before it (a threshold can only work where the goal scores highest). It also calibrates
that threshold: the STOP score that, under `--checkpoint.stop-threshold` (STOP when the score reaches it,
else the best other command), makes the most episodes stop at the goal and not before on these paths. Take
it from `--split val_seen` (never from val_unseen, which it would then be tuned on). Where the checkpoint
has a keypoint head, it also gives its maps' RMS error at every state against the env's `image_keypoints()`
(where the shortest path runs 1.5, 3 and 5 m ahead in the egocentric image), beside the error of always
guessing those points' mean over the same states: a map that reads the way on scores below that guess.
"""

import itertools
import json
import warnings
from dataclasses import asdict, dataclass

import numpy as np

from onevla import outdir
from onevla.errors import ConfigError
from onevla.sim import contracts as C
from onevla.sim.registry import get_suite


@dataclass(frozen=True)
class ProbeConfig:
    checkpoint: str  # RUN (its last checkpoint) or RUN/step-XXXXXXX or a checkpoint directory
    suite: str = "bridge"  # bridge: first actions and keypoints; r2r | rxr: commands along the expert's paths
    # None: the suite's evaluation split (bridge: benchmark, the 24 configurations per task; navigation:
    # val_unseen). Bridge: benchmark or train (drawn layouts); navigation: train, val_seen or val_unseen.
    split: str | None = None
    randomization: str = "low"  # Bridge's train split: randomisation level of the drawn layouts
    image_size: int = 112  # [px] rendered observation size (as `onevla eval --image-size`)
    turn_deg: float = 15.0  # [deg] navigation: the TURN angle of the envs (as `onevla eval --turn-deg`)
    episodes: int = 24  # first configurations (benchmark) or seeds 0..n-1 (other splits) per task
    # noise draws averaged per model call: Bridge into its first action; navigation as `onevla eval
    # --checkpoint.draws` (a STOP threshold is calibrated with the evaluation's)
    draws: int = 4
    # denoising steps of the head, as `onevla eval --checkpoint.num-steps` (a STOP threshold is calibrated
    # with the evaluation's); None: the model's
    num_steps: int | None = None
    threads: int = 2  # torch threads
    json: str = ""  # also write the result here

    def __post_init__(self):
        if self.episodes < 3 or self.draws < 1:
            raise ConfigError(
                f"episodes must be >= 3 (the fit has 3 coefficients) and draws >= 1; got {self.episodes}, "
                f"{self.draws}"
            )
        suite = get_suite(self.suite)
        if self.split is None:
            object.__setattr__(self, "split", suite.eval_split)
        self.env_kwargs()  # validates the split (and the turn angle) with the env's own config

    def env_kwargs(self) -> dict:
        """Keyword arguments of the probed envs, checked by the env's config (cameras aside)."""
        return get_suite(self.suite).env_kwargs(self)


def fit_first_action(actions: np.ndarray, to_source: np.ndarray, to_target: np.ndarray) -> dict[str, float]:
    """Least squares of (N, 2) first-action (dx, dy) [m] on the unit directions of (N, 2) offsets to the
    source and the target: {"a", "b", "c"} [m], pooled over x and y."""
    u_src = to_source / np.linalg.norm(to_source, axis=1, keepdims=True)
    u_tgt = to_target / np.linalg.norm(to_target, axis=1, keepdims=True)
    design = np.stack([u_src.ravel(), u_tgt.ravel(), np.ones(u_src.size)], axis=1)
    (a, b, c), *_ = np.linalg.lstsq(design, np.asarray(actions, float).ravel(), rcond=None)
    return {"a": float(a), "b": float(b), "c": float(c)}


def probe(config: ProbeConfig) -> dict:
    """{env_id: row}: Bridge rows have "a_mm", "b_mm", "c_mm", "episodes" and with a keypoint head
    "keypoint_rms_px"; navigation rows are `_probe_navigation`'s."""
    from onevla.eval.checkpoint_policy import CheckpointPolicy
    from onevla.eval.policy_config import PolicyConfig
    from onevla.sim.registry import make

    suite = get_suite(config.suite)
    navigation = suite.task_type == C.TASK_NAVI
    draws = config.draws if navigation else 1  # Bridge averages its own draws of the first action
    acting = PolicyConfig(threads=config.threads, num_steps=config.num_steps, draws=draws)
    policy = CheckpointPolicy(config.checkpoint, acting)
    probe_task = _probe_navigation if navigation else _probe_bridge
    out: dict[str, dict] = {}
    for env_id in suite.env_ids:
        env = make(env_id, **config.env_kwargs(), cameras=tuple(policy.model.config.cameras(suite.task_type)))
        try:
            for warning in policy.mismatch_warnings(suite.task_type, env.unwrapped.config):
                warnings.warn(warning, stacklevel=2)
            out[env_id] = probe_task(config, policy, env)
        finally:
            env.close()
    if config.json:
        outdir.write_atomic(
            config.json, json.dumps({"config": asdict(config), "tasks": out}, indent=1) + "\n"
        )
    return out


def _probe_bridge(config: ProbeConfig, policy, env) -> dict:
    """The first-action fit and the keypoint errors of one Bridge task's first frames."""
    model, u = policy.model, env.unwrapped
    half_px = model.config.vision.image_size / 2
    actions, to_source, to_target, errors = [], [], [], []
    for seed in range(config.episodes):
        obs, _ = env.reset(seed=seed)
        policy.reset(env, seed)
        sample = policy.observation_sample(obs)
        first = np.mean([model.sample_actions(sample, seed=k)[0] for k in range(config.draws)], axis=0)
        tcp = u.tcp_pos()[:2]
        actions.append(first[C.MANI_POS_SLICE][:2])
        to_source.append(u.object_pose(u.task.source)[0][:2] - tcp)
        to_target.append(u.object_pose(u.task.target)[0][:2] - tcp)
        if model.keypoint_head is not None:
            errors.append(model.predict_keypoints(sample) - u.image_keypoints())
    fit = fit_first_action(np.array(actions), np.array(to_source), np.array(to_target))
    row = {f"{k}_mm": round(v * 1000, 2) for k, v in fit.items()} | {"episodes": config.episodes}
    if errors:
        row["keypoint_rms_px"] = keypoint_rms_px(errors, C.TASK_MANI, half_px)  # source, target, tcp
    return row


def keypoint_rms_px(errors, task: str, half_px: float) -> dict[str, float]:
    """{keypoint: RMS error in pixels} over `errors` ((N, K) or N arrays (K,), image units, in `task`'s
    keypoint order, C.TASK_KEYPOINT_NAMES), named without their "_x" suffix."""
    pairs = np.array(errors, float).reshape(len(errors), -1, 2)
    rms = np.sqrt((pairs**2).sum(-1).mean(0)) * half_px
    names = [n.removesuffix("_x") for n in C.TASK_KEYPOINT_NAMES[task][::2]]
    return dict(zip(names, np.round(rms, 2).tolist(), strict=True))


def _probe_navigation(config: ProbeConfig, policy, env) -> dict:
    """The checkpoint's commands along the expert's paths of one navigation env: {"episodes", "steps",
    "agreement" (share of steps it names the expert's command), "recall" {command: share of that expert
    command's steps it names, None where the expert never gave it}, "confusion" (4 x 4 counts, rows the
    expert's command, columns the checkpoint's, in NAV_COMMANDS order), "stop_at_goal" and "early_stop"
    (shares of episodes it names STOP at the expert's stop step, and at some step before it), "p_stop_goal"
    and "p_stop_before" (its raw STOP score at the stop step and its largest before, averaged over the
    episodes), "goal_scores_highest" (share of episodes whose stop step has the largest STOP score),
    "stop_threshold" and "threshold_stop_at_goal" (`calibrate_stop_threshold` on these episodes)}; with a
    keypoint head also "keypoint_rms_px" and "keypoint_rms_px_mean" (`keypoint_rms_px` of its maps and of
    the truth's mean over these states)."""
    expert = get_suite(config.suite).make_expert(env.unwrapped, 0.0, 0.0)
    model = policy.model
    predicted, truth = [], []  # keypoints at every state, with a keypoint head
    confusion = np.zeros((len(C.NAV_COMMANDS), len(C.NAV_COMMANDS)), int)
    at_goal = early = highest = 0
    p_goal, p_before = [], []
    for seed in range(config.episodes):
        obs, _ = env.reset(seed=seed)
        expert.reset(seed)
        policy.reset(env, seed)
        stop_scores, named = [], []
        terminated = truncated = False
        while not (terminated or truncated):
            step = expert.act(obs)
            if model.keypoint_head is not None:  # before act(), which moves the frame history on
                predicted.append(model.predict_keypoints(policy.observation_sample(obs)))
                truth.append(env.unwrapped.image_keypoints())
            command = C.nav_command(policy.act(obs))  # the checkpoint sees every state the expert reaches
            confusion[step.command, command] += 1
            stop_scores.append(float(policy.last_raw[C.NAV_STOP_INDEX]))
            named.append(command)
            obs, _, terminated, truncated, _ = env.step(step.action)
        # the expert's episode ends on its STOP (the last step); a capped one has no stop step to judge
        if step.command != C.NAV_STOP_INDEX:
            continue
        at_goal += named[-1] == C.NAV_STOP_INDEX
        early += C.NAV_STOP_INDEX in named[:-1]
        before = max(stop_scores[:-1], default=-np.inf)
        highest += stop_scores[-1] > before
        p_goal.append(stop_scores[-1])
        p_before.append(before)
    given = confusion.sum(1)
    recall = {name: _share(confusion[i, i], given[i]) for i, name in enumerate(C.NAV_COMMANDS)}
    finite_before = [p for p in p_before if np.isfinite(p)]
    threshold, threshold_share = calibrate_stop_threshold(p_goal, p_before)
    keypoints = {}
    if truth:
        half_px = model.config.vision.image_size / 2
        truth = np.array(truth, float)
        keypoints = {
            "keypoint_rms_px": keypoint_rms_px(np.array(predicted) - truth, C.TASK_NAVI, half_px),
            "keypoint_rms_px_mean": keypoint_rms_px(truth.mean(0) - truth, C.TASK_NAVI, half_px),
        }
    return {
        "episodes": config.episodes,
        "steps": int(confusion.sum()),
        "agreement": _share(np.trace(confusion), confusion.sum()),
        "recall": recall,
        "confusion": confusion.tolist(),
        "stop_at_goal": _share(at_goal, len(p_goal)),
        "early_stop": _share(early, len(p_goal)),
        "p_stop_goal": round(float(np.mean(p_goal)), 4) if p_goal else None,
        "p_stop_before": round(float(np.mean(finite_before)), 4) if finite_before else None,
        "goal_scores_highest": _share(highest, len(p_goal)),
        "stop_threshold": threshold,
        "threshold_stop_at_goal": threshold_share,
        **keypoints,
    }


def calibrate_stop_threshold(goal: list[float], before: list[float]) -> tuple[float | None, float | None]:
    """The STOP threshold in [0, 1] that makes the most episodes stop at their goal and not before, and that
    share of the episodes; (None, None) without episodes, (None, 0.0) when no threshold stops any at its goal.

    Episode i stops at its goal under threshold t when before[i] < t <= goal[i] (its largest STOP score before
    the stop step, and its score at it). The count is constant between consecutive ends of these intervals,
    so the middles of those segments are the candidates; ties go to the wider segment (the larger margin)."""
    if not goal:
        return None, None
    ends = sorted({0.0, 1.0} | {float(e) for e in (*goal, *before) if 0.0 < e < 1.0})
    best, best_count, best_width = None, 0, 0.0
    for lo, hi in itertools.pairwise(ends):
        t = (lo + hi) / 2
        count = sum(b < t <= g for b, g in zip(before, goal, strict=True))
        if count > best_count or (count == best_count and count and hi - lo > best_width):
            best, best_count, best_width = t, count, hi - lo
    return (None if best is None else round(best, 4)), _share(best_count, len(goal))


def _share(count, total) -> float | None:
    """count / total rounded to 4 places; None when there is nothing to count."""
    return round(float(count) / float(total), 4) if total else None


def probe_main(config: ProbeConfig) -> None:
    """Print one line per task."""
    for env_id, row in probe(config).items():
        print(f"{env_id}: {_summary(row)}", flush=True)


def _summary(row: dict) -> str:
    """A probe row as one line."""
    if "agreement" in row:
        recall = ", ".join(f"{name} {_percent(r)}" for name, r in row["recall"].items())
        line = f"the expert's command at {_percent(row['agreement'])} of {row['steps']} steps ({recall})"
        if row["stop_at_goal"] is not None:
            before = "-" if row["p_stop_before"] is None else f"{row['p_stop_before']:.2f}"
            line += (
                f"; STOP at the goal in {_percent(row['stop_at_goal'])} of episodes, before it in "
                f"{_percent(row['early_stop'])}; STOP score {row['p_stop_goal']:.2f} at the goal, at most "
                f"{before} before it, the goal's the highest in {_percent(row['goal_scores_highest'])}"
            )
            if row["stop_threshold"] is not None:
                line += (
                    f"; --checkpoint.stop-threshold {row['stop_threshold']} would stop at the goal and not "
                    f"before in {_percent(row['threshold_stop_at_goal'])}"
                )
        if "keypoint_rms_px" in row:
            line += "; keypoint RMS " + ", ".join(
                f"{name} {rms} px (the mean's {row['keypoint_rms_px_mean'][name]})"
                for name, rms in row["keypoint_rms_px"].items()
            )
        return line
    line = f"a = {row['a_mm']:.1f} mm, b = {row['b_mm']:.1f} mm, c = {row['c_mm']:.1f} mm"
    if "keypoint_rms_px" in row:
        kp = row["keypoint_rms_px"]
        line += f"; keypoint RMS source {kp['source']} px, target {kp['target']} px, tcp {kp['tcp']} px"
    return line


def _percent(share: float | None) -> str:
    return "-" if share is None else f"{100 * share:.0f} %"
