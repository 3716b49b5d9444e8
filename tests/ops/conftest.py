"""Fixtures of the op tests."""
import contextlib

import pytest
import torch


@pytest.fixture
def torch_threads():
    """`with torch_threads(2): ...` runs the block with that many torch threads, then restores the count."""
    @contextlib.contextmanager
    def use(num_threads: int):
        previous = torch.get_num_threads()
        torch.set_num_threads(num_threads)
        try:
            yield
        finally:
            torch.set_num_threads(previous)
    return use
