"""`onevla eval --suite r2r|rxr`: the same report format, with VLN-CE's metrics per episode and aggregated."""

import json

from onevla.eval.evaluate import EvalConfig, evaluate
from onevla.sim import contracts as C


def test_navigation_eval_writes_metrics_per_episode_and_aggregated(tmp_path):
    config = EvalConfig(
        policy=("expert", "random"), suite="rxr", episodes=2, image_size=56, out=str(tmp_path)
    )
    assert config.split == "val_unseen" and config.max_steps == C.NAV_MAX_STEPS  # the suite's defaults
    summary = evaluate(config)
    lines = [json.loads(x) for x in (tmp_path / "episodes.jsonl").read_text().splitlines()]
    assert len(lines) == 4
    for r in lines:
        for key in (C.INFO_SUCCESS, C.INFO_ORACLE_SUCCESS, *C.NAV_METRIC_KEYS):
            assert key in r
    expert = summary["policies"]["expert"]["tasks"]["OneVLA/Nav-RxR-v0"]
    assert expert["success_rate"] == 1.0 and expert["spl"] > 0.8
    assert {"tl", "ne", "oracle_success_rate", "ndtw", "sdtw", "success_ci95"} <= set(expert)
    assert expert["stopped_early_rate"] == 0.0 and expert["never_stopped_rate"] == 0.0  # stops at the goal
    random = summary["policies"]["random"]["tasks"]["OneVLA/Nav-RxR-v0"]
    assert random["success_rate"] < 1.0
    assert random["stopped_early_rate"] + random["never_stopped_rate"] + random["success_rate"] == 1.0
    table = (tmp_path / "table.md").read_text()
    header = "| Policy | Env | TL | NE | OSR | SR | SPL | nDTW | SDTW | Early stop | No stop | Coll./ep | n |"
    assert header in table
    assert "| expert | RxR | " in table and "100.0 [34-100]" in table  # SR of 2 episodes, its interval
    rules = "cap 500, VLN-CE's success rule; TURN 15 deg, FORWARD 0.25 m, success radius 1 m, no early stop"
    assert rules in table
    assert json.loads((tmp_path / "config.json").read_text())["split"] == "val_unseen"
    assert evaluate(config)["policies"] == summary["policies"]  # a rerun skips finished episodes
