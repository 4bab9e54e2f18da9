"""World-plane sensing from another program's vision: SSL-Vision packets
(visform.io.ssl_vision) -> the pose filters -> speed and turn rate.

The loop keeps the control period on the wall clock, whatever the sender's
rate: step k is due at T0 + k dt and takes the first packet accepted from half
a period before that to half a period after (at once if it came earlier in
the window, so a packet in step with the loop goes straight to the
controller); a step with none coasts the filters. The filters' steps thus
stay one control period apart (their rates true) for a sender slower or
faster than the loop; a loop late by more than two periods starts its
schedule again from now. A sender at the control rate (its packets' mean
spacing within LOCK of dt) pulls the schedule toward its packets' arrivals
(a fifth of the offset a step), so they come mid-window, not at its edges. Poses arrive in mm and leave in m;
robots not in a packet since the last step are coasted, and after
``estimation.max_coast`` s unseen they are stale (the voltage guard gives them
0 V). The receiver drops and counts what it cannot trust (undecodable, stale
frame numbers, NaN, jumps) before the filters see it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from visform.common.types import Voltages
from visform.estimation.spec import EstimationSpec
from visform.io.ssl_vision import SslReceiver
from visform.sim.sensing import Measurement

LOCK = 0.1     # a sender whose packets come within 10 % of the control period sets the steps' phase


@dataclass(frozen=True)
class PacketArrival:
    """The packet a step measured: the receiver's count of accepted packets and
    when the newest of them arrived (monotonic s)."""

    seq: int
    wall: float


class SslSensing:
    """Measurement for world-plane runs from `receiver`'s packets, every `dt`
    s, through the pose filters of `estimation`."""

    def __init__(self, receiver: SslReceiver, estimation: EstimationSpec, dt: float):
        self.rx, self.dt = receiver, dt
        self.filter = estimation.pose_filter(receiver.n, dt)
        self.max_coast = estimation.max_coast
        self.coasted = 0
        self.last: PacketArrival | None = None      # the packet the last measured step took
        self._seq = 0
        self._since = -math.inf
        self._due = math.nan            # when the next step is due (monotonic s)
        self._unseen = (np.full((receiver.n, 3), np.nan), np.zeros(receiver.n, bool))

    def measure(self, t: float) -> Measurement:  # noqa: ARG002 (paced by the wall clock, see the module)
        now = time.monotonic()
        if math.isnan(self._due) or now - self._due > 2.0 * self.dt:      # the first step, or far behind
            self._due, close = now, now + 1.5 * self.dt
        else:
            opens, close = self._due - 0.5 * self.dt, self._due + 0.5 * self.dt
            if now < opens:
                time.sleep(opens - now)
        seq = self.rx.wait(self._seq, close - time.monotonic())
        self._due += self.dt
        if seq > self._seq:
            self._seq = seq
            z, seen, newest = self.rx.poses(self._since)
            self._since = newest
            self.last = PacketArrival(seq, newest)
            due = self._due - self.dt           # this step's time
            if abs(self.rx.period - self.dt) <= LOCK * self.dt and abs(newest - due) <= 0.5 * self.dt:
                self._due += 0.2 * (newest - due)
        else:
            z, seen = self._unseen
            self.coasted += 1
        return self.measured(z, seen)

    def measured(self, z: np.ndarray, seen: np.ndarray) -> Measurement:
        """The filters' step on poses `z` (n, 3) m, rad, where `seen` (n,)."""
        f = self.filter.update(z, seen)
        c, s = np.cos(f.pose[:, 2]), np.sin(f.pose[:, 2])
        speed = f.rates[:, 0] * c + f.rates[:, 1] * s
        return Measurement(f.pose, speed, f.rates[:, 2], coasting=f.coasting, stale=f.age > self.max_coast)

    def applied(self, voltages: Voltages) -> None:
        """The filters need no model of the applied voltages."""

    def close(self) -> dict:
        self.rx.close()
        return {"ssl": {**self.rx.report(), "coasted_steps": self.coasted}}
