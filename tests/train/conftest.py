"""Fixtures of the training tests."""

import pytest
from train_helpers import write_dataset


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    """A manipulation and a navigation-shaped dataset, 4 episodes of 6 frames each, with VQA rows."""
    root = tmp_path_factory.mktemp("data")
    write_dataset(root / "mani", [6] * 4, "mani", seed=0)
    write_dataset(root / "navi", [6] * 4, "navi", seed=10)
    return (str(root / "mani"), str(root / "navi"))
