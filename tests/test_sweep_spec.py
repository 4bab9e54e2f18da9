"""Sweep files: key paths onto the scenarios' TOML, grids and seeded samples
resolved into full scenarios, and bad input stopped before anything runs
(exit 2, one line naming the key). No Dask needed here."""

from __future__ import annotations

import sys
import textwrap
from pathlib import Path

import pytest

from visform.apps.cli import main
from visform.apps.sweep import spec
from visform.apps.sweep.paths import parse_path, set_value, with_value
from visform.common.errors import InputError
from visform.common.tables import load_toml
from visform.sim import scenario


def _write(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def test_paths_reach_the_real_tables():
    data = load_toml(scenario.builtin_path("paper-experiment"))
    out = with_value(data, parse_path("robots[2].motor.Kv", "t"), 0.02, "t")
    out = with_value(out, parse_path("controller.kg[4]", "t"), 33.0, "t")
    out = with_value(out, parse_path("camera.latency_frames", "t"), 3, "t")
    out = with_value(out, parse_path("faults.frame_drops.probability", "t"), 0.25, "t")
    s = spec.check_scenario(out, "paper-experiment.toml", "")
    assert s.robots[2].motor.Kv == 0.02 and s.robots[0].motor.Kv == 0.0119   # 0-based: the third robot
    assert list(s.controller.kg) == [27, 27, 27, 27, 33, 20]
    assert s.camera.latency_frames == 3
    (drops,) = s.faults.faults                 # a [faults.frame_drops] table the base had not
    assert drops.kind == "frame_drops" and drops.params["probability"] == 0.25
    assert data["robots"][2]["motor"]["Kv"] == 0.0128          # the base is untouched

    faults = load_toml(scenario.builtin_path("experiment-faults"))
    set_value(faults, parse_path("faults.frame_drops[0].probability", "t"), 0.7, "t")
    assert faults["faults"]["frame_drops"][0]["probability"] == 0.7


@pytest.mark.parametrize("path, message", [
    ("robots[3].motor.Kv", "robots[3]: no such entry (robots has 3)"),
    ("robots.motor.Kv", "robots is an array of 3: give an index, e.g. robots[0].motor"),
    ("effects.noise_sigma.x", "effects.noise_sigma is a float value, not a table"),
    ("camera[0].fps", "camera is not an array"),
    ("bad key", "is not a key path"),
])
def test_path_errors_name_the_path(path, message):
    data = load_toml(scenario.builtin_path("paper-experiment"))
    with pytest.raises(InputError, match="^t: .*" + message.replace("[", r"\[").replace("]", r"\]")
                       .replace(".", r"\.").replace("(", r"\(").replace(")", r"\)")):
        set_value(data, parse_path(path, "t"), 1.0, "t")


def test_latency_noise_resolves_140_validated_runs():
    sw = spec.load("latency-noise")
    assert (sw.points, len(sw.seeds), len(sw.runs)) == (35, 4, 140)
    assert sw.parameters == ("camera.latency_frames", "effects.noise_sigma")
    assert len({r.key for r in sw.runs}) == 140
    last = sw.runs[-1]
    assert last.values == (6, 20.0) and last.seed == 3
    s = scenario.parse(last.data, "paper-experiment.toml")
    assert (s.camera.latency_frames, s.effects.noise_sigma, s.seed) == (6, 20.0, 3)
    assert s.effects.blur_sigma == 0.6 and s.timing.duration == 30.0   # the rest is paper-experiment's
    # the last key varies fastest, seeds innermost
    assert [r.values for r in sw.runs[:5:4]] == [(0, 0.0), (0, 5.0)]


def test_run_key_is_a_hash_of_the_resolved_scenario():
    a = {"x": 1.0, "t": {"b": [1, 2], "a": "s"}}
    assert spec.run_key(a) == spec.run_key({"t": {"a": "s", "b": [1, 2]}, "x": 1.0})
    assert spec.run_key(a) != spec.run_key({**a, "x": 1.0000000001})


def test_random_sample_is_seeded_and_within_its_ranges(tmp_path):
    text = """
        base = "paper-sim1"
        [random]
        samples = 30
        seed = {seed}
        "controller.a" = {{ uniform = [20.0, 80.0] }}
        "robots[1].motor.Kv" = {{ loguniform = [0.008, 0.016] }}
        "controller.u_max" = {{ integers = [6, 9] }}
        "timing.control_dt" = {{ choice = [0.02, 0.04] }}
    """
    one = spec.load(str(_write(tmp_path, text.format(seed=7), "a.toml")))
    again = spec.load(str(_write(tmp_path, text.format(seed=7), "b.toml")))
    other = spec.load(str(_write(tmp_path, text.format(seed=8), "c.toml")))
    values = [r.values for r in one.runs]
    assert values == [r.values for r in again.runs] and values != [r.values for r in other.runs]
    assert one.seeds == (0,)        # paper-sim1's own seed
    a, kv, umax, dt = zip(*values)
    assert all(20 <= x < 80 for x in a) and all(0.008 <= x < 0.016 for x in kv)
    assert set(umax) <= {6, 7, 8, 9} and len(set(umax)) > 1 and set(dt) == {0.02, 0.04}


def test_unquoted_dotted_keys_and_set(tmp_path):
    sw = spec.load(str(_write(tmp_path, """
        base = "paper-sim1"
        seeds = [3, 5]
        [set]
        duration = 2.0
        controller.u_max = 9.0
        [grid]
        controller.a = [40.0, 60.0]
    """)))
    assert sw.parameters == ("controller.a",) and sw.seeds == (3, 5)
    s = scenario.parse(sw.runs[-1].data, "x.toml")
    assert (s.timing.duration, s.controller.u_max, s.controller.a, s.seed) == (2.0, 9.0, 60.0, 5)


BAD = {
    "unknown key": ('"camera.latency_frmes" = [0, 1]',
                    "grid camera.latency_frmes = 0: paper-experiment.toml: camera.latency_frmes: unknown key"),
    "unknown table": ('"camra.fps" = [30.0]', "camra: unknown key"),
    "empty grid": ('"effects.noise_sigma" = []', "grid effects.noise_sigma: empty list of values"),
    "type mismatch": ('"camera.latency_frames" = [1, 2.5]',
                      "grid camera.latency_frames = 2.5: paper-experiment.toml: camera.latency_frames: "
                      "expected an integer, got 2.5"),
    "out of range": ('"effects.noise_sigma" = [0.0, -5.0]',
                     "grid effects.noise_sigma = -5.0: paper-experiment.toml: effects.noise_sigma: must be >= 0"),
    "vector length": ('"controller.kg" = [[1, 2, 3]]', "controller.kg: expected 6 numbers, got 3"),
    "no such robot": ('"robots[5].motor.Kv" = [0.01]', "grid robots[5].motor.Kv = 0.01: robots[5]: no such entry"),
    "not a list": ('"effects.noise_sigma" = 3.0', "grid effects.noise_sigma: expected a list of values"),
    "seed swept": ("seed = [1, 2]", "grid seed: set the seeds with the top-level `seeds`"),
}


@pytest.fixture
def no_cluster(monkeypatch):
    """The sweep command fails (exit 1, not 2) if it starts any part of a cluster."""
    from visform.apps.sweep import engine

    def started(*args, **kwargs):
        raise AssertionError("a cluster was started for a bad sweep file")

    monkeypatch.setattr(engine, "start_fork_server", started)
    monkeypatch.setattr(engine, "Cluster", started)


@pytest.mark.parametrize("case", list(BAD), ids=list(BAD))
def test_bad_sweeps_exit_2_naming_the_key_before_any_run(tmp_path, capsys, no_cluster, case):
    line, message = BAD[case]
    path = _write(tmp_path, f'base = "paper-experiment"\nseeds = 2\n[set]\nduration = 0.5\n[grid]\n{line}\n')
    out = tmp_path / "out"
    assert main(["sweep", str(path), "--out", str(out), "--workers", "1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("visform: error: s.toml: ") and message in err, err
    assert not out.exists()          # nothing ran, nothing written


BAD_FILES = [
    ('base = "paper-sim1"\n[grid]\n', "grid: empty"),
    ('base = "paper-sim1"\n', "needs exactly one of [grid] or [random]"),
    ('base = "nope"\n[grid]\n"controller.a" = [1.0]\n', "nope: no such file"),
    ('base = "paper-sim1"\nseeds = 0\n[grid]\n"controller.a" = [1.0]\n', "seeds: 0 is outside"),
    ('base = "paper-sim1"\n[set]\nduration = -1.0\n[grid]\n"controller.a" = [1.0]\n',
     "set: paper-sim1.toml: duration: must be > 0"),
    ('base = "paper-sim1"\n[random]\nsamples = 3\n"controller.a" = { normal = [0, 1] }\n',
     "random controller.a.normal: expected one of {uniform | loguniform | integers | choice = [...]}"),
    ('base = "paper-sim1"\n[random]\nsamples = 3\n"controller.a" = { uniform = [5.0, 1.0] }\n',
     "random controller.a.uniform: expected finite [low, high] with low < high"),
    ('base = "paper-sim1"\n[random]\nsamples = 3\n"controller.a" = { uniform = [-5.0, 1.0] }\n',
     "random controller.a = -"),
    ('base = "paper-sim1"\n[success]\nmetric = "speed"\n[grid]\n"controller.a" = [1.0]\n',
     "success.metric: 'speed' is not a metric"),
    ('base = "paper-sim1"\nextra = 1\n[grid]\n"controller.a" = [1.0]\n', "s.toml: extra: unknown key"),
]


@pytest.mark.parametrize("text, message", BAD_FILES)
def test_bad_sweep_files(tmp_path, text, message):
    with pytest.raises(InputError) as exc:
        spec.load(str(_write(tmp_path, text)))
    assert message in str(exc.value)


@pytest.mark.parametrize("text, message", BAD_FILES)
def test_bad_sweep_files_exit_2_before_any_cluster(tmp_path, capsys, no_cluster, text, message):
    path = _write(tmp_path, text)
    for where in ([], ["--workers", "2"], ["--scheduler", "tcp://127.0.0.1:1"]):
        assert main(["sweep", str(path), "--out", str(tmp_path / "out"), *where]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("visform: error: s.toml") and message in err, err
    assert not (tmp_path / "out").exists()


def test_unwritable_out_exits_2_before_any_cluster(tmp_path, capsys, no_cluster):
    path = _write(tmp_path, 'base = "paper-sim1"\n[grid]\n"controller.a" = [40.0]\n')
    (tmp_path / "file").write_text("")
    assert main(["sweep", str(path), "--out", str(tmp_path / "file" / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--out " in err and "cannot write there" in err, err


def test_list_and_missing_dask(capsys, monkeypatch):
    assert main(["sweep", "--list"]) == 0
    assert "latency-noise" in capsys.readouterr().out
    monkeypatch.setitem(sys.modules, "distributed", None)      # as if the extra were not installed
    from visform.apps.sweep import engine

    with pytest.raises(InputError, match=r"needs Dask distributed, which is not installed: "
                                         r"pip install 'visform\[sweep\]'"):
        engine.distributed()


def test_results_table_round_trip_and_foreign_rows(tmp_path):
    from visform.apps.sweep.table import ResultsTable

    sw = spec.load(str(_write(tmp_path, """
        base = "paper-sim1"
        seeds = 2
        [grid]
        "controller.a" = [40.0, 60.0]
    """)))
    path = tmp_path / "results.csv"
    table = ResultsTable(path, sw)
    table.record(sw.runs[2].key, {"status": "ok", "error": "", "settle_time": 0.1 + 0.2, "steps": 5,
                                  "faults01.push.recovery_s": None, "wall_time_s": 1.5})
    table.record(sw.runs[0].key, {"status": "error", "error": "ValueError: x"})
    table.record(sw.runs[1].key, {"status": "lost", "error": "KilledWorker: y"})
    table.write()
    text = path.read_text()
    assert text.splitlines()[0] == ("controller.a,seed,key,status,error,settle_time,steps,"
                                    "faults01.push.recovery_s,wall_time_s")
    assert f"60.0,0,{sw.runs[2].key},ok,,0.30000000000000004,5,,1.5" in text   # shortest round trip
    again = ResultsTable(path, sw)
    assert again.done(sw.runs[0].key) and again.done(sw.runs[2].key)
    assert not again.done(sw.runs[1].key)            # lost: run again on resume
    again.record(sw.runs[1].key, {"status": "lost", "error": "KilledWorker: y"})
    again.write()
    assert path.read_text() == text

    other = spec.load(str(_write(tmp_path, 'base = "paper-sim1"\n[grid]\n"controller.a" = [45.0]\n',
                                 "other.toml")))
    with pytest.raises(InputError, match="3 of its rows are runs this sweep does not have"):
        ResultsTable(path, other)
