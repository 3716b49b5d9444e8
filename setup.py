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
    python_requires=">=3.9",
    # torch is pinned by scripts/setup_env.sh when missing; a range here never pulls a CUDA build
    # once a torch is installed.
    install_requires=[
        "torch>=2.0",
        "numpy>=1.23",
        "easydict>=1.9",
        "pyyaml>=5.4",
        "scipy>=1.9",
        "scikit-learn>=1.1",
        "numba>=0.57",
        "tqdm>=4.60",
        "matplotlib>=3.5",
    ],
    extras_require={
        "test": ["pytest>=7", "shapely>=2.0"],
        "oracles": ["spconv==2.3.8", "shapely>=2.0", "average-minimum-distance"],
    },
)
