"""`visform live SOURCE SOURCE ... --scenario S --calibration FILE`: the closed
loop on a real rig watched by several cameras over one floor, one source per
camera of the calibration's ``[[cameras]]`` list, in its order.

Each source is read by its own live camera (visform.io.live_camera); their
frames are matched by capture time (visform.io.frame_sync.FrameSync: each
step the first new frame and the others' captured within half a period of
it) -> the fused floor perception (visform.sim.floor_perception) -> the
seed's world-plane law with the camera-measured poses (metres), as `visform
run` has it with ``sensing = "cameras"`` -> the voltage guard -> the robots.
A camera late for a step gives nothing that step; one silent for 0.5 s is
reported (and again when it is back): the robots only it sees coast, then
stop (``estimation.max_coast``). No frame from any camera for NO_FRAME_S
stops every robot and ends the run.

The same safety as the one-camera loop (visform.apps.live): nothing moves
until every robot has been seen by some camera; voltages clipped; stop
packets at every end; the owner check on every source that is a visform
rig's stream. Outputs as `visform live`; summary.json's ``live`` table has
``sources``, per camera frames taken, late steps, frames too late to match
and its silent spells (``cameras``), and ``sync``: steps, steps with no
camera's frame, and the spread of each step's frames' arrivals (ms).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from visform.apps.live import close_all, drive_live, frame_sinks, open_unowned, protocol_of
from visform.common.errors import InputError
from visform.formation.plan import SlotAssignment
from visform.io.frame_sync import FrameSync
from visform.io.live_camera import LiveCamera
from visform.io.robot_link import RobotLink, read_key
from visform.io.sources import VideoFile
from visform.session.driver import RunResult, check_steps
from visform.session.resolver import resolve
from visform.session.track_floor import FloorPoseStream
from visform.sim.floor_perception import FloorPerception
from visform.sim.floor_sensing import FloorSensing, Mosaic
from visform.sim.scenario import Scenario

NO_FRAME_S = 0.5          # no frame from any camera for this long: every robot stopped, the run ends
STARTUP_S = 5.0           # every robot must be seen by some camera within this long after they open


def startup_check(sync: FrameSync, perception: FloorPerception, link: RobotLink, ids,
                  timeout: float = STARTUP_S) -> int:
    """Steps through the floor perception until one has every robot seen by
    some camera (zero voltages sent meanwhile); InputError naming the robots
    not seen within `timeout` s, nothing moved. Returns the steps it took."""
    end = time.monotonic() + timeout
    seen = np.zeros(len(ids), bool)
    steps = 0
    zero = np.zeros((len(ids), 2))
    while time.monotonic() < end and not sync.ended:
        frames = sync.capture(0.0)
        link.send(zero)
        if all(f is None for f in frames):
            continue
        steps += 1
        seen = perception.update(frames).seen.any(axis=1)
        if seen.all():
            return steps
    reasons = sync.stop_reasons()
    if reasons:
        raise InputError(reasons[0])
    missing = ", ".join(str(i) for i, s in zip(ids, seen) if not s) or ", ".join(map(str, ids))
    names = ", ".join(c.name for c in sync.cameras)
    raise InputError(f"{names}: robot(s) {missing} not seen by any camera in {steps} steps within {timeout:g} s "
                     "(check the cameras, their order against the calibration's [[cameras]], the markers' "
                     "colours and the light); nothing moved")


def run_live_floor(s: Scenario, sources: list[str], link: str, out: Path, *, calibration=None,
                   video: bool = True, view_port: int | None = None, announce=print, publish: str | None = None,
                   key_file: str | None = None, view_host: str | None = None) -> RunResult:
    """Run world-plane scenario `s`'s controller on the rig: frames from
    `sources` (one per camera of `calibration`'s [[cameras]], in its order),
    commands to `link`, for s.timing.duration s; `publish`: each step's floor
    poses out there (visform.session.track_floor.FloorPoseStream). The
    result's ``ended`` says why the run ended early (None when it ran its course)."""
    check_steps(s)
    ids = [r.id for r in s.robots]
    opened = open_unowned(sources, ids)
    replay = all(isinstance(o, VideoFile) for o in opened)
    dt = s.timing.control_dt
    sync = FrameSync([LiveCamera(o, replay=replay, fps=1.0 / dt) for o in opened], dt, say=announce)
    robots = view = frames = stream = None
    try:
        cal = calibration if calibration is not None else s.calibration
        if cal is None:
            raise InputError(f"calibration: {len(sources)} sources need a calibration file with a [[cameras]] "
                             "list (--calibration FILE)", "calibration")
        rig = resolve(s, calibration=cal, camera_sizes=[o.size for o in opened], camera_fps=1.0 / dt)
        s = rig.believed(s)
        stream = FloorPoseStream(publish, rig) if publish else None
        key_file = key_file or rig.key_file
        robots = RobotLink(link, ids, key=read_key(key_file) if key_file else None)
        perception = FloorPerception.of_rig(rig, dt, s.estimation)
        frames, view = frame_sinks(s, out, 1.0 / dt, Mosaic([c.size for c in rig.cameras]).size, video=video,
                                   view_port=view_port, view_host=view_host, announce=announce)
        startup_steps = startup_check(sync, perception, robots, ids)
    except BaseException:
        close_all(robots and robots.close, frames and frames.release, sync.close, view and view.close,
                  stream and stream.close)
        raise
    slots = SlotAssignment(s.formation)
    published = None if stream is None else (lambda est: stream.send(sync.steps, sync.steps * dt, est,
                                                                      sync.last.wall if sync.last else None))
    sensing = FloorSensing(sync, perception, rig, s.estimation.max_coast, video=frames, desired=slots.drawn,
                           on_estimate=published)

    def end_reason() -> str | None:
        if sync.ended:
            return "every source ended" + (f" ({'; '.join(sync.stop_reasons())})" if sync.stop_reasons() else "")
        if sync.silent_for() > NO_FRAME_S:
            return (f"no frame from any camera for {NO_FRAME_S:g} s"
                    + (f" ({'; '.join(sync.stop_reasons())})" if sync.stop_reasons() else "")
                    + "; every robot stopped")
        return None

    def report(t0: float) -> dict:
        per = sync.report()
        return {"source": sources[0], "sources": list(sources), "link": link, "t0_monotonic": t0,
                "startup_frames": startup_steps, **protocol_of(robots),
                "frames_received": sum(c["frames_received"] for c in per),
                "frames_skipped": sum(c["frames_skipped"] for c in per),
                "cameras": [dict(c, id=cam.id) for c, cam in zip(per, rig.cameras)],
                "sync": sync.timing()}

    return drive_live(s, out, sensing, robots, slots, last=lambda: sync.last, end_reason=end_reason, report=report,
                      view=view, closes=(view and view.close, stream and stream.close))
