"""Starting `visform rig` (and reading what it says) and `visform live`
against it for the live-rig tests; every process is bounded by --duration
and killed at the end of the test."""

from __future__ import annotations

import csv
import io
import json
import re
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np

LINE = re.compile(r"rig: cameras? (.+) link (\S+)")


def rows(path) -> dict[str, np.ndarray]:
    """A CSV file (a path, or an open text file) as columns; empty fields NaN."""
    if isinstance(path, io.TextIOBase):
        table = list(csv.reader(path))
    else:
        with open(path) as fh:
            table = list(csv.reader(fh))
    return {k: np.array([float(r[i]) if r[i] else np.nan for r in table[1:]]) for i, k in enumerate(table[0])}


def live(out, camera, *args, **kw) -> subprocess.Popen:
    """`visform live CAMERA --out OUT --no-video ARGS` started (pipes for its output)."""
    return subprocess.Popen([sys.executable, "-m", "visform", "live", camera, "--out", str(out), "--no-video",
                             *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


class Rig:
    """`visform rig SCENARIO --port 0 ARGS`: its camera streams' URLs
    (`cameras`, one per camera of the scenario; `camera` the first) and its
    link, as its first line says."""

    def __init__(self, out: Path, *args: str, duration: float = 30.0, scenario: str = "paper-experiment"):
        self.out = out
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "visform", "rig", scenario, "--port", "0", "--duration", str(duration),
             "--out", str(out), *args],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        m = LINE.match(line)
        if not m:
            self.proc.kill()
            raise AssertionError(f"rig did not start: {line!r} {self.proc.stderr.read()}")
        self.cameras, self.link = m.group(1).split(), m.group(2)
        self.camera = self.cameras[0]

    def status(self, k: int = 0) -> dict:
        """Camera `k`'s stream server's /status.json."""
        with urllib.request.urlopen(self.cameras[k].replace("/stream.mjpg", "/status.json"), timeout=5) as r:
            return json.loads(r.read())

    def wait_for(self, predicate, timeout: float = 20.0) -> dict:
        """The rig's status once predicate(status) holds (AssertionError after timeout)."""
        end = time.monotonic() + timeout
        while True:
            st = self.status()
            if predicate(st):
                return st
            if time.monotonic() > end or self.proc.poll() is not None:
                raise AssertionError(f"rig status never matched: {st}")
            time.sleep(0.05)

    def stop(self, timeout: float = 30.0) -> dict:
        """SIGTERM (the rig ends as on Ctrl-C, exit 130); its rig.json."""
        self.proc.send_signal(signal.SIGTERM)
        _, err = self.proc.communicate(timeout=timeout)
        assert self.proc.returncode == 130, err
        return json.loads((self.out / "rig.json").read_text())

    def truth(self) -> dict[str, np.ndarray]:
        """The rig's truth.csv as columns."""
        return rows(self.out / "truth.csv")

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.communicate()
