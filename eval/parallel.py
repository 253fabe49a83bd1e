"""Episodes over K worker processes: each (policy, env id, seed) is an independent item.

An episode depends only on its item (the env's reset(seed) fixes the scene, the policies seed their noise
per episode seed and step), so results do not depend on K or on which worker ran what; the report sorts
nothing by completion order. Workers are spawned (fork was seen to hang with MuJoCo's GL here) with one
torch thread each, keep their envs and policies (a checkpoint loads once per worker), and die with the
parent (`onevla.processes`). An exception in an episode fails only that episode, with reason "crashed" and
the traceback in its result (the evaluator counts no crashed episode: it reports them as an error of the
run). A worker that dies outright (a segfault) breaks the pool without saying which episode it held: the
first episode reported lost is failed as "crashed" and the others rerun in a new pool (each round fails
one, so it ends).
"""

import os
import traceback
from collections.abc import Callable
from concurrent.futures import as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path

from onevla.processes import process_pool
from onevla.sim import contracts as C


@dataclass(frozen=True)
class Item:
    policy: str  # a name make_policy takes
    env_id: str
    seed: int
    media: bool  # also write the episode as a meshcat page


@dataclass(frozen=True)
class Setup:
    """What every worker needs to build envs and policies, the same in all of them."""

    suite: str  # its Suite names the result keys of an episode
    env_kwargs: dict
    policy_config: object  # onevla.eval.policy_config.PolicyConfig (picklable)
    out: str  # eval directory (media pages go to out/media/)


_state: dict = {}  # per process: "setup", "envs" {env_id: env}, "policies" {name: policy}


def _init(setup: Setup, policies: dict | None = None) -> None:
    """Per process: the setup, and no envs yet; `policies` ({name: policy}) are ones already loaded."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    _state.update(setup=setup, envs={}, policies=dict(policies or {}))


def crashed_result(item: Item, suite_name: str, error: str) -> dict:
    """The result of an episode that raised: failed, with the suite's result keys at their failure values:
    flags false, the success-weighted SPL and SDTW 0, and no value (None, left out of means) for the rest."""
    from onevla.sim.registry import get_suite

    suite = get_suite(suite_name)
    return {
        "seed": int(item.seed),
        C.INFO_CONFIG_INDEX: None,
        C.INFO_INSTRUCTION: None,
        **{key: False for key in suite.result_flags},
        **{key: 0.0 if key in C.SUCCESS_WEIGHTED_KEYS else None for key in suite.result_values},
        "steps": 0,
        C.INFO_FAILURE_REASON: C.FAIL_CRASHED,
        "traceback": error,
    }


def run_item(item: Item) -> tuple[Item, dict]:
    """One episode in this process (a worker, or the parent when K = 1)."""
    from onevla.eval.policies import make_policy
    from onevla.eval.rollout import run_episode
    from onevla.sim.registry import get_suite, make

    setup: Setup = _state["setup"]
    try:
        env = _state["envs"].get(item.env_id)
        if env is None:
            env = _state["envs"][item.env_id] = make(item.env_id, **setup.env_kwargs)
        policy = _state["policies"].get(item.policy)
        if policy is None:
            policy = _state["policies"][item.policy] = make_policy(item.policy, setup.policy_config)
        states = [] if item.media else None
        result = run_episode(env, policy, item.seed, states=states, suite=get_suite(setup.suite))
        texts = getattr(policy, "texts", None)
        if texts:
            result["cot"] = list(texts)
        if states is not None:
            write_media(Path(setup.out), env, item, states)
    except Exception:  # one episode's failure must not take the evaluation down
        result = crashed_result(item, setup.suite, traceback.format_exc())
    return item, result


def write_media(out: Path, env, item: Item, states: list) -> None:
    """The episode as a self-contained meshcat page: out/media/<policy>/<task>-seed<seed>.html (a
    navigation page adds the house from above, the paths and the egocentric frames)."""
    import numpy as np

    from onevla.sim.registry import task_name
    from onevla.sim.viewer.nav import export_episode

    label = item.policy.replace(":", "_").replace("/", "_")
    path = out / "media" / label / f"{task_name(item.env_id)}-seed{item.seed}.html"
    path.parent.mkdir(parents=True, exist_ok=True)
    title = f"{item.env_id} seed {item.seed} ({item.policy})"
    export_episode(env, np.stack(states), path, fps=env.metadata["render_fps"], title=title)


def close() -> None:
    for env in _state.get("envs", {}).values():
        env.close()
    _state.clear()


def run_items(items: list[Item], workers: int, setup: Setup, on_result: Callable[[Item, dict], None],
              policies: dict | None = None) -> None:  # fmt: skip
    """Run every item, calling `on_result(item, result)` in this process as each finishes. `policies`
    ({name: policy}, loaded in this process) serve the episodes run here, without loading them again."""
    if workers <= 1 or len(items) <= 1:
        _init(setup, policies)
        try:
            for item in items:
                on_result(*run_item(item))
        finally:
            close()
        return
    pending = list(items)
    while pending:
        with process_pool(workers, _init, (setup,)) as pool:
            futures = {pool.submit(run_item, item): item for item in pending}
            pending = []
            broken = False
            for future in as_completed(futures):
                try:
                    on_result(*future.result())
                except BrokenProcessPool as e:  # a worker died: its episodes fail, the others rerun
                    item = futures[future]
                    if not broken:
                        on_result(item, crashed_result(item, setup.suite, f"worker process died: {e}"))
                        broken = True
                    else:
                        pending.append(item)
