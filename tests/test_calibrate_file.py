"""Calibration TOML: our writer round-trips through tomllib; tables are added or
replaced and the others kept; reading validates and names the file and field."""

import math
import tomllib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from visform.calibrate.file import dumps, read_calibration, write_table
from visform.common.errors import InputError

H = [[400.0, 0.0, 319.5], [0.0, -400.0, 239.5], [0.0, 0.0, 1.0]]
MOTOR = {"Kv": 0.0119, "Tv": 0.132, "Kphi": 0.17, "Tphi": 0.365}


def test_round_trip_of_the_types_we_write():
    data = {
        "top": 1,
        "camera": {"homography": H, "reprojection_rms_px": 0.21, "source": 'a "quoted"\\ name\n\tü'},
        "colours": {},
        "robots": {"1": dict(MOTOR), "3": {"Kv": 1e-300, "Tv": 3.0, "Kphi": -0.5, "Tphi": 123456789.125}},
        "dynamics": {"ok": True, "bad": False, "list": [1, 2.5, "x"], "empty": [],
                     "fits": [{"a": 1, "sub": {"b": 2}}, {"a": 3}], "key with space": 1},
    }
    back = tomllib.loads(dumps(data))
    assert back == data


_scalars = st.one_of(st.integers(-2 ** 63, 2 ** 63 - 1), st.booleans(), st.text(max_size=20),
                     st.floats(allow_nan=False))
_keys = st.text(min_size=1, max_size=8)


@settings(max_examples=60, deadline=None)
@given(st.recursive(st.dictionaries(_keys, st.one_of(_scalars, st.lists(_scalars, max_size=4)), max_size=4),
                    lambda children: st.dictionaries(_keys, children, max_size=3), max_leaves=12))
def test_round_trip_property(data):
    # Arbitrary nested tables of scalars and lists: what tomllib reads back is what we wrote.
    assert tomllib.loads(dumps(data)) == data


def test_write_table_adds_replaces_and_keeps(tmp_path):
    f = tmp_path / "cal.toml"
    write_table(f, "camera", {"homography": H, "reprojection_rms_px": 0.3})
    write_table(f, "colours", {"classes": [{"name": "red", "rgb": [220, 40, 40]}]})
    write_table(f, "robots.1", MOTOR)
    write_table(f, "robots.2", MOTOR)
    write_table(f, "camera", {"homography": H, "reprojection_rms_px": 0.1})   # replaced
    data = tomllib.loads(f.read_text())
    assert data["camera"]["reprojection_rms_px"] == 0.1
    assert data["colours"]["classes"][0]["rgb"] == [220, 40, 40]          # kept
    assert set(data["robots"]) == {"1", "2"}
    write_table(f, "robots", {"3": MOTOR})                                 # whole table replaced
    assert set(tomllib.loads(f.read_text())["robots"]) == {"3"}
    assert not list(tmp_path.glob(".cal.toml.*"))                          # no temp files left


def test_read_calibration(tmp_path):
    f = tmp_path / "cal.toml"
    write_table(f, "camera", {"homography": H, "reprojection_rms_px": 0.2, "points": 12})
    write_table(f, "robots.2", MOTOR)
    cal = read_calibration(f)
    assert np.array_equal(cal.camera.homography, np.array(H))
    assert cal.camera.reprojection_rms_px == 0.2 and cal.camera.points == 12
    assert cal.motor(2).Kv == 0.0119 and cal.colours is None
    with pytest.raises(InputError, match=r"robots\.1: missing"):
        cal.motor(1)


@pytest.mark.parametrize("text,field", [
    ("[camera]\nhomography = [[1, 0], [0, 1]]\n", "camera.homography"),
    ("[camera]\nhomography = [[1,0,0],[0,1,0],[0,0,0]]\n", "camera.homography: singular"),
    ("[camera]\nreprojection_rms_px = 0.1\n", "camera.homography: missing"),
    ("[camera]\nhomography = [[1,0,0],[0,1,0],[0,0,1]]\nzoom = 2\n", "camera.zoom: unknown key"),
    ("[robots.1]\nKv = 0.01\nTv = 0.1\nKphi = 0.1\n", "robots.1.Tphi: missing"),
    ("[robots.1]\nKv = -0.01\nTv = 0.1\nKphi = 0.1\nTphi = 0.3\n", "robots.1.Kv"),
    ("[robots.one]\nKv = 0.01\n", "robots.one: robot ids"),
    ("[lens]\nk1 = 0.1\n", "lens: unknown key"),
    ("[camera\n", "malformed TOML"),
], ids=["shape", "singular", "missing", "unknown", "robot-missing", "robot-negative",
        "robot-id", "unknown-table", "malformed"])
def test_read_calibration_errors_name_file_and_field(tmp_path, text, field):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(InputError, match="bad.toml") as exc:
        read_calibration(f)
    assert field in str(exc.value)


def test_missing_file_is_input_error(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        read_calibration(tmp_path / "none.toml")


def test_floats_written_exactly():
    values = [0.1, 1 / 3, 2 ** -1074, 1.7976931348623157e308, -0.0, 12.0]
    back = tomllib.loads(dumps({"v": values}))["v"]
    assert back == values and math.copysign(1, back[4]) == -1
