"""`onevla eval --protocol`: the caps each task runs to, what config.json, summary.json and the tables record,
and the rerun check (docs/protocols.md)."""

import json

import pytest

from onevla.errors import ConfigError
from onevla.eval.evaluate import EvalConfig, evaluate
from onevla.eval.report import markdown_tables
from onevla.sim import contracts as C

SPOON = "OneVLA/WidowX-PutSpoonOnTowel-v0"
CARROT = "OneVLA/WidowX-PutCarrotOnPlate-v0"
STACK = "OneVLA/WidowX-StackGreenOnYellow-v0"
EGGPLANT = "OneVLA/WidowX-PutEggplantInBasket-v0"
SIMPLER_TITLE = "protocol simpler: caps 60/120, SimplerEnv grasp test, centre-of-mass reference"


def _config(tmp_path, **kw) -> EvalConfig:
    base = dict(policy=("random",), tasks=(CARROT,), episodes=1, image_size=56, out=str(tmp_path / "ev"))
    return EvalConfig(**{**base, **kw})


def test_caps_by_protocol_and_task_and_an_explicit_max_steps_overrides_them(tmp_path):
    onevla = _config(tmp_path, tasks=())
    assert onevla.protocol == C.PROTOCOL_ONEVLA  # the default
    assert onevla.max_steps == 120 and set(onevla.max_steps_by_task().values()) == {120}
    simpler = _config(tmp_path, tasks=(), protocol=C.PROTOCOL_SIMPLER)
    assert simpler.max_steps_by_task() == {SPOON: 60, CARROT: 60, STACK: 60, EGGPLANT: 120}
    assert simpler.max_steps is None  # the caps differ by task
    assert _config(tmp_path, tasks=(SPOON,), protocol=C.PROTOCOL_SIMPLER).max_steps == 60
    override = _config(tmp_path, tasks=(), protocol=C.PROTOCOL_SIMPLER, max_steps=7)
    assert override.max_steps == 7 and set(override.max_steps_by_task().values()) == {7}


def test_simpler_eval_runs_each_task_to_its_cap_and_records_the_protocol(tmp_path):
    config = _config(tmp_path, tasks=(SPOON, EGGPLANT), protocol=C.PROTOCOL_SIMPLER)
    summary = evaluate(config)
    out = tmp_path / "ev"
    steps = {
        r["env_id"]: r["steps"] for r in map(json.loads, (out / "episodes.jsonl").read_text().splitlines())
    }
    assert steps == {SPOON: 60, EGGPLANT: 120}  # random actions never end an episode early
    recorded = json.loads((out / "config.json").read_text())
    assert recorded["protocol"] == C.PROTOCOL_SIMPLER and recorded["max_steps"] is None
    assert recorded["max_steps_by_task"] == {SPOON: 60, EGGPLANT: 120}
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["protocol"] == summary["protocol"] == C.PROTOCOL_SIMPLER
    assert on_disk["max_steps_by_task"] == {SPOON: 60, EGGPLANT: 120}
    table = (out / "table.md").read_text()
    titles = [line for line in table.splitlines() if line.startswith("**")]
    assert len(titles) == 4 and all(SIMPLER_TITLE in t for t in titles), titles


def test_default_eval_tables_and_summary_name_the_onevla_protocol(tmp_path):
    summary = evaluate(_config(tmp_path, max_steps=2))
    assert summary["protocol"] == C.PROTOCOL_ONEVLA and summary["max_steps_by_task"] == {CARROT: 2}
    titles = [
        line for line in (tmp_path / "ev" / "table.md").read_text().splitlines() if line.startswith("**")
    ]
    rules = "grasp = both fingers touching, body-origin reference"
    expected = f"(bridge, benchmark split, protocol onevla: cap 2, {rules})"
    assert titles and all(t.endswith(expected) for t in titles), titles


def test_rerun_under_another_protocol_into_the_same_directory_is_refused(tmp_path):
    evaluate(_config(tmp_path, max_steps=2))
    with pytest.raises(ConfigError, match="protocol='onevla'"):
        evaluate(_config(tmp_path, max_steps=2, protocol=C.PROTOCOL_SIMPLER))
    # A directory written before protocols: its episodes ran as onevla, under one cap for every task.
    path = tmp_path / "ev" / "config.json"
    old = json.loads(path.read_text())
    del old["protocol"], old["max_steps_by_task"]
    path.write_text(json.dumps(old))
    with pytest.raises(ConfigError, match="protocol='onevla'"):
        evaluate(_config(tmp_path, max_steps=2, protocol=C.PROTOCOL_SIMPLER))
    path.write_text(json.dumps(old))
    with pytest.raises(ConfigError, match="max_steps=2"):
        evaluate(_config(tmp_path, max_steps=3))
    path.write_text(json.dumps(old))
    assert evaluate(_config(tmp_path, max_steps=2, episodes=2))["tasks"][CARROT]["episodes"] == 2  # resumes


def test_navigation_suites_take_only_vln_ce(tmp_path):
    config = _config(tmp_path, suite="r2r", tasks=())
    assert config.protocol == C.PROTOCOL_VLN_CE and config.max_steps == C.NAV_MAX_STEPS
    with pytest.raises(ConfigError, match=r"'simpler' is not one of suite 'r2r''s: vln-ce .*suite bridge"):
        _config(tmp_path, suite="r2r", tasks=(), protocol=C.PROTOCOL_SIMPLER)
    with pytest.raises(ConfigError, match="protocol"):
        _config(tmp_path, protocol="maniskill")


def test_navigation_table_title_names_its_protocol():
    env_id = "OneVLA/Nav-R2R-v0"
    task = {"episodes": 1, "tl": 1.0, "ne": 0.5, "oracle_success_rate": 1.0, "success_rate": 1.0, "spl": 0.9,
            "ndtw": 0.8, "sdtw": 0.8}  # fmt: skip
    summary = {"suite": "r2r", "split": "val_unseen", "protocol": C.PROTOCOL_VLN_CE, "task_type": C.TASK_NAVI,
               "max_steps_by_task": {env_id: 500},
               "policies": {"expert": {"tasks": {env_id: task}}}}  # fmt: skip
    title = markdown_tables(summary).splitlines()[0]
    assert title == "**Navigation** (r2r, val_unseen split, protocol vln-ce: cap 500, VLN-CE's success rule)"
