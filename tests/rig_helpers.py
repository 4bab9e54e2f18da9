"""Starting `visform rig` (and reading what it says) for the live-rig tests;
every process is bounded by --duration and killed at the end of the test."""

from __future__ import annotations

import csv
import json
import re
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np

LINE = re.compile(r"rig: camera (\S+) link (\S+)")


class Rig:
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
        self.camera, self.link = m.group(1), m.group(2)

    def status(self) -> dict:
        with urllib.request.urlopen(self.camera.replace("/stream.mjpg", "/status.json"), timeout=5) as r:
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
        with (self.out / "truth.csv").open() as fh:
            rows = list(csv.reader(fh))
        return {k: np.array([float(r[i]) for r in rows[1:]]) for i, k in enumerate(rows[0])}

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.communicate()
