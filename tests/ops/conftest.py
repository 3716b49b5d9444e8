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


@pytest.fixture
def blas_thread_invariant(torch_threads):
    """`blas_thread_invariant(rows, c_in, c_out)`: whether this CPU's BLAS gives a (rows, c_in)^T @ (rows, c_out)
    product the same bits at 1 and 2 threads. MKL splits that reduction between threads on some CPUs (a 2-core
    Intel Xeon VM) and not on others (a 2-core AMD EPYC VM); a sparse conv's grad_w is such a product, so where
    MKL's bits change with the thread count, so do grad_w's, whatever the gathers and scatters around it do."""
    def check(rows: int, c_in: int, c_out: int) -> bool:
        gen = torch.Generator().manual_seed(1)
        a, b = torch.randn(rows, c_in, generator=gen), torch.randn(rows, c_out, generator=gen)
        with torch_threads(1):
            single = a.t() @ b
        with torch_threads(2):
            double = a.t() @ b
        return torch.equal(single, double)
    return check
