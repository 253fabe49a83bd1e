"""Evaluation as a CI gate: requirements on the summary (`onevla eval --require`) and a JUnit XML report
(`--junit PATH`) that CI systems show as tests.

A requirement is one string, `[POLICY@]TASK.METRIC OP NUMBER`:

- POLICY: one of the run's `--policy` names as evaluated (`expert`, `checkpoint:runs/x`; a
  `checkpoint:RUN/step-*` pattern stands for names like `checkpoint:RUN/step-500`). Left out, it is the first
  policy, the one under evaluation.
- TASK: a task name of the run (`PutCarrotOnPlate`, `R2R`), its env id (`OneVLA/WidowX-PutCarrotOnPlate-v0`),
  or `average`, the task-average of the summary's rates and means.
- METRIC: a numeric key of that task's summary (eval/report.py `summarize_task`). Bridge: success_rate,
  released_success_rate, grasp_rate, moved_correct_obj_rate, closest_approach [m], mean_steps, episodes.
  Navigation: success_rate, oracle_success_rate, spl, ndtw, sdtw, ne and tl [m], collisions, ... Rates, SPL
  and the DTW scores are fractions in [0, 1], not percentages.
- OP: one of >=, <=, >, <, ==; NUMBER: a finite number. Spaces around OP are allowed.

Examples: `PutCarrotOnPlate.success_rate>=0.9`, `random@average.success_rate<=0.1`, `R2R.spl >= 0.8`.
`>=`, `<=` and `==` allow 1e-9 of rounding, so an average of rates that should be 0.9 passes `>=0.9`.

Requirements are parsed when the config is built (a mistake fails before any episode, listing what is valid)
and checked after summary.json and table.md are written, so a failed gate loses no work: one line per
requirement (PASS or FAIL, the measured value, with its 95 % Wilson interval for a success rate), the JUnit
report, then a RequirementError naming the failed ones (`onevla eval` exits 1: docs/ci.md). A metric with no
value (None: no episode measured it) fails with that reason.
"""

import json
import math
import operator
import re
import xml.etree.ElementTree as ET
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from onevla import outdir
from onevla.errors import ConfigError, RequirementError
from onevla.eval.report import pooled_rate, summarize
from onevla.sim.registry import Suite, task_name

AVERAGE = "average"  # the TASK of a requirement on a policy's task-average
TOLERANCE = 1e-9  # rounding allowed by >=, <= and ==


def _at_least(value: float, threshold: float) -> bool:
    return value >= threshold - TOLERANCE


def _at_most(value: float, threshold: float) -> bool:
    return value <= threshold + TOLERANCE


def _equal(value: float, threshold: float) -> bool:
    return abs(value - threshold) <= TOLERANCE


OPS: dict[str, Callable[[float, float], bool]] = {
    ">=": _at_least,
    "<=": _at_most,
    ">": operator.gt,
    "<": operator.lt,
    "==": _equal,
}
FORM = "[POLICY@]TASK.METRIC OP NUMBER, e.g. 'PutCarrotOnPlate.success_rate>=0.9'"
# The left side, the operator (any run of comparison characters, so '=>' is named as unknown), the number.
_PATTERN = re.compile(r"(?P<lhs>[^<>=!]*?)\s*(?P<op>[<>=!]+)\s*(?P<number>.*)")
# Metric -> the key of its 95 % Wilson interval in a task's summary.
INTERVALS = {"success_rate": "success_ci95", "oracle_success_rate": "oracle_success_ci95"}


def is_fraction(metric: str) -> bool:
    """Whether a metric is a share in [0, 1] (a rate, SPL, nDTW, SDTW), where 90 is a percentage mistaken."""
    return metric.endswith("_rate") or metric in ("spl", "ndtw", "sdtw")


def _is_number(value) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def metric_names(suite: Suite, average: bool = False) -> list[str]:
    """The numeric keys of a task's summary under `suite` (of the task-average with `average`), read off the
    summary of no episodes, so the list follows eval/report.py."""
    env_id = suite.env_ids[0]
    empty = summarize([], ["-"], [env_id], {}, suite)["policies"]["-"]
    entry = empty["average"] if average else empty["tasks"][env_id]
    return sorted(k for k, v in entry.items() if v is None or _is_number(v))  # None: a mean of no values


@dataclass(frozen=True)
class Requirement:
    """One parsed requirement: `policy`'s `metric` on `task` compared by `op` with `threshold`."""

    policy: str  # a policy name of the run
    task: str  # an env id of the run, or AVERAGE
    metric: str  # a key of the task's (or the average's) summary
    op: str  # a key of OPS
    threshold: float

    def __str__(self) -> str:
        task = self.task if self.task == AVERAGE else task_name(self.task)
        return f"{self.policy}@{task}.{self.metric} {self.op} {self.threshold:g}"


def parse_requirement(text: str, policies: tuple[str, ...], suite: Suite, env_ids: list[str]) -> Requirement:
    """Parse `text` against a run's policies (the first is the default), suite and tasks; a ConfigError
    names what is wrong and what would be valid."""

    def bad(what: str) -> ConfigError:
        return ConfigError(f"require {text!r}: {what}")

    match = _PATTERN.fullmatch(text.strip())
    if match is None:
        raise bad(f"has no comparison; the form is {FORM}, OP one of {' '.join(OPS)}")
    lhs, op, number = match["lhs"].strip(), match["op"], match["number"].strip()
    if op not in OPS:
        raise bad(f"unknown comparison {op!r}; valid: {' '.join(OPS)}")
    try:
        threshold = float(number)
    except ValueError:
        raise bad(f"the threshold {number!r} is not a number; the form is {FORM}") from None
    if not math.isfinite(threshold):
        raise bad(f"the threshold must be a finite number; got {number!r}")
    policy, at, target = lhs.rpartition("@")
    if at and not policy:
        raise bad(f"names no policy before '@'; give one of {', '.join(policies)}, or leave out 'POLICY@'")
    policy = policy or policies[0]
    if policy not in policies:
        raise bad(f"policy {policy!r} is not evaluated in this run; valid: {', '.join(policies)}")
    task, _, metric = target.rpartition(".")
    if not task or not metric:
        raise bad(f"needs TASK.METRIC before {op!r}; the form is {FORM}")
    valid = ", ".join((AVERAGE, *(task_name(e) for e in env_ids)))
    given = task
    if task != AVERAGE:
        try:
            (task,) = suite.select((task,))  # a task name or env id -> its env id
        except ConfigError:
            raise bad(f"task {given!r} is not in suite {suite.name!r}; valid: {valid} (or env ids)") from None
        if task not in env_ids:
            raise bad(f"task {given!r} is not among this run's tasks (--tasks); valid: {valid}")
    metrics = metric_names(suite, average=task == AVERAGE)
    if metric not in metrics:
        raise bad(f"unknown metric {metric!r} of {given}; valid: {', '.join(metrics)}")
    if is_fraction(metric) and not 0 <= threshold <= 1:
        hint = f" (did you mean {threshold / 100:g}?)" if 1 < threshold <= 100 else ""
        raise bad(f"{metric} is a fraction in [0, 1], not a percentage; got {threshold:g}{hint}")
    return Requirement(policy, task, metric, op, threshold)


def parse_requirements(
    texts: tuple[str, ...], policies: tuple[str, ...], suite: Suite, env_ids: list[str]
) -> tuple[Requirement, ...]:
    return tuple(parse_requirement(t, policies, suite, env_ids) for t in texts)


@dataclass(frozen=True)
class Outcome:
    """A requirement checked against a summary."""

    requirement: Requirement
    passed: bool
    value: float | None  # the measured value; None: not measured (`reason` says why)
    interval: tuple[float, float] | None = None  # 95 % Wilson interval of a success rate
    episodes: int | None = None  # episodes behind the value
    reason: str = ""  # why there is no value

    def measured(self) -> str:
        """'0.917 (95 % interval 0.742-0.977, n=24)', or why there is no value."""
        if self.value is None:
            return self.reason
        text = f"{self.value:.3f}" if is_fraction(self.requirement.metric) else f"{self.value:.4g}"
        if self.interval is not None:
            text += f" (95 % interval {self.interval[0]:.3f}-{self.interval[1]:.3f}, n={self.episodes})"
        return text

    def line(self) -> str:
        return f"{'PASS' if self.passed else 'FAIL'}  {self.requirement}: {self.measured()}"


def check(summary: dict, requirements: tuple[Requirement, ...]) -> list[Outcome]:
    """Each requirement against `summary` (report.summarize's dict, or summary.json read back)."""
    return [_check_one(summary, r) for r in requirements]


def _check_one(summary: dict, req: Requirement) -> Outcome:
    policy = summary["policies"].get(req.policy)
    if policy is None:
        return Outcome(req, False, None, reason=f"policy {req.policy!r} is not in the summary")
    tasks = list(policy["tasks"].values()) if req.task == AVERAGE else [policy["tasks"].get(req.task)]
    entry = policy["average"] if req.task == AVERAGE else tasks[0]
    if entry is None:
        return Outcome(req, False, None, reason=f"task {req.task!r} is not in the summary")
    if req.metric not in entry:
        return Outcome(req, False, None, reason=f"the summary has no {req.metric!r}")
    value = entry[req.metric]
    if value is None or not math.isfinite(value):
        return Outcome(req, False, None, reason=f"not measured ({value}: no episode gave a value)")
    interval = None
    episodes = sum(t["episodes"] for t in tasks)
    if req.metric in INTERVALS:
        if req.task == AVERAGE:  # over the pooled episodes, as curves and ablations report a suite
            interval = pooled_rate(tasks, req.metric)[1:]
        elif entry.get(INTERVALS[req.metric]) is not None:
            interval = tuple(entry[INTERVALS[req.metric]])
    passed = OPS[req.op](float(value), req.threshold)
    return Outcome(req, passed, float(value), interval, episodes)


def _numeric_items(entry: dict) -> list[tuple[str, float]]:
    return [(k, v) for k, v in sorted(entry.items()) if _is_number(v)]


def junit_tree(summary: dict, outcomes: list[Outcome]) -> ET.ElementTree:
    """The JUnit XML report: a <testsuite> per policy, a <testcase classname=policy name=env_id> per task
    (and one named `average` for a policy with requirements on its average), with a <failure> where a
    requirement on it failed, the task's numeric metrics as <properties> and all of them in <system-out>."""
    root = ET.Element("testsuites", name="onevla eval")
    if summary.get("wall_time_s") is not None:  # this run's rollouts (episodes resumed from a log excluded)
        root.set("time", f"{summary['wall_time_s']}")
    total = failures = 0
    for policy, p in summary["policies"].items():
        cases = list(p["tasks"].items())
        if any(o.requirement.policy == policy and o.requirement.task == AVERAGE for o in outcomes):
            cases.append((AVERAGE, p["average"]))
        suite_el = ET.SubElement(root, "testsuite", name=policy, tests=str(len(cases)), errors="0")
        props = ET.SubElement(suite_el, "properties")
        for key in ("suite", "split", "protocol", "code_revision"):
            if summary.get(key) is not None:
                ET.SubElement(props, "property", name=key, value=str(summary[key]))
        n_failed = 0
        for task, entry in cases:
            case = ET.SubElement(suite_el, "testcase", classname=policy, name=task)
            mine = [o for o in outcomes if (o.requirement.policy, o.requirement.task) == (policy, task)]
            case_props = ET.SubElement(case, "properties")
            for key, value in _numeric_items(entry):
                ET.SubElement(case_props, "property", name=key, value=str(value))
            failed = [o for o in mine if not o.passed]
            if failed:
                n_failed += 1
                failure = ET.SubElement(
                    case, "failure", type="RequirementNotMet",
                    message="; ".join(f"{o.requirement}: {o.measured()}" for o in failed),
                )  # fmt: skip
                failure.text = "\n".join(o.line() for o in failed)
            out = ET.SubElement(case, "system-out")
            out.text = "\n".join([*(o.line() for o in mine), json.dumps(entry, indent=2, sort_keys=True)])
        suite_el.set("failures", str(n_failed))
        total, failures = total + len(cases), failures + n_failed
    root.set("tests", str(total))
    root.set("failures", str(failures))
    root.set("errors", "0")
    tree = ET.ElementTree(root)
    ET.indent(tree)
    return tree


def write_junit(path: Path, summary: dict, outcomes: list[Outcome]) -> None:
    """Write the JUnit report atomically (a temporary file beside it, then a rename)."""
    tree = junit_tree(summary, outcomes)
    outdir.write_atomic(path, lambda tmp: tree.write(tmp, encoding="utf-8", xml_declaration=True))


def gate(summary: dict, requirements: tuple[Requirement, ...], junit: str | None, out: Path) -> list[Outcome]:
    """Check the requirements, print a line for each, write the JUnit report (if asked), then raise a
    RequirementError (exit status 1) naming every failed requirement; call it after the summary is written
    (nothing is lost)."""
    outcomes = check(summary, requirements)
    if outcomes:
        print(f"\nrequirements ({len(outcomes)}):", flush=True)
    for outcome in outcomes:
        print(outcome.line(), flush=True)
    if junit is not None:
        write_junit(Path(junit), summary, outcomes)
        print(f"JUnit report: {junit}", flush=True)
    failed = [o for o in outcomes if not o.passed]
    if failed:
        raise RequirementError(
            f"{len(failed)} of {len(outcomes)} requirement(s) not met: "
            + "; ".join(f"{o.requirement} (measured {o.measured()})" for o in failed)
            + f"; the report is in {out / 'summary.json'} and {out / 'table.md'}"
        )
    return outcomes
