"""TraIL-Det pre-training pieces: TraIL descriptor, proposals and views, TraIL MAE, D&S heads and losses."""
from .descriptor import resize_trail, ring_index, trail_descriptor  # noqa: F401
from .heads import DSHead  # noqa: F401
from .losses import DSLoss, ics_loss, ipd_loss, ipd_loss_paper, sinkhorn  # noqa: F401
from .mae import TrailMAE  # noqa: F401
