"""The command line's answer to a user's mistake: one line on stderr naming it, exit 2, no traceback."""

import pytest

from onevla.tools.cli import main


def test_a_project_error_inside_a_verb_is_one_line_with_exit_status_2(tmp_path, capsys):
    with pytest.raises(SystemExit) as caught:
        main(["eval", "--policy", f"checkpoint:{tmp_path / 'nope'}", "--out", str(tmp_path / "ev")])
    assert caught.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("onevla eval: error: no checkpoint at") and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
