"""The live view page in a real browser: headless Chromium (Debian's package)
loads it from 127.0.0.1, waits for the stream and the plot, takes a
screenshot; the stream must not be blank and the plot must have points."""

from __future__ import annotations

import os
import threading
import time

import cv2
import numpy as np
import pytest
from browser import Browser, chromium

from visform.apps.view import LiveView

# CI installs Chromium (.ci/run), so there a missing browser fails the test instead of skipping it
pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(chromium() is None and not os.environ.get("CI"),
                                 reason="chromium not installed (.ci/run installs it)")]

READY = ("document.getElementById('stream').naturalWidth > 0 && "
         "Number(document.body.dataset.points) >= {points}")
ERROR_COLOUR = (0, 176, 255)      # BGR of the page's error-norm line, #ffb000


def rect(browser: Browser, element: str) -> tuple[int, int, int, int]:
    r = browser.evaluate(f"(() => {{ const r = document.getElementById('{element}').getBoundingClientRect();"
                         " return [r.left, r.top, r.width, r.height]; })()")
    return tuple(round(x) for x in r)


def check_page(browser: Browser, url: str, shot, points: int = 20) -> np.ndarray:
    """Load `url`, wait until the stream shows and the plot has `points`,
    screenshot to `shot`; the screenshot (BGR)."""
    browser.open(url)
    assert browser.wait_for(READY.format(points=points), timeout=20), browser.evaluate(
        "[document.getElementById('stream').naturalWidth, document.body.dataset.points]")
    img = cv2.imdecode(np.frombuffer(browser.screenshot(shot), np.uint8), cv2.IMREAD_COLOR)
    x, y, w, h = rect(browser, "stream")
    stream = img[y:y + h, x:x + w]
    assert stream.size and stream.std() > 5, "the stream is blank"
    x, y, w, h = rect(browser, "err")
    plot = img[y:y + h, x:x + w].astype(int)
    line = np.all(np.abs(plot - ERROR_COLOUR) < 40, axis=2)
    assert line.sum() > 100, "the error plot has no line"
    assert np.ptp(np.nonzero(line)[1]) > 0.3 * w, "the error line spans too little of the plot"
    return img


@pytest.mark.parametrize("host", [None, "127.0.0.1"], ids=["local", "token"])
def test_page_shows_stream_and_live_plot(tmp_path, host):
    """Also served beyond 127.0.0.1 (here asked for on 127.0.0.1): the page
    opened once by its URL with the token, its stream and events by the cookie."""
    view = LiveView(0, "demo", "run", "px", [1, 2], 12.0, host=host)
    stop = threading.Event()

    def feed():                        # a moving square and a decaying error, 30 per second
        k = 0
        while not stop.is_set() and k < 3000:
            frame = np.full((480, 640, 3), 50, np.uint8)
            cv2.rectangle(frame, (100 + k % 400, 200), (160 + k % 400, 260), (40, 40, 220), -1)
            t = k / 30
            view.update(frame, t, np.array([100 * np.exp(-t), 1.0]), np.array([[3.0, -2.0], [1.0, 4.0]]), 1.0)
            k += 1
            time.sleep(1 / 30)

    thread = threading.Thread(target=feed, daemon=True)
    thread.start()
    browser = Browser()
    try:
        check_page(browser, view.url, tmp_path / "view.png")
        if host is not None:
            assert browser.evaluate("location.search") == ""           # the token left the address bar
        table = browser.evaluate("document.getElementById('u').rows.length")
        assert table == 3                                       # header + two robots
    finally:
        browser.close()
        stop.set()
        thread.join()
        view.close()


def test_run_view_in_chromium(tmp_path):
    """`visform run --view 0`: the simulated run in real time, shown live."""
    import signal
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-m", "visform", "run", "--duration", "20", "--no-video",
                             "--view", "0", "--out", str(tmp_path / "run")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    browser = None
    try:
        line = proc.stdout.readline()
        assert line.startswith("live view: http://127.0.0.1:"), (line, proc.stderr.read() if proc.poll() else "")
        browser = Browser()
        check_page(browser, line.split()[2], tmp_path / "run-view.png", points=30)
        assert browser.evaluate("document.getElementById('title').textContent") == "visform run: paper-experiment"
    finally:
        if browser is not None:
            browser.close()
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=30)
    assert proc.returncode == 130                      # stopped early; outputs kept
    assert (tmp_path / "run" / "summary.json").exists()
