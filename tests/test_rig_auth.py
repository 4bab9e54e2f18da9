"""`visform rig --key`: authenticated commands against the real-time rig, all
on 127.0.0.1; every rig stops by itself (--duration) and every loop here is
bounded. Each attack is counted under its reason while the owner drives; a
seeded fuzz of 10,000 packets never crashes the rig or moves a robot."""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest
from rig_helpers import Rig

from visform.io import robot_link as rl

pytestmark = pytest.mark.slow

KEY_BYTES = bytes(range(100, 132))
KEY = rl.Key(KEY_BYTES)
OWNER, EARLIER, SECOND = 0x5EC0_0000_0000_0001, 0x5EC0_0000_0000_0002, 0x5EC0_0000_0000_0003
IDS = [1, 2, 3]


@pytest.fixture
def key_file(tmp_path):
    path = tmp_path / "lab.key"
    path.write_bytes(KEY_BYTES)
    path.chmod(0o600)
    return path


def _udp(link: str) -> tuple[socket.socket, tuple[str, int]]:
    host, port = link[len("udp://"):].rsplit(":", 1)
    return socket.socket(socket.AF_INET, socket.SOCK_DGRAM), (host, int(port))


def _cmd(session: int, seq: int, u, key=KEY, flags=None) -> bytes:
    return rl.encode(seq, int(time.monotonic() * 1e6), IDS, np.asarray(u, float), flags, key=key, session=session)


def test_every_attack_is_counted_and_the_owner_keeps_the_robots(tmp_path, key_file):
    rig = Rig(tmp_path, "--link", "udp://127.0.0.1:0", "--key", str(key_file))
    try:
        sock, addr = _udp(rig.link)
        zero = np.zeros((3, 2))
        earlier = [_cmd(EARLIER, seq, zero) for seq in range(1, 6)]     # an earlier controller, then STOP
        for p in earlier:
            sock.sendto(p, addr)
        sock.sendto(_cmd(EARLIER, 6, zero, flags=[rl.FLAG_STOP] * 3), addr)
        u = np.array([[3.0, 3.0], [2.0, 2.5], [-1.0, 1.0]])
        evil = np.full((3, 2), -9.0)
        attacks = [("mac", _cmd(OWNER, 10_000, evil)[:-1] + b"\x00"),
                   ("mac", _cmd(OWNER, 10_000, evil, key=rl.Key(bytes(32)))),
                   ("replay", earlier[2]),
                   ("session", _cmd(SECOND, 1, evil)),
                   ("unkeyed", rl.encode(10_000, 0, IDS, evil))]
        owner_packets = []
        for seq in range(1, 46):                                       # 1.5 s of the owner at 30 Hz
            owner_packets.append(_cmd(OWNER, seq, u))
            sock.sendto(owner_packets[-1], addr)
            if seq >= 10 and seq % 7 == 3:                             # every attack at least once, while it drives
                sock.sendto(attacks[(seq // 7) % len(attacks)][1], addr)
            if seq == 30:
                sock.sendto(owner_packets[5], addr)                    # the owner's own packet, replayed
                st = rig.wait_for(lambda st: st["counts"]["accepted"] >= 3 * (6 + 30))
                assert st["owners"] == [{"session": f"{OWNER:016x}", "robots": IDS}]
            time.sleep(1 / 30)
        last = time.monotonic()
        sent = 6 + 45 + 1 + sum(1 for seq in range(10, 46) if seq % 7 == 3)
        rig.wait_for(lambda st: st["counts"]["packets"] == sent and len(st["watchdog_trips"]) == 3)
        report = rig.stop()
    finally:
        rig.kill()
    c = report["counts"]
    expected = {"mac": 0, "replay": 3, "session": 0, "unkeyed": 0}        # 3: the owner's replay, per robot
    for seq in range(10, 46):
        if seq % 7 == 3:
            kind = attacks[(seq // 7) % len(attacks)][0]
            expected[kind] += 3 if kind in ("replay", "session") else 1   # per robot / per packet
    assert {k: c[k] for k in expected} == expected and all(v >= 1 for v in expected.values())
    assert c["accepted"] == 3 * (6 + 45) and c["stale"] == c["crc"] == 0
    assert report["protocol"] == 2
    truth = rig.truth()
    driven = (truth["wall"] > last - 1.0) & (truth["wall"] < last)
    for i in range(3):                                                 # the owner's voltages, never -9 V
        np.testing.assert_allclose(truth[f"uR{i + 1}"][driven], u[i, 0])
        np.testing.assert_allclose(truth[f"uL{i + 1}"][driven], u[i, 1])
    assert np.all(truth["uR1"] >= 0) and np.all(truth["uR1"][truth["wall"] > last + 0.3] == 0)


def _fuzz(rng: np.random.Generator, n: int) -> list[bytes]:
    """`n` packets no robot may take: random bytes, random bytes behind our
    header, and valid packets (made with the rig's key) mutated by bit flips,
    byte changes, truncation, extension or splicing; never an unchanged one."""
    valid = [rl.encode(int(rng.integers(1, 2**32)), int(rng.integers(0, 2**63)), IDS[: 1 + k % 3],
                       rng.normal(0, 6, (1 + k % 3, 2)), key=KEY, session=int(rng.integers(1, 2**63)))
             for k in range(64)]
    out = []
    while len(out) < n:
        kind = int(rng.integers(0, 7))
        base = bytearray(valid[int(rng.integers(len(valid)))])
        if kind == 0:
            p = rng.bytes(int(rng.integers(0, rl.MAX_PACKET + 40)))
        elif kind == 1:
            p = (b"VF" + bytes([int(rng.choice([1, 2, 3])), int(rng.integers(0, 40))])
                 + rng.bytes(int(rng.integers(0, 260))))
        elif kind == 2:                                       # 1-3 bit flips anywhere
            for _ in range(int(rng.integers(1, 4))):
                base[int(rng.integers(len(base)))] ^= 1 << int(rng.integers(8))
            p = bytes(base)
        elif kind == 3:                                       # one byte set at random
            i = int(rng.integers(len(base)))
            base[i] = (base[i] + int(rng.integers(1, 256))) % 256
            p = bytes(base)
        elif kind == 4:
            p = bytes(base[: int(rng.integers(0, len(base)))])
        elif kind == 5:
            p = bytes(base) + rng.bytes(int(rng.integers(1, 30)))
        else:                                                 # the head of one, the tail of another
            other = valid[int(rng.integers(len(valid)))]
            cut = int(rng.integers(1, len(base)))
            p = bytes(base[:cut]) + other[cut:]
        if p not in valid:
            out.append(p)
    return out


def test_10000_fuzzed_packets_never_crash_the_rig_or_move_a_robot(tmp_path, key_file):
    packets = _fuzz(np.random.default_rng(31), 10_000)
    rig = Rig(tmp_path, "--link", "udp://127.0.0.1:0", "--key", str(key_file), duration=60)
    try:
        sock, addr = _udp(rig.link)
        for i, p in enumerate(packets):
            sock.sendto(p, addr)
            if i % 20 == 19:
                time.sleep(0.002)                            # paced: the kernel drops none
            if i % 250 == 249:                               # and in step with the rig however loaded
                rig.wait_for(lambda st: st["counts"]["packets"] == i + 1, timeout=30)
        rig.wait_for(lambda st: st["counts"]["packets"] == len(packets), timeout=30)
        report = rig.stop()                                  # exit 130: it ran to the end, no crash
    finally:
        rig.kill()
    c = report["counts"]
    assert c["accepted"] == 0 and report["watchdog_trips"] == [] and report["owners"] == []
    dropped = sum(c[k] for k in (*rl.PacketError.REASONS, "unknown_id", "session", "replay", "stale"))
    assert c["packets"] == len(packets) and dropped >= len(packets)
    assert c["mac"] > 1000 and c["short"] > 0 and c["length"] > 0
    truth = rig.truth()
    assert all(np.all(truth[f"{w}{i}"] == 0) for w in ("uR", "uL") for i in (1, 2, 3))
    assert all(np.ptp(truth[f"x{i}"]) < 1e-6 and np.ptp(truth[f"y{i}"]) < 1e-6 for i in (1, 2, 3))


def test_rig_camera_beyond_loopback_needs_its_token(tmp_path):
    import urllib.error
    import urllib.request

    import cv2

    rig = Rig(tmp_path, "--link", "udp://127.0.0.1:0", "--host", "127.0.0.1", duration=30)
    try:
        assert "/stream.mjpg?token=" in rig.camera
        base, token = rig.camera.split("/stream.mjpg?token=")
        cap = cv2.VideoCapture(rig.camera, cv2.CAP_FFMPEG)           # a camera client: the token in the URL
        ok, frame = cap.read()
        cap.release()
        assert ok and frame.shape == (480, 640, 3)
        assert rig.status()["stream"]["token"] is True             # status.json with the token
        for path in ("/stream.mjpg", "/status.json", "/events", "/frame.jpg", f"/frame.jpg?token={token}"):
            with pytest.raises(urllib.error.HTTPError) as exc:
                urllib.request.urlopen(base + path, timeout=5)
            assert exc.value.code == (404 if "token" in path else 403), path
        report = rig.stop()
    finally:
        rig.kill()
    assert report["stream"]["refused"] == 5
