"""`visform live ssl://HOST:PORT --scenario S --link ...`: the closed loop on
a real rig with another program's vision (SSL-Vision, or `visform track
--publish ssl://...`): its detection packets (visform.io.ssl_vision) ->
SslSensing (the pose filters, on the world plane, m) -> the seed's
controller -> the voltage guard -> the robots over the wire protocol.

The same safety as the camera's live loop (visform.apps.live): nothing moves
until every robot has been seen; a robot unseen for longer than
``estimation.max_coast`` gets 0 V; voltages are clipped at ``controller.u_max``;
no accepted packet for NO_FRAME_S stops every robot and ends the run; at every
end the robots get zero voltages with the STOP flag three times. Robots are
found in the packets by id and team (``robots_yellow`` or ``robots_blue``:
the calibration's ``[teams]``, default yellow); x, y arrive in mm.

Outputs as `visform live` (log.csv with the timing columns: ``t_capture`` is
when the packet arrived; summary.json's ``live`` table, with the packets
dropped by reason in ``ssl``).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from visform.apps.live import close_all, drive_live, protocol_of
from visform.common.errors import InputError
from visform.formation.plan import SlotAssignment
from visform.io.robot_link import RobotLink, read_key
from visform.io.ssl_vision import SslReceiver
from visform.session.driver import RunResult, check_steps
from visform.session.resolver import resolve
from visform.sim.scenario import Scenario
from visform.sim.ssl_sensing import SslSensing

NO_PACKET_S = 0.5         # no accepted packet for this long: every robot stopped, the run ends
STARTUP_S = 5.0           # every robot must be seen within this long after listening starts


def max_speed(s: Scenario) -> float:
    """The fastest any robot of `s` can drive (m/s): both motors at u_max,
    seed eq. (6)'s steady state Kv (uR + uL); the receiver's jump gate."""
    return 2.0 * s.controller.u_max * max(r.model.Kv for r in s.robots)


def startup_check(sensing: SslSensing, link: RobotLink, ids, source: str, timeout: float = STARTUP_S) -> int:
    """Packets through the filters until one step has every robot (zero
    voltages are sent meanwhile); InputError naming the robots not seen
    within `timeout` s. Returns the packets it took."""
    end = time.monotonic() + timeout
    seen = np.zeros(len(ids), bool)
    zero = np.zeros((len(ids), 2))
    while time.monotonic() < end:
        m = sensing.measure(0.0)
        link.send(zero)
        seen = ~m.coasting
        if seen.all():
            return sensing.rx.packets
    dropped = {k: v for k, v in sensing.rx.dropped.items() if v}
    missing = ", ".join(str(i) for i, s in zip(ids, seen) if not s)
    raise InputError(f"{source}: robot(s) {missing} not seen in {sensing.rx.packets} packets within {timeout:g} s"
                     + (f" (dropped: {dropped})" if dropped else "")
                     + " (check the sender's address, the robots' ids and teams (--calibration [teams])); "
                       "nothing moved")


def run_live_ssl(s: Scenario, source: str, link: str, out: Path, *, calibration=None,
                 key_file: str | None = None) -> RunResult:
    """Run world-plane scenario `s`'s controller on the rig: detections from
    `source` (ssl://HOST:PORT), commands to `link` (authenticated with
    `key_file`, else the calibration's [link] key_file), for
    s.timing.duration s. The result's ``ended`` says why the run ended early
    (None: it ran its course)."""
    check_steps(s)
    if s.plane != "world":
        raise InputError(f"{s.name}: live {source}: SSL-Vision gives floor positions: the scenario must be "
                         "world-plane (plane = \"world\", formation in m)")
    cal = calibration if calibration is not None else s.calibration
    size = None
    if cal is not None:                # its camera is another program's: its lens is checked on its own frames
        from visform.calibrate.file import read_calibration

        cal = read_calibration(cal)
        size = cal.camera.image_size if cal.camera is not None and cal.camera.lens is not None else None
    rig = resolve(s, calibration=cal, size=size)     # the teams and the motor models
    s = rig.believed(s)
    ids = rig.ids
    rx = SslReceiver(source, ids, rig.teams, max_speed(s))
    robots = None
    try:
        sensing = SslSensing(rx, s.estimation, s.timing.control_dt)
        key_file = key_file or rig.key_file
        robots = RobotLink(link, ids, key=read_key(key_file) if key_file else None)
        startup_packets = startup_check(sensing, robots, ids, source)
    except BaseException:
        close_all(robots and robots.close, rx.close)
        raise

    def end_reason() -> str | None:
        if rx.silent_for() > NO_PACKET_S:
            return f"{source}: no packet for {NO_PACKET_S:g} s; every robot stopped"
        return None

    def report(t0: float) -> dict:
        return {"source": source, "link": link, "t0_monotonic": t0, "startup_packets": startup_packets,
                **protocol_of(robots), "packets_received": rx.packets}

    return drive_live(s, out, sensing, robots, SlotAssignment(s.formation), last=lambda: sensing.last,
                      end_reason=end_reason, report=report)
