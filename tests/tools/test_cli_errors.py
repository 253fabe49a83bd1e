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


@pytest.mark.parametrize("how", ["flag", "variable"])
def test_debug_shows_the_traceback_and_keeps_the_line_and_exit_status(tmp_path, capsys, monkeypatch, how):
    argv = ["eval", "--policy", f"checkpoint:{tmp_path / 'nope'}", "--out", str(tmp_path / "ev")]
    if how == "flag":
        argv.append("--debug")
    else:
        monkeypatch.setenv("ONEVLA_DEBUG", "1")
    with pytest.raises(SystemExit) as caught:
        main(argv)
    assert caught.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("Traceback") and "resolve_checkpoint" in err
    assert err.strip().splitlines()[-1].startswith("onevla eval: error: no checkpoint at")


def test_a_verb_that_needs_the_model_extra_names_it_when_torch_is_missing(tmp_path, capsys, monkeypatch):
    """As after `pip install onevla-sim` without `[model]`: the verb's import of torch fails."""
    import onevla.train.trainer as trainer

    def without_torch(config):
        raise ModuleNotFoundError("No module named 'torch'", name="torch")

    monkeypatch.setattr(trainer, "train_main", without_torch)
    with pytest.raises(SystemExit) as caught:
        main(["train", "--data", str(tmp_path), "--out", str(tmp_path / "run")])
    assert caught.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("onevla train: error: torch is not installed")
    assert "pip install -e '.[model]'" in err and "Traceback" not in err
