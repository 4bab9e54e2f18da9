"""A small HTTP server on 127.0.0.1 for camera streams and live status:

- ``/stream.mjpg``: the newest frames as MJPEG (multipart/x-mixed-replace),
  readable by OpenCV/FFmpeg and browsers as an IP camera is;
- ``/frame.jpg``: the newest frame alone;
- ``/events``: server-sent events, one JSON object per status update;
- ``/status.json``: the newest status;
- any page given to the server (``pages={"/": html}``).

Frames are JPEG-encoded once by the publisher, never per client; a slow
client skips frames instead of queueing them.
"""

from __future__ import annotations

import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import cv2
import numpy as np

from visform.common.errors import InputError

BOUNDARY = "visformframe"


class Latest:
    """The newest value of something, with a version number to wait on."""

    def __init__(self):
        self._cond = threading.Condition()
        self.value: bytes | None = None
        self.version = 0
        self.closed = False

    def put(self, value: bytes) -> None:
        with self._cond:
            self.value, self.version = value, self.version + 1
            self._cond.notify_all()

    def wait_newer(self, version: int, timeout: float = 1.0) -> tuple[int, bytes | None]:
        """(version, value) once a value newer than `version` is there (or on
        timeout / close: the current ones)."""
        with self._cond:
            self._cond.wait_for(lambda: self.version > version or self.closed, timeout)
            return self.version, self.value

    def close(self) -> None:
        with self._cond:
            self.closed = True
            self._cond.notify_all()


class StreamServer:
    """Serves frames and status on ``http://127.0.0.1:PORT`` (port 0: any free
    port; `url` tells which) from a daemon thread until `close()`."""

    def __init__(self, port: int = 0, pages: dict[str, tuple[str, bytes]] | None = None,
                 jpeg_quality: int = 90, host: str = "127.0.0.1"):
        self.frames, self.status = Latest(), Latest()
        self.pages = dict(pages or {})
        self.jpeg_quality = int(jpeg_quality)
        self.clients = 0
        server = self
        handler = type("Handler", (_Handler,), {"server_ref": server})
        try:
            self._httpd = ThreadingHTTPServer((host, port), handler)
        except OSError as exc:
            raise InputError(f"port {port}: cannot serve on {host}: {exc.strerror or exc}") from None
        self._httpd.daemon_threads = True
        self.port = self._httpd.server_address[1]
        self._thread = threading.Thread(target=self._httpd.serve_forever, kwargs={"poll_interval": 0.1},
                                        name=f"http:{self.port}", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def publish_frame(self, frame: np.ndarray) -> None:
        """A BGR frame (H, W, 3) uint8, JPEG-encoded once for every client."""
        ok, buf = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        if ok:
            self.frames.put(buf.tobytes())

    def publish_status(self, status: dict) -> None:
        self.status.put(json.dumps(status, separators=(",", ":"), allow_nan=False).encode())

    def close(self) -> None:
        self.frames.close()
        self.status.close()
        self._httpd.shutdown()
        self._httpd.server_close()
        self._thread.join(timeout=2)


class _Handler(BaseHTTPRequestHandler):
    server_ref: StreamServer
    protocol_version = "HTTP/1.0"

    def log_message(self, format, *args):
        pass

    def do_GET(self):
        srv = self.server_ref
        path = self.path.split("?", 1)[0]
        try:
            if path == "/stream.mjpg":
                self._stream(srv.frames, multipart=True)
            elif path == "/events":
                self._stream(srv.status, multipart=False)
            elif path == "/frame.jpg":
                self._one(srv.frames, "image/jpeg")
            elif path == "/status.json":
                self._one(srv.status, "application/json")
            elif path in srv.pages:
                ctype, body = srv.pages[path]
                self._reply(200, ctype, body)
            else:
                self._reply(404, "text/plain", b"not found\n")
        except (BrokenPipeError, ConnectionResetError):
            pass                                   # the client went away

    def _reply(self, code: int, ctype: str, body: bytes) -> None:
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        self.wfile.write(body)

    def _one(self, latest: Latest, ctype: str) -> None:
        _, value = latest.wait_newer(0, timeout=2.0)
        if value is None:
            self._reply(503, "text/plain", b"nothing published yet\n")
        else:
            self._reply(200, ctype, value)

    def _stream(self, latest: Latest, multipart: bool) -> None:
        self.send_response(200)
        self.send_header("Cache-Control", "no-store")
        self.send_header("Content-Type", f"multipart/x-mixed-replace; boundary={BOUNDARY}" if multipart
                         else "text/event-stream")
        self.end_headers()
        srv = self.server_ref
        srv.clients += 1
        try:
            version = 0
            while not latest.closed:
                new, value = latest.wait_newer(version)
                if new == version or value is None:
                    continue
                version = new
                if multipart:
                    head = (f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\n"
                            f"Content-Length: {len(value)}\r\n\r\n").encode()
                    self.wfile.write(head + value + b"\r\n")
                else:
                    self.wfile.write(b"data: " + value + b"\n\n")
                self.wfile.flush()
        finally:
            srv.clients -= 1
