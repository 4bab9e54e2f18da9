"""`visform track --publish udp://HOST:PORT`: one JSON line per frame, the
same numbers as poses.csv (127.0.0.1 only)."""

from __future__ import annotations

import csv
import json
import pathlib
import socket
import subprocess
import sys

import pytest

from visform.common.errors import InputError
from visform.io.pose_publisher import PosePublisher

CLEAN = pathlib.Path(__file__).parent.parent / "datasets" / "clean"


def test_each_frame_is_one_json_line_matching_poses_csv(tmp_path):
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(0.5)
    with rx:
        subprocess.run([sys.executable, "-m", "visform", "track", str(CLEAN), "--out", str(tmp_path),
                        "--publish", f"udp://127.0.0.1:{rx.getsockname()[1]}"], check=True, capture_output=True)
        lines = []
        try:
            while True:
                lines.append(rx.recv(65536))
        except TimeoutError:
            pass
    assert all(x.endswith(b"\n") and x.count(b"\n") == 1 for x in lines)
    frames = [json.loads(x) for x in lines]
    with (tmp_path / "poses.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [f["frame"] for f in frames] == sorted({int(r["frame"]) for r in rows}) and len(frames) == 40
    got = {(f["frame"], r["id"]): r for f in frames for r in f["robots"]}
    for row in rows:
        r = got[(int(row["frame"]), int(row["robot"]))]
        assert r["detected"] == (row["detected"] == "1")
        for key in ("u", "v", "heading", "u_f", "v_f", "heading_f", "du", "dv", "dheading"):
            want = float(row[key]) if row[key] else None
            assert (r[key] is None and want is None) or abs(r[key] - want) < 1e-4, key


def test_publish_wants_udp():
    with pytest.raises(InputError, match="expected udp://HOST:PORT"):
        PosePublisher("serial:///dev/ttyUSB0", [1])
