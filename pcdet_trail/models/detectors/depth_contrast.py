"""`DepthContrastPretrain`: DepthContrast's scene-level MoCo pre-training of a detector's backbone on two views of
each sweep (`DATA_CONFIG.TRAIL_VIEWS` with `VIEW_AUG.CUBOID_CROP` / `CUBOID_DROP`; `pcdet_trail/peers/depth_contrast.py`
has the method, its release and where this departs from it).

`MODEL.DEPTH_CONTRAST` keys (defaults, the release's):

    TEMPERATURE 0.1, NUM_NEGATIVES 65536 (queue length), MOMENTUM 0.999, HIDDEN 128, EMBED 128, SYMMETRIC False

Forward: the query chain (backbone + global max pool + MLP) on both views (b = 2·scene + view); the key chain (a
momentum copy, no gradient) on both views after its update; InfoNCE of view 0's query against view 1's key and the
queue (and the reverse with SYMMETRIC); the keys then join the queue. Only the query chain's backbone is exported
(the key copy is `depth_contrast_key.*`, skipped on transfer).
"""
from __future__ import annotations

import copy

import torch
import torch.nn as nn
import torch.nn.functional as F

from pcdet_trail.peers.depth_contrast import KeyQueue, ProjectionMLP, global_max_pool, info_nce, momentum_update
from pcdet_trail.trail.health import embedding_std
from pcdet_trail.utils.errors import ConfigError

from .pretrain_template import PretrainTemplate

_KEYS = {"TEMPERATURE", "NUM_NEGATIVES", "MOMENTUM", "HIDDEN", "EMBED", "SYMMETRIC"}


class DepthContrastPretrain(PretrainTemplate):
    """Whole-scene instance discrimination with a momentum key encoder and a queue of negatives."""

    def __init__(self, model_cfg, num_class: int, dataset):
        super().__init__(model_cfg=model_cfg, num_class=num_class, dataset=dataset)
        block = self.pretext_block(model_cfg, "DEPTH_CONTRAST", _KEYS)
        self.temperature = float(block.get("TEMPERATURE", 0.1))
        self.momentum = float(block.get("MOMENTUM", 0.999))
        self.symmetric = bool(block.get("SYMMETRIC", False))
        queue = int(block.get("NUM_NEGATIVES", 65536))
        if self.temperature <= 0 or not 0.0 <= self.momentum < 1.0 or queue < 1:
            raise ConfigError(f"MODEL.DEPTH_CONTRAST: expected TEMPERATURE > 0, MOMENTUM in [0, 1), NUM_NEGATIVES "
                              f">= 1, got {self.temperature}, {self.momentum}, {queue}")
        embed = int(block.get("EMBED", 128))
        self.depth_contrast_head = ProjectionMLP(self.backbone_channels(), int(block.get("HIDDEN", 128)), embed)
        self.depth_contrast_key = nn.ModuleDict({"backbone": nn.ModuleList(copy.deepcopy(self.module_list)),
                                                 "head": copy.deepcopy(self.depth_contrast_head)})
        for p in self.depth_contrast_key.parameters():
            p.requires_grad_(False)
        self.depth_contrast_queue = KeyQueue(queue, embed)

    def embed(self, batch_dict: dict, backbone, head: nn.Module) -> torch.Tensor:
        """(B, E) L2-normalised scene embeddings of every view of the batch."""
        for module in backbone:
            batch_dict = module(batch_dict)
        return F.normalize(head(global_max_pool(batch_dict)), dim=1)

    def forward(self, batch_dict: dict):
        batch_size = int(batch_dict["batch_size"])
        if batch_size % 2:
            raise ValueError(f"DepthContrastPretrain: expected 2 views per scene (an even batch, "
                             f"DATA_CONFIG.TRAIL_VIEWS), got {batch_size}")
        key_dict = dict(batch_dict)  # the backbones replace batch_dict entries, they do not edit them in place
        query = self.embed(batch_dict, self.module_list, self.depth_contrast_head)  # (B, E)
        with torch.no_grad():
            if self.training:
                momentum_update(self.depth_contrast_key, self._query_chain_pair(), self.momentum)
            key = self.embed(key_dict, self.depth_contrast_key["backbone"], self.depth_contrast_key["head"])
        q0, q1, k0, k1 = query[0::2], query[1::2], key[0::2], key[1::2]
        negatives = self.depth_contrast_queue.keys.clone()
        loss, tb_dict = info_nce(q0, k1, negatives, self.temperature)
        if self.symmetric:
            loss_rev, tb_rev = info_nce(q1, k0, negatives, self.temperature)
            loss = (loss + loss_rev) / 2
            tb_dict = {k: (v + tb_rev[k]) / 2 for k, v in tb_dict.items()}
        if self.training:
            self.depth_contrast_queue.push(torch.cat([k1, k0]) if self.symmetric else k1)
        tb_dict.update({"loss_nce": loss.item(),
                        "health_emb_std": embedding_std(torch.cat([query.detach(), negatives[:256]]))})
        return {"loss": loss}, tb_dict, {}

    def _query_chain_pair(self) -> nn.ModuleDict:
        """The query modules in the key ModuleDict's order, so parameters zip one to one."""
        return nn.ModuleDict({"backbone": nn.ModuleList(self.module_list), "head": self.depth_contrast_head})
