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

Outputs as `visform run` (log.csv with the truth columns empty, plus the
timing columns; summary.json; figures; video.mp4 unless --no-video), and
summary.json's ``live`` table: source, link, frames received and skipped,
coasted steps, latency median / p99 / max, the monotonic clock at t = 0.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import replace
from datetime import datetime
from pathlib import Path

import numpy as np

from visform.common.errors import InputError
from visform.formation.plan import FormationPlan
from visform.io.live_camera import LiveCamera
from visform.io.robot_link import RobotLink
from visform.io.runlog import TIMING_COLUMNS, RunLog
from visform.io.sources import VideoFile, open_source
from visform.report.overlay import open_writer
from visform.sim import scenario as scenario_mod
from visform.sim.camera_sensing import CameraSensing, estimators
from visform.sim.controller import SeedController
from visform.sim.loop import (
    ClosedLoop,
    Parts,
    RunResult,
    _StopSignals,
    summarise,
    write_figures,
)
from visform.sim.safety import SafetyFilter, VoltageGuard
from visform.sim.scenario import Scenario

NO_FRAME_S = 0.5          # no frame for this long: every robot stopped, the run ends
STARTUP_S = 5.0           # every robot must be seen within this long after the camera opens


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


class Timing:
    """The log's timing columns for the step just taken: when its frame was
    read (monotonic s; empty for a coasted step), the latency from that frame
    to its commands going out (ms), and when they went out."""

    def __init__(self, cam: LiveCamera, link: RobotLink):
        self.cam, self.link = cam, link
        self._last = None
        self.latencies: list[float] = []
        self.coasted = 0

    def __call__(self) -> tuple[float, float, float]:
        a, sent = self.cam.last, self.link.last_send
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
             view_port: int | None = None, announce=print) -> tuple[RunResult, str | None]:
    """Run scenario `s`'s controller on the rig: frames from `source`,
    commands to `link`, for s.timing.duration s. Returns the result and why
    the run ended early (None when it ran its course)."""
    src = open_source(source)
    replay = isinstance(src, VideoFile)
    ids = [r.id for r in s.robots]
    cam = LiveCamera(src, replay=replay, fps=s.camera.fps)
    robots = view = frames = None
    try:
        robots = RobotLink(link, ids)
        perception, jacobian = estimators(s, calibration, cam.size)
        H = calibration.camera.homography if calibration is not None and calibration.camera else None
        sinks, releases = [], []
        if video:
            writer = open_writer(out / "video.mp4", s.camera.fps, cam.size)
            sinks.append(writer.write)
            releases.append(writer.release)
        if view_port is not None:
            from visform.apps.view import LiveView

            view = LiveView(view_port, s.name, "live", s.units, ids, s.controller.u_max)
            sinks.append(view.server.publish_frame)
            announce(f"live view: {view.url}")
        if sinks:
            from visform.apps.view import BackgroundFrames

            frames = BackgroundFrames(sinks, releases)     # encoding off the commands' path
        startup_frames = startup_check(cam, perception, robots, ids)
    except BaseException:
        for close in (robots and robots.close, frames and frames.release, cam.close, view and view.close):
            if close:
                close()
        raise
    sensing = CameraSensing(cam, perception, jacobian, ids, s.estimation.max_coast, homography=H,
                            video=frames, desired=lambda t: (s.formation.at(t)[0], None))
    log = RunLog(out / "log.csv", s.n, TIMING_COLUMNS)
    # as `visform run` has it, but the robots start wherever they are: the filter separates them
    safety = SafetyFilter(s, calibration, start_known=False) if s.safety.enabled else None
    parts = Parts(None, sensing, SeedController.from_scenario(s, reference_filter=safety), robots,
                  VoltageGuard(s.controller.u_max), log, {}, safety)
    timing = Timing(cam, robots)
    loop = ClosedLoop(s, parts, log_extra=timing)
    steps = round(s.timing.duration / s.timing.control_dt)
    ended, interrupted = None, False
    t0 = time.monotonic()
    wall0 = time.perf_counter()
    with _StopSignals() as stop, np.errstate(all="ignore"):
        try:
            for _ in range(steps):
                if stop.asked:
                    interrupted = True
                    break
                rec = loop.step()
                if view is not None:
                    view.update(None, rec.t, rec.error, rec.voltages,
                                timing.latencies[-1] if timing.latencies else None)
                if cam.ended:
                    ended = f"{cam.name}: the source ended" + (f" ({cam.stop_reason})" if cam.stop_reason else "")
                    break
                if cam.silent_for() > NO_FRAME_S:
                    ended = (f"{cam.name}: no frame for {NO_FRAME_S:g} s"
                             + (f" ({cam.stop_reason})" if cam.stop_reason else "") + "; every robot stopped")
                    break
        except KeyboardInterrupt:
            interrupted = True
        finally:
            extra = loop.close()       # camera, video, and the robots' stop packets
            if view is not None:
                view.close()
    extra["live"] = {"source": source, "link": link, "t0_monotonic": t0, "startup_frames": startup_frames,
                     "frames_received": cam.received, "frames_skipped": cam.skipped, **timing.report(),
                     "ended": ended}
    summary = summarise(s, log, time.perf_counter() - wall0, interrupted, extra)
    tmp = out / "summary.json.tmp"
    tmp.write_text(json.dumps(summary, indent=2) + "\n")
    os.replace(tmp, out / "summary.json")
    write_figures(s, log, out, loop.slots)
    return RunResult(summary, out), ended


def with_formation(s: Scenario, path: str) -> Scenario:
    """Scenario `s` with the desired formation of a formation file (px)."""
    from visform.apps.formation_file import read_formation

    f = read_formation(path).for_robots([r.id for r in s.robots])
    if f.units != "px":
        raise InputError(f"{f.source}: units = {f.units!r}: the live loop controls in the image, "
                         "give the formation in px")
    if f.t0 == 0.0:         # the file's whole plan (a scenario's: its shapes, switches, assignment)
        return replace(s, formation=f.plan)
    return replace(s, formation=FormationPlan.from_desired(f.desired - f.velocity * f.t0, f.velocity))


def live_command(args) -> int:
    from visform.apps.run import _check_writable, with_calibrated_models

    s = scenario_mod.load(args.scenario).with_overrides(args.duration)
    if s.plane != "image":
        raise InputError(f"{args.scenario}: the live loop needs an image-plane scenario (plane = \"image\")")
    if s.faults.faults:
        raise InputError(f"{args.scenario}: faults: a live run injects no faults (remove the [faults] table)")
    calibration = None
    if args.calibration:
        from visform.calibrate.file import read_calibration

        calibration = read_calibration(args.calibration)
        s = with_calibrated_models(s, calibration)
    if args.formation:
        s = with_formation(s, args.formation)
    link = "dry-run" if args.dry_run else args.link
    if link is None:
        raise InputError("live: where are the robots? --link udp://HOST:PORT | serial://DEVICE?baud=N, or --dry-run")
    out = Path(args.out) if args.out else Path("runs") / f"live-{s.name}-{datetime.now():%Y%m%d-%H%M%S}"
    _check_writable(out)
    say = (lambda line: sys.stderr.write(line + "\n")) if args.dry_run else (lambda line: print(line, flush=True))
    result, ended = run_live(s, args.source, link, out, calibration=calibration, video=not args.no_video,
                             view_port=args.view, announce=say)
    sm = result.summary
    lat = sm["live"]["latency_ms"]
    settle = "never" if sm["settle_time"] is None else f"{sm['settle_time']:.2f} s"
    norms = [("-" if sm[k] is None else f"{sm[k]:.4g}") for k in ("error_norm_initial", "error_norm_final")]
    say(f"{s.name} live: {sm['steps']} steps in {sm['wall_time_s']:.1f} s; error norm {norms[0]} -> "
        f"{norms[1]} px, settled (1 %) at {settle}; latency median "
        + ("-" if lat is None else f"{lat['median']:.2f} ms, p99 {lat['p99']:.2f} ms")
        + f"; {sm['live']['frames_skipped']} frames skipped")
    say(f"outputs in {out}/")
    if sm["interrupted"]:
        sys.stderr.write("visform: interrupted; robots stopped; outputs hold every completed step\n")
        return 130
    if ended and not Path(args.source).is_file():       # a replayed file may end
        sys.stderr.write(f"visform: error: {ended}; outputs hold every completed step\n")
        return 2
    return 0
