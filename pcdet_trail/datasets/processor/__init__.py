"""Per-sample processing after augmentation: range masking, shuffling, sampling, voxelisation, feature encoding."""
