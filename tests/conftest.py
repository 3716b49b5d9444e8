"""Suite-wide settings: one torch thread (CI machines have 2 cores and tests must not fight over them)."""
import os

import pytest
import torch

torch.set_num_threads(1)
os.environ.setdefault("OMP_NUM_THREADS", "1")

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
REFERENCE_DIR = os.path.join(REPO_ROOT, "tests", "data", "reference")


@pytest.fixture
def reference_dir() -> str:
    return REFERENCE_DIR


def pytest_collection_modifyitems(config, items):
    if torch.cuda.is_available():
        return
    skip_cuda = pytest.mark.skip(reason="needs a CUDA GPU; the CPU path it mirrors is tested")
    for item in items:
        if "cuda" in item.keywords:
            item.add_marker(skip_cuda)
