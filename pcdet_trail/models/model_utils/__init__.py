"""Helpers shared by heads and detectors: NMS wrappers, CenterNet utilities, post-processing."""
