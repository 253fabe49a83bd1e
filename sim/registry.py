"""The registry: every OneVLA env id, its suite, and its gymnasium registration, in one table.

A suite is a named group of envs with what it takes to evaluate them and to record demonstrations of them:
`bridge` (the four manipulation tasks on the WidowX), `franka` (the same tasks on the Franka Panda), `r2r`
and `rxr` (navigation, one env each); one dataset per suite and robot. `onevla eval --suite` and
`onevla generate --suite` read it, and so do the report and the rollouts (a suite's result keys).

Importing `onevla.sim` registers every env id with gymnasium under the `OneVLA` namespace (idempotently,
the convention of ale_py and gymnasium_robotics), so `gymnasium.make("OneVLA/WidowX-PutCarrotOnPlate-v0")`
works after any `onevla.sim` import, and `gymnasium.make("onevla.sim:OneVLA/Nav-R2R-v0")` lets gymnasium
import it. `make(env_id, **kwargs)` is the same call with an unknown id refused by a clear error that lists
the valid ones. Keywords are fields of the env's config dataclass (`env_config` checks them).
"""

import dataclasses
import difflib
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from onevla.errors import ConfigError
from onevla.sim import contracts as C
from onevla.sim.bridge.tasks import TASKS

BRIDGE_ENTRY_POINT = "onevla.sim.bridge.env:BridgeEnv"
NAV_ENTRY_POINT = "onevla.sim.nav.env:NavEnv"
# Navigation: one env per instruction style; split and turn angle are keyword options.
NAV_ENV_IDS = {"OneVLA/Nav-R2R-v0": "r2r", "OneVLA/Nav-RxR-v0": "rxr"}  # env id -> style


# The arms the Bridge tasks run on: robot name (sim/robots/arms.py) -> its suite and its env ids' prefix.
BRIDGE_ROBOTS = {"widowx": ("bridge", "WidowX"), "franka": ("franka", "Franka")}


def bridge_env_ids(robot: str = "widowx") -> dict[str, str]:
    """Env id -> task name for the Bridge tasks on arm `robot`."""
    return {task.env_id(BRIDGE_ROBOTS[robot][1]): name for name, task in TASKS.items()}


def env_config(config_cls: type, kwargs: dict):
    """`config_cls(**kwargs)`, the config of an env built with `gymnasium.make(env_id, **kwargs)`; a keyword
    that is not one of its fields is a ConfigError naming it and listing the valid fields (the dataclass
    itself would raise a bare TypeError)."""
    fields = [f.name for f in dataclasses.fields(config_cls)]
    unknown = [key for key in kwargs if key not in fields]
    if unknown:
        close = {key: difflib.get_close_matches(key, fields, n=1) for key in unknown}
        hints = "".join(f" ({key!r}: did you mean {match[0]!r}?)" for key, match in close.items() if match)
        raise ConfigError(
            f"unknown keyword{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))} for "
            f"{config_cls.__name__}{hints}; valid fields: {', '.join(fields)}"
        )
    return config_cls(**kwargs)


@dataclass(frozen=True)
class Suite:
    name: str
    robot: str  # the dataset's robot_type
    task_type: str  # contracts.TASK_MANI or TASK_NAVI
    env_ids: tuple[str, ...]
    fps: int  # [Hz] control rate: the dataset's fps
    native_action_dim: int  # size of the expert's action in its own space
    make_expert: Callable  # (unwrapped env, noise_pos [m], noise_rot [rad], p_random) -> expert: reset, act
    native_action: Callable  # expert step -> (native_action_dim,) float32
    # How eval and generate configure the suite's envs: which of their fields become env keyword arguments,
    # the env's config class that checks them, and the defaults where those fields are left unset (None).
    # A field the config leaves None, or does not have, takes the env config's default. `onevla generate`
    # has no `protocol`: the protocol is a rule of evaluation, so demonstrations are recorded (and kept for
    # the expert's success, at generate's own cap) under the envs' default, onevla; `onevla eval` passes its
    # protocol.
    env_fields: tuple[str, ...] = ("split", "randomization", "image_size", "max_steps", "protocol")
    # kwargs -> the env's config, raising ConfigError (the env config's checks)
    check_env_kwargs: Callable | None = None
    eval_split: str = "benchmark"  # `onevla eval`'s default split
    max_steps: int = C.MANI_MAX_STEPS  # default episode cap of `onevla generate`
    # Evaluation protocols the suite is judged under, the first the default (contracts.MANI_PROTOCOLS;
    # docs/protocols.md). Navigation has VLN-CE's only, which its envs do not take as a field.
    protocols: tuple[str, ...] = C.MANI_PROTOCOLS
    # Final-step info keys of an episode result: booleans (rates) and numbers (means) (eval/rollout.py).
    result_flags: tuple[str, ...] = (C.INFO_SUCCESS, C.INFO_RELEASED_SUCCESS, C.INFO_GRASPED_EVER,
                                     C.INFO_MOVED_CORRECT, C.INFO_MOVED_WRONG)  # fmt: skip
    result_values: tuple[str, ...] = (C.INFO_CLOSEST_APPROACH,)
    # What the report summarises of them, as (result key, summary key) pairs in the table's order: the rate of
    # each flag in `rates`, the mean of each value in `means` (eval/report.py).
    rates: tuple[tuple[str, str], ...] = ((C.INFO_SUCCESS, "success_rate"),
                                          (C.INFO_RELEASED_SUCCESS, "released_success_rate"),
                                          (C.INFO_GRASPED_EVER, "grasp_rate"),
                                          (C.INFO_MOVED_CORRECT, "moved_correct_obj_rate"))  # fmt: skip
    means: tuple[tuple[str, str], ...] = ((C.INFO_CLOSEST_APPROACH, "closest_approach"),)  # [m]
    geometry_version: int = C.BRIDGE_GEOMETRY_VERSION  # its envs record it (contracts.SCENE_GEOMETRY_VERSION)

    def env_kwargs(self, config) -> dict:
        """The env keyword arguments of an eval or generate `config` (its fields named in env_fields),
        checked by the env's own config."""
        kwargs = {name: getattr(config, name, None) for name in self.env_fields}
        kwargs = {name: value for name, value in kwargs.items() if value is not None}
        if self.check_env_kwargs is not None:
            self.check_env_kwargs(kwargs)
        return kwargs

    def env_config(self, env_id: str, config):
        """The config env `env_id` of the suite is built with from an eval or generate `config`, resolved
        (the episode cap the protocol sets, for one): its registered keywords plus `env_kwargs(config)`."""
        import gymnasium as gym

        return self.check_env_kwargs({**gym.spec(env_id).kwargs, **self.env_kwargs(config)})

    def select(self, tasks: tuple[str, ...] = ()) -> tuple[str, ...]:
        """The env ids named by `tasks` (env ids or task names), in the order given; all of them if empty."""
        chosen = []
        for t in tasks:
            match = [e for e in self.env_ids if t in (e, task_name(e))]
            if not match:
                raise ConfigError(
                    f"task {t!r} is not in suite {self.name!r}; valid: {', '.join(self.env_ids)}"
                )
            chosen += match
        return tuple(chosen) or self.env_ids


def task_name(env_id: str) -> str:
    """'OneVLA/WidowX-PutCarrotOnPlate-v0' -> 'PutCarrotOnPlate'."""
    return env_id.split("/")[-1].split("-", 1)[-1].rsplit("-v", 1)[0]


def _bridge_expert(env, noise_pos: float, noise_rot: float, p_random: float = 0.0):
    from onevla.sim.bridge.expert import BridgeExpert, ExpertConfig

    return BridgeExpert(env, ExpertConfig(noise_pos=noise_pos, noise_rot=noise_rot))


def _check_bridge_kwargs(kwargs: dict):
    from onevla.sim.bridge.env import BridgeEnvConfig

    return env_config(BridgeEnvConfig, kwargs)


def _nav_expert(env, noise_pos: float = 0.0, noise_rot: float = 0.0, p_random: float = 0.0):
    """The shortest-path expert; its perturbation is a random command with probability p_random."""
    from onevla.sim.nav.expert import NavExpert, NavExpertConfig

    return NavExpert(env, NavExpertConfig(p_random=p_random))


def _nav_native(step) -> np.ndarray:
    """The expert's own action: the index of its clean command (contracts.NAV_COMMANDS)."""
    return np.array([step.command], dtype=np.float32)


def _check_nav_kwargs(kwargs: dict):
    from onevla.sim.nav.env import NavEnvConfig

    return env_config(NavEnvConfig, kwargs)


def _nav_suite(name: str) -> Suite:
    return Suite(
        name=name,
        robot="diffdrive",
        task_type=C.TASK_NAVI,
        env_ids=tuple(e for e, style in NAV_ENV_IDS.items() if style == name),
        fps=1,  # one frame per discrete command (each lasts 0.2-0.9 s on the dynamics)
        native_action_dim=1,
        make_expert=_nav_expert,
        native_action=_nav_native,
        env_fields=("split", "image_size", "max_steps", "turn_deg"),
        check_env_kwargs=_check_nav_kwargs,
        eval_split="val_unseen",
        max_steps=C.NAV_MAX_STEPS,
        protocols=(C.PROTOCOL_VLN_CE,),
        geometry_version=C.NAV_GEOMETRY_VERSION,
        result_flags=(C.INFO_SUCCESS, C.INFO_ORACLE_SUCCESS, C.INFO_STOPPED, C.INFO_FORCED_STOP),
        result_values=(
            C.INFO_DISTANCE_TO_GOAL,
            C.INFO_PATH_LENGTH,
            C.INFO_SPL,
            C.INFO_NDTW,
            C.INFO_SDTW,
            C.INFO_REFERENCE_LENGTH,
            C.INFO_COLLISIONS,
        ),
        # VLN-CE's metrics (docs/navigation.md)
        rates=((C.INFO_SUCCESS, "success_rate"), (C.INFO_ORACLE_SUCCESS, "oracle_success_rate")),
        means=(
            (C.INFO_PATH_LENGTH, "tl"),
            (C.INFO_DISTANCE_TO_GOAL, "ne"),
            (C.INFO_SPL, "spl"),
            (C.INFO_NDTW, "ndtw"),
            (C.INFO_SDTW, "sdtw"),
            (C.INFO_REFERENCE_LENGTH, "reference_length"),
            (C.INFO_COLLISIONS, "collisions"),
        ),
    )


def _bridge_native(step) -> np.ndarray:
    """The expert's own action: the 7-dim end-effector delta and gripper command (the clean label)."""
    return np.asarray(step.label[C.MANI_SLICE], dtype=np.float32)


def _bridge_suite(robot: str) -> Suite:
    return Suite(
        name=BRIDGE_ROBOTS[robot][0],
        robot=robot,
        task_type=C.TASK_MANI,
        env_ids=tuple(bridge_env_ids(robot)),
        fps=5,
        native_action_dim=C.MANI_SLICE.stop - C.MANI_SLICE.start,
        make_expert=_bridge_expert,
        native_action=_bridge_native,
        check_env_kwargs=_check_bridge_kwargs,
    )


SUITES: dict[str, Suite] = {
    **{BRIDGE_ROBOTS[robot][0]: _bridge_suite(robot) for robot in BRIDGE_ROBOTS},
    "r2r": _nav_suite("r2r"),
    "rxr": _nav_suite("rxr"),
}


def suite_of(env_id: str) -> Suite:
    """The suite an env id belongs to."""
    for suite in SUITES.values():
        if env_id in suite.env_ids:
            return suite
    raise ConfigError(f"env id {env_id!r} is in no suite; suites: {', '.join(SUITES)}")


def get_suite(name: str) -> Suite:
    """The suite called `name`; an unknown name is a clear error listing the valid ones."""
    if name not in SUITES:
        raise ConfigError(f"unknown suite {name!r}; valid suites: {', '.join(SUITES)}")
    return SUITES[name]


def env_ids() -> tuple[str, ...]:
    """Every OneVLA env id, suite by suite."""
    return tuple(env_id for suite in SUITES.values() for env_id in suite.env_ids)


def check_env_id(env_id: str) -> None:
    """Raise a ConfigError naming the closest valid id and listing them all unless `env_id` is a OneVLA env
    id (gymnasium's own error names only its namespace's ids)."""
    if env_id not in env_ids():
        close = difflib.get_close_matches(env_id, env_ids(), n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ConfigError(f"unknown env id {env_id!r}{hint}; valid ids: {', '.join(env_ids())}")


def make(env_id: str, **kwargs):
    """`gymnasium.make(env_id, **kwargs)` for a OneVLA env id, a clear error for any other (check_env_id)."""
    import gymnasium as gym

    check_env_id(env_id)
    return gym.make(env_id, **kwargs)


def register_envs() -> None:
    """Register every env id with gymnasium (idempotent); `onevla.sim` calls it on import."""
    import gymnasium as gym

    entry_points = dict.fromkeys(NAV_ENV_IDS, NAV_ENTRY_POINT)
    keywords = {e: {"style": s} for e, s in NAV_ENV_IDS.items()}
    for robot in BRIDGE_ROBOTS:
        for env_id, task in bridge_env_ids(robot).items():
            entry_points[env_id] = BRIDGE_ENTRY_POINT
            keywords[env_id] = {"task": task, "robot": robot}
    for env_id in env_ids():
        if env_id not in gym.registry:
            # Each env truncates at its own max_steps (a field of its config), so no TimeLimit wrapper.
            gym.register(env_id, entry_point=entry_points[env_id], kwargs=keywords[env_id],
                         max_episode_steps=None, disable_env_checker=True)  # fmt: skip
