"""`SparseModule` and `SparseSequential` (spconv.pytorch.modules)."""
from __future__ import annotations

from collections import OrderedDict
from typing import Optional

import torch.nn as nn

from .sparse_tensor import SparseConvTensor


class SparseModule(nn.Module):
    """Base class of modules that take and return a SparseConvTensor inside a SparseSequential."""

    def __init__(self, name: Optional[str] = None):
        super().__init__()
        self._sparse_unique_name = name or ""


class SparseSequential(SparseModule, nn.Sequential):
    """nn.Sequential for sparse tensors.

    SparseModules get the SparseConvTensor; any other module (BatchNorm1d, ReLU...) is applied to its
    `.features` (and skipped when the tensor has no active site, as spconv does). Children are named
    "0", "1", ... (or by an OrderedDict / keyword arguments), so state_dict keys match spconv's.
    """

    def __init__(self, *args, **kwargs):
        nn.Module.__init__(self)
        self._sparse_unique_name = ""
        if len(args) == 1 and isinstance(args[0], OrderedDict):
            for key, module in args[0].items():
                self.add_module(key, module)
        else:
            for idx, module in enumerate(args):
                self.add_module(str(idx), module)
        for name, module in kwargs.items():
            if name in self._modules:
                raise ValueError(f"SparseSequential: duplicate child name {name!r}")
            self.add_module(name, module)

    def add(self, module: nn.Module, name: Optional[str] = None) -> None:
        if name is None:
            name = str(len(self._modules))
        if name in self._modules:
            raise ValueError(f"SparseSequential.add: child name {name!r} already exists")
        self.add_module(name, module)

    def forward(self, input):
        for module in self._modules.values():
            if isinstance(module, SparseModule):
                input = module(input)
            elif isinstance(input, SparseConvTensor):
                if input.indices.shape[0] != 0:
                    input = input.replace_feature(module(input.features))
            else:
                input = module(input)
        return input
