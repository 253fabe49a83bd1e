"""A reduced `onevla demo`: every phase runs on both worlds, each table has the four rows; a rerun resumes."""

import json

import pytest

from onevla.errors import ConfigError
from onevla.tools.demo import DemoConfig, demo


def test_reduced_demo_records_trains_evaluates_and_resumes(tmp_path, capsys):
    config = DemoConfig(out=str(tmp_path / "demo"), episodes=1, nav_episodes=1, steps=3, eval_episodes=1,
                        baseline_episodes=1, max_steps=6, workers=1)  # fmt: skip
    summaries = demo(config)
    run = tmp_path / "demo" / "train"
    assert list(summaries) == ["bridge", "r2r", "rxr"]  # one checkpoint, evaluated on both worlds
    for summary in summaries.values():
        assert set(summary["policies"]) == {f"checkpoint:{run}", f"blind:{run}", "expert", "random"}
        assert all(t["episodes"] == 1 for p in summary["policies"].values() for t in p["tasks"].values())
    trained = json.loads((run / "train_config.json").read_text())
    assert trained["tasks"] == "both" and len(trained["data"]) == 3
    record = json.loads((tmp_path / "demo" / "demo.json").read_text())
    assert {"generate_s", "train_s", "eval_s", "eval_bridge_s", "eval_r2r_s", "eval_rxr_s"} <= set(record)
    table = (tmp_path / "demo" / "eval" / "table.md").read_text()
    assert "checkpoint:" in table and "protocol simpler" in table  # the demo's default protocol
    nav_table = (tmp_path / "demo" / "eval-r2r" / "table.md").read_text()
    assert "**Navigation** (r2r, val_unseen split" in nav_table
    capsys.readouterr()
    demo(config)  # everything is done: nothing is recorded, trained or rolled out again
    out = capsys.readouterr().out
    assert "[1/" not in out  # no episode ran


def test_demo_config_refuses_counts_that_are_not_positive_and_unknown_protocols():
    for name in ("steps", "denoise_steps", "execute", "workers", "max_steps"):
        with pytest.raises(ConfigError, match=f"{name} must be positive"):
            DemoConfig(**{name: 0})
    with pytest.raises(ConfigError, match="protocol must be one of onevla, simpler; got 'simplerenv'"):
        DemoConfig(protocol="simplerenv")
    with pytest.raises(ConfigError, match="suite must be one of bridge, nav, both; got 'navigation'"):
        DemoConfig(suite="navigation")
