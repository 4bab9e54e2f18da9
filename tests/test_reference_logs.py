"""The loop's output is pinned: `log.csv` of three built-in scenarios, same
seed, byte for byte equal to the reference logs in tests/data/reference-logs,
written by visform 0.1.0 before the loop was rebuilt around its Sensing,
Actuation and Controller seams (commit a920b0f). A change that moves any
number in these logs is a change of behaviour and must say so."""

from __future__ import annotations

import gzip
import pathlib

import pytest

from visform.sim import scenario
from visform.sim.loop import run

REFERENCE = pathlib.Path(__file__).parent / "data" / "reference-logs"


@pytest.mark.slow
@pytest.mark.parametrize("name", ["paper-sim1", "paper-experiment", "experiment-faults"])
def test_log_is_byte_identical_to_the_reference(name, tmp_path):
    run(scenario.load(name), tmp_path, video=False, progress=False)
    expected = gzip.decompress((REFERENCE / f"{name}.csv.gz").read_bytes())
    got = (tmp_path / "log.csv").read_bytes()
    assert got.count(b"\n") == expected.count(b"\n")
    assert got == expected
