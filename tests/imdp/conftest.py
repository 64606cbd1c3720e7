"""The interval-MDP tests run on one torch thread."""

import pytest
import torch


@pytest.fixture(autouse=True)
def one_thread():
    # small tensors: a second thread only adds contention on a shared machine
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)
