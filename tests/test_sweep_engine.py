"""Sweeps on Dask: the same table whatever runs them (one local worker, two,
or a real ``dask scheduler`` with two ``dask worker`` processes on 127.0.0.1),
a killed worker's task run again, resumption by run key after SIGINT, a run
that raises recorded with its error, --keep-runs, and the figures.

Tables are compared on every column but ``wall_time_s`` (a measurement);
metrics are compared as the text in results.csv (shortest round-trip floats),
so "equal" means bit-identical."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

pytest.importorskip("distributed")

from visform.apps.sweep import engine, figures, spec  # noqa: E402

WAIT_S = 240.0      # bound of every wait here: generous, the children import OpenCV, pymunk, Dask
                    # first, on a shared machine

# 16 runs: camera runs of 0.5 s with latency and noise, half of them on a floor
# picture that does not exist -- those raise on the worker (files are read
# where the run happens) and must be recorded as errors.
SHORT = """
    name = "short"
    base = "paper-experiment"
    seeds = 2
    [set]
    duration = 0.5
    [grid]
    "camera.latency_frames" = [0, 3]
    "effects.noise_sigma" = [0.0, 12.0]
    "effects.floor" = ["plain", "no-such-floor.png"]
"""
# 6 runs of 4 s simulated (a few tenths of a second of wall time each): long
# enough to interrupt the sweep or kill a worker in the middle of it.
LONG = """
    name = "long"
    base = "paper-experiment"
    seeds = 2
    [set]
    duration = 4.0
    [grid]
    "effects.noise_sigma" = [0.0, 8.0, 16.0]
"""


def _sweep(tmp: Path, text: str, name: str) -> Path:
    path = tmp / f"{name}.toml"
    path.write_text(textwrap.dedent(text))
    return path


def _table(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    for r in rows:
        r.pop("wall_time_s")
    return rows


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("sweeps")
    return {"short": _sweep(tmp, SHORT, "short"), "long": _sweep(tmp, LONG, "long"), "tmp": tmp}


@pytest.fixture(scope="module")
def reference(files) -> Path:
    """The short sweep on one local worker, keeping each run's outputs."""
    out = files["tmp"] / "ref"
    outcome = engine.execute(spec.load(str(files["short"])), out, workers=1, keep_runs=True,
                             progress=False)
    assert (outcome.ran, outcome.reused, outcome.interrupted) == (16, 0, False)
    return out


@pytest.fixture(scope="module")
def long_reference(files) -> Path:
    out = files["tmp"] / "long-ref"
    outcome = engine.execute(spec.load(str(files["long"])), out, workers=2, progress=False)
    assert outcome.statuses == {"ok": 6}
    return out


def test_one_worker_table_and_raising_runs(reference):
    rows = _table(reference / "results.csv")
    assert len(rows) == 16
    assert [r["seed"] for r in rows[:4]] == ["0", "1", "0", "1"]
    bad = [r for r in rows if r["effects.floor"] == "no-such-floor.png"]
    good = [r for r in rows if r["effects.floor"] == "plain"]
    assert {r["status"] for r in bad} == {"error"} and {r["status"] for r in good} == {"ok"}
    assert all("no-such-floor.png: no such image file" in r["error"] for r in bad)
    # the swept keys reach the runs: noise changes the metrics, seeds do too under noise
    quiet = [r["error_norm_final"] for r in good if r["effects.noise_sigma"] == "0.0"]
    noisy = [r["error_norm_final"] for r in good if r["effects.noise_sigma"] == "12.0"]
    assert not set(quiet) & set(noisy) and len(set(noisy)) == len(noisy)
    assert all(float(r["steps"]) == 15 and r["error_norm_peak"] != "" for r in good)


def test_two_workers_give_the_same_table(files, reference, tmp_path):
    outcome = engine.execute(spec.load(str(files["short"])), tmp_path, workers=2, progress=False)
    assert outcome.ran == 16 and "2 local worker(s)" in outcome.cluster
    assert _table(tmp_path / "results.csv") == _table(reference / "results.csv")


def test_keep_runs_keeps_each_runs_outputs(reference):
    rows = [r for r in _table(reference / "results.csv") if r["status"] == "ok"]
    for r in rows:
        summary = json.loads((reference / "runs" / r["key"] / "summary.json").read_text())
        assert repr(summary["error_norm_final"]) == r["error_norm_final"]
        assert (reference / "runs" / r["key"] / "log.csv").exists()


def test_figures_and_summary(files, reference):
    sweep = spec.load(str(files["short"]))
    written = figures.write_all(sweep, reference)
    names = sorted(p.name for p in written)
    assert names == ["heatmap.png", "summary.md", "vs-camera.latency_frames.png",
                     "vs-effects.floor.png", "vs-effects.noise_sigma.png"]
    assert all(p.stat().st_size > 10_000 for p in written if p.suffix == ".png")
    md = (reference / "summary.md").read_text()
    assert "8 points x 2 seeds = 16 runs: 8 ok, 8 error" in md
    assert md.count("| 0 | 0.0 | plain | 2 |") == 1 and md.count("no such image file") == 8


# -- real processes: a dask scheduler and workers on 127.0.0.1, SIGINT --------------------

def _dask(*args: str, log: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "dask", *args], stdout=log.open("wb"),
                            stderr=subprocess.STDOUT, start_new_session=True)


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=WAIT_S)


def _rows_in(path: Path) -> int:
    return max(0, path.read_bytes().count(b"\n") - 1) if path.exists() else 0


def _scheduler_address(info: Path, deadline: float) -> str:
    """The address in the scheduler file, once the scheduler has written it
    whole (the file appears empty first)."""
    while True:
        try:
            return json.loads(info.read_text())["address"]
        except (FileNotFoundError, json.JSONDecodeError, KeyError):
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


@pytest.fixture(scope="module")
def cluster(files):
    """`dask scheduler` and two `dask worker`s (one thread each) on 127.0.0.1;
    they stop by themselves if the test process goes (idle and death timeouts)."""
    tmp = files["tmp"]
    info = tmp / "scheduler.json"
    loopback = ("--host", "127.0.0.1", "--no-dashboard", "--dashboard-address", "127.0.0.1:0")
    procs = [_dask("scheduler", *loopback, "--port", "0",
                   "--idle-timeout", "300", "--scheduler-file", str(info), log=tmp / "scheduler.log")]
    address = _scheduler_address(info, time.monotonic() + WAIT_S)
    assert address.startswith("tcp://127.0.0.1:")
    workers = [_dask("worker", "--scheduler-file", str(info), "--nthreads", "1", "--nworkers", "1",
                     *loopback, "--death-timeout", "60", "--name", f"w{i}",
                     log=tmp / f"worker{i}.log") for i in range(2)]
    procs += workers
    from distributed import Client

    with Client(address, timeout=WAIT_S) as client:
        client.wait_for_workers(2, timeout=WAIT_S)
    yield address, workers
    for p in reversed(procs):
        _stop(p)


def _cli(*args: str) -> subprocess.Popen:
    # a process group of its own, as a terminal's foreground job; SIGINT restored to the default
    # in the child (a non-interactive shell may ignore it)
    return subprocess.Popen([sys.executable, "-m", "visform.apps.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, process_group=0,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


@pytest.mark.slow
def test_external_scheduler_gives_the_local_table(files, reference, cluster, tmp_path):
    address, _ = cluster
    proc = _cli("sweep", str(files["short"]), "--scheduler", address, "--out", str(tmp_path))
    out, err = proc.communicate(timeout=WAIT_S)
    assert proc.returncode == 0, err
    assert f"on 2 worker(s) at {address}" in out
    assert _table(tmp_path / "results.csv") == _table(reference / "results.csv")


@pytest.mark.slow
def test_a_killed_worker_does_not_lose_rows(files, long_reference, cluster, tmp_path):
    address, workers = cluster
    proc = _cli("sweep", str(files["long"]), "--scheduler", address, "--out", str(tmp_path))
    deadline = time.monotonic() + WAIT_S
    while _rows_in(tmp_path / "results.csv") < 1 and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.02)
    assert proc.poll() is None and _rows_in(tmp_path / "results.csv") < 6, "the sweep ended too early"
    os.killpg(workers[0].pid, signal.SIGKILL)          # the worker and its nanny, mid-run
    out, err = proc.communicate(timeout=WAIT_S)
    assert proc.returncode == 0, err
    assert _table(tmp_path / "results.csv") == _table(long_reference / "results.csv")


@pytest.mark.slow
def test_sigint_then_rerun_resumes_to_the_same_table(files, long_reference, tmp_path):
    args = ("sweep", str(files["long"]), "--workers", "1", "--out", str(tmp_path))
    proc = _cli(*args)
    deadline = time.monotonic() + WAIT_S
    while _rows_in(tmp_path / "results.csv") < 2 and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGINT)      # Ctrl-C in a terminal: to every process of the job
    out, err = proc.communicate(timeout=WAIT_S)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err and "KeyboardInterrupt" not in err, err
    done = _rows_in(tmp_path / "results.csv")
    assert 2 <= done < 6
    first = _table(tmp_path / "results.csv")
    proc = _cli(*args)
    out, err = proc.communicate(timeout=WAIT_S)
    assert proc.returncode == 0, err
    assert f"{6 - done} run now" in out and f"{done} reused" in out
    final = _table(tmp_path / "results.csv")
    assert final == _table(long_reference / "results.csv")
    assert all(row in final for row in first)         # finished rows kept as they were
