"""A ``.npz`` of equal-length float64 columns, written in place a block of rows at a time.

numpy's ``.npz`` is a zip of ``.npy`` members stored without compression.
Here each member is laid out in ``<path>.part`` for `capacity` rows as soon as
the file opens: its zip local header, a ``.npy`` header of NPY_HEADER bytes and
room for the rows.  Each block's columns go straight to their places (one
write each) and every member's CRC-32 is kept running, so closing writes only
the headers and the zip's central directory, then renames the file: the data
is written once and never read back.  More rows than planned move the members
to a layout twice as long; fewer (an interrupted run) are moved together at
close.  Zip64 records are written where a size, an offset or the number of
members needs them.  A process killed outright leaves only ``<path>.part``.

A member's CRC covers its ``.npy`` header and its data, and the header holds
the row count, known only at close.  CRC-32 is affine over GF(2): for strings
of one length crc(a ^ b ^ c) = crc(a) ^ crc(b) ^ crc(c), so with h header
bytes H and d data bytes D, crc(H D) = crc(0^h D) ^ crc(H 0^d) ^ crc(0^(h+d)).
The first term is the running CRC (seeded with h zero bytes); the other two
are the same for every column.
"""

from __future__ import annotations

import io
import os
import struct
import zlib
from pathlib import Path
from typing import Sequence

import numpy as np

RESERVE_MAX = 1 << 28       # bytes of layout reserved on disk up front (beyond: a sparse file)
NPY_HEADER = 128            # bytes of every member's .npy header (numpy's 1-D float64 header)
_LOCAL = struct.Struct("<IHHHHHIIIHH")              # zip local file header
_CENTRAL = struct.Struct("<IHHHHHHIIIHHHHHII")      # central directory entry
_END = struct.Struct("<IHHHHIIH")                   # end of central directory
_END64 = struct.Struct("<IQHHIIQQQQ")               # zip64 end of central directory
_LOCATOR64 = struct.Struct("<IIQI")                 # zip64 end of central directory locator
_ZIP32_MAX = 0xFFFFFFFF     # the largest size or offset of a plain zip record (tests lower it)
_ZIP16_MAX = 0xFFFF         # the most members a plain zip record counts (tests lower it)
_SEE64_32, _SEE64_16 = 0xFFFFFFFF, 0xFFFF   # what plain records hold where zip64 ones hold the value
_EXTRA64 = 20              # a local header's zip64 field: id, length, two 8-byte sizes
_DOS_DATE = (1 << 5) | 1    # 1980-01-01 (the zip's earliest), time 00:00:00: reproducible files
_UNIX = 3 << 8              # "version made by": Unix


def npy_header(rows: int) -> bytes:
    """numpy's own .npy header of a float64 column of `rows` values, NPY_HEADER bytes long."""
    out = io.BytesIO()
    np.lib.format.write_array_header_1_0(out, {"descr": "<f8", "fortran_order": False, "shape": (rows,)})
    header = out.getvalue()
    if len(header) != NPY_HEADER:
        raise ValueError(f"npz: a .npy header of {len(header)} bytes for {rows} rows (expected {NPY_HEADER})")
    return header


def _crc_zeros(count: int, crc: int = 0) -> int:
    zeros = bytes(min(count, 1 << 20))
    while count > 0:
        crc = zlib.crc32(zeros[:count], crc)
        count -= len(zeros)
    return crc


class NpzColumns:
    """Columns `names` (each stored as ``<name>.npy``) of a .npz at `path`."""

    def __init__(self, path: Path, names: Sequence[str], capacity: int):
        """`capacity`: the rows planned (more may come: the layout then grows)."""
        self.path = Path(path)
        self.part = self.path.with_name(self.path.name + ".part")
        self._names = [f"{c}.npy".encode("ascii") for c in names]
        self.rows = 0
        self._crc = [_crc_zeros(NPY_HEADER)] * len(names)
        self._fd = os.open(self.part, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o666)
        self._set_layout(max(capacity, 1))

    def _layout(self, capacity: int) -> tuple[list[int], bool]:
        """Offsets of each member's local header, for `capacity` rows, and
        whether the members need zip64 sizes (the data begins 30 + name +
        extra + NPY_HEADER bytes after its header)."""
        big = NPY_HEADER + 8 * capacity > _ZIP32_MAX
        extra = _EXTRA64 if big else 0
        sizes = [_LOCAL.size + len(name) + extra + NPY_HEADER + 8 * capacity for name in self._names]
        return np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64).tolist(), big

    def _set_layout(self, capacity: int) -> None:
        self.capacity = capacity
        self._offsets, self._big = self._layout(capacity)
        if self._offsets[-1] <= RESERVE_MAX:      # disk blocks reserved at once: cheaper writes
            try:
                os.posix_fallocate(self._fd, 0, self._offsets[-1])
            except OSError:                        # not on this file system (or no room yet): sparse
                pass
        self._data = [o + _LOCAL.size + len(name) + (_EXTRA64 if self._big else 0) + NPY_HEADER
                      for o, name in zip(self._offsets, self._names)]

    def append(self, columns: np.ndarray) -> None:
        """Rows of every column: `columns` (k, m), C-contiguous float64, k = len(names)."""
        self.write(columns)
        self.advance(columns.shape[1])

    def write(self, columns: np.ndarray, first: int = 0) -> None:
        """The next rows (m, not yet counted) of columns first .. first + k - 1:
        `columns` (k, m), C-contiguous float64. Count them with :meth:`advance`
        once every column has them."""
        m = columns.shape[1]
        if self.rows + m > self.capacity:
            self._move(max(2 * self.capacity, self.rows + m))
        at, fd, crc = 8 * self.rows, self._fd, self._crc
        for j, column in enumerate(columns, first):
            os.pwrite(fd, column, self._data[j] + at)
            crc[j] = zlib.crc32(column, crc[j])

    def advance(self, m: int) -> None:
        self.rows += m

    def _move(self, capacity: int) -> None:
        """The written rows of every member moved to a layout for `capacity` rows
        (members move away from the file's start when it grows, towards it when
        it shrinks, so that none overwrites another before it moved)."""
        old, grows = self._data, capacity > self.capacity
        self._set_layout(capacity)
        for j in (range(len(old) - 1, -1, -1) if grows else range(len(old))):
            if old[j] != self._data[j]:
                os.pwrite(self._fd, os.pread(self._fd, 8 * self.rows, old[j]), self._data[j])

    def close(self) -> None:
        """Headers, CRCs and the central directory written; ``<path>.part`` becomes `path`."""
        if self.rows != self.capacity:
            self._move(self.rows)
        header = npy_header(self.rows)
        size = NPY_HEADER + 8 * self.rows
        common = _crc_zeros(8 * self.rows, zlib.crc32(header)) ^ _crc_zeros(size)
        version = 45 if self._big else 20
        extra = struct.pack("<HHQQ", 1, 16, size, size) if self._big else b""
        central = []
        for name, offset, crc in zip(self._names, self._offsets, self._crc):
            crc ^= common
            stated = _SEE64_32 if self._big else size
            os.pwrite(self._fd, _LOCAL.pack(0x04034B50, version, 0, 0, 0, _DOS_DATE, crc, stated, stated,
                                            len(name), len(extra)) + name + extra + header, offset)
            fields = ([size, size] if self._big else []) + ([offset] if offset > _ZIP32_MAX else [])
            cextra = struct.pack(f"<HH{len(fields)}Q", 1, 8 * len(fields), *fields) if fields else b""
            v = 45 if fields else 20
            central.append(_CENTRAL.pack(0x02014B50, _UNIX | v, v, 0, 0, 0, _DOS_DATE, crc, stated, stated,
                                         len(name), len(cextra), 0, 0, 0, 0,
                                         offset if offset <= _ZIP32_MAX else _SEE64_32)
                           + name + cextra)
        start = self._offsets[-1]
        directory = b"".join(central)
        count, length = len(central), len(directory)
        if count <= _ZIP16_MAX and start <= _ZIP32_MAX and length <= _ZIP32_MAX:
            tail = _END.pack(0x06054B50, 0, 0, count, count, length, start, 0)
        else:
            tail = (_END64.pack(0x06064B50, _END64.size - 12, _UNIX | 45, 45, 0, 0, count, count, length, start)
                    + _LOCATOR64.pack(0x07064B50, 0, start + length, 1)
                    + _END.pack(0x06054B50, 0, 0, _SEE64_16, _SEE64_16, _SEE64_32, _SEE64_32, 0))
        os.pwrite(self._fd, directory + tail, start)
        os.ftruncate(self._fd, start + len(directory) + len(tail))
        os.close(self._fd)
        os.replace(self.part, self.path)
