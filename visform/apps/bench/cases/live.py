"""The live rig's cases: `visform rig` and `visform live` in two processes on
127.0.0.1 (paper-experiment, 640x480 at 30 frames/s), timed by the wall clock
(latency is a wall-clock quantity; the machine's other load shows in it).

- ``live.latency``: processing latency per frame, from the frame's arrival
  (decoded) to its commands leaving (`log.csv`'s ``latency_ms``), median and
  p99 against the targets (3 ms / 10 ms), and the frames visform itself
  skipped (the loop fell behind the camera); --quick runs 5 s, full 60 s.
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
import subprocess
import sys
import tempfile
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
        rig.send_signal(signal.SIGTERM)
        try:
            rig.wait(timeout=20)
        except subprocess.TimeoutExpired:
            rig.kill()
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
