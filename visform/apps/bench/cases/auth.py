"""Authenticated commands and the view's clients:

- ``auth.command_path``: one control step's commands of 3 robots leaving
  the controller (``RobotLink.send``: packing and one UDP datagram on
  127.0.0.1) with protocol version 2 (session + HMAC-SHA256/128) against
  version 1 (CRC) in the same run, taking turns; ``.added`` is the
  difference per repeat (target <= 20 us); ``auth.receive.*`` the same for
  the receiver's check (``CommandState.feed``, the rig's robots), for scale.
- ``auth.view_reader``: `visform rig` + `visform live --view 0` on 127.0.0.1,
  the loop's latency median (frame decoded -> commands sent) with a client
  that reads the view's MJPEG stream at 1 frame/s against the same run with
  no client, taking turns (target: within 0.5 ms), and the frames that client
  skipped; by the wall clock (latency is a wall-clock quantity).
"""

from __future__ import annotations

import csv
import json
import re
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from visform.apps.bench.cases.live import stop_rig
from visform.apps.bench.harness import QUICK, Budget, Figure, Target, case, per_call_many, times_ms

RIG_LINE = re.compile(r"rig: camera (\S+) link (\S+)")
VIEW_LINE = re.compile(r"live view: http://([^:/]+):(\d+)/")


@case("auth.command_path")
def _command_path(b: Budget) -> list[Figure]:
    from visform.io import robot_link as rl

    key = rl.Key(bytes(range(32)))
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)      # never read: the kernel drops what overflows
    sink.bind(("127.0.0.1", 0))
    spec = f"udp://127.0.0.1:{sink.getsockname()[1]}"
    u = np.array([[3.0, -2.0], [1.5, 4.0], [-0.25, 0.5]])
    v1, v2 = rl.RobotLink(spec, [1, 2, 3]), rl.RobotLink(spec, [1, 2, 3], key=key)
    rx1, rx2 = rl.CommandState([1, 2, 3], u_max=12.0), rl.CommandState([1, 2, 3], u_max=12.0, key=key)
    seq = iter(range(1, 2**31))
    p1 = lambda: rl.encode(next(seq), 0, [1, 2, 3], u)                          # noqa: E731
    p2 = lambda: rl.encode(next(seq), 0, [1, 2, 3], u, key=key, session=7)      # noqa: E731
    try:
        t1, t2 = per_call_many([lambda: v1.send(u), lambda: v2.send(u)], b)
        r1, r2 = per_call_many([lambda p: rx1.feed(p, 0.0), lambda p: rx2.feed(p, 0.0)], b, [p1, p2])
    finally:
        for link in (v1, v2):
            link.close()
        sink.close()
    if v2.errors or v1.errors:
        raise RuntimeError("auth.command_path: sends failed")
    us = lambda t: tuple(1e6 * x for x in t.cpu)                                # noqa: E731
    added = tuple(a - c for a, c in zip(us(t2), us(t1)))
    note = "RobotLink.send, 3 robots, one UDP datagram on 127.0.0.1"
    return [Figure("auth.command_path.v1", "us", us(t1), note=note + ", version 1 (CRC)"),
            Figure("auth.command_path.v2", "us", us(t2), baseline="auth.command_path.v1",
                   note=note + ", version 2 (session + HMAC-SHA256/128)"),
            Figure("auth.command_path.added", "us", added, target=Target("<=", 20.0),
                   note="version 2 - version 1, repeat by repeat"),
            Figure("auth.receive.v1", "us", us(r1), note="CommandState.feed of one packet, 3 robots"),
            Figure("auth.receive.v2", "us", us(r2), baseline="auth.receive.v1",
                   note="the same with the key: MAC checked in constant time, session rule")]


class SlowReader:
    """A client of the view's MJPEG stream that takes one frame a second
    (reading no more meanwhile: the kernel's buffers fill and the server
    skips frames for it), for at most `seconds`."""

    def __init__(self, host: str, port: int, token: str | None, seconds: float):
        self.frames = 0
        self._stop = threading.Event()
        self._args = (host, port, token, seconds)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        host, port, token, seconds = self._args
        end = time.monotonic() + seconds
        with socket.create_connection((host, port), timeout=10) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8192)
            query = f"?token={token}" if token else ""
            s.sendall(f"GET /stream.mjpg{query} HTTP/1.0\r\n\r\n".encode())
            f = s.makefile("rb")
            while not self._stop.is_set() and time.monotonic() < end:
                length = None
                while (line := f.readline()) not in (b"\r\n", b""):
                    if line.lower().startswith(b"content-length:"):
                        length = int(line.split(b":")[1])
                if line == b"":
                    return
                if length is not None:
                    f.read(length)
                    self.frames += 1
                    self._stop.wait(1.0)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=15)


def _run(seconds: float, out: Path, reader: bool) -> tuple[np.ndarray, dict]:
    """rig + live --view 0 for `seconds`; live's latencies (ms) and its summary."""
    rig = subprocess.Popen([sys.executable, "-m", "visform", "rig", "paper-experiment", "--port", "0",
                            "--link", "udp://127.0.0.1:0", "--duration", str(seconds + 120)],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    client = None
    try:
        m = RIG_LINE.match(rig.stdout.readline())
        if not m:
            raise RuntimeError(f"rig did not start: {rig.stderr.read()}")
        live = subprocess.Popen([sys.executable, "-m", "visform", "live", m.group(1), "--link", m.group(2),
                                 "--duration", str(seconds), "--no-video", "--view", "0", "--out", str(out)],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        v = VIEW_LINE.match(live.stdout.readline())
        if v and reader:
            client = SlowReader(v.group(1), int(v.group(2)), None, seconds + 60)
        _, err = live.communicate(timeout=seconds + 120)
        if live.returncode != 0 or not v:
            raise RuntimeError(f"live failed: {err.strip().splitlines()[-1:]}")
    finally:
        if client is not None:
            client.close()
        stop_rig(rig)
    with (out / "log.csv").open() as fh:
        table = list(csv.reader(fh))
    col = table[0].index("latency_ms")
    lat = np.array([float(r[col]) for r in table[1:] if r[col]])
    summary = json.loads((out / "summary.json").read_text())
    if reader and client.frames < 2:
        raise RuntimeError("auth.view_reader: the slow client read no frames")
    return lat, summary


@case("auth.view_reader")
def _view_reader(b: Budget) -> list[Figure]:
    seconds, turns = (5.0, 1) if b is QUICK else (30.0, 2)
    alone, read, dropped = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(turns):
            lat, _ = _run(seconds, Path(tmp) / f"alone{k}", reader=False)
            alone.append(float(np.median(lat)))
            lat, summary = _run(seconds, Path(tmp) / f"read{k}", reader=True)
            read.append(float(np.median(lat)))
            dropped.append(float(summary["live"]["view"]["frames_dropped"]))
    note = f"rig + live --view, 640x480 at 30/s, {seconds:g} s per run, {turns} turn(s), wall clock"
    return [Figure("auth.view_reader.alone", "ms", tuple(alone), note=note + ", no client"),
            Figure("auth.view_reader.with_reader", "ms", tuple(read), baseline="auth.view_reader.alone",
                   note=note + ", one client reading 1 frame/s"),
            Figure("auth.view_reader.added", "ms", tuple(r - a for r, a in zip(read, alone)),
                   target=Target("<=", 0.5), note="latency median with the client - without, turn by turn"),
            Figure("auth.view_reader.frames_dropped", "frames", tuple(dropped),
                   note="frames the slow client skipped (the server never queued them)")]
