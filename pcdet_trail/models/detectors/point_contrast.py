"""`PointContrastPretrain`: PointContrast's hardest-contrastive pre-training of a detector's backbone on the paired
views of `DATA_CONFIG.TRAIL_VIEWS` (`pcdet_trail/peers/point_contrast.py` has the method, its release and where this
departs from it).

`MODEL.POINT_CONTRAST` keys (defaults, the release's):

    NUM_POS 1024, NUM_NEGATIVES 256 (per scene), POS_MARGIN 0.1 (on the squared distance), NEG_MARGIN 1.4,
    OUT_CHANNELS 32

Forward: backbone on both views (b = 2·scene + view) -> per scene, matched points (the same sweep point in both
views, `trail_point_index`) and candidates drawn -> backbone features F at those points -> Linear to OUT_CHANNELS,
L2-normalised -> hardest-contrastive loss, averaged over the scenes.
"""
from __future__ import annotations

from typing import List, Tuple

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from pcdet_trail.peers.point_contrast import hardest_contrastive_loss, sample_rows
from pcdet_trail.trail.health import embedding_std, effective_rank
from pcdet_trail.utils.errors import ConfigError

from .pretrain_template import PretrainTemplate

_KEYS = {"NUM_POS", "NUM_NEGATIVES", "POS_MARGIN", "NEG_MARGIN", "OUT_CHANNELS"}


def paired_view_rows(batch_dict: dict) -> Tuple[torch.Tensor, torch.Tensor]:
    """(batch index (M,), sweep index (M,)) of the points of a paired-views batch, with a clear error without."""
    if "trail_point_index" not in batch_dict:
        raise ValueError("PointContrastPretrain: batch_dict has no 'trail_point_index'; set DATA_CONFIG.TRAIL_VIEWS "
                         "(paired views) in the pre-training cfg")
    batch_size = int(batch_dict["batch_size"])
    if batch_size % 2:
        raise ValueError(f"PointContrastPretrain: expected 2 views per scene (an even batch), got {batch_size}")
    points = batch_dict["points"]
    index = torch.as_tensor(batch_dict["trail_point_index"], device=points.device).long()
    return points[:, 0].long(), index


class PointContrastPretrain(PretrainTemplate):
    """Matched points of two views pulled together, hardest other points pushed apart."""

    def __init__(self, model_cfg, num_class: int, dataset):
        super().__init__(model_cfg=model_cfg, num_class=num_class, dataset=dataset)
        block = self.pretext_block(model_cfg, "POINT_CONTRAST", _KEYS)
        self.num_pos, self.num_negatives = int(block.get("NUM_POS", 1024)), int(block.get("NUM_NEGATIVES", 256))
        self.pos_margin, self.neg_margin = float(block.get("POS_MARGIN", 0.1)), float(block.get("NEG_MARGIN", 1.4))
        if min(self.num_pos, self.num_negatives) < 1 or self.pos_margin < 0 or self.neg_margin <= 0:
            raise ConfigError(f"MODEL.POINT_CONTRAST: expected NUM_POS, NUM_NEGATIVES >= 1 and margins POS >= 0, "
                              f"NEG > 0, got {self.num_pos}, {self.num_negatives}, {self.pos_margin}, "
                              f"{self.neg_margin}")
        self.point_contrast_head = nn.Linear(self.backbone_channels(), int(block.get("OUT_CHANNELS", 32)))

    def point_features(self, batch_dict: dict, rows_per_view: List[torch.Tensor]) -> List[torch.Tensor]:
        """rows_per_view[b] (Q_b,) rows of `points` in view b -> their L2-normalised embeddings (Q_b, E)."""
        width = max(len(r) for r in rows_per_view)
        xyz = batch_dict["points"].new_zeros((len(rows_per_view), width, 3))
        for b, rows in enumerate(rows_per_view):
            xyz[b, :len(rows)] = batch_dict["points"][rows, 1:4]
        feats = self.sample_features(batch_dict, xyz)  # (B, Q, C)
        emb = F.normalize(self.point_contrast_head(feats), dim=-1)  # (B, Q, E)
        return [emb[b, :len(rows)] for b, rows in enumerate(rows_per_view)]

    def forward(self, batch_dict: dict):
        batch_idx, sweep_index = paired_view_rows(batch_dict)
        batch_dict = self.run_backbone(batch_dict)
        generator = self.pretext_generator()
        draws, rows_per_view = [], []
        for scene in range(int(batch_dict["batch_size"]) // 2):
            view_rows = [torch.nonzero(batch_idx == 2 * scene + v, as_tuple=False)[:, 0] for v in (0, 1)]
            draw = sample_rows(sweep_index[view_rows[0]], sweep_index[view_rows[1]], self.num_pos,
                               self.num_negatives, generator)
            draws.append((draw, view_rows))
            for v in (0, 1):  # anchors first, then candidates, as rows of `points`
                rows_per_view.append(view_rows[v][torch.cat([draw[f"anchor{v}"], draw[f"cand{v}"]])])
        embeddings = self.point_features(batch_dict, rows_per_view)
        pos_total, neg_total, logs = 0.0, 0.0, []
        for scene, (draw, view_rows) in enumerate(draws):
            num = len(draw["anchor0"])
            e0, e1 = embeddings[2 * scene], embeddings[2 * scene + 1]
            ids = [sweep_index[view_rows[v]] for v in (0, 1)]
            pos, neg, scalars = hardest_contrastive_loss(
                e0[:num], e1[:num], e0[num:], e1[num:], ids[0][draw["anchor0"]], ids[0][draw["cand0"]],
                ids[1][draw["cand1"]], self.pos_margin, self.neg_margin)
            pos_total, neg_total = pos_total + pos, neg_total + neg
            logs.append(scalars)
        scenes = len(draws)
        loss = (pos_total + neg_total) / scenes
        anchors = torch.cat([embeddings[2 * s][:len(d["anchor0"])] for s, (d, _) in enumerate(draws)])
        tb_dict = {k: float(np.mean([log[k] for log in logs])) for k in logs[0]}
        tb_dict.update({"loss_pos": float(pos_total.detach()) / scenes, "loss_neg": float(neg_total.detach()) / scenes,
                        "health_emb_std": embedding_std(anchors.detach()),
                        "health_rank": effective_rank(anchors.detach())})
        return {"loss": loss}, tb_dict, {}
