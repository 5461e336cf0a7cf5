"""Shared fixtures."""

import aonet  # noqa: F401  # isort: skip  (first: sets the OpenMP wait policy before torch loads)
import pytest
import torch


@pytest.fixture
def one_thread():
    """One torch thread: bit-exact comparisons need the same reduction order in every process, and on a shared
    2-core machine more threads than free cores makes oneDNN/OpenMP many times slower."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
