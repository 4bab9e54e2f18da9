"""One owner: a second `visform live` against a rig that a first one drives
exits 2 with one line and sends nothing; the first runs on undisturbed.
Both processes and the rig on 127.0.0.1, each bounded by --duration."""

from __future__ import annotations

import json

import pytest
from rig_helpers import Rig, live

pytestmark = pytest.mark.slow


def test_a_second_live_is_refused_while_the_first_drives(tmp_path):
    key = tmp_path / "lab.key"
    key.write_bytes(bytes(range(7, 39)))
    key.chmod(0o600)
    rig = Rig(tmp_path / "rig", "--link", "udp://127.0.0.1:0", "--key", str(key), duration=90)
    first = second = None
    try:
        first = live(tmp_path / "first", rig.camera, "--link", rig.link, "--key", str(key), "--duration", "8")
        st = rig.wait_for(lambda st: st["owners"] != [], timeout=60)
        owner = st["owners"][0]["session"]
        second = live(tmp_path / "second", rig.camera, "--link", rig.link, "--key", str(key), "--duration", "8")
        _, err2 = second.communicate(timeout=60)
        during = rig.status()
        _, err1 = first.communicate(timeout=120)
        report = rig.stop()
    finally:
        for p in (first, second):
            if p is not None and p.poll() is None:
                p.kill()
        rig.kill()
    assert second.returncode == 2
    lines = err2.strip().splitlines()
    assert len(lines) == 1 and f"driven by session {owner}" in lines[0] and "nothing sent" in lines[0], err2
    assert "token" not in lines[0]
    assert during["owners"][0]["session"] == owner                 # the first still owns the robots
    assert first.returncode == 0, err1
    summary = json.loads((tmp_path / "first" / "summary.json").read_text())
    assert summary["live"]["session"] == owner and summary["live"]["protocol"] == 2
    assert summary["live"]["ended"] is None                         # ran its course
    c = report["counts"]
    assert c["session"] == c["replay"] == c["mac"] == c["unkeyed"] == 0      # the second sent nothing
    assert c["accepted"] == 3 * c["packets"]                       # every packet was the first's, every robot
