"""Waymo's raw segment files (TFRecords of Frame messages) to OpenPCDet's processed layout, without TensorFlow:
`tfrecord` + `crc32c` (framing), `protos` (the messages), `range_image` (points), `frame_info` (the pkl entry),
`convert` (segments, in parallel and resumable). Needs `protobuf`; `waymo_dataset.create_waymo_infos` calls it."""
