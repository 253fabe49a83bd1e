"""The evaluation report: per-episode JSON lines, a summary JSON and Markdown tables (DESIGN.md 3.8).

Layout of an eval directory:
- `episodes.jsonl`: one line per finished episode, appended and flushed as it finishes, keyed by
  (policy, env_id, seed). A rerun reads it and skips finished episodes; a line cut short by a kill is
  ignored (and rewritten when its episode reruns).
- `summary.json`: `{"tasks": {env_id: {"success_rate": ..., "episodes": ..., ...}}, "policies": {name:
  {"tasks": {...}, "average": {...}}}, ...}`; the top-level "tasks" is the first policy's (the one under
  evaluation); every evaluated policy, baselines included, is under "policies".
- `table.md`: success rates laid out like the paper's Table 1 (a row per policy, a column per task, then
  the average), followed by grasp and released-success tables.
"""

import json
import math
import os
from pathlib import Path

from onevla.sim import contracts as C
from onevla.sim.suites import task_name

RATE_KEYS = {  # result key -> summary key
    C.INFO_SUCCESS: "success_rate",
    C.INFO_RELEASED_SUCCESS: "released_success_rate",
    C.INFO_GRASPED_EVER: "grasp_rate",
    C.INFO_MOVED_CORRECT: "moved_correct_obj_rate",
}


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a success rate (sound at 0 % and 100 % too)."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


class EpisodeLog:
    """The append-only `episodes.jsonl` of one eval directory."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.results: list[dict] = []
        if self.path.exists():
            for line in self.path.read_text().splitlines():
                try:
                    self.results.append(json.loads(line))
                except json.JSONDecodeError:
                    continue  # a line cut short by a kill: its episode is simply run again
            # Rewrite without any partial line, so appends start on a clean line.
            self._rewrite()

    @staticmethod
    def key(result: dict) -> tuple[str, str, int]:
        return (result["policy"], result["env_id"], int(result["seed"]))

    def done(self) -> set[tuple[str, str, int]]:
        return {self.key(r) for r in self.results}

    def append(self, result: dict) -> None:
        self.results.append(result)
        with self.path.open("a") as f:
            f.write(json.dumps(result, sort_keys=True) + "\n")
            f.flush()
            os.fsync(f.fileno())

    def _rewrite(self) -> None:
        tmp = self.path.with_suffix(".jsonl.tmp")
        tmp.write_text("".join(json.dumps(r, sort_keys=True) + "\n" for r in self.results))
        os.replace(tmp, self.path)


def summarize_task(results: list[dict]) -> dict:
    """Metrics of one policy on one task from its episode results."""
    n = len(results)
    out: dict = {"episodes": n}
    for key, name in RATE_KEYS.items():
        k = sum(bool(r[key]) for r in results)
        out[name] = k / n if n else 0.0
    out["success_ci95"] = list(wilson_interval(sum(bool(r[C.INFO_SUCCESS]) for r in results), n))
    out["mean_steps"] = sum(r["steps"] for r in results) / n if n else 0.0
    reasons: dict[str, int] = {}
    for r in results:
        if r[C.INFO_FAILURE_REASON]:
            reasons[r[C.INFO_FAILURE_REASON]] = reasons.get(r[C.INFO_FAILURE_REASON], 0) + 1
    out["failure_reasons"] = dict(sorted(reasons.items()))
    out["seeds"] = sorted(int(r["seed"]) for r in results)
    return out


def summarize(results: list[dict], policies: list[str], env_ids: list[str], meta: dict) -> dict:
    """The summary JSON: per policy, per task, and the average over tasks."""
    by_policy = {}
    for policy in policies:
        tasks = {}
        for env_id in env_ids:
            rs = [r for r in results if r["policy"] == policy and r["env_id"] == env_id]
            tasks[env_id] = summarize_task(sorted(rs, key=lambda r: r["seed"]))
        average = {name: sum(t[name] for t in tasks.values()) / len(tasks) for name in RATE_KEYS.values()}
        by_policy[policy] = {"tasks": tasks, "average": average}
    return {"tasks": by_policy[policies[0]]["tasks"], "policies": by_policy, **meta}


def markdown_tables(summary: dict) -> str:
    """Success rates as in the paper's Table 1, then grasp and released-success rates."""
    policies = summary["policies"]
    env_ids = list(next(iter(policies.values()))["tasks"])
    header = "| Policy | " + " | ".join(task_name(e) for e in env_ids) + " | Average |"
    rule = "|---|" + "---|" * (len(env_ids) + 1)
    blocks = []
    tables = (
        ("Success rate", "success_rate"),
        ("Grasp rate", "grasp_rate"),
        ("Released success rate (stricter: on target and let go)", "released_success_rate"),
    )
    for title, key in tables:
        rows = [
            f"**{title}** ({summary.get('suite', '')}, {summary.get('split', '')} split)",
            "",
            header,
            rule,
        ]
        for name, p in policies.items():
            cells = []
            for env_id in env_ids:
                t = p["tasks"][env_id]
                cell = f"{100 * t[key]:.1f}"
                if key == "success_rate":
                    lo, hi = t["success_ci95"]
                    cell += f" [{100 * lo:.0f}-{100 * hi:.0f}]"
                cells.append(f"{cell} (n={t['episodes']})" if key == "success_rate" else cell)
            rows.append(f"| {name} | " + " | ".join(cells) + f" | {100 * p['average'][key]:.1f} |")
        blocks.append("\n".join(rows))
    note = "Success rates in %, judged at the last step (SimplerEnv's rule); brackets: 95 % Wilson interval."
    return "\n\n".join(blocks) + "\n\n" + note + "\n"


def write_summary(out_dir: Path, summary: dict) -> str:
    """Write summary.json and table.md atomically; return the Markdown."""
    table = markdown_tables(summary)
    for name, text in (
        ("summary.json", json.dumps(summary, indent=2, sort_keys=True) + "\n"),
        ("table.md", table),
    ):
        tmp = out_dir / f".{name}.tmp"
        tmp.write_text(text)
        os.replace(tmp, out_dir / name)
    return table
