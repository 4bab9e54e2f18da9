"""A client of the workbench's server for the tests: raw requests, and the
malformed ones a page never sends (each must get 400 and change no file)."""

from __future__ import annotations

import hashlib
import http.client
import json
import pathlib


def tree_digest(folder: pathlib.Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}



def request(url: str, method: str, path: str, body: bytes = b"", headers: dict | None = None) -> tuple[int, str]:
    host, port = url.split("//")[1].rstrip("/").split(":")
    c = http.client.HTTPConnection(host, int(port), timeout=10)
    try:
        c.request(method, path, body=body, headers=headers or {})
        r = c.getresponse()
        return r.status, r.read().decode(errors="replace")
    finally:
        c.close()


def malformed_requests(url: str, token: str, out: pathlib.Path, frames: int) -> list[str]:
    """Each malformed request answered 400 with a message, no file changed; the messages."""
    before = tree_digest(out)
    good = {"Content-Type": "application/json", "X-Visform-Token": token}
    item = {"frame": 0, "robot": 1, "u": 100.0, "v": 100.0}
    cases = [
        ("bad JSON", "/api/change", b'{"mode": "robots", "change": {"op": "add",', good),
        ("NaN", "/api/change", b'{"mode": "robots", "change": {"op": "add", "item": {"frame": 0, "robot": 1, '
                               b'"u": NaN, "v": 3}}}', good),
        ("wrong token", "/api/change", json.dumps({"mode": "robots", "change": {"op": "add", "item": item}}).encode(),
         {**good, "X-Visform-Token": token[:-2] + "xx"}),
        ("no token", "/api/change", json.dumps({"mode": "robots", "change": {"op": "add", "item": item}}).encode(),
         {"Content-Type": "application/json"}),
        ("u out of the frame", "/api/change", json.dumps(
            {"mode": "robots", "change": {"op": "add", "item": {**item, "u": 1280.0}}}).encode(), good),
        ("v negative", "/api/change", json.dumps(
            {"mode": "floor", "change": {"op": "add", "item": {"x": 0.0, "y": 0.0, "u": 10.0, "v": -3.0}}}).encode(),
         good),
        ("frame out of range", "/api/change", json.dumps(
            {"mode": "robots", "change": {"op": "add", "item": {**item, "frame": frames}}}).encode(), good),
        ("a path as the mode", "/api/change", json.dumps(
            {"mode": "../../etc/passwd", "change": {"op": "add", "item": item}}).encode(), good),
        ("a path in a value", "/api/change", json.dumps(
            {"mode": "robots", "change": {"op": "add", "item": {**item, "robot": "/tmp/x"}}}).encode(), good),
        ("a Windows path", "/api/calibrate", json.dumps({"what": "C:\\calibration.toml"}).encode(), good),
        ("a path as a key", "/api/change", json.dumps(
            {"mode": "robots", "change": {"op": "add", "item": {**item, "..": 1}}}).encode(), good),
        ("unknown calibration", "/api/calibrate", json.dumps({"what": "everything"}).encode(), good),
        ("not an object", "/api/check", b"[1, 2]", good),
        ("check out of range", "/api/check", json.dumps({"frames": [0, 10 ** 6]}).encode(), good),
        ("another site", "/api/change", json.dumps({"mode": "robots", "change": {"op": "clear"}}).encode(),
         {**good, "Origin": "http://evil.example"}),
    ]
    messages = []
    for what, path, body, headers in cases:
        code, text = request(url, "POST", path, body, headers)
        assert code == 400, (what, code, text)
        assert text.strip() and "\n" not in text.strip(), (what, text)
        messages.append(f"{what}: {text.strip()}")
    for path in ["/api/frame?i=-1", f"/api/frame?i={frames}", "/api/frame?i=../../etc/passwd",
                 "/api/frame?i=1e3", "/api/state?file=/etc/passwd", "/..%2f..%2fetc%2fpasswd"]:
        code, text = request(url, "GET", path)
        assert code == 400, (path, code, text)
        messages.append(f"GET {path}: {text.strip()}")
    code, _ = request(url, "GET", "/api/state", headers={"Host": "evil.example:80"})      # DNS rebinding
    assert code == 400
    assert tree_digest(out) == before
    return messages


