"""RoboCup SSL-Vision's detection protocol, both ways: ``ssl://HOST:PORT``.

Out (:class:`SslPublisher`, ``visform track --publish ssl://...``): one
``SSL_WrapperPacket`` datagram per frame with its detection frame
(``frame_number``, ``t_capture`` and ``t_sent`` in Unix seconds, ``camera_id``)
and each detected robot (``robot_id``; ``x``, ``y`` in mm on the floor;
``orientation``, rad, the robot's forward direction; ``pixel_x``, ``pixel_y``,
the raw frame's pixels; ``confidence``) in ``robots_yellow`` or
``robots_blue`` by the robot's team; and once a second a geometry packet (the
field's size: the region of interest's extent on the floor). A multicast HOST
(224.0.0.0/4; SSL-Vision's default is 224.5.23.2:10006) is sent to with TTL 1
unless ``?ttl=N``, through the interface ``?iface=ADDRESS`` if given.

In (:class:`SslReceiver`): datagrams from ``ssl://HOST:PORT`` (a multicast
group is joined, on ``?iface=ADDRESS`` if given), each checked before anything
of it is used: undecodable, a stale ``frame_number`` of its camera, too many
robots, a coordinate that is not finite: the packet is dropped and counted; a
robot further from its last position than it can move since: that detection
is dropped and counted. Per camera the newest packet is kept; a robot's pose
is its newest detection over the cameras.

The messages are visform's own description of the protocol
(visform/io/ssl_proto/ssl_vision.proto, compiled into ssl_vision_pb2.py);
they need the ``protobuf`` package (``pip install 'visform[ssl]'``).
"""

from __future__ import annotations

import ipaddress
import math
import socket
import struct
import threading
import time
from dataclasses import dataclass
from typing import Sequence
from urllib.parse import parse_qs, urlsplit

import numpy as np

from visform.common.errors import InputError
from visform.common.types import Matrix3, Points

GEOMETRY_EVERY_S = 1.0    # a geometry packet this often, as SSL-Vision sends its own
MAX_ROBOTS = 64           # robots of one team in one packet: beyond, the packet is dropped
MAX_DATAGRAM = 65536
RECEIVE_BUFFER = 1 << 22   # bytes asked of the kernel for the receiver (it grants up to net.core.rmem_max)
PIP = "pip install 'visform[ssl]'"


def messages():
    """The generated protocol module (visform.io.ssl_proto.ssl_vision_pb2);
    InputError naming the pip command when protobuf is missing or too old."""
    try:
        from visform.io.ssl_proto import ssl_vision_pb2
    except ImportError:
        raise InputError(f"ssl://: SSL-Vision packets need the protobuf package: {PIP}") from None
    except Exception as exc:       # protobuf's VersionError: the runtime is older than the generated code
        raise InputError(f"ssl://: the installed protobuf cannot read visform's messages ({exc}): {PIP}") from None
    return ssl_vision_pb2


@dataclass(frozen=True)
class SslAddress:
    host: str
    port: int
    multicast: bool
    ttl: int = 1
    iface: str | None = None

    def __str__(self) -> str:
        return f"ssl://{self.host}:{self.port}"


def parse_ssl(spec: str, parameter: str) -> SslAddress:
    """``ssl://HOST:PORT[?ttl=N&iface=ADDRESS]``; InputError naming `parameter`."""
    parts = urlsplit(spec)
    try:
        port = parts.port
    except ValueError:
        port = None
    if parts.scheme != "ssl" or not parts.hostname or port is None or parts.path not in ("", "/"):
        raise InputError(f"{parameter} {spec}: expected ssl://HOST:PORT (e.g. ssl://224.5.23.2:10006)", parameter)
    opts = {k: v[-1] for k, v in parse_qs(parts.query, keep_blank_values=True).items()}
    unknown = set(opts) - {"ttl", "iface"}
    if unknown:
        raise InputError(f"{parameter} {spec}: unknown option {sorted(unknown)[0]!r} (ttl, iface)", parameter)
    try:
        ttl = int(opts.get("ttl", "1"))
    except ValueError:
        ttl = -1
    if not 0 <= ttl <= 255:
        raise InputError(f"{parameter} {spec}: ttl={opts['ttl']!r}: expected a whole number 0-255", parameter)
    iface = opts.get("iface") or None
    try:
        host = socket.getaddrinfo(parts.hostname, port, socket.AF_INET, socket.SOCK_DGRAM)[0][4][0]
        if iface is not None:
            socket.inet_aton(iface)
    except (socket.gaierror, OSError) as exc:
        bad = parts.hostname if iface is None or "host" in str(exc) else iface
        raise InputError(f"{parameter} {spec}: cannot resolve {bad!r}: {getattr(exc, 'strerror', exc) or exc}",
                         parameter) from None
    return SslAddress(host, port, ipaddress.ip_address(host).is_multicast, ttl, iface)


def field_size_mm(H: Matrix3, lens, size: tuple[int, int], roi: Points | None) -> tuple[int, int]:
    """The field's length (along x) and width (along y), mm: the extent on the
    floor of the region of interest (raw frame px; None: the whole frame),
    through the lens (undistorted) and the homography H (world m -> ideal px)."""
    from visform.camera.homography import unproject

    w, h = size
    poly = np.asarray(roi, float) if roi is not None else np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]],
                                                                    float)
    s = np.linspace(0.0, 1.0, 17)[:-1, None]              # the outline sampled: a lens bends the edges
    edges = np.concatenate([a + s * (b - a) for a, b in zip(poly, np.roll(poly, -1, axis=0))])
    if lens is not None:
        edges = lens.undistort(edges)
    xy = unproject(H, edges) * 1000.0
    ext = np.nanmax(xy, axis=0) - np.nanmin(xy, axis=0)
    return int(round(ext[0])), int(round(ext[1]))


class SslPublisher:
    """Sends SSL-Vision wrapper packets to `spec` (ssl://HOST:PORT) for robots
    `ids` of `teams` ("yellow" or "blue" per robot), seen by camera `camera_id`;
    `field` (length, width) mm goes out in the geometry packet once a second."""

    def __init__(self, spec: str, ids: Sequence[int], teams: Sequence[str], field: tuple[int, int],
                 camera_id: int = 0, parameter: str = "publish"):
        self.pb = messages()
        self.address = parse_ssl(spec, parameter)
        self.ids = np.array([int(i) for i in ids])
        if np.any(self.ids < 0):
            raise InputError(f"{parameter} {spec}: SSL robot ids are whole numbers >= 0, got {self.ids.min()}",
                             parameter)
        self.blue = np.array([t == "blue" for t in teams], bool)
        self.camera_id = int(camera_id)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            if self.address.multicast:
                self._sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, self.address.ttl)
                if self.address.iface:
                    self._sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF,
                                          socket.inet_aton(self.address.iface))
        except OSError as exc:
            self._sock.close()
            raise InputError(f"{parameter} {spec}: cannot send there: {exc.strerror or exc}", parameter) from None
        self.geometry = self.pb.SSL_WrapperPacket()
        f = self.geometry.geometry.field
        f.field_length, f.field_width = field
        f.goal_width = f.goal_depth = f.boundary_width = 0      # no goals on a formation rig
        self._geometry_bytes = self.geometry.SerializeToString()
        self._geometry_sent = -math.inf
        self._epoch = time.time() - time.monotonic()         # monotonic -> Unix seconds
        self.sent = self.errors = 0

    def packet(self, frame: int, t_capture: float, detected: np.ndarray, pixels: np.ndarray,
               world: np.ndarray, confidence: np.ndarray | None = None, t_sent: float | None = None) -> bytes:
        """One wrapper packet: `detected` (n,), `pixels` (n, 2) raw px, `world`
        (n, 3) x, y (m), orientation (rad); undetected or non-finite robots are
        left out. `t_sent` (Unix s) defaults to now."""
        pkt = self.pb.SSL_WrapperPacket()
        d = pkt.detection
        d.frame_number, d.t_capture, d.camera_id = int(frame) & 0xFFFFFFFF, float(t_capture), self.camera_id
        ok = np.asarray(detected, bool) & np.isfinite(world).all(axis=1) & np.isfinite(pixels).all(axis=1)
        mm = world[:, :2] * 1000.0
        conf = np.ones(len(self.ids)) if confidence is None else confidence
        for i in np.flatnonzero(ok).tolist():
            r = (d.robots_blue if self.blue[i] else d.robots_yellow).add()
            r.confidence, r.robot_id = float(conf[i]), int(self.ids[i])
            r.x, r.y, r.orientation = float(mm[i, 0]), float(mm[i, 1]), float(world[i, 2])
            r.pixel_x, r.pixel_y = float(pixels[i, 0]), float(pixels[i, 1])
        d.t_sent = time.time() if t_sent is None else float(t_sent)
        return pkt.SerializeToString()

    def send(self, frame: int, t_capture: float, detected: np.ndarray, pixels: np.ndarray,
             world: np.ndarray, confidence: np.ndarray | None = None) -> None:
        """The frame's packet (see :meth:`packet`), after the geometry packet when one is due."""
        now = time.monotonic()
        if now - self._geometry_sent >= GEOMETRY_EVERY_S:
            self._geometry_sent = now
            self._send(self._geometry_bytes)
        self._send(self.packet(frame, t_capture, detected, pixels, world, confidence))

    def unix_time(self, monotonic: float) -> float:
        """A monotonic clock reading as Unix seconds (the protocol's clock)."""
        return self._epoch + monotonic

    def _send(self, data: bytes) -> None:
        try:
            self._sock.sendto(data, (self.address.host, self.address.port))
            self.sent += 1
        except OSError:           # nobody listening, no route: counted, tracking goes on
            self.errors += 1

    def close(self) -> None:
        self._sock.close()


@dataclass(frozen=True)
class Detection:
    """One robot's newest accepted detection: world pose (m, rad), its camera,
    when its packet arrived (monotonic s) and the camera's capture time."""

    x: float
    y: float
    theta: float
    camera_id: int
    wall: float
    t_capture: float
    confidence: float


DROP_REASONS = ("undecodable", "no_detection", "stale", "too_many", "not_finite", "jump", "no_orientation")


class SslReceiver:
    """Listens on `spec` (ssl://HOST:PORT) for the robots `ids` of `teams`
    ("yellow" or "blue" per robot), in a daemon thread. `max_speed` (m/s): a robot
    further from its last accepted position than ``max_speed * (dt +
    slack_s) + slack_m`` is a jump (dropped). ``dropped`` counts the packets
    and detections dropped, by reason (DROP_REASONS); ``packets`` those
    accepted. ``wait(timeout)`` blocks for the next accepted packet."""

    def __init__(self, spec: str, ids: Sequence[int], teams: Sequence[str], max_speed: float,
                 slack_s: float = 0.1, slack_m: float = 0.05, parameter: str = "source"):
        self.pb = messages()
        self.address = parse_ssl(spec, parameter)
        self.keys = {(t, int(i)): k for k, (i, t) in enumerate(zip(ids, teams))}
        self.n = len(self.keys)
        self.max_speed, self.slack_s, self.slack_m = float(max_speed), float(slack_s), float(slack_m)
        self.dropped = dict.fromkeys(DROP_REASONS, 0)
        self.packets = self.geometry = 0
        self.field: tuple[int, int] | None = None       # the sender's field size, mm, once heard
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        a = self.address
        try:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)   # more listeners, as SSL's tools
            # datagrams that come while the loop holds the interpreter wait in the kernel (capped at rmem_max)
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER)
            if a.multicast:
                self._sock.bind((a.host, a.port))     # the group's address: its datagrams only, no unicast listener
                member = socket.inet_aton(a.iface) if a.iface else struct.pack("=I", socket.INADDR_ANY)
                mreq = socket.inet_aton(a.host) + member    # ip_mreq: group, interface (any: the kernel's route)
                self._sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
            else:
                self._sock.bind((a.host, a.port))
        except OSError as exc:
            self._sock.close()
            raise InputError(f"{parameter} {spec}: cannot listen there: {exc.strerror or exc}", parameter) from None
        self.port = self._sock.getsockname()[1]
        self._sock.settimeout(0.1)
        self._cond = threading.Condition()
        self._last_frame: dict[int, tuple[int, float]] = {}   # camera_id -> (frame_number, wall)
        self._robots: list[Detection | None] = [None] * self.n
        self.seq = 0                         # accepted packets so far (the loop's "new packet" test)
        self.last_wall = math.nan            # when the newest accepted packet arrived (monotonic s)
        self.period = math.nan               # their mean spacing (s)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._listen, name=f"ssl {spec}", daemon=True)
        self._thread.start()

    def _listen(self) -> None:
        while not self._stop.is_set():
            try:
                data = self._sock.recv(MAX_DATAGRAM)
            except TimeoutError:
                continue
            except OSError:
                break
            self.take(data, time.monotonic())

    def take(self, data: bytes, wall: float) -> bool:
        """Check and merge one datagram that arrived at `wall`; whether it was accepted."""
        pkt = self.pb.SSL_WrapperPacket()
        try:
            pkt.ParseFromString(data)
        except Exception:                   # DecodeError, or anything a hostile datagram triggers
            return self._drop("undecodable")
        if not pkt.IsInitialized():         # a required field missing (or sent with another wire type)
            return self._drop("undecodable")
        if pkt.HasField("geometry"):
            self.geometry += 1
            self.field = (pkt.geometry.field.field_length, pkt.geometry.field.field_width)
        if not pkt.HasField("detection"):
            return False if pkt.HasField("geometry") else self._drop("no_detection")
        d = pkt.detection
        if len(d.robots_yellow) > MAX_ROBOTS or len(d.robots_blue) > MAX_ROBOTS or len(d.balls) > MAX_ROBOTS:
            return self._drop("too_many")
        if not math.isfinite(d.t_capture):
            return self._drop("not_finite")
        seen = []
        for team, robots in (("yellow", d.robots_yellow), ("blue", d.robots_blue)):
            for r in robots:
                if not (math.isfinite(r.x) and math.isfinite(r.y) and math.isfinite(r.orientation)
                        and math.isfinite(r.confidence)):
                    return self._drop("not_finite")
                k = self.keys.get((team, r.robot_id)) if r.HasField("robot_id") else None
                if k is not None:
                    seen.append((k, r))
        with self._cond:
            last = self._last_frame.get(d.camera_id)
            # a frame number not after the camera's last is stale; after a silence a new count is taken
            if last is not None and d.frame_number <= last[0] and wall - last[1] < 0.5:
                return self._drop("stale")
            self._last_frame[d.camera_id] = (d.frame_number, wall)
            best: dict[int, object] = {}
            for k, r in seen:                  # one detection per robot: the most confident
                if k not in best or r.confidence > best[k].confidence:
                    best[k] = r
            for k, r in best.items():
                if not r.HasField("orientation"):
                    self.dropped["no_orientation"] += 1
                    continue
                x, y = r.x / 1000.0, r.y / 1000.0
                prev = self._robots[k]
                if prev is not None:
                    reach = self.max_speed * (wall - prev.wall + self.slack_s) + self.slack_m
                    if math.hypot(x - prev.x, y - prev.y) > reach:
                        self.dropped["jump"] += 1
                        continue
                self._robots[k] = Detection(x, y, r.orientation, d.camera_id, wall, d.t_capture, r.confidence)
            self.packets += 1
            self.seq += 1
            if self.seq > 1:                   # the mean spacing of accepted packets (an EMA, s)
                gap = wall - self.last_wall
                self.period = gap if math.isnan(self.period) else 0.9 * self.period + 0.1 * gap
            self.last_wall = wall
            self._cond.notify_all()
        return True

    def _drop(self, reason: str) -> bool:
        with self._cond:
            self.dropped[reason] += 1
        return False

    def wait(self, seq: int, timeout: float) -> int:
        """The accepted-packet count once it passes `seq`, or after `timeout` s."""
        with self._cond:
            self._cond.wait_for(lambda: self.seq > seq, max(0.0, timeout))
            return self.seq

    def poses(self, since: float) -> tuple[np.ndarray, np.ndarray, float]:
        """(n, 3) world poses [x, y, theta] (m, rad) of the robots detected in
        a packet that arrived after `since` (monotonic s), the (n,) mask, and
        when the newest accepted packet arrived (the next call's `since`)."""
        z = np.full((self.n, 3), np.nan)
        with self._cond:
            robots, newest = list(self._robots), self.last_wall
        for k, r in enumerate(robots):
            if r is not None and r.wall > since:
                z[k] = (r.x, r.y, r.theta)
        return z, np.isfinite(z[:, 0]), newest

    def silent_for(self, now: float | None = None) -> float:
        """Seconds since the newest accepted packet (inf before the first)."""
        return (time.monotonic() if now is None else now) - self.last_wall if self.seq else math.inf

    def report(self) -> dict:
        return {"packets": self.packets, "geometry_packets": self.geometry, "dropped": dict(self.dropped)}

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self._sock.close()

