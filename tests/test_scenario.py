"""Scenario loading and validation (interfaces spec: bad input exits 2 naming file and field)."""

import pytest

from visform.common.errors import InputError
from visform.sim import scenario


def test_builtin_sim1_matches_seed_values():
    s = scenario.load("paper-sim1")
    # Seed section IV: n = 3, k1 = 1, k2 = 1.3, k3 = 2.7, kg = 30 (1-4), 15 (5-6), a = 50.
    assert s.n == 3
    assert list(s.controller.kg) == [30, 30, 30, 30, 15, 15]
    assert s.controller.a == 50
    assert all(list(r.gains) == [1.0, 1.3, 2.7] for r in s.robots)
    assert s.formation.desired.tolist() == [[-0.2, 0.0], [0.2, 0.0], [0.0, 0.3]]


def _sim1_text():
    return scenario.builtin_path("paper-sim1").read_text()


@pytest.mark.parametrize("old,new,field", [
    ("a = 50.0", "a = 0.0", "controller.a"),
    ("a = 50.0", "a = 50.0\nbogus = 1", "controller.bogus"),
    ("kg = [30, 30, 30, 30, 15, 15]", "kg = [30, 30, 30, 30, 15]", "controller.kg"),
    ("kg = [30, 30, 30, 30, 15, 15]", "kg = [30, -30, 30, 30, 15, 15]", "controller.kg[1]"),
    ("gains = [1.0, 1.3, 2.7]", "gains = [1.0, 0.0, 2.7]", "robots[0].gains[1]"),
    ("desired = [-0.2, 0.0, 0.2, 0.0, 0.0, 0.3]", "desired = [0.0, 0.3]", "formation.desired"),
    ("duration = 30.0", "duration = [", "malformed TOML"),
], ids=["a<=0", "unknown-key", "kg-length", "kg-negative", "gain-zero", "desired-length", "malformed"])
def test_bad_scenarios_name_the_field(tmp_path, old, new, field):
    path = tmp_path / "bad.toml"
    path.write_text(_sim1_text().replace(old, new, 1))
    with pytest.raises(InputError) as info:
        scenario.load(str(path))
    assert "bad.toml" in str(info.value) and field in str(info.value)


def test_unknown_scenario_name():
    with pytest.raises(InputError, match="neither a built-in"):
        scenario.load("no-such-scenario")


def test_the_listing_reads_what_load_validates():
    """`visform scenarios` reads each built-in's top-level keys and counts its
    [[robots]] tables without loading it: the same plane, robots and description."""
    from visform.apps.cli import builtin_listing

    rows = builtin_listing()
    assert [r[0] for r in rows] == scenario.builtin_names()
    for name, plane, n, description in rows:
        s = scenario.load(name)
        assert (plane, n, description) == (s.plane, s.n, s.description), name
