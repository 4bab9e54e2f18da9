"""The wire protocol between the controller and the robots, and the links
that carry it (UDP, serial, dry run).

One packet carries the voltages of one or more robots (little-endian, packed;
the README shows the same layout as a C struct)::

    offset size  field
    0      2     magic    b"VF"
    2      1     version  1
    3      1     count    robot entries that follow (1..MAX_ROBOTS)
    4      4     seq      uint32, +1 per packet sent (wraps)
    8      8     t_us     uint64, the sender's monotonic clock at sending, us
    16     6*k   entries  {uint8 id, uint8 flags, int16 uR_mV, int16 uL_mV}
    16+6k  4     crc      uint32 CRC-32 (zlib.crc32) of every byte before it

`flags` bit 0 (FLAG_STOP) asks for motors off now. Over UDP one packet is one
datagram (all robots in one, or one per robot); over serial each packet is
SLIP-framed (RFC 1055). A receiver accepts a robot's entry when the packet's
magic, version, length and CRC are right and its seq is newer than the last
one accepted for that robot (or that robot's watchdog has fired: a restarted
sender starts again from seq 0). The watchdog: motors off after
WATCHDOG_S without a valid command.
"""

from __future__ import annotations

import socket
import struct
import sys
import time
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from urllib.parse import parse_qs, urlsplit

import numpy as np
from numpy.typing import NDArray

from visform.common.errors import InputError

MAGIC = b"VF"
VERSION = 1
MAX_ROBOTS = 32
WATCHDOG_S = 0.25                  # motors off after this long without a valid command
FLAG_STOP = 0x01
HEADER = struct.Struct("<2sBBIQ")   # magic, version, count, seq, t_us: 16 bytes
ENTRY = np.dtype([("id", "u1"), ("flags", "u1"), ("uR_mV", "<i2"), ("uL_mV", "<i2")])   # 6 bytes
CRC = struct.Struct("<I")
MIN_PACKET = HEADER.size + ENTRY.itemsize + CRC.size
MAX_PACKET = HEADER.size + MAX_ROBOTS * ENTRY.itemsize + CRC.size
MV_LIMIT = 32767                    # int16: +-32.767 V on the wire

SLIP_END, SLIP_ESC = b"\xc0", b"\xdb"
SLIP_ESC_END, SLIP_ESC_ESC = b"\xdb\xdc", b"\xdb\xdd"


class PacketError(ValueError):
    """A packet that is not a valid command; `reason` is one of REASONS."""

    REASONS = ("short", "oversized", "magic", "version", "length", "crc")

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


@dataclass(frozen=True)
class Packet:
    seq: int
    t_us: int
    ids: NDArray[np.uint8]          # (k,)
    flags: NDArray[np.uint8]        # (k,)
    volts: NDArray[np.float64]      # (k, 2) [uR, uL] V


def to_millivolts(volts: NDArray) -> NDArray[np.int16]:
    """(k, 2) V -> int16 mV, rounded; non-finite -> 0, beyond +-32.767 V clipped."""
    mv = np.where(np.isfinite(volts), np.asarray(volts, float) * 1000.0, 0.0)
    return np.clip(np.rint(mv), -MV_LIMIT, MV_LIMIT).astype(np.int16)


def encode(seq: int, t_us: int, ids: Sequence[int], volts: NDArray, flags: Sequence[int] | None = None) -> bytes:
    """One packet for robots `ids` with voltages `volts` (k, 2) [uR, uL] V."""
    k = len(ids)
    if not 1 <= k <= MAX_ROBOTS:
        raise ValueError(f"a packet carries 1..{MAX_ROBOTS} robots, got {k}")
    entries = np.zeros(k, ENTRY)
    entries["id"] = ids
    entries["flags"] = 0 if flags is None else flags
    mv = to_millivolts(np.asarray(volts, float).reshape(k, 2))
    entries["uR_mV"], entries["uL_mV"] = mv[:, 0], mv[:, 1]
    body = HEADER.pack(MAGIC, VERSION, k, seq & 0xFFFFFFFF, t_us & 0xFFFFFFFFFFFFFFFF) + entries.tobytes()
    return body + CRC.pack(zlib.crc32(body))


def decode(data: bytes) -> Packet:
    """The packet in `data`, or PacketError naming what is wrong with it."""
    if len(data) > MAX_PACKET:
        raise PacketError("oversized")
    if len(data) < MIN_PACKET:
        raise PacketError("short")
    magic, version, count, seq, t_us = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise PacketError("magic")
    if version != VERSION:
        raise PacketError("version")
    if not 1 <= count <= MAX_ROBOTS or len(data) != HEADER.size + count * ENTRY.itemsize + CRC.size:
        raise PacketError("length")
    if CRC.unpack_from(data, len(data) - CRC.size)[0] != zlib.crc32(data[:-CRC.size]):
        raise PacketError("crc")
    e = np.frombuffer(data, ENTRY, count, HEADER.size)
    volts = np.column_stack([e["uR_mV"], e["uL_mV"]]).astype(float) / 1000.0
    return Packet(seq, t_us, e["id"].copy(), e["flags"].copy(), volts)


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
    applies the watchdog. Times are the receiver's monotonic clock, s."""

    ids: Sequence[int]
    u_max: float = MV_LIMIT / 1000.0
    watchdog_s: float = WATCHDOG_S
    counts: dict = field(default_factory=lambda: dict.fromkeys(
        ("packets", "accepted", "stale", "unknown_id", *PacketError.REASONS), 0))

    def __post_init__(self):
        n = len(self.ids)
        self._index = {int(r): i for i, r in enumerate(self.ids)}
        self._u = np.zeros((n, 2))
        self._seq = np.zeros(n, np.int64)
        self._valid_at = np.full(n, -np.inf)     # time of the last valid command
        self._live = np.zeros(n, bool)           # watchdog not fired
        self.trips: list[tuple[float, int]] = []  # (time, robot id) the watchdog stopped a robot
        self.latency_us: list[int] = []          # receive time - packet t_us (same clock only)

    def feed(self, data: bytes, now: float) -> None:
        """One datagram or one SLIP frame, received at `now`."""
        self.counts["packets"] += 1
        try:
            p = decode(data)
        except PacketError as exc:
            self.counts[exc.reason] += 1
            return
        self._expire(now)
        for rid, flag, u, in zip(p.ids.tolist(), p.flags.tolist(), p.volts):
            i = self._index.get(rid)
            if i is None:
                self.counts["unknown_id"] += 1
                continue
            if self._live[i] and not seq_newer(p.seq, int(self._seq[i])):
                self.counts["stale"] += 1
                continue
            self.counts["accepted"] += 1
            self._seq[i] = p.seq
            self._valid_at[i] = now
            self._live[i] = not flag & FLAG_STOP
            self._u[i] = np.clip(u, -self.u_max, self.u_max) if self._live[i] else 0.0
        if len(self.latency_us) < 100_000:
            self.latency_us.append(int(now * 1e6) - p.t_us)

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

    def __init__(self, spec: str, ids: Sequence[int], out=None):
        self.spec = spec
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
                            [flags] * len(g))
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
                self._out.write(f"seq={self.seq} t_us={int(time.monotonic() * 1e6)}"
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
        return {"link": {"spec": self.spec, "packets_sent": self.sent, "send_errors": self.errors,
                         "last_seq": self.seq}}
