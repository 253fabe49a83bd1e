"""Learning curves: closed-loop results of a run's saved checkpoints against training step and minutes.

`onevla eval --policy checkpoint:RUN/step-*` expands to every complete checkpoint of the run, in step order
(`expand_checkpoints`), and evaluates each as its own policy in one eval directory. When it holds two or
more checkpoints of one run, `write_curve` draws `curve.png` there: success (Bridge: the average over
tasks; navigation: SR and OSR) with its 95 % Wilson interval (over the pooled episodes of every task)
against the checkpoint's optimiser step and, where the checkpoint records it (`train_s` in its
train_state.json), against its training minutes.
"""

import json
from pathlib import Path

from onevla import outdir
from onevla.errors import ConfigError
from onevla.eval.report import pooled_rate
from onevla.sim import contracts as C
from onevla.train.checkpoint_layout import CHECKPOINTS, STEP_DIR, TRAIN_SECONDS, TRAIN_STATE

CURVE_FILE = "curve.png"
STEP_GLOB = "step-*"  # checkpoint:RUN/step-*: every saved checkpoint of RUN


def expand_checkpoints(names: tuple[str, ...]) -> tuple[str, ...]:
    """`names` with each "checkpoint:RUN/step-*" (or "blind:RUN/step-*") replaced by one name per complete
    checkpoint of RUN, in step order; a run with none is a ConfigError."""
    out: list[str] = []
    for name in names:
        kind, sep, spec = name.partition(":")
        if not (sep and Path(spec).name == STEP_GLOB):
            out.append(name)
            continue
        run = Path(spec).parent
        steps = sorted(
            int(m.group(1))
            for p in (run / CHECKPOINTS).glob(STEP_GLOB)
            if (m := STEP_DIR.fullmatch(p.name)) and (p / "config.json").is_file()
        )
        if not steps:
            raise ConfigError(f"{name}: run {run} has no saved checkpoints ({run / CHECKPOINTS}/step-*)")
        out += [f"{kind}:{run}/{step}" for step in steps]
    return tuple(out)


def _points(summary: dict) -> dict[str, list[dict]]:
    """Per run: one point per evaluated checkpoint of it (step, training minutes, the rates with intervals),
    in step order."""
    nav = summary.get("task_type") == C.TASK_NAVI
    rates = ("success_rate", "oracle_success_rate") if nav else ("success_rate",)
    runs: dict[str, list[dict]] = {}
    for name, identity in summary.get("checkpoints", {}).items():
        if not name.startswith("checkpoint:") or identity.get("step") is None:
            continue
        model_dir = Path(identity["checkpoint"])
        state_path = model_dir / TRAIN_STATE
        state = json.loads(state_path.read_text()) if state_path.is_file() else {}
        tasks = list(summary["policies"][name]["tasks"].values())
        seconds = state.get(TRAIN_SECONDS)  # None for a checkpoint saved before it was recorded
        point = {"step": identity["step"], "minutes": seconds / 60 if seconds is not None else None}
        point.update({key: pooled_rate(tasks, key) for key in rates})
        runs.setdefault(str(model_dir.parent.parent), []).append(point)
    return {run: sorted(points, key=lambda p: p["step"]) for run, points in runs.items()}


def run_labels(runs: list[str]) -> dict[str, str]:
    """A legend name per run: its path below the runs' common parent ("reference/train", "batch-16/train"
    for two studies' arms, which all end in `train`); a lone run's own name."""
    if len(runs) == 1:
        return {runs[0]: Path(runs[0]).name}
    parts = [Path(run).parts for run in runs]
    common = 0
    while all(len(p) > common + 1 and p[common] == parts[0][common] for p in parts):
        common += 1
    return {run: str(Path(*p[common:])) for run, p in zip(runs, parts, strict=True)}


def write_curve(summary: dict, out_dir: Path) -> Path | None:
    """Draw `out_dir/curve.png` when the summary holds two or more checkpoints of one run; its path, or None
    when there is no curve to draw."""
    runs = {run: points for run, points in _points(summary).items() if len(points) >= 2}
    if not runs:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    nav = summary.get("task_type") == C.TASK_NAVI
    keys = (("success_rate", "SR"), ("oracle_success_rate", "OSR")) if nav else (("success_rate", "success"),)
    timed = all(p["minutes"] is not None for points in runs.values() for p in points)
    axes_x = [("step", "optimiser step")] + ([("minutes", "training minutes")] if timed else [])
    names = run_labels(list(runs))
    fig, axes = plt.subplots(1, len(axes_x), figsize=(5.5 * len(axes_x), 4), squeeze=False)
    for ax, (x_key, x_label) in zip(axes[0], axes_x, strict=True):
        for run, points in runs.items():
            xs = [p[x_key] for p in points]
            for key, label in keys:
                ys = [100 * p[key][0] for p in points]
                lo = [100 * p[key][1] for p in points]
                hi = [100 * p[key][2] for p in points]
                line = ax.plot(xs, ys, marker="o", label=f"{names[run]} {label}" if len(runs) > 1 else label)
                ax.fill_between(xs, lo, hi, alpha=0.2, color=line[0].get_color())
        ax.set_xlabel(x_label)
        ax.set_ylabel("%")
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
        ax.legend()
    split = summary.get("split", "")
    fig.suptitle(
        f"{summary.get('suite', '')} {split}: closed-loop success of the saved checkpoints (95 % CI)"
    )
    fig.tight_layout()
    path = outdir.write_atomic(out_dir / CURVE_FILE, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)
    return path
