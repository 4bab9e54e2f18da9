"""The loop's output is pinned: `log.csv` of three built-in scenarios, same
seed, equal to the reference logs in tests/data/reference-logs, written by
visform 0.1.0 before the loop was rebuilt around its Sensing, Actuation and
Controller seams (commit a920b0f). A change that moves any number in these
logs is a change of behaviour and must say so.

Equal means: the same columns and rows, empty cells in the same places, and
every number the same to its last printed digit, give or take one unit of
that digit. The world advances contact-free stretches in closed form, which
differs from pymunk's step-by-step sums by round-off (1e-15 relative); the
log prints ``%.9g``, so such a difference shows only where it carries a value
across a rounding boundary of its 9th significant digit, by one unit there
(paper-sim1 and paper-experiment: one row each). The tolerance is therefore
one unit in the 9th significant digit of the larger of the two values, plus
1e-12 absolute for values that round-off carries across zero (1e-15 of the
logs' largest magnitudes, some 1e3 px)."""

from __future__ import annotations

import gzip
import pathlib

import numpy as np
import pytest

from visform.sim import scenario
from visform.sim.loop import run

REFERENCE = pathlib.Path(__file__).parent / "data" / "reference-logs"
SIGNIFICANT = 9         # digits of %.9g
ACROSS_ZERO = 1e-12     # absolute, in the columns' units (m, rad, px, V)


def _table(text: bytes) -> tuple[str, np.ndarray]:
    lines = text.decode().splitlines()
    rows = [[float(x) if x else np.nan for x in line.split(",")] for line in lines[1:]]
    return lines[0], np.array(rows)


def last_digit(x: np.ndarray) -> np.ndarray:
    """One unit in the SIGNIFICANT-th significant digit of |x| (0 for 0)."""
    x = np.abs(x)
    safe = np.where(x > 0, x, 1.0)
    return np.where(x > 0, 10.0 ** (np.floor(np.log10(safe)) - (SIGNIFICANT - 1)), 0.0)


def test_last_digit_is_one_unit_of_the_ninth_significant_digit():
    np.testing.assert_allclose(last_digit(np.array([1.5707963, -137.997068, 0.00018424329, 0.0])),
                               [1e-8, 1e-6, 1e-12, 0.0], rtol=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["paper-sim1", "paper-experiment", "experiment-faults"])
def test_log_matches_the_reference_to_its_last_printed_digit(name, tmp_path):
    run(scenario.load(name), tmp_path, video=False, progress=False)
    head_e, expected = _table(gzip.decompress((REFERENCE / f"{name}.csv.gz").read_bytes()))
    head_g, got = _table((tmp_path / "log.csv").read_bytes())
    assert head_g == head_e and got.shape == expected.shape
    np.testing.assert_array_equal(np.isnan(got), np.isnan(expected))
    tol = last_digit(np.fmax(np.abs(got), np.abs(expected))) + ACROSS_ZERO
    off = np.abs(np.nan_to_num(got) - np.nan_to_num(expected)) > tol
    assert not off.any(), (f"{name}: {int(off.sum())} values beyond one unit of their last digit, "
                           f"first at row {int(np.argmax(off.any(axis=1)))}")
