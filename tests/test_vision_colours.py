"""Colour classes: the one-pass lookup table, brightness invariance, the
projection directions used for sub-pixel centroids, and validation."""

from __future__ import annotations

import numpy as np
import pytest

from visform.common.errors import InputError
from visform.common.tables import Table
from visform.vision.colours import (
    ColourClasses,
    MarkerColours,
    classify,
    robots_from_json,
)

RED, YELLOW, BLUE, GREEN = (220, 40, 40), (235, 215, 40), (40, 90, 220), (40, 200, 60)


def bgr(rgb, gain=1.0):
    return np.clip(np.array(rgb[::-1], float) * gain, 0, 255).astype(np.uint8)


def test_marker_colours_classified_under_brightness_changes():
    cc = ColourClasses((RED, YELLOW, BLUE, GREEN))
    lut = cc.lut()
    for k, c in enumerate(cc.rgb, start=1):
        for gain in (0.45, 0.7, 1.0, 1.15):   # the chromaticity of c * gain is c's
            assert classify(bgr(c, gain)[None], lut)[0] == k, (c, gain)


def test_grey_dark_and_foreign_colours_are_no_class():
    lut = ColourClasses((RED, YELLOW, BLUE)).lut()
    others = [(150, 150, 145), (35, 35, 40), (240, 240, 240), (10, 10, 10),
              (40, 200, 60),            # green: a colour that is not a class
              (70, 40, 40)]             # a dark reddish body pixel: below min_value
    px = np.array([bgr(c) for c in others])
    assert (classify(px, lut) == 0).all()


def test_nearest_class_wins_between_close_colours():
    orange = (230, 120, 30)
    cc = ColourClasses((RED, YELLOW, orange))
    px = np.array([bgr(RED), bgr(YELLOW), bgr(orange)])
    assert classify(px, cc.lut()).tolist() == [1, 2, 3]


def test_directions_ignore_grey_and_scale_with_coverage():
    d = ColourClasses((RED, YELLOW)).directions()[1:]
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    # grey of any level projects to 0 (the direction has no grey component)
    np.testing.assert_allclose(d @ np.array([77.0, 77.0, 77.0]), 0.0, atol=1e-9)
    # a pixel covering a fraction alpha of the bar over a dark grey body projects to alpha x the bar
    body, bar = np.array([35.0, 35.0, 35.0]), np.array(RED[::-1], float)
    for alpha in (0.1, 0.5, 0.9):
        np.testing.assert_allclose(d[0] @ (alpha * bar + (1 - alpha) * body), alpha * (d[0] @ bar))


def test_from_robots_and_learned_classes():
    robots = [MarkerColours(1, RED, YELLOW), MarkerColours(2, RED, BLUE)]
    cc = ColourClasses.from_robots(robots)
    assert cc.rgb == (RED, YELLOW, BLUE)
    learned = ColourClasses.from_table(Table({"classes": [[230, 50, 45], [240, 210, 50]],
                                              "nominal": [list(RED), list(YELLOW)]}, "cal.toml: colours"))
    assert learned.index(YELLOW) == 2
    with pytest.raises(InputError, match="has no colour class"):
        learned.index(BLUE)
    with pytest.raises(InputError, match="cal.toml: colours.nominal"):
        ColourClasses.from_table(Table({"classes": [[1, 2, 3]], "nominal": []}, "cal.toml: colours"))


@pytest.mark.parametrize("value,message", [
    ([], "non-empty list"),
    ([{"id": 1, "front": [1, 2, 3]}], r"\[0\]\.back: missing"),
    ([{"id": "a", "front": [1, 2, 3], "back": [3, 2, 1]}], r"\[0\]\.id: expected an integer"),
    ([{"id": 1, "front": [1, 2, 300], "back": [3, 2, 1]}], r"\[0\]\.front: expected an RGB"),
    ([{"id": 1, "front": [1, 2, 3], "back": [1, 2, 3]}], "heading would be ambiguous"),
    ([{"id": 1, "front": [1, 2, 3], "back": [3, 2, 1]},
      {"id": 1, "front": [1, 2, 3], "back": [9, 2, 1]}], "duplicate robot id"),
    ([{"id": 1, "front": [1, 2, 3], "back": [3, 2, 1]},
      {"id": 2, "front": [1, 2, 3], "back": [3, 2, 1]}], "repeat another robot"),
])
def test_robot_list_validation(value, message):
    with pytest.raises(InputError, match=message):
        robots_from_json(value, "m.json: robots")


def test_pale_class_keys_round_trip_and_old_tables_load():
    old = ColourClasses.from_table(Table({"classes": [[245, 238, 165]], "radius": 0.16}, "cal.toml: colours"))
    assert (old.hue_deg, old.pale) == (45.0, 0.35)          # the defaults
    cc = ColourClasses(((245, 238, 165), RED), hue_deg=12.5, pale=0.5)
    assert ColourClasses.from_table(Table(cc.to_table(), "cal.toml: colours")) == cc
    with pytest.raises(InputError, match=r"cal\.toml: colours\.pale"):
        ColourClasses.from_table(Table({"classes": [[1, 2, 3]], "pale": 0.0}, "cal.toml: colours"))


def test_classes_of_one_chromaticity_are_told_apart_by_brightness():
    """A dark red (129, 39, 33) and an orange (246, 81, 43) mark (one lab's id
    colours) share a chromaticity within 0.06: each pixel of that hue takes
    the class whose brightest channel is nearest its own as a ratio (boundary
    at the geometric mean, 178), so the dark red stays dark red 15 % dimmer
    and the orange stays orange 20 % dimmer; colours of other hues keep the
    chromaticity rule."""
    cc = ColourClasses(((129, 39, 33), (246, 81, 43), (40, 200, 60)))
    # BGR: dark red; dark red 15 % dimmer; dark red with the orange's chromaticity (noise, 4:2:0 mixing);
    # orange; orange 20 % dimmer; orange with the dark red's chromaticity; green
    px = np.array([[[33, 39, 129], [28, 33, 110], [23, 42, 129], [43, 81, 246], [35, 65, 197], [63, 74, 246],
                    [60, 200, 40]]], np.uint8)
    assert classify(px, cc.lut()).tolist() == [[1, 1, 1, 2, 2, 2, 3]]
    # a yellow and an orange 0.15 apart in chromaticity but equally bright keep the chromaticity rule
    near = ColourClasses(((235, 215, 40), (245, 140, 30)))
    assert classify(np.array([[[40, 215, 235], [30, 140, 245]]], np.uint8), near.lut()).tolist() == [[1, 2]]

