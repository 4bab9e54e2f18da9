"""Fault injection: the `[faults]` table, the injector's pieces, and
the fault matrix -- each fault on the seed's experiment (camera in the loop),
with its measured recovery asserted against a stated bound.

The matrix starts the robots on the desired formation (through the true
camera, headings along the formation's motion) so that each run is short: the
loop has settled to a deviation of about 0.3 px by t = 2 s, when the fault
begins. Recovery (as `visform.sim.faults` defines it): seconds after the fault
ends until the largest distance of a robot from its desired position is back
within 2 px through the true camera and stays there to the end of the run.
The bounds are the recoveries measured here (seeded, deterministic) with
about 40 % margin; see the table in the module's report.
"""

from __future__ import annotations

import csv
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from visform.camera.homography import unproject
from visform.common.errors import InputError
from visform.common.tables import Table
from visform.sim import scenario
from visform.sim.camera_sensing import simulated_camera
from visform.sim.faults.camera import DeliveryFaults, SceneFaults
from visform.sim.faults.recovery import deviation, recovery_time, true_deviations
from visform.sim.faults.spec import FaultsSpec
from visform.sim.faults.world import box_gap, pursuit_voltages
from visform.session.driver import run
from visform.sim.safety import guard_voltages
from visform.world import World

# -- helpers ----------------------------------------------------------------------------------


def near_formation(duration: float, faults: dict, name: str = "paper-experiment"):
    """`name` with the robots started at rest on their desired positions (image
    plane: mapped through the true camera; headings along the formation's
    velocity) and `faults` as its [faults] table."""
    s = scenario.load(name)
    f = s.formation
    if s.plane == "image":
        H = s.camera.homography()
        xy = unproject(H, f.desired)
        ahead = unproject(H, f.desired + f.velocity) - xy
    else:
        xy, ahead = f.desired, np.broadcast_to(f.velocity, f.desired.shape)
    phi = np.arctan2(ahead[:, 1], ahead[:, 0]) if np.any(f.velocity) else np.zeros(s.n)
    robots = tuple(replace(r, pose=np.array([*p, a])) for r, p, a in zip(s.robots, xy, phi))
    return replace(s, robots=robots, timing=replace(s.timing, duration=duration),
                   faults=parse_faults(faults, s))


def parse_faults(table: dict, s) -> FaultsSpec:
    """The ``[faults]`` table `table` as scenario `s`'s file would give it."""
    return FaultsSpec.from_table(Table(table, f"{Path(s.source).name}: faults"), s.plane,
                                 [r.id for r in s.robots], s.controller.u_max)


class Frames:
    """A frame source that returns the frames it is given, one per capture."""

    def __init__(self, frames):
        self.frames = iter(frames)

    def capture(self, t):
        return next(self.frames)

    def close(self):
        pass


def log_rows(d: Path) -> list[dict]:
    with (d / "log.csv").open() as fh:
        return list(csv.DictReader(fh))


def column(rows, name):
    return np.array([float(r[name]) if r[name] != "" else np.nan for r in rows])


def _scenario(faults, plane="image"):
    return near_formation(5.0, faults, "paper-experiment" if plane == "image" else "paper-sim1")


# -- parsing ----------------------------------------------------------------------------------

def test_parse_every_kind_with_defaults():
    s = _scenario({
        "tolerance": 1.5,
        "occlusion": {"robot": 2, "t_on": 1.0, "t_off": 2.0},          # a single table counts as one
        "frame_drops": [{"probability": 0.2}],
        "latency": [{"frames": 3, "t_on": 1.0}],
        "noise": [{"sigma": 10.0, "t_on": 1.0, "t_off": 1.5}],
        "lighting": [{"gain": 0.5, "t_on": 2.0}],
        "push": [{"robot": 1, "t": 1.0, "impulse": [0.1, 0.0], "frame": "robot"}],
        "motor": [{"robot": 3, "kv_scale": 0.5}],
        "collision": [{"robot": 1, "into": 2, "t_on": 1.0}],
    })
    spec = s.faults
    assert spec.tolerance == 1.5
    by = {f.kind: f for f in spec.faults}
    assert by["occlusion"].robot == 1 and by["occlusion"].params["margin"] == 8.0   # robot id 2 -> index 1
    assert by["frame_drops"].t_on == 0.0 and by["frame_drops"].t_off == float("inf")
    assert by["push"].t_on == by["push"].t_off == 1.0
    assert by["motor"].params == {"kv_scale": 0.5, "kphi_scale": 1.0}
    assert by["collision"].t_off == 4.0                          # default: t_on + 3 s
    assert by["collision"].params["voltage"] == s.controller.u_max
    assert by["collision"].record(tuple(r.id for r in s.robots))["into"] == 2


@pytest.mark.parametrize("table, message", [
    ({"push": [{"robot": 7, "t": 1.0, "impulse": [0.1, 0.0]}]}, "faults.push[0].robot: no robot with id 7"),
    ({"frame_drops": [{"probability": 1.5}]}, "faults.frame_drops[0].probability: must be <= 1"),
    ({"noise": [{"sigma": 5.0, "t_on": 2.0, "t_off": 1.0}]}, "faults.noise[0].t_off: must be > t_on"),
    ({"latency": [{"frames": 0}]}, "faults.latency[0].frames: 0 is outside"),
    ({"occlusion": [{"robot": 1}]}, "faults.occlusion[0].t_on: missing"),
    ({"collision": [{"robot": 1, "into": 1, "t_on": 0.0}]}, "faults.collision[0].into: a robot cannot"),
    ({"collision": [{"robot": 1, "into": 2, "t_on": 0.0, "voltage": 50.0}]}, "voltage: must be <= 12"),
    ({"push": [{"robot": 1, "t": 1.0, "impulse": [100.0, 0.0]}]}, "impulse: at most 10 N s"),
    ({"lighting": [{"gain": 1.2, "t_on": 0.0, "colour": [1, 2, 3]}]},
     "faults.lighting[0].colour: unknown key"),
    ({"smoke": [{"t_on": 0.0}]}, "faults.smoke: unknown key"),
    ({"motor": "weak"}, "faults.motor: expected a non-empty array of tables"),
])
def test_parse_errors_name_file_and_field(table, message):
    with pytest.raises(InputError) as exc:
        _scenario(table)
    assert "paper-experiment.toml: " in str(exc.value) and message in str(exc.value)


def test_camera_fault_on_world_plane_is_rejected():
    with pytest.raises(InputError, match="paper-sim1.toml: faults.occlusion: a camera fault needs an image"):
        _scenario({"occlusion": [{"robot": 1, "t_on": 0.0}]}, plane="world")


def test_bad_faults_table_is_exit_2_before_the_run(tmp_path, capsys):
    from visform.apps.cli import main

    text = (scenario.builtin_path("paper-sim1").read_text()
            + "\n[[faults.push]]\nrobot = 1\nt = -1.0\nimpulse = [0, 0]\n")
    path = tmp_path / "bad.toml"
    path.write_text(text)
    assert main(["run", str(path), "--no-video", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err == "visform: error: bad.toml: faults.push[0].t: must be >= 0, got -1\n"
    assert not (tmp_path / "o" / "log.csv").exists()


# -- pure pieces --------------------------------------------------------------------------------

def test_guard_voltages_counts():
    u = np.array([[1.0, np.nan], [13.0, -np.inf], [-12.5, 12.0]])
    out, bad, over = guard_voltages(u, 12.0)
    np.testing.assert_array_equal(out, [[1.0, 0.0], [12.0, 0.0], [-12.0, 12.0]])
    assert (bad, over) == (2, 2)


def test_box_gap_closed_forms():
    sq = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    assert box_gap(sq, sq + [3.0, 0.0]) == pytest.approx(2.0)          # side by side, 2 apart
    assert box_gap(sq, sq + [0.5, 0.5]) == pytest.approx(-0.5)         # overlapping by 0.5
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    diamond = (sq - 0.5) @ np.array([[c, s], [-s, c]]) + [0.5 + 0.5 + np.sqrt(0.5) + 0.25, 0.5]
    assert box_gap(sq, diamond) == pytest.approx(0.25)                 # corner 0.25 from the face


def test_pursuit_turns_toward_and_drives_at_the_target():
    me = np.array([0.0, 0.0, 0.0])
    uR, uL = pursuit_voltages(me, np.array([1.0, 0.0]), 8.0)
    assert uR == uL == 8.0                                               # dead ahead: straight on
    uR, uL = pursuit_voltages(me, np.array([0.0, 1.0]), 8.0)
    assert uR > uL and uR + uL == pytest.approx(0.0, abs=1e-9)           # to the left: turn CCW on the spot
    uR, uL = pursuit_voltages(me, np.array([0.0, -1.0]), 8.0)
    assert uR < uL


def test_recovery_time_definition():
    t = np.arange(10.0)
    dev = np.array([0, 0, 5, 5, 3, 1, 1, 2.5, 1, 1.0])
    assert recovery_time(t, dev, 2.0, 10.0, 2.0) == 6.0      # last out at t = 7, back at t = 8
    assert recovery_time(t, dev, 8.0, 10.0, 2.0) == 0.0      # never out after t = 8
    assert recovery_time(t, dev, 2.0, 9.0, 2.0) == 6.0       # the next fault at 9: back at 8 counts
    assert recovery_time(t, dev, 2.0, 8.0, 2.0) is None      # next fault at 8: out on its last step
    assert recovery_time(t, dev, 2.0, 4.0, 2.0) is None      # still out at the window's end
    assert deviation(np.zeros((2, 3, 2)), np.ones((2, 3, 2))).tolist() == [np.sqrt(2)] * 2


def test_drops_seeded_and_at_the_configured_rate():
    s = _scenario({"frame_drops": [{"probability": 0.3}]})

    def drops(sc):
        source, dropped = simulated_camera(sc, World.from_scenario(sc))
        return [source.capture(k / 30) is None for k in range(3000)], dropped

    got, dropped = drops(s)
    assert got == drops(s)[0]                                  # same seed, same drops
    # Binomial(3000, 0.3): mean 900, sd 25; 4 sd
    assert abs(sum(got) - 900) < 100 and dropped[0] == sum(got)
    assert got != drops(replace(s, seed=s.seed + 1))[0]


def test_latency_delivers_the_frame_k_steps_old():
    s = _scenario({"latency": [{"frames": 3, "t_on": 1.0, "t_off": 2.0}]})
    source = DeliveryFaults(Frames(np.full((90, 2, 2, 3), np.arange(90)[:, None, None, None], np.uint8)),
                            s.faults, np.random.default_rng(0))
    seen = [int(source.capture(k / 30)[0, 0, 0]) for k in range(90)]
    assert seen[:30] == list(range(30))                       # before the window: no delay
    assert seen[30:60] == [k - 3 for k in range(30, 60)]      # in it: 3 frames old
    assert seen[60:] == list(range(60, 90))                   # after: back to the newest


def test_camera_effects_change_only_what_they_should():
    s = _scenario({"occlusion": [{"robot": 1, "t_on": 0.0, "t_off": 1.0, "colour": [10, 20, 30]}],
                   "lighting": [{"gain": 0.5, "t_on": 2.0}],
                   "noise": [{"sigma": 20.0, "t_on": 3.0, "t_off": 4.0}]})
    frame = np.full((480, 640, 3), 100, np.uint8)
    inj = SceneFaults(Frames([frame] * 10), s.faults, World.from_scenario(s), s.camera.homography(),
                      np.random.default_rng(0))
    occluded = inj.capture(0.5)
    changed = np.any(occluded != frame, axis=2)
    uv = s.formation.desired[0]                                # robot 1 sits on its desired position
    assert np.all(occluded[int(uv[1]), int(uv[0])] == [30, 20, 10])    # BGR of RGB (10, 20, 30)
    other = s.formation.desired[1].astype(int)
    assert changed.sum() < 60 * 60 and not changed[other[1], other[0]]
    assert inj.capture(1.5) is frame              # nothing active: the same array
    assert np.all(inj.capture(2.5) == 50)         # lighting x 0.5
    noisy = inj.capture(3.5).astype(float)
    assert np.std(noisy - 50) == pytest.approx(20.0, rel=0.05)  # sigma 20 on top of the dimmed frame


# -- the fault matrix ------------------------------------------------------------------------------

# id: ([faults] table, run duration s, recovery bound s). Faults start at t = 2 s.
MATRIX = {
    "occlusion": ({"occlusion": [{"robot": 2, "t_on": 2.0, "t_off": 3.5}]}, 12.0, 6.0),
    "frame_drops": ({"frame_drops": [{"probability": 0.5, "t_on": 2.0, "t_off": 5.0}]}, 8.0, 1.0),
    "frame_drops_heavy": ({"frame_drops": [{"probability": 0.9, "t_on": 2.0, "t_off": 5.0}]}, 13.0, 6.0),
    "latency": ({"latency": [{"frames": 5, "t_on": 2.0, "t_off": 5.0}]}, 8.0, 2.0),
    "noise_burst": ({"noise": [{"sigma": 40.0, "t_on": 2.0, "t_off": 3.0}]}, 9.0, 3.5),
    "lights_off": ({"lighting": [{"gain": 0.3, "t_on": 2.0, "t_off": 3.0}]}, 10.0, 4.5),
    "lighting_step": ({"lighting": [{"gain": 1.6, "t_on": 2.0}]}, 7.0, 1.0),
    # push and collision: the robust (gated) Jacobians; measured 4.4 s and 12.1 s (the
    # plain RLS: 7.1 s and 24 s); with J fixed at the truth: 4.4 s and 12.4 s
    "push": ({"push": [{"robot": 1, "t": 2.0, "impulse": [0.08, 0.0], "frame": "robot"}]}, 13.0, 5.0),
    "weak_motors": ({"motor": [{"robot": 3, "t_on": 2.0, "kv_scale": 0.6, "kphi_scale": 0.6}]}, 10.0, 6.0),
    "collision": ({"collision": [{"robot": 1, "into": 2, "t_on": 2.0}]}, 34.0, 17.0),
}
SLOW = {"collision"}


def _matrix_params():
    return [pytest.param(k, marks=pytest.mark.slow, id=k) if k in SLOW else pytest.param(k, id=k)
            for k in MATRIX]


@pytest.fixture(scope="module")
def matrix_runs(tmp_path_factory):
    cache = {}

    def get(key):
        if key not in cache:
            faults, duration, _ = MATRIX[key]
            d = tmp_path_factory.mktemp(key)
            cache[key] = (run(near_formation(duration, faults), d, video=False, progress=False), d)
        return cache[key]
    return get


@pytest.mark.parametrize("key", _matrix_params())
def test_fault_matrix_recovers_within_bound(matrix_runs, key):
    res, d = matrix_runs(key)
    sm = res.summary
    faults, duration, bound = MATRIX[key]
    (rec,) = sm["faults"]
    kind = next(iter(faults))
    assert rec["kind"] == kind and rec["tolerance"] == 2.0 and rec["units"] == "px"
    assert rec["deviation_before"] < 0.5                       # settled when the fault began
    # expected behaviour: voltages finite and within the limit, nothing for the last guard
    rows = log_rows(d)
    u = np.array([[float(r[f"u{s}{i}"]) for i in (1, 2, 3) for s in "RL"] for r in rows])
    assert len(rows) == sm["steps"] == round(duration * 30)
    assert np.all(np.isfinite(u)) and np.max(np.abs(u)) <= 12.0
    assert sm["voltage_guard"] == {"nonfinite": 0, "clipped": 0}
    # the formation converges again, within the bound, and stays
    assert rec["recovery_s"] is not None, rec
    assert rec["recovery_s"] <= bound, rec
    sc = res_scenario(key)
    dev = true_deviations(column(rows, "t"), _truth(rows), sc.formation,
                          sc.camera.homography() if sc.plane == "image" else None)
    assert dev[-1] <= 2.0 and np.all(dev[column(rows, "t") >= rec["end"] + rec["recovery_s"]] <= 2.0)
    # the record in summary.json is the same
    assert json.loads((d / "summary.json").read_text())["faults"][0]["recovery_s"] == rec["recovery_s"]


def res_scenario(key):
    faults, duration, _ = MATRIX[key]
    return near_formation(duration, faults)


def _truth(rows):
    return np.stack([np.column_stack([column(rows, f"x{i}"), column(rows, f"y{i}"), column(rows, f"phi{i}")])
                     for i in (1, 2, 3)], axis=1)


def test_occlusion_coasts_then_holds_and_stops_the_hidden_robot(matrix_runs):
    # Robot 2 is hidden for 1.5 s (45 frames): it coasts (flagged) on every one;
    # its estimate is extrapolated for max_coast = 0.5 s, then held, and the
    # robot is stopped (0 V) rather than driven blind; the others are not touched.
    res, d = matrix_runs("occlusion")
    rec = res.summary["faults"][0]
    assert rec["frames_coasted"] == 45 and res.summary["coasting_frames"] == [0, 45, 0]
    rows = log_rows(d)
    t = column(rows, "t")
    window = (t >= 2.0 - 1e-9) & (t < 3.5 - 1e-9)
    mu = column(rows, "mu2")[window]
    assert np.all(np.isfinite(mu))                               # the controller had an estimate throughout
    assert np.ptp(mu[:14]) > 1.0                                 # extrapolated while coasting (12.9 px/s)
    assert np.ptp(mu[16:]) == 0.0                                # then held
    # extrapolated for max_coast = 0.5 s (15 frames), stopped for the other 30
    assert rec["frames_stopped"] == 30
    stopped = np.nonzero(window)[0][15:]
    assert np.all(column(rows, "uR2")[stopped] == 0.0) and np.all(column(rows, "uL2")[stopped] == 0.0)
    assert np.all(column(rows, "uR2")[np.nonzero(window)[0][:15]] != 0.0)
    assert np.all(np.abs(column(rows, "uR1")[stopped]) > 0)     # robot 1 still controlled


def test_frame_drops_coast_every_robot_on_every_dropped_frame(matrix_runs):
    res, _ = matrix_runs("frame_drops")
    rec = res.summary["faults"][0]
    # 90 frames at p = 0.5: Binomial mean 45, sd 4.7
    assert 30 <= rec["frames_dropped"] <= 60
    assert rec["frames_coasted"] == [rec["frames_dropped"]] * 3
    assert res.summary["frames"] == res.summary["steps"]         # the camera saw every frame


def test_collision_happens(tmp_path):
    # The runaway reaches robot 2 and pushes it for `hold` = 0.3 s; then it is
    # released to the controller (recovery: the slow matrix case).
    s = near_formation(5.0, MATRIX["collision"][0])
    rec = run(s, tmp_path, video=False, progress=False).summary["faults"][0]
    assert rec["contact"] is True and 2.0 < rec["t_contact"] < 4.0 and rec["min_gap_m"] <= 1e-3
    assert rec["end"] == pytest.approx(rec["t_contact"] + 0.3, abs=1 / 30 + 1e-9)   # released after `hold`


def test_overexposed_marker_is_lost_and_its_robot_stopped(tmp_path):
    # Light doubled for good: robot 2's blue marker saturates and the tracker
    # loses it (the nominal colour classes no longer fit; recalibrating colours
    # would). The loop does not drive it blind: it is stopped and stays put,
    # while the formation (moving at 12.9 px/s) goes on without it.
    s = near_formation(8.0, {"lighting": [{"gain": 2.0, "t_on": 2.0}]})
    res = run(s, tmp_path, video=False, progress=False)
    rows = log_rows(tmp_path)
    stopped = np.array(res.summary["stopped_frames"])
    assert stopped[1] > 60 and stopped[0] == stopped[2] == 0
    last = slice(-stopped[1] + 15, None)                      # once it has braked (Tv = 0.13 s)
    x, y = column(rows, "x2")[last], column(rows, "y2")[last]
    assert np.hypot(np.ptp(x), np.ptp(y)) < 1e-3              # stays within 1 mm
    assert np.all(column(rows, "uR2")[last] == 0.0)
    assert res.summary["faults"][0]["recovery_s"] is None    # an honest record: not recovered


def test_world_plane_push_recovers_within_1cm(tmp_path):
    # The seed's first simulation (ideal sensing, static triangle), robot 1
    # kicked forward by 0.1 N s at 1 s: back within 1 cm in 6.0 s (measured);
    # bound 8 s.
    s = near_formation(11.0, {"push": [{"robot": 1, "t": 1.0, "impulse": [0.1, 0.0], "frame": "robot"}]},
                       "paper-sim1")
    res = run(s, tmp_path, video=False, progress=False)
    rec = res.summary["faults"][0]
    assert rec["tolerance"] == 0.01 and rec["units"] == "m"
    assert rec["peak_deviation"] > 0.03                       # the push moved it (0.33 m/s for ~Tv)
    assert rec["recovery_s"] is not None and rec["recovery_s"] <= 8.0
    assert res.summary["max_abs_voltage"] <= 12.0


def test_faults_are_deterministic(tmp_path):
    faults = {"frame_drops": [{"probability": 0.5, "t_on": 0.5}], "noise": [{"sigma": 20.0, "t_on": 0.5}]}
    s = near_formation(1.5, faults)
    run(s, tmp_path / "a", video=False, progress=False)
    run(s, tmp_path / "b", video=False, progress=False)
    assert (tmp_path / "a" / "log.csv").read_bytes() == (tmp_path / "b" / "log.csv").read_bytes()


def test_builtin_fault_demo_parses():
    s = scenario.load("experiment-faults")
    faults, tol = s.faults.faults, s.faults.tolerance
    assert [f.kind for f in faults] == ["occlusion", "frame_drops", "noise", "lighting", "push", "latency",
                                        "motor"]                          # in order of t_on
    assert tol == 2.0


@pytest.mark.slow
def test_builtin_fault_demo_recovers_from_every_fault(tmp_path):
    # Seven faults in one 36 s run; measured recoveries 2.5 s (occlusion), 3.8 s
    # (push; 3.9 s with J fixed at the truth), 5.3 s (weak motors), 0 for the rest;
    # bound 7 s each.
    res = run(scenario.load("experiment-faults"), tmp_path, video=False, progress=False)
    sm = res.summary
    assert len(sm["faults"]) == 7
    for rec in sm["faults"]:
        assert rec["recovery_s"] is not None and rec["recovery_s"] <= 7.0, rec
    assert sm["voltage_guard"] == {"nonfinite": 0, "clipped": 0} and sm["max_abs_voltage"] <= 12.0
