"""Training-time augmentations: GT sampling from a database and global transforms of points and boxes."""
