"""Decoding in a process of its own: a video file's frames decoded by a child
process, on its own core and under its own GIL, straight into a ring of
frames in shared memory, handed to the consumer in order.

In one process a reader thread (visform.io.read_ahead) overlaps decoding with
the consumer's work only in part: between frames the decoder needs the GIL,
and waits for it while the consumer runs Python. A child process shares
nothing with the consumer but the memory the frames are written into.

The child is forked (a spawned interpreter would spend longer importing
NumPy and OpenCV than decoding a short recording takes) while no Python
thread but idle ones runs, and inherits the ring: anonymous shared memory,
so nothing is left behind whatever ends the run. Two pipes connect them.
Down one the consumer sends a byte for each place of the ring the child may
write (all of them at first, then the place of the frame it held whenever
it takes the next); up the other the child sends a record (index, t) for
each frame it wrote, place k % places for frame k. A frame thus stays valid
until the consumer takes the next one, no later. The last record is an end
mark with the error that ended decoding, if any (a truncated file's
InputError): the consumer raises it after every frame decoded before it, as
read_ahead does. A child that dies is an InputError naming its exit code.

The child ignores SIGINT (Ctrl-C reaches the whole process group), dies of
SIGTERM, and ends when its pipe closes: when the consumer stops, is
interrupted or dies.
"""

from __future__ import annotations

import mmap
import os
import signal
import struct
import threading
import time
from typing import Iterator

import numpy as np

from visform.common.errors import InputError
from visform.io.sources import Item, VideoFile

DEPTH = 6                           # frames decoded ahead at most (7 places of 1280x720 BGR: 19 MB)
_RECORD = struct.Struct("<qdI")     # frame index (-1: the end), t s, bytes of the error text that follows
_IDLE_THREADS = ("tqdm_monitor",)   # daemons that sleep, and lock nothing the child takes
_OPEN: set[int] = set()             # the consumers' ends of the open decoders' pipes (a forked child closes them)


def _frames(buf, places: int, size: tuple[int, int]) -> np.ndarray:
    """`buf` as the ring's (places, H, W, 3) uint8 frames."""
    w, h = size
    return np.frombuffer(buf, np.uint8).reshape(places, h, w, 3)


def _read_exactly(fd: int, n: int) -> bytes:
    """`n` bytes from `fd`, fewer only at its end."""
    data = b""
    while len(data) < n:
        chunk = os.read(fd, n - len(data))
        if not chunk:
            break
        data += chunk
    return data


def can_fork() -> bool:
    """Whether this process can fork a decoder: fork exists, and no other
    Python thread runs (one could hold a lock the child would inherit held)
    but idle ones (tqdm's monitor)."""
    me = threading.current_thread()
    return hasattr(os, "fork") and all(t is me or t.name in _IDLE_THREADS for t in threading.enumerate())


class ProcessDecoder:
    """Iterate a video file's frames ``(index, t, frame)`` decoded by a child
    process at most `depth` frames ahead; each frame is a view of shared
    memory, valid until the next is taken. The child starts at construction;
    :meth:`close` (also at the end of the iteration) stops it."""

    def __init__(self, video: VideoFile, depth: int = DEPTH):
        if depth < 1:
            raise ValueError(f"ProcessDecoder: depth must be >= 1, got {depth!r}")
        if not can_fork():
            raise RuntimeError("ProcessDecoder: needs fork, and no other thread running but idle ones")
        w, h = video.size
        self.video, self.places = video, depth + 1
        self.exitcode: int | None = None        # the child's, once it has ended and been reaped
        self._ring = _frames(mmap.mmap(-1, self.places * h * w * 3), self.places, video.size)   # shared
        tokens_r, self._tokens = os.pipe()
        self._records, records_w = os.pipe()
        _OPEN.update((self._tokens, self._records))
        others = tuple(_OPEN)
        blocked = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})   # none before the child ignores it
        try:
            self.pid = os.fork()
            if self.pid == 0:
                _child(video, self._ring, tokens_r, records_w, others)   # never returns
        except OSError as exc:
            self.pid = None
            self.close()
            raise InputError(f"cannot start the decoding process: {exc}") from None
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, blocked)
            os.close(tokens_r)
            os.close(records_w)
        os.write(self._tokens, bytes(self.places))     # every place may be written
        self._iterating = False

    def __iter__(self) -> Iterator[Item]:
        if self._iterating:
            raise RuntimeError("ProcessDecoder: iterated once only")
        self._iterating = True
        return self._items()

    def _items(self) -> Iterator[Item]:
        k = 0
        try:
            while True:
                if k > 0:
                    self._free_place()
                record = _read_exactly(self._records, _RECORD.size)
                if len(record) < _RECORD.size:
                    self.close()
                    raise InputError(f"{self.video.path}: the decoding process ended (exit code "
                                     f"{self.exitcode}) after {k} frames")
                index, t, text = _RECORD.unpack(record)
                if index < 0:
                    if text:
                        raise InputError(_read_exactly(self._records, text).decode("utf-8", "replace"))
                    return
                yield index, t, self._ring[k % self.places]
                k += 1
        finally:
            self.close()

    def _free_place(self) -> None:
        """Let the child write the place of the frame the consumer held."""
        try:
            os.write(self._tokens, b"\0")
        except BrokenPipeError:         # the child has ended: its records say how
            pass

    def close(self) -> None:
        """Stop the child (if running) and release the shared memory."""
        for name in ("_tokens", "_records"):
            fd = getattr(self, name, None)
            if fd is not None:
                os.close(fd)            # the child's next read or write ends it
                _OPEN.discard(fd)
                setattr(self, name, None)
        pid, self.pid = getattr(self, "pid", None), None
        if pid:
            self.exitcode = _reap(pid)


def _reap(pid: int, patience_s: float = 5.0) -> int:
    """The exit code of child `pid` (-N: killed by signal N), once it has
    ended; killed if it has not within `patience_s`."""
    deadline = time.monotonic() + patience_s
    while True:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            return os.waitstatus_to_exitcode(status)
        if time.monotonic() > deadline:
            os.kill(pid, signal.SIGKILL)
            return os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1])
        time.sleep(0.001)


def _child(video: VideoFile, ring: np.ndarray, tokens: int, records: int, others: tuple[int, ...]) -> None:
    """The forked child: ignore Ctrl-C, close the other decoders' pipe ends it
    inherited, decode, and leave at once (no exit handler or buffer of the
    parent's runs twice)."""
    code = 1
    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)      # Ctrl-C is the consumer's to handle
        signal.signal(signal.SIGTERM, signal.SIG_DFL)     # not the consumer's handler, inherited
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
        for fd in others:
            os.close(fd)
        decode(video, ring, tokens, records)
        code = 0
    finally:
        os._exit(code)


def decode(video: VideoFile, ring: np.ndarray, tokens: int, records: int) -> None:
    """Decode `video` into the frames of `ring` in turn, a frame for each byte
    read from `tokens`, a record for each written to `records`."""
    error = ""
    try:
        decoded = video.decoded(into=list(ring))
        try:
            while os.read(tokens, 1):
                try:
                    index, t, _ = next(decoded)
                except StopIteration:
                    break
                os.write(records, _RECORD.pack(index, t, 0))
            else:
                return                  # the consumer stopped
        finally:
            decoded.close()
    except BrokenPipeError:             # the consumer stopped
        return
    except Exception as exc:  # noqa: BLE001  handed to the consumer, which raises it
        error = str(exc) if isinstance(exc, InputError) else f"{video.path}: {type(exc).__name__}: {exc}"
    text = error.encode("utf-8")
    try:
        os.write(records, _RECORD.pack(-1, 0.0, len(text)) + text)
    except BrokenPipeError:
        pass


def cores() -> int:
    """CPUs this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def use_process(source, decoder: str) -> bool:
    """Whether `decoder` ("auto", "process" or "thread") decodes `source` in
    a process of its own; "auto" does so for a video file on two or more
    cores where a decoder can be forked."""
    if decoder == "process":
        if not isinstance(source, VideoFile):
            raise InputError(f"--decoder process: {source.name or 'this source'} is not a video file")
        if not can_fork():
            raise InputError("--decoder process: this system cannot fork a decoding process here")
        return True
    return decoder == "auto" and isinstance(source, VideoFile) and can_fork() and cores() >= 2
