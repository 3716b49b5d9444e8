"""Anchor grids per class, as OpenPCDet's `AnchorGenerator` (layout [z, y, x, size, rot, 7])."""
from __future__ import annotations

from typing import List, Sequence, Tuple

import torch
from pcdet_trail.utils.errors import ConfigError

_REQUIRED_KEYS = ("anchor_sizes", "anchor_rotations", "anchor_bottom_heights")


def _axis_centres(lo: float, hi: float, num: int, align_center: bool) -> torch.Tensor:
    """Anchor centres along one axis: cell centres if `align_center`, else `num` points spanning [lo, hi]."""
    if align_center:
        stride = (hi - lo) / num
        offset = stride / 2
    else:
        stride = (hi - lo) / (num - 1)
        offset = 0.0
    # same arange as OpenPCDet (float32 steps, +1e-5 so the end point is included)
    return torch.arange(lo + offset, hi + 1e-5, step=stride, dtype=torch.float32)


class AnchorGenerator(object):
    def __init__(self, anchor_range: Sequence[float], anchor_generator_config: Sequence[dict]):
        super().__init__()
        for i, config in enumerate(anchor_generator_config):
            missing = [k for k in _REQUIRED_KEYS if k not in config]
            if missing:
                raise ConfigError(f"ANCHOR_GENERATOR_CONFIG[{i}] lacks {missing}")
        self.anchor_generator_cfg = anchor_generator_config
        self.anchor_range = [float(v) for v in anchor_range]
        self.anchor_sizes = [config['anchor_sizes'] for config in anchor_generator_config]
        self.anchor_rotations = [config['anchor_rotations'] for config in anchor_generator_config]
        self.anchor_heights = [config['anchor_bottom_heights'] for config in anchor_generator_config]
        self.align_center = [config.get('align_center', False) for config in anchor_generator_config]
        self.num_of_anchor_sets = len(self.anchor_sizes)

    def generate_anchors(self, grid_sizes: Sequence[Sequence[int]]) -> Tuple[List[torch.Tensor], List[int]]:
        """grid_sizes: one [nx, ny] per anchor set -> anchors (nz, ny, nx, n_size, n_rot, 7) per set,
        and the number of anchors per BEV location per set. z is the box centre (bottom + dz / 2)."""
        if len(grid_sizes) != self.num_of_anchor_sets:
            raise ConfigError(f"AnchorGenerator: {len(grid_sizes)} feature-map sizes for "
                              f"{self.num_of_anchor_sets} anchor sets")
        all_anchors, num_anchors_per_location = [], []
        for grid_size, sizes, rotations, heights, align_center in zip(
                grid_sizes, self.anchor_sizes, self.anchor_rotations, self.anchor_heights, self.align_center):
            num_anchors_per_location.append(len(rotations) * len(sizes) * len(heights))
            all_anchors.append(self._anchors_of_set(grid_size, sizes, rotations, heights, align_center))
        return all_anchors, num_anchors_per_location

    def _anchors_of_set(self, grid_size, sizes, rotations, heights, align_center) -> torch.Tensor:
        r = self.anchor_range
        x_centres = _axis_centres(r[0], r[3], int(grid_size[0]), align_center)  # (nx,)
        y_centres = _axis_centres(r[1], r[4], int(grid_size[1]), align_center)  # (ny,)
        z_bottoms = torch.tensor(heights, dtype=torch.float32)  # (nz,)
        size_t = torch.tensor(sizes, dtype=torch.float32).view(-1, 3)  # (ns, 3)
        rot_t = torch.tensor(rotations, dtype=torch.float32).view(-1)  # (nr,)
        nz, ny, nx, ns, nr = len(z_bottoms), len(y_centres), len(x_centres), len(size_t), len(rot_t)

        shape = (nz, ny, nx, ns, nr)
        anchors = torch.stack([
            x_centres.view(1, 1, nx, 1, 1).expand(shape),
            y_centres.view(1, ny, 1, 1, 1).expand(shape),
            z_bottoms.view(nz, 1, 1, 1, 1).expand(shape),
            size_t[:, 0].view(1, 1, 1, ns, 1).expand(shape),
            size_t[:, 1].view(1, 1, 1, ns, 1).expand(shape),
            size_t[:, 2].view(1, 1, 1, ns, 1).expand(shape),
            rot_t.view(1, 1, 1, 1, nr).expand(shape),
        ], dim=-1).contiguous()  # (nz, ny, nx, ns, nr, 7)
        anchors[..., 2] += anchors[..., 5] / 2  # bottom -> centre
        return anchors
