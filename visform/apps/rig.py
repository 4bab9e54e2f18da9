"""`visform rig SCENARIO`: the simulator as a stand-in for a real rig.

The scenario's pymunk world steps in real time; its camera is served as MJPEG
over HTTP on 127.0.0.1 (``http://127.0.0.1:PORT/stream.mjpg``, read by OpenCV
as an IP camera is; ``--host ADDR``: there, behind a token printed in the
URL); several cameras (a world-plane scenario's ``[[cameras]]`` with
``sensing = "cameras"``) each as its own stream, on PORT, PORT + 1, ... in the
scenario's order (port 0: each on any free port), rendered from the same
world at each camera's own rate; the robots' voltages arrive over the wire protocol
(visform.io.robot_link) by UDP or serial, and the robots obey the firmware's
rule: a robot with no valid command for WATCHDOG_S has its motors off. With
``--key FILE`` they take authenticated packets (version 2) only, from one
session at a time.

Optional outputs (``--out DIR``), never read by ``visform live``:
``truth.csv`` (per camera frame: ``wall`` = the monotonic clock, ``t``, each
robot's true ``x,y,phi`` and the applied ``uR,uL``) and ``rig.json`` (packet
counters, watchdog trips, frames, overruns).

``http://127.0.0.1:PORT/status.json`` (and ``/events``) give the counters
live, and ``owners``: which session drives which robots now (every
camera's server gives the same). The first line on stdout says where the camera and the link are:
``rig: camera http://127.0.0.1:PORT/stream.mjpg link udp://HOST:PORT``, or
with several cameras ``rig: cameras URL URL ... link udp://HOST:PORT``.
"""

from __future__ import annotations

import csv
import json
import os
import select
import socket
import sys
import threading
import time
import tty
from pathlib import Path

import numpy as np

from visform.common.errors import InputError
from visform.io.robot_link import (
    VERSION,
    VERSION_KEYED,
    CommandState,
    Key,
    SlipDecoder,
    open_serial,
    parse_link,
    read_key,
)
from visform.io.stream_server import StreamServer, new_token
from visform.sim import scenario as scenario_mod
from visform.sim.camera_sensing import simulated_camera
from visform.sim.scenario import Scenario
from visform.world import World

CHUNK_S = 0.002          # the world takes new voltages this often (s of simulated time)
MAX_LAG_S = 0.25         # further behind the wall clock than this: re-anchor (an overrun)


class Receiver:
    """Feeds every datagram or SLIP frame from the link into a CommandState,
    from a daemon thread, under a lock the world's loop shares."""

    def __init__(self, spec: str, state: CommandState):
        self.state, self.lock = state, threading.Lock()
        self._stop = threading.Event()
        kind, opt = parse_link(spec, listening=True)
        self._sock = self._serial = None
        self._pty = None
        if kind == "udp":
            self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                self._sock.bind((opt["host"], opt["port"]))
            except OSError as exc:
                raise InputError(f"--link {spec}: cannot listen there: {exc.strerror or exc}") from None
            self._sock.settimeout(0.1)
            host, port = self._sock.getsockname()
            self.where = f"udp://{host}:{port}"
            target = self._udp
        elif kind == "serial" and opt["device"] == "pty":
            master, slave = os.openpty()
            tty.setraw(slave)
            self._pty = (master, slave)
            self.where = f"serial://{os.ttyname(slave)}?baud={opt['baud']}"
            target = self._serial_loop
        elif kind == "serial":
            self._serial = open_serial(opt["device"], opt["baud"], timeout=0.1)
            self.where = f"serial://{opt['device']}?baud={opt['baud']}"
            target = self._serial_loop
        else:
            raise InputError(f"--link {spec}: the rig listens on udp://HOST:PORT or serial://...")
        self.slip = SlipDecoder()
        self._thread = threading.Thread(target=target, name="rig-link", daemon=True)
        self._thread.start()

    def _feed(self, data: bytes) -> None:
        with self.lock:
            self.state.feed(data, time.monotonic())

    def _udp(self) -> None:
        while not self._stop.is_set():
            try:
                data = self._sock.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            self._feed(data)

    def _read_serial(self) -> bytes:
        if self._pty is not None:
            ready, _, _ = select.select([self._pty[0]], [], [], 0.1)
            return os.read(self._pty[0], 4096) if ready else b""
        return self._serial.read(max(1, self._serial.in_waiting))

    def _serial_loop(self) -> None:
        while not self._stop.is_set():
            try:
                data = self._read_serial()
            except OSError:
                return
            for frame in self.slip.feed(data):
                self._feed(frame)

    def volts(self, now: float) -> np.ndarray:
        with self.lock:
            return self.state.volts(now)

    def report(self) -> dict:
        """Packet counters, watchdog stops and who drives the robots now."""
        with self.lock:
            counts = dict(self.state.counts)
            counts["oversized"] += self.slip.oversized     # frames too long to be a packet
            counts["packets"] += self.slip.oversized
            return {"link": self.where, "protocol": VERSION if self.state.key is None else VERSION_KEYED,
                    "owners": self.state.owners(time.monotonic()), "counts": counts,
                    "watchdog_trips": [{"wall": w, "robot": r} for w, r in self.state.trips]}

    def close(self) -> dict:
        self._stop.set()
        self._thread.join(timeout=1)
        for h in (self._sock, self._serial):
            if h is not None:
                h.close()
        if self._pty is not None:
            for fd in self._pty:
                os.close(fd)
        lat = np.array(self.state.latency_us, float) / 1000.0     # sender clock = ours on one machine
        return {**self.report(), "link_latency_ms_median": float(np.median(lat)) if len(lat) else None}


class TruthLog:
    """truth.csv: wall, t, then x,y,phi,uR,uL per robot; flushed per row."""

    def __init__(self, path: Path, n: int):
        self._fh = path.open("w", newline="", encoding="utf-8")
        self._csv = csv.writer(self._fh)
        self._csv.writerow(["wall", "t"] + [f"{c}{i}" for i in range(1, n + 1)
                                            for c in ("x", "y", "phi", "uR", "uL")])

    def write(self, wall: float, t: float, poses: np.ndarray, u: np.ndarray) -> None:
        per = np.concatenate([poses, u], axis=1).ravel()
        self._csv.writerow([f"{wall:.6f}", f"{t:.6f}", *(f"{x:.9g}" for x in per)])
        self._fh.flush()

    def close(self) -> None:
        self._fh.close()


RIG_ROUTES = {"/stream.mjpg", "/status.json", "/events"}     # what a rig served beyond 127.0.0.1 answers


class FramePublisher:
    """One camera's frames JPEG-encoded and served from a thread of its own
    (OpenCV's encoder releases the GIL: several cameras encode at once, off
    the world's loop). A frame not yet taken when the next comes is replaced
    by it (counted in `replaced`), as a busy camera drops frames."""

    def __init__(self, server: StreamServer, size: tuple[int, int]):
        self.server = server
        self.replaced = 0
        self._buffers = [np.empty((size[1], size[0], 3), np.uint8) for _ in range(3)]
        self._ready: np.ndarray | None = None       # the frame waiting to be encoded
        self._busy: np.ndarray | None = None        # the frame being encoded
        self._cond = threading.Condition()
        self._closing = False
        self._thread = threading.Thread(target=self._run, name=f"encode:{server.port}", daemon=True)
        self._thread.start()

    def publish(self, frame: np.ndarray) -> None:
        with self._cond:
            if self._ready is not None:
                self.replaced += 1
            buf = next(b for b in self._buffers if b is not self._ready and b is not self._busy)
            np.copyto(buf, frame)
            self._ready = buf
            self._cond.notify()

    def _run(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._ready is not None or self._closing)
                if self._ready is None:
                    return
                self._busy, self._ready = self._ready, None
            self.server.publish_frame(self._busy)
            with self._cond:
                self._busy = None

    def close(self) -> None:
        with self._cond:
            self._closing = True
            self._cond.notify()
        self._thread.join(timeout=2)


def run_rig(s: Scenario, port: int, link: str, duration: float | None, out: Path | None,
            jpeg_quality: int = 90, announce=print, key: Key | None = None, host: str | None = None) -> dict:
    """Run the rig until `duration` wall seconds have passed (None: until
    interrupted); returns what rig.json holds. `key`: the robots take
    version 2 only (authenticated, one session at a time); `host`: serve the
    camera there, behind a token (None: 127.0.0.1, no token)."""
    world = World.from_scenario(s)
    # the renderers (and scene faults) as `visform run` has them, one per camera
    cameras = [simulated_camera(s, world, camera=i)[0] for i in range(len(s.cameras))]
    state = CommandState([r.id for r in s.robots], u_max=s.controller.u_max, key=key)
    servers: list[StreamServer] = []
    try:
        for i in range(len(s.cameras)):         # one stream per camera: port, port + 1, ... (0: any free)
            at = port + i if port else 0
            servers.append(StreamServer(at, jpeg_quality=jpeg_quality) if host is None else
                           StreamServer(at, jpeg_quality=jpeg_quality, host=host, token=new_token(),
                                        routes=RIG_ROUTES))
        receiver = Receiver(link, state)
    except Exception:
        for server in servers:
            server.close()
        raise
    truth = None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        truth = TruthLog(out / "truth.csv", s.n)
    periods = [1.0 / c.fps for c in s.cameras]
    chunk = max(1, round(CHUNK_S / s.timing.physics_dt)) * s.timing.physics_dt
    frames = [0] * len(cameras)
    overruns = 0

    def status(t: float) -> None:       # every stream's server tells the same (a live run asks any)
        for server in servers:
            server.publish_status({"t": t, "frames": frames[0], "overruns": overruns, **receiver.report(),
                                   "stream": server.stats(),
                                   **({"frames_per_camera": frames} if len(frames) > 1 else {})})

    status(0.0)
    # several cameras: each encoded in a thread of its own; one camera as it always was, on the loop
    publishers = ([FramePublisher(server, c.size) for server, c in zip(servers, s.cameras)]
                  if len(servers) > 1 else [])
    publish = [p.publish for p in publishers] or [servers[0].publish_frame]
    urls = [server.with_token("/stream.mjpg") for server in servers]
    announce(f"rig: camera {urls[0]} link {receiver.where}" if len(urls) == 1 else
             f"rig: cameras {' '.join(urls)} link {receiver.where}")
    t = 0.0
    next_frame = [0.0] * len(cameras)
    interrupted = False
    wall0 = time.monotonic()
    try:
        while duration is None or time.monotonic() - wall0 < duration:
            now = time.monotonic()
            u = receiver.volts(now)
            due = [k for k in range(len(cameras)) if t >= next_frame[k] - 1e-9]
            if due:
                poses = world.poses
                for k in due:
                    frame = cameras[k].capture(t)        # None: a scenario's frame-drop fault
                    if frame is not None:
                        publish[k](frame)
                    frames[k] += 1
                    next_frame[k] += periods[k]
                if truth is not None and 0 in due:
                    truth.write(now, t, poses, u)
                status(t)
            t += chunk
            world.step_to(u, t)
            lag = time.monotonic() - (wall0 + t)
            if lag < 0:
                time.sleep(-lag)
            elif lag > MAX_LAG_S:           # the machine could not keep up: the world waits
                overruns += 1
                wall0 += lag
    except KeyboardInterrupt:
        interrupted = True
    finally:
        report = receiver.close()
        for p in publishers:
            p.close()
        report["stream"] = servers[0].stats()
        if len(servers) > 1:
            report["streams"] = [dict(server.stats(), frames_replaced=p.replaced)
                                 for server, p in zip(servers, publishers)]
        for server in servers:
            server.close()
        if truth is not None:
            truth.close()
    report.update({"scenario": s.name, "frames": frames[0], "seconds_simulated": round(t, 6),
                   "overruns": overruns, "interrupted": interrupted,
                   **({"frames_per_camera": frames} if len(frames) > 1 else {})})
    if out is not None:
        tmp = out / "rig.json.tmp"
        tmp.write_text(json.dumps(report, indent=2) + "\n")
        os.replace(tmp, out / "rig.json")
    return report


def rig_command(args) -> int:
    s = scenario_mod.load(args.scenario)
    if s.plane != "image" and s.sensing != "cameras":
        raise InputError(f"{args.scenario}: a rig needs cameras: plane = \"image\", or plane = \"world\" "
                         "with sensing = \"cameras\"")
    key = read_key(args.key) if args.key else None
    report = run_rig(s, args.port, args.link, args.duration, Path(args.out) if args.out else None,
                     args.jpeg_quality, announce=lambda line: print(line, flush=True), key=key, host=args.host)
    counts = ", ".join(f"{k} {v}" for k, v in report["counts"].items() if v) or "no packets"
    print(f"rig: {report['frames']} frames; {counts}; {len(report['watchdog_trips'])} watchdog stops, "
          f"{report['overruns']} overruns", flush=True)
    if report["interrupted"]:
        sys.stderr.write("visform: rig interrupted\n")
        return 130
    return 0
