"""The in-place .npz writer against numpy's own np.savez (the independent
reference): the same members, the same values bit for bit, the same CRCs."""

import zipfile

import numpy as np
import pytest

from visform.io import npz_columns
from visform.io.npz_columns import NpzColumns


def _write(path, data, capacity, blocks):
    """data (k, rows) written in blocks of the given sizes (their sum = rows)."""
    z = NpzColumns(path, [f"c{j}" for j in range(len(data))], capacity)
    at = 0
    for m in blocks:
        z.append(np.ascontiguousarray(data[:, at:at + m]))
        at += m
    z.close()


def _check_against_savez(tmp_path, data, name="ours.npz"):
    ref = tmp_path / "ref.npz"
    np.savez(ref, **{f"c{j}": col for j, col in enumerate(data)})
    ours = tmp_path / name
    with zipfile.ZipFile(ours) as zo, zipfile.ZipFile(ref) as zr:
        assert zo.testzip() is None                       # every member's CRC checked on reading
        assert zo.namelist() == zr.namelist()
        for a, b in zip(zo.infolist(), zr.infolist()):
            assert (a.CRC, a.file_size, a.compress_type) == (b.CRC, b.file_size, b.compress_type), a.filename
            assert zo.read(a) == zr.read(b)               # same .npy bytes: header and data
    loaded = np.load(ours)
    for j, col in enumerate(data):
        np.testing.assert_array_equal(loaded[f"c{j}"], col)
    assert not ours.with_name(ours.name + ".part").exists()


@pytest.mark.parametrize("capacity, blocks", [
    (30, [30]),               # as planned
    (30, [7, 11, 12]),        # as planned, in uneven blocks
    (5, [4, 9, 17]),          # more rows than planned: the layout grows twice
    (100, [10, 20]),          # fewer (an interrupted run): compacted at close
    (1, [1] * 30),            # row by row from one planned row
])
def test_blocks_and_capacities_give_numpys_file_contents(tmp_path, capacity, blocks):
    rng = np.random.default_rng(7)
    data = rng.standard_normal((13, sum(blocks)))
    data[3, ::4] = np.nan
    _write(tmp_path / "ours.npz", data, capacity, blocks)
    _check_against_savez(tmp_path, data)


def test_no_rows(tmp_path):
    _write(tmp_path / "ours.npz", np.zeros((4, 0)), 10, [])
    _check_against_savez(tmp_path, np.zeros((4, 0)))


def test_zip64_records_where_sizes_offsets_and_counts_overflow(tmp_path, monkeypatch):
    """With the plain records' limits made small, every zip64 path is taken
    (member sizes, offsets, the member count): Python's zip reader, which
    numpy uses, still finds every member and its CRC."""
    monkeypatch.setattr(npz_columns, "_ZIP32_MAX", 600)
    monkeypatch.setattr(npz_columns, "_ZIP16_MAX", 5)
    rng = np.random.default_rng(3)
    data = rng.standard_normal((9, 70))        # 128 + 560 bytes a member > 600; offsets beyond 600
    _write(tmp_path / "ours.npz", data, 20, [25, 45])
    with zipfile.ZipFile(tmp_path / "ours.npz") as z:
        assert z.testzip() is None
        assert len(z.infolist()) == 9
    loaded = np.load(tmp_path / "ours.npz")
    for j, col in enumerate(data):
        np.testing.assert_array_equal(loaded[f"c{j}"], col)


def test_a_killed_writer_leaves_only_the_part_file(tmp_path):
    z = NpzColumns(tmp_path / "log.npz", ["a", "b"], 10)
    z.append(np.ones((2, 3)))
    assert (tmp_path / "log.npz.part").exists() and not (tmp_path / "log.npz").exists()
    z.close()
    assert (tmp_path / "log.npz").exists() and not (tmp_path / "log.npz.part").exists()
