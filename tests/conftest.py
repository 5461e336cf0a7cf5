"""Shared fixtures."""

import os  # isort: skip

# A fixed thread count (torch's default, one per CPU) for the whole session and its subprocesses: exact
# comparisons between runs must not depend on the machine's load (aonet.threads would otherwise adapt it).
os.environ.setdefault("AONET_THREADS", str(len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1))
import aonet  # noqa: E402, F401  # isort: skip  (before torch: sets the OpenMP wait policy, see aonet.threads)
import pytest  # noqa: E402
import torch  # noqa: E402


@pytest.fixture
def one_thread():
    """One torch thread: bit-exact comparisons need the same reduction order in every process, and on a shared
    2-core machine more threads than free cores makes oneDNN/OpenMP many times slower."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
