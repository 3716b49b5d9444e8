"""PointNet++ ops and modules on stacked frames (N1 + N2 + ..., ...) with per-frame counts."""
