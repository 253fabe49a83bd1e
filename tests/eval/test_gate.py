"""Evaluation as a CI gate: requirement syntax, checks against summaries, the JUnit report, and the exit
status of `onevla eval --require ... --junit ...`."""

import json
import xml.etree.ElementTree as ET

import pytest

from onevla.errors import ConfigError, EvalError
from onevla.eval.evaluate import EvalConfig
from onevla.eval.gate import (
    AVERAGE,
    Requirement,
    check,
    gate,
    parse_requirement,
    parse_requirements,
    write_junit,
)
from onevla.eval.report import wilson_interval
from onevla.sim.registry import SUITES
from onevla.tools.cli import main

CARROT = "OneVLA/WidowX-PutCarrotOnPlate-v0"
SPOON = "OneVLA/WidowX-PutSpoonOnTowel-v0"
BRIDGE = SUITES["bridge"]
BRIDGE_IDS = list(BRIDGE.env_ids)
POLICIES = ("expert", "random")


def _parse(text: str, policies=POLICIES, suite=BRIDGE, env_ids=None) -> Requirement:
    return parse_requirement(text, policies, suite, BRIDGE_IDS if env_ids is None else env_ids)


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("PutCarrotOnPlate.success_rate>=0.9", ("expert", CARROT, "success_rate", ">=", 0.9)),
        ("random@average.success_rate <= 0.1", ("random", AVERAGE, "success_rate", "<=", 0.1)),
        (f"{CARROT}.closest_approach<0.02", ("expert", CARROT, "closest_approach", "<", 0.02)),
        (" expert@PutSpoonOnTowel.episodes == 2 ", ("expert", SPOON, "episodes", "==", 2.0)),
        ("random@PutCarrotOnPlate.grasp_rate>0", ("random", CARROT, "grasp_rate", ">", 0.0)),
    ],
)
def test_valid_requirements_parse_to_policy_env_id_metric_and_threshold(text, expected):
    r = _parse(text)
    assert (r.policy, r.task, r.metric, r.op, r.threshold) == expected


def test_a_checkpoint_name_with_dots_and_slashes_is_a_policy_prefix():
    name = "checkpoint:runs/x.v2/step-10"
    r = _parse(f"{name}@PutCarrotOnPlate.success_rate>=0.5", policies=("expert", name))
    assert (r.policy, r.task) == (name, CARROT)
    assert str(r) == f"{name}@PutCarrotOnPlate.success_rate >= 0.5"


def test_navigation_metrics_parse_on_a_navigation_suite():
    r2r = SUITES["r2r"]
    r = parse_requirement("R2R.spl>=0.8", ("expert",), r2r, list(r2r.env_ids))
    assert (r.task, r.metric) == ("OneVLA/Nav-R2R-v0", "spl")
    assert parse_requirement("average.ne<=1.5", ("expert",), r2r, list(r2r.env_ids)).metric == "ne"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("PutCarrotOnPlate.success_rate", "has no comparison; the form is [POLICY@]TASK.METRIC OP NUMBER"),
        ("PutCarrotOnPlate.success_rate=>0.9", "unknown comparison '=>'; valid: >= <= > < =="),
        ("PutCarrotOnPlate.success_rate=0.9", "unknown comparison '='"),
        ("PutCarrotOnPlate.success_rate>=high", "the threshold 'high' is not a number"),
        ("PutCarrotOnPlate.success_rate>=nan", "must be a finite number"),
        (
            "greedy@PutCarrotOnPlate.success_rate>=0.9",
            "policy 'greedy' is not evaluated in this run; valid: expert",
        ),
        ("@PutCarrotOnPlate.success_rate>=0.9", "names no policy before '@'"),
        ("success_rate>=0.9", "needs TASK.METRIC"),
        (
            "PutCarrotOnTable.success_rate>=0.9",
            "task 'PutCarrotOnTable' is not in suite 'bridge'; valid: average",
        ),
        ("PutCarrotOnPlate.spl>=0.9", "unknown metric 'spl' of PutCarrotOnPlate; valid: closest_approach"),
        ("average.episodes>=2", "unknown metric 'episodes' of average"),
        (
            "PutCarrotOnPlate.success_rate>=90",
            "a fraction in [0, 1], not a percentage; got 90 (did you mean 0.9?)",
        ),
    ],
)
def test_a_bad_requirement_is_a_config_error_saying_what_is_valid(text, message):
    with pytest.raises(ConfigError, match="require") as caught:
        _parse(text)
    assert message in str(caught.value)


def test_a_task_outside_the_run_is_refused_when_the_config_is_built(tmp_path):
    with pytest.raises(ConfigError, match="'PutSpoonOnTowel' is not among this run's tasks"):
        EvalConfig(tasks=(CARROT,), require=("PutSpoonOnTowel.success_rate>=1",), out=str(tmp_path / "ev"))
    with pytest.raises(ConfigError, match="policy 'random' is not evaluated"):
        EvalConfig(tasks=(CARROT,), require=("random@average.success_rate<=0.1",), out=str(tmp_path / "ev"))
    with pytest.raises(ConfigError, match="junit must be a file"):
        EvalConfig(tasks=(CARROT,), junit=str(tmp_path), out=str(tmp_path / "ev"))
    config = EvalConfig(tasks=(CARROT,), require="PutCarrotOnPlate.success_rate>=1", out=str(tmp_path / "ev"))
    assert config.require == ("PutCarrotOnPlate.success_rate>=1",)  # a bare string from Python is one


def _task(successes: int, n: int, **metrics) -> dict:
    """A task's summary as report.summarize_task writes it (the keys the gate reads)."""
    rate = successes / n
    return {"episodes": n, "success_rate": rate, "success_ci95": list(wilson_interval(successes, n)),
            "grasp_rate": rate, "closest_approach": 0.01, "failure_reasons": {}, **metrics}  # fmt: skip


def _summary(tasks_by_policy: dict[str, dict[str, dict]]) -> dict:
    policies = {}
    for name, tasks in tasks_by_policy.items():
        keys = ("success_rate", "grasp_rate", "closest_approach")
        average = {}
        for k in keys:
            values = [t[k] for t in tasks.values() if t[k] is not None]
            average[k] = sum(values) / len(values) if values else None
        policies[name] = {"tasks": tasks, "average": average}
    first = next(iter(policies.values()))
    return {"tasks": first["tasks"], "policies": policies, "suite": "bridge", "wall_time_s": 12.5}


SUMMARY = _summary({
    "expert": {CARROT: _task(4, 4), SPOON: _task(3, 4)},
    "random": {CARROT: _task(0, 4), SPOON: _task(0, 4, closest_approach=None)},
})  # fmt: skip


def _outcomes(*texts: str, summary=SUMMARY):
    return check(summary, parse_requirements(texts, POLICIES, BRIDGE, [CARROT, SPOON]))


def test_requirements_pass_and_fail_on_the_measured_value_with_its_interval():
    ok, low = _outcomes("PutCarrotOnPlate.success_rate>=0.9", "PutSpoonOnTowel.success_rate>=0.9")
    assert ok.passed and ok.value == 1.0 and ok.episodes == 4
    assert ok.interval == pytest.approx(wilson_interval(4, 4))
    assert not low.passed and low.value == 0.75
    assert low.line() == (
        "FAIL  expert@PutSpoonOnTowel.success_rate >= 0.9: 0.750 (95 % interval 0.301-0.954, n=4)"
    )


def test_the_policy_prefix_picks_that_policy_and_the_default_is_the_first():
    (first,) = _outcomes("PutCarrotOnPlate.success_rate<=0.1")
    (baseline,) = _outcomes("random@PutCarrotOnPlate.success_rate<=0.1")
    assert (first.passed, first.value) == (False, 1.0)
    assert (baseline.passed, baseline.value) == (True, 0.0)


def test_the_average_is_the_task_mean_with_a_pooled_interval():
    (avg,) = _outcomes("average.success_rate>=0.875")
    assert avg.passed and avg.value == 0.875 and avg.episodes == 8
    assert avg.interval == pytest.approx(wilson_interval(7, 8))


def test_rounding_does_not_fail_a_threshold_met_exactly():
    summary = _summary({"expert": {CARROT: _task(1, 10), SPOON: _task(2, 10)}})
    assert summary["policies"]["expert"]["average"]["success_rate"] != 0.15  # 0.15000000000000002
    assert all(o.passed for o in _outcomes("average.success_rate<=0.15", "average.success_rate==0.15",
                                           summary=summary))  # fmt: skip


def test_a_metric_without_a_value_fails_saying_it_was_not_measured():
    none, absent = _outcomes(
        "random@PutSpoonOnTowel.closest_approach<=0.1", "PutCarrotOnPlate.released_success_rate>=0.5"
    )
    assert not none.passed and none.value is None and "not measured" in none.line()
    assert not absent.passed and "the summary has no 'released_success_rate'" in absent.line()


def test_the_gate_prints_every_requirement_and_raises_naming_the_failed_ones(tmp_path, capsys):
    requirements = parse_requirements(
        ("PutCarrotOnPlate.success_rate>=0.9", "PutSpoonOnTowel.success_rate>=0.9"),
        POLICIES,
        BRIDGE,
        BRIDGE_IDS,
    )
    with pytest.raises(EvalError) as caught:
        gate(SUMMARY, requirements, None, tmp_path)
    message = str(caught.value)
    assert message.startswith("1 of 2 requirement(s) not met: expert@PutSpoonOnTowel.success_rate >= 0.9")
    assert "PutCarrotOnPlate" not in message and str(tmp_path / "summary.json") in message
    printed = capsys.readouterr().out
    assert "PASS  expert@PutCarrotOnPlate" in printed and "FAIL  expert@PutSpoonOnTowel" in printed
    assert gate(SUMMARY, requirements[:1], None, tmp_path)[0].passed  # all met: no error


def _cases(path) -> list[ET.Element]:
    return ET.parse(path).getroot().findall("./testsuite/testcase")


def test_junit_has_a_case_per_policy_and_task_and_a_failure_where_a_requirement_failed(tmp_path):
    path = tmp_path / "reports" / "junit.xml"
    outcomes = _outcomes("PutSpoonOnTowel.success_rate>=0.9", "random@PutCarrotOnPlate.success_rate<=0.1")
    write_junit(path, SUMMARY, outcomes)
    root = ET.parse(path).getroot()
    assert root.tag == "testsuites" and root.get("tests") == "4" and root.get("failures") == "1"
    assert root.get("time") == "12.5"
    assert [s.get("name") for s in root.findall("testsuite")] == list(POLICIES)
    cases = {(c.get("classname"), c.get("name")): c for c in _cases(path)}
    assert set(cases) == {(p, e) for p in POLICIES for e in (CARROT, SPOON)}
    failed = [key for key, c in cases.items() if c.find("failure") is not None]
    assert failed == [("expert", SPOON)]
    failure = cases["expert", SPOON].find("failure")
    assert "expert@PutSpoonOnTowel.success_rate >= 0.9: 0.750" in failure.get("message")
    props = {p.get("name"): p.get("value") for p in cases["expert", SPOON].iter("property")}
    assert float(props["success_rate"]) == 0.75 and props["episodes"] == "4"
    out = cases["random", CARROT].find("system-out").text
    assert (
        out.startswith("PASS  random@PutCarrotOnPlate") and json.loads(out.split("\n", 1)[1])["episodes"] == 4
    )
    assert list(tmp_path.joinpath("reports").iterdir()) == [path]  # no temporary file left


def test_junit_adds_an_average_case_for_a_policy_with_a_requirement_on_its_average(tmp_path):
    write_junit(tmp_path / "j.xml", SUMMARY, _outcomes("random@average.success_rate>=0.5"))
    cases = _cases(tmp_path / "j.xml")
    assert len(cases) == 5
    (average,) = [c for c in cases if c.get("name") == AVERAGE]
    assert average.get("classname") == "random" and average.find("failure") is not None


def test_cli_exits_normally_when_requirements_hold_and_with_1_when_one_fails_keeping_its_report(
    tmp_path, capsys
):
    out, junit = tmp_path / "ev", tmp_path / "junit.xml"
    base = ["eval", "--policy", "expert", "--tasks", "PutCarrotOnPlate", "--episodes", "1", "--out", str(out),
            "--junit", str(junit), "--require"]  # fmt: skip
    main([*base, "PutCarrotOnPlate.success_rate>=0.9", "average.closest_approach<=0.02"])
    assert "PASS  expert@PutCarrotOnPlate.success_rate >= 0.9" in capsys.readouterr().out
    assert [(c.get("name"), c.find("failure")) for c in _cases(junit)] == [(CARROT, None), (AVERAGE, None)]
    junit.unlink()
    with pytest.raises(SystemExit) as caught:  # the same directory: the finished episode is reused
        main([*base, "PutCarrotOnPlate.success_rate<0.5"])
    assert caught.value.code == 1  # not 2: the run worked, the model missed
    err = capsys.readouterr().err
    assert err.startswith("onevla eval: error: 1 of 1 requirement(s) not met: expert@PutCarrotOnPlate")
    assert json.loads((out / "summary.json").read_text())["tasks"][CARROT]["success_rate"] == 1.0
    assert (out / "table.md").exists()
    assert [c.find("failure") is not None for c in _cases(junit)] == [True]


def test_a_run_that_fails_before_its_gate_leaves_no_earlier_junit_report(tmp_path, capsys):
    junit = tmp_path / "junit.xml"
    junit.write_text("<testsuites/>")  # a previous run's
    with pytest.raises(SystemExit) as caught:
        main(["eval", "--policy", f"checkpoint:{tmp_path / 'nope'}", "--out", str(tmp_path / "ev"),
              "--junit", str(junit)])  # fmt: skip
    assert caught.value.code == 2 and "no checkpoint at" in capsys.readouterr().err
    assert not junit.exists()
