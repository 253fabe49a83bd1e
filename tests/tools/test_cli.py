"""The `onevla` command line: verbs parse into their configs and run; bad values fail at parse time."""

import json

import pytest

from onevla.tools.cli import main


def test_eval_verb_writes_its_report(tmp_path):
    out = tmp_path / "ev"
    main(["eval", "--policy", "random", "--tasks", "PutCarrotOnPlate", "--episodes", "1", "--max-steps", "2",
          "--out", str(out)])  # fmt: skip
    summary = json.loads((out / "summary.json").read_text())
    assert summary["tasks"]["OneVLA/WidowX-PutCarrotOnPlate-v0"]["episodes"] == 1
    assert json.loads((out / "config.json").read_text())["max_steps"] == 2


@pytest.mark.parametrize(
    "argv",
    [["eval", "--policy", "nonsense"], ["eval", "--split", "test"], ["eval", "--episodes", "-1"], ["fly"]],
)
def test_bad_arguments_exit_with_an_error_before_running(argv, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main([*argv, "--out", str(tmp_path / "never")] if argv[0] == "eval" else argv)
    assert exc.value.code != 0
    assert not (tmp_path / "never").exists()
