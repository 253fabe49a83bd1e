import numpy as np
import pytest
from model_helpers import hand_stats

from onevla.errors import DataError
from onevla.model.normalizer import EPS_RANGE, Normalizer

LAYOUT = dict(delta_dims=(4, 5, 6, 7, 8, 9), nav_dims=(0, 1, 2, 3), mani_dims=(4, 5, 6, 7, 8, 9, 10))


def _normalizer(action=None, state=None, task="mani"):
    a, s = hand_stats()
    return Normalizer.from_stats([(task, action or a, state or s)], **LAYOUT)


def test_normalise_then_unnormalise_is_the_identity_even_outside_the_quantiles():
    norm = _normalizer()
    x = np.random.default_rng(0).uniform(-0.2, 0.2, (50, 5, 11)).astype(np.float32)  # far outside q01..q99
    np.testing.assert_allclose(norm.unnormalize_action(norm.normalize_action(x)), x, atol=1e-6)


def test_deltas_map_q01_q99_to_minus_one_one_and_the_rest_is_left_as_is():
    norm = _normalizer()
    a, _ = hand_stats()
    low, high = np.array(a["q01"], np.float32), np.array(a["q99"], np.float32)
    np.testing.assert_allclose(norm.normalize_action(low)[4:10], -1, atol=1e-6)
    np.testing.assert_allclose(norm.normalize_action(high)[4:10], 1, atol=1e-6)
    x = np.array([0, 0, 1, 0, 0, 0, 0, 0, 0, 0, -1], np.float32)  # nav one-hot and gripper untouched
    np.testing.assert_array_equal(norm.normalize_action(x)[[0, 1, 2, 3, 10]], x[[0, 1, 2, 3, 10]])


def test_zero_spread_dim_gets_an_epsilon_guard_not_a_division_by_zero():
    a, _ = hand_stats()
    a = {**a, "q01": [*a["q01"][:6], 0.3, *a["q01"][7:]], "q99": [*a["q99"][:6], 0.3, *a["q99"][7:]]}
    norm = _normalizer(action=a)
    x = np.zeros(11, np.float32)
    x[6] = 0.3
    assert norm.normalize_action(x)[6] == pytest.approx(0, abs=1e-2)  # the data's one value maps to 0
    x[6] = 0.3 + EPS_RANGE
    assert np.isfinite(norm.normalize_action(x)).all()
    assert norm.normalize_action(x)[6] == pytest.approx(1, abs=1e-2)


@pytest.mark.parametrize("bad", ["nan", "missing"])
def test_nan_or_missing_stats_are_clear_errors(bad):
    a, s = hand_stats()
    if bad == "nan":
        a = {**a, "q99": [float("nan")] * 11}
    else:
        a = {k: v for k, v in a.items() if k != "q01"}
    with pytest.raises(DataError, match=r"q99|q01"):
        Normalizer.from_stats([("mani", a, s)], **LAYOUT)


@pytest.mark.parametrize("bad", ["nan", "missing", "other_dims", "task"])
def test_stats_errors_name_the_dataset_they_come_from(bad):
    a, s = hand_stats()
    navi = {"nan": ("navi", {**a, "q99": [float("nan")] * 11}, s),
            "missing": ("navi", {k: v for k, v in a.items() if k != "count"}, s),
            "other_dims": ("navi", {**a, "q01": a["q01"][:10], "q99": a["q99"][:10]}, s),
            "task": ("walk", a, s)}[bad]  # fmt: skip
    labels = ["runs/mani/meta/stats.json", "runs/navi/meta/stats.json"]
    with pytest.raises(DataError, match=r"runs/navi/meta/stats\.json"):
        Normalizer.from_stats([("mani", a, s), navi], **LAYOUT, labels=labels)


def test_constant_state_dims_normalise_to_zero():
    _, s = hand_stats()
    norm = _normalizer(state={**s, "std": [0.0] * 14, "mean": [0.5] * 14})
    np.testing.assert_array_equal(norm.normalize_state(np.full(14, 0.5, np.float32)), 0)


def test_each_action_dim_takes_its_stats_from_its_own_tasks_datasets():
    a, s = hand_stats()
    nav_a = {**a, "q01": [-9.0] * 11, "q99": [9.0] * 11}  # a navigation dataset's (zero) deltas
    norm = Normalizer.from_stats([("mani", a, s), ("navi", nav_a, s)], **LAYOUT)
    np.testing.assert_allclose(norm.action_low[4:10], a["q01"][4:10])
    np.testing.assert_allclose(norm.action_high[4:10], a["q99"][4:10])


def test_saved_normaliser_loads_equal(tmp_path):
    norm = _normalizer()
    norm.save(tmp_path)
    again = Normalizer.load(tmp_path)
    assert again.to_dict() == norm.to_dict() and again.fingerprint() == norm.fingerprint()
    with pytest.raises(DataError, match=r"normalizer\.json"):
        Normalizer.load(tmp_path / "elsewhere")
