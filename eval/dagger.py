"""DAgger rounds (Ross et al. 2011), as VLN-CE's baselines train: `onevla generate --suite r2r --policy
checkpoint:RUN --beta B --seed S --out DATASET`.

At each step of an episode the expert's action is executed with probability B and the checkpoint's
otherwise (a generator of the episode seed decides, so a round is reproducible); the expert's clean label is
recorded at every visited state, and the episode is kept whatever its outcome, so the dataset learns what to
do from the states the policy itself reaches. Episodes are appended to the dataset at `--out` (typically
the expert's own) through the same ordered, resumable writer as `onevla generate`; their seeds must be new
to it (`--seed` beyond its largest), and each episode's metrics record `policy_share`, the share of its steps
the policy drove. The checkpoint sees every step (its frame history stays whole) whoever drives. It acts as
`onevla eval`'s defaults make it (`PolicyConfig()`: one noise draw, the model's own denoising steps, the
argmax command, replanning every step), not as a study's evaluation may (5 denoising steps, or 8 draws).
"""

from pathlib import Path

import numpy as np

from onevla.errors import ConfigError
from onevla.sim.recording.generate import GenerateConfig, generate, record_episode

_POLICIES: dict[str, object] = {}  # per worker process: the policy spec -> its loaded CheckpointPolicy
_MIX_STREAM = 4099  # tag of the per-episode generator that picks who drives


class _Driver:
    """The checkpoint beside the expert: `act` executes the expert's action with probability beta."""

    def __init__(self, policy, beta: float):
        self.policy, self.beta = policy, beta

    def reset(self, env, seed: int) -> None:
        self.policy.reset(env, seed)
        self.rng = np.random.default_rng([seed, _MIX_STREAM])

    def act(self, obs: dict, expert_step) -> tuple[np.ndarray, bool]:
        action = self.policy.act(obs)  # every step, so the policy's history and chunk queue stay its own
        if self.rng.uniform() < self.beta:
            return expert_step.action, False
        return action, True


def record_dagger_episode(config: GenerateConfig, spec, env_id: str, seed: int) -> dict:
    """`record_episode` with the checkpoint of `config.policy` driving (loaded once per worker process)."""
    from onevla.eval.policies import make_policy
    from onevla.eval.policy_config import PolicyConfig

    if config.policy not in _POLICIES:
        _POLICIES[config.policy] = make_policy(config.policy, PolicyConfig(threads=1))
    return record_episode(config, spec, env_id, seed, driver=_Driver(_POLICIES[config.policy], config.beta))


def dagger(config: GenerateConfig) -> dict:
    """Record a DAgger round into `config.out`; the policy is loaded (and checked) before any episode."""
    from onevla.eval.policies import _checkpoint_name, make_policy
    from onevla.sim.data import schema as S
    from onevla.sim.data.reader import DatasetReader

    if _checkpoint_name(config.policy) is None or config.policy.startswith("blind:"):
        raise ConfigError(f"policy must be checkpoint:RUN[/STEP] for a DAgger round; got {config.policy!r}")
    make_policy(config.policy)  # a missing or damaged checkpoint fails here, naming itself
    root = Path(config.out)
    if (root / S.INFO_PATH).is_file():  # its seeds must be new to the dataset (this round's own resume)
        episodes = DatasetReader(root).episodes
        seeds = [int(ep[S.EP_SEED]) for ep in episodes]
        this_round = (config.policy, config.beta)
        others = {int(ep[S.EP_SEED]) for ep in episodes if _round(ep[S.EP_METRICS]) != this_round}
        clash = sorted({seed for _, seed in config.items()} & others)
        if clash:
            raise ConfigError(
                f"{root} already holds episodes of seeds {clash[0]}..{clash[-1]}: a DAgger round needs new "
                f"seeds; pass --seed {max(seeds) + 1} (beyond the dataset's largest)"
            )
    return generate(config, record=record_dagger_episode)


def _round(metrics: dict) -> tuple:
    """(policy, beta) of the DAgger round that recorded an episode; (None, None) for the expert's."""
    return metrics.get("policy"), metrics.get("beta")


def generate_main(config: GenerateConfig) -> dict:
    """`onevla generate`: the expert's recording, or a DAgger round when `--policy` names a checkpoint."""
    return dagger(config) if config.policy else generate(config)
