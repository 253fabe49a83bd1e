"""`onevla bench`: how much the simulator's hot paths cost beyond the bare MuJoCo and mink calls they wrap.

Absolute timings depend on the machine (software GL here), so every metric is a ratio measured
side by side in one run, or a per-call cost with a loose goal: a regression in our own code shows up as a
ratio above its goal on any machine.

- `env_step_overhead`: `env.step(action)` over the sum of its bare pieces, replayed on the same compiled
  model: the controller's IK for the same target from the same command, 100 bare `mj_step` substeps from
  the same physics state, and a bare shadowless render of each observed camera. Everything else a step
  does (validation, control interpolation, metrics, the state vector, wrappers) is the overhead.
- `render_overhead`: the env's own render of one frame (what observations pay) over a bare
  `mujoco.Renderer` with shadows off drawing the same camera from the same model and data.
- `ik_ms`: milliseconds per control step's IK (`controller.solve()`), the median over back-to-back solves
  of the IK problems the measured steps posed (inside a step, right after rendering, the same solve takes
  about twice as long here: recorded as `ik_in_step_ms` in the blocks).
These three are measured on each arm of `robots`, the same task and goals: the WidowX's under these names,
another arm's with its name appended (`env_step_overhead_franka`, `render_overhead_franka`, `ik_ms_franka`).

- `nav_step_overhead`: the navigation env's `step` over its bare pieces (the same `mj_step` calls from the
  same state with the wheel commands the step issued, and a bare render of the egocentric camera), and
  `nav_render_ms`: milliseconds per egocentric frame as the env renders it (see `_nav_bench`).

Blocks interleave the env and the bare pieces step by step so machine noise hits both; each block gives a
ratio and the metric is the median over blocks.

The model and the trainer (one torch thread, random weights; see each module's docstring for what is timed):
- `chunk_vs_backbone` and `cached_speedup` per `model_presets` (`tools/bench_model.py`): an action chunk over
  one backbone forward, and a chunk with the backbone rerun at every denoising step over the chunk with its
  hidden states computed once (goal >= 6 on `small`; the two chunks are checked equal);
- `train_gflop_<kind>_<preset>` and `tokens_<kind>_<preset>` per `flops_presets`: FLOPs (forward and
  backward of the training loss) and tokens of one manipulation, navigation (full history) and VQA sample,
  a record without a goal;
- `train_samples_per_s`, `ddp_scaling_2p` (`train_steps`), `train_mfu` (`mfu_blocks`: a tiny training
  step's FLOP/s over bare matrix products of its own shapes, goal >= 0.6) and `train_speedup_mani` /
  `train_speedup_mixed` (`speedup_steps`: the default training step, fast processor and frame cache, over
  the reference one, goal >= 1.5) in `tools/bench_train.py`, on data recorded for the run.
At their defaults these add about 1.5-2 minutes to a run on 2 cores (the speedup pairs about 45 s, the MFU
blocks 15 s, `cached_speedup` on `small` 20 s); 0 (or an empty tuple) skips a part.
"""

import importlib.metadata
import json
import os
import statistics
import time
from dataclasses import asdict, dataclass

import numpy as np

from onevla import outdir
from onevla.errors import ConfigError
from onevla.sim.bridge.tasks import get_task

GOALS = {"env_step_overhead": 1.05, "render_overhead": 1.1, "ik_ms": 0.15}  # value <= goal is ok
MIN_GOALS = {"datagen_scaling_2w": 1.8}  # value >= goal is ok
UNITS = {"env_step_overhead": "ratio", "render_overhead": "ratio", "ik_ms": "ms"}
# Navigation (measured when nav_steps > 0): env.step over its bare pieces, and the egocentric render.
NAV_GOALS = {"nav_step_overhead": 1.05, "nav_render_ms": 10.0}
NAV_UNITS = {"nav_step_overhead": "ratio", "nav_render_ms": "ms"}
NAV_ENV_ID = "OneVLA/Nav-R2R-v0"
SEED = 0  # first episode seed; each later episode takes the next one
WARMUP_STEPS = 3  # untimed env steps (and replays) before the first block: caches, lazy allocations
RENDER_REPS = 25  # renders of every camera per block, env and bare alternately, for render_overhead
IK_PASSES = 3  # back-to-back solves of each block's recorded IK problems, for ik_ms


@dataclass(frozen=True)
class BenchConfig:
    """Side-by-side timing ratios of the hot paths; the defaults take about 4 minutes on 2 cores."""

    task: str = "PutCarrotOnPlate"  # a name in onevla.sim.bridge.tasks.TASKS
    robots: tuple[str, ...] = ("widowx", "franka")  # arms the env metrics are measured on (empty: none)
    image_size: int = 112  # [px] square observation images; a multiple of 28, as for the env
    steps: int = 60  # env steps per measured block, driven by the scripted expert (untimed resets)
    blocks: int = 5  # interleaved repetitions; each metric is the median over blocks
    json: str | None = None  # path for the results as JSON (parent folders are created); None: print only
    datagen_episodes: int = 4  # episodes per task recorded with 1 and then 2 workers (0: skip datagen)
    # chunk_vs_backbone and cached_speedup per preset (empty: skip)
    model_presets: tuple[str, ...] = ("small", "tiny")
    model_reps: int = 10  # timed pairs per preset of each (backbone / chunk, recomputed / cached chunk)
    flops_presets: tuple[str, ...] = ("tiny", "small")  # FLOPs and tokens per training sample (empty: skip)
    train_steps: int = 15  # steps of the 1- and 2-process tiny training runs (0: skip those two metrics)
    mfu_blocks: int = 3  # train_mfu: timed training-step / bare-matmul blocks, batch 32 (0: skip)
    speedup_steps: int = 3  # train_speedup_*: timed reference / fast step pairs per batch kind (0: skip)
    eval_episodes: int = 3  # checkpoint-policy episodes per eval measurement (0: skip eval metrics)
    # Navigation env steps per measured block, driven by its expert (0: skip navigation): about 7 episodes, so
    # a block's median moves by about 0.005 from run to run on idle cores (at 60 steps: by 0.01).
    nav_steps: int = 240

    def __post_init__(self):
        from onevla.sim.bridge.env import BridgeEnvConfig

        for robot in self.robots:
            BridgeEnvConfig(task=self.task, image_size=self.image_size, robot=robot)  # the env's own checks
        for name in ("steps", "blocks"):
            if getattr(self, name) < 1:
                raise ConfigError(f"BenchConfig.{name} must be at least 1; got {getattr(self, name)}")
        if self.nav_steps < 0:
            raise ConfigError(f"BenchConfig.nav_steps must be >= 0; got {self.nav_steps}")
        if self.datagen_episodes < 0:
            raise ConfigError(f"BenchConfig.datagen_episodes must be >= 0; got {self.datagen_episodes}")
        from onevla.model.config import PRESETS

        scratch = [p for p in PRESETS if p != "paper"]  # the paper preset needs its weights on disk
        for field in ("model_presets", "flops_presets"):
            for preset in getattr(self, field):
                if preset not in scratch:
                    raise ConfigError(f"BenchConfig.{field}: {preset!r} is not one of {', '.join(scratch)}")
        if self.train_steps < 0 or 0 < self.train_steps <= 3:
            raise ConfigError(f"BenchConfig.train_steps must be 0 (skip) or above 3; got {self.train_steps}")
        for name in ("eval_episodes", "mfu_blocks", "speedup_steps"):
            if getattr(self, name) < 0:
                raise ConfigError(f"BenchConfig.{name} must be >= 0; got {getattr(self, name)}")
        if self.model_reps < 1:
            raise ConfigError(f"BenchConfig.model_reps must be at least 1; got {self.model_reps}")
        if self.json is not None and not self.json.strip():
            raise ConfigError("BenchConfig.json must be a file path or None; got an empty string")


class _BareStep:
    """The bare pieces of one `BridgeEnv.step`, replayed on the env's own model with a separate MjData.

    `replay` is called right after the env stepped, with what the step started from; it times the same IK
    problem, the same physics from the same state and the same cameras, and leaves the env as it found it.
    """

    def __init__(self, env):
        import mujoco  # after onevla.sim chose the GL backend (mujoco reads MUJOCO_GL at import)

        self.env = env  # the unwrapped BridgeEnv
        self.data = mujoco.MjData(env.model)
        self.renderer = mujoco.Renderer(env.model, env.config.image_size, env.config.image_size)
        self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        # Everything mj_step reads: physics, controls, applied forces, the solver's warm start.
        self.state_sig = mujoco.mjtState.mjSTATE_INTEGRATION
        self.state = np.empty(mujoco.mj_stateSize(env.model, self.state_sig))
        self.q_cmd = np.zeros(0)  # [rad] the controller's command before the step
        self.q_ik = np.zeros(0)  # the IK configuration before the step (fingers included)
        self.ik_problems: list[tuple] = []  # (q_cmd, q_ik, pos_target, R_target) of each replayed step

    def before_step(self) -> None:
        """Record what the env step starts from (untimed)."""
        import mujoco

        env = self.env
        mujoco.mj_getState(env.model, env.data, self.state, self.state_sig)
        self.q_cmd = env.controller.q_cmd.copy()
        self.q_ik = env.controller.configuration.q.copy()

    def replay(self) -> tuple[float, float, float]:
        """Seconds of the step's IK, of its 100 bare substeps and of a bare render of its cameras."""
        import mujoco

        from onevla.sim.bridge.env import SUBSTEPS

        env, ctrl = self.env, self.env.controller
        # The IK problem the step solved: its target (set by apply, unchanged by solve) from the old command.
        problem = (self.q_cmd, self.q_ik, ctrl.pos_target.copy(), ctrl.R_target.copy())
        self.ik_problems.append(problem)
        t_ik = self._time_solves([problem])[0]

        m, d = env.model, self.data
        mujoco.mj_setState(m, d, self.state, self.state_sig)
        d.ctrl[:] = env.data.ctrl  # the step's final targets (the env interpolates toward them)
        t0 = time.perf_counter()
        for _ in range(SUBSTEPS):
            mujoco.mj_step(m, d)
        t_physics = time.perf_counter() - t0

        t0 = time.perf_counter()
        for camera in env.config.cameras:
            self.renderer.update_scene(d, camera=camera)
            self.renderer.render()
        t_render = time.perf_counter() - t0
        return t_ik, t_physics, t_render

    def ik_loop(self, passes: int) -> list[float]:
        """Seconds of each solve of the IK problems replayed since the last call, solved `passes` times."""
        times = self._time_solves(self.ik_problems * passes)
        self.ik_problems = []
        return times

    def _time_solves(self, problems: list[tuple]) -> list[float]:
        """Seconds of `controller.solve()` for each (q_cmd, q_ik, pos_target, R_target); the controller is
        left as it was."""
        ctrl = self.env.controller
        saved = (ctrl.q_cmd.copy(), ctrl.configuration.q.copy(), ctrl.pos_target, ctrl.R_target)
        times = []
        for q_cmd, q_ik, pos_target, R_target in problems:
            ctrl.q_cmd, ctrl.pos_target, ctrl.R_target = q_cmd.copy(), pos_target, R_target
            ctrl.configuration.update(q_ik)
            t0 = time.perf_counter()
            ctrl.solve()
            times.append(time.perf_counter() - t0)
        ctrl.q_cmd, _, ctrl.pos_target, ctrl.R_target = saved
        ctrl.configuration.update(saved[1])
        return times

    def render_pair(self, camera: str, bare_first: bool) -> tuple[float, float]:
        """Seconds of the env's render of `camera` and of the bare renderer's, same model and data."""
        env = self.env

        def bare() -> float:
            t0 = time.perf_counter()
            self.renderer.update_scene(env.data, camera=camera)
            self.renderer.render()
            return time.perf_counter() - t0

        t_bare = bare() if bare_first else 0.0
        t0 = time.perf_counter()
        env.render_camera(camera)
        t_env = time.perf_counter() - t0
        return t_env, t_bare if bare_first else bare()

    def close(self) -> None:
        self.renderer.close()


def _versions() -> dict:
    import mujoco

    return {
        "mujoco": mujoco.__version__,
        "mink": importlib.metadata.version("mink"),
        "numpy": np.__version__,
        "cpu_count": os.cpu_count(),
        "MUJOCO_GL": os.environ.get("MUJOCO_GL"),
    }


def run_bench(config: BenchConfig) -> dict:
    """Measure every metric; the JSON-able result has the metrics, raw per-block timings, config, versions."""
    from onevla.sim.gl import preload_triton

    # The bench renders with bare mujoco.Renderers (the baselines) and later loads the model: Triton first,
    # before any GL context, as the env's own renderer does (sim/gl.py).
    preload_triton()

    metrics, blocks, renders = {}, {}, 0
    for robot in config.robots:
        suffix = "" if robot == "widowx" else f"_{robot}"  # the WidowX's names are the bench's first ones
        arm_blocks, ik_calls, renders = _arm_blocks(config, robot)
        blocks.update({f"{name}{suffix}": values for name, values in arm_blocks.items()})
        for name, goal in GOALS.items():
            if name == "ik_ms":  # a per-call cost: the median over every back-to-back solve
                value = 1e3 * statistics.median(ik_calls)
            else:  # a ratio: the median over blocks
                value = statistics.median(arm_blocks[name])
            value = float(value)
            metrics[f"{name}{suffix}"] = {"value": value, "goal": goal, "ok": bool(value <= goal),
                                          "unit": UNITS[name]}  # fmt: skip
    if config.nav_steps:
        nav_blocks = _nav_bench(config)
        blocks.update(nav_blocks)
        for name, goal in NAV_GOALS.items():
            value = float(statistics.median(nav_blocks[name]))
            metrics[name] = {"value": value, "goal": goal, "ok": bool(value <= goal), "unit": NAV_UNITS[name]}
    datagen = _datagen(config) if config.datagen_episodes else {}
    if datagen:
        rate_1w, rate_2w = datagen["steady_episodes_per_s"]
        metrics["datagen_episodes_per_s"] = {"value": rate_1w, "goal": None, "ok": True, "unit": "ep/s"}
        scaling = rate_2w / rate_1w
        goal = MIN_GOALS["datagen_scaling_2w"]
        metrics["datagen_scaling_2w"] = {"value": scaling, "goal": goal, "ok": bool(scaling >= goal),
                                         "unit": "ratio", "direction": ">="}  # fmt: skip
    model = {}
    if config.model_presets:
        from onevla.tools.bench_model import model_metrics

        model_part, model = model_metrics(config.model_presets, config.model_reps)
        metrics.update(model_part)
    if config.flops_presets:
        from onevla.tools.bench_model import flops_metrics

        flops_part, model["flops_per_sample"] = flops_metrics(config.flops_presets)
        metrics.update(flops_part)
    evaluation = {}
    if config.eval_episodes:
        from onevla.tools.bench_eval import eval_metrics

        eval_part, evaluation = eval_metrics(config.eval_episodes)
        metrics.update(eval_part)
    training = {}
    if config.train_steps or config.mfu_blocks or config.speedup_steps:
        from onevla.tools.bench_train import train_metrics

        train_part, training = train_metrics(config.train_steps, config.mfu_blocks, config.speedup_steps)
        metrics.update(train_part)
    counts = {
        "steps_per_block": config.steps,
        "renders_per_block": renders,
        "ik_solves_per_block": IK_PASSES * config.steps,
    }
    return {
        "metrics": metrics,
        "blocks": {**blocks, **counts},
        "datagen": datagen,
        "model": model,
        "train": training,
        "eval": evaluation,
        "config": asdict(config),
        "versions": _versions(),
    }


def _arm_blocks(config: BenchConfig, robot: str) -> tuple[dict[str, list[float]], list[float], int]:
    """The Bridge env's blocks on arm `robot`: per-block timings and ratios, every back-to-back IK solve's
    seconds, and the renders per block."""
    from onevla.sim.bridge.expert import BridgeExpert
    from onevla.sim.registry import BRIDGE_ROBOTS, make

    env = make(get_task(config.task).env_id(BRIDGE_ROBOTS[robot][1]), image_size=config.image_size)
    base = env.unwrapped
    bare = _BareStep(base)
    expert = BridgeExpert(base)
    seed = SEED

    def reset():
        nonlocal seed
        obs, _ = env.reset(seed=seed)
        expert.reset(seed)
        seed += 1
        return obs

    def step(obs) -> tuple[dict, float, tuple[float, float, float]]:
        action = expert.act(obs).action
        bare.before_step()
        t0 = time.perf_counter()
        obs, _, terminated, truncated, _ = env.step(action)
        t_env = time.perf_counter() - t0
        pieces = bare.replay()
        if terminated or truncated:
            obs = reset()
        return obs, t_env, pieces

    # Raw per-block timings [s] (sums over the block's steps or renders) and each block's metrics.
    blocks: dict[str, list[float]] = {}
    ik_calls = []  # [s] every solve of the back-to-back IK loops
    try:
        obs = reset()
        for _ in range(WARMUP_STEPS):
            obs, _, _ = step(obs)
        for _ in range(config.blocks):
            t_env, t_ik, t_phys, t_rend = [], [], [], []
            for _ in range(config.steps):
                obs, dt, (ik, phys, rend) = step(obs)
                t_env.append(dt)
                t_ik.append(ik)
                t_phys.append(phys)
                t_rend.append(rend)
            t_env_frame = t_bare_frame = 0.0
            for rep in range(RENDER_REPS):
                for camera in base.config.cameras:
                    env_s, bare_s = bare.render_pair(camera, bare_first=rep % 2 == 1)
                    t_env_frame, t_bare_frame = t_env_frame + env_s, t_bare_frame + bare_s
            block = {
                "env_step_s": sum(t_env),
                "ik_s": sum(t_ik),
                "physics_s": sum(t_phys),
                "bare_render_s": sum(t_rend),
                "env_frame_s": t_env_frame,
                "bare_frame_s": t_bare_frame,
            }
            block["env_step_overhead"] = block["env_step_s"] / (
                block["ik_s"] + block["physics_s"] + block["bare_render_s"]
            )
            block["render_overhead"] = t_env_frame / t_bare_frame
            t_ik_loop = bare.ik_loop(IK_PASSES)
            block["ik_ms"] = 1e3 * statistics.median(t_ik_loop)
            block["ik_in_step_ms"] = 1e3 * statistics.median(t_ik)  # cold caches, right after a step
            ik_calls += t_ik_loop
            for k, v in block.items():
                blocks.setdefault(k, []).append(v)
    finally:
        bare.close()
        env.close()
    return blocks, ik_calls, RENDER_REPS * len(base.config.cameras)


def _nav_bench(config: BenchConfig) -> dict[str, list[float]]:
    """`nav_step_overhead`: NavEnv.step over its bare pieces, replayed on the same model from the same
    physics state with a separate MjData: the same `mj_step` calls (same chunks, same wheel commands, which
    the env logs) and a bare shadowless render of the egocentric camera (same geom groups). Everything else
    a step does (action checks, the wheel-level controller, the metrics, the observation) is the overhead.
    `nav_render_ms`: the env's own render of one egocentric frame, the median per block."""
    import mujoco

    from onevla.sim import contracts as C
    from onevla.sim.nav.env import CONTROL_DECIMATION, EGO_SCENE_OPTION
    from onevla.sim.nav.expert import NavExpert
    from onevla.sim.registry import make

    env = make(NAV_ENV_ID, image_size=config.image_size, split="val_unseen")
    base = env.unwrapped
    expert = NavExpert(base)
    sig = mujoco.mjtState.mjSTATE_INTEGRATION
    blocks: dict[str, list[float]] = {"nav_step_overhead": [], "nav_render_ms": [], "nav_env_step_s": [],
                                      "nav_physics_s": [], "nav_bare_render_s": []}  # fmt: skip
    seed = SEED
    renderer = data = model = state = None
    try:
        obs, _ = env.reset(seed=seed)
        expert.reset(seed)
        for block in range(config.blocks + 1):  # block 0 warms up (caches, the renderer)
            t_env = t_phys = t_rend = 0.0
            ratios = []  # per step: env.step over its bare pieces
            for _ in range(config.nav_steps):
                if model is not base.model:  # a new house: its own data and renderer for the bare pieces
                    model = base.model
                    data = mujoco.MjData(model)
                    if renderer is not None:
                        renderer.close()
                    renderer = mujoco.Renderer(model, config.image_size, config.image_size)
                    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
                    state = np.empty(mujoco.mj_stateSize(model, sig))
                action = expert.act(obs).action
                mujoco.mj_getState(model, base.data, state, sig)
                base.ctrl_log = []
                t0 = time.perf_counter()
                obs, _, terminated, truncated, _ = env.step(action)
                dt_env = time.perf_counter() - t0
                log, base.ctrl_log = base.ctrl_log, None
                mujoco.mj_setState(model, data, state, sig)
                left, right = (model.actuator(w).id for w in ("left_wheel", "right_wheel"))
                t0 = time.perf_counter()
                for w_left, w_right in log:
                    data.ctrl[left], data.ctrl[right] = w_left, w_right
                    mujoco.mj_step(model, data, CONTROL_DECIMATION)
                mujoco.mj_forward(model, data)
                dt_phys = time.perf_counter() - t0
                t0 = time.perf_counter()
                renderer.update_scene(base.data, camera=C.CAM_EGO, scene_option=EGO_SCENE_OPTION)
                renderer.render()
                dt_rend = time.perf_counter() - t0
                t_env, t_phys, t_rend = t_env + dt_env, t_phys + dt_phys, t_rend + dt_rend
                ratios.append(dt_env / (dt_phys + dt_rend))
                if terminated or truncated:
                    seed += 1
                    obs, _ = env.reset(seed=seed)
                    expert.reset(seed)
            frames = []
            for _ in range(RENDER_REPS):
                t0 = time.perf_counter()
                base.render_camera(C.CAM_EGO)
                frames.append(time.perf_counter() - t0)
            if block == 0:
                continue
            # The median step, not the block's sums: on a shared machine one preempted software-GL frame
            # in either measurement would otherwise decide the block.
            blocks["nav_step_overhead"].append(statistics.median(ratios))
            blocks["nav_render_ms"].append(1e3 * statistics.median(frames))
            blocks["nav_env_step_s"].append(t_env)
            blocks["nav_physics_s"].append(t_phys)
            blocks["nav_bare_render_s"].append(t_rend)
    finally:
        if renderer is not None:
            renderer.close()
        env.close()
    return blocks


def _datagen(config: BenchConfig) -> dict:
    """Record the same items of the bridge suite with 1 and then 2 workers into scratch datasets.

    The rate is the steady one (first finished episode to last), so the workers' start-up (imports, env
    builds: about a second each) does not decide a short run's ratio; both raw rates are in the JSON."""
    import tempfile

    from onevla.sim.recording.generate import GenerateConfig, generate

    out: dict[str, list] = {"episodes_per_s": [], "steady_episodes_per_s": [], "seconds": []}
    for workers in (1, 2):
        with tempfile.TemporaryDirectory() as tmp:
            report = generate(GenerateConfig(episodes=config.datagen_episodes, workers=workers, out=tmp,
                                             image_size=config.image_size, progress=False))  # fmt: skip
        for key in out:
            out[key].append(report[key])
    return out


def format_table(result: dict) -> str:
    """One row per metric: metric | value | goal | ok."""
    rows = [("metric", "value", "goal", "ok")]
    for name, m in result["metrics"].items():
        unit = "" if m["unit"] == "ratio" else f" {m['unit']}"
        goal = "-" if m["goal"] is None else f"{m.get('direction', '<=')} {m['goal']:g}{unit}"
        value = f"{m['value']}" if isinstance(m["value"], int) else f"{m['value']:.3f}"  # counts as they are
        rows.append((name, value + unit, goal, "yes" if m["ok"] else "NO"))
    widths = [max(len(r[i]) for r in rows) for i in range(4)]
    lines = [" | ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in rows]
    lines.insert(1, "-+-".join("-" * w for w in widths))
    return "\n".join(lines)


def bench_main(config: BenchConfig) -> None:
    """Run the benchmark, print its table, and write the JSON if `config.json` names a path."""
    result = run_bench(config)
    v = result["versions"]
    print(
        f"onevla bench: {config.task}, {config.image_size}px, {config.blocks} blocks x {config.steps} steps "
        f"(mujoco {v['mujoco']}, mink {v['mink']}, {v['cpu_count']} CPUs, MUJOCO_GL={v['MUJOCO_GL']})"
    )
    print(format_table(result))
    if config.json is not None:
        path = outdir.write_atomic(config.json, json.dumps(result, indent=2) + "\n")
        print(f"wrote {path}")
