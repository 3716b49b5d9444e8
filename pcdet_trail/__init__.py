"""pcdet-trail: a pure-PyTorch, OpenPCDet-compatible 3D LiDAR detection toolbox with TraIL-Det pre-training."""
__version__ = "0.1.0"

__all__ = ["__version__"]
