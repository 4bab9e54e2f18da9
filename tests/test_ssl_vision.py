"""SSL-Vision's detection protocol (visform.io.ssl_vision): wire
compatibility against bytes built here by hand from the protocol's field
numbers and wire types (protobuf's encoding: a tag is ``field << 3 | type``
as a varint; type 0 varint, 1 fixed64 (double), 2 length-delimited, 5
fixed32 (float), little-endian), both ways; the checks of received packets;
the address parsing. Sockets on 127.0.0.1 only; every loop is bounded."""

from __future__ import annotations

import csv
import json
import math
import pathlib
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from ssl_wire import f32, f64, sub, u32

from visform.common.errors import InputError
from visform.io.ssl_vision import DROP_REASONS, SslPublisher, SslReceiver, messages, parse_ssl

pytest.importorskip("google.protobuf")


# two robots of each team: (id, x mm, y mm, orientation rad, pixel_x, pixel_y, confidence); values
# exact in float32, so a decode and a re-encode meet the hand-built bytes exactly
YELLOW = [(0, 1250.5, -300.25, 1.5, 640.5, 100.25, 1.0), (3, -12.125, 450.0, -3.0, 10.0, 700.75, 0.5)]
BLUE = [(1, 0.0, 0.0, 0.0, 320.0, 240.0, 0.75), (2, -999.5, -1.0, 3.125, 1279.0, 0.5, 1.0)]
FRAME, T_CAPTURE, T_SENT, CAMERA = 300, 1_766_534_400.25, 1_766_534_400.265625, 1


def robot_bytes(r) -> bytes:
    rid, x, y, th, px, py, c = r      # SSL_DetectionRobot: confidence 1, robot_id 2, x 3, y 4, orientation 5,
    return f32(1, c) + u32(2, rid) + f32(3, x) + f32(4, y) + f32(5, th) + f32(6, px) + f32(7, py)  # pixel 6, 7


def hand_packet() -> bytes:
    """SSL_WrapperPacket { detection (1): SSL_DetectionFrame { frame_number 1, t_capture 2 (double),
    t_sent 3 (double), camera_id 4, robots_yellow 6, robots_blue 7 } }."""
    frame = (u32(1, FRAME) + f64(2, T_CAPTURE) + f64(3, T_SENT) + u32(4, CAMERA)
             + b"".join(sub(6, robot_bytes(r)) for r in YELLOW) + b"".join(sub(7, robot_bytes(r)) for r in BLUE))
    return sub(1, frame)


def test_our_messages_decode_hand_built_bytes():
    pkt = messages().SSL_WrapperPacket()
    pkt.ParseFromString(hand_packet())
    d = pkt.detection
    assert (d.frame_number, d.t_capture, d.t_sent, d.camera_id) == (FRAME, T_CAPTURE, T_SENT, CAMERA)
    for robots, want in ((d.robots_yellow, YELLOW), (d.robots_blue, BLUE)):
        got = [(r.robot_id, r.x, r.y, r.orientation, r.pixel_x, r.pixel_y, r.confidence) for r in robots]
        assert got == want
    assert not pkt.HasField("geometry")


def test_our_messages_encode_the_hand_built_bytes():
    pb = messages()
    pkt = pb.SSL_WrapperPacket()
    d = pkt.detection
    d.frame_number, d.t_capture, d.t_sent, d.camera_id = FRAME, T_CAPTURE, T_SENT, CAMERA
    for robots, rows in ((d.robots_yellow, YELLOW), (d.robots_blue, BLUE)):
        for rid, x, y, th, px, py, c in rows:
            r = robots.add()
            r.confidence, r.robot_id, r.x, r.y, r.orientation, r.pixel_x, r.pixel_y = c, rid, x, y, th, px, py
    assert pkt.SerializeToString() == hand_packet()


def test_the_publisher_writes_the_hand_built_bytes():
    """SslPublisher.packet from poses in metres (robots in yellow-blue-blue-yellow order) gives the same bytes."""
    rows = [YELLOW[0], BLUE[0], BLUE[1], YELLOW[1]]
    pub = SslPublisher("ssl://127.0.0.1:9", [r[0] for r in rows], ["yellow", "blue", "blue", "yellow"],
                       (1600, 1200), camera_id=CAMERA)
    try:
        world = np.array([[r[1] / 1000.0, r[2] / 1000.0, r[3]] for r in rows])
        pixels = np.array([[r[4], r[5]] for r in rows])
        data = pub.packet(FRAME, T_CAPTURE, np.ones(4, bool), pixels, world, np.array([r[6] for r in rows]),
                          t_sent=T_SENT)
    finally:
        pub.close()
    assert data == hand_packet()


def test_geometry_packet_field_numbers():
    """SSL_WrapperPacket { geometry (2): SSL_GeometryData { field (1): SSL_GeometryFieldSize {
    field_length 1, field_width 2, goal_width 3, goal_depth 4, boundary_width 5 (int32 varints) } } }."""
    pub = SslPublisher("ssl://127.0.0.1:9", [1], ["yellow"], (1600, 1200))
    try:
        data = pub._geometry_bytes
    finally:
        pub.close()
    field = u32(1, 1600) + u32(2, 1200) + u32(3, 0) + u32(4, 0) + u32(5, 0)
    assert data == sub(2, sub(1, field))


@pytest.mark.parametrize("spec, msg", [
    ("udp://127.0.0.1:5", "expected ssl://HOST:PORT"),
    ("ssl://127.0.0.1", "expected ssl://HOST:PORT"),
    ("ssl://224.5.23.2:10006?ttl=300", "ttl='300'"),
    ("ssl://224.5.23.2:10006?hops=2", "unknown option 'hops'"),
])
def test_bad_addresses_are_one_line(spec, msg):
    with pytest.raises(InputError, match=msg):
        parse_ssl(spec, "publish")


def test_multicast_is_told_from_unicast():
    a = parse_ssl("ssl://224.5.23.2:10006?ttl=3&iface=127.0.0.1", "publish")
    assert a.multicast and a.ttl == 3 and a.iface == "127.0.0.1"
    b = parse_ssl("ssl://127.0.0.1:10006", "publish")
    assert not b.multicast and b.ttl == 1


def wrapper(frame: int, robots, camera: int = 0, t: float = 1.0) -> bytes:
    body = u32(1, frame) + f64(2, t) + f64(3, t) + u32(4, camera) + b"".join(sub(6, robot_bytes(r)) for r in robots)
    return sub(1, body)


def test_receiver_checks_and_merges():
    """Stale frame numbers, NaN, jumps and undecodable bytes are dropped and counted; the
    newest detection over two cameras is kept (fed through `take`, no socket traffic)."""
    rx = SslReceiver("ssl://127.0.0.1:0", [0, 3], ["yellow", "yellow"], max_speed=0.5)
    try:
        now = time.monotonic()
        assert rx.take(wrapper(10, [YELLOW[0]]), now)
        assert not rx.take(wrapper(10, [YELLOW[0]]), now + 0.03)                # stale: same frame number
        assert not rx.take(wrapper(9, [YELLOW[0]]), now + 0.03)                 # stale: older
        nan = (0, math.nan, 0.0, 0.0, 1.0, 1.0, 1.0)
        assert not rx.take(wrapper(11, [nan]), now + 0.03)                     # not finite
        assert not rx.take(hand_packet()[:-3], now + 0.03)                     # truncated
        jump = (0, 1250.5 + 400.0, -300.25, 1.5, 1.0, 1.0, 1.0)               # 0.4 m in 0.03 s at 0.5 m/s
        assert rx.take(wrapper(12, [jump, YELLOW[1]]), now + 0.03)
        assert rx.dropped["jump"] == 1
        moved = (0, 1260.5, -300.25, 1.25, 1.0, 1.0, 1.0)                      # 1 cm: accepted, camera 2
        assert rx.take(wrapper(1, [moved], camera=2), now + 0.06)
        z, seen, _ = rx.poses(since=now - 1.0)
        assert seen.tolist() == [True, True]
        np.testing.assert_allclose(z[0], [1.2605, -0.30025, 1.25], atol=1e-6)
        np.testing.assert_allclose(z[1], [-0.012125, 0.45, -3.0], atol=1e-6)
        assert {k: v for k, v in rx.dropped.items() if v} == {"stale": 2, "not_finite": 1, "undecodable": 1,
                                                               "jump": 1}
        assert rx.packets == 3 and set(rx.dropped) == set(DROP_REASONS)
    finally:
        rx.close()


def test_publisher_to_receiver_over_udp():
    """A packet sent to 127.0.0.1 arrives whole (bounded wait)."""
    rx = SslReceiver("ssl://127.0.0.1:0", [5], ["blue"], max_speed=1.0)
    pub = SslPublisher(f"ssl://127.0.0.1:{rx.port}", [5], ["blue"], (1000, 800))
    try:
        pub.send(1, pub.unix_time(time.monotonic()), np.array([True]), np.array([[10.0, 20.0]]),
                 np.array([[0.25, -0.125, 0.5]]))
        assert rx.wait(0, timeout=2.0) == 1
        z, seen, _ = rx.poses(since=-math.inf)
        assert seen.tolist() == [True]
        np.testing.assert_allclose(z[0], [0.25, -0.125, 0.5], atol=1e-6)
        assert rx.field == (1000, 800) and rx.geometry == 1
    finally:
        pub.close()
        rx.close()


def test_multicast_on_loopback():
    """Multicast to a group on the loopback interface reaches a member (skipped where the
    system has no multicast route on lo)."""
    group = "239.255.23.2"
    try:
        rx = SslReceiver(f"ssl://{group}:0?iface=127.0.0.1", [1], ["yellow"], max_speed=1.0)
    except InputError as exc:
        pytest.skip(f"no multicast here: {exc}")
    try:
        pub = SslPublisher(f"ssl://{group}:{rx.port}?iface=127.0.0.1", [1], ["yellow"], (1000, 800))
        try:
            for k in range(20):                      # bounded: a multicast route may take a moment
                pub.send(k + 1, 1.0 + k, np.array([True]), np.array([[1.0, 2.0]]), np.array([[0.1, 0.2, 0.3]]))
                if rx.wait(0, timeout=0.1):
                    break
        finally:
            pub.close()
        if rx.seq == 0:
            pytest.skip("multicast on the loopback interface is not routed here")
        assert rx.poses(since=-math.inf)[1].tolist() == [True]
    finally:
        rx.close()



VSS_DOTS = pathlib.Path(__file__).parent.parent / "datasets" / "vss-dots"


class Listener:
    """Every datagram to 127.0.0.1:port, read by a thread until `close()`."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self.port = self.sock.getsockname()[1]
        self.data: list[bytes] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while not self._stop.is_set():
            try:
                self.data.append(self.sock.recv(65536))
            except TimeoutError:
                continue

    def close(self) -> list[bytes]:
        time.sleep(0.3)                     # the last datagrams in flight
        self._stop.set()
        self._thread.join()
        self.sock.close()
        return self.data


def test_track_publishes_every_detection_in_mm(tmp_path):
    """`visform track datasets/vss-dots --publish ssl://127.0.0.1:PORT`: a packet per frame,
    every detection of poses.csv in it, x and y within 0.01 mm of poses.csv's world columns
    (m, 6 decimals: 0.001 mm) * 1000, the orientation within 1e-5 rad of theta (float32), the
    pixels within 1e-3 px of the raw u, v (4 decimals); the team from the markers file."""
    meta = json.loads((VSS_DOTS / "meta.json").read_text())
    markers = tmp_path / "markers.json"
    robots = [dict(r, team="blue" if r["id"] % 2 == 0 else "yellow") for r in meta["robots"]]
    markers.write_text(json.dumps({"robots": robots, **({"marker": meta["marker"]} if "marker" in meta else {})}))
    rx = Listener()
    try:
        subprocess.run([sys.executable, "-m", "visform", "track", str(VSS_DOTS), "--out", str(tmp_path / "t"),
                        "--markers", str(markers), "--publish", f"ssl://127.0.0.1:{rx.port}"],
                       check=True, capture_output=True, timeout=300)
    finally:
        data = rx.close()
    pb = messages()
    frames, geometry = {}, []
    for x in data:
        pkt = pb.SSL_WrapperPacket()
        pkt.ParseFromString(x)
        if pkt.HasField("geometry"):
            geometry.append(pkt.geometry.field)
        if pkt.HasField("detection"):
            d = pkt.detection
            frames[d.frame_number] = d
    with (tmp_path / "t" / "poses.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert sorted(frames) == sorted({int(r["frame"]) for r in rows})
    assert geometry and geometry[0].field_length > 0 and geometry[0].field_width > 0
    checked = 0
    for row in rows:
        d = frames[int(row["frame"])]
        rid = int(row["robot"])
        team = d.robots_blue if rid % 2 == 0 else d.robots_yellow
        got = [r for r in team if r.robot_id == rid]
        other = d.robots_yellow if rid % 2 == 0 else d.robots_blue
        assert not [r for r in other if r.robot_id == rid]
        if row["detected"] != "1":
            assert got == []
            continue
        (r,) = got
        assert abs(r.x - 1000.0 * float(row["x"])) <= 0.01 and abs(r.y - 1000.0 * float(row["y"])) <= 0.01
        assert abs(math.remainder(r.orientation - float(row["theta"]), 2 * math.pi)) <= 1e-5
        assert abs(r.pixel_x - float(row["u"])) <= 1e-3 and abs(r.pixel_y - float(row["v"])) <= 1e-3
        checked += 1
    assert checked >= 0.9 * len(rows)


def test_publishing_without_a_homography_is_refused_in_one_line(tmp_path):
    markers = tmp_path / "markers.json"
    markers.write_text(json.dumps({"robots": json.loads((VSS_DOTS / "meta.json").read_text())["robots"]}))
    p = subprocess.run([sys.executable, "-m", "visform", "track", str(VSS_DOTS / "frames"), "--out",
                        str(tmp_path / "t"), "--markers", str(markers), "--publish", "ssl://127.0.0.1:9"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "a homography is needed" in p.stderr, p.stderr
    assert not (tmp_path / "t" / "poses.csv").exists()


def test_teams_from_the_markers_file_and_the_calibration(tmp_path):
    """The markers file's team beats the calibration's [teams]; the default is yellow; a bad
    value is one line naming the field."""
    from visform.session.resolver import resolve
    from visform.sim import scenario

    s = scenario.load("paper-experiment")
    cal = tmp_path / "cal.toml"
    cal.write_text('[teams]\n2 = "blue"\n3 = "blue"\n')
    markers = tmp_path / "markers.json"
    markers.write_text(json.dumps({"robots": [{"id": r.id, "front": list(r.front), "back": list(r.back),
                                               **({"team": "yellow"} if r.id == 3 else {})} for r in s.robots]}))
    assert resolve(s).teams == ["yellow"] * 3
    assert resolve(s, calibration=cal).teams == ["yellow", "blue", "blue"]
    assert resolve(s, calibration=cal, markers=markers).teams == ["yellow", "blue", "yellow"]
    cal.write_text('[teams]\n2 = "red"\n')
    with pytest.raises(InputError, match=r"teams\.2: expected \"yellow\" or \"blue\", got 'red'"):
        resolve(s, calibration=cal)


def test_sensing_turns_packets_into_world_speeds():
    """A robot driving straight at 0.1 m/s along 0.5 rad, one packet per 0.02 s step (mm on the
    wire): the filters' speed along the heading converges to 0.1 m/s and the turn rate to 0
    (a g-h filter follows a constant velocity exactly once settled; 1e-6 after 200 steps)."""
    from visform.estimation.spec import EstimationSpec
    from visform.sim.ssl_sensing import SslSensing

    rx = SslReceiver("ssl://127.0.0.1:0", [7], ["blue"], max_speed=1.0)
    pub = SslPublisher("ssl://127.0.0.1:9", [7], ["blue"], (1000, 1000))
    try:
        sensing = SslSensing(rx, EstimationSpec(), 0.02)
        wall0 = time.monotonic() - 5.0              # arrivals 5 s ago to 1 s ago: before the steps below
        for k in range(200):
            d = 0.1 * 0.02 * k
            pose = np.array([[0.1 + d * math.cos(0.5), -0.2 + d * math.sin(0.5), 0.5]])
            assert rx.take(pub.packet(k + 1, 1.0 + 0.02 * k, np.array([True]), np.zeros((1, 2)), pose),
                           wall0 + 0.02 * k)
            z, seen, _ = rx.poses(since=wall0 + 0.02 * k - 0.01)       # this packet's, as a step takes it
            m = sensing.measured(z, seen)
        assert not m.coasting[0] and not m.stale[0]
        np.testing.assert_allclose(m.pose[0], pose[0], atol=1e-6)
        assert abs(m.speed[0] - 0.1) < 1e-6 and abs(m.turn_rate[0]) < 1e-6
        rx.take(pub.packet(250, 8.0, np.array([True]), np.zeros((1, 2)), pose), time.monotonic())
        m = sensing.measure(4.0)                     # the first step: takes the newest packet
        assert not m.coasting[0] and sensing.last.seq == 201
        m = sensing.measure(4.02)                    # no new packet: the step coasts (half a period late)
        assert m.coasting[0] and sensing.coasted == 1
        rx.take(pub.packet(300, 9.0, np.array([True]), np.zeros((1, 2)), pose), time.monotonic())
        m = sensing.measure(4.04)                    # a packet in the step's window: taken
        assert not m.coasting[0] and sensing.coasted == 1 and sensing.last.seq == 202
    finally:
        pub.close()
        sensing.close()
