"""`visform live SOURCE`: the closed loop on a real rig, in real time.

The same stages as `visform run`, through the same loop (visform.sim.loop):
a live camera (``cam:N``, a stream URL, or a video file replayed in real
time; newest frame only, visform.io.live_camera) -> perception -> online
Jacobians (CameraSensing) -> the seed's controller -> the voltage guard ->
the robots over the wire protocol (visform.io.robot_link). The loop is paced
by the camera's frames; a frame that does not come in time is coasted over.

Safety: nothing moves until every robot has been seen (start-up check); a
robot unseen for longer than ``estimation.max_coast`` gets 0 V; voltages are
clipped at ``controller.u_max``; no frame for NO_FRAME_S stops every robot
and ends the run; Ctrl-C or SIGTERM ends it after the step in progress; at
every end the robots get zero voltages with the STOP flag three times.

Authentication (``--key FILE``, else the calibration's ``[link] key_file``):
protocol version 2, a random session id per start. One owner: before
sending anything, a source that is a visform rig's stream is asked for its
``/status.json``; if a live session drives any of our robots, the run is
refused (exit 2) with nothing sent. ``--view-host ADDR`` serves the live view
there, behind a token printed in its URL.

Outputs as `visform run` (log.csv with the truth columns empty, plus the
timing columns; summary.json; figures; video.mp4 unless --no-video), and
summary.json's ``live`` table: source, link, frames received and skipped,
coasted steps, latency median / p99 / max, the monotonic clock at t = 0.

Several sources (``visform live SOURCE SOURCE ...``): several cameras over
one floor, a world-plane scenario (visform.apps.live_floor); an ssl:// source:
another program's vision (visform.apps.live_ssl). What the three share is
here: the command's checks (live_settings) and closing lines (live_exit), the
sources opened under the owner check (open_unowned), the frames' sinks
(frame_sinks) and the driven loop with its ``live`` table (drive_live).
"""

from __future__ import annotations

import json
import math
import sys
import threading
import time
import urllib.request
from dataclasses import replace
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING, Callable
from urllib.parse import urlsplit, urlunsplit

import numpy as np

from visform.common.errors import InputError, check_writable
from visform.formation.plan import FormationPlan, SlotAssignment
from visform.io.background_frames import BackgroundFrames
from visform.io.live_camera import LiveCamera
from visform.io.robot_link import VERSION, VERSION_KEYED, RobotLink, read_key
from visform.io.runlog import TIMING_COLUMNS, RunLog
from visform.io.sources import VideoFile, open_source
from visform.report.overlay import open_writer
from visform.session.driver import RunHooks, RunResult, check_steps, drive, error_summary
from visform.session.resolver import resolve
from visform.session.track import PoseStream
from visform.sim import scenario as scenario_mod
from visform.sim.camera_sensing import CameraSensing, estimators
from visform.sim.controller import SeedController
from visform.sim.loop import ClosedLoop, Parts
from visform.sim.safety import SafetyFilter, VoltageGuard
from visform.sim.scenario import Scenario

if TYPE_CHECKING:
    from visform.apps.view import LiveView

NO_FRAME_S = 0.5          # no frame for this long: every robot stopped, the run ends
STARTUP_S = 5.0           # every robot must be seen within this long after the camera opens
OWNER_WAIT_S = 5.0        # the rig's /status.json must answer within this long


class CameraLost(Exception):
    """The camera stopped delivering: the run ended with the robots stopped."""


def startup_check(cam: LiveCamera, perception, link: RobotLink, ids, timeout: float = STARTUP_S) -> int:
    """Frames through the perception until one shows every robot (the pose
    filters start from them; zero voltages are sent meanwhile, so the link is
    known to work before anything moves); InputError naming the robots not
    seen within `timeout` s. Returns the frames it took."""
    end = time.monotonic() + timeout
    seen = np.zeros(len(ids), bool)
    frames = 0
    zero = np.zeros((len(ids), 2))
    while time.monotonic() < end and not cam.ended:
        frame = cam.capture(0.0)
        link.send(zero)
        if frame is None:
            continue
        frames += 1
        seen = perception.update(frame).detections.detected
        if seen.all():
            return frames
    if cam.stop_reason:
        raise InputError(f"{cam.name}: {cam.stop_reason}")
    missing = ", ".join(str(i) for i, s in zip(ids, seen) if not s) or ", ".join(map(str, ids))
    raise InputError(f"{cam.name}: robot(s) {missing} not seen in {frames} frames within {timeout:g} s "
                     "(check the camera, the markers' colours (--calibration [colours]) and the light); "
                     "nothing moved")


def check_owner(source: str, ids) -> None:
    """InputError (one line) when `source` is a visform rig's stream whose
    ``/status.json`` says a live session drives any of robots `ids`. A
    source with no such status (a camera, a file) is not asked further."""
    u = urlsplit(source)
    if u.scheme not in ("http", "https"):
        return
    url = urlunsplit((u.scheme, u.netloc, u.path.rsplit("/", 1)[0] + "/status.json", u.query, ""))
    try:
        with urllib.request.urlopen(url, timeout=OWNER_WAIT_S) as r:
            status = json.loads(r.read())
    except (OSError, ValueError):
        return                                  # not a visform rig: nothing says who drives the robots
    owners = status.get("owners") if isinstance(status, dict) else None
    for o in owners if isinstance(owners, list) else ():
        taken = sorted(set(o.get("robots", ())) & {int(i) for i in ids}) if isinstance(o, dict) else []
        if taken:
            who = f"session {o['session']}" if o.get("session") else "an unauthenticated controller"
            shown = urlunsplit((u.scheme, u.netloc, urlsplit(url).path, "", ""))    # the token not echoed
            raise InputError(f"{shown}: robot(s) {', '.join(map(str, taken))} are driven by {who}; "
                             "another controller owns this rig: nothing sent (stop it, or wait for its "
                             "robots' watchdog)")


def open_unowned(sources: list[str], ids) -> list:
    """Each of `sources` opened (visform.io.sources.open_source) while it is
    asked who drives robots `ids` (check_owner); on a refusal or a failure,
    every source opened is stopped, nothing sent, and the error raised."""
    refused: list[InputError] = []

    def ask(source: str) -> None:
        try:
            check_owner(source, ids)
        except InputError as exc:
            refused.append(exc)

    askers = [threading.Thread(target=ask, args=(src,), name="owner", daemon=True) for src in sources]
    for a in askers:                            # asked while the sources open
        a.start()
    opened = []
    try:
        for src in sources:
            opened.append(open_source(src))
        for a in askers:
            a.join(OWNER_WAIT_S)                # bounded: each request's own timeout
        if refused:                             # another session drives
            raise refused[0]
    except BaseException:
        for o in opened:
            getattr(o, "stop", lambda: None)()
        raise
    return opened


def frame_sinks(s: Scenario, out: Path, fps: float, size, *, video: bool, view_port: int | None,
                view_host: str | None, announce) -> tuple[BackgroundFrames | None, LiveView | None]:
    """Where a live run's frames go, off the commands' path: video.mp4 at
    `fps` and `size` (`video`), and the live view on `view_port` behind a
    token (its URL announced). (BackgroundFrames, else None; the LiveView,
    else None)."""
    sinks, releases = [], []
    view = None
    if video:
        writer = open_writer(out / "video.mp4", fps, size)
        sinks.append(writer.write)
        releases.append(writer.release)
    if view_port is not None:
        from visform.apps.view import LiveView

        try:
            view = LiveView(view_port, s.name, "live", s.units, [r.id for r in s.robots], s.controller.u_max,
                            host=view_host)
        except BaseException:
            close_all(*releases)         # the video writer opened above
            raise
        sinks.append(view.server.publish_frame)
        announce(f"live view: {view.url}")
    return (BackgroundFrames(sinks, releases) if sinks else None), view


def close_all(*closes) -> None:
    """Call each of `closes` that is not None, in order (what a live run's
    set-up opened, when it fails)."""
    for close in closes:
        if close:
            close()


def protocol_of(robots: RobotLink) -> dict:
    """The summary's wire protocol and session id of link `robots`."""
    return {"protocol": VERSION if robots.key is None else VERSION_KEYED,
            "session": None if robots.session is None else f"{robots.session:016x}"}


class Timing:
    """The log's timing columns for the step just taken: when its frame (or
    packet) was read (monotonic s; empty for a coasted step), the latency from
    then to its commands going out (ms), and when they went out. `last()`
    gives the arrival the sensing took last (an object with ``wall``, a new
    one per arrival; None before any): the camera's or the packets'."""

    def __init__(self, last: Callable[[], object], link: RobotLink):
        self.last, self.link = last, link
        self._last = None
        self.latencies: list[float] = []
        self.coasted = 0

    def __call__(self) -> tuple[float, float, float]:
        a, sent = self.last(), self.link.last_send
        if a is None or a is self._last:
            self.coasted += 1
            return math.nan, math.nan, sent
        self._last = a
        latency = (sent - a.wall) * 1000.0
        self.latencies.append(latency)
        return a.wall, latency, sent

    def report(self) -> dict:
        lat = np.array(self.latencies)
        stats = ({"median": float(np.median(lat)), "p99": float(np.percentile(lat, 99)), "max": float(lat.max())}
                 if len(lat) else None)
        return {"latency_ms": stats, "coasted_steps": self.coasted}


def run_live(s: Scenario, source: str, link: str, out: Path, *, calibration=None, video: bool = True,
             view_port: int | None = None, announce=print, publish: str | None = None,
             key_file: str | None = None, view_host: str | None = None) -> RunResult:
    """Run scenario `s`'s controller on the rig: frames from `source`,
    commands to `link`, for s.timing.duration s; `calibration` (a file, else
    the scenario's own) resolved into the rig for the camera's frames;
    `publish`: each frame's poses out as `visform track --publish` sends them
    (udp:// JSON lines or ssl:// SSL-Vision packets); `key_file` (else the
    calibration's [link] key_file): authenticated commands; `view_host`: the
    view served there behind a token. The result's ``ended`` says why the
    run ended early (None when it ran its course)."""
    check_steps(s)
    ids = [r.id for r in s.robots]
    src, = open_unowned([source], ids)
    replay = isinstance(src, VideoFile)
    cam = LiveCamera(src, replay=replay, fps=s.camera.fps)
    robots = view = frames = stream = None
    try:
        rig = resolve(s, calibration=calibration, size=cam.size)
        s = rig.believed(s)
        stream = PoseStream(publish, rig) if publish else None
        key_file = key_file or rig.key_file
        key = read_key(key_file) if key_file else None
        robots = RobotLink(link, ids, key=key)
        perception, jacobian = estimators(s, rig)
        frames, view = frame_sinks(s, out, s.camera.fps, cam.size, video=video, view_port=view_port,
                                   view_host=view_host, announce=announce)
        startup_frames = startup_check(cam, perception, robots, ids)
    except BaseException:
        close_all(robots and robots.close, frames and frames.release, cam.close, view and view.close,
                  stream and stream.close)
        raise
    slots = SlotAssignment(s.formation)
    published = None if stream is None else (lambda est: stream.send(cam.last.index, cam.last.t_source, est, cam.last.wall))
    sensing = CameraSensing(cam, perception, jacobian, ids, s.estimation.max_coast,
                            homography=rig.camera.homography, video=frames, desired=slots.drawn,
                            on_estimate=published)

    def end_reason() -> str | None:
        if cam.ended:
            return f"{cam.name}: the source ended" + (f" ({cam.stop_reason})" if cam.stop_reason else "")
        if cam.silent_for() > NO_FRAME_S:
            return (f"{cam.name}: no frame for {NO_FRAME_S:g} s"
                    + (f" ({cam.stop_reason})" if cam.stop_reason else "") + "; every robot stopped")
        return None

    def report(t0: float) -> dict:     # after the parts closed: the camera, the video and the robots' stop packets
        return {"source": source, "link": link, "t0_monotonic": t0, "startup_frames": startup_frames,
                **protocol_of(robots), "frames_received": cam.received, "frames_skipped": cam.skipped}

    return drive_live(s, out, sensing, robots, slots, last=lambda: cam.last, end_reason=end_reason, report=report,
                      homography=rig.camera.homography, view=view,
                      closes=(view and view.close, stream and stream.close))


def drive_live(s: Scenario, out: Path, sensing, robots: RobotLink, slots: SlotAssignment, *,
               last: Callable[[], object], end_reason: Callable[[], str | None], report: Callable[[float], dict],
               homography=None, view: LiveView | None = None, closes=()) -> RunResult:
    """Drive a live run's loop as every `visform live` does: log.csv with
    the timing columns (`last()`: the arrival the sensing took last); the
    safety filter as `visform run` has it, but the robots start wherever
    they are (`homography`: the image's; None on the floor); the seed's
    controller; the voltage guard; until `end_reason()` gives a reason.
    `view` is shown each step; `closes` are called at the end. The
    summary's ``live`` table: `report(t0)` (t0: the monotonic clock at
    t = 0), then the latencies and coasted steps, why the run ended, and
    the view's counts."""
    log = RunLog(out / "log.csv", s.n, TIMING_COLUMNS)
    safety = SafetyFilter(s, homography, start_known=False) if s.safety.enabled else None
    parts = Parts(None, sensing, SeedController.from_scenario(s, reference_filter=safety), robots,
                  VoltageGuard(s.controller.u_max), log, {}, slots, safety)
    timing = Timing(last, robots)
    t0 = time.monotonic()
    ended: list[str | None] = [None]

    def noted_end() -> str | None:
        ended[0] = end_reason()
        return ended[0]

    def shown(record) -> None:
        view.update(None, record.t, record.error, record.voltages,
                    timing.latencies[-1] if timing.latencies else None)

    def table() -> dict:
        return {"live": {**report(t0), **timing.report(), "ended": ended[0],
                         **({"view": view.server.stats()} if view is not None else {})}}

    hooks = RunHooks(on_step=shown if view is not None else None, end_reason=noted_end, report=table)
    try:
        return drive(s, ClosedLoop(s, parts, log_extra=timing), out, hooks, progress=False)
    finally:
        close_all(*closes)


def with_formation(s: Scenario, path: str) -> Scenario:
    """Scenario `s` with the desired formation of a formation file (px; m for a world-plane `s`)."""
    from visform.apps.formation_file import read_formation

    f = read_formation(path).for_robots([r.id for r in s.robots])
    if f.units != s.units:
        where = "in the image" if s.plane == "image" else "on the floor"
        raise InputError(f"{f.source}: units = {f.units!r}: the live loop controls {where}, "
                         f"give the formation in {s.units}")
    if f.t0 == 0.0:         # the file's whole plan (a scenario's: its shapes, switches, assignment)
        return replace(s, formation=f.plan)
    return replace(s, formation=FormationPlan.from_desired(f.desired - f.velocity * f.t0, f.velocity))


def live_settings(args, s: Scenario) -> tuple[Scenario, str, Path, Callable[[str], None]]:
    """What every `visform live` checks and settles alike: no [faults];
    `--formation`'s formation; the link (`--link`, or `--dry-run`);
    `--view-host` only with `--view`; the output folder, made and writable;
    and where the run's lines are said (stderr under --dry-run, whose stdout
    carries the commands). (s, link, out, say)."""
    if s.faults.faults:
        raise InputError(f"{args.scenario}: faults: a live run injects no faults (remove the [faults] table)")
    if args.formation:
        s = with_formation(s, args.formation)
    link = "dry-run" if args.dry_run else args.link
    if link is None:
        raise InputError("live: where are the robots? --link udp://HOST:PORT | serial://DEVICE?baud=N, or --dry-run")
    if args.view_host is not None and args.view is None:
        raise InputError("live: --view-host needs --view PORT")
    out = Path(args.out) if args.out else Path("runs") / f"live-{s.name}-{datetime.now():%Y%m%d-%H%M%S}"
    check_writable(out)
    say = (lambda line: sys.stderr.write(line + "\n")) if args.dry_run else (lambda line: print(line, flush=True))
    return s, link, out, say


def live_exit(result: RunResult, name: str, out: Path, say, lost: str, replayed: bool) -> int:
    """Say how live run `name` went (`lost`: what it missed) and where its
    outputs are; the exit code: 130 when interrupted, 2 when it ended early
    (unless the sources were `replayed` files, which may end), else 0."""
    sm, ended = result.summary, result.ended
    lat = sm["live"]["latency_ms"]
    say(f"{name} live: {sm['steps']} steps in {sm['wall_time_s']:.1f} s; {error_summary(sm)}; latency median "
        + ("-" if lat is None else f"{lat['median']:.2f} ms, p99 {lat['p99']:.2f} ms") + f"; {lost}")
    say(f"outputs in {out}/")
    if sm["interrupted"]:
        sys.stderr.write("visform: interrupted; robots stopped; outputs hold every completed step\n")
        return 130
    if ended and not replayed:
        sys.stderr.write(f"visform: error: {ended}; outputs hold every completed step\n")
        return 2
    return 0


def live_command(args) -> int:
    s = scenario_mod.load(args.scenario).with_overrides(args.duration)
    sources = args.source if isinstance(args.source, list) else [args.source]
    if len(sources) > 1:
        return live_floor_command(args, s, sources)
    source = sources[0]
    ssl = source.startswith("ssl:")
    if ssl and s.plane != "world":
        raise InputError(f"{args.scenario}: live {source}: SSL-Vision packets give floor positions: "
                         "the scenario must be world-plane (plane = \"world\", formation in m)")
    if not ssl and s.plane != "image":
        raise InputError(f"{args.scenario}: the live loop needs an image-plane scenario (plane = \"image\"; "
                         "a world-plane one with an ssl:// source)")
    s, link, out, say = live_settings(args, s)
    if ssl:
        for flag, value in (("--view", args.view), ("--publish", args.publish)):
            if value is not None:
                raise InputError(f"{flag}: live {source} has no frames of its own (the vision is another "
                                 "program's)")
        from visform.apps.live_ssl import run_live_ssl

        result = run_live_ssl(s, source, link, out, calibration=args.calibration, key_file=args.key)
        lost = f"{sum(result.summary['ssl']['dropped'].values())} packets or detections dropped"
    else:
        result = run_live(s, source, link, out, calibration=args.calibration, video=not args.no_video,
                          view_port=args.view, announce=say, publish=args.publish, key_file=args.key,
                          view_host=args.view_host)
        lost = f"{result.summary['live']['frames_skipped']} frames skipped"
    return live_exit(result, s.name, out, say, lost, replayed=not ssl and Path(source).is_file())


def live_floor_command(args, s: Scenario, sources: list[str]) -> int:
    """`visform live SOURCE SOURCE ...`: several cameras over one floor
    (visform.apps.live_floor), one per camera of the calibration's [[cameras]]."""
    for src in sources:
        if src.startswith("ssl:"):
            raise InputError(f"{src}: SSL-Vision packets are one source of floor poses: give it alone")
    if s.plane != "world":
        raise InputError(f"{args.scenario}: live with {len(sources)} cameras controls on the floor: the scenario "
                         "must be world-plane (plane = \"world\", formation in m)")
    s, link, out, say = live_settings(args, s)
    from visform.apps.live_floor import run_live_floor

    result = run_live_floor(s, sources, link, out, calibration=args.calibration, video=not args.no_video,
                            view_port=args.view, announce=say, publish=args.publish, key_file=args.key,
                            view_host=args.view_host)
    late = ", ".join(f"camera {c['id']} {c['late_steps']}" for c in result.summary["live"]["cameras"])
    return live_exit(result, s.name, out, say, f"steps without a camera's frame: {late}",
                     replayed=all(Path(src).is_file() for src in sources))
