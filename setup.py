"""Install with `bash scripts/setup_env.sh` on a fresh machine (it pins the CPU torch first)."""
from pathlib import Path

from setuptools import find_packages, setup

ROOT = Path(__file__).parent
version = {}
exec((ROOT / "pcdet_trail" / "__init__.py").read_text(), version)

setup(
    name="pcdet-trail",
    version=version["__version__"],
    description="Pure-PyTorch, OpenPCDet-compatible 3D LiDAR detection with TraIL-Det pre-training",
    long_description=(ROOT / "README.md").read_text() if (ROOT / "README.md").exists() else "",
    long_description_content_type="text/markdown",
    license="Apache-2.0",
    packages=find_packages(include=["pcdet_trail", "pcdet_trail.*"]),
    python_requires=">=3.10",  # torch==2.13.0 (scripts/setup_env.sh) has wheels for 3.10+; tested on 3.11
    # torch is pinned by scripts/setup_env.sh when missing; a range here never pulls a CUDA build
    # once a torch is installed.
    install_requires=[
        "torch>=2.0",
        "numpy>=1.23",
        "easydict>=1.9",
        "pyyaml>=5.4",
        "scipy>=1.9",
        "scikit-learn>=1.1",
        "tqdm>=4.66",  # TQDM_DISABLE (the quickstart hides its parallel runs' bars)
        "matplotlib>=3.5",
        "pillow>=8.0",  # PNG images of the simulator (also a dependency of matplotlib)
        "protobuf>=3.20",  # Waymo's raw segment files (pcdet_trail/datasets/waymo/raw/protos.py)
    ],
    # numba is an accelerator, not a requirement: without it the CPU ops run their torch paths
    # (same results, slower; see pcdet_trail/ops/_numba.py); google-crc32c checks raw Waymo records in C (without it:
    # numpy, pcdet_trail/datasets/waymo/raw/crc32c.py). scripts/setup_env.sh installs both when it can.
    extras_require={
        "fast": ["numba>=0.57", "google-crc32c>=1.5"],
        "test": ["pytest>=7", "shapely>=2.0"],
        # TensorBoard event files for the training scalars (without it: tensorboard/scalars.jsonl)
        "tensorboard": ["tensorboard>=2.10"],
        "oracles": ["spconv==2.3.8", "shapely>=2.0", "average-minimum-distance"],
        # readers of users' own scans (pcdet_trail/datasets/custom/point_readers.py)
        "pcd": ["pypcd4>=1.0"],
        "las": ["laspy>=2.0"],
    },
)
