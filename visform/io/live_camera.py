"""A live frame source for real-time loops: a reader thread drains a camera,
stream or video file (visform.io.sources) and keeps only the newest frame, so
a loop never works on a stale one and never falls behind.

``capture(t)`` (the FrameSource protocol) is called once a control period and
returns the newest frame not delivered yet, waiting for it at most until one
and a half periods after the previous frame arrived; no frame by then, or a
newer frame that arrived more than one and a half periods after the previous
one (frames lost on the way), returns None for one period, so the pose filter
coasts over the gap and its rates stay true. A video file replays in real time
at its own timestamps.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import Callable

from visform.common.errors import InputError
from visform.common.types import Frame
from visform.io.sources import STREAM_READ_TIMEOUT_S, Source


@dataclass(frozen=True)
class Arrival:
    index: int          # frame number in the source
    t_source: float     # the source's own time, s
    wall: float         # monotonic clock when the frame was read, s
    frame: Frame


class LiveCamera:
    """Newest-frame reader of a source (visform.io.sources); `replay` paces a
    file in real time. Counts frames received and skipped (replaced by a newer
    one before the loop took them)."""

    def __init__(self, source: Source, replay: bool = False, fps: float | None = None):
        """`fps`: the frame rate the loop expects (default: the source's own)."""
        self.on_frame: Callable[[], None] | None = None
        self.source, self.name, self.size = source, source.name, source.size
        self.fps = fps or source.fps
        self.dt = 1.0 / source.fps
        self.replay = replay
        self.received = self.skipped = 0      # frames read; frames replaced before delivery
        self.error: InputError | None = None
        self._cond = threading.Condition()
        self._newest: Arrival | None = None
        self._delivered = True
        self._ended = self._closing = False
        self.last: Arrival | None = None      # the frame `capture` returned last
        self._expected = math.nan             # when the next frame is due (monotonic s)
        self._thread = threading.Thread(target=self._read, name=f"camera {self.name}", daemon=True)
        self._thread.start()

    def notify(self, on_frame: Callable[[], None]) -> None:
        """Call `on_frame()` from the reader thread after each frame arrives
        (several cameras' synchroniser waits on it)."""
        self.on_frame = on_frame

    def _read(self) -> None:
        start = None
        try:
            for k, t, frame in self.source:
                if self._closing:
                    break
                if self.replay:                       # a file plays at its own pace
                    start = time.monotonic() - t if start is None else start
                    time.sleep(max(0.0, start + t - time.monotonic()))
                a = Arrival(k, t, time.monotonic(), frame)
                with self._cond:
                    self.received += 1
                    self.skipped += not self._delivered
                    self._newest, self._delivered = a, False
                    self._cond.notify_all()
                if self.on_frame is not None:
                    self.on_frame()
        except InputError as exc:
            self.error = exc
        finally:
            with self._cond:
                self._ended = True
                self._cond.notify_all()
            if self.on_frame is not None:
                self.on_frame()

    @property
    def ended(self) -> bool:
        """The source has no more frames (and the last one was delivered)."""
        with self._cond:
            return self._ended and self._delivered

    @property
    def stop_reason(self) -> str | None:
        return str(self.error) if self.error else getattr(self.source, "stop_reason", None)

    def newest(self, timeout: float) -> Arrival | None:
        """The newest frame, new or not, waiting up to `timeout` s for a first one."""
        with self._cond:
            self._cond.wait_for(lambda: self._newest is not None or self._ended, timeout)
            return self._newest

    def silent_for(self, now: float | None = None) -> float:
        """Seconds since the newest frame arrived (inf before the first)."""
        a = self._newest
        return math.inf if a is None else (time.monotonic() if now is None else now) - a.wall

    def take(self) -> Arrival | None:
        """The newest frame if not delivered yet (it is then delivered), else
        None, at once (a synchroniser of several cameras paces the loop)."""
        with self._cond:
            if self._delivered or self._newest is None:
                return None
            self._delivered = True
            self.last = self._newest
            return self.last

    def peek(self) -> Arrival | None:
        """The newest frame if not delivered yet (it stays so), else None."""
        with self._cond:
            return None if self._delivered else self._newest

    def capture(self, t: float) -> Frame | None:
        """The newest frame not delivered yet, or None (see the module's doc); paced by the
        frames' arrivals, not by the loop's clock `t`."""
        with self._cond:
            first = math.isnan(self._expected)
            now = time.monotonic()
            deadline = now + 1.5 * self.dt if first else self._expected + 0.5 * self.dt
            self._cond.wait_for(lambda: not self._delivered or self._ended, max(0.0, deadline - now))
            a = self._newest
            if self._delivered or a is None or (a.wall > deadline and not first):
                self._expected = (now if first else self._expected) + self.dt   # coast one period
                return None
            self._delivered = True
        self.last = a
        self._expected = a.wall + self.dt
        return a.frame

    def close(self) -> None:
        """Stop reading; waits for the read in progress (a stream's read times out
        within STREAM_READ_TIMEOUT_S), so no thread is left inside OpenCV."""
        self._closing = True
        stop = getattr(self.source, "stop", None)
        if stop is not None:
            stop()
        self._thread.join(timeout=STREAM_READ_TIMEOUT_S + 2.0)
