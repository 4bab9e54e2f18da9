"""The workbench's server without a browser: on 127.0.0.1 only, its routes,
the token, and every malformed request refused with 400 and no file changed.
Served in-process on a free port over `datasets/vss-dots` (a labelled-frames
dataset: its colours come from meta.json) and stopped by each test."""

from __future__ import annotations

import http.client
import json
import pathlib
import re
import socket
import threading
import time

import cv2
import numpy as np
import pytest
from workbench_client import malformed_requests, request, tree_digest

from visform.apps import cli
from visform.apps.workbench.server import names_a_path, open_workbench, serve
from visform.io.stream_server import StreamServer

DATASET = pathlib.Path(__file__).parent.parent / "datasets" / "vss-dots"


@pytest.fixture
def bench(tmp_path):
    wb = open_workbench(str(DATASET), tmp_path / "out")
    server = serve(wb, 0)
    yield wb, server, f"http://127.0.0.1:{server.port}"
    server.close()


def post(url: str, token: str, path: str, body: dict) -> tuple[int, str]:
    return request(url, "POST", path, json.dumps(body).encode(),
                   {"Content-Type": "application/json", "X-Visform-Token": token})


def test_it_listens_on_127_0_0_1_only(bench):
    wb, server, url = bench
    assert server.host == "127.0.0.1" and server.url == url
    assert server._httpd.socket.getsockname()[0] == "127.0.0.1"
    other = [a for a in {i[4][0] for i in socket.getaddrinfo(socket.gethostname(), None, socket.AF_INET)}
             if not a.startswith("127.")]
    for address in other:                       # another interface of this machine: nobody listens
        with pytest.raises(OSError):
            socket.create_connection((address, server.port), timeout=1).close()


def test_the_page_is_self_contained_and_carries_the_token(bench):
    wb, server, url = bench
    code, page = request(url, "GET", "/")
    assert code == 200 and page.startswith("<!doctype html>")
    assert f'content="{wb.token}"' in page and len(wb.token) >= 22
    # no external scripts, styles, fonts or images: no URL, no link, no import, no src
    assert not re.search(r"https?://|<link|@import|url\(|\bsrc\s*=|<iframe|<object", page), "external reference"
    other = open_workbench(str(DATASET), pathlib.Path(wb.out).parent / "other")
    assert other.token != wb.token


def test_info_frames_and_state(bench):
    wb, server, url = bench
    code, text = request(url, "GET", "/api/info")
    info = json.loads(text)
    assert code == 200 and (info["width"], info["height"], info["count"]) == (1280, 720, 30)
    assert [r["id"] for r in info["robots"]] == [1, 2, 3]
    host, port = url.split("//")[1].split(":")
    c = http.client.HTTPConnection(host, int(port), timeout=10)
    c.request("GET", "/api/frame?i=7")
    r = c.getresponse()
    bmp = r.read()
    c.close()
    assert r.status == 200 and r.getheader("Content-Type") == "image/bmp"
    shown = cv2.imdecode(np.frombuffer(bmp, np.uint8), cv2.IMREAD_COLOR)
    original = cv2.imread(str(DATASET / "frames" / "000007.png"), cv2.IMREAD_COLOR)
    assert np.array_equal(shown, original)          # lossless both ways: the page shows the raw colours
    code, text = request(url, "GET", "/api/state")
    state = json.loads(text)
    assert code == 200 and all(state[m] == [] for m in ("robots", "floor", "lines", "roi", "labels"))


def test_a_change_is_written_at_once_and_read_again(bench, tmp_path):
    wb, server, url = bench
    code, text = post(url, wb.token, "/api/change",
                      {"mode": "robots", "change": {"op": "add", "item": {"frame": 3, "robot": 2, "u": 640.25, "v": 300.5}}})
    assert code == 200, text
    assert json.loads(text)["robots"] == [{"frame": 3, "robot": 2, "u": 640.25, "v": 300.5}]
    clicks = (wb.out / "clicks.csv").read_text().splitlines()
    assert clicks[0] == "frame,robot,u,v" and [float(x) for x in clicks[1].split(",")] == [3, 2, 640.25, 300.5]
    again = open_workbench(str(DATASET), wb.out)                  # a new server on the same --out
    assert again.store.state()["robots"] == json.loads(text)["robots"]


def test_malformed_requests_get_400_and_change_no_file(bench):
    wb, server, url = bench
    code, text = post(url, wb.token, "/api/change",          # something on file first, to see it unchanged
                      {"mode": "floor", "change": {"op": "add", "item": {"x": 0.1, "y": 0.2, "u": 50.0, "v": 60.0}}})
    assert code == 200, text
    messages = malformed_requests(url, wb.token, wb.out, 30)
    assert any("token" in m for m in messages) and any("names a path" in m for m in messages)


@pytest.mark.parametrize("method, path, code", [
    ("GET", "/nope", 404), ("GET", "/stream.mjpg", 404), ("GET", "/events", 404), ("GET", "/status.json", 404),
    ("POST", "/api/state", 405), ("GET", "/api/change", 405), ("PUT", "/api/change", 405),
    ("DELETE", "/", 405), ("GET", "/static/../../etc/passwd", 400),
    ("GET", "//etc/passwd", 404)])     # http.server folds the leading // to /: no such route
def test_unknown_paths_and_methods(bench, method, path, code):
    wb, server, url = bench
    before = tree_digest(wb.out)
    headers = {"Content-Type": "application/json", "X-Visform-Token": wb.token}
    got, text = request(url, method, path, b"{}" if method in ("POST", "PUT") else b"", headers)
    assert got == code, (got, text)
    assert tree_digest(wb.out) == before


def test_a_post_needs_a_length_and_a_small_body(bench):
    wb, server, url = bench
    host, port = url.split("//")[1].split(":")
    with socket.create_connection((host, int(port)), timeout=5) as s:
        s.sendall(b"POST /api/change HTTP/1.0\r\nHost: 127.0.0.1\r\n\r\n")
        assert s.recv(64).startswith(b"HTTP/1.0 411")
    # refused from its Content-Length alone, before a byte of it is read (a client
    # still sending the body then meets a closed socket: so only the headers go)
    with socket.create_connection((host, int(port)), timeout=5) as s:
        s.sendall(b"POST /api/change HTTP/1.0\r\nHost: 127.0.0.1\r\nX-Visform-Token: " + wb.token.encode()
                  + b"\r\nContent-Length: %d\r\n\r\n" % (2 << 20))
        assert s.recv(64).startswith(b"HTTP/1.0 413")


@pytest.mark.parametrize("text, path", [("a/b", True), ("..", True), ("x..y", True), ("C:", True),
                                         ("c:\\x", True), ("~root", True), ("robots", False),
                                         ("colours", False), ("0.25", False), ("", False)])
def test_names_a_path(text, path):
    assert names_a_path(text) is path


def test_the_command_says_what_is_wrong_in_one_line(tmp_path, capsys):
    assert cli.main(["workbench", str(tmp_path / "missing.mp4"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "missing.mp4" in err
    assert cli.main(["workbench", str(DATASET), "--markers", str(tmp_path / "no.json"),
                     "--out", str(tmp_path / "o")]) == 2
    assert "no.json" in capsys.readouterr().err
    (tmp_path / "file").write_text("x")
    assert cli.main(["workbench", str(DATASET), "--out", str(tmp_path / "file")]) == 2
    assert "not a folder" in capsys.readouterr().err
    with socket.socket() as taken:                  # a port in use
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        assert cli.main(["workbench", str(DATASET), "--out", str(tmp_path / "o"),
                         "--port", str(taken.getsockname()[1])]) == 2
        assert "port" in capsys.readouterr().err


def test_a_live_stream_is_captured_on_request(tmp_path):
    """A stream URL (the live view's own MJPEG server, publishing numbered
    grey levels): no frames until Capture; each capture a numbered frame on
    disk, served back exactly; a capture without the token adds none."""
    camera = StreamServer(0)
    stop = threading.Event()

    def publish():                                      # bounded: at most 100 s
        k = 0
        while not stop.is_set() and k < 3000:
            camera.publish_frame(np.full((240, 320, 3), 40 + (k % 150), np.uint8))
            k += 1
            time.sleep(1 / 30)

    thread = threading.Thread(target=publish, daemon=True)
    thread.start()
    wb = server = None
    try:
        wb = open_workbench(f"{camera.url}/stream.mjpg", tmp_path / "out")
        server = serve(wb, 0)
        url = f"http://127.0.0.1:{server.port}"
        info = json.loads(request(url, "GET", "/api/info")[1])
        assert info["live"] is True and info["count"] is None
        assert request(url, "GET", "/api/frame?i=0")[0] == 400
        for k in range(2):
            code, text = post(url, wb.token, "/api/capture", {})
            assert code == 200 and json.loads(text) == {"index": k, "count": k + 1}
        before = tree_digest(wb.out)
        assert request(url, "POST", "/api/capture", b"{}", {"Content-Type": "application/json"})[0] == 400
        assert post(url, wb.token, "/api/capture", {"frame": 3})[0] == 400          # capture takes no keys
        assert tree_digest(wb.out) == before
        host, port = url.split("//")[1].split(":")
        c = http.client.HTTPConnection(host, int(port), timeout=10)
        c.request("GET", "/api/frame?i=1")
        shown = cv2.imdecode(np.frombuffer(c.getresponse().read(), np.uint8), cv2.IMREAD_COLOR)
        c.close()
        assert np.array_equal(shown, cv2.imread(str(wb.out / "frames" / "000001.png"), cv2.IMREAD_COLOR))
    finally:
        if server is not None:
            server.close()
        if wb is not None:
            wb.frames.close()
        stop.set()
        thread.join()
        camera.close()
