"""The live rig's cases: `visform rig` and `visform live` in two processes on
127.0.0.1 (paper-experiment, 640x480 at 30 frames/s), timed by the wall clock
(latency is a wall-clock quantity; the machine's other load shows in it).

- ``live.latency``: processing latency per frame, from the frame's arrival
  (decoded) to its commands leaving (`log.csv`'s ``latency_ms``), median and
  p99 against the targets (3 ms / 10 ms), and the frames visform itself
  skipped (the loop fell behind the camera); --quick runs 5 s, full 60 s.
- ``live.ssl_latency``: `visform live ssl://...` (paper-sim1, 50 Hz) fed by
  SSL-Vision packets from this process on 127.0.0.1: the latency from a
  packet's arrival (read by the receiver's thread) to its commands leaving
  (``latency_ms``), median against the target (1 ms); --quick runs 5 s, full 30 s.
- ``live.soak`` (full runs only; ``visform bench --only live.soak``): 10 minutes
  of rig + live; the live process's resident memory growth from minute 1 to
  the end of its control loop (target <= 5 %; the figures drawn after it are
  left out) and the latency drift, the last minute's median over the first
  minute's (target <= 1.2).
"""

from __future__ import annotations

import csv
import json
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from visform.apps.bench.harness import QUICK, Budget, Figure, Skip, Target, case

RIG_LINE = re.compile(r"rig: camera (\S+) link (\S+)")


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return float(line.split()[1]) / 1024.0
    raise Skip("no /proc/PID/status here")


def stop_rig(rig: subprocess.Popen) -> None:
    """End a `visform rig` child as Ctrl-C would (SIGTERM), killed if it lingers."""
    rig.send_signal(signal.SIGTERM)
    try:
        rig.wait(timeout=20)
    except subprocess.TimeoutExpired:
        rig.kill()


def _rig_and_live(seconds: float, out: Path, sample=None) -> tuple[dict[str, np.ndarray], list]:
    """Run rig + live for `seconds` of control; live's log columns, and
    `sample(pid)` taken once a second while live runs."""
    rig = subprocess.Popen([sys.executable, "-m", "visform", "rig", "paper-experiment", "--port", "0",
                            "--link", "udp://127.0.0.1:0", "--duration", str(seconds + 120)],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    samples = []
    try:
        m = RIG_LINE.match(rig.stdout.readline())
        if not m:
            raise RuntimeError(f"rig did not start: {rig.stderr.read()}")
        live = subprocess.Popen([sys.executable, "-m", "visform", "live", m.group(1), "--link", m.group(2),
                                 "--duration", str(seconds), "--no-video", "--out", str(out)],
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        while live.poll() is None:
            if sample is not None:
                try:
                    samples.append((time.monotonic(), sample(live.pid)))
                except (OSError, Skip):
                    pass
            time.sleep(1.0)
        if live.returncode != 0:
            raise RuntimeError(f"live failed: {live.stderr.read().strip().splitlines()[-1:]}")
    finally:
        stop_rig(rig)
    with (out / "log.csv").open() as fh:
        table = list(csv.reader(fh))
    cols = {k: np.array([float(r[i]) if r[i] else np.nan for r in table[1:]]) for i, k in enumerate(table[0])}
    return cols, samples


@case("live.latency")
def _latency(b: Budget) -> list[Figure]:
    seconds = 5.0 if b is QUICK else 60.0
    with tempfile.TemporaryDirectory() as tmp:
        cols, _ = _rig_and_live(seconds, Path(tmp))
        summary = json.loads((Path(tmp) / "summary.json").read_text())
    lat = cols["latency_ms"][np.isfinite(cols["latency_ms"])]
    note = f"rig + live, 640x480 at 30/s, {seconds:g} s, wall clock"
    return [Figure("live.latency.median", "ms", tuple(lat), target=Target("<=", 3.0), note=note),
            Figure("live.latency.p99", "ms", (float(np.percentile(lat, 99)),), target=Target("<=", 10.0), note=note),
            Figure("live.frames_skipped", "frames", (float(summary["live"]["frames_skipped"]),),
                   note=f"of {summary['live']['frames_received']}: replaced before the loop took them (want 0)")]


def _log_columns(path: Path) -> dict[str, np.ndarray]:
    with path.open() as fh:
        table = list(csv.reader(fh))
    return {k: np.array([float(r[i]) if r[i] else np.nan for r in table[1:]]) for i, k in enumerate(table[0])}


@case("live.ssl_latency")
def _ssl_latency(b: Budget) -> list[Figure]:
    from visform.common.errors import InputError
    from visform.io.ssl_vision import SslPublisher
    from visform.sim import scenario

    seconds = 5.0 if b is QUICK else 30.0
    s = scenario.load("paper-sim1")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    try:
        pub = SslPublisher(f"ssl://127.0.0.1:{port}", [r.id for r in s.robots], ["yellow"] * s.n, (1600, 1200))
    except InputError as exc:
        raise Skip(str(exc)) from None
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)     # the robots: commands land here, unread
    sink.bind(("127.0.0.1", 0))
    stop = threading.Event()
    poses, dt = np.array([r.pose for r in s.robots]), s.timing.control_dt

    def vision() -> None:                       # the scenario's robots where they start, every dt
        t0, k = time.monotonic(), 0
        while not stop.is_set() and time.monotonic() - t0 < seconds + 120.0:
            k += 1
            pub.send(k, pub.unix_time(time.monotonic()), np.ones(s.n, bool), np.zeros((s.n, 2)), poses)
            time.sleep(max(0.0, t0 + k * dt - time.monotonic()))

    sender = threading.Thread(target=vision, daemon=True)
    sender.start()
    try:
        with tempfile.TemporaryDirectory() as tmp:
            p = subprocess.run([sys.executable, "-m", "visform", "live", f"ssl://127.0.0.1:{port}", "--scenario",
                                "paper-sim1", "--link", f"udp://127.0.0.1:{sink.getsockname()[1]}",
                                "--duration", str(seconds), "--out", tmp], capture_output=True, text=True,
                               timeout=seconds + 120.0)
            if p.returncode != 0:
                raise RuntimeError(f"live failed: {p.stderr.strip().splitlines()[-1:]}")
            cols = _log_columns(Path(tmp) / "log.csv")
            summary = json.loads((Path(tmp) / "summary.json").read_text())
    finally:
        stop.set()
        sender.join()
        pub.close()
        sink.close()
    lat = cols["latency_ms"][np.isfinite(cols["latency_ms"])]
    note = f"live ssl:// <- packets on 127.0.0.1, paper-sim1 at 50/s, {seconds:g} s, wall clock"
    return [Figure("live.ssl_latency.median", "ms", tuple(lat), target=Target("<=", 1.0), note=note),
            Figure("live.ssl_latency.p99", "ms", (float(np.percentile(lat, 99)),), note=note),
            Figure("live.ssl_coasted", "steps", (float(summary["live"]["coasted_steps"]),),
                   note=f"of {summary['steps']}: no packet in time (want 0)")]


@case("live.soak")
def _soak(b: Budget) -> list[Figure]:
    if b is QUICK:
        raise Skip("10 minutes: full runs only (visform bench --only live.soak)")
    seconds = 600.0
    with tempfile.TemporaryDirectory() as tmp:
        cols, samples = _rig_and_live(seconds, Path(tmp), sample=_rss_mb)
    if len(samples) < 120:
        raise RuntimeError("too few memory samples")
    t0 = samples[0][0]
    # from minute 1 to the control's end (live's start-up shifts it later still): not the
    # final figures, whose drawing (matplotlib) is no part of the loop's memory
    rss = np.array([r for t, r in samples if 60.0 <= t - t0 <= seconds])
    growth = 100.0 * (rss[-1] - rss[0]) / rss[0]
    lat, t = cols["latency_ms"], cols["t"]
    first = np.nanmedian(lat[t < 60.0])
    last = np.nanmedian(lat[t >= t[-1] - 60.0])
    note = "10 min of rig + live"
    return [Figure("live.soak.rss_growth", "%", (growth,), target=Target("<=", 5.0), note=note + ", after minute 1"),
            Figure("live.soak.latency_drift", "x", (last / first,), target=Target("<=", 1.2),
                   note=note + ", last minute's median latency / first minute's")]
