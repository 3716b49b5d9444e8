"""The Waymo Open Dataset messages this converter reads, built from their field numbers at import time.

Names, numbers and types follow waymo-open-dataset's `waymo_open_dataset/dataset.proto` and `label.proto`
(package `waymo.open_dataset`); fields OpenPCDet's converter never reads (keypoints, map features, camera
segmentation, scene flow) are left out, and the parser keeps them as unknown fields. The descriptors live in a
private pool, so no `protoc` step is needed and a real `waymo_open_dataset` imported beside this one does not
clash with it.

    frame = protos.Frame.FromString(record_bytes)
"""
from __future__ import annotations

from typing import Dict, List, Sequence, Tuple

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

_F = descriptor_pb2.FieldDescriptorProto
_OPT, _REP = _F.LABEL_OPTIONAL, _F.LABEL_REPEATED
_SCALARS = {"double": _F.TYPE_DOUBLE, "float": _F.TYPE_FLOAT, "int32": _F.TYPE_INT32, "int64": _F.TYPE_INT64,
            "bool": _F.TYPE_BOOL, "string": _F.TYPE_STRING, "bytes": _F.TYPE_BYTES}
PACKAGE = "waymo.open_dataset"

# (name, number, type, repeated, packed); a type that is not a scalar names a message or, with "enum:", an enum
Field = Tuple[str, int, str, bool, bool]


def _opt(name: str, number: int, type_name: str) -> Field:
    return name, number, type_name, False, False


def _rep(name: str, number: int, type_name: str, packed: bool = False) -> Field:
    return name, number, type_name, True, packed


# message name (nested with dots) -> fields; enums below. Field numbers are upstream's.
LABEL_MESSAGES: Dict[str, List[Field]] = {
    "Label": [_opt("box", 1, "Label.Box"), _opt("metadata", 2, "Label.Metadata"), _opt("type", 3, "enum:Label.Type"),
              _opt("id", 4, "string"), _opt("detection_difficulty_level", 5, "enum:Label.DifficultyLevel"),
              _opt("tracking_difficulty_level", 6, "enum:Label.DifficultyLevel"),
              _opt("num_lidar_points_in_box", 7, "int32"), _opt("association", 10, "Label.Association"),
              _opt("most_visible_camera_name", 11, "string"), _opt("camera_synced_box", 12, "Label.Box"),
              _opt("num_top_lidar_points_in_box", 13, "int32")],
    "Label.Box": [_opt("center_x", 1, "double"), _opt("center_y", 2, "double"), _opt("center_z", 3, "double"),
                  _opt("width", 4, "double"), _opt("length", 5, "double"), _opt("height", 6, "double"),
                  _opt("heading", 7, "double")],
    "Label.Metadata": [_opt("speed_x", 1, "double"), _opt("speed_y", 2, "double"), _opt("accel_x", 3, "double"),
                       _opt("accel_y", 4, "double"), _opt("speed_z", 5, "double"), _opt("accel_z", 6, "double")],
    "Label.Association": [_opt("laser_object_id", 1, "string")],
    "Polygon2dProto": [_rep("x", 1, "double"), _rep("y", 2, "double"), _opt("id", 3, "string")],
}
LABEL_ENUMS: Dict[str, Sequence[str]] = {
    "Label.Box.Type": ("TYPE_UNKNOWN", "TYPE_3D", "TYPE_2D", "TYPE_AA_2D"),
    "Label.Type": ("TYPE_UNKNOWN", "TYPE_VEHICLE", "TYPE_PEDESTRIAN", "TYPE_SIGN", "TYPE_CYCLIST"),
    "Label.DifficultyLevel": ("UNKNOWN", "LEVEL_1", "LEVEL_2"),
}
DATASET_MESSAGES: Dict[str, List[Field]] = {
    "MatrixShape": [_rep("dims", 1, "int32")],
    "MatrixFloat": [_rep("data", 1, "float", packed=True), _opt("shape", 2, "MatrixShape")],
    "MatrixInt32": [_rep("data", 1, "int32", packed=True), _opt("shape", 2, "MatrixShape")],
    "CameraName": [],
    "LaserName": [],
    "Transform": [_rep("transform", 1, "double")],
    "Velocity": [_opt("v_x", 1, "float"), _opt("v_y", 2, "float"), _opt("v_z", 3, "float"),
                 _opt("w_x", 4, "double"), _opt("w_y", 5, "double"), _opt("w_z", 6, "double")],
    "CameraCalibration": [_opt("name", 1, "enum:CameraName.Name"), _rep("intrinsic", 2, "double"),
                          _opt("extrinsic", 3, "Transform"), _opt("width", 4, "int32"), _opt("height", 5, "int32"),
                          _opt("rolling_shutter_direction", 6,
                               "enum:CameraCalibration.RollingShutterReadOutDirection")],
    "LaserCalibration": [_opt("name", 1, "enum:LaserName.Name"), _rep("beam_inclinations", 2, "double"),
                         _opt("beam_inclination_min", 3, "double"), _opt("beam_inclination_max", 4, "double"),
                         _opt("extrinsic", 5, "Transform")],
    "Context": [_opt("name", 1, "string"), _rep("camera_calibrations", 2, "CameraCalibration"),
                _rep("laser_calibrations", 3, "LaserCalibration"), _opt("stats", 4, "Context.Stats")],
    "Context.Stats": [_rep("laser_object_counts", 1, "Context.Stats.ObjectCount"), _opt("time_of_day", 2, "string"),
                      _opt("location", 3, "string"), _opt("weather", 4, "string"),
                      _rep("camera_object_counts", 5, "Context.Stats.ObjectCount")],
    "Context.Stats.ObjectCount": [_opt("type", 1, "enum:Label.Type"), _opt("count", 2, "int32")],
    "RangeImage": [_opt("range_image", 1, "MatrixFloat"), _opt("range_image_compressed", 2, "bytes"),
                   _opt("camera_projection_compressed", 3, "bytes"), _opt("range_image_pose_compressed", 4, "bytes"),
                   _opt("range_image_flow_compressed", 5, "bytes"),
                   _opt("segmentation_label_compressed", 6, "bytes")],
    "CameraImage": [_opt("name", 1, "enum:CameraName.Name"), _opt("image", 2, "bytes"), _opt("pose", 3, "Transform"),
                    _opt("velocity", 4, "Velocity"), _opt("pose_timestamp", 5, "double"),
                    _opt("shutter", 6, "double"), _opt("camera_trigger_time", 7, "double"),
                    _opt("camera_readout_done_time", 8, "double")],
    "CameraLabels": [_opt("name", 1, "enum:CameraName.Name"), _rep("labels", 2, "Label")],
    "Laser": [_opt("name", 1, "enum:LaserName.Name"), _opt("ri_return1", 2, "RangeImage"),
              _opt("ri_return2", 3, "RangeImage")],
    "Frame": [_opt("context", 1, "Context"), _opt("timestamp_micros", 2, "int64"), _opt("pose", 3, "Transform"),
              _rep("images", 4, "CameraImage"), _rep("lasers", 5, "Laser"), _rep("laser_labels", 6, "Label"),
              _rep("no_label_zones", 7, "Polygon2dProto"), _rep("camera_labels", 8, "CameraLabels"),
              _rep("projected_lidar_labels", 9, "CameraLabels")],
}
DATASET_ENUMS: Dict[str, Sequence[str]] = {
    "CameraName.Name": ("UNKNOWN", "FRONT", "FRONT_LEFT", "FRONT_RIGHT", "SIDE_LEFT", "SIDE_RIGHT", "REAR_LEFT",
                        "REAR", "REAR_RIGHT"),
    "LaserName.Name": ("UNKNOWN", "TOP", "FRONT", "SIDE_LEFT", "SIDE_RIGHT", "REAR"),
    "CameraCalibration.RollingShutterReadOutDirection": ("UNKNOWN", "TOP_TO_BOTTOM", "LEFT_TO_RIGHT",
                                                         "BOTTOM_TO_TOP", "RIGHT_TO_LEFT", "GLOBAL_SHUTTER"),
}


def _field_proto(field: Field) -> descriptor_pb2.FieldDescriptorProto:
    name, number, type_name, repeated, packed = field
    proto = _F(name=name, number=number, label=_REP if repeated else _OPT, json_name=_json_name(name))
    if type_name in _SCALARS:
        proto.type = _SCALARS[type_name]
    elif type_name.startswith("enum:"):
        proto.type, proto.type_name = _F.TYPE_ENUM, ".%s.%s" % (PACKAGE, type_name[5:])
    else:
        proto.type, proto.type_name = _F.TYPE_MESSAGE, ".%s.%s" % (PACKAGE, type_name)
    if packed:
        proto.options.packed = True
    return proto


def _json_name(name: str) -> str:
    head, *rest = name.split("_")
    return head + "".join(part[:1].upper() + part[1:] for part in rest)


def _container(file_proto: descriptor_pb2.FileDescriptorProto, dotted: str):
    """The DescriptorProto of `A.B.C` (nested types are created in definition order: parents first)."""
    parts = dotted.split(".")
    scope = file_proto.message_type
    message = None
    for part in parts:
        message = next(m for m in scope if m.name == part)
        scope = message.nested_type
    return message


def _file_proto(name: str, messages: Dict[str, List[Field]], enums: Dict[str, Sequence[str]],
                dependencies: Sequence[str] = ()) -> descriptor_pb2.FileDescriptorProto:
    file_proto = descriptor_pb2.FileDescriptorProto(name=name, package=PACKAGE, syntax="proto2",
                                                    dependency=list(dependencies))
    for dotted, fields in messages.items():
        parent, _, short = dotted.rpartition(".")
        scope = _container(file_proto, parent).nested_type if parent else file_proto.message_type
        scope.add(name=short).field.extend(_field_proto(f) for f in fields)
    for dotted, values in enums.items():
        parent, _, short = dotted.rpartition(".")
        scope = _container(file_proto, parent).enum_type if parent else file_proto.enum_type
        scope.add(name=short).value.extend(descriptor_pb2.EnumValueDescriptorProto(name=v, number=k)
                                           for k, v in enumerate(values))
    if name.endswith("dataset.proto"):
        _container(file_proto, "Frame").extension_range.add(start=1000, end=536870912)
    return file_proto


def _message_class(pool: descriptor_pool.DescriptorPool, full_name: str):
    descriptor = pool.FindMessageTypeByName(full_name)
    if hasattr(message_factory, "GetMessageClass"):  # protobuf >= 4.21
        return message_factory.GetMessageClass(descriptor)
    return message_factory.MessageFactory(pool).GetPrototype(descriptor)  # protobuf 3.20


POOL = descriptor_pool.DescriptorPool()
POOL.Add(_file_proto("waymo_open_dataset/label.proto", LABEL_MESSAGES, LABEL_ENUMS))
POOL.Add(_file_proto("waymo_open_dataset/dataset.proto", DATASET_MESSAGES, DATASET_ENUMS,
                     dependencies=["waymo_open_dataset/label.proto"]))

Frame = _message_class(POOL, PACKAGE + ".Frame")
MatrixFloat = _message_class(POOL, PACKAGE + ".MatrixFloat")
MatrixInt32 = _message_class(POOL, PACKAGE + ".MatrixInt32")

LASER_TOP = 1  # LaserName.TOP
LABEL_TYPE_NAMES = ("unknown", "Vehicle", "Pedestrian", "Sign", "Cyclist")  # OpenPCDet's WAYMO_CLASSES by Label.Type


def laser_name(number: int) -> str:
    """`TOP`, `FRONT`, ... for messages (the number itself when it is not a known laser)."""
    names = DATASET_ENUMS["LaserName.Name"]
    return names[number] if 0 <= number < len(names) else str(number)
