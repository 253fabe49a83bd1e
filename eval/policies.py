"""Policies that `onevla eval` can roll out: `reset(env, seed)` then `act(obs) -> (11,) unified action`.

`expert` is the privileged scripted expert (the upper bound); `random` draws uniformly within the action
bounds (the floor). `checkpoint:SPEC` is a trained OneVLA (`eval.checkpoint_policy.CheckpointPolicy`) and
`blind:SPEC` the same checkpoint with every image blanked (the blind baseline); SPEC is a run directory
(its last checkpoint), `RUN/STEP`, `RUN/step-XXXXXXX` or a model directory (`resolve_checkpoint`).
`remote:ws://HOST:PORT` is the policy a server serves there (`onevla serve`; eval.remote.RemotePolicy).
"""

import dataclasses
import json
import warnings
from typing import Protocol

import numpy as np

from onevla.errors import ConfigError, EvalError, OneVLAError
from onevla.eval.remote import FORM as REMOTE_FORM
from onevla.eval.remote import remote_url
from onevla.sim import contracts as C
from onevla.sim.bridge.expert import BridgeExpert, ExpertConfig
from onevla.sim.registry import SUITES, suite_of


class Policy(Protocol):
    name: str

    def reset(self, env, seed: int) -> None:
        """Start an episode on `env` (the unwrapped env); `seed` is the episode seed."""

    def act(self, obs: dict) -> np.ndarray:
        """The next unified action, shape (11,)."""


class ExpertPolicy:
    """The suite's privileged expert, unperturbed (Bridge's scripted expert, the navigation suites'
    shortest-path expert)."""

    name = "expert"

    def __init__(self):
        self._expert = None

    def reset(self, env, seed: int) -> None:
        if self._expert is None or self._expert.env is not env:
            spec = getattr(env, "spec", None)
            if spec is None or spec.id in SUITES["bridge"].env_ids:
                self._expert = BridgeExpert(env, ExpertConfig())
            else:
                self._expert = suite_of(spec.id).make_expert(env, 0.0, 0.0)
        self._expert.reset(seed)

    def act(self, obs: dict) -> np.ndarray:
        return self._expert.act(obs).action


class RandomPolicy:
    """Uniform random actions within the action bounds, seeded by the episode seed."""

    name = "random"

    def __init__(self):
        self._rng = np.random.default_rng(0)

    def session(self) -> "RandomPolicy":
        """Another random policy (a policy server makes one per connection)."""
        return RandomPolicy()

    def reset(self, env, seed: int) -> None:
        self._rng = np.random.default_rng([seed, 104729])

    def act(self, obs: dict) -> np.ndarray:
        a = self._rng.uniform(C.ACTION_LOW, C.ACTION_HIGH).astype(np.float32)
        if obs[C.OBS_TASK] == C.TASK_NAVI:  # the largest draw as a one-hot: a tie is refused by the env
            command = int(a[C.NAV_SLICE].argmax())
            a[C.NAV_SLICE] = 0.0
            a[C.NAV_SLICE.start + command] = 1.0
        return a


POLICIES = {"expert": ExpertPolicy, "random": RandomPolicy}  # the built-ins, by name
CHECKPOINT_KINDS = ("checkpoint", "blind")  # prefixes of "KIND:SPEC" names (a checkpoint, with images or not)
CHECKPOINT_FORMS = tuple(f"{kind}:RUN[/STEP]" for kind in CHECKPOINT_KINDS)  # for error messages
POLICY_FORMS = (*POLICIES, *CHECKPOINT_FORMS, REMOTE_FORM)  # every valid form, for error messages


def _checkpoint_name(name: str) -> tuple[str, str] | None:
    """(kind, spec) of a "checkpoint:SPEC" or "blind:SPEC" name with a non-empty SPEC, else None."""
    kind, sep, spec = name.partition(":")
    return (kind, spec) if sep and kind in CHECKPOINT_KINDS and spec else None


def is_valid_policy(name: str) -> bool:
    """Whether `make_policy` knows the name: a built-in, or a well-formed "checkpoint:SPEC" / "blind:SPEC"
    (whether SPEC exists is checked when the policy is made, by `resolve_checkpoint`) or "remote:ws://..."."""
    return name in POLICIES or _checkpoint_name(name) is not None or remote_url(name) is not None


def make_policy(name: str, policy_config=None) -> Policy:
    """The policy called `name`; an unknown name is a clear error listing the valid ones.

    `policy_config` (an `eval.policy_config.PolicyConfig`, default one when None) configures a checkpoint
    policy; its `blind` field is set by the name's prefix. Built-ins take no config."""
    url = remote_url(name)
    if url is not None:
        from onevla.eval.remote import RemotePolicy

        return RemotePolicy(url)
    checkpoint = _checkpoint_name(name)
    if checkpoint is not None:
        from onevla.eval.checkpoint_policy import CheckpointPolicy  # torch: only when asked
        from onevla.eval.policy_config import PolicyConfig

        kind, spec = checkpoint
        config = dataclasses.replace(policy_config or PolicyConfig(), blind=kind == "blind")
        return CheckpointPolicy(spec, config)
    if name not in POLICIES:
        raise ConfigError(
            f"unknown policy {name!r}; valid policies: {', '.join(POLICY_FORMS)} "
            "(RUN: a run directory or a model directory; STEP: a step number or step-XXXXXXX)"
        )
    return POLICIES[name]()


def policy_identity(policy: Policy) -> dict:
    """What decides a policy's actions, JSON-able: its name for a built-in; for a checkpoint its directory,
    step, weights file and fingerprint, normaliser fingerprint and policy settings (`CheckpointPolicy.info`)
    but the torch thread count, which changes no result. Episodes made by another identity are not the
    same policy's, whatever its name."""
    info = getattr(policy, "info", None)
    if info is None:
        return {"policy": policy.name}
    identity = info()
    if "config" in identity:
        identity["config"] = {k: v for k, v in identity["config"].items() if k != "threads"}
    return json.loads(json.dumps(identity))  # as the episode log holds it (tuples as lists), to compare


def load_policies(names, policy_config, env_id: str, env_kwargs: dict, seed: int) -> dict[str, Policy]:
    """{name: policy} for `names`, each made and asked for one action on the first observation of
    `env_id` at `seed`, so that a policy which cannot load (a missing run, damaged weights, an invalid
    option) or cannot act on this suite's observations fails here, naming the cause, before any episode
    runs. A project error passes through as it is; anything else becomes an EvalError naming the policy."""
    from onevla.sim.registry import make

    policies: dict[str, Policy] = {}
    task_type = suite_of(env_id).task_type
    env = make(env_id, **env_kwargs)
    try:
        for name in names:
            try:
                policy = policies[name] = make_policy(name, policy_config)
                for message in getattr(policy, "mismatch_warnings", lambda *_: [])(
                    task_type, env.unwrapped.config
                ):
                    warnings.warn(message, stacklevel=2)
                obs, _ = env.reset(seed=seed)
                policy.reset(env.unwrapped, seed)
                action = np.asarray(policy.act(obs))
            except OneVLAError:
                raise
            except Exception as exc:
                raise EvalError(f"policy {name} cannot load or act on {env_id} (seed {seed}): "
                                f"{type(exc).__name__}: {exc}") from exc  # fmt: skip
            if action.shape != (C.ACTION_DIM,):
                raise EvalError(
                    f"policy {name} returned an action of shape {action.shape} on {env_id}; the unified "
                    f"action has shape ({C.ACTION_DIM},)"
                )
    finally:
        env.close()
    return policies
