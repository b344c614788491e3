"""TFRecord framing without TensorFlow: masked CRC-32C checks, plain or GZIP files, a writer for tests.

Record layout: uint64 length | uint32 masked_crc32c(length bytes) | data | uint32 masked_crc32c(data).
CRC-32C runs in numpy (a C implementation is used when `google_crc32c` or `crc32c` is installed):
the record is cut into equal chunks whose CRCs are computed side by side, 4 bytes a step through two
16-bit tables, then combined pairwise with GF(2) "append n zero bytes" operators (~3 ms per MB).
"""

from __future__ import annotations

import gzip
import os
import struct
import zlib
from collections.abc import Iterable, Iterator
from functools import lru_cache
from pathlib import Path
from typing import BinaryIO

import numpy as np

_POLY = 0x82F63B78  # CRC-32C (Castagnoli), reflected
_MASK_DELTA = 0xA282EAD8
_CHUNK_WORDS = 16  # 64-byte chunks, computed side by side
_NUMPY_MIN_BYTES = 512  # below this a Python loop over a byte table is faster
GZIP_MAGIC = b"\x1f\x8b"


def _byte_table() -> np.ndarray:
    crc = np.arange(256, dtype=np.uint32)
    for _ in range(8):
        crc = np.where(crc & 1, (crc >> 1) ^ np.uint32(_POLY), crc >> 1).astype(np.uint32)
    return crc


_TABLE = _byte_table()
_TABLE_LIST = [int(v) for v in _TABLE]


def _advance_zero_bytes(reg: np.ndarray, nbytes: int) -> np.ndarray:
    """Raw CRC register after feeding `nbytes` zero bytes (small nbytes only)."""
    reg = reg.astype(np.uint32)
    for _ in range(nbytes):
        reg = _TABLE[reg & 0xFF] ^ (reg >> 8)
    return reg


# Two 16-bit tables: the register after 4 zero bytes, split by its low and high halves.
_HALF = np.arange(65536, dtype=np.uint32)
_T_LO = _advance_zero_bytes(_HALF, 4)
_T_HI = _advance_zero_bytes(_HALF << 16, 4)
_BITS = np.arange(32, dtype=np.uint32)


def _apply(op: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Apply a GF(2) 32x32 operator (images of the 32 unit vectors) to uint32 values."""
    bits = ((x[..., None] >> _BITS) & 1).astype(bool)
    return np.bitwise_xor.reduce(np.where(bits, op, np.uint32(0)), axis=-1).astype(np.uint32)


@lru_cache(maxsize=64)
def _zeros_operator(nbytes: int) -> np.ndarray:
    """The linear map 'register -> register after nbytes zero bytes' as 32 column images."""
    if nbytes <= 4:
        return _advance_zero_bytes(np.uint32(1) << _BITS, nbytes)
    half = _zeros_operator(nbytes // 2)
    op = _apply(half, half)
    if nbytes % 2:
        op = _advance_zero_bytes(op, 1)
    return op


@lru_cache(maxsize=64)
def _zeros_tables(nbytes: int) -> tuple[np.ndarray, np.ndarray]:
    """16-bit lookup tables of `_zeros_operator(nbytes)` (low half, high half)."""
    op = _zeros_operator(nbytes)
    return _apply(op, _HALF), _apply(op, _HALF << 16)


def _crc32c_python(data: bytes, reg: int) -> int:
    table = _TABLE_LIST
    for b in data:
        reg = table[(reg ^ b) & 0xFF] ^ (reg >> 8)
    return reg


def _crc32c_numpy(data: bytes) -> int:
    """CRC-32C of a large buffer: chunk CRCs side by side, then a pairwise tree combine."""
    if len(data) < 4:
        return _crc32c_python(data, 0xFFFFFFFF) ^ 0xFFFFFFFF
    chunk_bytes = 4 * _CHUNK_WORDS
    chunks = 1 << max(0, (len(data) - 1) // chunk_bytes).bit_length()
    buf = np.zeros(chunks * chunk_bytes, np.uint8)
    # Leading zero bytes leave a zero register unchanged; the initial 0xFFFFFFFF register is the
    # same as XOR-ing it into the first four data bytes.
    pad = buf.size - len(data)
    buf[pad:] = np.frombuffer(data, np.uint8)
    buf[pad : pad + 4] ^= 0xFF
    words = buf.view("<u4").reshape(chunks, _CHUNK_WORDS)
    reg = np.zeros(chunks, np.uint32)
    for k in range(_CHUNK_WORDS):
        reg ^= words[:, k]
        reg = _T_LO[reg & 0xFFFF] ^ _T_HI[reg >> 16]
    span = chunk_bytes
    while reg.size > 1:
        lo, hi = _zeros_tables(span)
        left = reg[0::2]
        reg = lo[left & 0xFFFF] ^ hi[left >> 16] ^ reg[1::2]
        span *= 2
    return int(reg[0]) ^ 0xFFFFFFFF


def _crc32c_portable(data: bytes) -> int:
    if len(data) < _NUMPY_MIN_BYTES:
        return _crc32c_python(data, 0xFFFFFFFF) ^ 0xFFFFFFFF
    return _crc32c_numpy(data)


def _find_native():
    try:
        import google_crc32c  # type: ignore[import-not-found]

        if google_crc32c.implementation == "c":
            return lambda data: int(google_crc32c.value(data))
    except ImportError:
        pass
    try:
        import crc32c as crc32c_module  # type: ignore[import-not-found]

        return lambda data: int(crc32c_module.crc32c(data))
    except ImportError:
        return None


_NATIVE = _find_native()


def crc32c(data: bytes) -> int:
    """CRC-32C (Castagnoli) of `data`, as in iSCSI/TFRecord: crc32c(b'123456789') == 0xE3069283."""
    return _NATIVE(data) if _NATIVE is not None else _crc32c_portable(bytes(data))


def masked_crc32c(data: bytes) -> int:
    """TFRecord's masked CRC: rotate right by 15 bits, add a constant."""
    crc = crc32c(data)
    return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & 0xFFFFFFFF


class FramingError(ValueError):
    """A TFRecord record that cannot be read; `resumable` says whether the next record can still be found."""

    def __init__(self, index: int, reason: str, resumable: bool):
        super().__init__(reason)
        self.index = index
        self.reason = reason
        self.resumable = resumable


def open_maybe_gzip(path: str | os.PathLike[str]) -> BinaryIO:
    """Open a file for reading, decompressing it on the fly when it starts with the GZIP magic bytes."""
    f = open(path, "rb")
    magic = f.read(2)
    f.seek(0)
    if magic == GZIP_MAGIC:
        return gzip.GzipFile(fileobj=f, mode="rb")  # type: ignore[return-value]
    return f


def _read_exact(f: BinaryIO, n: int) -> bytes:
    parts = []
    while n > 0:
        chunk = f.read(n)
        if not chunk:
            break
        parts.append(chunk)
        n -= len(chunk)
    return b"".join(parts)


def iter_records(path: str | os.PathLike[str], check_crc: bool = True) -> Iterator[tuple[int, bytes | FramingError]]:
    """Yield (record index, data) for each record; a bad record yields (index, FramingError).

    A data CRC mismatch is resumable (the length was verified, the next record is found); a bad
    length CRC, a truncated record or a corrupt GZIP stream end the file after the error.
    """
    with open_maybe_gzip(path) as f:
        index = 0
        while True:
            try:
                header = _read_exact(f, 12)
                if not header:
                    return
                if len(header) < 12:
                    yield index, FramingError(index, f"truncated record header ({len(header)} of 12 bytes)", False)
                    return
                length, length_crc = struct.unpack("<QI", header)
                if check_crc and masked_crc32c(header[:8]) != length_crc:
                    yield index, FramingError(index, "length CRC-32C mismatch (corrupt framing)", False)
                    return
                body = _read_exact(f, length + 4)
            except (OSError, EOFError, zlib.error) as e:  # gzip.BadGzipFile is an OSError
                yield index, FramingError(index, f"unreadable compressed stream ({e})", False)
                return
            if len(body) < length + 4:
                got = max(0, len(body) - 4) if len(body) >= 4 else len(body)
                yield (
                    index,
                    FramingError(
                        index, f"truncated record: {length} data bytes + 4 CRC bytes expected, {got} present", False
                    ),
                )
                return
            data = body[:length]
            (data_crc,) = struct.unpack("<I", body[length:])
            if check_crc and masked_crc32c(data) != data_crc:
                yield index, FramingError(index, "data CRC-32C mismatch (corrupt record)", True)
            else:
                yield index, data
            index += 1


def encode_record(data: bytes) -> bytes:
    """One framed TFRecord record."""
    header = struct.pack("<Q", len(data))
    return header + struct.pack("<I", masked_crc32c(header)) + data + struct.pack("<I", masked_crc32c(data))


def write_records(path: str | os.PathLike[str], records: Iterable[bytes], compress: bool = False) -> Path:
    """Write records as a TFRecord file (GZIP-compressed as a whole when `compress`)."""
    path = Path(path)
    opener = gzip.open if compress else open
    with opener(path, "wb") as f:
        for data in records:
            f.write(encode_record(data))
    return path
