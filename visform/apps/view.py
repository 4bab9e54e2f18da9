"""The live view: a page (on 127.0.0.1 unless asked) with the annotated camera stream and the
formation error norm, each robot's voltages and the frame rate, updating live
(server-sent events). Self-contained: no external scripts, styles or fonts.
Used by ``visform live --view PORT`` and ``visform run --view PORT``."""

from __future__ import annotations

import math
import time
from collections import deque

import numpy as np

from visform.io.stream_server import StreamServer, new_token

VIEW_ROUTES = {"/", "/events", "/stream.mjpg"}     # all a view served beyond 127.0.0.1 answers

PAGE = """<!doctype html>
<html><head><meta charset="utf-8"><title>visform live</title>
<style>
body { font: 14px sans-serif; background: #15171a; color: #e8e8e8; margin: 12px; }
h1 { font-size: 16px; margin: 0 0 8px; }
.row { display: flex; gap: 14px; flex-wrap: wrap; align-items: flex-start; }
img { width: 640px; height: 480px; background: #000; display: block; }
canvas { background: #1f2226; display: block; margin-bottom: 8px; }
table { border-collapse: collapse; } td, th { padding: 1px 8px; text-align: right; }
.k { color: #9aa0a6; }
</style></head>
<body data-points="0" data-stream="0">
<h1 id="title">visform</h1>
<div class="row">
  <img id="stream" alt="camera stream">
  <div>
    <div><span class="k">t</span> <span id="t">-</span> s &nbsp;
      <span class="k">frame rate</span> <span id="fps">-</span> /s &nbsp;
      <span class="k">latency</span> <span id="lat">-</span> ms &nbsp;
      <span class="k">error norm</span> <span id="norm">-</span></div>
    <canvas id="err" width="560" height="200"></canvas>
    <canvas id="volt" width="560" height="200"></canvas>
    <table id="u"><tr><th>robot</th><th>uR (V)</th><th>uL (V)</th></tr></table>
  </div>
</div>
<script>
"use strict";
const MAX = 1800, pts = [];
const colours = ["#ff6b5a", "#4fa3ff", "#5fd068", "#f0c43c", "#c77dff", "#40e0d0", "#ff9f40", "#e0e0e0"];
let units = "", umax = 12;
function axes(ctx, w, h, label, lo, hi, log) {
  ctx.clearRect(0, 0, w, h); ctx.fillStyle = "#9aa0a6"; ctx.font = "12px sans-serif";
  ctx.fillText(label, 8, 14); ctx.strokeStyle = "#3a3f45"; ctx.beginPath();
  for (let k = 0; k <= 4; k++) { const y = 20 + (h - 30) * k / 4; ctx.moveTo(40, y); ctx.lineTo(w - 6, y);
    const v = hi - (hi - lo) * k / 4; ctx.fillText(log ? (10 ** v).toPrecision(2) : v.toFixed(0), 2, y + 4); }
  ctx.stroke();
}
function line(ctx, w, h, xs, ys, lo, hi, colour, dash) {
  if (xs.length < 2) return;
  const t0 = xs[0], t1 = Math.max(xs[xs.length - 1], t0 + 1e-9);
  ctx.strokeStyle = colour; ctx.lineWidth = 2; ctx.setLineDash(dash ? [5, 4] : []); ctx.beginPath();
  let pen = false;
  for (let i = 0; i < xs.length; i++) {
    if (ys[i] === null || !isFinite(ys[i])) { pen = false; continue; }
    const x = 40 + (w - 46) * (xs[i] - t0) / (t1 - t0);
    const y = 20 + (h - 30) * (hi - Math.min(hi, Math.max(lo, ys[i]))) / (hi - lo);
    if (pen) ctx.lineTo(x, y); else ctx.moveTo(x, y); pen = true;
  }
  ctx.stroke(); ctx.setLineDash([]);
}
function draw() {
  const e = document.getElementById("err"), ec = e.getContext("2d");
  const v = document.getElementById("volt"), vc = v.getContext("2d");
  const ts = pts.map(p => p.t);
  const norms = pts.map(p => p.error_norm > 0 ? Math.log10(p.error_norm) : null);
  const fin = norms.filter(x => x !== null);
  const hi = fin.length ? Math.ceil(Math.max(...fin)) : 1, lo = Math.min(hi - 1, fin.length ? Math.floor(Math.min(...fin)) : 0);
  axes(ec, e.width, e.height, "formation error norm (" + units + ", log)", lo, hi, true);
  line(ec, e.width, e.height, ts, norms, lo, hi, "#ffb000", false);
  axes(vc, v.width, v.height, "voltages (V): uR solid, uL dashed", -umax, umax, false);
  const n = pts.length ? pts[pts.length - 1].u.length : 0;
  for (let i = 0; i < n; i++) {
    line(vc, v.width, v.height, ts, pts.map(p => p.u[i] ? p.u[i][0] : null), -umax, umax, colours[i % 8], false);
    line(vc, v.width, v.height, ts, pts.map(p => p.u[i] ? p.u[i][1] : null), -umax, umax, colours[i % 8], true);
  }
}
function show(s) {
  const f = (x, d) => (x === null || x === undefined) ? "-" : Number(x).toFixed(d);
  document.getElementById("t").textContent = f(s.t, 2);
  document.getElementById("fps").textContent = f(s.fps, 1);
  document.getElementById("lat").textContent = f(s.latency_ms, 2);
  document.getElementById("norm").textContent = f(s.error_norm, 2) + " " + units;
  const tab = document.getElementById("u");
  while (tab.rows.length > 1) tab.deleteRow(1);
  s.u.forEach((u, i) => { const r = tab.insertRow(); r.style.color = colours[i % 8];
    [s.ids ? s.ids[i] : i + 1, f(u[0], 2), f(u[1], 2)].forEach(x => r.insertCell().textContent = x); });
}
const es = new EventSource("/events");
es.onmessage = ev => {
  const s = JSON.parse(ev.data);
  units = s.units || units; umax = s.u_max || umax;
  document.getElementById("title").textContent = "visform " + (s.mode || "") + ": " + (s.name || "");
  pts.push(s); if (pts.length > MAX) pts.shift();
  draw(); show(s);
  document.body.dataset.points = String(pts.length);
};
document.getElementById("stream").src = "/stream.mjpg";
setInterval(() => { document.body.dataset.stream = String(document.getElementById("stream").naturalWidth || 0); }, 100);
</script>
</body></html>
"""


class LiveView:
    """The page, its stream and its status events on ``http://127.0.0.1:PORT``
    (0: any free port; `host`: on that address, behind a random token that
    `url` carries). `update` once a control step."""

    def __init__(self, port: int, name: str, mode: str, units: str, ids, u_max: float,
                 jpeg_quality: int = 80, host: str | None = None):
        page = {"/": ("text/html; charset=utf-8", PAGE.encode())}
        self.server = (StreamServer(port, pages=page, jpeg_quality=jpeg_quality) if host is None else
                       StreamServer(port, pages=page, jpeg_quality=jpeg_quality, host=host, token=new_token(),
                                    routes=VIEW_ROUTES))
        self.url = self.server.with_token("/")
        self.fixed = {"name": name, "mode": mode, "units": units, "ids": [int(i) for i in ids],
                      "u_max": float(u_max)}
        self._stamps: deque[float] = deque(maxlen=61)

    def update(self, frame: np.ndarray | None, t: float, error: np.ndarray, u: np.ndarray,
               latency_ms: float | None = None) -> None:
        """The annotated frame (None: keep the last) and this step's numbers."""
        now = time.monotonic()
        self._stamps.append(now)
        span = self._stamps[-1] - self._stamps[0]
        fps = (len(self._stamps) - 1) / span if span > 0 else None
        norm = float(np.linalg.norm(error))
        if frame is not None:
            self.server.publish_frame(frame)
        self.server.publish_status({
            **self.fixed, "t": round(float(t), 4),
            "error_norm": norm if math.isfinite(norm) else None,
            "u": np.round(np.where(np.isfinite(u), u, 0.0), 3).tolist(),
            "fps": fps, "latency_ms": latency_ms})

    def close(self) -> None:
        self.server.close()


class Paced:
    """A `RunHooks.on_step` for ``visform run --view``: each step shown on the
    live view, and the run paced to the wall clock (a simulated run shown
    live runs in real time)."""

    def __init__(self, view: LiveView, dt: float):
        self._view, self._dt = view, dt
        self._wall0: float | None = None

    def __call__(self, record) -> None:
        t = record.t
        self._view.update(None, t, record.error, record.voltages)
        self._wall0 = time.monotonic() - t if self._wall0 is None else self._wall0
        time.sleep(max(0.0, self._wall0 + t + self._dt - time.monotonic()))
