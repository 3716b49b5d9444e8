"""`TrailPretrain`: TraIL-Det self-supervised pre-training (paper §3) as an OpenPCDet detector.

The backbone chain of a fine-tuning detector is built under OpenPCDet's module names (`vfe`, `backbone_3d`,
`map_to_bev_module`, `backbone_2d`), so a pre-training checkpoint is an ordinary checkpoint whose backbone
keys load into SECONDNet / PVRCNN / CenterPoint (voxel chain) or PointRCNN (`BACKBONE_3D: PointNet2MSG`
alone). Everything after the backbone reads only the batch_dict contract:

* voxel chain: `spatial_features_2d` (B, C, H, W), stride = grid width / W (bilinear BEV sampling);
* point chain: `point_features` (M, C) and `point_coords` (M, 4) (3-NN inverse-distance interpolation);
* the paired views of `pcdet_trail/trail/views.py`: `points`, `trail_centers` (B, N, 3), b = 2·scene + view.

Forward: backbone -> proposals (neighbour pool, ball query K / r around the centres) -> features F at the
centre and its K neighbours -> TraIL rows of the K neighbours (PDD(k), resized to (K, W_t)) -> P* = F ⊕ TraIL
-> (optional input projection to D_MODEL) -> TraIL MAE (query = centre, keys/values from x_n - x_c) -> D&S head ->
IPD + ICS losses. `MODEL.TRAIL` keys (defaults in `TrailPretrainConfig`):

    NSAMPLE 16, RADIUS 1.0, NEIGHBOUR_POOL 65536,
    ENCODER mae (the TraIL MAE of trail/mae.py | proposalcontrast: ProposalContrast's one vector-attention layer
            with its relative-position MLP, trail/pc_encoder.py; width MAE.ATTN_CHANNELS, default D_MODEL / 4),
    DESCRIPTOR: {ENABLED True (False = ProposalContrast-style baseline, backbone features only), K 7,
                 LEXSORT True, NORMALIZE none, RING_RESTRICTED False (R-TraIL), NUM_BEAMS 64, RESIZE [16, 7],
                 CENTER_ROW mean (mean of the rows | first: row 0 of the ball, usually the centre's own row;
                 point-aligned without lexsort),
                 POINTS cloud (the points the TraIL is computed over: cloud = every point of the view within RADIUS,
                 the NSAMPLE nearest when there are more, the paper's "K points of the ball" | pool = the first
                 NSAMPLE of a ball query over the random neighbour pool | slots = the NSAMPLE neighbour slots),
                 NSAMPLE 256 (the cap of POINTS cloud / pool; the valid rows are resized to RESIZE),
                 ROWS rank (how the TraIL meets the neighbour tokens, trail/rows.py: rank | point | tokens)},
    HEALTH: {INTERVAL 50 (steps between shortcut measures, 0 = off), WARMUP 100 (steps before the "at chance"
             warning)} (trail/health.py, `ShortcutMonitor`),
    MAE: {D_MODEL null (= the width of P*, no input projection), ATTN_CHANNELS null (Q/K/V width D, = D_MODEL; the
          shipped cfgs use 128, ProposalContrast's encoder width C/4), NUM_LAYERS 3, NUM_HEADS 4 (1 = multi-head off), FFN_CHANNELS null
          (= 2 D_MODEL), DROPOUT 0.0, RELATIVE_TO input (x_n - x_c of the input | layer: of each layer's query)},
    HEAD: {HIDDEN 256, EMBED 128, NUM_PROTOTYPES 128},
    LOSS: {ALPHA 1.0, BETA 0.005, TEMPERATURE 0.1, EPSILON 0.03, ITERATIONS 3, ICS_TEMPERATURE null (= TEMPERATURE),
           IPD_FORM code (NT-Xent over both views, ProposalContrast's code) | paper (other view only)}.

Every step also logs the pre-training health scalars of `pcdet_trail/trail/health.py` (`health_emb_std`,
`health_rank`, `health_proto_entropy`, `health_on_plane`) and warns when the embedding collapses.

It has no predictions (`has_predictions = False`): a training run ends without the after-training
evaluation, and `forward` returns the loss in eval mode too.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, Optional, Tuple

import contextlib

import torch
import torch.nn as nn

from pcdet_trail.trail import proposals, transfer  # noqa: F401  (transfer registers the checkpoint rule)
from pcdet_trail.trail.descriptor import ring_index, trail_descriptor
from pcdet_trail.trail.embed import EMBED_MODES, TrailEmbed
from pcdet_trail.trail.heads import DSHead
from pcdet_trail.trail.health import (CollapseMonitor, ShortcutMonitor, health_scalars, shortcut_accuracies,
                                      view2_permutations)
from pcdet_trail.trail.losses import DSLoss
from pcdet_trail.trail.mae import TrailMAE
from pcdet_trail.trail.pc_encoder import ProposalContrastEncoder
from pcdet_trail.trail.rows import ROWS_MODES, point_rows
from pcdet_trail.utils.errors import ConfigError

from .pretrain_template import PretrainTemplate

_BLOCK_KEYS = {
    "": {"NSAMPLE", "RADIUS", "NEIGHBOUR_POOL", "ENCODER", "DESCRIPTOR", "MAE", "HEAD", "LOSS", "HEALTH"},
    "DESCRIPTOR": {"ENABLED", "K", "LEXSORT", "NORMALIZE", "RING_RESTRICTED", "NUM_BEAMS", "RESIZE", "CENTER_ROW",
                   "NSAMPLE", "POINTS", "ROWS", "BALL_SCALE", "POINT_SET", "EMBED", "EMBED_CHANNELS"},
    "HEALTH": {"INTERVAL", "WARMUP"},
    "MAE": {"D_MODEL", "ATTN_CHANNELS", "NUM_LAYERS", "NUM_HEADS", "FFN_CHANNELS", "DROPOUT", "RELATIVE_TO"},
    "HEAD": {"HIDDEN", "EMBED", "NUM_PROTOTYPES"},
    "LOSS": {"ALPHA", "BETA", "TEMPERATURE", "EPSILON", "ITERATIONS", "ICS_TEMPERATURE", "IPD_FORM"},
}


def _block(cfg: Optional[dict], name: str) -> dict:
    block = dict(cfg or {})
    unknown = sorted(set(block) - _BLOCK_KEYS[name])
    where = "MODEL.TRAIL" + (f".{name}" if name else "")
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; known: {', '.join(sorted(_BLOCK_KEYS[name]))}")
    return block


@dataclass
class TrailPretrainConfig:
    nsample: int = 16
    radius: float = 1.0
    neighbour_pool: int = 65536
    encoder: str = "mae"
    use_trail: bool = True
    k: int = 7
    lexsort: bool = True
    normalize: str = "none"
    ring_restricted: bool = False
    num_beams: int = 64
    resize: Tuple[int, int] = (16, 7)
    center_row: str = "mean"
    desc_points: str = "cloud"  # what the TraIL is computed over: cloud | pool | slots
    desc_nsample: int = 256  # the cap of desc_points cloud / pool
    rows: str = "rank"  # how the TraIL meets the neighbour tokens (trail/rows.py)
    ball_scale: str = "view"  # the TraIL's ball in each view's metres (view) or the scene's (scene): BALL_SCALES
    point_set: str = "view"  # the TraIL over each view's points (view) or the points both views hold (shared)
    embed: str = "none"  # how the TraIL enters P*: as it is | bn (standardised) | mlp (trail/embed.py)
    embed_channels: int = 32
    health_interval: int = 50
    health_warmup: int = 100
    mae: Dict[str, Any] = field(default_factory=dict)
    head: Dict[str, Any] = field(default_factory=dict)
    loss: Dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_cfg(cls, cfg: Optional[dict]) -> "TrailPretrainConfig":
        top = _block(cfg, "")
        desc = _block(top.get("DESCRIPTOR"), "DESCRIPTOR")
        out = cls(nsample=int(top.get("NSAMPLE", 16)), radius=float(top.get("RADIUS", 1.0)),
                  neighbour_pool=int(top.get("NEIGHBOUR_POOL", 65536)), encoder=str(top.get("ENCODER", "mae")),
                  use_trail=bool(desc.get("ENABLED", True)), k=int(desc.get("K", 7)),
                  lexsort=bool(desc.get("LEXSORT", True)), normalize=str(desc.get("NORMALIZE", "none")),
                  ring_restricted=bool(desc.get("RING_RESTRICTED", False)),
                  num_beams=int(desc.get("NUM_BEAMS", 64)),
                  resize=tuple(int(x) for x in desc.get("RESIZE", (16, 7))),
                  center_row=str(desc.get("CENTER_ROW", "mean")),
                  desc_points=str(desc.get("POINTS", "cloud")),
                  desc_nsample=int(desc.get("NSAMPLE") or 256), rows=str(desc.get("ROWS", "rank")),
                  ball_scale=str(desc.get("BALL_SCALE", "view")), point_set=str(desc.get("POINT_SET", "view")),
                  embed=str(desc.get("EMBED", "none")), embed_channels=int(desc.get("EMBED_CHANNELS") or 32),
                  health_interval=int(_block(top.get("HEALTH"), "HEALTH").get("INTERVAL", 50)),
                  health_warmup=int(_block(top.get("HEALTH"), "HEALTH").get("WARMUP", 100)),
                  mae=_block(top.get("MAE"), "MAE"), head=_block(top.get("HEAD"), "HEAD"),
                  loss=_block(top.get("LOSS"), "LOSS"))
        out._check_descriptor()
        if out.encoder not in ENCODERS:
            raise ConfigError(f"MODEL.TRAIL.ENCODER: expected one of {list(ENCODERS)}, got {out.encoder!r}")
        if out.center_row not in ("mean", "first"):
            raise ConfigError(f"MODEL.TRAIL.DESCRIPTOR.CENTER_ROW: expected 'mean' or 'first', got {out.center_row!r}")
        if out.nsample < 2 or out.radius <= 0:
            raise ConfigError(f"MODEL.TRAIL: expected NSAMPLE >= 2 and RADIUS > 0, got {out.nsample}, {out.radius}")
        return out

    def _check_descriptor(self) -> None:
        where = "MODEL.TRAIL.DESCRIPTOR"
        if self.desc_points not in DESCRIPTOR_POINTS:
            raise ConfigError(f"{where}.POINTS: expected one of {list(DESCRIPTOR_POINTS)}, got {self.desc_points!r}")
        if self.rows not in ROWS_MODES:
            raise ConfigError(f"{where}.ROWS: expected one of {list(ROWS_MODES)}, got {self.rows!r}")
        if self.embed not in EMBED_MODES:
            raise ConfigError(f"{where}.EMBED: expected one of {list(EMBED_MODES)}, got {self.embed!r}")
        for key, value, modes in (("BALL_SCALE", self.ball_scale, BALL_SCALES), ("POINT_SET", self.point_set,
                                                                                 POINT_SETS)):
            if value not in modes:
                raise ConfigError(f"{where}.{key}: expected one of {list(modes)}, got {value!r}")
            if value != modes[0] and self.desc_points != "cloud":
                raise ConfigError(f"{where}.{key} {value} needs POINTS cloud (the ball over the view's points), got "
                                  f"POINTS {self.desc_points}")
        if len(self.resize) != 2 or (self.rows == "rank" and self.resize[0] != self.nsample):
            raise ConfigError(f"{where}.RESIZE: expected [rows, width] with rows = NSAMPLE={self.nsample} for ROWS "
                              f"rank (one TraIL row per neighbour slot), got {list(self.resize)}")
        if self.rows == "point" and self.resize[1] != self.k:
            raise ConfigError(f"{where}.RESIZE: ROWS point gives each neighbour its own k={self.k} distances; "
                              f"expected width {self.k}, got {list(self.resize)}")
        if self.desc_points != "slots" and (self.desc_nsample < 2 or not self.lexsort):
            raise ConfigError(f"{where}: POINTS {self.desc_points} needs NSAMPLE >= 2 and LEXSORT True (its rows are "
                              f"rank-aligned, not slot-aligned), got NSAMPLE {self.desc_nsample}, LEXSORT {self.lexsort}")
        if self.rows == "tokens" and self.encoder == "proposalcontrast":
            raise ConfigError(f"{where}.ROWS tokens: the rows have no position, and ENCODER proposalcontrast needs one "
                              f"per neighbour; use ROWS rank / point or ENCODER mae")

    @property
    def rows_are_tokens(self) -> bool:
        """ROWS tokens with the TraIL on: the RESIZE rows are the neighbour tokens, not the NSAMPLE slots."""
        return self.use_trail and self.rows == "tokens"

    @property
    def tokens(self) -> int:
        """Neighbour tokens per proposal: the RESIZE rows (ROWS tokens) or the NSAMPLE slots."""
        return self.resize[0] if self.rows_are_tokens else self.nsample


ENCODERS = ("mae", "proposalcontrast")


@contextlib.contextmanager
def _kept_state(module: nn.Module):
    """Restores every parameter and buffer of `module` on exit (a pass without gradients may still move the
    BatchNorm statistics or renormalise weights in place)."""
    saved = {name: t.detach().clone() for name, t in module.state_dict().items()}
    try:
        yield
    finally:
        with torch.no_grad():
            for name, t in module.state_dict().items():
                t.copy_(saved[name])
DESCRIPTOR_POINTS = ("cloud", "pool", "slots")
# DESCRIPTOR.BALL_SCALE: `view` takes RADIUS in each view's own (scaled) metres, as ProposalContrast's ball query;
# `scene` takes RADIUS · s_b and divides the ball by s_b (s_b: the view's scale, from `lidar_aug_matrix`), so the two
# views' TraIL are the PDD of the same physical ball and a per-view scale no longer changes it
BALL_SCALES = ("view", "scene")
# DESCRIPTOR.POINT_SET: `view` = every point of the view; `shared` = the points both views of the scene hold (the
# views' independent dropout and range crop otherwise remove different points from the same ball)
POINT_SETS = ("view", "shared")


class TrailPretrain(PretrainTemplate):
    """Backbone + TraIL proposals + MAE + D&S losses; training returns ({'loss'}, tb_dict, disp_dict)."""

    def __init__(self, model_cfg, num_class: int, dataset):
        super().__init__(model_cfg=model_cfg, num_class=num_class, dataset=dataset)
        self.trail_cfg = TrailPretrainConfig.from_cfg(model_cfg.get("TRAIL", None))
        self._build_trail_modules(self.backbone_channels())
        self.collapse_monitor = CollapseMonitor()  # warns when the embedding collapses (trail/health.py)
        self.shortcut_monitor = ShortcutMonitor(self.trail_cfg.health_interval, self.trail_cfg.health_warmup)

    def _build_trail_modules(self, channels: int) -> None:
        cfg = self.trail_cfg
        self.trail_embed = TrailEmbed(cfg.embed if cfg.use_trail else "none", cfg.resize[1], cfg.embed_channels)
        in_channels = channels + (self.trail_embed.out_channels if cfg.use_trail else 0)
        d_model = int(cfg.mae.get("D_MODEL") or in_channels)  # default: P* enters the MAE as it is
        self.trail_input = nn.Identity() if in_channels == d_model else nn.Linear(in_channels, d_model)
        self._build_encoder(d_model)
        self.trail_head = DSHead(d_model, hidden=int(cfg.head.get("HIDDEN", 256)),
                                 embed=int(cfg.head.get("EMBED", 128)),
                                 num_prototypes=int(cfg.head.get("NUM_PROTOTYPES", 128)))
        self.trail_loss = DSLoss(alpha=float(cfg.loss.get("ALPHA", 1.0)), beta=float(cfg.loss.get("BETA", 0.005)),
                                 temperature=float(cfg.loss.get("TEMPERATURE", 0.1)),
                                 epsilon=float(cfg.loss.get("EPSILON", 0.03)),
                                 iterations=int(cfg.loss.get("ITERATIONS", 3)),
                                 ics_temperature=cfg.loss.get("ICS_TEMPERATURE", None),
                                 ipd_form=str(cfg.loss.get("IPD_FORM", "code")))

    def _build_encoder(self, d_model: int) -> None:
        """`trail_mae` (ENCODER mae, the TraIL MAE) or `trail_pc_encoder` (ENCODER proposalcontrast)."""
        mae = self.trail_cfg.mae
        if self.trail_cfg.encoder == "proposalcontrast":  # ProposalContrast's vector attention with its position term
            self.trail_pc_encoder = ProposalContrastEncoder(d_model, attn_channels=mae.get("ATTN_CHANNELS", None))
            return
        self.trail_mae = TrailMAE(d_model, num_layers=int(mae.get("NUM_LAYERS", 3)),
                                  num_heads=int(mae.get("NUM_HEADS", 4)), ffn_channels=mae.get("FFN_CHANNELS", None),
                                  dropout=float(mae.get("DROPOUT", 0.0)),
                                  relative_to=str(mae.get("RELATIVE_TO", "input")),
                                  attn_channels=mae.get("ATTN_CHANNELS", None))

    # ------------------------------------------------------------------------------------------ stages
    def group(self, batch_dict: dict) -> Dict[str, torch.Tensor]:
        """Neighbour pool + ball query: {'centers' (B, N, 3), 'pool_xyz' (B, P, 3), 'idx', 'valid' (B, N, K),
        'neighbours' (B, N, K, 3)}."""
        if "trail_centers" not in batch_dict:
            raise ValueError("TrailPretrain: batch_dict has no 'trail_centers'; set DATA_CONFIG.TRAIL_VIEWS "
                             "(paired views) in the pre-training cfg")
        centers = batch_dict["trail_centers"].float()  # (B, N, 3)
        batch_size = centers.shape[0]
        if batch_size % 2:
            raise ValueError(f"TrailPretrain: expected 2 views per scene (an even batch), got {batch_size}")
        pool_xyz, _ = proposals.neighbour_pool(batch_dict["points"], batch_size, self.trail_cfg.neighbour_pool,
                                               centers)
        idx, valid = proposals.group_proposals(pool_xyz, centers, self.trail_cfg.radius, self.trail_cfg.nsample)
        group = {"centers": centers, "pool_xyz": pool_xyz, "idx": idx, "valid": valid,
                 "neighbours": proposals.gather_points(pool_xyz, idx)}
        if self.trail_cfg.use_trail:
            group.update(self.trail_ball(batch_dict, group))
        return group

    def trail_ball(self, batch_dict: dict, group: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
        """The points the TraIL is computed over (DESCRIPTOR.POINTS): {'trail_points' (B, N, K_t, 3),
        'trail_valid' (B, N, K_t), 'trail_rings' (B, N, K_t) with RING_RESTRICTED}. The 16 slots of a random pool
        are a random subset of the ball, drawn again in each view, and so is their PDD
        (benchmarks/pretext_shortcut.py); `cloud` takes the nearest points of the whole view instead."""
        cfg, centers = self.trail_cfg, group["centers"]
        if cfg.desc_points == "cloud":
            scales = self.ball_scales(batch_dict, centers.shape[0])  # (B,)
            keep = None
            if cfg.point_set == "shared":
                keep = proposals.points_in_both_views(self._point_index(batch_dict), batch_dict["points"][:, 0].long(),
                                                      centers.shape[0])
            xyz, valid, rows = proposals.ball_points(batch_dict["points"], centers.shape[0], centers,
                                                     cfg.radius * scales, cfg.desc_nsample, keep=keep)
            out = {"trail_points": xyz / scales[:, None, None, None], "trail_valid": valid, "trail_scales": scales}
            if cfg.ring_restricted:  # rings over each view's own points
                rings = torch.zeros(batch_dict["points"].shape[0], dtype=torch.long, device=xyz.device)
                for b in range(centers.shape[0]):
                    in_frame = batch_dict["points"][:, 0].long() == b
                    rings[in_frame] = ring_index(batch_dict["points"][in_frame, 1:4], num_beams=cfg.num_beams)
                out["trail_rings"] = rings[rows]
            return out
        idx, valid, pool = group["idx"], group["valid"], group["pool_xyz"]
        if cfg.desc_points == "pool":  # the first K_t points of the pool's ball (storage order)
            idx, valid = proposals.group_proposals(pool, centers, cfg.radius, cfg.desc_nsample)
        out = {"trail_points": proposals.gather_points(pool, idx), "trail_valid": valid}
        if cfg.ring_restricted:  # rings over each view's neighbour pool (its centres + a random point subset)
            rings = torch.stack([ring_index(frame, num_beams=cfg.num_beams) for frame in pool])  # (B, P)
            out["trail_rings"] = torch.gather(rings, 1, idx.reshape(idx.shape[0], -1)).reshape(idx.shape)
        return out

    def ball_scales(self, batch_dict: dict, batch_size: int) -> torch.Tensor:
        """(B,) what a view's metres are divided by for the TraIL: 1, or with BALL_SCALE scene the view's scale."""
        if self.trail_cfg.ball_scale == "view":
            return torch.ones(batch_size, device=batch_dict["points"].device)
        if "lidar_aug_matrix" not in batch_dict:
            raise ValueError("TrailPretrain: MODEL.TRAIL.DESCRIPTOR.BALL_SCALE scene needs batch_dict "
                             "'lidar_aug_matrix' (the paired views set it, DATA_CONFIG.TRAIL_VIEWS)")
        matrix = torch.as_tensor(batch_dict["lidar_aug_matrix"], device=batch_dict["points"].device)
        return proposals.view_scales(matrix.reshape(batch_size, 4, 4))

    @staticmethod
    def _point_index(batch_dict: dict) -> torch.Tensor:
        if "trail_point_index" not in batch_dict:
            raise ValueError("TrailPretrain: MODEL.TRAIL.DESCRIPTOR.POINT_SET shared needs batch_dict "
                             "'trail_point_index' (the paired views set it, DATA_CONFIG.TRAIL_VIEWS)")
        return torch.as_tensor(batch_dict["trail_point_index"], device=batch_dict["points"].device).long()

    def trail_rows(self, group: Dict[str, torch.Tensor]) -> Tuple[torch.Tensor, torch.Tensor]:
        """TraIL of each ball (computed over `trail_ball`'s points, resized to RESIZE): the rows that meet the
        neighbour tokens (B, N, T, W_t) (DESCRIPTOR.ROWS, trail/rows.py) and the centre row (B, N, W_t)."""
        cfg = self.trail_cfg
        batch, num, nsample, _ = group["neighbours"].shape
        points, valid = group["trail_points"], group["trail_valid"]  # (B, N, K_t, 3), (B, N, K_t)
        sample = points.shape[2]  # K_t
        rings = group.get("trail_rings")
        ring_ids = None if rings is None else rings.reshape(batch * num, sample)
        with torch.no_grad():  # with lexsort, the valid rows are stretched to RESIZE[0] (rank-aligned rows)
            trail = trail_descriptor(points.reshape(batch * num, sample, 3), valid.reshape(batch * num, sample),
                                     k=cfg.k, lexsort=cfg.lexsort, normalize=cfg.normalize, ring_ids=ring_ids,
                                     out_size=cfg.resize, radius=cfg.radius)  # (B*N, R, W_t)
            trail = trail.reshape(batch, num, cfg.resize[0], cfg.resize[1])
            centre = trail.mean(dim=2) if cfg.center_row == "mean" else trail[:, :, 0]
            if cfg.rows == "point":  # each neighbour slot's own row within the ball
                slots = group["neighbours"] / group.get("trail_scales", torch.ones(batch))[:, None, None, None]
                own = point_rows(slots.reshape(batch * num, nsample, 3),
                                 points.reshape(batch * num, sample, 3), valid.reshape(batch * num, sample), cfg.k)
                trail = own.reshape(batch, num, nsample, cfg.k) * group["valid"][..., None]
                if cfg.normalize == "radius":
                    trail = trail / cfg.radius
                elif cfg.normalize == "proposal_max":
                    trail = trail / trail.flatten(2).amax(-1).clamp_min(1e-12)[..., None, None]
        return trail, centre

    def backbone_proposal_features(self, batch_dict: dict,
                                   group: Dict[str, torch.Tensor]) -> Tuple[torch.Tensor, torch.Tensor]:
        """Backbone features F at the centres (B, N, C) and at their T neighbour tokens (B, N, T, C): the K slots,
        or with ROWS tokens the centre's feature once per TraIL row."""
        batch, num, nsample, _ = group["neighbours"].shape
        if self.trail_cfg.rows_are_tokens:  # the rows are the neighbours
            centre = self.sample_features(batch_dict, group["centers"])  # (B, N, C)
            return centre, centre[:, :, None].expand(-1, -1, self.trail_cfg.tokens, -1)
        query = torch.cat([group["centers"][:, :, None], group["neighbours"]], dim=2)  # (B, N, 1 + K, 3)
        feats = self.sample_features(batch_dict, query.reshape(batch, -1, 3)).reshape(batch, num, 1 + nsample, -1)
        return feats[:, :, 0], feats[:, :, 1:]

    def token_valid(self, group: Dict[str, torch.Tensor]) -> torch.Tensor:
        """(B, N, T) bool: which neighbour tokens exist (every resized row with ROWS tokens)."""
        valid = group["valid"]
        if not self.trail_cfg.rows_are_tokens:
            return valid
        return valid.new_ones(valid.shape[:2] + (self.trail_cfg.tokens,))

    def proposal_features(self, batch_dict: dict, group: Dict[str, torch.Tensor],
                          trail: Optional[Tuple[torch.Tensor, torch.Tensor]],
                          backbone: Optional[Tuple[torch.Tensor, torch.Tensor]] = None
                          ) -> Tuple[torch.Tensor, torch.Tensor]:
        """P*: x_c (B*N, D), x_n (B*N, K, D) after the input projection (`backbone`: F if already sampled)."""
        x_c, x_n = backbone if backbone is not None else self.backbone_proposal_features(batch_dict, group)
        batch, num, tokens = x_n.shape[:3]
        if trail is not None:
            rows, centre = trail
            x_c = torch.cat([x_c, self.trail_embed(centre.to(x_c.dtype))], dim=-1)
            x_n = torch.cat([x_n, self.trail_embed(rows.to(x_n.dtype))], dim=-1)
        x_c, x_n = self.trail_input(x_c), self.trail_input(x_n)
        return x_c.reshape(batch * num, -1), x_n.reshape(batch * num, tokens, -1)

    def embed(self, x_c: torch.Tensor, x_n: torch.Tensor, valid: torch.Tensor, batch: int,
              rel_pos: Optional[torch.Tensor] = None):
        """Encoder + D&S head: z, s with rows ordered (scene, view, proposal): (S, 2, N, E), (S, 2, N, P).
        `rel_pos` (B*N, K, 3) = centre - neighbour, needed by ENCODER proposalcontrast."""
        mask = valid.reshape(x_c.shape[0], -1)
        if self.trail_cfg.encoder == "proposalcontrast":
            if rel_pos is None:
                raise ValueError("TrailPretrain.embed: ENCODER proposalcontrast needs rel_pos (centre - neighbour)")
            y = self.trail_pc_encoder(x_c, x_n, rel_pos, mask)  # (B*N, D)
        else:
            y = self.trail_mae(x_c, x_n, mask)  # (B*N, D)
        z, s = self.trail_head(y)
        return z.reshape(batch // 2, 2, -1, z.shape[-1]), s.reshape(batch // 2, 2, -1, s.shape[-1])

    def compute_loss(self, z: torch.Tensor, s: torch.Tensor) -> Tuple[torch.Tensor, dict]:
        """IPD + ICS over all scenes of the batch (views 1 and 2 paired row by row)."""
        z1, z2 = z[:, 0].reshape(-1, z.shape[-1]), z[:, 1].reshape(-1, z.shape[-1])  # (S*N, E)
        s1, s2 = s[:, 0].reshape(-1, s.shape[-1]), s[:, 1].reshape(-1, s.shape[-1])
        return self.trail_loss(z1, z2, s1, s2)

    # ----------------------------------------------------------------------------------------- forward
    def forward(self, batch_dict: dict):
        """({'loss': loss}, tb_dict, disp_dict), in training and in eval mode (there are no predictions)."""
        batch_dict = self.run_backbone(batch_dict)
        group = self.group(batch_dict)
        trail = self.trail_rows(group) if self.trail_cfg.use_trail else None
        backbone = self.backbone_proposal_features(batch_dict, group)
        inputs = self.pretext_inputs(group, trail, backbone)
        shortcut = {}
        if self.training and self.shortcut_monitor.due():  # before the step's own pass: that one is differentiated
            shortcut = self.shortcut_scalars(batch_dict, group, inputs)
        z, s = self.embed_inputs(batch_dict, group, inputs)
        loss, tb_dict = self.compute_loss(z, s)
        tb_dict = {k: (v.item() if isinstance(v, torch.Tensor) else v) for k, v in tb_dict.items()}
        tb_dict["trail_valid_neighbours"] = group["valid"].float().sum(-1).mean().item()
        tb_dict.update(health_scalars(z.reshape(-1, z.shape[-1]), s.reshape(-1, s.shape[-1]),
                                      backbone[0].reshape(-1, backbone[0].shape[-1]),
                                      batch_dict.get("trail_center_on_plane", None)))
        if self.training:
            self.collapse_monitor.update(tb_dict)
            if shortcut:
                tb_dict.update(shortcut)
                self.shortcut_monitor.update(tb_dict)
        return {"loss": loss}, tb_dict, {}

    # ----------------------------------------------------------------------------------------- health
    def pretext_inputs(self, group: Dict[str, torch.Tensor], trail: Optional[Tuple[torch.Tensor, torch.Tensor]],
                       backbone: Tuple[torch.Tensor, torch.Tensor]) -> Dict[str, torch.Tensor]:
        """What the encoder sees, by input group, each (B, N, ...): backbone 'x_c', 'x_n'; geometry 'valid',
        'rel_pos' (centre - neighbour, None with ROWS tokens) and the TraIL 'rows', 'centre_row'."""
        inputs = {"x_c": backbone[0], "x_n": backbone[1], "valid": self.token_valid(group)}
        if not self.trail_cfg.rows_are_tokens:
            inputs["rel_pos"] = group["centers"][:, :, None] - group["neighbours"]  # (B, N, K, 3)
        if trail is not None:
            inputs["rows"], inputs["centre_row"] = trail
        return inputs

    def embed_inputs(self, batch_dict: dict, group: Dict[str, torch.Tensor],
                     inputs: Dict[str, torch.Tensor]) -> Tuple[torch.Tensor, torch.Tensor]:
        """`pretext_inputs` -> z, s of `embed`."""
        trail = (inputs["rows"], inputs["centre_row"]) if "rows" in inputs else None
        x_c, x_n = self.proposal_features(batch_dict, group, trail, (inputs["x_c"], inputs["x_n"]))
        rel_pos = inputs.get("rel_pos")
        if rel_pos is not None:
            rel_pos = rel_pos.reshape(x_n.shape[0], x_n.shape[1], 3)
        return self.embed(x_c, x_n, inputs["valid"], group["centers"].shape[0], rel_pos)

    def shortcut_scalars(self, batch_dict: dict, group: Dict[str, torch.Tensor],
                         inputs: Dict[str, torch.Tensor]) -> Dict[str, float]:
        """IPD accuracy with view 2's geometry, then its backbone features, permuted (trail/health.py). The head's
        state (BatchNorm statistics, the prototypes it renormalises in place) is restored afterwards, so training
        does not change with INTERVAL."""
        batch, num = group["centers"].shape[:2]
        perms = view2_permutations(batch, num, self.shortcut_monitor.step, group["centers"].device)
        geometry = {k: v for k, v in inputs.items() if k in ("valid", "rel_pos", "rows", "centre_row")}
        features = {"x_c": inputs["x_c"], "x_n": inputs["x_n"]}

        def accuracy(permuted: Dict[str, torch.Tensor]) -> float:
            with _kept_state(self.trail_head), _kept_state(self.trail_embed):
                z, s = self.embed_inputs(batch_dict, group, permuted)
                return self.compute_loss(z, s)[1]["ipd_acc"]

        out = shortcut_accuracies(accuracy, geometry, features, perms)
        out["ipd_acc_chance"] = 100.0 / max(1, batch * num - 1)  # one positive among the 2N - 1 other rows
        return out
