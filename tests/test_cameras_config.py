"""Several cameras in the configuration: a scenario's and a calibration file's
``[[cameras]]`` lists (one ``[camera]`` is a list of one), and the resolver
matching each scenario camera with its calibrated one by id."""

import copy

import numpy as np
import pytest

from visform.calibrate.file import read_calibration, write_table
from visform.common.errors import InputError
from visform.common.tables import load_toml
from visform.session.resolver import resolve
from visform.sim import scenario


def _world_scenario(cameras: list[dict] | None, **top) -> dict:
    data = copy.deepcopy(load_toml(scenario.builtin_path("paper-sim1")))
    data.pop("camera", None)
    if cameras is not None:
        data["cameras"] = cameras
    data.update(top)
    return data


TWO = [{"id": 1, "width": 640, "height_px": 480, "position": [-0.5, 0.0]},
       {"id": 2, "width": 800, "height_px": 600, "position": [0.5, 0.0]}]


def test_one_camera_table_is_a_list_of_one():
    s = scenario.load("paper-experiment")
    assert len(s.cameras) == 1 and s.camera is s.cameras[0] and s.camera.id == 1
    assert s.sensing == "camera" and scenario.load("paper-sim1").sensing == "ideal"


def test_cameras_list_keeps_order_ids_and_sizes():
    s = scenario.parse(_world_scenario(TWO, sensing="cameras"), "two.toml")
    assert [c.id for c in s.cameras] == [1, 2] and s.cameras[1].size == (800, 600)
    assert s.sensing == "cameras" and s.camera is s.cameras[0]


@pytest.mark.parametrize("data, message", [
    (_world_scenario([dict(TWO[0]), dict(TWO[0])]), "camera id 1 is given twice"),
    (_world_scenario(TWO, camera={"width": 640}), "not both"),
    (_world_scenario(TWO, sensing="eyes"), "sensing"),
])
def test_bad_camera_lists_name_the_field(data, message):
    with pytest.raises(InputError, match=message):
        scenario.parse(data, "bad.toml")


def test_the_image_plane_holds_one_camera():
    data = copy.deepcopy(load_toml(scenario.builtin_path("paper-experiment")))
    one = data.pop("camera")
    data["cameras"] = [dict(one, id=1), dict(one, id=2)]
    with pytest.raises(InputError, match='several cameras need plane = "world"'):
        scenario.parse(data, "image.toml")


def _H(shift: float) -> list[list[float]]:
    return [[400.0, 0.0, 320.0 + shift], [0.0, -400.0, 240.0], [0.0, 0.0, 1.0]]


def test_calibration_cameras_round_trip_and_match_by_id(tmp_path):
    path = tmp_path / "cal.toml"
    write_table(path, "cameras", [{"id": 2, "homography": _H(-200)}, {"id": 1, "homography": _H(200)}])
    cal = read_calibration(path)
    assert [c.id for c in cal.cameras] == [2, 1] and cal.camera.id == 2
    np.testing.assert_array_equal(cal.camera_of(1).homography, _H(200))   # written exactly (repr floats)
    s = scenario.parse(_world_scenario(TWO, sensing="cameras"), "two.toml")
    rig = resolve(s, calibration=path)
    assert [c.id for c in rig.cameras] == [1, 2] and rig.cameras[1].size == (800, 600)
    np.testing.assert_array_equal(rig.cameras[0].homography, _H(200))
    np.testing.assert_array_equal(rig.cameras[1].homography, _H(-200))


def test_a_camera_without_its_calibration_is_named(tmp_path):
    path = tmp_path / "cal.toml"
    write_table(path, "cameras", [{"id": 1, "homography": _H(0)}])
    s = scenario.parse(_world_scenario(TWO, sensing="cameras"), "two.toml")
    with pytest.raises(InputError, match="camera 2 has no calibrated homography") as err:
        resolve(s, calibration=path)
    assert err.value.parameter == "calibration"


@pytest.mark.parametrize("text, message", [
    ('[camera]\nhomography = {H}\n[[cameras]]\nid = 1\nhomography = {H}\n', "not both"),
    ('[[cameras]]\nid = 1\nhomography = {H}\n[[cameras]]\nid = 1\nhomography = {H}\n', "given twice"),
    ('[[cameras]]\nhomography = {H}\n', "id: missing"),
])
def test_bad_calibration_camera_lists(tmp_path, text, message):
    path = tmp_path / "cal.toml"
    path.write_text(text.format(H=_H(0)))
    with pytest.raises(InputError, match=message):
        read_calibration(path)


def test_a_camera_sets_its_own_effects_over_the_scenarios():
    """A [[cameras]] entry's ``effects`` sub-table sets keys over the shared
    [effects] for that camera alone; the frames show it (sensor noise of
    sigma 8 grey levels against none, on a plain floor corner without robots)."""
    from types import SimpleNamespace

    from visform.sim.camera_sensing import simulated_camera

    cams = [dict(TWO[0], effects={"noise_sigma": 0.0}), dict(TWO[1])]
    s = scenario.parse(_world_scenario(cams, sensing="cameras", effects={"noise_sigma": 8.0, "blur_sigma": 0.5}),
                       "fx.toml")
    assert s.effects_of(0).noise_sigma == 0.0 and s.effects_of(0).blur_sigma == 0.5     # the rest kept
    assert s.effects_of(1) is s.effects and s.effects.noise_sigma == 8.0
    world = SimpleNamespace(poses=np.array([r.pose for r in s.robots]))
    spread = []
    for k in range(2):
        source, _ = simulated_camera(s, world, camera=k)
        frame = source.capture(0.0)
        source.close()
        spread.append(float(frame[:24, :24].astype(float).std(axis=(0, 1)).max()))   # per channel
    assert spread[0] < 1.0 and 5.0 < spread[1] < 11.0, spread     # sigma 8 after rounding and clipping


def test_a_cameras_effects_must_be_a_table():
    cams = [dict(TWO[0], effects=3.0), dict(TWO[1])]
    with pytest.raises(InputError, match=r"cameras\[0\]\.effects: expected a table"):
        scenario.parse(_world_scenario(cams, sensing="cameras"), "bad.toml")
