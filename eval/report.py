"""The evaluation report: per-episode JSON lines, a summary JSON and Markdown tables.

Layout of an eval directory:
- `episodes.jsonl`: one line per episode, appended and flushed as it finishes, keyed by (policy, env_id,
  seed), with the identity of the policy that ran it (`policy_identity`: a checkpoint's directory, step,
  weights fingerprint and policy settings). A rerun reads it and skips finished episodes; a line cut short
  by a kill is ignored (and rewritten when its episode reruns); a crashed episode is retried.
- `summary.json`: `{"tasks": {env_id: {"success_rate": ..., "episodes": ..., ...}}, "policies": {name:
  {"tasks": {...}, "average": {...}}}, ...}`; the top-level "tasks" is the first policy's (the one under
  evaluation); every evaluated policy, baselines included, is under "policies"; beside them the run's
  settings: suite, split, protocol, max_steps (one cap, or None where the protocol's differ by task) and
  max_steps_by_task (env id -> the cap its episodes ran to), seeds, checkpoints, code revision.
- `table.md`: success rates laid out like the paper's Table 1 (a row per policy, a column per task, then
  the average), followed by grasp and released-success tables; every title names the suite, split and
  evaluation protocol with its caps (docs/protocols.md).
"""

import json
import math
import os
from pathlib import Path

from onevla import outdir
from onevla.sim import contracts as C
from onevla.sim.registry import SUITES, task_name


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a success rate (sound at 0 % and 100 % too)."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


EPISODES_FILE = "episodes.jsonl"  # an eval directory's EpisodeLog


def paired_sign_test(reference: list[dict], other: list[dict], key: str = C.INFO_SUCCESS) -> dict:
    """Two policies' episode results paired by task and seed (the same configuration or drawn layout):
    {"won": pairs where `other` succeeds and `reference` fails, "lost": the reverse, "pairs": the pairs, "p":
    the exact two-sided sign test over the discordant pairs (McNemar's exact test), 1 when there are none}.
    A rate difference of two small samples says less than its intervals suggest when both fail on the same
    configurations; this counts only where they differ."""
    first = {(r["env_id"], int(r["seed"])): bool(r[key]) for r in reference}
    pairs = [(first[k], bool(r[key])) for r in other if (k := (r["env_id"], int(r["seed"]))) in first]
    won = sum(b and not a for a, b in pairs)
    lost = sum(a and not b for a, b in pairs)
    n = won + lost
    tail = sum(math.comb(n, i) for i in range(min(won, lost) + 1)) / 2**n
    return {"won": won, "lost": lost, "pairs": len(pairs), "p": min(1.0, 2 * tail)}


class EpisodeLog:
    """The append-only `episodes.jsonl` of one eval directory.

    A row of a crashed episode (reason "crashed", its traceback kept for diagnosis) is never a finished
    episode: a rerun retries it. Of several finished rows with one key (a log written before the directory
    lock existed, by two evals at once), the first counts."""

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

    def finished(self) -> dict[tuple[str, str, int], dict]:
        """key -> the result of each finished (not crashed) episode, the first row of a key."""
        out: dict = {}
        for r in self.results:
            if r[C.INFO_FAILURE_REASON] != C.FAIL_CRASHED:
                out.setdefault(self.key(r), r)
        return out

    def append(self, result: dict) -> None:
        self.results.append(result)
        with self.path.open("a") as f:
            f.write(json.dumps(result, sort_keys=True) + "\n")
            f.flush()
            os.fsync(f.fileno())

    def _rewrite(self) -> None:
        outdir.write_atomic(self.path, "".join(json.dumps(r, sort_keys=True) + "\n" for r in self.results))


NAV_COLUMNS = (  # (column, summary key, unit)
    ("TL", "tl", "m"),
    ("NE", "ne", "m"),
    ("OSR", "oracle_success_rate", "%"),
    ("SR", "success_rate", "%"),
    ("SPL", "spl", "%"),
    ("nDTW", "ndtw", "%"),
    ("SDTW", "sdtw", "%"),
)
STOP_COLUMNS = (  # how episodes ended: what explains a navigation failure
    ("Early stop", "stopped_early_rate", "%"),
    ("No stop", "never_stopped_rate", "%"),
    ("Coll./ep", "collisions", "n"),
)


def stop_behaviour(results: list[dict]) -> dict:
    """How navigation episodes ended: `stopped_early_rate`, the share whose agent called STOP outside the
    success radius; `never_stopped_rate`, the share it never did (an early-stop rule forced STOP, the cap
    ended it, or the episode ended otherwise). None where the results lack the flags (a log written before
    they were recorded)."""
    if not results or any(C.INFO_STOPPED not in r or C.INFO_FORCED_STOP not in r for r in results):
        return {"stopped_early_rate": None, "never_stopped_rate": None}
    own = [bool(r[C.INFO_STOPPED]) and not r[C.INFO_FORCED_STOP] for r in results]
    early = sum(stop and not r[C.INFO_SUCCESS] for stop, r in zip(own, results, strict=True))
    return {"stopped_early_rate": early / len(results), "never_stopped_rate": own.count(False) / len(results)}


def pooled_rate(tasks: list[dict], key: str) -> tuple[float, float, float]:
    """(rate, lo, hi): a rate over the pooled episodes of several tasks' summaries (`summarize_task`), with
    its 95 % Wilson interval; what a curve or an ablation reports for a whole suite."""
    n = sum(t["episodes"] for t in tasks)
    k = round(sum(t[key] * t["episodes"] for t in tasks))
    return (k / n if n else 0.0, *wilson_interval(k, n))


def _mean(values: list[float]) -> float | None:
    return sum(values) / len(values) if values else None


def _is_nav(suite) -> bool:
    return suite is not None and suite.task_type == C.TASK_NAVI


def summarize_task(results: list[dict], suite=None) -> dict:
    """Metrics of one policy on one task from its episode results: the rates and means its suite's table
    names (`suite`: a `registry.Suite`; None is Bridge's)."""
    n = len(results)
    out: dict = {"episodes": n}
    suite = suite or SUITES["bridge"]
    for key, name in suite.rates:
        k = sum(bool(r[key]) for r in results)
        out[name] = k / n if n else 0.0
    for key, name in suite.means:
        # A crashed episode has no value (None); a log written before a metric existed lacks the key.
        out[name] = _mean([float(r[key]) for r in results if r.get(key) is not None])
    out["success_ci95"] = list(wilson_interval(sum(bool(r[C.INFO_SUCCESS]) for r in results), n))
    if _is_nav(suite):
        oracle = sum(bool(r[C.INFO_ORACLE_SUCCESS]) for r in results)
        out["oracle_success_ci95"] = list(wilson_interval(oracle, n))
        out.update(stop_behaviour(results))
    out["mean_steps"] = sum(r["steps"] for r in results) / n if n else 0.0
    reasons: dict[str, int] = {}
    for r in results:
        if r[C.INFO_FAILURE_REASON]:
            reasons[r[C.INFO_FAILURE_REASON]] = reasons.get(r[C.INFO_FAILURE_REASON], 0) + 1
    out["failure_reasons"] = dict(sorted(reasons.items()))
    out["seeds"] = sorted(int(r["seed"]) for r in results)
    return out


def summarize(results: list[dict], policies: list[str], env_ids: list[str], meta: dict, suite=None) -> dict:
    """The summary JSON: per policy, per task, and the average over tasks."""
    by_policy = {}
    rates = [name for _, name in (suite or SUITES["bridge"]).rates]
    means = [name for _, name in (suite or SUITES["bridge"]).means]
    means += ["stopped_early_rate", "never_stopped_rate"] if _is_nav(suite) else []
    for policy in policies:
        tasks = {}
        for env_id in env_ids:
            rs = [r for r in results if r["policy"] == policy and r["env_id"] == env_id]
            tasks[env_id] = summarize_task(sorted(rs, key=lambda r: r["seed"]), suite)
        average = {name: _mean([t[name] for t in tasks.values()]) for name in rates}
        average.update({name: _mean([t[name] for t in tasks.values() if t[name] is not None])
                        for name in means})  # fmt: skip
        by_policy[policy] = {"tasks": tasks, "average": average}
    extra = {"task_type": suite.task_type} if suite is not None else {}
    return {"tasks": by_policy[policies[0]]["tasks"], "policies": by_policy, **meta, **extra}


def _scope(summary: dict, env_ids: list[str]) -> str:
    """What a table's numbers were measured under, for its title: "bridge, benchmark split, protocol
    simpler: caps 60/60/60/120, SimplerEnv grasp test, centre-of-mass reference" (the caps in the table's
    column order; "cap 120" where every task has it). A summary written before protocols names none."""
    scope = f"{summary.get('suite', '')}, {summary.get('split', '')} split"
    protocol = summary.get("protocol")
    if protocol is None:
        return scope
    caps = summary.get("max_steps_by_task") or {}
    caps = [str(caps[e]) for e in env_ids if e in caps]
    rules = []
    if caps:
        rules.append(f"cap {caps[0]}" if len(set(caps)) == 1 else f"caps {'/'.join(caps)}")
    if protocol in C.PROTOCOL_RULES:
        rules.append(C.PROTOCOL_RULES[protocol])
    return f"{scope}, protocol {protocol}" + (f": {', '.join(rules)}" if rules else "")


def nav_rules_text(rules: dict | None) -> str:
    """The navigation protocol in words beside the cap: "TURN 15 deg, FORWARD 0.25 m, success radius 1 m, no
    early stop" (empty for a summary written before the rules were recorded)."""
    if not rules:
        return ""
    stops = []
    if rules["force_stop_after"] is not None:
        stops.append(f"STOP forced after {rules['force_stop_after']} steps")
    if rules["stop_after_no_progress"] is not None:
        stops.append(f"STOP forced after {rules['stop_after_no_progress']} steps without progress")
    if rules["relative_cap"] is not None:
        stops.append(f"cap {rules['relative_cap']:g} x the reference path")
    return (f"TURN {rules['turn_deg']:g} deg, FORWARD {rules['forward_m']:g} m, success radius "
            f"{rules['success_radius_m']:g} m, "
            + (", ".join(stops) if stops else "no early stop"))  # fmt: skip


def _nav_cell(t: dict, key: str, unit: str) -> str:
    value = t.get(key)
    if value is None:
        return "-"
    if unit == "m":
        return f"{value:.2f}"
    if unit == "n":
        return f"{value:.1f}"
    cell = f"{100 * value:.1f}"
    interval = {"success_rate": "success_ci95", "oracle_success_rate": "oracle_success_ci95"}.get(key)
    if interval and t.get(interval):
        lo, hi = t[interval]
        cell += f" [{100 * lo:.0f}-{100 * hi:.0f}]"
    return cell


def nav_markdown_table(summary: dict) -> str:
    """Navigation as in the paper's Table 1 (R2R-CE / RxR-CE columns), with how the episodes ended: a row
    per policy and env, under the protocol it was measured with."""
    env_ids = list(next(iter(summary["policies"].values()))["tasks"])
    columns = NAV_COLUMNS + STOP_COLUMNS
    rules = nav_rules_text(summary.get("nav_rules"))
    rows = [f"**Navigation** ({_scope(summary, env_ids)}{'; ' + rules if rules else ''})", "",
            "| Policy | Env | " + " | ".join(c for c, _, _ in columns) + " | n |",
            "|---|---|" + "---|" * (len(columns) + 1)]  # fmt: skip
    for name, p in summary["policies"].items():
        for env_id, t in p["tasks"].items():
            cells = [_nav_cell(t, key, unit) for _, key, unit in columns]
            rows.append(f"| {name} | {task_name(env_id)} | " + " | ".join(cells) + f" | {t['episodes']} |")
    note = (
        "TL (trajectory length) and NE (navigation error, geodesic) in metres; OSR, SR, SPL, nDTW, SDTW "
        "in %, VLN-CE's definitions (sim/nav/metrics.py); brackets: 95 % Wilson interval. Early stop: the "
        "agent called STOP outside the success radius; no stop: it never called STOP (the cap or an "
        "early-stop rule ended the episode); Coll./ep: collisions per episode."
    )
    return "\n".join(rows) + "\n\n" + note + "\n"


def markdown_tables(summary: dict) -> str:
    """Success rates as in the paper's Table 1, then grasp and released-success rates (navigation: the
    VLN-CE columns)."""
    if summary.get("task_type") == C.TASK_NAVI:
        return nav_markdown_table(summary)
    policies = summary["policies"]
    env_ids = list(next(iter(policies.values()))["tasks"])
    header = "| Policy | " + " | ".join(task_name(e) for e in env_ids) + " | Average |"
    rule = "|---|" + "---|" * (len(env_ids) + 1)
    blocks = []
    tables = (
        ("Success rate", "success_rate"),
        ("Grasp rate", "grasp_rate"),
        ("Released success rate (stricter: on target and let go)", "released_success_rate"),
        ("Closest approach of the gripper to the source object (cm, mean)", "closest_approach"),
    )
    for title, key in tables:
        rows = [
            f"**{title}** ({_scope(summary, env_ids)})",
            "",
            header,
            rule,
        ]
        for name, p in policies.items():
            cells = []
            for env_id in env_ids:
                t = p["tasks"][env_id]
                cell = _percent(t.get(key))  # cm for the closest approach [m], as for a rate
                if key == "success_rate":
                    lo, hi = t["success_ci95"]
                    cell += f" [{100 * lo:.0f}-{100 * hi:.0f}] (n={t['episodes']})"
                cells.append(cell)
            rows.append(f"| {name} | " + " | ".join(cells) + f" | {_percent(p['average'].get(key))} |")
        blocks.append("\n".join(rows))
    note = (
        "Success rates in %, judged at the last step (SimplerEnv's rule); brackets: 95 % Wilson interval. "
        "Closest approach: the least distance between the tool centre and the source object's centre over "
        "the episode (the expert's grasps come within 0.4-1.5 cm)."
    )
    return "\n\n".join(blocks) + "\n\n" + note + "\n"


def _percent(value: float | None) -> str:
    """100 x value with one decimal ("-" for none): a rate in %, or metres in cm."""
    return "-" if value is None else f"{100 * value:.1f}"


def write_summary(out_dir: Path, summary: dict) -> str:
    """Write summary.json and table.md atomically; return the Markdown."""
    table = markdown_tables(summary)
    for name, text in (
        ("summary.json", json.dumps(summary, indent=2, sort_keys=True) + "\n"),
        ("table.md", table),
    ):
        outdir.write_atomic(out_dir / name, text)
    return table
