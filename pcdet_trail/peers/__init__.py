"""The pre-training methods TraIL-Det is compared with (issue 35), each the pretext of its released code on this
project's backbones, views and transfer: `occupancy_mae`, `point_contrast`, `depth_contrast`."""
