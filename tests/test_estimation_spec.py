"""The [estimation] table: defaults, overrides, and errors naming the field."""

import pytest

from visform.common.errors import InputError
from visform.common.tables import Table
from visform.estimation.alphabeta import gains_critically_damped
from visform.estimation.spec import EstimationSpec


def test_defaults_and_overrides():
    spec = EstimationSpec.from_table(Table({}, "s.toml: estimation"))
    f = spec.pose_filter(3, 1 / 30)
    # Defaults: critically damped, theta 0.7 on position and 0.8 on heading.
    g7, h7 = gains_critically_damped(0.7)
    g8, h8 = gains_critically_damped(0.8)
    assert f.gh.g.tolist() == pytest.approx([g7, g7, g8]) and f.gh.h.tolist() == pytest.approx([h7, h7, h8])
    spec = EstimationSpec.from_table(Table(
        {"max_coast": 0.2, "position": {"rule": "benedict-bordner", "g": 0.4},
         "jacobian": {"forgetting": 0.99}, "jv_prior": 350.0, "jphi_prior": -1.0}, "s.toml: estimation"))
    assert spec.max_coast == 0.2 and spec.jacobian.forgetting == 0.99
    assert spec.pose_filter(2, 0.05).gh.h[0] == pytest.approx(0.16 / 1.6)
    assert (spec.jv_prior, spec.jphi_prior) == (350.0, -1.0)


@pytest.mark.parametrize("data,field", [
    ({"jphi_prior": 0.0}, "estimation.jphi_prior"),
    ({"jacobian": {"method": "kalman"}}, "estimation.jacobian.method"),
    ({"heading": {"bogus": 1}}, "estimation.heading.bogus"),
    ({"max_coast": -1.0}, "estimation.max_coast"),
], ids=["jphi0-zero", "method", "unknown-key", "max-coast"])
def test_bad_fields_are_named(data, field):
    with pytest.raises(InputError, match=field.replace(".", r"\.")):
        EstimationSpec.from_table(Table(data, "s.toml: estimation"))
