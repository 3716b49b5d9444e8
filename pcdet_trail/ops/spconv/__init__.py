"""Pure-torch sparse convolution with the `spconv.pytorch` API (`import pcdet_trail.ops.spconv as spconv`).

Weights are stored as spconv >= 2.2 does, (out, kD, kH, kW, in), so OpenPCDet checkpoints load as
they are. Output sites and their order are spconv 2.3.8's; results are exact and deterministic on the
CPU at any thread count.
"""
from . import conv, functional, modules, rulebook, utils
from .conv import SparseConv3d, SparseConvolution, SparseInverseConv3d, SubMConv3d
from .modules import SparseModule, SparseSequential
from .rulebook import IndiceData
from .sparse_tensor import SparseConvTensor

__all__ = [
    "SparseConvTensor", "SparseModule", "SparseSequential", "SparseConvolution", "SubMConv3d", "SparseConv3d",
    "SparseInverseConv3d", "IndiceData", "conv", "functional", "modules", "rulebook", "utils",
]
