"""Poses out: ``visform track --publish udp://HOST:PORT`` sends every tracked
frame as one UDP datagram holding one JSON line (UTF-8, ending in a newline)::

    {"frame": 12, "t": 0.4, "sent": 5123.016,
     "robots": [{"id": 1, "detected": true, "u": 110.0, "v": 230.0, "heading": -1.571,
                 "u_f": 110.0, "v_f": 230.0, "heading_f": -1.571, "du": 0.0, "dv": 0.0, "dheading": 0.0,
                 "x": -0.524, "y": 0.024, "theta": 1.571, "x_f": -0.524, "y_f": 0.024, "theta_f": 1.571}, ...]}

The keys are poses.csv's columns: the raw measurement (null when not
detected), the filtered estimate and its rates (px/s, rad/s), and with a
homography the world poses (m, rad). `sent` is the sender's monotonic clock.
"""

from __future__ import annotations

import json
import math
import socket
import time
from typing import Sequence

import numpy as np

from visform.common.errors import InputError
from visform.io.robot_link import parse_link

RAW, FILTERED, WORLD = ("u", "v", "heading"), ("u_f", "v_f", "heading_f", "du", "dv", "dheading"), \
    ("x", "y", "theta", "x_f", "y_f", "theta_f")


def _num(x: float) -> float | None:
    return round(float(x), 6) if math.isfinite(x) else None


class PosePublisher:
    def __init__(self, spec: str, ids: Sequence[int]):
        kind, opt = parse_link(spec)
        if kind != "udp" or opt["per"] != "frame":
            raise InputError(f"publish {spec}: expected udp://HOST:PORT", "publish")
        try:
            self._addr = socket.getaddrinfo(opt["host"], opt["port"], socket.AF_INET, socket.SOCK_DGRAM)[0][4]
        except socket.gaierror as exc:
            raise InputError(f"publish {spec}: cannot resolve {opt['host']!r}: {exc.strerror}", "publish") from None
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.ids = [int(i) for i in ids]
        self.sent = self.errors = 0

    def send(self, frame: int, t: float, detected: np.ndarray, raw: np.ndarray, filtered: np.ndarray,
             world: np.ndarray | None = None) -> None:
        """raw (n, 3) u, v, heading; filtered (n, 6) pose and rates; world (n, 6)."""
        robots = []
        for i, rid in enumerate(self.ids):
            r = {"id": rid, "detected": bool(detected[i])}
            r.update(zip(RAW, (_num(x) if detected[i] else None for x in raw[i])))
            r.update(zip(FILTERED, map(_num, filtered[i])))
            if world is not None:
                r.update(zip(WORLD, map(_num, world[i])))
            robots.append(r)
        line = json.dumps({"frame": int(frame), "t": round(float(t), 6), "sent": round(time.monotonic(), 6),
                           "robots": robots}, separators=(",", ":")) + "\n"
        try:
            self._sock.sendto(line.encode(), self._addr)
            self.sent += 1
        except OSError:           # nobody listening, no route: counted, tracking goes on
            self.errors += 1

    def close(self) -> None:
        self._sock.close()
