# Waymo frames aligned to KITTI's LiDAR frame, for pre-training on Waymo a backbone that is fine-tuned on KITTI
# (cfgs/trail_models/*_waymo_to_kitti.yaml). The rules per dataset pair (docs/trail_method.md, "Across datasets"):
# * height: DATA_CONFIG.SHIFT_COOR (ST3D's key) moves every point by [0, 0, -1.73] m: Waymo's vehicle frame has
#   the road at z = 0, KITTI's Velodyne sits 1.73 m above it, so the road is at z = -1.73 as in KITTI;
# * point features: KITTI's x, y, z, intensity (Waymo's elongation is not used), so the first layer of the
#   backbone has KITTI's input channels;
# * intensity: as the loaders give it, not rescaled (OpenPCDet's Waymo converter stores tanh of the raw value, in
#   [0, 1); KITTI's reflectance is in [0, 1]);
# * range: KITTI's z extent [-3, 1] (after the shift), so HeightCompression's BEV channels match the KITTI cfgs.
_BASE_CONFIG_: cfgs/dataset_configs/waymo_dataset.yaml

SHIFT_COOR: [0.0, 0.0, -1.73]
POINT_CLOUD_RANGE: [-70.4, -70.4, -3, 70.4, 70.4, 1]

POINT_FEATURE_ENCODING: {
    encoding_type: absolute_coordinates_encoding,
    used_feature_list: ['x', 'y', 'z', 'intensity'],
    src_feature_list: ['x', 'y', 'z', 'intensity', 'elongation'],
}
