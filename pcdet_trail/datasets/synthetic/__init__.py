"""A LiDAR simulator writing KITTI and Waymo (OpenPCDet processed) layouts: `python -m pcdet_trail.datasets.synthetic`.

Modules: `scene` (street layout and objects), `raycast` (ray grid vs ground, boxes, cylinders), `sensor`
(LiDAR models and the measurement model), `kitti_writer` / `waymo_writer` (file layouts), `png`.
"""
