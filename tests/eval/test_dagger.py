"""DAgger rounds: `onevla generate --policy checkpoint:RUN --beta B` appends policy-driven episodes with the
expert's labels to a navigation dataset."""

import sys
from pathlib import Path

import numpy as np
import pytest

from onevla.errors import ConfigError
from onevla.eval.dagger import dagger
from onevla.sim.data import schema as S
from onevla.sim.data.reader import DatasetReader
from onevla.sim.recording.generate import GenerateConfig, generate
from onevla.train.config import TrainConfig, model_overrides
from onevla.train.trainer import train

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "train"))
from train_helpers import write_dataset  # tests/train is not a package: imported from its folder

RECORD = dict(suite="r2r", image_size=56, max_steps=100, workers=1, progress=False, vqa_per_frame=0)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A tiny navigation checkpoint trained 2 steps on a synthetic navigation dataset."""
    root = tmp_path_factory.mktemp("dagger")
    write_dataset(root / "navi", [6] * 4, "navi", seed=0)
    train(TrainConfig(preset="tiny", data=(str(root / "navi"),), out=str(root / "run"), tasks="navi",
                      steps=2, batch_size=4, model=model_overrides(vision={"image_size": 32}), save_every=0,
                      val_every=0, progress=False, tensorboard=False, threads=1, warmup_steps=1,
                      val_episodes=0.25))  # fmt: skip
    return root / "run"


def test_a_round_appends_policy_driven_episodes_with_the_experts_labels(run, tmp_path):
    data = tmp_path / "r2r"
    generate(GenerateConfig(episodes=1, out=str(data), **RECORD))  # the expert's recording: seed 0
    policy = f"checkpoint:{run}"
    round_1 = GenerateConfig(episodes=2, seed=1, policy=policy, beta=0.0, out=str(data), **RECORD)
    report = dagger(round_1)
    assert report["written"] == 2 and report["episodes"] == 3  # failed episodes are kept too
    reader = DatasetReader(data)
    driven = [ep for ep in reader.episodes if "policy" in ep[S.EP_METRICS]]
    assert [int(ep[S.EP_SEED]) for ep in driven] == [1, 2]
    assert all(ep[S.EP_METRICS]["policy_share"] == 1.0 and ep[S.EP_METRICS]["beta"] == 0.0 for ep in driven)
    for ep in driven:
        m = ep[S.EP_METRICS]  # the end it names is the one its flags and length show
        assert m["end"] == ("terminated" if m["stopped"] else "truncated")
        assert (m["end"] == "truncated") == (m["elapsed_steps"] == RECORD["max_steps"])
        for index in range(ep[S.EPISODES_FROM], ep[S.EPISODES_TO]):
            frame = reader.frame(index, decode_images=False)
            label = np.asarray(frame[S.ACTION])
            assert sorted(label[:4]) == [0, 0, 0, 1] and not label[4:].any()  # the expert's one-hot label
    assert dagger(round_1)["attempted"] == 0  # a rerun of the round resumes: nothing left to record


def test_with_beta_one_the_expert_drives_and_the_episode_is_the_experts(run, tmp_path):
    expert = tmp_path / "expert"
    generate(GenerateConfig(episodes=1, seed=5, out=str(expert), **RECORD))
    dagger(GenerateConfig(episodes=1, seed=5, policy=f"checkpoint:{run}", beta=1.0, out=str(tmp_path / "b1"),
                          **RECORD))  # fmt: skip
    readers = DatasetReader(expert), DatasetReader(tmp_path / "b1")
    (a,), (b,) = (r.episodes for r in readers)
    assert b[S.EP_METRICS]["policy_share"] == 0.0 and a[S.EPISODES_LENGTH] == b[S.EPISODES_LENGTH]
    assert b[S.EP_METRICS]["end"] == "terminated" and b[S.EP_METRICS]["stopped"]  # the expert's STOP ended it
    for i in range(a[S.EPISODES_LENGTH]):  # the same states and actions, step by step
        x, y = (r.frame(i, decode_images=False) for r in readers)
        np.testing.assert_array_equal(x[S.ACTION_EXECUTED], y[S.ACTION_EXECUTED])
        np.testing.assert_array_equal(x[S.SIM_STATE], y[S.SIM_STATE])


def test_a_round_refuses_seeds_the_dataset_holds_and_a_non_checkpoint_policy(run, tmp_path):
    data = tmp_path / "r2r"
    generate(GenerateConfig(episodes=2, out=str(data), **RECORD))
    with pytest.raises(ConfigError, match=r"already holds episodes of seeds 0\.\.1: .* pass --seed 2"):
        dagger(GenerateConfig(episodes=2, policy=f"checkpoint:{run}", out=str(data), **RECORD))
    with pytest.raises(ConfigError, match="policy must be checkpoint:RUN"):
        dagger(GenerateConfig(episodes=1, seed=9, policy="expert", out=str(data), **RECORD))
    with pytest.raises(ConfigError, match=r"made by onevla\.eval\.dagger"):
        generate(GenerateConfig(episodes=1, seed=9, policy=f"checkpoint:{run}", out=str(data), **RECORD))
