"""The README's reference firmware routine (portable C, mbedTLS), compiled and
fed packets made by robot_link: it takes and drops what the rig's robots
take and drop. Runs only where a C compiler and mbedTLS's headers are
(Debian: gcc, libmbedtls-dev); skipped elsewhere, nothing of it is shipped."""

from __future__ import annotations

import pathlib
import re
import shutil
import subprocess

import numpy as np
import pytest

from visform.io import robot_link as rl

README = pathlib.Path(__file__).parents[1] / "README.md"
pytestmark = pytest.mark.skipif(shutil.which("gcc") is None or not pathlib.Path("/usr/include/mbedtls/md.h").exists(),
                                reason="needs gcc and mbedTLS headers (apt-get install gcc libmbedtls-dev)")

KEY = bytes(range(32))
A, B = 0x0123456789ABCDEF, 0x42

HARNESS = r"""
#include <stdio.h>
#include <stdint.h>
#include <stddef.h>
static uint32_t now_ms; static int16_t mr = 99, ml = 99;
uint32_t millis(void) { return now_ms; }
void motors(int16_t a, int16_t b) { mr = a; ml = b; }
#include "fw.c"
#include "vec.h"
#define T(t, pkt) do { now_ms = t; vf_watchdog(); int r = vf_receive(pkt, sizeof pkt); \
    printf("%d %d %d\n", r, mr, ml); } while (0)
int main(void) {
  T(0, a1); T(20, a1); T(30, wrong_key); T(40, v1); T(50, b1); T(60, a2);
  T(400, a1); T(420, b2); T(430, b1); T(440, a2); T(450, stop_b);
  return 0;
}
"""


def test_the_readme_routine_takes_and_drops_what_the_robots_do(tmp_path):
    text = README.read_text()
    code = re.search(r"```c\n(.*?)```", text[text.index("A reference receive routine"):], re.S).group(1)
    code = code.replace("{ 0 /* the lab's key */ }", "{" + ",".join(map(str, KEY)) + "}")
    key = rl.Key(KEY)

    def v2(seq, ids, u, session, k=key, flags=None):
        return rl.encode(seq, 1000, ids, np.array(u, float), flags, key=k, session=session)

    packets = {
        "a1": v2(1, [1, 2], [[1.5, -2.25], [12, 0.001]], A),          # the README's test vector
        "a2": v2(2, [2, 1], [[1, 1], [-3, 4]], A),
        "b1": v2(1, [1], [[7, 7]], B), "b2": v2(2, [1], [[8, 8]], B),
        "wrong_key": v2(3, [1], [[9, 9]], A, k=rl.Key(bytes(32))),
        "v1": rl.encode(3, 0, [1], np.array([[9.0, 9.0]])),
        "stop_b": v2(3, [1], [[5, 5]], B, flags=[rl.FLAG_STOP]),
    }
    (tmp_path / "fw.c").write_text(code)
    (tmp_path / "vec.h").write_text("".join(
        f"static const uint8_t {name}[{len(p)}] = {{{','.join(map(str, p))}}};\n" for name, p in packets.items()))
    (tmp_path / "main.c").write_text(HARNESS)
    build = subprocess.run(["gcc", "-std=c99", "-Wall", "-Wextra", "-pedantic", "-Werror", "-o", "fw", "main.c",
                            "-lmbedcrypto"], cwd=tmp_path, capture_output=True, text=True)
    assert build.returncode == 0, build.stderr
    got = subprocess.run([str(tmp_path / "fw")], capture_output=True, text=True, timeout=10).stdout.split("\n")
    rows = [tuple(map(int, line.split())) for line in got if line]
    assert rows == [
        (1, 1500, -2250),      # the test vector: taken
        (0, 1500, -2250),      # its replay
        (0, 1500, -2250),      # a wrong key
        (0, 1500, -2250),      # version 1: unkeyed
        (0, 1500, -2250),      # another session while A drives
        (1, -3000, 4000),      # A goes on
        (0, 0, 0),             # after the watchdog (0.25 s): motors off, A's capture replayed: dropped
        (1, 8000, 8000),       # B takes the idle robot
        (0, 8000, 8000),       # B's own replay
        (0, 8000, 8000),       # A's capture while B drives
        (1, 0, 0),             # B's STOP
    ]
    rx = rl.CommandState([1], u_max=32.0, key=key)          # the Python receiver on the same sequence
    taken = []
    for t, name in [(0, "a1"), (20, "a1"), (30, "wrong_key"), (40, "v1"), (50, "b1"), (60, "a2"),
                    (400, "a1"), (420, "b2"), (430, "b1"), (440, "a2"), (450, "stop_b")]:
        before = rx.counts["accepted"]
        rx.feed(packets[name], t / 1000)
        taken.append(int(rx.counts["accepted"] > before))
    assert taken == [r[0] for r in rows]
