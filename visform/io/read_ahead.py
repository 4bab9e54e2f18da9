"""Decoding ahead of the consumer: a source's frames read in a thread of their
own, so that decoding (OpenCV releases the GIL while it decodes) overlaps the
tracker's work on the frames before.

The items come out in the order the source yields them, the same objects
(``cv2.VideoCapture.read`` returns a fresh array every frame); an error the
source raises (a truncated file) is raised to the consumer after every item
decoded before it; a consumer that stops early (an interrupt, an error of its
own) stops the reader, which releases the source as its own iteration ends.

With ``reuse=True``, a source that can decode into a ring of reused arrays
(``decoded(ring)``: VideoFile) does so, with RING_SPARE more arrays than the
queue's depth (the one the consumer holds, the one being decoded): a frame
then stays valid until the consumer takes the next one, no later. This saves
the reader an allocation per frame, and with it a wait for the GIL (the
array is allocated under it, in the middle of the decoding call).

With ``low_priority=True`` the reader thread runs at a lower priority, its
niceness READER_NICE above the consumer's, and so do the decoding threads it
starts (FFmpeg's, created when the capture opens in the reader; Linux threads
inherit their creator's niceness). The consumer, the stage that must never wait for a
core, then runs whenever it can, and the decoder takes the rest of both cores.
At equal priority the decoder's threads (the reader and FFmpeg's three) took
part of the tracker's core, filled the queue, and then stopped while the
tracker ran alone on one core (a 2-core VM: 9-30 % of the run wanted one core,
6-15 % with the lower priority). Where threads have no niceness of their own
(not Linux) or it is refused, nothing changes.

The two threads meet only in C: the items go through a ``queue.SimpleQueue``
and the free places ahead are tokens in another, so a KeyboardInterrupt
landing in the consumer at any moment cannot leave a Python-level lock held
(``queue.Queue``'s mutex, taken by a ``with``, could stay held if the
interrupt came between taking it and entering the block, and the reader
would then wait on it for ever).
"""

from __future__ import annotations

import os
import queue
import sys
import threading
from typing import Iterable, Iterator, TypeVar

T = TypeVar("T")

DEPTH = 8       # items decoded ahead at most (8 frames of 1920x1080 BGR: 50 MB)
_POLL_S = 0.05  # how often a reader blocked on a full queue looks whether to stop
RING_SPARE = 2  # reused arrays beyond `depth`: the consumer's and the reader's
READER_NICE = 5  # niceness the reader adds to its own with low_priority (weight 1024 -> 335 against the consumer)


class _End:
    """The reader's last item: the source ended, or raised `error`."""

    def __init__(self, error: BaseException | None = None):
        self.error = error


def lower_own_priority(step: int) -> None:
    """Raise the calling thread's niceness by `step` (at most 19), where a
    thread has a niceness of its own (Linux); elsewhere, or if refused, nothing."""
    if not sys.platform.startswith("linux"):
        return
    tid = threading.get_native_id()
    try:
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + step))
    except OSError:
        pass


def read_ahead(source: Iterable[T], depth: int = DEPTH, reuse: bool = False,
               low_priority: bool = False) -> Iterator[T]:
    """Iterate `source` in a reader thread at most `depth` items ahead of the
    caller; `reuse`: frames decoded into reused arrays where the source can
    (each valid until the next is taken); `low_priority`: the reader, and the
    threads it starts, below the caller's priority (Linux)."""
    if depth < 1:
        raise ValueError(f"read_ahead: depth must be >= 1, got {depth!r}")
    decoded = getattr(source, "decoded", None)
    if reuse and decoded is not None:
        source = decoded(ring=depth + RING_SPARE)
    items: queue.SimpleQueue = queue.SimpleQueue()
    places: queue.SimpleQueue = queue.SimpleQueue()     # a token for each item the queue may still take
    for _ in range(depth):
        places.put(None)
    stop = threading.Event()

    def put(item) -> bool:
        while not stop.is_set():
            try:
                places.get(timeout=_POLL_S)
            except queue.Empty:
                continue
            items.put(item)
            return True
        return False

    def reader() -> None:
        if low_priority:
            lower_own_priority(READER_NICE)
        it = iter(source)
        try:
            for item in it:
                if not put(item):
                    return
            put(_End())
        except BaseException as exc:  # handed to the consumer, which raises it
            put(_End(exc))
        finally:
            close = getattr(it, "close", None)
            if close is not None:
                close()

    thread = threading.Thread(target=reader, name="read-ahead", daemon=True)
    try:
        thread.start()
        while True:
            item = items.get()
            places.put(None)
            if isinstance(item, _End):
                if item.error is not None:
                    raise item.error
                return
            yield item
    finally:
        stop.set()
        if thread.ident is not None:     # started (a reader not yet running sees `stop` first)
            thread.join()
