"""Several cameras over one floor, their frames matched by capture time.

:class:`FrameSync` (live cameras, visform.io.live_camera): each control step
takes the first new frame of any camera as the step's reference, then every
other camera's newest frame captured within half a period of it (waiting
for it at most until then); a camera with none is late for that step (None:
the robots only it sees coast). No new frame from any camera by half a
period after the step was due, or frames that came more than a period and a
half after the last step's (a period lost on the way: they are the next
step's): every camera is None for the step, so the filters coast over the
gap and their rates stay true (as one live camera does). A camera
with no frame for SILENT_S is reported silent (once, and again when its
frames come back); the loop ends only when every camera is (the caller's
NO_FRAME_S).

:func:`matched_frames` (recorded files, visform.io.sources): the files of
one recording, their clocks started together, stepped at the first file's
nominal period: each step takes from every file the frame whose own time
(the container's) lies within half a period of the step's, else None (a
frame missing there); a file that ends early is None from then on.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Iterator, Sequence

from visform.common.types import Frame
from visform.io.live_camera import Arrival, LiveCamera

SILENT_S = 0.5          # a camera without a frame for this long is reported silent


@dataclass
class CameraCounts:
    """What one camera gave the steps: frames taken, steps it was late for
    (no frame within half a period of the reference), frames it delivered
    too late to match (dropped), and its silent spells (start, end) in
    monotonic s (end None while it lasts)."""

    name: str
    taken: int = 0
    late: int = 0
    stale: int = 0
    silences: list[list[float | None]] = field(default_factory=list)

    def report(self, t0: float) -> dict:
        return {"source": self.name, "frames_taken": self.taken, "late_steps": self.late,
                "frames_too_late": self.stale,
                "silent": [[round(a - t0, 3), None if b is None else round(b - t0, 3)] for a, b in self.silences]}


class FrameSync:
    """The frames of `cameras` (one LiveCamera each, the rig's order), one
    tuple per control period `dt`; `say(line)` reports a camera falling
    silent and coming back. `last` is the step's reference arrival (None
    before any), for the loop's latency."""

    def __init__(self, cameras: Sequence[LiveCamera], dt: float, say: Callable[[str], None] = print,
                 silent_s: float = SILENT_S):
        self.cameras, self.dt, self.say, self.silent_s = list(cameras), dt, say, silent_s
        self.counts = [CameraCounts(c.name) for c in self.cameras]
        self.last: Arrival | None = None
        self.walls: tuple[float, ...] = ()        # the last step's frames' arrivals (monotonic s; nan: none)
        self.steps = self.coasted = 0            # steps; steps with no camera's frame
        self.spreads: list[float] = []           # per step with several frames: their arrivals' spread (s)
        self._cond = threading.Condition()
        self._expected = math.nan
        self._t0 = time.monotonic()
        for c in self.cameras:
            c.notify(self._arrived)

    def _arrived(self) -> None:
        with self._cond:
            self._cond.notify_all()

    def capture(self, t: float) -> tuple[Frame | None, ...]:  # noqa: ARG002 (paced by the frames)
        """One step's frames, one per camera (None: none in time for this step)."""
        now = time.monotonic()
        first = math.isnan(self._expected)
        deadline = now + 1.5 * self.dt if first else self._expected + 0.5 * self.dt
        with self._cond:
            self._cond.wait_for(lambda: any(c.peek() is not None for c in self.cameras) or self.ended,
                                max(0.0, deadline - now))
        new = [c.peek() for c in self.cameras]
        if all(a is None for a in new):                 # nothing this period: every camera coasts
            if first:
                self._expected = now
            return self._coast()
        ref = min(a.wall for a in new if a is not None)
        if not first and ref > self._expected + 0.5 * self.dt:
            # the newest frames came more than a period and a half after the last step's: a period's
            # frames were lost on the way; this step coasts, and the next takes these (rates stay true)
            return self._coast()
        until = ref + 0.5 * self.dt
        with self._cond:                                 # the others: captured within half a period of it
            self._cond.wait_for(lambda: all(self._settled(c, ref) for c in self.cameras) or self.ended,
                                max(0.0, until - time.monotonic()))
        frames: list[Frame | None] = []
        walls: list[float] = []
        for k, c in enumerate(self.cameras):
            a = c.peek()
            if a is not None and a.wall < ref - 0.5 * self.dt:      # delivered long before the others
                c.take()
                self.counts[k].stale += 1
                a = None
            if a is not None and a.wall <= until:
                a = c.take()
            else:
                a = None
            if a is None:
                self.counts[k].late += 1
                frames.append(None)
                walls.append(math.nan)
            else:
                self.counts[k].taken += 1
                frames.append(a.frame)
                walls.append(a.wall)
                if a.wall == ref:
                    self.last = a
        self.walls = tuple(walls)
        taken = [w for w in walls if not math.isnan(w)]
        if len(taken) > 1:
            self.spreads.append(max(taken) - min(taken))
        self._expected = ref + self.dt
        self._silences()
        self.steps += 1
        return tuple(frames)

    def _coast(self) -> tuple[None, ...]:
        """A step with no frame: every camera late, the schedule a period on."""
        self._expected += self.dt
        self._silences()
        self.steps += 1
        self.coasted += 1
        for n in self.counts:
            n.late += 1
        self.walls = (math.nan,) * len(self.cameras)
        return (None,) * len(self.cameras)

    def _settled(self, camera: LiveCamera, ref: float) -> bool:
        """Whether `camera` has a frame captured after half a period before `ref`."""
        a = camera.peek()
        return a is not None and a.wall >= ref - 0.5 * self.dt

    def _silences(self) -> None:
        """Report cameras falling silent and coming back."""
        now = time.monotonic()
        for c, n in zip(self.cameras, self.counts):
            quiet = c.silent_for(now) > self.silent_s
            open_spell = bool(n.silences) and n.silences[-1][1] is None
            if quiet and not open_spell:
                n.silences.append([now, None])
                self.say(f"camera {c.name}: no frame for {self.silent_s:g} s"
                         + (f" ({c.stop_reason})" if c.stop_reason else "") + "; the robots only it sees coast")
            elif not quiet and open_spell:
                n.silences[-1][1] = now
                self.say(f"camera {c.name}: frames again after {now - n.silences[-1][0]:.2f} s")

    def silent_for(self) -> float:
        """Seconds since the newest frame of any camera arrived."""
        return min(c.silent_for() for c in self.cameras)

    @property
    def ended(self) -> bool:
        """Every camera's source has ended."""
        return all(c.ended for c in self.cameras)

    def stop_reasons(self) -> list[str]:
        return [r for r in (c.stop_reason for c in self.cameras) if r]

    def report(self) -> list[dict]:
        """Per camera: its counts and silent spells (s after the synchroniser started)."""
        return [dict(n.report(self._t0), frames_received=c.received, frames_skipped=c.skipped)
                for c, n in zip(self.cameras, self.counts)]

    def timing(self) -> dict:
        """Steps, steps coasted (no camera's frame), and the spread of the
        matched frames' arrivals per step (ms: median, max)."""
        spread = sorted(self.spreads)
        return {"steps": self.steps, "coasted": self.coasted,
                "spread_ms": None if not spread else {"median": round(1000 * spread[len(spread) // 2], 3),
                                                      "max": round(1000 * spread[-1], 3)}}

    def close(self) -> None:
        for c in self.cameras:
            c.close()


@dataclass(frozen=True)
class Matched:
    """One step of several recorded files: its index, time (s) and one frame
    (or None) per file, with each frame's own index (-1 where None)."""

    index: int
    t: float
    frames: tuple[Frame | None, ...]
    indices: tuple[int, ...]


def matched_frames(sources: Sequence, counts: list[dict] | None = None) -> Iterator[Matched]:
    """The steps of several synchronised recordings (see the module's doc);
    each an iterable of ``(index, t, frame)`` whose frame stays valid until
    the next is taken (read-ahead rings). `counts` (one dict per source, if
    given) gets ``frames``, ``missing`` (steps without its frame), ``extra``
    (frames skipped: two in one step's window) and ``ended_at`` (the last
    step's time with its frame, when it ended before the others)."""
    dt = 1.0 / sources[0].fps
    its = [iter(s) for s in sources]
    pending: list[tuple[int, float, Frame] | None] = [next(it, None) for it in its]
    used = [False] * len(its)
    counts = counts if counts is not None else [{} for _ in sources]
    for c in counts:
        c.update(frames=0, missing=0, extra=0, ended_at=None)
    last_with = [None] * len(its)
    k = 0
    while True:
        t = k * dt
        for i, it in enumerate(its):
            if used[i]:                     # the frame of the step before is no longer needed
                pending[i], used[i] = next(it, None), False
            while pending[i] is not None and pending[i][1] < t - 0.5 * dt:   # before this step's window
                counts[i]["extra"] += 1
                pending[i] = next(it, None)
        if all(p is None for p in pending):
            break
        frames: list[Frame | None] = []
        indices: list[int] = []
        for i, p in enumerate(pending):
            if p is not None and p[1] <= t + 0.5 * dt:
                frames.append(p[2])
                indices.append(p[0])
                counts[i]["frames"] += 1
                used[i] = True
                last_with[i] = t
            else:
                frames.append(None)
                indices.append(-1)
                counts[i]["missing"] += 1
        yield Matched(k, t, tuple(frames), tuple(indices))
        k += 1
    end = max((t for t in last_with if t is not None), default=None)
    for c, t in zip(counts, last_with):
        c["ended_at"] = t if t is not None and t < end else None
