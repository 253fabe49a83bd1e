"""The checkpoint policy: a trained OneVLA behind the eval `Policy` protocol (`reset(env, seed)`, `act(obs)`).

The model has two verbs (`compute_loss`, `sample_actions`) and knows nothing of episodes; this wrapper owns
what lies between an env observation and the simulator, so eval and a policy server share it:
- observation -> `Sample` (the model's cameras for the task, instruction, state, task; for navigation the
  frame history chosen by the model's one rule, `onevla.model.processor.history_indices`); the model's own
  processor and normaliser do the rest, exactly as in training;
- action chunks: the model predicts (T, 11); the first `execute` are executed before it is asked again, or,
  with `ensemble`, it is asked every step and the overlapping predictions for a step are averaged (ACT);
- post-processing of each executed action: clip to the action bounds, binarise the gripper, navigation
  one-hot by argmax or the STOP threshold, the other task's dims zeroed. A non-finite model output is passed
  through unclipped, so `rollout.run_episode` ends the episode as `nan_action` without stepping the sim;
- flow noise seeded per (episode seed, step of the model call): results never depend on the worker count
  or on what ran before.
"""

import copy
import dataclasses
import hashlib
import re
import warnings
from collections import deque
from pathlib import Path

import numpy as np
import torch

from onevla.errors import ConfigError
from onevla.eval.policy_config import PolicyConfig
from onevla.model.modeling import CONFIG_FILE, WEIGHTS_FILE, OneVLA
from onevla.model.processor import Sample, history_indices, observation_sample
from onevla.sim import contracts as C
from onevla.train.checkpoint_layout import (
    CHECKPOINTS,
    EMA_FILE,
    TRAIN_STATE,
    TRAINED,
    last_checkpoint,
    read_train_state,
    step_dir_name,
)
from onevla.train.data import RECORDED_SETTINGS

_STEP_DIR = re.compile(r"step-\d+")
_NOISE_STREAM = 31  # tag in the noise seed, so it shares no seed with other per-episode generators


def _is_model_dir(path: Path) -> bool:
    return (path / CONFIG_FILE).is_file() and (path / WEIGHTS_FILE).is_file()


def resolve_checkpoint(spec: str | Path) -> Path:
    """The model directory that `spec` names:
    - a model directory itself (config.json + model.safetensors), e.g. `RUN/checkpoints/step-0000500`;
    - `RUN`, a run directory: its last complete checkpoint (`RUN/checkpoints/last`);
    - `RUN/step-0000500` or `RUN/500`: that step of the run.
    Anything else is a ConfigError naming what was looked for."""
    path = Path(spec)
    if _is_model_dir(path):
        return path
    if (path / CHECKPOINTS).is_dir():
        last = last_checkpoint(path)
        if last is None:
            raise ConfigError(
                f"run {path} has no complete checkpoint ({path / CHECKPOINTS / 'last'} is missing)"
            )
        return last
    run, name = path.parent, path.name
    if (run / CHECKPOINTS).is_dir() and (_STEP_DIR.fullmatch(name) or name.isdigit()):
        step_dir = run / CHECKPOINTS / (name if not name.isdigit() else step_dir_name(int(name)))
        if _is_model_dir(step_dir):
            return step_dir
        have = sorted(p.name for p in (run / CHECKPOINTS).glob("step-*") if _is_model_dir(p))
        raise ConfigError(f"run {run} has no checkpoint {step_dir.name}; it has {have or 'none'}")
    raise ConfigError(
        f"no checkpoint at {str(spec)!r}: looked for a model directory ({CONFIG_FILE} + {WEIGHTS_FILE}), "
        f"a run directory ({CHECKPOINTS}/last inside) and RUN/step-XXXXXXX or RUN/STEP"
    )


def describe_checkpoint(spec: str | Path) -> dict:
    """JSON-able facts of a checkpoint without loading its weights: directory, training step (from
    train_state.json when it is a training checkpoint), normalisation-stats fingerprint."""
    from onevla.model.normalizer import Normalizer

    model_dir = resolve_checkpoint(spec)
    step = read_train_state(model_dir)["step"] if (model_dir / TRAIN_STATE).is_file() else None
    return {"checkpoint": str(model_dir.resolve()), "step": step,
            "normalizer": Normalizer.load(model_dir).fingerprint()}  # fmt: skip


def noise_seed(episode_seed: int, step: int) -> int:
    """The flow-noise seed of the model call at `step` of the episode with `episode_seed`: a pure function of
    the two, so results do not depend on worker count or call history."""
    entropy = [int(episode_seed) % 2**64, int(step), _NOISE_STREAM]
    return int(np.random.SeedSequence(entropy).generate_state(1)[0])


def postprocess(raw: np.ndarray, task: str, config: PolicyConfig) -> np.ndarray:
    """One raw model action (11,) in env units -> the executed unified action (11,) float32.

    Manipulation: clipped to [ACTION_LOW, ACTION_HIGH], gripper binarised by sign (when configured), dims
    0-3 zero. Navigation: a one-hot over dims 0-3 (argmax, or the STOP threshold rule) with dims 4-10 zero;
    decided on the unclipped values (clipping at 1 could tie them). A raw action with any non-finite value
    is returned as it is: the rollout must see it and end the episode (`nan_action`), not get a clipped or
    argmaxed finite action."""
    raw = np.asarray(raw, np.float32)
    if raw.shape != (C.ACTION_DIM,):
        raise ConfigError(f"a model action must have shape ({C.ACTION_DIM},); got {raw.shape}")
    if not np.all(np.isfinite(raw)):
        return raw.copy()
    if task == C.TASK_NAVI:
        nav = raw[C.NAV_SLICE]
        if config.stop_threshold is None:
            command = int(np.argmax(nav))
        elif nav[C.NAV_STOP_INDEX] >= config.stop_threshold:
            command = C.NAV_STOP_INDEX
        else:
            command = int(np.argmax(np.delete(nav, C.NAV_STOP_INDEX)))  # STOP is the last nav dim
        action = np.zeros(C.ACTION_DIM, np.float32)
        action[C.NAV_SLICE.start + command] = 1.0
        return action
    action = np.clip(raw, C.ACTION_LOW, C.ACTION_HIGH)
    action[C.NAV_SLICE] = 0.0
    if config.binarize_gripper:
        g = action[C.GRIPPER_INDEX]
        action[C.GRIPPER_INDEX] = C.GRIPPER_OPEN if g >= 0 else C.GRIPPER_CLOSED
    return action


class CheckpointPolicy:
    """A OneVLA checkpoint as an eval policy. Loads the model once; `reset` starts an episode.

    Chunking: without `ensemble`, the model is called at steps 0, k, 2k, ... (k = `execute`) and the first k
    actions of its (T, 11) chunk are queued. With `ensemble`, it is called every step; the action for step t
    averages the predictions for t of every chunk that covers it, chunk i (0 = the oldest) weighted
    exp(-m * i) as in ACT (Zhao et al. 2023): the oldest prediction weighs most, so the action changes
    smoothly. Averaging is on the raw (unclipped) outputs, before post-processing.

    Exposed for tests and tools: `texts` (chain of thought per model call of the episode), `call_steps` (the
    step of each model call), `history_steps` (the history frame indices of the last Sample built),
    `last_raw` (the raw model action (11,) behind the last `act`, before post-processing).
    """

    def __init__(self, spec: str | Path, config: PolicyConfig = PolicyConfig()):
        self.config = config
        self.name = "blind" if config.blind else "checkpoint"
        self.model_dir = resolve_checkpoint(spec)
        self.weights = WEIGHTS_FILE
        if config.weights == "ema":
            if (self.model_dir / EMA_FILE).is_file():
                self.weights = EMA_FILE
            else:
                warnings.warn(
                    f"{self.model_dir} has no {EMA_FILE} (trained without EMA); using the raw {WEIGHTS_FILE}",
                    stacklevel=2,
                )
        torch.set_num_threads(config.threads)
        self._checkpoint = describe_checkpoint(self.model_dir)
        has_state = (self.model_dir / TRAIN_STATE).is_file()
        self._trained = (read_train_state(self.model_dir).get(TRAINED) if has_state else None) or {}
        with (self.model_dir / self.weights).open("rb") as f:  # hashing 7 GB (the paper preset) takes ~10 s
            self._weights_digest = hashlib.file_digest(f, "sha256").hexdigest()[:16]
        self.model = OneVLA.from_pretrained(self.model_dir, config.device, weights=self.weights).eval()
        self.horizon = self.model.config.head.horizon
        if config.execute > self.horizon:
            raise ConfigError(
                f"execute must be in 1..{self.horizon} (the checkpoint's chunk horizon T); "
                f"got {config.execute}"
            )
        self._clear()
        self._seed: int | None = None  # set by reset; act before it is an error

    # --- episode ------------------------------------------------------------------------------------------
    def session(self) -> "CheckpointPolicy":
        """Another policy on the same loaded model with its own episode state (queue, history, seed): one
        per connection of a policy server. Model calls of sessions must not overlap (the server runs them
        one at a time)."""
        other = copy.copy(self)
        other._clear()
        other._seed = None
        return other

    def reset(self, env, seed: int) -> None:
        """Start an episode: clear the chunk queue, the ensemble buffer, the frame history and the texts;
        `seed` (the episode seed) seeds the flow noise of every model call. `env` is not used."""
        self._clear()
        self._seed = int(seed)

    def _clear(self) -> None:
        self._step = 0  # env steps taken this episode (= index of the next action)
        self._queue: deque[np.ndarray] = deque()  # raw actions still to execute from the last chunk
        self._chunks: list[tuple[int, np.ndarray]] = []  # ensemble: (step of the call, (T, 11) raw chunk)
        self._frames: list[np.ndarray] = []  # navigation: the first nav camera's frame of every step so far
        self.texts: list[str] = []
        self.call_steps: list[int] = []
        self.history_steps: list[int] = []
        self.last_raw: np.ndarray | None = None

    def act(self, obs: dict) -> np.ndarray:
        """The next unified action (11,) float32 for the env observation `obs`."""
        if self._seed is None:
            raise ConfigError("call reset(env, seed) before act(obs): the noise is seeded per episode")
        task = obs[C.OBS_TASK]
        if self.config.ensemble:
            self._chunks.append((self._step, self._predict(obs)))
            self._chunks = [(s, c) for s, c in self._chunks if self._step - s < len(c)]
            preds = np.stack([c[self._step - s] for s, c in self._chunks])  # (n, 11), oldest first
            w = np.exp(-self.config.ensemble_decay * np.arange(len(preds)))
            raw = (w[:, None] * preds).sum(0) / w.sum()
        else:
            if not self._queue:
                self._queue.extend(self._predict(obs)[: self.config.execute])
            raw = self._queue.popleft()
        self.last_raw = raw
        if task == C.TASK_NAVI:
            self._frames.append(np.asarray(obs[C.OBS_IMAGES][self.model.config.nav_cameras[0]]))
        self._step += 1
        return postprocess(raw, task, self.config)

    def _predict(self, obs: dict) -> np.ndarray:
        """One model call at the current step: (T, 11) raw actions in env units."""
        sample = self.observation_sample(obs)
        seed = noise_seed(self._seed, self._step)
        self.call_steps.append(self._step)
        if self.config.cot:
            text, chunk = self.model.generate(sample, seed=seed)
            self.texts.append(text)
        else:
            chunk = self.model.sample_actions(sample, seed=seed, num_steps=self.config.num_steps,
                                              draws=self.config.draws)  # fmt: skip
        return np.asarray(chunk, np.float32)

    def observation_sample(self, obs: dict) -> Sample:
        """The `Sample` the model sees for `obs` at the current step (blanked when blind). Navigation: the
        history is this episode's earlier frames at `history_indices(step, max_history_frames)`."""
        cameras = self.model.config.cameras(obs[C.OBS_TASK])
        missing = [c for c in cameras if c not in obs[C.OBS_IMAGES]]
        if missing:
            raise ConfigError(
                f"the observation lacks camera(s) {missing}; the checkpoint uses {list(cameras)}: make the "
                f"env with cameras={tuple(cameras)}"
            )
        self.history_steps = []
        if obs[C.OBS_TASK] == C.TASK_NAVI:
            self.history_steps = history_indices(self._step, self.model.config.max_history_frames)
        sample = observation_sample(self.model.config, obs[C.OBS_TASK], obs[C.OBS_IMAGES],
                                    obs[C.OBS_INSTRUCTION], obs[C.OBS_STATE], self._step,
                                    frame_at=self._frames.__getitem__)  # fmt: skip
        return sample.blanked() if self.config.blind else sample

    def mismatch_warnings(self, task_type: str, env_config) -> list[str]:
        """Why this checkpoint's numbers on envs of `task_type` built with `env_config` (an env's config
        dataclass) may not mean what they seem: it never trained that task, or its data of that task was
        recorded with other env settings (image size, turn angle). From the record its training saved in
        train_state.json; none for a checkpoint without one."""
        tasks = self._trained.get("tasks")
        if tasks is None:
            return []
        where = f"checkpoint {self.model_dir}"
        if task_type not in tasks:
            return [f"{where} never trained {task_type} (it trained {', '.join(tasks) or 'nothing'}, by its "
                    f"{TRAIN_STATE}): its numbers here are those of an untrained task"]  # fmt: skip
        out = []
        for dataset in self._trained.get("datasets", []):
            if dataset.get("task_type") != task_type:
                continue
            for name in RECORDED_SETTINGS:
                recorded, now = dataset.get(name), getattr(env_config, name, None)
                if recorded and now is not None and now not in recorded:
                    suites = ", ".join(dataset.get("suites", [])) or "?"
                    values = ", ".join(map(str, recorded))
                    out.append(f"{where} trained on {task_type} data ({suites}) recorded with {name} "
                               f"{values}; this evaluation's envs have {name} {now}")  # fmt: skip
        return out

    # --- records ------------------------------------------------------------------------------------------
    def info(self) -> dict:
        """JSON-able: checkpoint directory and step, weights file and its fingerprint, normaliser
        fingerprint, policy config. The fingerprint tells a run replaced at the same path from the one
        that was loaded (read at load time: later changes on disk do not change this policy)."""
        return {
            "policy": self.name,
            **self._checkpoint,
            "weights": self.weights,
            "weights_sha256": self._weights_digest,
            "horizon": self.horizon,
            "config": dataclasses.asdict(self.config),
        }
