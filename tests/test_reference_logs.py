"""The loop's output is pinned: `log.csv` of three built-in scenarios, same
seed, against the reference logs in tests/data/reference-logs. paper-sim1's
was written by visform 0.1.0 before the loop was rebuilt around its Sensing,
Actuation and Controller seams (commit a920b0f), on another x86-64 machine;
the two camera scenarios' were written again on an Intel Xeon when the
renderer went from 4x to 2x supersampling (with its fills' measured growth
taken off and a tag's halves painted without a seam): a deliberate change of
every rendered pixel, which moved paper-experiment's measurements by 0.065 px
and experiment-faults' by 0.67 px (its faults make it chaotic), beyond the
tolerances. A change that moves these logs beyond the tolerances below is a
change of behaviour and must say so.

Pinned is the behaviour, not the bits: OpenCV and numpy pick their SIMD
kernels per CPU (and IPP its own), so the camera loop's renders, centroids
and filters differ in their last digits from one CPU to the next, and the
closed loop carries that on. Equal means: the same columns and rows, empty
cells in the same places, every quantity within its tolerance in TOLERANCE,
and the summary figures (settle time, final and peak error norm) within
theirs.

Where the tolerances come from: ``python benchmarks/cpu_spread.py`` runs
paper-experiment and experiment-faults on one AMD EPYC (AVX2) under six other
kernel choices (OpenCV with AVX2, then AVX, then everything above SSE3
disabled through OPENCV_CPU_DISABLE; ``cv2.setUseOptimized(False)``, which
also turns IPP off; numpy without its X86_V3 kernels; all of these at once)
and against the reference then written elsewhere (with the 2x renderer,
OpenCV without AVX2 on the Intel machine moved paper-experiment's new
reference by 0.0025 px, within that spread). SPREAD is the largest
difference it measured between any two distinct logs over all rows, robots,
scenarios and choices; each tolerance is MARGIN times that, rounded up. The
world-only paper-sim1 moves far less (no camera: the kernel choices agree,
the reference differs by round-off, 1e-14) and is held to the same
tolerances.

The bit-identical comparison is kept for deliberate refactors on one
machine (a change that must not move a number), opt-in:
``VISFORM_BITEXACT=DIR pytest tests/test_reference_logs.py -k bit`` before
the change writes this machine's logs to DIR, the same command after it
compares with them (see test_log_is_bit_identical_to_this_machines_own)."""

from __future__ import annotations

import gzip
import os
import pathlib

import numpy as np
import pytest

from visform.io.runlog import settle_time
from visform.sim import scenario
from visform.session.driver import run

REFERENCE = pathlib.Path(__file__).parent / "data" / "reference-logs"
SCENARIOS = ["paper-sim1", "paper-experiment", "experiment-faults"]

# quantity -> (column prefixes, angle?): the log's columns, grouped by unit
QUANTITIES = {
    "measured position": (("mu", "mv"), False),   # image plane: px; world plane: m
    "measured heading rad": (("mphi",), True),
    "true position m": (("x", "y"), False),
    "true heading rad": (("phi",), True),
    "voltage V": (("uR", "uL"), False),
    "error": (("e",), False),                      # image plane: px; world plane: m
}
SUMMARY = ("settle time s", "final error norm", "peak error norm")

# The measured spread (benchmarks/cpu_spread.py, AMD EPYC, OpenCV 5.1, numpy 2.4): the largest
# difference between any two of the distinct logs the kernel choices and the reference gave,
# over both camera scenarios. paper-experiment gave three distinct logs (OpenCV's AVX2 kernels here,
# its SSE/unoptimized ones, the reference's machine's), pairwise 0.0051-0.0053 px apart in measurements:
# what the closed loop makes of any last-bit change (a pixel across a segmentation threshold), not
# the size of the change. experiment-faults: the kernel choices here agree, the reference differs.
SPREAD = {
    "measured position": 0.00533, "measured heading rad": 0.00076, "true position m": 2.04e-6,
    "true heading rad": 0.000283, "voltage V": 0.0435, "error": 0.00524,
    "settle time s": 0.0, "final error norm": 0.000168, "peak error norm": 0.000355,
}
MARGIN = 5      # over SPREAD, rounded up to one significant digit
FRAME_S = 1 / 30    # the settle time is a control step's time: it may move by one camera frame


def _round_up(x: float) -> float:
    """x rounded up to one significant digit (0 for 0)."""
    if x == 0:
        return 0.0
    exponent = int(np.floor(np.log10(x)))
    return float(f"{np.ceil(x / 10.0 ** exponent - 1e-9):.0f}e{exponent}")


TOLERANCE = {q: _round_up(MARGIN * s) for q, s in SPREAD.items()} | {"settle time s": FRAME_S}
# The world plane's measured positions and errors are metres: held to the true positions' tolerance.
WORLD_PLANE = {"measured position", "error", "final error norm", "peak error norm"}


def tolerances(plane: str) -> dict[str, float]:
    """TOLERANCE in the units of a scenario's `plane` ("image": px, "world": m)."""
    return TOLERANCE if plane == "image" else TOLERANCE | dict.fromkeys(WORLD_PLANE, TOLERANCE["true position m"])


# For scale, the same run with the next seed (another draw of the sensor noise: cpu_spread.py's last
# row) moves paper-experiment's measurements by 0.078 px, headings by 0.005 (measured) and 0.004 rad
# (true), positions by 0.13 mm, errors by 0.07 px and the peak error norm by 0.014 px: beyond these
# tolerances (its voltages, 0.17 V, and final error norm, 0.0009 px, are not); experiment-faults'
# moves measurements, positions, headings, voltages and errors 13-21 times theirs.


def read_log(text: bytes) -> dict[str, np.ndarray]:
    """log.csv's columns by name, NaN where a cell is empty."""
    lines = text.decode().splitlines()
    rows = np.array([[float(x) if x else np.nan for x in line.split(",")] for line in lines[1:]])
    return {name: rows[:, k] for k, name in enumerate(lines[0].split(","))}


def columns_of(log: dict[str, np.ndarray], prefixes: tuple[str, ...]) -> np.ndarray:
    """The columns named prefix + robot or error number, side by side."""
    names = [c for c in log if c.rstrip("0123456789") in prefixes and c[len(c.rstrip("0123456789")):]]
    return np.stack([log[c] for c in names], axis=1)


def quantity_differences(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> dict[str, float]:
    """The largest |a - b| of each quantity over rows and robots (angles wrapped
    to (-pi, pi]; cells empty in both ignored, empty in one: inf)."""
    out = {}
    for q, (prefixes, angle) in QUANTITIES.items():
        x, y = columns_of(a, prefixes), columns_of(b, prefixes)
        d = x - y
        if angle:
            d = np.angle(np.exp(1j * d))
        d = np.where(np.isnan(x) & np.isnan(y), 0.0, np.abs(d))
        out[q] = float(np.max(np.nan_to_num(d, nan=np.inf), initial=0.0))
    return out


def summary_figures(log: dict[str, np.ndarray]) -> dict[str, float]:
    """Settle time (s; inf if never), final and peak error norm, from the log."""
    norms = np.linalg.norm(columns_of(log, ("e",)), axis=1)
    settle = settle_time(log["t"], norms)
    return {"settle time s": np.inf if settle is None else settle,
            "final error norm": float(norms[-1]), "peak error norm": float(np.nanmax(norms))}


def reference(name: str) -> dict[str, np.ndarray]:
    return read_log(gzip.decompress((REFERENCE / f"{name}.csv.gz").read_bytes()))


def test_tolerances_are_the_margin_over_the_spread():
    assert TOLERANCE["measured position"] == 0.03 and TOLERANCE["voltage V"] == 0.3 and TOLERANCE["true position m"] == 2e-5
    assert all(TOLERANCE[q] >= MARGIN * SPREAD[q] for q in SPREAD) and set(TOLERANCE) == set(QUANTITIES) | set(SUMMARY)


def test_world_plane_tolerances_are_in_metres():
    world = tolerances("world")
    assert world["error"] == world["measured position"] == TOLERANCE["true position m"] == 2e-5
    assert world["voltage V"] == TOLERANCE["voltage V"] and tolerances("image") == TOLERANCE


def test_differences_wrap_angles_and_flag_a_cell_empty_in_one_log_only():
    a = {c: np.array([1.0, 2.0]) for c in ("t", "x1", "y1", "phi1", "mu1", "mv1", "mphi1", "uR1", "uL1", "e1", "e2")}
    a |= {"phi1": np.array([np.pi - 1e-3, 0.0]), "mu1": np.array([np.nan, 2.0]), "mv1": np.array([np.nan, 2.0])}
    b = a | {"x1": np.array([1.5, 2.0]), "phi1": np.array([-np.pi + 1e-3, 0.0]), "mu1": np.array([np.nan, np.nan]),
             "e2": np.array([1.0, 2.25])}
    d = quantity_differences(a, b)
    assert d["true position m"] == 0.5 and d["true heading rad"] == pytest.approx(2e-3, rel=1e-9)
    assert d["measured position"] == np.inf and d["error"] == 0.25 and d["voltage V"] == 0.0


@pytest.mark.slow
@pytest.mark.parametrize("name", SCENARIOS)
def test_log_matches_the_reference_within_the_spread_across_cpus(name, tmp_path):
    s = scenario.load(name)
    tol = tolerances(s.plane)
    run(s, tmp_path, video=False, progress=False)
    got, expected = read_log((tmp_path / "log.csv").read_bytes()), reference(name)
    assert list(got) == list(expected) and len(got["t"]) == len(expected["t"])
    for c in got:
        np.testing.assert_array_equal(np.isnan(got[c]), np.isnan(expected[c]), err_msg=f"{name}: empty cells of {c}")
    np.testing.assert_array_equal(got["t"], expected["t"])
    off = {q: d for q, d in quantity_differences(got, expected).items() if not d <= tol[q]}
    fg, fe = summary_figures(got), summary_figures(expected)
    off.update({k: abs(fg[k] - fe[k]) for k in SUMMARY if fg[k] != fe[k] and not abs(fg[k] - fe[k]) <= tol[k]})
    assert not off, f"{name}: beyond the tolerance (the spread across CPUs x {MARGIN}): " + ", ".join(
        f"{q} by {d:.3g} (tolerance {tol[q]:.3g})" for q, d in off.items())


# -- opt-in: bit-identical on one machine --------------------------------------------------------------

SIGNIFICANT = 9         # digits of %.9g
ACROSS_ZERO = 1e-12     # absolute, in the columns' units (m, rad, px, V): round-off carried across zero
BITEXACT = os.environ.get("VISFORM_BITEXACT", "")


def last_digit(x: np.ndarray) -> np.ndarray:
    """One unit in the SIGNIFICANT-th significant digit of |x| (0 for 0)."""
    x = np.abs(x)
    safe = np.where(x > 0, x, 1.0)
    return np.where(x > 0, 10.0 ** (np.floor(np.log10(safe)) - (SIGNIFICANT - 1)), 0.0)


def test_last_digit_is_one_unit_of_the_ninth_significant_digit():
    np.testing.assert_allclose(last_digit(np.array([1.5707963, -137.997068, 0.00018424329, 0.0])),
                               [1e-8, 1e-6, 1e-12, 0.0], rtol=1e-12)


@pytest.mark.slow
@pytest.mark.skipif(not BITEXACT, reason="opt-in: VISFORM_BITEXACT=DIR, before and after a change on one machine")
@pytest.mark.parametrize("name", SCENARIOS)
def test_log_is_bit_identical_to_this_machines_own(name, tmp_path):
    """With VISFORM_BITEXACT=DIR: the first call writes this machine's logs to
    DIR (run it before the change), later calls compare with them, every
    number to its last printed digit give or take one unit of it. The world
    advances contact-free stretches in closed form, which differs from
    pymunk's step-by-step sums by round-off (1e-15 relative); the log prints
    ``%.9g``, so such a difference shows only where it carries a value across
    a rounding boundary of its 9th significant digit, by one unit there: hence
    one unit of that digit, plus ACROSS_ZERO."""
    mine = pathlib.Path(BITEXACT) / f"{name}.csv"
    run(scenario.load(name), tmp_path, video=False, progress=False)
    if not mine.exists():
        mine.parent.mkdir(parents=True, exist_ok=True)
        mine.write_bytes((tmp_path / "log.csv").read_bytes())
        pytest.skip(f"wrote {mine}: this machine's log to compare with after the change")
    got, expected = read_log((tmp_path / "log.csv").read_bytes()), read_log(mine.read_bytes())
    assert list(got) == list(expected) and len(got["t"]) == len(expected["t"])
    g, e = np.stack(list(got.values()), axis=1), np.stack(list(expected.values()), axis=1)
    np.testing.assert_array_equal(np.isnan(g), np.isnan(e))
    tol = last_digit(np.fmax(np.abs(g), np.abs(e))) + ACROSS_ZERO
    off = np.abs(np.nan_to_num(g) - np.nan_to_num(e)) > tol
    assert not off.any(), (f"{name}: {int(off.sum())} values beyond one unit of their last digit, "
                           f"first at row {int(np.argmax(off.any(axis=1)))}")
