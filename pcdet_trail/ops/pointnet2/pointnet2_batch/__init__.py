"""PointNet++ ops and modules on padded batches (B, N, ...)."""
