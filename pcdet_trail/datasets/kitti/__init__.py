"""KITTI object detection in OpenPCDet's layout (`data/kitti/{ImageSets,training,testing}`)."""
