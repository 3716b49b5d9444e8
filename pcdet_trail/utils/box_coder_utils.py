"""Box encoders/decoders with OpenPCDet's names and formulas (`pcdet.utils.box_coder_utils`).

Boxes are (x, y, z, dx, dy, dz, heading, ...extra) in the LiDAR frame; every coder works on any leading
shape (..., 7 + C) and on the device of its inputs. Unlike OpenPCDet, `encode_torch` never clamps its
inputs in place (the clamped sizes are local copies); the returned codes are the same.
"""
from __future__ import annotations

from typing import Optional, Sequence

import numpy as np
import torch
from pcdet_trail.utils.errors import ConfigError


def _split_box(boxes: torch.Tensor):
    """(…, 7 + C) -> x, y, z, dx, dy, dz, r (each (…, 1)) and the list of extra columns."""
    x, y, z, dx, dy, dz, r, *extra = torch.split(boxes, 1, dim=-1)
    return x, y, z, dx, dy, dz, r, extra


def _clamp_sizes(boxes: torch.Tensor) -> torch.Tensor:
    """Copy of `boxes` with dx, dy, dz clamped to >= 1e-5 (log of a size must stay finite)."""
    sizes = torch.clamp_min(boxes[..., 3:6], min=1e-5)
    return torch.cat([boxes[..., 0:3], sizes, boxes[..., 6:]], dim=-1)


class ResidualCoder(object):
    """SECOND's residual encoding: centre offsets over the anchor's BEV diagonal (z over its height),
    log size ratios, and a heading residual (or cos/sin residuals when `encode_angle_by_sincos`)."""

    def __init__(self, code_size: int = 7, encode_angle_by_sincos: bool = False, **kwargs):
        super().__init__()
        self.code_size = code_size
        self.encode_angle_by_sincos = encode_angle_by_sincos
        if self.encode_angle_by_sincos:
            self.code_size += 1

    def encode_torch(self, boxes: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
        """boxes, anchors: (N, 7 + C) -> codes (N, code_size)."""
        xa, ya, za, dxa, dya, dza, ra, cas = _split_box(_clamp_sizes(anchors))
        xg, yg, zg, dxg, dyg, dzg, rg, cgs = _split_box(_clamp_sizes(boxes))

        diagonal = torch.sqrt(dxa ** 2 + dya ** 2)
        xt = (xg - xa) / diagonal
        yt = (yg - ya) / diagonal
        zt = (zg - za) / dza
        dxt = torch.log(dxg / dxa)
        dyt = torch.log(dyg / dya)
        dzt = torch.log(dzg / dza)
        if self.encode_angle_by_sincos:
            rts = [torch.cos(rg) - torch.cos(ra), torch.sin(rg) - torch.sin(ra)]
        else:
            rts = [rg - ra]
        cts = [g - a for g, a in zip(cgs, cas)]
        return torch.cat([xt, yt, zt, dxt, dyt, dzt, *rts, *cts], dim=-1)

    def decode_torch(self, box_encodings: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
        """box_encodings: (B, N, code_size) or (N, code_size); anchors of the same leading shape."""
        xa, ya, za, dxa, dya, dza, ra, cas = _split_box(anchors)
        if self.encode_angle_by_sincos:
            xt, yt, zt, dxt, dyt, dzt, cost, sint, *cts = torch.split(box_encodings, 1, dim=-1)
        else:
            xt, yt, zt, dxt, dyt, dzt, rt, *cts = torch.split(box_encodings, 1, dim=-1)

        diagonal = torch.sqrt(dxa ** 2 + dya ** 2)
        xg = xt * diagonal + xa
        yg = yt * diagonal + ya
        zg = zt * dza + za
        dxg = torch.exp(dxt) * dxa
        dyg = torch.exp(dyt) * dya
        dzg = torch.exp(dzt) * dza
        if self.encode_angle_by_sincos:
            rg = torch.atan2(sint + torch.sin(ra), cost + torch.cos(ra))
        else:
            rg = rt + ra
        cgs = [t + a for t, a in zip(cts, cas)]
        return torch.cat([xg, yg, zg, dxg, dyg, dzg, rg, *cgs], dim=-1)


class PreviousResidualDecoder(object):
    """Decoder for checkpoints of the first OpenPCDet releases, whose size codes are ordered (w, l, h)."""

    def __init__(self, code_size: int = 7, **kwargs):
        super().__init__()
        self.code_size = code_size

    @staticmethod
    def decode_torch(box_encodings: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
        xa, ya, za, dxa, dya, dza, ra, cas = _split_box(anchors)
        xt, yt, zt, wt, lt, ht, rt, *cts = torch.split(box_encodings, 1, dim=-1)

        diagonal = torch.sqrt(dxa ** 2 + dya ** 2)
        xg = xt * diagonal + xa
        yg = yt * diagonal + ya
        zg = zt * dza + za
        dxg = torch.exp(lt) * dxa
        dyg = torch.exp(wt) * dya
        dzg = torch.exp(ht) * dza
        rg = rt + ra
        cgs = [t + a for t, a in zip(cts, cas)]
        return torch.cat([xg, yg, zg, dxg, dyg, dzg, rg, *cgs], dim=-1)


class PreviousResidualRoIDecoder(object):
    """As PreviousResidualDecoder, with the heading residual subtracted (old RoI-head convention)."""

    def __init__(self, code_size: int = 7, **kwargs):
        super().__init__()
        self.code_size = code_size

    @staticmethod
    def decode_torch(box_encodings: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
        flipped = torch.cat([box_encodings[..., :6], -box_encodings[..., 6:7], box_encodings[..., 7:]], dim=-1)
        return PreviousResidualDecoder.decode_torch(flipped, anchors)


class PointResidualCoder(object):
    """Point-based box coding (PointRCNN): offsets from the point, optionally normalised by the class
    mean size, log sizes, and (cos, sin) of the heading; code_size = 8 + C."""

    def __init__(self, code_size: int = 8, use_mean_size: bool = True,
                 mean_size: Optional[Sequence[Sequence[float]]] = None, **kwargs):
        super().__init__()
        self.code_size = code_size
        self.use_mean_size = use_mean_size
        if self.use_mean_size:
            if mean_size is None:
                raise ConfigError("PointResidualCoder: use_mean_size=True needs BOX_CODER_CONFIG.mean_size "
                                  "(one [dx, dy, dz] per class)")
            self.mean_size = torch.from_numpy(np.array(mean_size, dtype=np.float32))  # (num_class, 3)
            if self.mean_size.ndim != 2 or self.mean_size.shape[1] != 3 or self.mean_size.min() <= 0:
                raise ConfigError(f"PointResidualCoder: mean_size must be positive [[dx, dy, dz], ...], "
                                  f"got {mean_size}")

    def _class_sizes(self, classes: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        """(N,) 1-based classes -> (N, 3) mean sizes on the device of `like`."""
        if classes is None:
            raise ValueError("PointResidualCoder with use_mean_size needs the 1-based class of each box")
        if int(classes.max()) > self.mean_size.shape[0] or int(classes.min()) < 1:
            raise ValueError(f"PointResidualCoder: classes must lie in [1, {self.mean_size.shape[0]}]")
        return self.mean_size.to(like.device, like.dtype)[classes.long() - 1]

    def encode_torch(self, gt_boxes: torch.Tensor, points: torch.Tensor,
                     gt_classes: Optional[torch.Tensor] = None) -> torch.Tensor:
        """gt_boxes: (N, 7 + C), points: (N, 3), gt_classes: (N,) 1-based -> codes (N, 8 + C)."""
        xg, yg, zg, dxg, dyg, dzg, rg, cgs = _split_box(_clamp_sizes(gt_boxes))
        xa, ya, za = torch.split(points, 1, dim=-1)
        if self.use_mean_size:
            dxa, dya, dza = torch.split(self._class_sizes(gt_classes, gt_boxes), 1, dim=-1)
            diagonal = torch.sqrt(dxa ** 2 + dya ** 2)
            xt, yt, zt = (xg - xa) / diagonal, (yg - ya) / diagonal, (zg - za) / dza
            dxt, dyt, dzt = torch.log(dxg / dxa), torch.log(dyg / dya), torch.log(dzg / dza)
        else:
            xt, yt, zt = xg - xa, yg - ya, zg - za
            dxt, dyt, dzt = torch.log(dxg), torch.log(dyg), torch.log(dzg)
        return torch.cat([xt, yt, zt, dxt, dyt, dzt, torch.cos(rg), torch.sin(rg), *cgs], dim=-1)

    def decode_torch(self, box_encodings: torch.Tensor, points: torch.Tensor,
                     pred_classes: Optional[torch.Tensor] = None) -> torch.Tensor:
        """box_encodings: (N, 8 + C), points: (N, 3), pred_classes: (N,) 1-based -> boxes (N, 7 + C)."""
        xt, yt, zt, dxt, dyt, dzt, cost, sint, *cts = torch.split(box_encodings, 1, dim=-1)
        xa, ya, za = torch.split(points, 1, dim=-1)
        if self.use_mean_size:
            dxa, dya, dza = torch.split(self._class_sizes(pred_classes, box_encodings), 1, dim=-1)
            diagonal = torch.sqrt(dxa ** 2 + dya ** 2)
            xg, yg, zg = xt * diagonal + xa, yt * diagonal + ya, zt * dza + za
            dxg, dyg, dzg = torch.exp(dxt) * dxa, torch.exp(dyt) * dya, torch.exp(dzt) * dza
        else:
            xg, yg, zg = xt + xa, yt + ya, zt + za
            dxg, dyg, dzg = torch.exp(dxt), torch.exp(dyt), torch.exp(dzt)
        rg = torch.atan2(sint, cost)
        return torch.cat([xg, yg, zg, dxg, dyg, dzg, rg, *cts], dim=-1)
