"""`onevla probe`: where a checkpoint's first action goes and what it finds in its first frame, per task.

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
"""

import json
from dataclasses import asdict, dataclass

import numpy as np

from onevla import outdir
from onevla.errors import ConfigError


@dataclass(frozen=True)
class ProbeConfig:
    checkpoint: str  # RUN (its last checkpoint) or RUN/step-XXXXXXX or a checkpoint directory
    split: str = "benchmark"  # benchmark (24 configurations per task) or train (drawn layouts)
    randomization: str = "low"  # train split: randomisation level of the drawn layouts
    episodes: int = 24  # first configurations (benchmark) or seeds 0..n-1 (train) per task
    draws: int = 4  # noise draws averaged into the first action
    threads: int = 2  # torch threads
    json: str = ""  # also write the result here

    def __post_init__(self):
        if self.episodes < 3 or self.draws < 1:
            raise ConfigError(
                f"episodes must be >= 3 (the fit has 3 coefficients) and draws >= 1; got {self.episodes}, "
                f"{self.draws}"
            )


def fit_first_action(actions: np.ndarray, to_source: np.ndarray, to_target: np.ndarray) -> dict[str, float]:
    """Least squares of (N, 2) first-action (dx, dy) [m] on the unit directions of (N, 2) offsets to the
    source and the target: {"a", "b", "c"} [m], pooled over x and y."""
    u_src = to_source / np.linalg.norm(to_source, axis=1, keepdims=True)
    u_tgt = to_target / np.linalg.norm(to_target, axis=1, keepdims=True)
    design = np.stack([u_src.ravel(), u_tgt.ravel(), np.ones(u_src.size)], axis=1)
    (a, b, c), *_ = np.linalg.lstsq(design, np.asarray(actions, float).ravel(), rcond=None)
    return {"a": float(a), "b": float(b), "c": float(c)}


def probe(config: ProbeConfig) -> dict:
    """{env_id: {"a_mm", "b_mm", "c_mm", "episodes", and with a keypoint head "keypoint_rms_px"}}."""
    from onevla.eval.checkpoint_policy import CheckpointPolicy
    from onevla.eval.policy_config import PolicyConfig
    from onevla.sim import contracts as C
    from onevla.sim.registry import get_suite, make

    policy = CheckpointPolicy(config.checkpoint, PolicyConfig(threads=config.threads))
    model = policy.model
    half_px = model.config.vision.image_size / 2
    out: dict[str, dict] = {}
    for env_id in get_suite("bridge").env_ids:
        env = make(env_id, split=config.split, randomization=config.randomization,
                       cameras=tuple(model.config.mani_cameras))  # fmt: skip
        u = env.unwrapped
        actions, to_source, to_target, errors = [], [], [], []
        try:
            for seed in range(config.episodes):
                obs, _ = env.reset(seed=seed)
                policy.reset(env, seed)
                sample = policy.observation_sample(obs)
                first = np.mean(
                    [model.sample_actions(sample, seed=k)[0] for k in range(config.draws)], axis=0
                )
                tcp = u.tcp_pos()[:2]
                actions.append(first[C.MANI_POS_SLICE][:2])
                to_source.append(u.object_pose(u.task.source)[0][:2] - tcp)
                to_target.append(u.object_pose(u.task.target)[0][:2] - tcp)
                if model.keypoint_head is not None:
                    errors.append((model.predict_keypoints(sample) - u.image_keypoints()).reshape(-1, 2))
        finally:
            env.close()
        fit = fit_first_action(np.array(actions), np.array(to_source), np.array(to_target))
        row = {f"{k}_mm": round(v * 1000, 2) for k, v in fit.items()} | {"episodes": config.episodes}
        if errors:
            rms = np.sqrt((np.array(errors, float) ** 2).sum(-1).mean(0)) * half_px  # per keypoint
            names = [n.removesuffix("_x") for n in C.KEYPOINT_NAMES[::2]]  # source, target, tcp
            row["keypoint_rms_px"] = dict(zip(names, np.round(rms, 2).tolist(), strict=True))
        out[env_id] = row
    if config.json:
        outdir.write_atomic(
            config.json, json.dumps({"config": asdict(config), "tasks": out}, indent=1) + "\n"
        )
    return out


def probe_main(config: ProbeConfig) -> None:
    """Print one line per task."""
    for env_id, row in probe(config).items():
        line = f"{env_id}: a = {row['a_mm']:.1f} mm, b = {row['b_mm']:.1f} mm, c = {row['c_mm']:.1f} mm"
        if "keypoint_rms_px" in row:
            kp = row["keypoint_rms_px"]
            line += f"; keypoint RMS source {kp['source']} px, target {kp['target']} px, tcp {kp['tcp']} px"
        print(line, flush=True)
