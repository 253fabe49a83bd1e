"""The eval report: schema, resumability, baselines, NaN actions, reproducibility."""

import dataclasses
import json

import numpy as np
import pytest

from onevla.errors import ConfigError, EvalError, OneVLAError
from onevla.eval.evaluate import EvalConfig, evaluate
from onevla.eval.policies import make_policy
from onevla.eval.policy_config import PolicyConfig
from onevla.eval.report import EpisodeLog, paired_sign_test, wilson_interval
from onevla.eval.rollout import run_episode
from onevla.sim import contracts as C

TASK = "OneVLA/WidowX-PutCarrotOnPlate-v0"


def _config(tmp_path, **kw) -> EvalConfig:
    base = dict(policy=("expert", "random"), tasks=(TASK,), episodes=2, out=str(tmp_path / "ev"))
    return EvalConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def carrot_env():
    from onevla.sim.registry import make

    env = make(TASK, split="benchmark", cameras=(C.CAM_THIRD_PERSON,))
    yield env
    env.close()


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    summary = evaluate(EvalConfig(policy=("expert", "random"), tasks=(TASK,), episodes=2, out=str(out)))
    return out, summary


def test_report_writes_episodes_summary_and_table(report):
    out, summary = report
    lines = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    assert len(lines) == 4
    assert {"policy", "env_id", "seed", "success", "steps", "failure_reason", "grasped_ever"} <= set(lines[0])
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk == json.loads(json.dumps(summary))
    task = on_disk["tasks"][TASK]
    assert {"success_rate", "episodes", "grasp_rate", "released_success_rate", "success_ci95"} <= set(task)
    assert task["episodes"] == 2
    assert set(on_disk["policies"]) == {"expert", "random"}
    table = (out / "table.md").read_text()
    assert "| expert |" in table and "| random |" in table and "PutCarrotOnPlate" in table
    assert json.loads((out / "config.json").read_text())["policy"] == ["expert", "random"]


def test_expert_row_beats_random_row(report):
    out, summary = report
    assert summary["policies"]["expert"]["tasks"][TASK]["success_rate"] == 1.0
    assert summary["policies"]["random"]["tasks"][TASK]["success_rate"] == 0.0
    expert, random = (summary["policies"][p]["tasks"][TASK]["closest_approach"] for p in ("expert", "random"))
    assert expert < 0.02 < random  # [m] the expert's gripper reaches the carrot, random actions do not
    assert "Closest approach" in (out / "table.md").read_text()


def test_rerun_skips_finished_episodes_and_counts_each_once(tmp_path):
    config = _config(tmp_path, policy=("random",), max_steps=3)
    evaluate(config)
    log_path = tmp_path / "ev" / "episodes.jsonl"
    before = log_path.read_text()
    summary = evaluate(config)
    assert log_path.read_text() == before
    assert summary["tasks"][TASK]["episodes"] == 2


def test_killed_eval_keeps_finished_episodes_and_reruns_the_partial_one(tmp_path):
    config = _config(tmp_path, policy=("random",), max_steps=3)
    evaluate(config)
    log_path = tmp_path / "ev" / "episodes.jsonl"
    first, second = log_path.read_text().splitlines()
    log_path.write_text(first + "\n" + second[: len(second) // 2])  # killed while writing the second line
    summary = evaluate(config)
    lines = [json.loads(x) for x in log_path.read_text().splitlines()]
    assert [x["seed"] for x in lines] == [0, 1]
    assert lines[0] == json.loads(first)
    assert summary["tasks"][TASK]["episodes"] == 2


def test_same_seeds_give_identical_success_vectors(tmp_path):
    a = evaluate(_config(tmp_path / "a", policy=("expert",), split="train", episodes=2))
    b = evaluate(_config(tmp_path / "b", policy=("expert",), split="train", episodes=2))
    assert a["tasks"][TASK]["seeds"] == b["tasks"][TASK]["seeds"]
    la = [json.loads(x) for x in (tmp_path / "a" / "ev" / "episodes.jsonl").read_text().splitlines()]
    lb = [json.loads(x) for x in (tmp_path / "b" / "ev" / "episodes.jsonl").read_text().splitlines()]
    assert [x["success"] for x in la] == [x["success"] for x in lb]
    assert la == lb


class _NaNPolicy:
    name = "nan"

    def reset(self, env, seed):
        pass

    def act(self, obs):
        a = np.zeros(C.ACTION_DIM, dtype=np.float32)
        a[C.MANI_POS_SLICE.start] = np.nan
        return a


def test_nan_action_fails_the_episode_without_stepping(carrot_env):
    result = run_episode(carrot_env, _NaNPolicy(), seed=0)
    assert result["failure_reason"] == "nan_action"
    assert not result["success"]
    assert result["steps"] == 0
    assert carrot_env.unwrapped.data.time == 0.0  # the simulator was never stepped


def test_unknown_policy_suite_or_task_is_a_clear_error(tmp_path):
    with pytest.raises(ConfigError, match="valid policies: expert, random"):
        make_policy("nonsense")
    with pytest.raises(ConfigError, match="valid policies"):
        _config(tmp_path, policy=("nonsense",))
    with pytest.raises(ConfigError, match="valid suites"):
        _config(tmp_path, suite="nope")
    with pytest.raises(ConfigError, match="PutCarrotOnPlate"):
        _config(tmp_path, tasks=("FoldTheLaundry",))
    with pytest.raises(ConfigError, match="episodes"):
        _config(tmp_path, episodes=0)


def test_wilson_interval_brackets_the_rate():
    lo, hi = wilson_interval(24, 24)
    assert 0.85 < lo < 1.0 and hi == 1.0
    lo, hi = wilson_interval(12, 24)
    assert lo < 0.5 < hi
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_the_paired_sign_test_counts_only_configurations_where_the_two_differ():
    def results(successes, env_id="e"):
        return [{"env_id": env_id, "seed": i, C.INFO_SUCCESS: bool(x)} for i, x in enumerate(successes)]

    # 12 won, 3 lost, and 9 both-failed and 4 both-succeeded pairs that do not count
    reference, other = (
        results([0] * 12 + [1] * 3 + [0] * 9 + [1] * 4),
        results([1] * 12 + [0] * 3 + [0] * 9 + [1] * 4),
    )
    test = paired_sign_test(reference, other)
    assert (test["won"], test["lost"], test["pairs"]) == (12, 3, 28)
    assert test["p"] == pytest.approx(2 * (1 + 15 + 105 + 455) / 2**15)  # binomial(15, 1/2) tail, both sides
    assert paired_sign_test(other, reference)["p"] == test["p"]  # symmetric
    assert paired_sign_test(reference, results([1] * 5, env_id="other"))["pairs"] == 0  # no common episode
    assert paired_sign_test(reference, reference)["p"] == 1.0


def test_episode_log_ignores_a_truncated_line(tmp_path):
    path = tmp_path / "episodes.jsonl"
    path.write_text('{"policy": "expert", "env_id": "x", "seed": 0, "failure_reason": null}\n{"policy": "exp')
    log = EpisodeLog(path)
    assert set(log.finished()) == {("expert", "x", 0)}
    assert path.read_text().endswith("}\n")


def test_rerun_with_other_episode_settings_into_the_same_directory_is_refused(tmp_path):
    evaluate(_config(tmp_path, policy=("random",), episodes=1, max_steps=2))
    with pytest.raises(ConfigError, match="max_steps=2"):
        evaluate(_config(tmp_path, policy=("random",), episodes=1, max_steps=7))
    with pytest.raises(ConfigError, match="split='benchmark'"):
        evaluate(_config(tmp_path, policy=("random",), episodes=1, max_steps=2, split="train"))
    more = evaluate(_config(tmp_path, policy=("random",), episodes=2, max_steps=2))  # more episodes: resumes
    assert more["tasks"][TASK]["episodes"] == 2


def test_env_fields_are_validated_when_the_config_is_built(tmp_path):
    with pytest.raises(ConfigError, match="multiple of 28"):
        _config(tmp_path, image_size=100)
    with pytest.raises(ConfigError, match="max_steps"):
        _config(tmp_path, max_steps=0)
    assert not (tmp_path / "ev").exists()


def test_media_option_writes_a_page_for_the_first_episodes(tmp_path):
    from onevla.sim.viewer.scene import decode_commands

    evaluate(_config(tmp_path, policy=("random",), episodes=2, max_steps=3, media=1))
    pages = sorted((tmp_path / "ev" / "media").rglob("*.html"))
    assert [p.relative_to(tmp_path / "ev" / "media").as_posix() for p in pages] == [
        "random/PutCarrotOnPlate-seed0.html"
    ]
    commands = decode_commands(pages[0].read_text())
    assert any(c.get("type") == "set_animation" for c in commands)


def _episodes(out) -> dict:
    """Per-episode results keyed by (policy, env_id, seed), without wall-clock-free keys removed."""
    rows = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    return {(r["policy"], r["env_id"], r["seed"]): r for r in rows}


def test_results_do_not_depend_on_the_worker_count(tmp_path):
    tasks = (TASK, "OneVLA/WidowX-PutSpoonOnTowel-v0")
    one = _config(tmp_path / "one", policy=("random",), tasks=tasks, episodes=2, max_steps=8, image_size=56)
    two = dataclasses.replace(one, workers=2, out=str(tmp_path / "two" / "ev"))
    evaluate(one)
    evaluate(two)
    assert _episodes(tmp_path / "one" / "ev") == _episodes(tmp_path / "two" / "ev")


class _CrashOnSeedOne:
    name = "crashy"
    crash = True  # the bug; a test "fixes" it by setting this False

    def reset(self, env, seed):
        self.seed = seed

    def act(self, obs):
        if self.seed == 1 and _CrashOnSeedOne.crash:
            raise RuntimeError("policy bug on seed 1")
        return np.zeros(C.ACTION_DIM, dtype=np.float32)


def test_a_crashed_episode_fails_the_run_is_never_counted_and_is_retried(tmp_path, monkeypatch):
    from onevla.eval import policies

    monkeypatch.setitem(policies.POLICIES, "crashy", _CrashOnSeedOne)
    monkeypatch.setattr(_CrashOnSeedOne, "crash", True)
    config = _config(tmp_path, policy=("crashy",), episodes=3, max_steps=4, image_size=56)
    with pytest.raises(
        EvalError, match=r"1 episode\(s\) crashed .* seed 1: RuntimeError: policy bug on seed 1"
    ):
        evaluate(config)
    out = tmp_path / "ev"
    assert not (out / "summary.json").exists() and not (out / "table.md").exists()
    rows = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    crashed = [r for r in rows if r["failure_reason"] == C.FAIL_CRASHED]
    assert [r["seed"] for r in crashed] == [1] and "policy bug on seed 1" in crashed[0]["traceback"]
    assert set(EpisodeLog(out / "episodes.jsonl").finished()) == {("crashy", TASK, 0), ("crashy", TASK, 2)}
    with pytest.raises(EvalError, match="crashed"):  # the same bug again: an error again, not a 0 % result
        evaluate(config)
    monkeypatch.setattr(_CrashOnSeedOne, "crash", False)  # the cause fixed: the rerun retries seed 1 only
    summary = evaluate(config)
    rows = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    assert [r["seed"] for r in rows if r["failure_reason"] != C.FAIL_CRASHED] == [0, 2, 1]
    assert summary["tasks"][TASK]["episodes"] == 3
    assert summary["tasks"][TASK]["failure_reasons"] == {C.FAIL_NOT_ON_TARGET: 3}


def test_episode_log_counts_a_key_written_twice_once(tmp_path):
    path = tmp_path / "episodes.jsonl"
    row = {"policy": "random", "env_id": "x", "failure_reason": None}
    path.write_text(
        "".join(json.dumps({**row, "seed": s, "steps": i}) + "\n" for i, s in enumerate([0, 0, 1, 1]))
    )
    finished = EpisodeLog(path).finished()
    assert sorted(finished) == [("random", "x", 0), ("random", "x", 1)]
    assert [finished[("random", "x", s)]["steps"] for s in (0, 1)] == [0, 2]  # the first row of a key counts


def test_a_second_eval_into_a_directory_in_use_is_refused(tmp_path):
    from onevla import outdir

    config = _config(tmp_path, policy=("random",), episodes=1, max_steps=2)
    with outdir.lock(config.out):
        with pytest.raises(ConfigError, match=r"in use by pid \d+"):
            evaluate(config)
    assert not (tmp_path / "ev" / "episodes.jsonl").exists()
    assert evaluate(config)["tasks"][TASK]["episodes"] == 1  # the lock is released with its holder


@pytest.mark.parametrize("out", ["file", "dataset"])
def test_eval_out_onto_a_file_or_a_dataset_is_refused(tmp_path, out):
    target = tmp_path / "x"
    if out == "file":
        target.write_text("notes")
    else:
        (target / "meta").mkdir(parents=True)
        (target / "meta" / "info.json").write_text("{}")
    with pytest.raises(ConfigError, match="is a file" if out == "file" else "is a dataset"):
        _config(tmp_path, out=str(target))


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A tiny model trained 2 steps on a small manipulation dataset: its run directory."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parents[1] / "train"))
    from train_helpers import write_dataset

    from onevla.train.config import TrainConfig, model_overrides
    from onevla.train.trainer import train

    root = tmp_path_factory.mktemp("tiny_run")
    write_dataset(root / "data", [6] * 4, "mani", seed=0)
    train(TrainConfig(preset="tiny", data=(str(root / "data"),), out=str(root / "run"), tasks="mani", steps=2,
                      batch_size=4, model=model_overrides(vision={"image_size": 32}), save_every=0,
                      val_every=0, progress=False, tensorboard=False, threads=1, warmup_steps=1,
                      val_episodes=0.25))  # fmt: skip
    return root / "run"


def _truncate_ema(run):
    ema = run / "checkpoints" / "step-0000002" / "ema.safetensors"
    ema.write_bytes(ema.read_bytes()[:40])


@pytest.mark.parametrize("fault", ["missing_run", "empty_run", "execute_past_horizon", "truncated_ema"])
def test_a_policy_that_cannot_load_fails_the_run_before_any_episode(tmp_path, tiny_run, fault):
    import shutil

    run = tmp_path / "run"
    if fault == "empty_run":
        run.mkdir()
    elif fault != "missing_run":
        shutil.copytree(tiny_run, run)
    if fault == "truncated_ema":
        _truncate_ema(run)
    checkpoint = PolicyConfig(execute=9) if fault == "execute_past_horizon" else PolicyConfig()
    config = _config(tmp_path, policy=(f"checkpoint:{run}", "random"), checkpoint=checkpoint, episodes=1,
                     max_steps=2, image_size=56)  # fmt: skip
    match = {"missing_run": "no checkpoint at", "empty_run": "no checkpoint at",
             "execute_past_horizon": "execute must be in 1..5",
             "truncated_ema": "ema.safetensors"}[fault]  # fmt: skip
    with pytest.raises(OneVLAError, match=match):
        evaluate(config)
    out = tmp_path / "ev"
    assert not (out / "episodes.jsonl").exists() or not (out / "episodes.jsonl").read_text()
    assert not (out / "summary.json").exists()


def test_rerun_with_other_policy_settings_or_a_replaced_checkpoint_is_refused(tmp_path, tiny_run):
    import shutil

    from safetensors.torch import load_file, save_file

    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    config = _config(tmp_path, policy=(f"checkpoint:{run}",), episodes=1, max_steps=2, image_size=56)
    evaluate(config)
    more = evaluate(dataclasses.replace(config, episodes=2))  # the same policy: resumes
    assert more["tasks"][TASK]["episodes"] == 2
    before = (tmp_path / "ev" / "episodes.jsonl").read_text()
    with pytest.raises(ConfigError, match=r"config: .*'execute': 1.*'execute': 3"):
        evaluate(dataclasses.replace(config, checkpoint=PolicyConfig(execute=3)))
    ema = run / "checkpoints" / "step-0000002" / "ema.safetensors"  # the run replaced at the same path
    weights = load_file(ema)
    name = next(iter(weights))
    weights[name] = weights[name] + 1e-3
    save_file(weights, ema)
    with pytest.raises(ConfigError, match="weights_sha256"):
        evaluate(config)
    assert (tmp_path / "ev" / "episodes.jsonl").read_text() == before
    assert json.loads((tmp_path / "ev" / "config.json").read_text())["checkpoint"]["execute"] == 1


def test_episodes_run_before_a_setting_existed_resume_as_that_settings_default(tmp_path, tiny_run):
    config = _config(tmp_path, policy=(f"checkpoint:{tiny_run}",), episodes=1, max_steps=2, image_size=56)
    evaluate(config)
    log = tmp_path / "ev" / "episodes.jsonl"
    rows = [json.loads(line) for line in log.read_text().splitlines()]
    for r in rows:  # as an evaluation made before `draws` existed wrote them
        del r["policy_identity"]["config"]["draws"]
    log.write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert evaluate(dataclasses.replace(config, episodes=2))["tasks"][TASK]["episodes"] == 2  # resumes
    with pytest.raises(ConfigError, match=r"'draws': 1.* -> .*'draws': 4"):  # the default then: not 4 draws
        evaluate(dataclasses.replace(config, checkpoint=PolicyConfig(draws=4)))


def test_tiny_checkpoint_evaluates_end_to_end_with_its_blind_baseline(tmp_path, tiny_run):
    """A tiny model trained 2 steps, evaluated on one episode per task over 2 workers, with the blind row."""
    run = tiny_run
    config = EvalConfig(policy=(f"checkpoint:{run}", f"blind:{run}", "random"), episodes=1, max_steps=6,
                        image_size=56, workers=2, out=str(tmp_path / "ev"))  # fmt: skip
    summary = evaluate(config)
    episodes = _episodes(tmp_path / "ev")
    assert len(episodes) == 3 * 4  # 3 policies x 4 tasks x 1 episode
    assert all(r["failure_reason"] != C.FAIL_CRASHED for r in episodes.values()), episodes
    meta = summary["checkpoints"][f"checkpoint:{run}"]
    assert meta["step"] == 2 and len(meta["normalizer"]) == 16 and len(meta["weights_sha256"]) == 16
    table = (tmp_path / "ev" / "table.md").read_text()
    assert f"checkpoint:{run}" in table and f"blind:{run}" in table


def test_an_evaluation_leaves_the_callers_torch_threads_as_it_found_them(tmp_path, tiny_run):
    """Loading a checkpoint sets torch's threads (1 by default); a study trains its next arm in the same
    process after evaluating the last one, and must not do so on one thread."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        config = EvalConfig(policy=(f"checkpoint:{tiny_run}",), tasks=("PutCarrotOnPlate",), episodes=1,
                            max_steps=2, image_size=56, workers=1, out=str(tmp_path / "ev"))  # fmt: skip
        evaluate(config)  # one worker: the episode runs in this process, on the policy's one thread
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
