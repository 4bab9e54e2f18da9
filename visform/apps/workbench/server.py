"""The workbench's HTTP side: the page and its JSON routes on the live view's
server (visform.io.stream_server), on 127.0.0.1 only.

Routes (anything else 404; only GET and POST):

- ``GET /``: the page, with this server's token in it;
- ``GET /api/info``: the source (name, size, frame count, fps, robots);
- ``GET /api/state``: every click of every mode (a reopened page redraws them);
- ``GET /api/frame?i=N``: frame N as BMP (lossless, so the page shows the raw
  colours, and ~15x faster to encode than PNG: 7 against 100 ms at 1280x720);
- ``POST /api/change`` ``{"mode": M, "change": C}``: one edit of a mode's clicks,
  written at once in the format its command reads;
- ``POST /api/calibrate`` ``{"what": "colours" | "homography" | "lens" | "roi"}``: into
  ``OUT/calibration.toml``;
- ``POST /api/check`` ``{"frames": [i, ...]}``: track those frames with the
  calibration so far;
- ``POST /api/capture`` ``{}``: a live source's next frame, kept as a numbered frame.

Every POST carries the token (header ``X-Visform-Token``) and a JSON object
body; a request whose Host is not this server's address (DNS rebinding) or
whose Origin is another site's is refused. A bad request -- a wrong or missing
token, bad JSON, a number out of range, a string anywhere in it that names a
path (``/``, ``\\``, ``..``, a drive) -- gets 400 and a one-line message, and
no file changes. Files are written by the store and the actions, inside
``--out`` only.
"""

from __future__ import annotations

import hmac
import json
import re
import sys
import threading
import time
import traceback
from importlib import resources
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, unquote

import cv2

from visform.common.errors import InputError
from visform.io.stream_server import LOOPBACK, Answer, ApiRequest, StreamServer, new_token

TOKEN_HEADER = "x-visform-token"
GET_ROUTES = {"/", "/api/info", "/api/state", "/api/frame"}
POST_ROUTES = {"/api/change", "/api/calibrate", "/api/check", "/api/capture"}
MAX_CHECK_FRAMES = 300              # frames one check request may track
_DRIVE = re.compile(r"^[A-Za-z]:")


class BadRequest(Exception):
    """A request the workbench refuses with 400 and this one-line message."""


def names_a_path(text: str) -> bool:
    """Whether `text` could name a file anywhere: a separator, a parent or
    current folder, a drive, a home folder or a NUL byte."""
    return ("/" in text or "\\" in text or "\0" in text or text in (".", "..") or ".." in text
            or bool(_DRIVE.match(text)) or text.startswith("~"))


def check_no_paths(value: Any, where: str) -> None:
    """BadRequest naming the field of the first string in `value` (keys
    included) that names a path."""
    if isinstance(value, str):
        if names_a_path(value):
            raise BadRequest(f"{where}: {value[:60]!r} names a path; the workbench takes no file names "
                             "(it writes only its own files in --out)")
    elif isinstance(value, dict):
        for k, v in value.items():
            check_no_paths(k, f"{where}: key")
            check_no_paths(v, f"{where}.{k}")
    elif isinstance(value, list):
        for i, v in enumerate(value):
            check_no_paths(v, f"{where}[{i}]")


def _no_constant(name: str):
    raise BadRequest(f"bad JSON: {name} is not a number")


def parse_body(body: bytes) -> dict:
    """The JSON object of a POST body (no NaN or Infinity), else BadRequest."""
    try:
        data = json.loads(body.decode("utf-8"), parse_constant=_no_constant)
    except UnicodeDecodeError:
        raise BadRequest("bad JSON: the body is not UTF-8") from None
    except json.JSONDecodeError as exc:
        raise BadRequest(f"bad JSON: {exc.msg} at character {exc.pos}") from None
    if not isinstance(data, dict):
        raise BadRequest(f"bad JSON: expected an object, got {type(data).__name__}")
    check_no_paths(data, "body")
    return data


def frame_index(text: str | None, count: int | None) -> int:
    """The frame number of a query, within 0..count-1, else BadRequest."""
    if text is None:
        raise BadRequest("frame: give ?i=N")
    if not re.fullmatch(r"\d{1,9}", text):
        raise BadRequest(f"frame: i={text[:40]!r} is not a frame number")
    i = int(text)
    if count is None or not 0 <= i < count:
        raise BadRequest(f"frame: i={i} is outside the source's frames (0..{(count or 0) - 1})")
    return i


def _json(code: int, data: Any) -> Answer:
    return code, "application/json", json.dumps(data, separators=(",", ":"), allow_nan=False).encode()


def _text(code: int, message: str) -> Answer:
    return code, "text/plain; charset=utf-8", (message.replace("\n", " ") + "\n").encode()


def page_html(token: str) -> bytes:
    """The self-contained page, carrying `token` for the requests that change files."""
    html = resources.files("visform.apps.workbench").joinpath("page.html").read_text(encoding="utf-8")
    return html.replace("{{TOKEN}}", token).encode()


class Workbench:
    """The routes over a frame store, a click store and the actions; one
    request at a time (the store and the frame decoder are not shared)."""

    def __init__(self, frames, store, out: Path, markers: str | None = None, token: str | None = None,
                 note: str | None = None):
        self.frames, self.store = frames, store
        self.out, self.markers, self.note = Path(out), markers, note
        self.token = token or new_token()
        self.port: int | None = None            # set once served: the Host a request must name
        self._page = page_html(self.token)
        self._lock = threading.Lock()

    # -- the request's envelope -------------------------------------------------

    def _check_origin(self, req: ApiRequest) -> None:
        hosts = {f"127.0.0.1:{self.port}", f"localhost:{self.port}"}
        host = req.headers.get("host")
        if host is not None and host not in hosts:
            raise BadRequest(f"host {host[:60]!r}: the workbench answers only http://127.0.0.1:{self.port}")
        origin = req.headers.get("origin")
        if origin is not None and origin not in {f"http://{h}" for h in hosts}:
            raise BadRequest(f"origin {origin[:60]!r}: requests from other sites are refused")

    def _check_token(self, req: ApiRequest) -> None:
        given = req.headers.get(TOKEN_HEADER)
        if given is None:
            raise BadRequest(f"missing token: a request that changes files needs the {TOKEN_HEADER} header "
                             "the page got from the server")
        if not hmac.compare_digest(given.encode(), self.token.encode()):
            raise BadRequest("wrong token: reload the page from the URL the workbench printed")

    def __call__(self, req: ApiRequest) -> Answer:
        try:
            raw = unquote(req.path + "?" + req.query)
            if "\\" in raw or ".." in raw or "//" in req.path or "\0" in raw:
                raise BadRequest(f"{req.path[:60]!r}: a request naming a path is refused")
            if req.path not in GET_ROUTES | POST_ROUTES:
                return _text(404, f"{req.path[:60]}: not found")
            if (req.method == "GET") != (req.path in GET_ROUTES):
                return _text(405, f"{req.path}: use {'GET' if req.path in GET_ROUTES else 'POST'}")
            self._check_origin(req)
            query = parse_qs(req.query, keep_blank_values=True)
            check_no_paths(query, "query")
            if req.method == "POST":
                self._check_token(req)
                body = parse_body(req.body)
            with self._lock:
                if req.method == "GET":
                    return self._get(req.path, query)
                return self._post(req.path, body)
        except BadRequest as exc:
            return _text(400, str(exc))
        except InputError as exc:
            return _text(400, exc.as_flag())
        except Exception:  # an internal error: the traceback for the report, the page a line
            traceback.print_exc()
            return _text(500, "internal error; the workbench's terminal shows the traceback")

    # -- the routes ---------------------------------------------------------------

    def info(self) -> dict:
        f = self.frames
        return {"name": f.name, "width": int(f.size[0]), "height": int(f.size[1]),
                "count": None if f.count is None else int(f.count), "fps": float(f.fps),
                "live": bool(f.live),
                "robots": f.robots_json(),
                "out": str(self.out)}

    def _get(self, path: str, query: dict) -> Answer:
        if path == "/":
            return 200, "text/html; charset=utf-8", self._page
        if path == "/api/info":
            return _json(200, self.info())
        if path == "/api/state":
            return _json(200, self.store.state())
        i = frame_index(query.get("i", [None])[-1], self.frames.count)
        ok, bmp = cv2.imencode(".bmp", self.frames.frame(i))
        if not ok:
            raise RuntimeError(f"frame {i}: BMP encoding failed")
        return 200, "image/bmp", bmp.tobytes()

    def _post(self, path: str, body: dict) -> Answer:
        if path == "/api/change":
            _keys(body, {"mode", "change"}, "change")
            if not isinstance(body["mode"], str) or not isinstance(body["change"], dict):
                raise BadRequest("change: expected {\"mode\": name, \"change\": {...}}")
            return _json(200, self.store.apply(body["mode"], body["change"]))
        if path == "/api/calibrate":
            _keys(body, {"what"}, "calibrate")
            what = body["what"]
            if what not in ("colours", "homography", "lens", "roi"):
                raise BadRequest(f"calibrate: what={str(what)[:40]!r}: expected colours, homography, lens or roi")
            t0 = time.monotonic()
            from visform.apps.workbench import actions      # the calibrate and track code: on first use

            result = actions.calibrate(self.store, self.frames, what, markers=self.markers)
            return _json(200, {**result, "what": what, "seconds": round(time.monotonic() - t0, 3)})
        if path == "/api/check":
            _keys(body, {"frames"}, "check")
            indices = body["frames"]
            if not isinstance(indices, list) or not indices or len(indices) > MAX_CHECK_FRAMES:
                raise BadRequest(f"check: frames: expected a list of 1..{MAX_CHECK_FRAMES} frame numbers")
            for k in indices:
                if not isinstance(k, int) or isinstance(k, bool):
                    raise BadRequest(f"check: frames: {str(k)[:20]!r} is not a frame number")
                frame_index(str(k), self.frames.count)
            t0 = time.monotonic()
            from visform.apps.workbench import actions

            result = actions.check(self.frames, self._rig_args(), sorted(set(indices)), store=self.store)
            return _json(200, {**result, "seconds": round(time.monotonic() - t0, 3)})
        _keys(body, set(), "capture")
        index = self.frames.capture()
        return _json(200, {"index": int(index), "count": int(self.frames.count)})

    def _rig_args(self) -> dict:
        """What the check tracks with: the calibration in --out (a copy of
        --calibration until the page calibrates), the markers file; the
        region clicked comes from the store."""
        calibration = self.store.calibration
        return {"calibration": str(calibration) if calibration.is_file() else None, "markers": self.markers}


def _keys(body: dict, expected: set[str], where: str) -> None:
    unknown = sorted(set(body) - expected)
    missing = sorted(expected - set(body))
    if unknown:
        raise BadRequest(f"{where}: unknown key {unknown[0]!r} (expected {', '.join(sorted(expected)) or 'none'})")
    if missing:
        raise BadRequest(f"{where}: missing key {missing[0]!r}")


def serve(bench: Workbench, port: int = 0) -> StreamServer:
    """`bench` on http://127.0.0.1:PORT (0: any free port) from a daemon thread."""
    server = StreamServer(port, host=LOOPBACK, routes=set(), api=bench)    # every path is the workbench's
    bench.port = server.port
    return server


def open_workbench(source: str, out: str | Path, markers: str | None = None,
                   calibration: str | None = None) -> Workbench:
    """The frames of `source`, the clicks kept in `out` (picked up again when
    there) and the actions, ready to serve."""
    from visform.apps.workbench.frames import FrameStore
    from visform.apps.workbench.store import Store

    if calibration is not None and not Path(calibration).is_file():
        raise InputError(f"--calibration {calibration}: no such file")
    if markers is not None and not Path(markers).is_file():
        raise InputError(f"--markers {markers}: no such file")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    from visform.apps.workbench.actions import start_calibration

    frames = FrameStore.open(source, out, markers=markers)
    store = Store.of(frames, out)
    return Workbench(frames, store, out, markers=markers, note=start_calibration(out, calibration))


def workbench_command(args) -> int:
    """`visform workbench SOURCE [--markers FILE] [--calibration FILE] [--out DIR] [--port P]`:
    serves the page until Ctrl-C (or SIGTERM)."""
    bench = open_workbench(args.source, args.out, markers=args.markers, calibration=args.calibration)
    server = serve(bench, args.port)
    try:
        print(f"workbench: {server.url}/  (files in {bench.out}; Ctrl-C to stop)", flush=True)
        if bench.note:
            print(bench.note, flush=True)
        while True:
            time.sleep(0.5)
    finally:
        server.close()
        close = getattr(bench.frames, "close", None)
        if close is not None:
            close()
        sys.stdout.flush()
