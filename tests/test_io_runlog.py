"""The run log: block-formatted log.csv equal to Python's csv writer with
``format(x, '.9g')`` cells (the format log.csv has always had), log.npz with the
same columns, a log rate below the control rate, running summary values equal
to their batch definitions, and a history that stays bounded."""

from __future__ import annotations

import csv
import io
import math

import numpy as np
import pytest

from visform.io import runlog
from visform.io.runlog import History, RunLog, log_header


def _steps(n: int, T: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    for k in range(T):
        truth = rng.standard_normal((n, 3)) * 10.0 ** rng.integers(-9, 9, (n, 3))
        measured = rng.standard_normal((n, 3))
        if k % 7 == 3:
            measured[k % n] = np.nan          # not measured: empty fields
        u = rng.uniform(-12, 12, (n, 2))
        e = rng.standard_normal(2 * n) * 100.0 * math.exp(-k / 10)
        yield k * 0.033, truth, measured, u, e


def _reference_csv(n: int, rows) -> bytes:
    """What the log writer wrote before blocks: csv.writer, one row a step."""
    def fmt(x):
        return f"{x:.9g}" if math.isfinite(x) else ""
    buf = io.StringIO(newline="")
    w = csv.writer(buf)
    w.writerow(log_header(n))
    for t, truth, measured, u, e in rows:
        per = np.concatenate([truth, measured, u], axis=1)
        w.writerow([fmt(v) for v in [float(t), *per.ravel().tolist(), *e.tolist()]])
    return buf.getvalue().encode()


@pytest.mark.parametrize("block_bytes", [8 * 41 * 5, runlog.BLOCK_BYTES])   # 5-row blocks and the default
def test_csv_is_byte_identical_to_row_by_row_csv_writer(tmp_path, monkeypatch, block_bytes):
    monkeypatch.setattr(runlog, "BLOCK_BYTES", block_bytes)
    n, rows = 5, list(_steps(5, 53))
    log = RunLog(tmp_path / "log.csv", n)
    for r in rows:
        log.write(*r)
    log.close()
    assert (tmp_path / "log.csv").read_bytes() == _reference_csv(n, rows)


def test_csv_rows_are_on_disk_as_written(tmp_path):
    """The interface spec: rows flushed as written (an interrupted run keeps every completed step)."""
    log = RunLog(tmp_path / "log.csv", 2, every=2)
    for k, r in enumerate(_steps(2, 5)):
        log.write(*r)
        assert (tmp_path / "log.csv").read_bytes().count(b"\n") == 1 + k // 2 + 1
    log.close()


def test_npz_has_the_csv_columns_and_values(tmp_path):
    n, rows = 4, list(_steps(4, 40, seed=1))
    for fmt in ("csv", "npz"):
        log = RunLog(tmp_path / f"log.{fmt}", n)
        for r in rows:
            log.write(*r)
        log.close()
    z = np.load(tmp_path / "log.npz")
    assert list(z.files) == log_header(n)
    assert not (tmp_path / "log.npz.part").exists()
    with open(tmp_path / "log.csv", newline="") as fh:
        table = list(csv.reader(fh))
    for j, name in enumerate(table[0]):
        col = np.array([float(r[j]) if r[j] else np.nan for r in table[1:]])
        # %.9g keeps 9 significant digits: the binary log holds the exact float
        np.testing.assert_allclose(z[name], col, rtol=5e-9, equal_nan=True, err_msg=name)


def test_every_k_writes_every_kth_step_and_summarises_all(tmp_path):
    n, rows = 3, list(_steps(3, 25))
    log = RunLog(tmp_path / "log.npz", n, every=4)
    for r in rows:
        log.write(*r)
    log.close()
    z = np.load(tmp_path / "log.npz")
    np.testing.assert_array_equal(z["t"], [rows[k][0] for k in range(0, 25, 4)])
    assert log.steps == 25
    assert log.max_abs_voltage == max(float(np.abs(r[3]).max()) for r in rows)


def _batch_settle(t, norms, fraction=0.01):
    """The settle time's definition over the whole series (interfaces spec)."""
    if len(norms) == 0 or not np.isfinite(norms[0]) or norms[0] == 0:
        return None
    above = np.nonzero(~(norms < fraction * norms[0]))[0]
    last = above[-1]
    return None if last + 1 >= len(t) else float(t[last + 1])


@pytest.mark.parametrize("seed", range(6))
def test_running_summary_equals_the_batch_definitions(tmp_path, seed):
    rng = np.random.default_rng(seed)
    T, n = 200, 3
    scale = np.exp(-np.arange(T) / 20.0) * (1 + 5 * (rng.random(T) < 0.02))    # decay with spikes
    errors = rng.standard_normal((T, 2 * n)) * scale[:, None]
    if seed == 5:
        errors[0] = 0.0                                                    # never settles: None
    t = np.arange(T) * 0.02
    log = RunLog(tmp_path / "log.csv", n)
    for k in range(T):
        log.write(t[k], np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 2)), errors[k])
    log.close()
    norms = np.linalg.norm(errors, axis=1)
    assert log.settle_time == _batch_settle(t, norms)
    assert log.norm_initial == norms[0] and log.norm_final == norms[-1]      # bit for bit


@pytest.mark.parametrize("cuts", [[], [1], [7, 8, 30], list(range(1, 60))])
def test_path_length_is_the_same_however_the_run_is_cut_into_blocks(tmp_path, cuts):
    # The wall clock decides where a block ends (FLUSH_S); the path length is
    # still the steps' norms added one by one in step order, bit for bit
    # (reference: Python's own left-to-right float sum of the same norms).
    n, rows = 3, list(_steps(3, 60, seed=6))
    log = RunLog(None, n)
    for k, (t, truth, measured, u, e) in enumerate(rows):
        if k in cuts:
            log.flush()
        log.write(t, truth, measured, u, e)
    log.close()
    xy = np.array([truth[:, :2] for _, truth, *_ in rows])
    total = 0.0
    for step in np.diff(xy, axis=0):
        for dx, dy in step:
            total += math.sqrt(dx * dx + dy * dy)
    assert log.path_length == total


def test_without_a_file_the_running_values_and_history_are_a_files_logs(tmp_path):
    # path None (an environment's episodes without a log directory): nothing
    # is written, and the summary's running values and the history are those
    # of the same steps logged to log.csv, bit for bit.
    n, rows = 3, list(_steps(3, 60, seed=4))
    logs = {"csv": RunLog(tmp_path / "log.csv", n, keep_all=True), "none": RunLog(None, n, keep_all=True)}
    for log in logs.values():
        for k, (t, truth, measured, u, e) in enumerate(rows):
            log.write(t, truth, measured, u, e, coasting=np.arange(n) == k % n, stale=np.zeros(n, bool))
        log.close()
    a, b = logs["csv"], logs["none"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["log.csv"]
    for key in ("steps", "norm_initial", "norm_final", "norm_peak", "max_abs_voltage", "path_length", "t_last",
                "settle_time"):
        assert getattr(a, key) == getattr(b, key), key
    assert np.array_equal(a.coasting, b.coasting) and np.array_equal(a.measured_last, b.measured_last, equal_nan=True)
    for key, arr in a.arrays().items():
        assert np.array_equal(arr, b.arrays()[key], equal_nan=True), key


def _add_steps(h, k0, m):
    z = np.zeros((m, h.n, 3))
    h.add(k0, t=np.arange(k0, k0 + m, dtype=float), truth=z, measured=z, errors=np.zeros((m, 2 * h.n)),
          coasting=np.zeros((m, h.n), bool), stale=np.zeros((m, h.n), bool))


@pytest.mark.parametrize("blocks", [[100], [1] * 100, [3, 7, 30, 1, 59]])
def test_history_stays_bounded_and_covers_the_run(blocks):
    h, k = History(2, capacity=8), 0
    for m in blocks:
        _add_steps(h, k, m)
        k += m
    t = h.arrays()["t"]
    assert len(t) <= 8 and h.stride == 16
    np.testing.assert_array_equal(t, np.arange(0, 100, 16))     # evenly thinned, from the start
    full = History(2, capacity=None)
    _add_steps(full, 0, 1500)
    _add_steps(full, 1500, 1500)
    np.testing.assert_array_equal(full.arrays()["t"], np.arange(3000))


def test_unknown_format_and_rate_are_rejected(tmp_path):
    with pytest.raises(ValueError):
        RunLog(tmp_path / "log.txt", 2)
    with pytest.raises(ValueError):
        RunLog(tmp_path / "log.csv", 2, every=0)
