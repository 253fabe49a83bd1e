"""Model tests run torch on one thread."""

import pytest
import torch


@pytest.fixture(autouse=True)
def _one_thread():
    """Model tests pin torch to one thread: results do not depend on it, and 2 busy cores oversubscribe."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
