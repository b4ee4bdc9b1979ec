import os

import pytest
import torch

os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture
def two_threads():
    """Two intra-op threads for the test (3 members on 2 threads take the ensemble's row
    split), the previous count restored after it."""
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(threads)
