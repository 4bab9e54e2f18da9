"""Protobuf's wire encoding written out by hand, for the SSL-Vision tests: a
tag is ``field << 3 | wire type`` as a varint; wire type 0 varint, 1 fixed64
(a double), 2 length-delimited (a message, a string), 5 fixed32 (a float);
fixed-width values little-endian."""

from __future__ import annotations

import struct

VARINT, FIXED64, LEN, FIXED32 = 0, 1, 2, 5


def varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b, n = n & 0x7F, n >> 7
        out.append(b | (0x80 if n else 0))
        if not n:
            return bytes(out)


def tag(field: int, wire: int) -> bytes:
    return varint(field << 3 | wire)


def f32(field: int, x: float) -> bytes:
    return tag(field, FIXED32) + struct.pack("<f", x)


def f64(field: int, x: float) -> bytes:
    return tag(field, FIXED64) + struct.pack("<d", x)


def u32(field: int, n: int) -> bytes:
    return tag(field, VARINT) + varint(n)


def sub(field: int, body: bytes) -> bytes:
    return tag(field, LEN) + varint(len(body)) + body
