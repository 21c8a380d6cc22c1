"""Suite-wide settings. The README's test command runs the suite on two pytest-xdist workers (``-n 2``, whole
files per worker so that a file's module fixtures are built once); each worker then computes on one thread, since
two busy processes with two threads each on a 2-core machine run slower than with one (bench/README.md)."""

import os

import pytest
import torch

if os.environ.get("PYTEST_XDIST_WORKER"):
    torch.set_num_threads(1)
    os.environ.setdefault("OMP_NUM_THREADS", "1")


@pytest.fixture
def one_thread():
    """Torch on one thread for the test, as under xdist (a file opts in with
    ``pytestmark = pytest.mark.usefixtures("one_thread")``: its numbers then match a worker's run to the bit)."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)
