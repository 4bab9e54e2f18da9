"""`visform rig`: the real-time world behind an MJPEG camera and the robot
link. All traffic on 127.0.0.1; every rig stops by itself (--duration)."""

from __future__ import annotations

import socket
import time

import cv2
import numpy as np
import pytest
from rig_helpers import Rig

from visform.io import robot_link as rl

pytestmark = pytest.mark.slow


def _udp(link: str) -> tuple[socket.socket, tuple[str, int]]:
    host, port = link[len("udp://"):].rsplit(":", 1)
    return socket.socket(socket.AF_INET, socket.SOCK_DGRAM), (host, int(port))


def _fuzz(rng: np.random.Generator) -> tuple[list[bytes], dict[str, int]]:
    """Packets a rig must count and drop, with the count it must give each kind."""
    good = rl.encode(1, 0, [1, 2, 3], np.ones((3, 2)))
    sent = {"short": 0, "oversized": 0, "crc": 0, "unknown_id": 0, "magic": 0}
    out = []
    for k in range(600):
        kind = ["short", "oversized", "crc", "unknown_id", "magic", "noise"][k % 6]
        if kind == "short":
            p = rng.bytes(int(rng.integers(0, rl.MIN_PACKET)))
        elif kind == "oversized":
            p = rng.bytes(int(rng.integers(rl.MAX_PACKET + 1, 9000)))
        elif kind == "crc":                           # one bit flipped after the header's checks
            q = bytearray(good)
            q[int(rng.integers(4, len(q)))] ^= 1 << int(rng.integers(8))
            p = bytes(q)
        elif kind == "unknown_id":
            p = rl.encode(10_000 + k, 0, [int(rng.integers(4, 256))], rng.normal(0, 5, (1, 2)))
        elif kind == "magic":
            p = b"XY" + rng.bytes(int(rng.integers(rl.MIN_PACKET, rl.MAX_PACKET)) - 2)
        else:                                          # random bytes that look like our header
            p = b"VF\x01" + bytes([int(rng.integers(1, 40))]) + rng.bytes(int(rng.integers(0, 300)))
            try:
                rl.decode(p)
            except rl.PacketError as exc:
                kind = exc.reason
        sent[kind] = sent.get(kind, 0) + 1
        out.append(p)
    return out, sent


def test_rig_serves_its_camera_drops_bad_packets_and_stops_robots_by_watchdog(tmp_path):
    rig = Rig(tmp_path, "--link", "udp://127.0.0.1:0")
    try:
        cap = cv2.VideoCapture(rig.camera, cv2.CAP_FFMPEG)    # as any IP camera
        ok, frame = cap.read()
        cap.release()
        assert ok and frame.shape == (480, 640, 3) and frame.std() > 5

        sock, addr = _udp(rig.link)
        packets, sent = _fuzz(np.random.default_rng(15))
        for i, p in enumerate(packets):
            sock.sendto(p, addr)
            if i % 20 == 19:
                time.sleep(0.002)                        # paced: the kernel drops none
            if i % 100 == 99:                            # and in step with the rig however loaded
                rig.wait_for(lambda st: st["counts"]["packets"] == i + 1)
        u = np.array([[3.0, 3.0], [2.0, 2.5], [-1.0, 1.0]])
        for seq in range(1, 31):                         # 1 s of valid commands at 30 Hz
            time.sleep(1 / 30)
            sock.sendto(rl.encode(seq, int(time.monotonic() * 1e6), [1, 2, 3], u), addr)
        last = time.monotonic()
        rig.wait_for(lambda st: len(st["watchdog_trips"]) == 3 and st["counts"]["packets"] == len(packets) + 30)
        time.sleep(0.1)
        report = rig.stop()
    finally:
        rig.kill()
    c = report["counts"]
    assert c["packets"] == len(packets) + 30
    for kind, count in sent.items():
        assert c[kind] == count, kind
    assert c["accepted"] == 90 and c["stale"] == 0
    # watchdog: every robot stopped 0.25 s after the last command, within 0.3 s
    trips = {t["robot"]: t["wall"] - last for t in report["watchdog_trips"]}
    assert sorted(trips) == [1, 2, 3]
    assert all(0.24 <= d <= 0.3 for d in trips.values()), trips
    truth = rig.truth()
    driven = (truth["wall"] > last - 0.5) & (truth["wall"] < last)
    np.testing.assert_allclose(truth["uR2"][driven], 2.0)
    assert np.all(truth["uR1"][truth["wall"] > last + 0.3] == 0)
    assert np.hypot(np.ptp(truth["x1"]), np.ptp(truth["y1"])) > 0.02   # 3 V for 1 s: ~3.6 cm


def test_rig_receives_over_serial_through_a_pseudo_terminal(tmp_path):
    pytest.importorskip("serial")
    rig = Rig(tmp_path, "--link", "serial://pty?baud=115200")
    try:
        link = rl.RobotLink(rig.link, [1, 2, 3])
        assert rig.link.startswith("serial:///dev/")
        port = link._port
        noise = np.random.default_rng(3).integers(0, 256, 500).astype(np.uint8).tobytes()
        port.write(rl.SLIP_END + noise + rl.SLIP_END)    # line noise between frames
        for _ in range(20):
            link.send(np.full((3, 2), 1.5))
            time.sleep(0.02)
        link.close()
        rig.wait_for(lambda st: st["counts"]["accepted"] == 3 * 23)
        report = rig.stop()
    finally:
        rig.kill()
    c = report["counts"]
    assert c["accepted"] == 3 * 23                     # 20 commands + 3 stops, every robot
    assert c["packets"] > 23 and c["packets"] - 23 == sum(c[k] for k in rl.PacketError.REASONS)   # noise: dropped
    truth = rig.truth()
    assert np.max(truth["uL3"]) == 1.5
