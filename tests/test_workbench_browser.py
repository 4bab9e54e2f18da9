"""The workbench end to end in headless Chromium, driven as a user would: mouse
moves, clicks and keys through the DevTools protocol, on a 1280x720 viewport.

The rig: `datasets/specs/vss-dots.toml` (touching team/ID dots on a robot-soccer
field, opponents, ball, a hand) seen through the wide-lens scenario's lens
(k1 = -0.3, k2 = 0.1), rendered by `visform dataset make`. The workbench is given
its frames as an image folder and a markers file, as a lab would have them.

The test's user knows where the floor points, the floor-straight lines and the
robots' marks are in the frame: it takes the true camera's image of them
(the dataset's lens and homography, the poses' mark centres) and adds 0.15 px
of seeded click noise. It zooms to the pixel before each precise click (the
`z` key), as a user does. Everything the workbench, the calibration and the
tracker compute comes from the frames and those clicks only.

Shown: lines, floor points and robot clicks made on the page give a
calibration file; `visform track --calibration` with it finds every visible
robot (recall >= 99.5 %) with world positions within 2 mm of the truth;
labels made on the page for 10 frames (two clicks, or a drag) are within 0.5 px of the rendered truth
and `visform eval` scores the tracker on them within 0.5 px; a reopened page
(a restarted server too) shows every click again; malformed requests get 400
and change no file. A screenshot of each mode is written (to
$VISFORM_WORKBENCH_SHOTS as well when set: the README's images)."""

from __future__ import annotations

import csv
import http.client
import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest
from browser import Browser, chromium
from workbench_client import malformed_requests

from visform.apps import cli
from visform.camera import homography as hg
from visform.camera.lens import distort_points
from visform.common.specs import MarkerGeometry
from visform.common.tables import Table

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(chromium() is None and not os.environ.get("CI"),
                                 reason="chromium not installed (.ci/run installs it)")]

ROOT = pathlib.Path(__file__).parent.parent
SPEC = ROOT / "datasets" / "specs" / "vss-dots.toml"
LENS = 'distortion = [-0.3, 0.1, 0.0, 0.0, 0.0]   # the wide-lens scenario\'s lens\nlens_model = "standard"\n'
FRAMES = 40
LABELLED = list(range(0, FRAMES, 4))             # 10 frames labelled on the page
ROBOT_CLICK_FRAMES = [0, 13, 26, 39]
CLICK_NOISE_PX = 0.15
VIEW = (1280, 720)
KEYS = {"Enter": ("Enter", 13, "\r"), "ArrowRight": ("ArrowRight", 39, ""), "ArrowLeft": ("ArrowLeft", 37, ""),
        "Home": ("Home", 36, ""), "Escape": ("Escape", 27, ""), "Delete": ("Delete", 46, "")}


# -- the rendered rig and the user's eye ---------------------------------------------------------

@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    root = tmp_path_factory.mktemp("wb")
    text = SPEC.read_text().replace('name = "vss-dots"', 'name = "wide-lens-dots"')
    text = text.replace("[camera]\n", "[camera]\n" + LENS, 1)
    (root / "spec.toml").write_text(text)
    assert cli.main(["dataset", "make", str(root / "spec.toml"), "--out", str(root / "rig"),
                     "--frames", str(FRAMES)]) == 0
    meta = json.loads((root / "rig" / "meta.json").read_text())
    assert meta["distortion"][0] == -0.3
    (root / "markers.json").write_text(json.dumps({"marker": meta["marker"], "robots": meta["robots"]}))
    with open(root / "rig" / "labels.csv") as fh:
        truth = [{k: float(v) for k, v in row.items()} for row in csv.DictReader(fh)]
    return root, meta, truth


class Eye:
    """Where the true camera shows a floor point: the dataset's homography to
    ideal pixels, then its lens to raw pixels."""

    def __init__(self, meta: dict):
        self.H = np.array(meta["homography"], float)
        self.K = np.array(meta["camera_matrix"], float)
        self.D = np.array(meta["distortion"], float)
        self.model = meta["lens_model"]
        self.marker = MarkerGeometry.from_table(Table(meta["marker"], "meta.json: marker"))
        self.size = (meta["width"], meta["height"])

    def raw(self, world) -> np.ndarray:
        return distort_points(self.K, self.D, self.model, hg.project(self.H, np.asarray(world, float)))

    def inside(self, uv, margin: float = 12.0) -> np.ndarray:
        uv = np.asarray(uv)
        return ((uv[:, 0] > margin) & (uv[:, 1] > margin) & (uv[:, 0] < self.size[0] - 1 - margin)
                & (uv[:, 1] < self.size[1] - 1 - margin))

    def marks(self, x: float, y: float, theta: float) -> tuple[np.ndarray, np.ndarray]:
        """Raw image of the back and the front mark's centre of a robot at (x, y, theta)."""
        axis = theta - np.radians(self.marker.heading_offset)
        d = np.array([np.cos(axis), np.sin(axis)])
        front, back = (np.array([x, y]) + mk.offset * d for mk in self.marker.marks)
        b, f = self.raw([back, front])
        return b, f


# -- driving the page ----------------------------------------------------------------------------

class User:
    """Mouse and keys on the page, as CDP input events."""

    def __init__(self, browser: Browser, rng: np.random.Generator):
        self.b, self.rng = browser, rng
        self.changes = 0

    def js(self, expr: str):
        return self.b.evaluate(expr)

    # the page gets whole CSS pixels (clientX, clientY), as from a real mouse
    def move(self, x: float, y: float) -> None:
        self.b.page("Input.dispatchMouseEvent", type="mouseMoved", x=round(x), y=round(y))

    def click_at(self, x: float, y: float) -> None:
        for kind in ("mousePressed", "mouseReleased"):
            self.b.page("Input.dispatchMouseEvent", type=kind, x=round(x), y=round(y), button="left", clickCount=1)

    def key(self, name: str, shift: bool = False) -> None:
        key, code, text = KEYS[name] if name in KEYS else (name, ord(name.upper()), name)
        params = dict(key=key, code=key if len(key) > 1 else f"Key{key.upper()}" if key.isalpha() else f"Digit{key}",
                      windowsVirtualKeyCode=code, modifiers=8 if shift else 0)
        self.b.page("Input.dispatchKeyEvent", type="keyDown", text=text, **params)
        self.b.page("Input.dispatchKeyEvent", type="keyUp", **params)

    def type(self, text: str) -> None:
        self.b.page("Input.insertText", text=text)

    def canvas_origin(self) -> tuple[float, float]:
        return tuple(self.js("(() => { const r = document.getElementById('cv').getBoundingClientRect();"
                             " return [r.left, r.top]; })()"))

    def screen_of(self, u: float, v: float) -> tuple[float, float]:
        x, y = self.js(f"wb.toScreen({u}, {v})")
        ox, oy = self.canvas_origin()
        return ox + x, oy + y

    def click_button(self, element: str) -> None:
        x, y = self.js(f"(() => {{ const r = document.getElementById('{element}').getBoundingClientRect();"
                       " return [r.left + r.width / 2, r.top + r.height / 2]; })()")
        self.click_at(x, y)

    def wait(self, expr: str, timeout: float = 30.0) -> None:
        """Until `expr` holds; an error the page shows ends the wait at once."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.js(expr):
                return
            bad = self.js("document.getElementById('msg').className === 'bad' && "
                          "document.getElementById('msg').textContent")
            if bad and not self.js(expr):
                raise AssertionError(f"the page says: {bad} (waiting for {expr})")
            time.sleep(0.02)
        raise AssertionError(f"timed out waiting for {expr}: " + str(self.js(
            "[document.activeElement.id, document.getElementById('frameno').value, wb.S.want, wb.S.seq, wb.S.frame]")))

    def wait_changes(self, n: int) -> None:
        self.changes += n
        self.wait(f"Number(document.body.dataset.changes || 0) >= {self.changes} && document.body.dataset.busy === '0'")

    def click_image(self, u: float, v: float, precise: bool = True, noise: float = CLICK_NOISE_PX) -> None:
        """Click the frame's pixel position (u, v), zoomed to the pixel first
        when `precise` (cursor there, z, click, z)."""
        u, v = (u, v) + self.rng.normal(0.0, noise, 2)
        self.move(*self.screen_of(u, v))
        if precise:
            self.key("z")
            self.click_at(*self.screen_of(u, v))
            self.key("z")
        else:
            self.click_at(*self.screen_of(u, v))

    def drag_image(self, back, front) -> None:
        """Zoomed to the pixel between them, a drag from `back` to `front`."""
        back = np.asarray(back) + self.rng.normal(0.0, CLICK_NOISE_PX, 2)
        front = np.asarray(front) + self.rng.normal(0.0, CLICK_NOISE_PX, 2)
        self.move(*self.screen_of(*(back + front) / 2))
        self.key("z")
        x0, y0 = self.screen_of(*back)
        x1, y1 = self.screen_of(*front)
        self.move(x0, y0)
        self.b.page("Input.dispatchMouseEvent", type="mousePressed", x=round(x0), y=round(y0), button="left",
                    clickCount=1)
        for t in np.linspace(0.2, 1.0, 5):
            self.b.page("Input.dispatchMouseEvent", type="mouseMoved", x=round(x0 + t * (x1 - x0)),
                        y=round(y0 + t * (y1 - y0)), button="left", buttons=1)
        self.b.page("Input.dispatchMouseEvent", type="mouseReleased", x=round(x1), y=round(y1), button="left",
                    clickCount=1)
        self.key("z")

    def zoom_on(self, u: float, v: float, steps: int) -> None:
        """The mouse wheel turned `steps` notches towards (u, v) (1.25x each)."""
        x, y = self.screen_of(u, v)
        self.move(x, y)
        for _ in range(steps):
            self.b.page("Input.dispatchMouseEvent", type="mouseWheel", x=round(x), y=round(y), deltaX=0, deltaY=-100)

    def goto(self, frame: int) -> float:
        """Step there with the arrow keys, or type the frame number when far;
        the seconds until the page shows it."""
        here = int(self.js("Number(document.body.dataset.frame)"))
        t0 = time.monotonic()
        if abs(frame - here) > 3:
            self.click_button("frameno")                 # focused, its number selected
            self.type(str(frame))
            self.key("Enter")
        else:
            for _ in range(abs(frame - here)):
                self.key("ArrowRight" if frame > here else "ArrowLeft")
        self.wait(f"document.body.dataset.frame === '{frame}'")
        return time.monotonic() - t0

    def items(self, mode: str) -> int:
        return int(self.js(f"(wb.S.state['{mode}'] || []).length"))


def start_server(source: pathlib.Path, markers: pathlib.Path, out: pathlib.Path):
    proc = subprocess.Popen([sys.executable, "-m", "visform", "workbench", str(source), "--markers", str(markers),
                             "--out", str(out), "--port", "0"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    line = proc.stdout.readline()
    if not line.startswith("workbench: http://127.0.0.1:"):
        proc.kill()
        raise AssertionError((line, proc.communicate(timeout=10)))
    return proc, line.split()[1]


def stop_server(proc) -> None:
    proc.send_signal(signal.SIGTERM)
    try:
        proc.communicate(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()


def frame_request_s(url: str, i: int) -> float:
    """Seconds for GET /api/frame?i=N, the whole answer read."""
    host, port = url.split("//")[1].rstrip("/").split(":")
    t0 = time.monotonic()
    c = http.client.HTTPConnection(host, int(port), timeout=10)
    c.request("GET", f"/api/frame?i={i}")
    r = c.getresponse()
    body = r.read()
    c.close()
    assert r.status == 200 and body[:2] == b"BM"
    return time.monotonic() - t0


def shot(browser: Browser, path: pathlib.Path, name: str) -> None:
    png = browser.screenshot(path / f"workbench-{name}.png")
    keep = os.environ.get("VISFORM_WORKBENCH_SHOTS")
    if keep:
        img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
        assert img.shape[:2] == (VIEW[1], VIEW[0])
        cv2.imwrite(str(pathlib.Path(keep) / f"workbench-{name}.png"), img, [cv2.IMWRITE_PNG_COMPRESSION, 9])


# -- the test ------------------------------------------------------------------------------------

def test_workbench_end_to_end(rig, tmp_path):
    root, meta, truth = rig
    eye = Eye(meta)
    out = tmp_path / "wb"
    rng = np.random.default_rng(29)
    proc, url = start_server(root / "rig" / "frames", root / "markers.json", out)
    browser = None
    report = {}
    try:
        browser = Browser(timeout=60)
        browser.page("Emulation.setDeviceMetricsOverride", width=VIEW[0], height=VIEW[1], deviceScaleFactor=1,
                     mobile=False)
        browser.open(url)
        user = User(browser, rng)
        user.wait("document.body.dataset.ready === '1' && document.body.dataset.frame === '0'")
        fits = user.js("[document.documentElement.scrollWidth, document.documentElement.scrollHeight]")
        assert fits[0] <= VIEW[0] and fits[1] <= VIEW[1], fits                       # fits a 1280x720 screen
        token = user.js("document.querySelector('meta[name=\"visform-token\"]').content")

        # seeking: a frame number typed to the frame shown, in the page (reported, not asserted)
        seeks = [user.goto(int(f)) for f in rng.permutation(np.arange(5, FRAMES))[:8]]
        report["seek_ms_page_median"] = 1000 * float(np.median(seeks))
        user.key("Home")
        user.wait("document.body.dataset.frame === '0'")

        # Lines: points along floor-straight lines, line after line
        user.key("l")
        lines = []
        for y in (-0.6, -0.3, 0.3, 0.6):
            lines.append([(x, y) for x in np.linspace(-1.4, 1.4, 11)])
        for x in (-1.2, -0.6, 0.6, 1.2):
            lines.append([(x, y) for y in np.linspace(-0.8, 0.8, 9)])
        clicks = 0
        for line in lines:
            uv = eye.raw(line)
            uv = uv[eye.inside(uv)]
            assert len(uv) >= 5
            for u, v in uv:
                user.click_image(u, v)
                user.wait_changes(1)
                clicks += 1
            user.key("n")
        assert user.items("lines") == clicks
        user.click_button("cal-lens")
        user.wait("(document.body.dataset.calibrated || '').includes('lens')", timeout=60)
        shot(browser, tmp_path, "lines")

        # Floor points: click, type the world x y, Enter
        user.key("f")
        grid = [(x, y) for x in (-1.2, -0.6, 0.0, 0.6, 1.2) for y in (-0.6, 0.0, 0.6)]
        uv = eye.raw(grid)
        keep = eye.inside(uv)
        for (x, y), (u, v) in zip(np.array(grid)[keep], uv[keep]):
            user.click_image(u, v)
            user.wait("!document.getElementById('world').disabled")
            user.type(f"{x:g} {y:g}")
            user.key("Enter")
            user.wait_changes(1)
        assert user.items("floor") == int(keep.sum()) >= 12
        user.click_button("cal-homography")
        user.wait("(document.body.dataset.calibrated || '').includes('homography')", timeout=60)
        shot(browser, tmp_path, "floor")

        # Robots: a rough click on each visible robot's centre (2 px off), its id by number key
        user.key("r")
        for f in ROBOT_CLICK_FRAMES:
            user.goto(f)
            for row in truth:
                if int(row["frame"]) == f and row["visible"]:
                    user.key(str(int(row["robot"])))
                    user.click_image(row["u"], row["v"], precise=False, noise=2.0)
                    user.wait_changes(1)
        user.click_button("cal-colours")
        user.wait("(document.body.dataset.calibrated || '').includes('colours')", timeout=120)
        at = [r for r in truth if int(r["frame"]) == int(user.js("wb.S.cal.colours.frame"))]
        user.js("document.getElementById('overlay').value = 'class 2'; document.getElementById('overlay').onchange()")
        user.zoom_on(np.mean([r["u"] for r in at]), np.mean([r["v"] for r in at]), 4)     # the team colour's mask
        shot(browser, tmp_path, "robots")
        user.key("w")

        # Region of interest: the field and its rails, 8 corners
        user.key("o")
        mx, my = 0.9, 0.78
        poly = [(-mx, -my), (0, -my), (mx, -my), (mx, 0), (mx, my), (0, my), (-mx, my), (-mx, 0)]
        uv = np.clip(eye.raw(poly), 2, np.array(eye.size) - 3)
        for u, v in uv:
            user.click_image(u, v, precise=False, noise=0.5)
            user.wait_changes(1)
        assert user.items("roi") == len(poly)
        user.click_image(640.0, 360.0, precise=False, noise=0.0)        # a slip ...
        user.wait_changes(1)
        assert user.items("roi") == len(poly) + 1
        user.key("Delete")                                               # ... removed where the cursor is
        user.wait_changes(1)
        assert user.items("roi") == len(poly)
        x, y = user.screen_of(640.0, 360.0)                              # a right-button drag pans
        ox = user.js("wb.S.ox")
        user.b.page("Input.dispatchMouseEvent", type="mousePressed", x=round(x), y=round(y), button="right",
                    clickCount=1)
        user.b.page("Input.dispatchMouseEvent", type="mouseMoved", x=round(x) + 60, y=round(y), button="right",
                    buttons=2)
        user.b.page("Input.dispatchMouseEvent", type="mouseReleased", x=round(x) + 60, y=round(y), button="right",
                    clickCount=1)
        assert user.js("wb.S.ox") == pytest.approx(ox + 60)
        assert user.items("roi") == len(poly)                            # and adds nothing
        user.key("w")
        user.click_button("cal-roi")
        user.wait("(document.body.dataset.calibrated || '').includes('roi')", timeout=60)
        shot(browser, tmp_path, "roi")

        # Labels: for 10 frames, each robot's back mark then front mark (zoomed), or h when hidden
        user.key("a")
        for f in LABELLED:
            user.goto(f)
            for row in truth:
                if int(row["frame"]) != f:
                    continue
                user.key(str(int(row["robot"])))
                if not row["visible"]:
                    user.key("h")
                    user.wait_changes(1)
                    continue
                back, front = eye.marks(row["x"], row["y"], row["theta"])
                if int(row["robot"]) == 1:                  # a drag from the back mark to the front
                    user.drag_image(back, front)
                else:                                       # two clicks
                    user.click_image(*back)
                    user.click_image(*front)
                user.wait_changes(1)
        user.click_button("check-labelled")
        user.wait(f"document.body.dataset.checked === '{len(LABELLED)}'", timeout=120)
        at = [r for r in truth if int(r["frame"]) == int(user.js("wb.S.frame"))]
        user.zoom_on(np.mean([r["u"] for r in at]), np.mean([r["v"] for r in at]), 3)
        shot(browser, tmp_path, "labels")
        user.key("w")
        report["page_check"] = user.js("(({recall, false_detections, pos_err_px}) => ({recall, false_detections, "
                                       "pos_err_px}))(wb.S.check.labels)")

        # a reopened page, then a restarted server, show every click again
        state = user.js("JSON.stringify(wb.S.state)")
        counts = {m: user.items(m) for m in ("robots", "floor", "lines", "roi", "labels")}
        browser.open(url)
        user.wait("document.body.dataset.ready === '1'")
        assert user.js("JSON.stringify(wb.S.state)") == state
        stop_server(proc)
        proc, url = start_server(root / "rig" / "frames", root / "markers.json", out)
        browser.open(url)
        user.wait("document.body.dataset.ready === '1' && document.body.dataset.frame === '0'")
        assert json.loads(user.js("JSON.stringify(wb.S.state)")) == json.loads(state)
        for key, mode in (("r", "robots"), ("f", "floor"), ("l", "lines"), ("o", "roi"), ("a", "labels")):
            user.key(key)
            assert int(user.js("document.getElementById('items').dataset.count")) == counts[mode]
        token = user.js("document.querySelector('meta[name=\"visform-token\"]').content")
        report["frame_request_ms_median"] = 1000 * float(np.median([frame_request_s(url, int(i))
                                                                    for i in rng.integers(0, FRAMES, 10)]))
        report["refused"] = malformed_requests(url, token, out, FRAMES)
    finally:
        if browser is not None:
            browser.close()
        stop_server(proc)

    # the calibration file made on the page, used by `visform track`
    calibration = out / "calibration.toml"
    import tomllib
    assert {"camera", "colours", "markers", "roi"} <= set(tomllib.loads(calibration.read_text()))
    track = tmp_path / "track"
    assert cli.main(["track", str(root / "rig" / "frames"), "--markers", str(root / "markers.json"),
                     "--calibration", str(calibration), "--out", str(track)]) == 0
    with open(track / "poses.csv") as fh:
        poses = {(int(r["frame"]), int(r["robot"])): r for r in csv.DictReader(fh)}
    visible = [r for r in truth if r["visible"]]
    found = [r for r in visible if poses[(int(r["frame"]), int(r["robot"]))]["detected"] == "1"]
    recall = len(found) / len(visible)
    err_mm = np.array([1000 * np.hypot(float(poses[(int(r["frame"]), int(r["robot"]))]["x"]) - r["x"],
                                       float(poses[(int(r["frame"]), int(r["robot"]))]["y"]) - r["y"])
                       for r in found])
    report.update(recall=recall, world_err_mm_median=float(np.median(err_mm)), world_err_mm_max=float(err_mm.max()))

    # the labels made on the page: against the rendered truth, and scored by `visform eval`
    labels_dir = out / "labels"
    lab_meta = json.loads((labels_dir / "meta.json").read_text())
    with open(labels_dir / "labels.csv") as fh:
        page_labels = list(csv.DictReader(fh))
    source_frames = lab_meta.get("source_frames", LABELLED)
    by_truth = {(int(r["frame"]), int(r["robot"])): r for r in truth}
    gaps = []
    for r in page_labels:
        t = by_truth[(source_frames[int(r["frame"])], int(r["robot"]))]
        assert int(r["visible"]) == int(t["visible"])
        if t["visible"]:
            gaps.append(np.hypot(float(r["u"]) - t["u"], float(r["v"]) - t["v"]))
    assert len(page_labels) == 3 * len(LABELLED)
    report["label_err_px_max"] = float(max(gaps))
    proc = subprocess.run([sys.executable, "-m", "visform", "eval", str(labels_dir), "--json"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    scored = json.loads(proc.stdout)
    report["eval"] = {k: scored[k] for k in ("frames", "recall", "false_detections", "pos_err_px", "heading_err_deg")}
    print(json.dumps(report, indent=1))
    (tmp_path / "report.json").write_text(json.dumps(report, indent=1))

    assert recall >= 0.995                                   # the bar
    assert err_mm.max() <= 2.0                               # world positions within 2 mm of the truth
    assert report["label_err_px_max"] <= 0.5                 # page labels within 0.5 px of the rendered truth
    assert scored["frames"] == len(LABELLED) and scored["recall"] >= 0.995
    assert scored["pos_err_px"]["max"] <= 0.5                # eval on the page's labels: within 0.5 px
