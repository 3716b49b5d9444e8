"""Anchor generation and anchor target assignment for the anchor heads."""
from .anchor_generator import AnchorGenerator
from .axis_aligned_target_assigner import AxisAlignedTargetAssigner

__all__ = [
    'AnchorGenerator',
    'AxisAlignedTargetAssigner',
]
