"""Bulk protobuf wire-format decoding with numpy: many small messages of one type at once.

`decode_messages` walks every message of a concatenated buffer in lock-step (one numpy pass per
field position, not per message), which turns 7,500 ObjectState or 20,000 MapPoint messages into
arrays in a few milliseconds. Unknown fields are skipped; proto semantics (absent field = default,
last occurrence wins) are kept.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

# kind -> the wire type it is encoded with
_WIRE_TYPE = {"double": 1, "float": 5, "bool": 0, "varint": 0, "len": 2}
_DTYPE = {"double": np.float64, "float": np.float32, "bool": bool, "varint": np.int64}


class WireError(ValueError):
    """Bytes that are not a valid protobuf message; `message` is the index of the first bad one."""

    def __init__(self, message: int, reason: str):
        super().__init__(f"message {message}: {reason}")
        self.message = message
        self.reason = reason


def concat(blobs: Sequence[bytes]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Concatenate serialized messages: (buffer uint8, starts, ends)."""
    lengths = np.fromiter(map(len, blobs), np.int64, count=len(blobs))
    ends = np.cumsum(lengths)
    buf = np.frombuffer(b"".join(blobs), np.uint8)
    return buf, ends - lengths, ends


def _read_varint(buf: np.ndarray, pos: np.ndarray, end: np.ndarray, which: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Varints starting at `pos` (each bounded by `end`): (values as uint64, positions after them)."""
    value = np.zeros(pos.shape, np.uint64)
    pos = pos.copy()
    going = np.ones(pos.shape, bool)
    for shift in range(0, 70, 7):
        if not going.any():
            return value, pos
        over = going & (pos >= end)
        if over.any():
            raise WireError(int(which[np.argmax(over)]), "truncated varint")
        byte = buf[np.where(going, pos, 0)].astype(np.uint64)
        value |= np.where(going, (byte & np.uint64(0x7F)) << np.uint64(shift), np.uint64(0))
        pos = pos + going
        going = going & (byte >= 0x80)
    if going.any():
        raise WireError(int(which[np.argmax(going)]), "varint longer than 10 bytes")
    return value, pos


def _gather(buf: np.ndarray, pos: np.ndarray, width: int) -> np.ndarray:
    return buf[pos[:, None] + np.arange(width)]


def _template(message: bytes) -> list[tuple[int, int, int, int]] | None:
    """Layout of one message of fixed-width fields: [(field number, wire type, value offset, width)].

    None when the message holds a length-delimited field or is malformed (the walker handles those).
    """
    layout = []
    pos, n = 0, len(message)
    while pos < n:
        tag, shift = 0, 0
        while True:
            if pos >= n or shift > 63:
                return None
            byte = message[pos]
            pos += 1
            tag |= (byte & 0x7F) << shift
            shift += 7
            if byte < 0x80:
                break
        wire, number = tag & 7, tag >> 3
        if wire == 1 or wire == 5:
            width = 8 if wire == 1 else 4
        elif wire == 0:
            width = 1
            while pos + width - 1 < n and message[pos + width - 1] >= 0x80:
                width += 1
        else:
            return None
        if number == 0 or pos + width > n:
            return None
        layout.append((number, wire, pos, width))
        pos += width
    return layout


def _decode_uniform(
    buf: np.ndarray, starts: np.ndarray, length: int, fields: dict[int, str], out: dict, rows: np.ndarray
) -> bool:
    """Decode messages that all share the byte layout of the first one; False when they do not."""
    first = int(starts[0])
    layout = _template(bytes(buf[first : first + length]))
    if layout is None:
        return False
    if (np.diff(starts) == length).all():  # back to back: a zero-copy view
        block = buf[first : first + len(starts) * length].reshape(len(starts), length)
    else:
        block = buf[starts[:, None] + np.arange(length)]
    is_tag = np.ones(length, bool)  # every byte outside a value belongs to a tag
    for _, wire, offset, width in layout:
        is_tag[offset : offset + width] = False
        if wire == 0:  # varints must end at the same byte in every message
            if (block[:, offset + width - 1] >= 0x80).any() or (block[:, offset : offset + width - 1] < 0x80).any():
                return False
    cols = np.nonzero(is_tag)[0]
    if not (block[:, cols] == block[0, cols]).all():
        return False
    for number, wire, offset, width in layout:
        kind = fields.get(number)
        if kind is None or _WIRE_TYPE[kind] != wire:
            continue
        target, present = out[number]
        raw = np.ascontiguousarray(block[:, offset : offset + width])
        if kind == "double":
            target[rows] = raw.view("<f8")[:, 0]
        elif kind == "float":
            target[rows] = raw.view("<f4")[:, 0]
        else:
            value = np.zeros(len(rows), np.uint64)
            for k in range(width):
                value |= (raw[:, k].astype(np.uint64) & np.uint64(0x7F)) << np.uint64(7 * k)
            target[rows] = value != 0 if kind == "bool" else value.view(np.int64)
        present[rows] = True
    return True


def decode_run(buf: np.ndarray, count: int, fields: dict[int, str]) -> dict[int, tuple[np.ndarray, np.ndarray]] | None:
    """Decode `count` messages serialized back to back in `buf` when they share one layout, else None.

    Protobuf serializers write a message's fields in ascending field-number order, so the first
    message ends where the field number stops increasing; if `count` copies of that layout fill
    `buf` exactly (checked tag by tag), those are the message boundaries.
    """
    if count == 0 or buf.size % count or any(kind == "len" for kind in fields.values()):
        return None
    length = buf.size // count
    layout = _template(bytes(buf[:length]))
    if layout is None or any(a[0] >= b[0] for a, b in zip(layout, layout[1:])):
        return None
    out = _empty_output(count, fields)
    starts = np.arange(count, dtype=np.int64) * length
    if not _decode_uniform(buf, starts, length, fields, out, np.arange(count)):
        return None
    return out


def leading_varint(buf: np.ndarray, starts: np.ndarray, ends: np.ndarray, field: int) -> np.ndarray | None:
    """Values of varint `field` when it is the first field of every message (as a serializer writes the
    lowest-numbered field first), else None; reads one varint per message, whatever follows it."""
    starts = np.asarray(starts, np.int64)
    ends = np.asarray(ends, np.int64)
    if field >= 16 or (starts >= ends).any() or (buf[starts] != field << 3).any():
        return None
    try:
        values, _ = _read_varint(buf, starts + 1, ends, np.arange(starts.size))
    except WireError:
        return None
    return values.view(np.int64)


def _empty_output(m: int, fields: dict[int, str]) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    out: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for number, kind in fields.items():
        shape = (m, 2) if kind == "len" else (m,)
        out[number] = (np.zeros(shape, np.int64 if kind == "len" else _DTYPE[kind]), np.zeros(m, bool))
    return out


def decode_messages(
    buf: np.ndarray, starts: np.ndarray, ends: np.ndarray, fields: dict[int, str]
) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Decode the messages `buf[starts[i]:ends[i]]`: field number -> (values [M], present [M]).

    Messages of one length that share one byte layout (the common case: a writer emits the same
    fields every time) are decoded by fixed offsets; the rest by a lock-step walk over their fields.

    `fields` maps field numbers to kinds: `double`, `float`, `bool`, `varint` (int64, two's
    complement) or `len` (values are [M, 2] (start, end) offsets into `buf` of the last occurrence).
    Raises WireError on malformed bytes.
    """
    m = len(starts)
    out = _empty_output(m, fields)
    starts = np.asarray(starts, np.int64)
    ends = np.asarray(ends, np.int64)
    lengths = ends - starts
    walk = np.ones(m, bool)
    if m >= 64 and all(kind != "len" for kind in fields.values()):
        groups, inverse = np.unique(lengths, return_inverse=True)
        for g, length in enumerate(groups):
            rows = np.nonzero(inverse == g)[0]
            if length > 0 and len(rows) >= 16 and _decode_uniform(buf, starts[rows], int(length), fields, out, rows):
                walk[rows] = False
    pos = starts.copy()
    active = np.nonzero(walk & (pos < ends))[0]
    while active.size:
        p, end = pos[active], ends[active]
        tag, p = _read_varint(buf, p, end, active)
        wire = (tag & np.uint64(7)).astype(np.int64)
        number = (tag >> np.uint64(3)).astype(np.int64)
        bad_tag = (number == 0) | (wire == 3) | (wire == 4) | (wire > 5)
        if bad_tag.any():
            raise WireError(int(active[np.argmax(bad_tag)]), "invalid tag (field 0, a group or an unknown wire type)")
        nxt = p.copy()
        nxt[wire == 1] += 8
        nxt[wire == 5] += 4
        is_varint = wire == 0
        if is_varint.any():
            values, after = _read_varint(buf, p[is_varint], end[is_varint], active[is_varint])
            nxt[is_varint] = after
        else:
            values = np.zeros(0, np.uint64)
        data_start = np.zeros(0, np.int64)
        is_len = wire == 2
        if is_len.any():
            lengths, after = _read_varint(buf, p[is_len], end[is_len], active[is_len])
            if (lengths > np.uint64(1 << 40)).any():
                raise WireError(int(active[is_len][np.argmax(lengths > np.uint64(1 << 40))]), "length out of range")
            data_start = after
            nxt[is_len] = after + lengths.astype(np.int64)
        if (nxt > end).any():
            raise WireError(int(active[np.argmax(nxt > end)]), "field runs past the end of the message")
        for field_number, kind in fields.items():
            sel = (number == field_number) & (wire == _WIRE_TYPE[kind])
            if not sel.any():
                continue
            target, present = out[field_number]
            rows = active[sel]
            present[rows] = True
            if kind == "double":
                target[rows] = _gather(buf, p[sel], 8).view("<f8")[:, 0]
            elif kind == "float":
                target[rows] = _gather(buf, p[sel], 4).view("<f4")[:, 0]
            elif kind in ("bool", "varint"):
                chosen = values[sel[is_varint]]
                target[rows] = chosen != 0 if kind == "bool" else chosen.view(np.int64)
            else:
                starts_sel = data_start[sel[is_len]]
                target[rows, 0] = starts_sel
                target[rows, 1] = nxt[sel]
        pos[active] = nxt
        active = active[nxt < end]
    return out
