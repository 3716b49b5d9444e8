"""TensorBoard scalars without a hard dependency on tensorboard.

`create_summary_writer(log_dir)` returns `torch.utils.tensorboard.SummaryWriter` when the `tensorboard`
package is importable, else `ScalarEventWriter`, which writes the same TF event files itself:
tfrecord framing (uint64 length, masked crc32c of the length, payload, masked crc32c of the payload) around
`Event` protobufs encoded by hand (wall_time, step, file_version or summary{value{tag, simple_value}}).
`read_scalars` parses such files back (checking every crc), for tests and for the loss-curve plot.
"""
from __future__ import annotations

import importlib.util
import os
import socket
import struct
import time
from pathlib import Path
from typing import Dict, Iterator, List, Optional, Tuple, Union

PathLike = Union[str, Path]
_FILE_VERSION = b"brain.Event:2"


# ---------------------------------------------------------------------------------------------------------
# crc32c (Castagnoli) and tfrecord framing
# ---------------------------------------------------------------------------------------------------------
def _crc32c_table() -> List[int]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0x82F63B78 if crc & 1 else crc >> 1
        table.append(crc)
    return table


_CRC_TABLE = _crc32c_table()


def crc32c(data: bytes) -> int:
    crc = 0xFFFFFFFF
    for byte in data:
        crc = _CRC_TABLE[(crc ^ byte) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


def masked_crc32c(data: bytes) -> int:
    crc = crc32c(data)
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def frame_record(payload: bytes) -> bytes:
    header = struct.pack("<Q", len(payload))
    return header + struct.pack("<I", masked_crc32c(header)) + payload + struct.pack("<I", masked_crc32c(payload))


def iter_records(data: bytes, source: str = "<bytes>") -> Iterator[bytes]:
    """Payloads of a tfrecord byte string; a bad crc raises ValueError; a truncated tail is ignored."""
    offset = 0
    while offset + 12 <= len(data):
        header = data[offset:offset + 8]
        (length,) = struct.unpack("<Q", header)
        (header_crc,) = struct.unpack("<I", data[offset + 8:offset + 12])
        if header_crc != masked_crc32c(header):
            raise ValueError(f"{source}: corrupt tfrecord length crc at byte {offset}")
        end = offset + 12 + length + 4
        if end > len(data):
            return  # a writer killed mid-record leaves a partial tail; TensorBoard skips it too
        payload = data[offset + 12:offset + 12 + length]
        (payload_crc,) = struct.unpack("<I", data[end - 4:end])
        if payload_crc != masked_crc32c(payload):
            raise ValueError(f"{source}: corrupt tfrecord payload crc at byte {offset}")
        yield payload
        offset = end


# ---------------------------------------------------------------------------------------------------------
# protobuf wire format (only what Event / Summary need)
# ---------------------------------------------------------------------------------------------------------
def _varint(value: int) -> bytes:
    value &= (1 << 64) - 1  # int64 two's complement, as protobuf does for negative steps
    out = bytearray()
    while True:
        bits = value & 0x7F
        value >>= 7
        if value:
            out.append(bits | 0x80)
        else:
            out.append(bits)
            return bytes(out)


def _key(field: int, wire_type: int) -> bytes:
    return _varint((field << 3) | wire_type)


def _length_delimited(field: int, payload: bytes) -> bytes:
    return _key(field, 2) + _varint(len(payload)) + payload


def encode_scalar_event(tag: str, value: float, step: int, wall_time: float) -> bytes:
    """Event{wall_time=1: double, step=2: int64, summary=5: Summary{value=1: {tag=1, simple_value=2: float}}}."""
    summary_value = _length_delimited(1, tag.encode("utf-8")) + _key(2, 5) + struct.pack("<f", float(value))
    summary = _length_delimited(1, summary_value)
    return _key(1, 1) + struct.pack("<d", wall_time) + _key(2, 0) + _varint(int(step)) + _length_delimited(5, summary)


def encode_version_event(wall_time: float) -> bytes:
    return _key(1, 1) + struct.pack("<d", wall_time) + _length_delimited(3, _FILE_VERSION)


def _read_varint(buf: bytes, pos: int) -> Tuple[int, int]:
    result, shift = 0, 0
    while True:
        byte = buf[pos]
        pos += 1
        result |= (byte & 0x7F) << shift
        if not byte & 0x80:
            return result, pos
        shift += 7


def parse_fields(buf: bytes) -> List[Tuple[int, int, Union[int, bytes]]]:
    """(field, wire_type, value) triples of one message: varints as int, fixed/length-delimited as bytes."""
    fields, pos = [], 0
    while pos < len(buf):
        key, pos = _read_varint(buf, pos)
        field, wire_type = key >> 3, key & 7
        if wire_type == 0:
            value, pos = _read_varint(buf, pos)
        elif wire_type == 1:
            value, pos = buf[pos:pos + 8], pos + 8
        elif wire_type == 5:
            value, pos = buf[pos:pos + 4], pos + 4
        elif wire_type == 2:
            length, pos = _read_varint(buf, pos)
            value, pos = buf[pos:pos + length], pos + length
        else:
            raise ValueError(f"unsupported protobuf wire type {wire_type} (field {field})")
        fields.append((field, wire_type, value))
    return fields


def _signed64(value: int) -> int:
    return value - (1 << 64) if value >= 1 << 63 else value


def _scalar_from_value(value_msg: bytes) -> Tuple[Optional[str], Optional[float]]:
    """(tag, number) of a Summary.Value holding simple_value (2) or a scalar TensorProto (8)."""
    tag, number = None, None
    for field, _, raw in parse_fields(value_msg):
        if field == 1:
            tag = raw.decode("utf-8")
        elif field == 2:
            number = struct.unpack("<f", raw)[0]
        elif field == 8:  # TensorProto: float_val = 5 (packed or not), double_val = 6
            for t_field, t_wire, t_raw in parse_fields(raw):
                if t_field == 5:
                    number = struct.unpack("<f", t_raw[:4])[0]
                elif t_field == 6:
                    number = struct.unpack("<d", t_raw[:8])[0]
    return tag, number


def decode_event(payload: bytes) -> dict:
    """{'wall_time', 'step', 'file_version'?, 'scalars': [(tag, value), ...]} of one Event payload."""
    event: dict = {"wall_time": 0.0, "step": 0, "scalars": []}
    for field, _, raw in parse_fields(payload):
        if field == 1:
            event["wall_time"] = struct.unpack("<d", raw)[0]
        elif field == 2:
            event["step"] = _signed64(raw)
        elif field == 3:
            event["file_version"] = raw.decode("utf-8")
        elif field == 5:
            for s_field, _, s_raw in parse_fields(raw):
                if s_field == 1:
                    tag, number = _scalar_from_value(s_raw)
                    if tag is not None and number is not None:
                        event["scalars"].append((tag, number))
    return event


def event_files(path: PathLike) -> List[Path]:
    """The event files of a log dir (sorted by name, i.e. by creation time), or [path] for a file."""
    path = Path(path)
    if path.is_file():
        return [path]
    return sorted(p for p in path.glob("events.out.tfevents.*") if p.is_file())


def read_scalars(path: PathLike) -> Dict[str, List[Tuple[int, float]]]:
    """{tag: [(step, value), ...]} from every event file under `path` (a log dir or one file)."""
    files = event_files(path)
    if not files:
        raise FileNotFoundError(f"no TensorBoard event file (events.out.tfevents.*) in {path}")
    scalars: Dict[str, List[Tuple[int, float]]] = {}
    for file in files:
        for payload in iter_records(file.read_bytes(), source=str(file)):
            event = decode_event(payload)
            for tag, number in event["scalars"]:
                scalars.setdefault(tag, []).append((event["step"], number))
    return scalars


# ---------------------------------------------------------------------------------------------------------
# writers
# ---------------------------------------------------------------------------------------------------------
class ScalarEventWriter:
    """Minimal `SummaryWriter` (add_scalar / flush / close) that writes TensorBoard event files."""

    def __init__(self, log_dir: PathLike, flush_secs: float = 10.0, filename_suffix: str = ""):
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        name = f"events.out.tfevents.{int(time.time()):010d}.{socket.gethostname()}.{os.getpid()}.0{filename_suffix}"
        self.path = self.log_dir / name
        self._file = open(self.path, "ab")
        self._flush_secs = float(flush_secs)
        self._last_flush = time.time()
        self._write(encode_version_event(time.time()))
        self.flush()

    def _write(self, payload: bytes) -> None:
        self._file.write(frame_record(payload))
        if time.time() - self._last_flush >= self._flush_secs:
            self.flush()

    def add_scalar(self, tag: str, scalar_value: float, global_step: Optional[int] = None,
                   walltime: Optional[float] = None) -> None:
        if self._file is None:
            raise ValueError(f"add_scalar('{tag}') on a closed writer ({self.path})")
        value = float(scalar_value.item() if hasattr(scalar_value, "item") else scalar_value)
        self._write(encode_scalar_event(tag, value, int(global_step or 0), walltime or time.time()))

    def flush(self) -> None:
        if self._file is not None:
            self._file.flush()
            os.fsync(self._file.fileno())
            self._last_flush = time.time()

    def close(self) -> None:
        if self._file is not None:
            self.flush()
            self._file.close()
            self._file = None

    def __enter__(self) -> "ScalarEventWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def tensorboard_available() -> bool:
    return importlib.util.find_spec("tensorboard") is not None


def create_summary_writer(log_dir: PathLike):
    """torch's SummaryWriter when `tensorboard` is installed, else `ScalarEventWriter` (same files)."""
    if tensorboard_available():
        from torch.utils.tensorboard import SummaryWriter

        return SummaryWriter(log_dir=str(log_dir))
    return ScalarEventWriter(log_dir)
