"""Property tests: malformed and random input to every loader ends in a
clean InputError that names the file, or exit 2 with one stderr line through
`visform.apps.cli.main`; never another exception, never a traceback.

Inputs are valid files with one to three random mutations (a value replaced by a
random TOML/JSON value or an edge number, a key deleted, an unknown key added, a
value wrapped in a list), or random bytes. Hypothesis runs derandomised (seeded
by the test's source), so a failure reproduces.
"""

from __future__ import annotations

import copy
import io
import json
import math
import tempfile
import tomllib
import warnings
from contextlib import redirect_stderr
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, event, given, settings
from hypothesis import strategies as st
from hypothesis.control import currently_in_test_context

from visform.apps.cli import main
from visform.calibrate.colours import classes_from_calibration
from visform.io.markers import load_markers, read_markers
from visform.calibrate.file import dumps, read_calibration
from visform.common.errors import InputError
from visform.sim import scenario
from visform.session.driver import run
from visform.vision import synthetic as sy
from visform.vision.tracker_setup import make_tracker


@pytest.fixture(autouse=True)
def _quiet_overflow():
    """Overflow and invalid-value warnings are what these inputs are made of."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        yield


def profile(n: int):
    return settings(derandomize=True, max_examples=n, deadline=None, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.filter_too_much,
                                           HealthCheck.function_scoped_fixture])


# -- random values and mutations ----------------------------------------------------------

EDGE_NUMBERS = [0, -1, 1, 2**63 - 1, -(2**63), 0.0, -0.0, 1e-320, 1e308, -1e308,
                float("nan"), float("inf"), float("-inf"), 0.5, 1e6, -1e6, 255, 256, 1000]
keys = st.text(st.characters(codec="utf-8", exclude_categories=("Cs",)), min_size=1, max_size=8)
scalars = st.one_of(st.sampled_from(EDGE_NUMBERS), st.integers(-10**6, 10**6),
                    st.floats(allow_nan=True, allow_infinity=True), st.booleans(),
                    st.text(max_size=10))
toml_values = st.recursive(scalars, lambda c: st.lists(c, max_size=4) | st.dictionaries(keys, c, max_size=3),
                           max_leaves=10)
json_values = st.recursive(st.none() | scalars, lambda c: st.lists(c, max_size=4)
                           | st.dictionaries(keys, c, max_size=3), max_leaves=10)


def _paths(obj, prefix=()):
    yield prefix
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _paths(v, prefix + (i,))


def _at(obj, path):
    for k in path:
        obj = obj[k]
    return obj


@st.composite
def mutated(draw, base, values=toml_values):
    """`base` (a dict) with 0-3 random mutations: mostly numbers scaled or
    negated (which often stay valid, so later stages are reached too), else a
    value replaced by a random or edge value, a key deleted or added, a value
    wrapped in a list."""
    data = copy.deepcopy(base)
    for _ in range(draw(st.integers(0, 3))):
        paths = list(_paths(data))[1:]
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        parent, key = _at(data, path[:-1]), path[-1]
        value = parent[key]
        op = draw(st.sampled_from(["scale", "scale", "scale", "replace", "edge", "delete", "unknown", "wrap",
                                   "copy"]))
        if op == "scale":
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                factor = draw(st.sampled_from([-1.0, 0.0, 0.1, 0.5, 0.9, 1.1, 2.0, 10.0, 1e3]))
                parent[key] = type(value)(value * factor) if math.isfinite(value * factor) else value
        elif op == "replace":
            parent[key] = draw(values)
        elif op == "edge":
            parent[key] = draw(st.sampled_from(EDGE_NUMBERS))
        elif op == "delete":
            del parent[key]
        elif op == "copy":           # a sibling's value: equal colours, repeated ids, ...
            siblings = list(parent) if isinstance(parent, dict) else list(range(len(parent)))
            parent[key] = copy.deepcopy(parent[draw(st.sampled_from(siblings))])
        elif op == "unknown" and isinstance(parent, dict):
            parent["zz" + draw(keys)] = draw(values)
        else:
            parent[key] = [parent[key]]
    return data


def _note(what: str) -> None:
    """Count an outcome in hypothesis' statistics (pytest --hypothesis-show-statistics)."""
    if currently_in_test_context():
        event(what)


def _clean(exc: InputError, name: str) -> None:
    """An InputError message: one line naming the file."""
    _note("rejected")
    text = str(exc)
    assert name in text and "\n" not in text.strip(), text


def _cli(argv: list[str]) -> tuple[int, str]:
    err = io.StringIO()
    with redirect_stderr(err):
        code = main(argv)
    return code, err.getvalue()


def _clean_exit(code: int, err: str) -> None:
    """Exit 0, or exit 2 with one line on stderr and no traceback."""
    assert code in (0, 2), err
    assert "Traceback" not in err, err
    _note(f"exit {code}")
    if code == 2:
        assert err.startswith("visform: error: ") and err.count("\n") == 1, err


# -- scenarios ----------------------------------------------------------------------------

FAULTS = {  # every fault kind once, so that the [faults] parser is fuzzed too
    "occlusion": [{"robot": 2, "t_on": 0.0, "t_off": 1.0}],
    "frame_drops": [{"probability": 0.5, "t_on": 0.0}],
    "latency": [{"frames": 2}],
    "noise": [{"sigma": 10.0, "t_on": 0.0, "t_off": 1.0}],
    "lighting": [{"gain": 1.5, "t_on": 0.0}],
    "push": [{"robot": 1, "t": 0.0, "impulse": [0.01, 0.0]}],
    "motor": [{"robot": 3, "kv_scale": 0.5, "kphi_scale": 0.5}],
    "collision": [{"robot": 1, "into": 2, "t_on": 0.0}],
}


def _base(name: str) -> dict:
    data = tomllib.loads(scenario.builtin_path(name).read_text())
    if name == "paper-experiment":
        data["faults"] = copy.deepcopy(FAULTS)
    if name == "paper-sim1":
        data["faults"] = {k: copy.deepcopy(v) for k, v in FAULTS.items() if k in ("push", "motor")}
    return data


BASES = {name: _base(name) for name in ("paper-experiment", "paper-sim1", "step-test")}
any_scenario = st.sampled_from(sorted(BASES)).flatmap(lambda n: mutated(BASES[n]))


@profile(300)
@given(any_scenario)
def test_scenario_parse_random_values(data):
    try:
        s = scenario.parse(data, "fuzz.toml", "fuzz.toml")
    except InputError as exc:
        _clean(exc, "fuzz.toml")
        return
    assert s.n >= 2


def _one_step(s):
    return s.with_overrides(duration=s.timing.control_dt)


@profile(40)
@given(any_scenario)
def test_scenario_that_parses_runs_or_is_rejected(data):
    # Past the parser: the world, the laws, the camera, the faults table and
    # the estimator are built and one control step runs.
    try:
        s = scenario.parse(data, "fuzz.toml", "fuzz.toml")
    except InputError:
        return
    # valid but costly set-ups are not what this test is about
    assume(s.camera.width * s.camera.height_px <= 4 * 640 * 480)
    assume(s.timing.control_dt / s.timing.physics_dt <= 1000)
    with tempfile.TemporaryDirectory() as d:
        try:
            res = run(_one_step(s), Path(d) / "out", video=False, progress=False)
        except InputError as exc:
            _clean(exc, "fuzz.toml")
            return
        assert res.summary["steps"] == 1


@profile(25)
@given(any_scenario)
def test_run_command_on_random_scenario_file(data):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "fuzz.toml"
        path.write_text(dumps(data))
        code, err = _cli(["run", str(path), "--duration", "0.03", "--no-video", "--out", f"{d}/out"])
        _clean_exit(code, err)
        if code == 2:
            assert "fuzz.toml" in err


@profile(60)
@given(st.binary(max_size=200) | st.text(max_size=200).map(str.encode))
def test_scenario_file_random_bytes(raw):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "junk.toml"
        path.write_bytes(raw)
        with pytest.raises(InputError) as exc:
            scenario.load(str(path))
        _clean(exc.value, "junk.toml")


@pytest.mark.parametrize("duration", ["1e300", "1e308"])
def test_scenario_absurd_duration_is_bad_input(tmp_path, duration):
    # A duration of more than 1e9 control steps (1e308 s overflows the step
    # count) is reported (exit 2), not run or crashed on.
    code, err = _cli(["run", "paper-sim1", "--duration", duration, "--no-video",
                      "--out", str(tmp_path / "o")])
    _clean_exit(code, err)
    assert code == 2 and "duration" in err


# -- markers JSON (visform track --markers) -----------------------------------------------

MARKERS = {"robots": [{"id": 1, "front": [220, 40, 40], "back": [235, 215, 40]},
                      {"id": 2, "front": [40, 90, 230], "back": [235, 215, 40]}]}


@profile(200)
@given(mutated(MARKERS, json_values) | json_values)
def test_markers_random_json(data):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "markers.json"
        path.write_text(json.dumps(data))
        try:
            robots = load_markers(path)
        except InputError as exc:
            _clean(exc, "markers.json")
            return
        assert len(robots) >= 1


MARKERS_DOTS = {"marker": {"model": "dots", "units": "px", "front_radius": 8, "back_radius": 6, "spacing": 20,
                           "heading_offset": 90, "body_colour": [20, 20, 24]}, **MARKERS}


@profile(100)
@given(mutated(MARKERS_DOTS, json_values))
def test_markers_with_a_model_random_json(data):
    # a marker model that loads also makes a tracker that runs on a frame
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "markers.json"
        path.write_text(json.dumps(data))
        try:
            m = read_markers(path)
        except InputError as exc:
            _clean(exc, "markers.json")
            return
        tracker = make_tracker(m.robots, (160, 120), m.model)
        assert not tracker.update(np.zeros((120, 160, 3), np.uint8)).detected.any()


@profile(40)
@given(st.binary(max_size=100))
def test_markers_random_bytes(raw):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "markers.json"
        path.write_bytes(raw)
        try:
            load_markers(path)
        except InputError as exc:
            _clean(exc, "markers.json")


# -- calibration TOML ---------------------------------------------------------------------

CALIBRATION = {
    "camera": {"homography": [[400.0, 0.0, 319.5], [0.0, -400.0, 239.5], [0.0, 0.0, 1.0]],
               "reprojection_rms_px": 0.2, "points": 54, "source": "board.png"},
    "colours": {"classes": [[220, 40, 40], [235, 215, 40], [40, 90, 230], [40, 200, 60]],
                "radius": 0.16, "min_value": 60},
    "robots": {"1": {"Kv": 0.0119, "Tv": 0.132, "Kphi": 0.17, "Tphi": 0.365},
               "3": {"Kv": 0.0128, "Tv": 0.14, "Kphi": 0.22, "Tphi": 0.4}},
}


@profile(200)
@given(mutated(CALIBRATION))
def test_calibration_random_values(data):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "cal.toml"
        path.write_text(dumps(data))
        try:
            cal = read_calibration(path)
            classes = classes_from_calibration(cal)
        except InputError as exc:
            _clean(exc, "cal.toml")
            return
        assert cal.path.endswith("cal.toml")
        if classes is not None:
            assert classes.lut().shape[0] > 0


@profile(40)
@given(st.binary(max_size=200))
def test_calibration_random_bytes(raw):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "cal.toml"
        path.write_bytes(raw)
        try:
            read_calibration(path)
        except InputError as exc:
            _clean(exc, "cal.toml")


@profile(20)
@given(mutated({"camera": CALIBRATION["camera"], "robots": CALIBRATION["robots"]}))
def test_run_with_random_calibration(data):
    # --calibration feeds the homography (J prior) and the motor models (the
    # controller's belief) into a camera run.
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "cal.toml"
        path.write_text(dumps(data))
        code, err = _cli(["run", "paper-experiment", "--calibration", str(path), "--duration", "0.07",
                          "--no-video", "--out", f"{d}/out"])
        _clean_exit(code, err)


@pytest.fixture(scope="module")
def frames_folder(tmp_path_factory):
    d = tmp_path_factory.mktemp("frames")
    for k in range(2):
        f = sy.floor((160, 120))
        sy.draw_robots(f, np.array([[50.0 + 3 * k, 60.0], [110.0, 50.0]]), np.array([0.2, -1.0]),
                       [((220, 40, 40), (235, 215, 40)), ((40, 90, 230), (235, 215, 40))])
        cv2.imwrite(str(d / f"img_{k}.png"), f)
    return d


@profile(25)
@given(mutated({"colours": CALIBRATION["colours"]}), mutated(MARKERS, json_values))
def test_track_with_random_calibration_and_markers(frames_folder, cal, markers):
    with tempfile.TemporaryDirectory() as d:
        cpath, mpath = Path(d) / "cal.toml", Path(d) / "markers.json"
        cpath.write_text(dumps(cal))
        mpath.write_text(json.dumps(markers))
        code, err = _cli(["track", str(frames_folder), "--markers", str(mpath), "--calibration", str(cpath),
                          "--out", f"{d}/out"])
        _clean_exit(code, err)


# -- formation file (visform track --formation) -------------------------------------------

FORMATION = {"desired": [70, 109, 31, 31, 109, 31], "velocity": [10.0, 8.1], "units": "px", "t0": 0.0,
             "robots": [1, 2, 3]}


@profile(150)
@given(mutated(FORMATION))
def test_formation_file_random_values(data):
    ff = pytest.importorskip("visform.apps.formation_file")
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "form.toml"
        path.write_text(dumps(data))
        try:
            f = ff.read_formation(str(path))
        except InputError as exc:
            _clean(exc, "form.toml")
            return
        assert np.all(np.isfinite(f.at(1.0)))


# -- labelled-frames datasets: meta.json and labels.csv -----------------------------------

META = {"format": "visform-labelled-frames/1", "width": 64, "height": 48, "fps": 30,
        "frame_pattern": "frames/{frame:06d}.png", "video": None,
        "homography": [[400.0, 0.0, 31.5], [0.0, -400.0, 23.5], [0.0, 0.0, 1.0]], "world_units": "m",
        "robots": [{"id": 1, "front": [220, 40, 40], "back": [235, 215, 40]},
                   {"id": 2, "front": [40, 90, 230], "back": [235, 215, 40]}]}
LABELS = ["frame,robot,u,v,heading,visible,x,y,theta",
          "0,1,10.0,20.0,0.5,1,0.1,0.2,0.3", "0,2,30.0,20.0,-0.5,1,0.0,0.0,0.0",
          "1,1,11.0,20.0,0.5,1,0.1,0.2,0.3", "1,2,31.0,20.0,-0.5,0,,,"]
cells = st.sampled_from(["", "nan", "inf", "-1", "0", "1", "2", "99", "1e400", "x", "0.5", "-0", "1,2",
                         '"', "\x00", "é"])


@st.composite
def labels_text(draw):
    lines = [line.split(",") for line in LABELS]
    for _ in range(draw(st.integers(1, 3))):
        r = draw(st.integers(0, len(lines) - 1))
        op = draw(st.sampled_from(["cell", "cell", "drop_cell", "add_cell", "drop_line", "dup_line"]))
        row = lines[r]
        if op == "cell" and row:
            row[draw(st.integers(0, len(row) - 1))] = draw(cells)
        elif op == "drop_cell" and row:
            row.pop(draw(st.integers(0, len(row) - 1)))
        elif op == "add_cell":
            row.append(draw(cells))
        elif op == "drop_line":
            lines.pop(r)
        else:
            lines.insert(r, list(row))
    return "\n".join(",".join(row) for row in lines) + "\n"


def _dataset(d: Path, meta, labels: str) -> Path:
    root = d / "ds"
    (root / "frames").mkdir(parents=True)
    for k in range(2):
        cv2.imwrite(str(root / "frames" / f"{k:06d}.png"), np.full((48, 64, 3), 120, np.uint8))
    (root / "meta.json").write_text(json.dumps(meta))
    (root / "labels.csv").write_text(labels)
    return root


def _read_all(ds) -> None:
    for _ in ds:
        pass


@profile(150)
@given(mutated(META, json_values))
def test_dataset_meta_random_values(meta):
    dataset = pytest.importorskip("visform.io.dataset")
    with tempfile.TemporaryDirectory() as d:
        root = _dataset(Path(d), meta, "\n".join(LABELS) + "\n")
        try:
            _read_all(dataset.read_dataset(root))
        except InputError as exc:
            _clean(exc, str(root))


@profile(150)
@given(labels_text())
def test_dataset_labels_random_rows(text):
    dataset = pytest.importorskip("visform.io.dataset")
    with tempfile.TemporaryDirectory() as d:
        root = _dataset(Path(d), META, text)
        try:
            ds = dataset.read_dataset(root)
        except InputError as exc:
            _clean(exc, "labels.csv")
            return
        assert np.all(np.isfinite(ds.labels.u[ds.labels.visible]))


@profile(15)
@given(mutated(META, json_values), labels_text())
def test_eval_on_random_dataset(meta, text):
    pytest.importorskip("visform.io.dataset")
    with tempfile.TemporaryDirectory() as d:
        root = _dataset(Path(d), meta, text)
        _clean_exit(*_cli(["eval", str(root), "--json"]))


# -- video files ----------------------------------------------------------------------------

@pytest.fixture(scope="module")
def video_bytes(tmp_path_factory):
    """A 10-frame mp4v file's bytes."""
    path = tmp_path_factory.mktemp("video") / "v.mp4"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (64, 48))
    for k in range(10):
        w.write(np.full((48, 64, 3), 20 * k, np.uint8))
    w.release()
    return path.read_bytes()


@profile(40)
@given(st.data())
def test_video_truncated_or_corrupt(video_bytes, data):
    sources = pytest.importorskip("visform.io.sources")
    raw = bytearray(video_bytes)
    op = data.draw(st.sampled_from(["truncate", "flip", "junk"]))
    if op == "truncate":
        raw = raw[:data.draw(st.integers(0, len(raw) - 1))]
    elif op == "flip":
        for _ in range(data.draw(st.integers(1, 20))):
            i = data.draw(st.integers(0, len(raw) - 1))
            raw[i] = data.draw(st.integers(0, 255))
    else:
        raw = bytearray(data.draw(st.binary(max_size=300)))
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / data.draw(st.sampled_from(["v.mp4", "v.avi", "v.mkv", "v.bin"]))
        path.write_bytes(bytes(raw))
        try:
            for _, t, frame in sources.open_source(str(path)):
                assert math.isfinite(t) and frame.dtype == np.uint8
        except InputError as exc:
            _clean(exc, path.name)


# -- files named inside other files are read, never executed ------------------------------

def test_floor_path_is_read_not_executed(tmp_path):
    # effects.floor names a file outside the run: a script that would leave a
    # mark if anything executed it. It is read as an image, found unreadable,
    # and reported; nothing runs.
    mark = tmp_path / "executed"
    script = tmp_path / "floor.py"
    script.write_text(f"open({str(mark)!r}, 'w').write('ran')\n")
    script.chmod(0o755)
    text = scenario.builtin_path("paper-experiment").read_text().replace(
        "[effects]             # mild sensor noise and blur", f"[effects]\nfloor = {json.dumps(str(script))}")
    path = tmp_path / "s.toml"
    path.write_text(text)
    code, err = _cli(["run", str(path), "--duration", "0.03", "--no-video", "--out", str(tmp_path / "o")])
    assert code == 2 and "effects.floor" in err and "floor.py" in err
    assert not mark.exists()


def test_floor_image_outside_the_run_is_used(tmp_path):
    img = tmp_path / "floor.png"
    cv2.imwrite(str(img), np.full((64, 64, 3), (30, 200, 90), np.uint8))
    text = scenario.builtin_path("paper-experiment").read_text().replace(
        "[effects]             # mild sensor noise and blur", f"[effects]\nfloor = {json.dumps(str(img))}")
    path = tmp_path / "s.toml"
    path.write_text(text)
    res = run(scenario.load(str(path)).with_overrides(duration=0.034), tmp_path / "o", video=False,
              progress=False)
    assert res.summary["steps"] == 1


def test_no_pickle_eval_or_exec_of_user_files():
    # Source scan: nothing in the package deserialises with pickle/marshal/shelve,
    # evaluates text, or runs a shell.
    import ast

    banned_calls = {"eval", "exec", "compile", "__import__"}
    banned_modules = {"pickle", "marshal", "shelve", "dill", "yaml", "cloudpickle"}
    root = Path(scenario.__file__).parent
    found = []
    for path in root.rglob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                names = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""]
                found += [f"{path.name}: import {n}" for n in names if n.split(".")[0] in banned_modules]
            if isinstance(node, ast.Call):
                f = node.func
                if isinstance(f, ast.Name) and f.id in banned_calls or (
                        isinstance(f, ast.Attribute) and f.attr in ("system", "popen")
                        and isinstance(f.value, ast.Name) and f.value.id == "os"):
                    found.append(f"{path.name}:{node.lineno}: {ast.unparse(f)}()")
                if any(k.arg == "shell" for k in node.keywords) or any(
                        k.arg == "allow_pickle"
                        and not (isinstance(k.value, ast.Constant) and not k.value.value)
                        for k in node.keywords):
                    found.append(f"{path.name}:{node.lineno}: shell/allow_pickle")
    assert not found, found
