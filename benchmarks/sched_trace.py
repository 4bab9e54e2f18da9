"""Where `visform track` of the offline benchmark's mp4v file loses the cores:
``python benchmarks/sched_trace.py [--decode-threads N] [--periods K]``
(Linux, root or CAP_PERFMON: it runs ``perf record -a`` on the scheduler's
sched_switch and sched_wakeup tracepoints).

A child process writes the benchmark's file (the tracker sequence of
``visform.apps.bench.cases.offline``, its period repeated K times), tracks it
once to warm up, then once under the trace. From the trace it takes, instant
by instant, how many of the child's threads were running or waiting for a core,
and prints the share of the tracked run in which they wanted fewer than two
(what the run loses to its floor on an idle 2-core machine: its wall time is
its CPU time over 2 minus that share) and, when only one wanted a core, which:
the tracker (the main thread), the reader or another thread (FFmpeg's).
Other processes' jobs change the timing but not what the run waits for; the
share of the time they held cores is printed too.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

SWITCH = re.compile(r"prev_pid=(\d+) prev_prio=\d+ prev_state=(\S+) ==> next_comm=.*? next_pid=(\d+)")
WAKEUP = re.compile(r"comm=.*? pid=(\d+) prio=")


def child(out: Path, periods: int, decode_threads: int | None) -> None:
    """Write the file, track it twice (the second traced) and write the window,
    the thread ids and the roles of the main and reader threads to `out`."""
    import cv2

    from visform.apps.bench.cases.offline import OFFLINE_SCENE, _write_video
    from visform.apps.bench.cases.shared import tracker_sequence
    from visform.apps.track import with_decode_threads
    from visform.io.sources import open_source
    from visform.session.resolver import resolve
    from visform.session.track import track

    cv2.setNumThreads(1)                  # as the benchmark holds OpenCV's pool
    w, h, n = OFFLINE_SCENE
    frames, _, pairs = tracker_sequence(w, h, n, 64)
    path, markers = out / "recording.mp4", out / "markers.json"
    _write_video(path, frames * periods, "mp4v")
    markers.write_text(json.dumps({"robots": [{"id": i + 1, "front": list(f), "back": list(k)}
                                              for i, (f, k) in enumerate(pairs)]}))

    def run() -> None:
        source = with_decode_threads(open_source(str(path)), decode_threads)
        track(source, resolve(source=source, markers=markers), out / "track", progress=False)

    run()
    seen: dict[int, str] = {}
    done = threading.Event()

    def watch() -> None:                  # every thread the traced run starts, named where Python knows it
        while not done.is_set():
            names = {t.native_id: t.name for t in threading.enumerate()}
            for tid in map(int, os.listdir("/proc/self/task")):
                seen.setdefault(tid, names.get(tid, ""))
            time.sleep(0.002)

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    time.sleep(0.01)
    t0 = time.monotonic()
    run()
    t1 = time.monotonic()
    done.set()
    watcher.join()
    seen.pop(watcher.native_id, None)
    roles = {tid: "tracker" if tid == os.getpid() else "reader" if name == "read-ahead" else "other"
             for tid, name in seen.items()}
    (out / "window.json").write_text(json.dumps({"t0": t0, "t1": t1, "roles": roles}))


def shares(trace: list[str], t0: float, t1: float, roles: dict[int, str]) -> dict:
    """From `perf script -F tid,cpu,time,trace` lines: the shares of [t0, t1]
    with the child's threads wanting (running or runnable) 0, 1, 2+ cores,
    who wanted it when only one did, and how many cores others held."""
    mine = set(roles)
    state: dict[int, str] = {}
    running: dict[str, int] = {}
    wanting: collections.Counter = collections.Counter()
    alone: collections.Counter = collections.Counter()
    others: collections.Counter = collections.Counter()
    last = None
    for line in trace:
        parts = line.split(None, 3)
        if len(parts) < 4:
            continue
        cpu, t, text = parts[1], float(parts[2].rstrip(":")), parts[3]
        if last is not None and t > t0 and last < t1:
            span = min(t, t1) - max(last, t0)
            want = [tid for tid in mine if state.get(tid) in ("run", "wait")]
            wanting[min(len(want), 2)] += span
            if len(want) == 1:
                alone[roles[want[0]]] += span
            others[sum(1 for tid in running.values() if tid not in mine and tid != 0)] += span
        last = t
        m = SWITCH.search(text)
        if m:
            prev, prev_state, nxt = int(m.group(1)), m.group(2), int(m.group(3))
            state[prev] = "wait" if prev_state.startswith("R") else "sleep"
            state[nxt] = "run"
            running[cpu] = nxt
            continue
        m = WAKEUP.search(text)
        if m and state.get(int(m.group(1))) != "run":
            state[int(m.group(1))] = "wait"
    total = t1 - t0
    return {"window_s": total, "wanting": {k: v / total for k, v in wanting.items()},
            "alone": {k: v / total for k, v in alone.items()}, "others": {k: v / total for k, v in others.items()}}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--decode-threads", type=int, default=None, help="FFmpeg's decoding threads (default OpenCV's)")
    ap.add_argument("--periods", type=int, default=12, help="the 64-frame sequence repeated this often")
    ap.add_argument("--child", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args.child, args.periods, args.decode_threads)
        return 0
    with tempfile.TemporaryDirectory() as d:
        out = Path(d)
        cmd = [sys.executable, __file__, "--child", str(out), "--periods", str(args.periods)]
        if args.decode_threads is not None:
            cmd += ["--decode-threads", str(args.decode_threads)]
        data = out / "perf.data"
        subprocess.run(["perf", "record", "-q", "-a", "-o", str(data), "-k", "CLOCK_MONOTONIC",
                        "-e", "sched:sched_switch", "-e", "sched:sched_wakeup", "--", *cmd], check=True)
        window = json.loads((out / "window.json").read_text())
        script = subprocess.run(["perf", "script", "-i", str(data), "-F", "tid,cpu,time,trace"],
                                check=True, capture_output=True, text=True).stdout.splitlines()
    got = shares(script, window["t0"], window["t1"], {int(k): v for k, v in window["roles"].items()})
    pct = lambda share: f"{100 * share:.1f} %"   # noqa: E731
    print(f"traced run: {got['window_s']:.3f} s, load {os.getloadavg()[0]:.2f}")
    print(f"  its threads wanted fewer than 2 cores {pct(got['wanting'].get(0, 0) + got['wanting'].get(1, 0))} "
          f"of it (none: {pct(got['wanting'].get(0, 0))})")
    print("  the one thread wanting a core, when only one did: "
          + ", ".join(f"{k} {pct(v)}" for k, v in sorted(got["alone"].items(), key=lambda kv: -kv[1])))
    print("  cores other processes held: " + ", ".join(f"{k}: {pct(v)}" for k, v in sorted(got["others"].items())))
    return 0


if __name__ == "__main__":
    sys.exit(main())
