"""CRC-32C (Castagnoli, reflected polynomial 0x82F63B78) and TFRecord's masked form.

A TFRecord frame stores `masked_crc32c` of its length field and of its payload (TensorFlow's
`tensorflow/core/lib/hash/crc32c.h`: rotate right by 15, add 0xA282EAD8). `crc32c` runs Google's C library through
its wrapper `google-crc32c` (the `[fast]` extra; hardware CRC instructions where the CPU has them) when it is
installed with its C extension, else `numpy_crc32c` (`BACKEND` says which). The numpy path: payloads of Waymo
frames are megabytes, so long inputs run as many interleaved lanes: the input is split into equal chunks, one table
step advances every chunk's register at once, and the chunk CRCs are joined with the "append n zero bytes" operator
(a 32x32 bit matrix, as zlib's crc32_combine). Short inputs take the plain byte loop.
"""
from __future__ import annotations

import os
from typing import List

import numpy as np

POLY = 0x82F63B78
MASK_DELTA = 0xA282EAD8
_LANE_MIN_BYTES = 4096  # below this the plain loop is faster
_LANE_STEPS = 256  # table steps per lane (the lane count follows the length)
_MAX_LANES = 1 << 16


def _make_table() -> np.ndarray:
    table = np.zeros(256, dtype=np.uint32)
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = (crc >> 1) ^ POLY if crc & 1 else crc >> 1
        table[byte] = crc
    return table


TABLE = _make_table()  # (256,) register update of one byte
_TABLE_LIST: List[int] = TABLE.tolist()


def _raw_loop(data: bytes, crc: int) -> int:
    """The register after `data`, from register `crc` (no pre- or post-inversion)."""
    table = _TABLE_LIST
    for byte in data:
        crc = table[(crc ^ byte) & 0xFF] ^ (crc >> 8)
    return crc


_ONE_ZERO_BYTE = np.array([_raw_loop(b"\0", 1 << bit) for bit in range(32)], dtype=np.uint32)


def _apply(matrix: np.ndarray, vec: np.ndarray) -> np.ndarray:
    """GF(2) matrix, given as its 32 column images (32,) uint32, times registers (K,) uint32."""
    tables = np.zeros((4, 256), dtype=np.uint32)  # tables[k, b]: image of byte b at byte position k
    for bit in range(8):
        half = 1 << bit
        tables[:, half:2 * half] = tables[:, 0:half] ^ matrix[bit::8][:, None]
    out = tables[0][vec & np.uint32(0xFF)]
    for k in range(1, 4):
        out ^= tables[k][(vec >> np.uint32(8 * k)) & np.uint32(0xFF)]
    return out


def _zeros_operator(num_bytes: int) -> np.ndarray:
    """(32,) uint32: column b is the register after `num_bytes` zero bytes from register 1 << b."""
    result = np.array([1 << bit for bit in range(32)], dtype=np.uint32)  # identity
    power = _ONE_ZERO_BYTE
    while num_bytes:
        if num_bytes & 1:
            result = _apply(power, result)
        num_bytes >>= 1
        if num_bytes:
            power = _apply(power, power)
    return result


def _raw_lanes(data: bytes) -> int:
    """The register after `data` from register 0, lanes in parallel (leading zero bytes leave register 0 as is,
    so the input is front-padded to a multiple of the lane count)."""
    lanes = min(_MAX_LANES, 1 << max(0, (len(data) // _LANE_STEPS).bit_length() - 1))  # a power of two
    chunk = -(-len(data) // lanes)
    buf = np.zeros(lanes * chunk, dtype=np.uint8)
    buf[lanes * chunk - len(data):] = np.frombuffer(data, dtype=np.uint8)
    columns = np.ascontiguousarray(buf.reshape(lanes, chunk).T)  # (chunk, lanes): step j of every lane
    regs = np.zeros(lanes, dtype=np.uint32)
    for step in columns:
        regs = TABLE[regs.astype(np.uint8) ^ step] ^ (regs >> np.uint32(8))  # astype keeps the low byte
    operator = _zeros_operator(chunk)
    while regs.shape[0] > 1:  # crc(A || B) = zeros_operator(len B) crc(A) ^ crc(B), pairwise
        regs = _apply(operator, regs[0::2]) ^ regs[1::2]
        operator = _apply(operator, operator)
    return int(regs[0])


def _google_value():
    """google_crc32c.value when the wrapper is installed with its C extension (its pure-python fallback is slower
    than the numpy lanes), else None."""
    if os.environ.get("PCDET_TRAIL_NO_GOOGLE_CRC32C"):
        return None
    try:
        import google_crc32c
    except ImportError:
        return None
    return google_crc32c.value if getattr(google_crc32c, "implementation", "") == "c" else None


_GOOGLE_VALUE = _google_value()
BACKEND = "google-crc32c" if _GOOGLE_VALUE is not None else "numpy"


def crc32c(data: bytes) -> int:
    """CRC-32C of `data` (e.g. crc32c(b"123456789") == 0xE3069283), by `BACKEND`."""
    if _GOOGLE_VALUE is not None:
        return int(_GOOGLE_VALUE(bytes(data)))
    return numpy_crc32c(data)


def numpy_crc32c(data: bytes) -> int:
    """CRC-32C of `data` in numpy (the fallback of `crc32c`)."""
    data = bytes(data)
    if len(data) < _LANE_MIN_BYTES:
        return _raw_loop(data, 0xFFFFFFFF) ^ 0xFFFFFFFF
    start = int(_apply(_zeros_operator(len(data)), np.array([0xFFFFFFFF], dtype=np.uint32))[0])
    return (start ^ _raw_lanes(data)) ^ 0xFFFFFFFF


def masked_crc32c(data: bytes) -> int:
    """TFRecord's stored checksum of `data`."""
    crc = crc32c(data)
    return (((crc >> 15) | (crc << 17)) + MASK_DELTA) & 0xFFFFFFFF
