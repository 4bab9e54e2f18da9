"""A small HTTP server (127.0.0.1 unless asked) for camera streams and live status:

- ``/stream.mjpg``: the newest frames as MJPEG (multipart/x-mixed-replace),
  readable by OpenCV/FFmpeg and browsers as an IP camera is;
- ``/frame.jpg``: the newest frame alone;
- ``/events``: server-sent events, one JSON object per status update;
- ``/status.json``: the newest status (503 at once before the first);
- any page given to the server (``pages={"/": html}``).

Frames are JPEG-encoded once by the publisher, never per client; a slow
client skips frames instead of queueing them (``frames_dropped`` counts
them), at most MAX_STREAMS clients stream at once, and a client that takes
no data for CLIENT_TIMEOUT_S is dropped: the publisher never waits.

Served beyond 127.0.0.1 (``host=``, ``token=``): every request needs the
token, in the URL (``?token=...``; the page's then answers with a cookie and
a redirect to itself without it) or in that cookie, compared in constant
time; without it 403 on every path. Only GET is served (405), and only the
paths in ``routes`` exist (404).

An application (``api=``) answers every GET path that the server does not
(not in ``routes``, or none of the above), and POST (a body of at most
MAX_BODY bytes, with a Content-Length): it is called with an
:class:`ApiRequest` and returns ``(status, content type, body)``.
"""

from __future__ import annotations

import hmac
import ipaddress
import json
import secrets
import socket
import threading
from dataclasses import dataclass
from http.cookies import CookieError, SimpleCookie
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Callable
from urllib.parse import parse_qs

import cv2
import numpy as np

from visform.common.errors import InputError

BOUNDARY = "visformframe"
LOOPBACK = "127.0.0.1"
MAX_STREAMS = 8             # clients streaming at once; more get 503
CLIENT_TIMEOUT_S = 10.0     # a client that takes nothing for this long is dropped
MAX_BODY = 1 << 20          # bytes of a POST body an application takes


@dataclass(frozen=True)
class ApiRequest:
    """A request handed to an application: the method, the path and query
    as sent (undecoded), the headers and the body (b"" for GET)."""
    method: str
    path: str
    query: str
    headers: dict[str, str]
    body: bytes


Answer = tuple[int, str, bytes]     # status, content type, body


def new_token() -> str:
    """A random token for a server reachable beyond this machine (128 bits)."""
    return secrets.token_urlsafe(16)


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


def _unspecified(host: str) -> bool:
    """Whether `host` means every interface (empty, or the unspecified address)."""
    try:
        return not host or ipaddress.ip_address(host).is_unspecified
    except ValueError:                  # a host name
        return False


class StreamServer:
    """Serves frames and status on ``http://HOST:PORT`` (port 0: any free
    port; `url` tells which) from a daemon thread until `close()`. With a
    `token`, only requests that carry it and ask for one of `routes` (None:
    every path) are answered (see the module's docstring)."""

    def __init__(self, port: int = 0, pages: dict[str, tuple[str, bytes]] | None = None,
                 jpeg_quality: int = 90, host: str = LOOPBACK, token: str | None = None,
                 routes: set[str] | None = None, api: Callable[[ApiRequest], Answer] | None = None):
        self.frames, self.status = Latest(), Latest()
        self.api = api
        self.pages = dict(pages or {})
        self.jpeg_quality = int(jpeg_quality)
        self.host, self.token, self.routes = host, token, None if routes is None else set(routes)
        self.clients = 0
        self.frames_dropped = 0         # frames a slow client never got (it got a newer one)
        self.refused = 0                # requests answered 403/404/405/503
        self._lock = threading.Lock()
        server = self
        handler = type("Handler", (_Handler,), {"server_ref": server})
        try:
            self._httpd = ThreadingHTTPServer((host, port), handler)
        except OSError as exc:
            raise InputError(f"port {port}: cannot serve on {host}: {exc.strerror or exc}") from None
        self._httpd.daemon_threads = True
        self.port = self._httpd.server_address[1]
        self.cookie = f"visform_token_{self.port}"
        self._thread = threading.Thread(target=self._httpd.serve_forever, kwargs={"poll_interval": 0.1},
                                        name=f"http:{self.port}", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        host = socket.gethostname() if _unspecified(self.host) else self.host
        return f"http://{host}:{self.port}"

    def with_token(self, path: str) -> str:
        """The URL of `path`, with the token when there is one."""
        return self.url + path + ("" if self.token is None else f"?token={self.token}")

    def stats(self) -> dict:
        return {"host": self.host, "token": self.token is not None, "clients": self.clients,
                "frames_dropped": self.frames_dropped, "refused": self.refused}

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
    timeout = CLIENT_TIMEOUT_S          # socket timeout: a stalled client is dropped

    def log_message(self, format, *args):
        pass

    def _refuse(self, code: int, text: bytes) -> None:
        with self.server_ref._lock:
            self.server_ref.refused += 1
        self._reply(code, "text/plain", text)

    def _not_get(self):
        self._refuse(405, b"only GET\n" if self.server_ref.api is None else b"only GET and POST\n")

    def do_POST(self):
        if self.server_ref.api is None:
            self._not_get()
            return
        length = self.headers.get("Content-Length")
        path, _, query = self.path.partition("?")
        try:
            if not self._authorised(query)[0]:
                self._refuse(403, b"forbidden\n")
            elif length is None or not length.isdigit():
                self._refuse(411, b"a POST needs a Content-Length\n")
            elif int(length) > MAX_BODY:
                self._refuse(413, b"body too large\n")
            else:
                self._call_api("POST", path, query, self.rfile.read(int(length)))
        except (BrokenPipeError, ConnectionResetError, TimeoutError):
            pass

    def _call_api(self, method: str, path: str, query: str, body: bytes) -> None:
        request = ApiRequest(method, path, query, {k.lower(): v for k, v in self.headers.items()}, body)
        code, ctype, answer = self.server_ref.api(request)
        if code >= 400:
            with self.server_ref._lock:
                self.server_ref.refused += 1
        self._reply(code, ctype, answer)

    do_HEAD = do_PUT = do_DELETE = do_PATCH = do_OPTIONS = do_TRACE = do_CONNECT = _not_get

    def _authorised(self, query: str) -> tuple[bool, bool]:
        """(the request carries the token, it came in the URL)."""
        token = self.server_ref.token
        if token is None:
            return True, False
        given = parse_qs(query).get("token", [None])[-1]
        if given is not None:
            return hmac.compare_digest(given.encode(), token.encode()), True
        try:
            morsel = SimpleCookie(self.headers.get("Cookie", "")).get(self.server_ref.cookie)
        except CookieError:
            morsel = None
        return morsel is not None and hmac.compare_digest(morsel.value.encode(), token.encode()), False

    def do_GET(self):
        srv = self.server_ref
        path, _, query = self.path.partition("?")
        try:
            ok, in_url = self._authorised(query)
            if not ok:
                self._refuse(403, b"forbidden\n")
            elif srv.routes is not None and path not in srv.routes:
                if srv.api is None:
                    self._refuse(404, b"not found\n")
                else:
                    self._call_api("GET", path, query, b"")
            elif in_url and path in srv.pages:      # the token once in the URL, then a cookie
                self.send_response(303)
                self.send_header("Location", path)
                self.send_header("Set-Cookie", f"{srv.cookie}={srv.token}; Path=/; HttpOnly; SameSite=Strict")
                self.send_header("Content-Length", "0")
                self.end_headers()
            elif path == "/stream.mjpg":
                self._stream(srv.frames, multipart=True)
            elif path == "/events":
                self._stream(srv.status, multipart=False)
            elif path == "/frame.jpg":
                self._one(srv.frames, "image/jpeg")
            elif path == "/status.json":                # at once: nothing yet is an answer too
                self._one(srv.status, "application/json", wait=0.0)
            elif path in srv.pages:
                ctype, body = srv.pages[path]
                self._reply(200, ctype, body)
            elif srv.api is not None:
                self._call_api("GET", path, query, b"")
            else:
                self._refuse(404, b"not found\n")
        except (BrokenPipeError, ConnectionResetError, TimeoutError):
            pass                                   # the client went away, or stopped reading

    def _reply(self, code: int, ctype: str, body: bytes) -> None:
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        self.wfile.write(body)

    def _one(self, latest: Latest, ctype: str, wait: float = 2.0) -> None:
        _, value = latest.wait_newer(0, timeout=wait) if wait > 0 else (latest.version, latest.value)
        if value is None:
            self._reply(503, "text/plain", b"nothing published yet\n")
        else:
            self._reply(200, ctype, value)

    def _stream(self, latest: Latest, multipart: bool) -> None:
        srv = self.server_ref
        with srv._lock:
            full = srv.clients >= MAX_STREAMS
            if not full:
                srv.clients += 1
        if full:
            self._refuse(503, b"too many clients\n")
            return
        try:
            self._send_stream(latest, multipart)
        finally:
            with srv._lock:
                srv.clients -= 1

    def _send_stream(self, latest: Latest, multipart: bool) -> None:
        self.send_response(200)
        self.send_header("Cache-Control", "no-store")
        self.send_header("Content-Type", f"multipart/x-mixed-replace; boundary={BOUNDARY}" if multipart
                         else "text/event-stream")
        self.end_headers()
        srv = self.server_ref
        version = None
        while not latest.closed:
            new, value = latest.wait_newer(version or 0)
            if new == (version or 0) or value is None:
                continue
            if multipart and version is not None and new > version + 1:
                with srv._lock:
                    srv.frames_dropped += new - version - 1
            version = new
            if multipart:
                head = (f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\n"
                        f"Content-Length: {len(value)}\r\n\r\n").encode()
                self.wfile.write(head + value + b"\r\n")
            else:
                self.wfile.write(b"data: " + value + b"\n\n")
            self.wfile.flush()
