"""The live view served beyond 127.0.0.1 (``host=``): tried as a stranger
would, on 127.0.0.1 only. Without the token or with a wrong one, 403 on every
path; with it only the page, its events and the stream; only GET; a slow
client skips frames and never holds up the publisher. Every loop is bounded."""

from __future__ import annotations

import http.client
import socket
import threading
import time

import numpy as np
import pytest

from visform.apps.view import LiveView
from visform.io.stream_server import MAX_STREAMS, StreamServer

PATHS = ["/", "/events", "/stream.mjpg", "/status.json", "/frame.jpg", "/index.html", "/nope",
         "/../../etc/passwd", "/%2e%2e/%2e%2e/etc/passwd", "//etc/passwd", "/stream.mjpg/../status.json",
         "/..%2f..%2fetc%2fpasswd"]


@pytest.fixture
def view():
    v = LiveView(0, "demo", "live", "px", [1, 2], 12.0, host="127.0.0.1")
    stop = threading.Event()

    def feed():                                       # frames and status, 30 per second, bounded
        k = 0
        while not stop.is_set() and k < 3000:
            v.update(np.full((48, 64, 3), k % 256, np.uint8), k / 30, np.array([1.0, 2.0]), np.ones((2, 2)))
            k += 1
            time.sleep(1 / 30)

    thread = threading.Thread(target=feed, daemon=True)
    thread.start()
    yield v
    stop.set()
    thread.join()
    v.close()


def raw(port: int, request: bytes, limit: int = 4096) -> bytes:
    """The first bytes of the answer to a raw request (no client-side path cleaning)."""
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        s.sendall(request)
        data = b""
        while len(data) < limit:
            chunk = s.recv(limit)
            if not chunk or b"\r\n\r\n" in data + chunk:
                return data + chunk
            data += chunk
    return data


def status_of(port: int, path: str, method: str = "GET", headers: str = "") -> int:
    answer = raw(port, f"{method} {path} HTTP/1.0\r\nHost: x\r\n{headers}\r\n".encode())
    return int(answer.split(b" ", 2)[1])


def test_the_url_carries_a_random_token(view):
    other = LiveView(0, "demo", "live", "px", [1], 12.0, host="127.0.0.1")
    try:
        token = view.server.token
        assert view.url == f"http://127.0.0.1:{view.server.port}/?token={token}"
        assert len(token) >= 22 and other.server.token != token
    finally:
        other.close()
    local = LiveView(0, "demo", "live", "px", [1], 12.0)          # not asked: 127.0.0.1, no token
    try:
        assert local.server.token is None and "token" not in local.url
    finally:
        local.close()


@pytest.mark.parametrize("path", PATHS)
def test_a_stranger_gets_403_on_every_path(view, path):
    port = view.server.port
    assert status_of(port, path) == 403
    sep = "&" if "?" in path else "?"
    assert status_of(port, f"{path}{sep}token=wrong{view.server.token[5:]}") == 403
    assert status_of(port, path, headers=f"Cookie: {view.server.cookie}=not-it\r\n") == 403
    assert status_of(port, path, headers="Cookie: garbage;;==\r\n") == 403


@pytest.mark.parametrize("method", ["POST", "PUT", "DELETE", "HEAD", "OPTIONS", "PATCH", "TRACE"])
def test_only_get_is_served(view, method):
    port, token = view.server.port, view.server.token
    assert status_of(port, "/", method) == 405
    assert status_of(port, f"/?token={token}", method) == 405
    assert status_of(port, "/stream.mjpg", method, headers=f"Cookie: {view.server.cookie}={token}\r\n") == 405
    assert status_of(port, "/", "BREW") == 501                     # not a method at all


def test_with_the_token_only_the_page_its_events_and_the_stream(view):
    port, token, cookie = view.server.port, view.server.token, view.server.cookie
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    c.request("GET", f"/?token={token}")                          # the token once, in the URL ...
    r = c.getresponse()
    assert r.status == 303 and r.getheader("Location") == "/"
    set_cookie = r.getheader("Set-Cookie")
    assert set_cookie.startswith(f"{cookie}={token};") and "HttpOnly" in set_cookie and "SameSite=Strict" in set_cookie
    r.read()
    c.close()
    jar = f"Cookie: {cookie}={token}\r\n"                           # ... then the cookie
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    c.request("GET", "/", headers={"Cookie": f"{cookie}={token}"})
    r = c.getresponse()
    assert r.status == 200 and r.read().startswith(b"<!doctype html>")
    c.close()
    events = raw(port, f"GET /events HTTP/1.0\r\n{jar}\r\n".encode())
    assert events.startswith(b"HTTP/1.0 200") and b"text/event-stream" in events
    stream = raw(port, f"GET /stream.mjpg?token={token} HTTP/1.0\r\n\r\n".encode())  # a camera client: the URL
    assert stream.startswith(b"HTTP/1.0 200") and b"multipart/x-mixed-replace" in stream
    for path in PATHS[3:]:                                          # nothing else exists
        assert status_of(port, path, headers=jar) == 404, path


def test_a_slow_client_skips_frames_and_never_holds_up_the_publisher():
    server = StreamServer(0, host="127.0.0.1", token="t0ken")
    try:
        frame = np.random.default_rng(1).integers(0, 256, (240, 320, 3), np.uint8)   # ~60 kB as JPEG
        server.publish_frame(frame)
        slow = socket.create_connection(("127.0.0.1", server.port), timeout=5)
        slow.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        slow.sendall(b"GET /stream.mjpg?token=t0ken HTTP/1.0\r\n\r\n")
        got = b""
        for _ in range(5):                                          # it reads ~1 frame per second
            for k in range(30):
                server.publish_frame(frame)                         # the publisher never waits on it
            got += slow.recv(65536)
            time.sleep(0.2)
        slow.close()
        others = [socket.create_connection(("127.0.0.1", server.port), timeout=5) for _ in range(MAX_STREAMS + 1)]
        for s in others:
            s.sendall(b"GET /stream.mjpg?token=t0ken HTTP/1.0\r\n\r\n")
        answers = [s.recv(64) for s in others]
        for s in others:
            s.close()
        stats = server.stats()
    finally:
        server.close()
    assert got.startswith(b"HTTP/1.0 200")
    # 151 published; the kernel's socket buffers hold some (loopback autotunes them to MBs), the rest skipped
    assert stats["frames_dropped"] > 0
    assert sum(a.startswith(b"HTTP/1.0 503") for a in answers) >= 1  # beyond MAX_STREAMS: refused
