"""TFRecord files (the framing of Waymo's segment files), read with both checksums verified, and written.

A record is `uint64 length | uint32 masked_crc32c(length bytes) | payload | uint32 masked_crc32c(payload)`,
little-endian (TensorFlow's `tensorflow/core/lib/io/record_reader.cc` / `record_writer.cc`). A short read, a
checksum mismatch or an absurd length stops with one line naming the file and the record number (0-based, the
frame index OpenPCDet's converter uses as `sample_idx`).
"""
from __future__ import annotations

import struct
from pathlib import Path
from typing import BinaryIO, Iterable, Iterator, Tuple, Union

from pcdet_trail.utils.errors import DatasetError
from .crc32c import masked_crc32c

_HEADER = struct.Struct("<QI")  # length, masked CRC of the 8 length bytes
_FOOTER = struct.Struct("<I")  # masked CRC of the payload
MAX_RECORD_BYTES = 1 << 31  # no Waymo frame comes near; a larger length means a corrupt header


def record_error(path: Union[str, Path], index: int, what: str) -> DatasetError:
    """The one-line error for record `index` of `path`."""
    return DatasetError(f"Waymo TFRecord {path}: record {index}: {what}")


def _read_exact(f: BinaryIO, size: int, path: Path, index: int, part: str) -> bytes:
    data = f.read(size)
    if len(data) != size:
        raise record_error(path, index, f"file ends inside the {part} ({len(data)} of {size} bytes): "
                                        f"truncated file, download it again")
    return data


def _check(stored: int, data: bytes, path: Path, index: int, part: str) -> None:
    computed = masked_crc32c(data)
    if stored != computed:
        raise record_error(path, index, f"{part} CRC mismatch (stored 0x{stored:08x}, computed 0x{computed:08x}): "
                                        f"corrupt file, download it again")


def read_records(path: Union[str, Path]) -> Iterator[Tuple[int, bytes]]:
    """(index, payload) of every record, each checked before it is yielded."""
    path = Path(path)
    with open(path, "rb") as f:
        index = 0
        while True:
            head = f.read(_HEADER.size)
            if not head:
                return
            if len(head) != _HEADER.size:
                raise record_error(path, index, f"file ends inside the record header ({len(head)} of "
                                                f"{_HEADER.size} bytes): truncated file, download it again")
            length, length_crc = _HEADER.unpack(head)
            _check(length_crc, head[:8], path, index, "length")
            if length > MAX_RECORD_BYTES:
                raise record_error(path, index, f"record length {length} bytes is not plausible: corrupt file")
            payload = _read_exact(f, length, path, index, "payload")
            (payload_crc,) = _FOOTER.unpack(_read_exact(f, _FOOTER.size, path, index, "payload checksum"))
            _check(payload_crc, payload, path, index, "payload")
            yield index, payload
            index += 1


def count_records(path: Union[str, Path]) -> int:
    """Records in `path` by their length fields only (for a progress bar; `read_records` does the checking)."""
    count = 0
    with open(path, "rb") as f:
        size = f.seek(0, 2)
        offset = 0
        while offset + _HEADER.size <= size:
            f.seek(offset)
            length, _ = _HEADER.unpack(f.read(_HEADER.size))
            offset += _HEADER.size + length + _FOOTER.size
            count += offset <= size
    return count


def encode_record(payload: bytes) -> bytes:
    """One framed record."""
    length = struct.pack("<Q", len(payload))
    return length + struct.pack("<I", masked_crc32c(length)) + payload + struct.pack("<I", masked_crc32c(payload))


def encode_records(payloads: Iterable[bytes]) -> bytes:
    """A whole TFRecord file (no compression, as Waymo's)."""
    return b"".join(encode_record(p) for p in payloads)
