"""The wire protocol between the controller and the robots, and the links
that carry it (UDP, serial, dry run).

One packet carries the voltages of one or more robots (little-endian, packed;
the README shows the same layouts as C structs). Version 1 (CRC only)::

    offset size  field
    0      2     magic    b"VF"
    2      1     version  1
    3      1     count    robot entries that follow (1..MAX_ROBOTS)
    4      4     seq      uint32, +1 per packet sent (wraps)
    8      8     t_us     uint64, the sender's monotonic clock at sending, us
    16     6*k   entries  {uint8 id, uint8 flags, int16 uR_mV, int16 uL_mV}
    16+6k  4     crc      uint32 CRC-32 (zlib.crc32) of every byte before it

Version 2 (authenticated, with a 32-byte key shared by controller and robots)::

    0      16    header   as version 1, version = 2
    16     8     session  uint64, chosen at random when the controller starts
    24     6*k   entries  as version 1
    24+6k  16    mac      HMAC-SHA256(key, every byte before it), first 16 bytes

`flags` bit 0 (FLAG_STOP) asks for motors off now. Over UDP one packet is one
datagram (all robots in one, or one per robot); over serial each packet is
SLIP-framed (RFC 1055). A receiver accepts a robot's entry when the packet's
magic, version, length and CRC (version 2: MAC, compared in constant time)
are right and its seq is newer than the last one accepted for that robot (or
that robot's watchdog has fired: a restarted sender starts again from seq 0).
The watchdog: motors off after WATCHDOG_S without a valid command.

Version 2's session rule: a robot keeps the session of the last packet it
took; a packet of another session is dropped (``session``) while that robot
is live, and taken only once the watchdog (or the owner's STOP) stopped it.
A robot remembers the last seq of its last SESSION_MEMORY sessions, so a
replayed capture of any of them is dropped (``replay``) even while it is
idle. A keyed receiver drops every version-1 packet (``unkeyed``).
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
import socket
import stat
import struct
import sys
import time
import zlib
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

import numpy as np
from numpy.typing import NDArray

from visform.common.errors import InputError

MAGIC = b"VF"
VERSION = 1                         # CRC only
VERSION_KEYED = 2                   # session id + HMAC-SHA256/128
MAX_ROBOTS = 32
WATCHDOG_S = 0.25                  # motors off after this long without a valid command
FLAG_STOP = 0x01
HEADER = struct.Struct("<2sBBIQ")   # magic, version, count, seq, t_us: 16 bytes
ENTRY = np.dtype([("id", "u1"), ("flags", "u1"), ("uR_mV", "<i2"), ("uL_mV", "<i2")])   # 6 bytes
CRC = struct.Struct("<I")
SESSION = struct.Struct("<Q")
KEY_BYTES = 32
MAC_BYTES = 16                      # HMAC-SHA256 truncated to its first 16 bytes
SESSION_MEMORY = 8                  # sessions whose last seq a robot remembers (replays of them dropped)
MIN_PACKET = HEADER.size + ENTRY.itemsize + CRC.size
MAX_PACKET = HEADER.size + SESSION.size + MAX_ROBOTS * ENTRY.itemsize + MAC_BYTES
MV_LIMIT = 32767                    # int16: +-32.767 V on the wire

SLIP_END, SLIP_ESC = b"\xc0", b"\xdb"
SLIP_ESC_END, SLIP_ESC_ESC = b"\xdb\xdc", b"\xdb\xdd"


class PacketError(ValueError):
    """A packet that is not a valid command; `reason` is one of REASONS."""

    REASONS = ("short", "oversized", "magic", "version", "length", "crc", "mac", "unkeyed")

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


ENTRY_REASONS = ("stale", "unknown_id", "session", "replay")   # an entry dropped by the robot's rule


@dataclass(frozen=True)
class Packet:
    seq: int
    t_us: int
    ids: NDArray[np.uint8]          # (k,)
    flags: NDArray[np.uint8]        # (k,)
    volts: NDArray[np.float64]      # (k, 2) [uR, uL] V
    session: int | None = None      # version 2's session id (None: version 1)


class Key:
    """A 32-byte link key, ready to make MACs: HMAC-SHA256 (RFC 2104) with
    its two padded-key SHA-256 states computed once and copied per packet
    (half the time of ``hmac.new(...).copy()``; tests check it against the
    hmac module)."""

    def __init__(self, key: bytes, source: str = "key"):
        if len(key) != KEY_BYTES:
            raise InputError(f"{source}: a link key is {KEY_BYTES} bytes, got {len(key)}")
        self.source = source
        block = key.ljust(hashlib.sha256().block_size, b"\0")
        self._inner = hashlib.sha256(bytes(b ^ 0x36 for b in block))
        self._outer = hashlib.sha256(bytes(b ^ 0x5C for b in block))

    def mac(self, data: bytes) -> bytes:
        """HMAC-SHA256(key, data), its first MAC_BYTES bytes."""
        inner = self._inner.copy()
        inner.update(data)
        outer = self._outer.copy()
        outer.update(inner.digest())
        return outer.digest()[:MAC_BYTES]

    def __repr__(self) -> str:        # never the key itself
        return f"Key({self.source!r})"


def read_key(path: str | Path) -> Key:
    """The key in file `path`: 32 raw bytes, or 64 hex digits (whitespace
    around them ignored). InputError, one line, when the file is missing, is
    readable or writable by group or others, or holds anything else."""
    path = Path(path)
    try:
        st = path.stat()
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(f"{path}: cannot read the key file: {exc.strerror or exc}") from None
    if st.st_mode & 0o077:
        raise InputError(f"{path}: the key file is open to other users (mode {stat.S_IMODE(st.st_mode):04o}); "
                         f"chmod 600 {path}")
    if len(data) == KEY_BYTES:
        return Key(data, str(path))
    text = data.strip()
    try:
        key = bytes.fromhex(text.decode("ascii")) if len(text) == 2 * KEY_BYTES else None
    except (UnicodeDecodeError, ValueError):
        key = None
    if key is None:
        raise InputError(f"{path}: a key file holds {KEY_BYTES} bytes, raw or as {2 * KEY_BYTES} hex digits "
                         f"(got {len(data)} bytes); make one with: (umask 077; head -c 32 /dev/urandom > {path.name})")
    return Key(key, str(path))


def new_session() -> int:
    """A random, non-zero 64-bit session id (one per controller start)."""
    return secrets.randbits(64) or 1


def to_millivolts(volts: NDArray) -> NDArray[np.int16]:
    """(k, 2) V -> int16 mV, rounded; non-finite -> 0, beyond +-32.767 V clipped."""
    mv = np.where(np.isfinite(volts), np.asarray(volts, float) * 1000.0, 0.0)
    return np.clip(np.rint(mv), -MV_LIMIT, MV_LIMIT).astype(np.int16)


def encode(seq: int, t_us: int, ids: Sequence[int], volts: NDArray, flags: Sequence[int] | None = None,
           key: Key | None = None, session: int = 0) -> bytes:
    """One packet for robots `ids` with voltages `volts` (k, 2) [uR, uL] V:
    version 1, or version 2 of `session` when a `key` is given."""
    k = len(ids)
    if not 1 <= k <= MAX_ROBOTS:
        raise ValueError(f"a packet carries 1..{MAX_ROBOTS} robots, got {k}")
    entries = np.zeros(k, ENTRY)
    entries["id"] = ids
    entries["flags"] = 0 if flags is None else flags
    mv = to_millivolts(np.asarray(volts, float).reshape(k, 2))
    entries["uR_mV"], entries["uL_mV"] = mv[:, 0], mv[:, 1]
    head = HEADER.pack(MAGIC, VERSION if key is None else VERSION_KEYED, k, seq & 0xFFFFFFFF,
                       t_us & 0xFFFFFFFFFFFFFFFF)
    if key is None:
        body = head + entries.tobytes()
        return body + CRC.pack(zlib.crc32(body))
    body = head + SESSION.pack(session & 0xFFFFFFFFFFFFFFFF) + entries.tobytes()
    return body + key.mac(body)


def decode(data: bytes, key: Key | None = None) -> Packet:
    """The packet in `data`, or PacketError naming what is wrong with it.
    With a `key` only version 2 with the right MAC is taken (version 1:
    ``unkeyed``); without one only version 1."""
    if len(data) > MAX_PACKET:
        raise PacketError("oversized")
    if len(data) < MIN_PACKET:
        raise PacketError("short")
    magic, version, count, seq, t_us = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise PacketError("magic")
    if key is not None and version == VERSION:
        raise PacketError("unkeyed")
    if version != (VERSION if key is None else VERSION_KEYED):
        raise PacketError("version")
    start, tail = (HEADER.size, CRC.size) if key is None else (HEADER.size + SESSION.size, MAC_BYTES)
    if not 1 <= count <= MAX_ROBOTS or len(data) != start + count * ENTRY.itemsize + tail:
        raise PacketError("length")
    session = None
    if key is None:
        if CRC.unpack_from(data, len(data) - CRC.size)[0] != zlib.crc32(data[:-CRC.size]):
            raise PacketError("crc")
    else:
        if not hmac.compare_digest(key.mac(data[:-MAC_BYTES]), data[-MAC_BYTES:]):
            raise PacketError("mac")
        session = SESSION.unpack_from(data, HEADER.size)[0]
    e = np.frombuffer(data, ENTRY, count, start)
    volts = np.column_stack([e["uR_mV"], e["uL_mV"]]).astype(float) / 1000.0
    return Packet(seq, t_us, e["id"].copy(), e["flags"].copy(), volts, session)


def seq_newer(seq: int, last: int) -> bool:
    """seq came after last, modulo 2**32 (serial-number arithmetic, RFC 1982)."""
    return 0 < (seq - last) & 0xFFFFFFFF < 0x80000000


# -- SLIP framing (serial) ---------------------------------------------------------------

def slip_encode(packet: bytes) -> bytes:
    """END + packet with END and ESC escaped + END."""
    return SLIP_END + packet.replace(SLIP_ESC, SLIP_ESC_ESC).replace(SLIP_END, SLIP_ESC_END) + SLIP_END


class SlipDecoder:
    """Splits a serial byte stream into packets. A frame longer than
    `max_frame` bytes is dropped whole (`oversized` += 1); a frame with a bad
    escape is returned as b"" so the caller counts it as malformed."""

    def __init__(self, max_frame: int = 2 * MAX_PACKET):
        self.max_frame = max_frame
        self._buf = bytearray()
        self._skip = False          # inside an oversized frame: drop until END
        self.oversized = 0

    def feed(self, data: bytes) -> list[bytes]:
        out = []
        parts = data.split(SLIP_END)
        for i, part in enumerate(parts):
            last = i == len(parts) - 1
            if not self._skip:
                self._buf += part
                if len(self._buf) > self.max_frame:
                    self._buf.clear()
                    self._skip = True
                    self.oversized += 1
            if last:
                break
            if not self._skip and self._buf:
                out.append(_slip_unescape(bytes(self._buf)))
            self._buf.clear()
            self._skip = False
        return out


def _slip_unescape(frame: bytes) -> bytes:
    packet = frame.replace(SLIP_ESC_END, SLIP_END).replace(SLIP_ESC_ESC, SLIP_ESC)
    # every ESC must have started one of the two escapes: re-escaping gives the frame back
    return packet if packet.replace(SLIP_ESC, SLIP_ESC_ESC).replace(SLIP_END, SLIP_ESC_END) == frame else b""


# -- the receiving side: what a robot's firmware does ------------------------------------

@dataclass
class CommandState:
    """The receiver's rule for n robots `ids`: the latest valid voltages per
    robot, their age, and counters of every packet dropped. `volts(now)`
    applies the watchdog. Times are the receiver's monotonic clock, s. With a
    `key`, version 2 and its session rule (see the module's docstring)."""

    ids: Sequence[int]
    u_max: float = MV_LIMIT / 1000.0
    watchdog_s: float = WATCHDOG_S
    key: Key | None = None
    counts: dict = field(default_factory=lambda: dict.fromkeys(
        ("packets", "accepted", *ENTRY_REASONS, *PacketError.REASONS), 0))

    def __post_init__(self):
        n = len(self.ids)
        self._index = {int(r): i for i, r in enumerate(self.ids)}
        self._u = np.zeros((n, 2))
        self._seq = np.zeros(n, np.int64)
        self._session: list[int | None] = [None] * n     # the session of the last packet taken
        self._seen: list[OrderedDict] = [OrderedDict() for _ in range(n)]   # session -> last seq taken
        self._valid_at = np.full(n, -np.inf)     # time of the last valid command
        self._live = np.zeros(n, bool)           # watchdog not fired
        self.trips: list[tuple[float, int]] = []  # (time, robot id) the watchdog stopped a robot
        self.latency_us: list[int] = []          # receive time - packet t_us (same clock only)

    def feed(self, data: bytes, now: float) -> None:
        """One datagram or one SLIP frame, received at `now`."""
        self.counts["packets"] += 1
        try:
            p = decode(data, self.key)
        except PacketError as exc:
            self.counts[exc.reason] += 1
            return
        self._expire(now)
        for rid, flag, u, in zip(p.ids.tolist(), p.flags.tolist(), p.volts):
            i = self._index.get(rid)
            if i is None:
                self.counts["unknown_id"] += 1
                continue
            why = self._refused(i, p)
            if why is not None:
                self.counts[why] += 1
                continue
            self.counts["accepted"] += 1
            self._seq[i] = p.seq
            self._valid_at[i] = now
            self._live[i] = not flag & FLAG_STOP
            self._u[i] = np.clip(u, -self.u_max, self.u_max) if self._live[i] else 0.0
            if p.session is not None:
                self._take_session(i, p.session, p.seq)
        if len(self.latency_us) < 100_000:
            self.latency_us.append(int(now * 1e6) - p.t_us)

    def _refused(self, i: int, p: Packet) -> str | None:
        """Why robot i drops packet p's entry (None: it takes it)."""
        if p.session is None:                   # version 1: seq alone
            return "stale" if self._live[i] and not seq_newer(p.seq, int(self._seq[i])) else None
        last = self._seen[i].get(p.session)
        if last is not None and not seq_newer(p.seq, last):
            return "replay"                     # this session's seq already taken (or older)
        if self._live[i] and p.session != self._session[i]:
            return "session"                    # another controller while the owner drives
        return None

    def _take_session(self, i: int, session: int, seq: int) -> None:
        seen = self._seen[i]
        seen[session] = seq
        seen.move_to_end(session)
        while len(seen) > SESSION_MEMORY:
            seen.popitem(last=False)
        self._session[i] = session

    def _expire(self, now: float) -> None:
        late = self._live & (now - self._valid_at > self.watchdog_s)
        for i in np.flatnonzero(late):
            self.trips.append((float(self._valid_at[i] + self.watchdog_s), int(self.ids[i])))
        self._live &= ~late
        self._u[late] = 0.0

    def volts(self, now: float) -> NDArray[np.float64]:
        """(n, 2) voltages to apply at `now`: zero for robots the watchdog stopped."""
        self._expire(now)
        return self._u.copy()

    @property
    def live(self) -> NDArray[np.bool_]:
        return self._live.copy()

    def owners(self, now: float) -> list[dict]:
        """Who drives the robots at `now`: one entry per session (version 1:
        ``session`` None) with the live robots it owns; [] when none is live."""
        self._expire(now)
        by: dict = {}
        for i in np.flatnonzero(self._live):
            by.setdefault(self._session[i], []).append(int(self.ids[i]))
        return [{"session": None if k is None else f"{k:016x}", "robots": v} for k, v in by.items()]


# -- the sending side: links -------------------------------------------------------------

def parse_link(spec: str, listening: bool = False) -> tuple[str, dict]:
    """``udp://HOST:PORT[?per=robot]``, ``serial://DEVICE[?baud=N]`` or
    ``dry-run`` -> (kind, options); InputError naming the bad part. A
    `listening` side may ask for port 0 (any free port)."""
    if spec in ("dry-run", "dry-run:"):
        return "dry-run", {}
    u = urlsplit(spec)
    query = {k: v[-1] for k, v in parse_qs(u.query, keep_blank_values=True).items()}
    if u.scheme == "udp":
        try:
            port = u.port
        except ValueError:
            port = None
        if not u.hostname or port is None or (port == 0 and not listening):
            raise InputError(f"{spec}: expected udp://HOST:PORT with PORT 1..65535")
        per = query.pop("per", "frame")
        if per not in ("frame", "robot"):
            raise InputError(f"{spec}: per={per!r}: expected per=frame or per=robot")
        _no_more(spec, query)
        return "udp", {"host": u.hostname, "port": port, "per": per}
    if u.scheme == "serial":
        device = (u.netloc + u.path) or ""
        if not device:
            raise InputError(f"{spec}: expected serial://DEVICE?baud=N (e.g. serial:///dev/ttyUSB0?baud=115200)")
        baud = query.pop("baud", "115200")
        if not baud.isdigit() or int(baud) <= 0:
            raise InputError(f"{spec}: baud={baud!r}: expected a positive integer")
        _no_more(spec, query)
        return "serial", {"device": device, "baud": int(baud)}
    raise InputError(f"{spec}: expected udp://HOST:PORT, serial://DEVICE?baud=N or dry-run")


def _no_more(spec: str, query: dict) -> None:
    if query:
        raise InputError(f"{spec}: unknown option {min(query)!r}")


def open_serial(device: str, baud: int, timeout: float | None = 0.0):
    """A pyserial port (pyserial is the optional extra ``[live]``)."""
    try:
        import serial
    except ImportError:
        raise InputError("serial links need pyserial: pip install 'visform[live]'") from None
    try:
        return serial.Serial(device, baud, timeout=timeout, write_timeout=0)
    except (serial.SerialException, OSError, ValueError) as exc:
        raise InputError(f"serial://{device}: cannot open: {exc}") from None


class RobotLink:
    """Sends each control step's voltages to the robots: the actuation of a
    live loop (`start(t)`, `apply(u, t, t_next)`, `stop()`, `close() -> dict`). Every packet
    gets the next sequence number and the monotonic clock at sending."""

    def __init__(self, spec: str, ids: Sequence[int], out=None, key: Key | None = None):
        self.spec = spec
        self.key = key
        self.session = new_session() if key is not None else None      # one per controller start
        self.ids = [int(i) for i in ids]
        if not 1 <= len(self.ids) <= MAX_ROBOTS or not all(1 <= i <= 255 for i in self.ids):
            raise InputError(f"{spec}: robot ids must be 1..255, at most {MAX_ROBOTS} robots")
        self.kind, opt = parse_link(spec)
        self.per_robot = opt.get("per") == "robot"
        self.seq = 0
        self.sent = self.errors = 0
        self.last_send = float("nan")      # monotonic time of the last packet sent, s
        self._out = out or sys.stdout
        self._sock = self._port = None
        self._closed = False
        if self.kind == "udp":
            try:
                info = socket.getaddrinfo(opt["host"], opt["port"], socket.AF_INET, socket.SOCK_DGRAM)
            except socket.gaierror as exc:
                raise InputError(f"{spec}: cannot resolve {opt['host']!r}: {exc.strerror}") from None
            self._addr = info[0][4]
            self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        elif self.kind == "serial":
            self._port = open_serial(opt["device"], opt["baud"])

    def send(self, u: NDArray, flags: int = 0) -> float:
        """Send voltages (n, 2) [uR, uL] V now; returns the send time (monotonic s)."""
        u = np.asarray(u, float)
        groups = [[i] for i in range(len(self.ids))] if self.per_robot else [list(range(len(self.ids)))]
        for g in groups:
            self.seq = (self.seq + 1) & 0xFFFFFFFF
            now = time.monotonic()
            packet = encode(self.seq, int(now * 1e6), [self.ids[i] for i in g], u[g],
                            [flags] * len(g), self.key, self.session or 0)
            self._write(packet, g, u, flags)
        self.last_send = time.monotonic()
        return self.last_send

    def _write(self, packet: bytes, group: list[int], u: NDArray, flags: int) -> None:
        try:
            if self.kind == "udp":
                self._sock.sendto(packet, self._addr)
            elif self.kind == "serial":
                self._port.write(slip_encode(packet))
            else:
                mv = to_millivolts(u[group])
                cmds = " ".join(f"{self.ids[i]}:{a / 1000:+.3f},{b / 1000:+.3f}" for i, (a, b) in zip(group, mv))
                where = "" if self.session is None else f"session={self.session:016x} "
                self._out.write(f"{where}seq={self.seq} t_us={int(time.monotonic() * 1e6)}"
                                f"{' STOP' if flags & FLAG_STOP else ''} {cmds}\n")
                self._out.flush()
            self.sent += 1
        except (OSError, ValueError) as exc:    # a full buffer, no route: counted, never fatal
            self.errors += 1
            if self.errors == 1:
                sys.stderr.write(f"visform: warning: {self.spec}: send failed: {exc}\n")

    def start(self, t: float) -> None:
        """Real robots keep their own time: nothing to set."""

    def apply(self, u: NDArray, t: float, t_next: float) -> None:
        """Send u now; the robots hold it until the next command (or their watchdog)."""
        self.send(u)

    def stop(self, times: int = 3) -> None:
        """Zero voltages with the stop flag, `times` times (a lost packet or two is expected)."""
        zero = np.zeros((len(self.ids), 2))
        for _ in range(times):
            self.send(zero, FLAG_STOP)

    def close(self) -> dict:
        """Motors off (`stop`), then the link closed."""
        if not self._closed:
            self.stop()
            for h in (self._sock, self._port):
                if h is not None:
                    h.close()
            self._closed = True
        return {"link": {"spec": self.spec, "protocol": VERSION if self.key is None else VERSION_KEYED,
                         "session": None if self.session is None else f"{self.session:016x}",
                         "packets_sent": self.sent, "send_errors": self.errors, "last_seq": self.seq}}
