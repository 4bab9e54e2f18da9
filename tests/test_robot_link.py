"""The wire protocol (visform.io.robot_link): packing, CRC, SLIP framing,
sequence numbers, the receiver's watchdog, and the links' senders."""

from __future__ import annotations

import io
import socket
import struct
import zlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from visform.common.errors import InputError
from visform.io import robot_link as rl


def test_layout_is_the_documented_one():
    """Byte offsets as the README's C struct states: 16-byte header, 6-byte
    entries, CRC-32 (zlib) of everything before it."""
    p = rl.encode(7, 123456789, [1, 2], np.array([[1.5, -2.25], [12.0, 0.001]]))
    assert len(p) == 16 + 2 * 6 + 4
    assert p[:4] == b"VF\x01\x02"
    assert struct.unpack_from("<IQ", p, 4) == (7, 123456789)
    assert struct.unpack_from("<BBhh", p, 16) == (1, 0, 1500, -2250)
    assert struct.unpack_from("<BBhh", p, 22) == (2, 0, 12000, 1)
    assert struct.unpack_from("<I", p, 28)[0] == zlib.crc32(p[:28])


def test_round_trip():
    u = np.array([[3.217, -0.5], [-12.0, 11.999], [0.0, 0.0]])
    p = rl.decode(rl.encode(2**32 + 5, 42, [4, 9, 200], u, [0, rl.FLAG_STOP, 0]))
    assert p.seq == 5 and p.t_us == 42                      # seq wraps at 2**32
    assert p.ids.tolist() == [4, 9, 200] and p.flags.tolist() == [0, 1, 0]
    np.testing.assert_allclose(p.volts, u, atol=5e-4)      # 1 mV resolution


def test_millivolts_are_finite_and_bounded():
    mv = rl.to_millivolts(np.array([[np.nan, np.inf], [-1e9, 40.0]]))
    assert mv.tolist() == [[0, 0], [-32767, 32767]]


def test_every_single_bit_flip_is_rejected():
    p = bytearray(rl.encode(1, 2, [1, 2, 3], np.ones((3, 2))))
    for bit in range(len(p) * 8):
        q = bytearray(p)
        q[bit // 8] ^= 1 << (bit % 8)
        with pytest.raises(rl.PacketError):
            rl.decode(bytes(q))


@pytest.mark.parametrize("data, reason", [
    (b"", "short"),
    (b"VF\x01\x01" + bytes(12), "short"),
    (bytes(rl.MAX_PACKET + 1), "oversized"),
    (b"XX" + rl.encode(1, 0, [1], np.zeros((1, 2)))[2:], "magic"),
    (b"VF\x02" + rl.encode(1, 0, [1], np.zeros((1, 2)))[3:], "version"),
    (rl.encode(1, 0, [1, 2], np.zeros((2, 2)))[:-5] + b"\0\0\0\0", "length"),
    (rl.encode(1, 0, [1], np.zeros((1, 2)))[:-1] + b"\0", "crc"),
], ids=["empty", "header-only", "oversized", "magic", "version", "length", "crc"])
def test_malformed_packets_name_their_fault(data, reason):
    with pytest.raises(rl.PacketError) as exc:
        rl.decode(data)
    assert exc.value.reason == reason


def test_seq_newer_wraps():
    assert rl.seq_newer(1, 0) and not rl.seq_newer(0, 0) and not rl.seq_newer(0, 1)
    assert rl.seq_newer(3, 0xFFFFFFFE)            # across the wrap
    assert not rl.seq_newer(0xFFFFFFFE, 3)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.binary(min_size=1, max_size=rl.MAX_PACKET), min_size=1, max_size=5),
       st.integers(1, 7))
def test_slip_round_trip_in_any_chunking(packets, chunk):
    """Arbitrary bytes (END and ESC included) survive framing, however the
    serial driver splits the stream."""
    stream = b"".join(rl.slip_encode(p) for p in packets)
    dec = rl.SlipDecoder()
    got = []
    for i in range(0, len(stream), chunk):
        got += dec.feed(stream[i:i + chunk])
    assert got == packets


def test_slip_drops_oversized_and_flags_bad_escapes():
    dec = rl.SlipDecoder(max_frame=10)
    good = rl.slip_encode(b"\xc0ok\xdb")
    assert dec.feed(rl.SLIP_END + bytes(50) + good + b"\xc0a\xdbzb\xc0") == [b"\xc0ok\xdb", b""]
    assert dec.oversized == 1


def _state():
    return rl.CommandState([1, 2], u_max=12.0)


def _packet(seq, ids, u, flags=None):
    return rl.encode(seq, 0, ids, np.asarray(u, float), flags)


def test_receiver_applies_newest_and_drops_stale_and_unknown():
    s = _state()
    s.feed(_packet(5, [1, 2], [[1, 2], [3, 4]]), now=0.0)
    s.feed(_packet(4, [1], [[9, 9]]), now=0.01)               # older: stale
    s.feed(_packet(6, [2, 77], [[-20, 5], [1, 1]]), now=0.02)  # 77 unknown; -20 V clipped
    np.testing.assert_allclose(s.volts(0.03), [[1, 2], [-12, 5]])
    assert s.counts["stale"] == 1 and s.counts["unknown_id"] == 1 and s.counts["accepted"] == 3


def test_watchdog_stops_each_robot_after_0_25_s():
    s = _state()
    s.feed(_packet(1, [1, 2], [[1, 1], [2, 2]]), now=0.0)
    s.feed(_packet(2, [2], [[3, 3]]), now=0.2)
    assert s.volts(0.24).tolist() == [[1, 1], [3, 3]]
    assert s.volts(0.26).tolist() == [[0, 0], [3, 3]]          # robot 1: 0.26 s without a command
    assert s.volts(0.46).tolist() == [[0, 0], [0, 0]]
    assert [r for _, r in s.trips] == [1, 2]
    s.feed(_packet(1, [1], [[4, 4]]), now=0.5)                 # a restarted sender: seq back to 1
    assert s.volts(0.5).tolist() == [[4, 4], [0, 0]]


def test_stop_flag_turns_motors_off_at_once():
    s = _state()
    s.feed(_packet(1, [1, 2], [[5, 5], [5, 5]]), now=0.0)
    s.feed(_packet(2, [1, 2], [[5, 5], [5, 5]], [rl.FLAG_STOP, 0]), now=0.01)
    assert s.volts(0.02).tolist() == [[0, 0], [5, 5]]


@pytest.mark.parametrize("spec, fault", [
    ("udp://127.0.0.1", "PORT"), ("udp://:9000", "PORT"), ("udp://127.0.0.1:99999", "PORT"),
    ("udp://127.0.0.1:9000?per=wheel", "per"), ("udp://127.0.0.1:9000?rate=3", "rate"),
    ("serial://", "DEVICE"), ("serial:///dev/ttyUSB0?baud=fast", "baud"), ("tcp://x:1", "expected"),
])
def test_bad_link_specs_are_input_errors(spec, fault):
    with pytest.raises(InputError, match=fault):
        rl.parse_link(spec)


def test_udp_link_sends_one_datagram_per_frame_or_per_robot():
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(2)
    port = rx.getsockname()[1]
    u = np.array([[1.0, 2.0], [3.0, 4.0]])
    with rx:
        frame = rl.RobotLink(f"udp://127.0.0.1:{port}", [1, 2])
        frame.apply(u, 0.0, 1 / 30)
        p = rl.decode(rx.recv(4096))
        assert p.seq == 1 and p.ids.tolist() == [1, 2]
        frame.close()                                          # + three stop packets
        stops = [rl.decode(rx.recv(4096)) for _ in range(3)]
        assert [q.seq for q in stops] == [2, 3, 4] and all(q.flags.tolist() == [1, 1] for q in stops)
        per = rl.RobotLink(f"udp://127.0.0.1:{port}?per=robot", [1, 2])
        per.send(u)
        a, b = rl.decode(rx.recv(4096)), rl.decode(rx.recv(4096))
        assert (a.ids.tolist(), b.ids.tolist(), a.seq, b.seq) == ([1], [2], 1, 2)
        np.testing.assert_allclose(b.volts, [[3.0, 4.0]])
        per.close()


def test_dry_run_prints_each_command():
    out = io.StringIO()
    link = rl.RobotLink("dry-run", [1, 3], out=out)
    link.send(np.array([[1.25, -0.5], [0.0, 12.0]]))
    report = link.close()
    lines = out.getvalue().splitlines()
    assert lines[0].startswith("seq=1 t_us=") and lines[0].endswith(" 1:+1.250,-0.500 3:+0.000,+12.000")
    assert len(lines) == 4 and all(" STOP " in x for x in lines[1:])
    assert report["link"]["packets_sent"] == 4


def test_serial_link_frames_packets_over_a_pty():
    pytest.importorskip("serial")
    import os
    import tty

    master, slave = os.openpty()
    tty.setraw(slave)
    try:
        link = rl.RobotLink(f"serial://{os.ttyname(slave)}?baud=115200", [1, 2])
        link.send(np.array([[1.0, -1.0], [2.0, 0.5]]))
        link.close()
        dec, got = rl.SlipDecoder(), []
        while len(got) < 4:
            got += dec.feed(os.read(master, 4096))
        packets = [rl.decode(g) for g in got]
        assert [p.seq for p in packets] == [1, 2, 3, 4]
        np.testing.assert_allclose(packets[0].volts, [[1.0, -1.0], [2.0, 0.5]])
    finally:
        os.close(master)
        os.close(slave)
