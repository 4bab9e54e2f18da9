"""Protocol version 2 (visform.io.robot_link): the MAC, the key file, the
session and replay rule, the drop reasons, and the README's test vector."""

from __future__ import annotations

import hashlib
import hmac
import pathlib
import re
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from visform.common.errors import InputError
from visform.io import robot_link as rl

README = pathlib.Path(__file__).parents[1] / "README.md"
KEY = rl.Key(bytes(range(32)))
OTHER = rl.Key(bytes(range(1, 33)))
A, B, C = 0x0123456789ABCDEF, 0x1111111111111111, 0x2222222222222222


def hmac_sha256(key: bytes, msg: bytes) -> bytes:
    """HMAC (RFC 2104) built from hashlib's SHA-256 by hand: an independent
    reference for the MAC (the library's code is the hmac module)."""
    k = key.ljust(64, b"\0")
    inner = hashlib.sha256(bytes(b ^ 0x36 for b in k) + msg).digest()
    return hashlib.sha256(bytes(b ^ 0x5C for b in k) + inner).digest()


def vector() -> bytes:
    """The README's test vector: key 00 01 .. 1f, session 0123456789abcdef,
    seq 1, t_us 1000, robot 1 at (1.5, -2.25) V, robot 2 at (12, 0.001) V."""
    return rl.encode(1, 1000, [1, 2], np.array([[1.5, -2.25], [12.0, 0.001]]), key=KEY, session=A)


def test_layout_is_the_documented_one():
    p = vector()
    assert len(p) == 16 + 8 + 2 * 6 + 16
    assert p[:4] == b"VF\x02\x02"
    assert struct.unpack_from("<IQQ", p, 4) == (1, 1000, A)
    assert struct.unpack_from("<BBhhBBhh", p, 24) == (1, 0, 1500, -2250, 2, 0, 12000, 1)
    assert p[-16:] == hmac_sha256(bytes(range(32)), p[:-16])[:16]


@pytest.mark.parametrize("size", [0, 1, 42, 63, 64, 65, 216])
def test_the_mac_is_the_hmac_modules(size):
    data = np.random.default_rng(size).integers(0, 256, size, np.uint8).tobytes()
    assert KEY.mac(data) == hmac.new(bytes(range(32)), data, "sha256").digest()[:16]


def test_readme_shows_the_test_vector():
    """The bytes the README gives a firmware to check itself against are
    the ones encode() makes (and its MAC is the hand-built HMAC's)."""
    text = README.read_text()
    block = re.search(r"test vector.*?```text\n(.*?)```", text, re.S | re.I)
    assert block, "the README has no test vector block"
    shown = bytes.fromhex(re.sub(r"[^0-9a-f]", "", block.group(1).split("=")[-1]))
    assert shown == vector()


def test_round_trip_and_every_single_bit_flip_is_rejected():
    p = vector()
    q = rl.decode(p, KEY)
    assert (q.seq, q.t_us, q.session) == (1, 1000, A)
    np.testing.assert_allclose(q.volts, [[1.5, -2.25], [12.0, 0.001]])
    for bit in range(len(p) * 8):
        b = bytearray(p)
        b[bit // 8] ^= 1 << (bit % 8)
        with pytest.raises(rl.PacketError):
            rl.decode(bytes(b), KEY)


@pytest.mark.parametrize("make, key, reason", [
    (lambda: vector()[:-1] + bytes([vector()[-1] ^ 1]), KEY, "mac"),          # wrong code
    (lambda: rl.encode(1, 0, [1], np.ones((1, 2)), key=OTHER, session=A), KEY, "mac"),   # wrong key
    (lambda: rl.encode(1, 0, [1], np.ones((1, 2))), KEY, "unkeyed"),          # version 1 to a keyed robot
    (vector, None, "version"),                                                # version 2 to an unkeyed one
    (lambda: vector()[:-2], KEY, "length"),
], ids=["wrong-mac", "wrong-key", "unkeyed", "keyed-to-unkeyed", "length"])
def test_bad_packets_name_their_fault(make, key, reason):
    with pytest.raises(rl.PacketError) as exc:
        rl.decode(make(), key)
    assert exc.value.reason == reason


def _v2(session, seq, u, ids=(1, 2), key=KEY, flags=None):
    return rl.encode(seq, 0, list(ids), np.full((len(ids), 2), float(u)), flags, key=key, session=session)


def test_each_attack_is_dropped_under_its_reason_and_the_owner_keeps_control():
    s = rl.CommandState([1, 2], u_max=12.0, key=KEY)
    for seq in range(1, 4):                                   # an earlier session A, ended by STOP
        s.feed(_v2(A, seq, 1.0), now=0.01 * seq)
    capture_a = _v2(A, 2, 1.0)
    s.feed(_v2(A, 4, 0.0, flags=[rl.FLAG_STOP] * 2), now=0.04)
    s.feed(_v2(B, 1, 3.0), now=0.05)                         # the owner: B, taken at once after A's STOP
    capture_b = _v2(B, 1, 3.0)
    attacks = {
        "mac": [_v2(B, 2, 9.0)[:-1] + b"\0", _v2(B, 2, 9.0, key=OTHER)],
        "replay": [capture_a, capture_b],                     # an earlier session's capture, and the owner's
        "session": [_v2(C, 100, 9.0)],                        # a second controller while B drives
        "unkeyed": [rl.encode(50, 0, [1, 2], np.full((2, 2), 9.0))],
    }
    t = 0.05
    for packets in attacks.values():
        for p in packets:
            t += 0.01
            s.feed(p, now=t)
            assert s.volts(t).tolist() == [[3.0, 3.0], [3.0, 3.0]]   # still B's command
    c = s.counts
    assert (c["mac"], c["replay"], c["session"], c["unkeyed"]) == (2, 2 * 2, 2, 1)   # replay, session: per robot
    assert c["accepted"] == 5 * 2
    assert s.owners(t) == [{"session": f"{B:016x}", "robots": [1, 2]}]
    s.feed(_v2(B, 2, 4.0), now=t + 0.01)                     # the owner goes on
    assert s.volts(t + 0.01).tolist() == [[4.0, 4.0], [4.0, 4.0]]


def test_another_session_is_taken_only_after_the_watchdog():
    s = rl.CommandState([1], u_max=12.0, key=KEY)
    s.feed(_v2(A, 1, 2.0, ids=[1]), now=0.0)
    s.feed(_v2(C, 1, 5.0, ids=[1]), now=0.2)                 # A is live: dropped
    assert s.volts(0.2).tolist() == [[2.0, 2.0]] and s.counts["session"] == 1
    assert s.owners(0.3) == []                                 # the watchdog stopped robot 1 at 0.25 s
    s.feed(_v2(C, 2, 5.0, ids=[1]), now=0.3)
    assert s.volts(0.3).tolist() == [[5.0, 5.0]]
    s.feed(_v2(A, 2, 2.0, ids=[1]), now=0.31)                # A again, newer seq, while C drives
    assert s.counts["session"] == 2 and s.volts(0.31).tolist() == [[5.0, 5.0]]


def test_replays_of_the_last_sessions_are_dropped_even_while_idle():
    s = rl.CommandState([1], u_max=12.0, key=KEY)
    captures = []
    for k in range(rl.SESSION_MEMORY):                       # 8 controllers one after another
        session = 1000 + k
        s.feed(_v2(session, 1, 1.0, ids=[1]), now=k)
        captures.append(_v2(session, 1, 1.0, ids=[1]))
    idle = rl.SESSION_MEMORY + 1.0                           # every one stopped by the watchdog
    for i, p in enumerate(captures):
        s.feed(p, now=idle + 0.001 * i)
    assert s.counts["replay"] == rl.SESSION_MEMORY and s.volts(idle + 1).tolist() == [[0.0, 0.0]]
    s.feed(_v2(5000, 1, 1.0, ids=[1]), now=idle + 2)         # a ninth: the first falls out of memory
    s.feed(captures[1], now=idle + 3)
    assert s.counts["replay"] == rl.SESSION_MEMORY + 1


def test_version_1_keeps_its_rule_when_no_key_is_set():
    s = rl.CommandState([1], u_max=12.0)
    s.feed(rl.encode(5, 0, [1], np.ones((1, 2))), now=0.0)
    s.feed(rl.encode(5, 0, [1], np.ones((1, 2))), now=0.01)
    assert s.counts["stale"] == 1 and s.owners(0.02) == [{"session": None, "robots": [1]}]


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=rl.MAX_PACKET + 8))
def test_arbitrary_bytes_never_raise_and_never_move_a_keyed_robot(data):
    s = rl.CommandState([1, 2, 3], u_max=12.0, key=KEY)
    s.feed(data, now=0.0)
    assert s.counts["accepted"] == 0 and not s.volts(0.0).any()


def test_links_with_a_key_send_version_2_with_a_session_of_their_own():
    import io

    out = io.StringIO()
    a, b = rl.RobotLink("dry-run", [1], out=out, key=KEY), rl.RobotLink("dry-run", [1], out=out, key=KEY)
    assert a.session != b.session and 0 < a.session < 2**64
    a.send(np.ones((1, 2)))
    assert out.getvalue().startswith(f"session={a.session:016x} seq=1 ")
    assert a.close()["link"]["protocol"] == 2 and rl.RobotLink("dry-run", [1], out=out).close()["link"]["protocol"] == 1


def test_key_files(tmp_path):
    raw = tmp_path / "raw.key"
    raw.write_bytes(bytes(range(32)))
    raw.chmod(0o600)
    hexed = tmp_path / "hex.key"
    hexed.write_text(bytes(range(32)).hex() + "\n")
    hexed.chmod(0o400)
    p = b"VF\x02\x01" + bytes(28)
    assert rl.read_key(raw).mac(p) == rl.read_key(hexed).mac(p) == KEY.mac(p)
    assert "0001" not in repr(rl.read_key(raw))
    raw.chmod(0o640)
    with pytest.raises(InputError, match=r"raw.key: the key file is open to other users \(mode 0640\); chmod 600"):
        rl.read_key(raw)
    short = tmp_path / "short.key"
    short.write_bytes(b"x" * 31)
    short.chmod(0o600)
    with pytest.raises(InputError, match="short.key: a key file holds 32 bytes"):
        rl.read_key(short)
    with pytest.raises(InputError, match="missing.key: cannot read the key file"):
        rl.read_key(tmp_path / "missing.key")


def test_calibration_link_key_file_is_resolved_next_to_the_file(tmp_path):
    from visform.calibrate.file import read_calibration
    from visform.session.resolver import resolve
    from visform.sim import scenario

    (tmp_path / "rig.toml").write_text('[link]\nkey_file = "keys/lab.key"\n')
    rig = resolve(scenario.load("paper-experiment"), calibration=tmp_path / "rig.toml")
    assert rig.key_file == str(tmp_path / "keys" / "lab.key")
    (tmp_path / "bad.toml").write_text('[link]\nkey = "lab.key"\n')
    with pytest.raises(InputError, match="key"):
        read_calibration(tmp_path / "bad.toml")


def test_live_asks_a_rigs_status_who_owns_the_robots():
    """check_owner against a stream server publishing a rig's status: a live
    session on any of our robots refuses (one line, the token not echoed);
    none, other robots, or a source that is no visform rig: go on."""
    from visform.apps.live import check_owner
    from visform.io.stream_server import StreamServer

    rig = StreamServer(0, host="127.0.0.1", token="s3cret", routes={"/stream.mjpg", "/status.json"})
    plain = StreamServer(0)                                   # publishes no status: 503, as a camera's 404
    try:
        source = rig.with_token("/stream.mjpg")
        rig.publish_status({"owners": [{"session": "00000000000000aa", "robots": [2, 3]}]})
        with pytest.raises(InputError) as exc:
            check_owner(source, [1, 2])
        line = str(exc.value)
        assert "robot(s) 2 are driven by session 00000000000000aa" in line and "nothing sent" in line
        assert "s3cret" not in line and "\n" not in line
        rig.publish_status({"owners": [{"session": None, "robots": [1]}]})
        with pytest.raises(InputError, match="robot\\(s\\) 1 are driven by an unauthenticated controller"):
            check_owner(source, [1, 2])
        check_owner(source, [4, 5])                           # other robots
        rig.publish_status({"owners": []})
        check_owner(source, [1, 2])                           # nobody drives
        check_owner(rig.url + "/stream.mjpg", [1, 2])         # no token: 403, not a status to read
        check_owner(plain.url + "/stream.mjpg", [1, 2])
        check_owner("cam:0", [1, 2])
    finally:
        rig.close()
        plain.close()
