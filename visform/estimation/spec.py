"""The ``[estimation]`` table of a scenario: pose-filter gains, track rules and
the Jacobian estimator's settings, validated once.

```toml
[estimation]
max_coast = 0.5                 # s a missed robot is extrapolated before its track goes stale
jv_prior = 400.0                # optional prior, px/m (default: the homography's local scale)
jphi_prior = -1.0               # optional prior (default: from the homography)
[estimation.position]           # gain rule for u, v (see alphabeta.GainRule)
rule = "critical"
theta = 0.7
[estimation.heading]            # gain rule for the image heading
rule = "critical"
theta = 0.8
[estimation.jacobian]           # see jacobian.JacobianSettings
method = "rls"
forgetting = 0.985
```
"""

from __future__ import annotations

from dataclasses import dataclass, field

from visform.common.errors import InputError
from visform.common.tables import Table
from visform.estimation.alphabeta import GainRule, PoseFilter
from visform.estimation.jacobian import JacobianSettings


@dataclass(frozen=True)
class EstimationSpec:
    position: GainRule = GainRule(rule="critical", theta=0.7)
    heading: GainRule = GainRule(rule="critical", theta=0.8)
    max_coast: float = 0.5
    jacobian: JacobianSettings = field(default_factory=JacobianSettings)
    jv_prior: float | None = None
    jphi_prior: float | None = None

    @classmethod
    def from_table(cls, t: Table) -> "EstimationSpec":
        d = cls()
        spec = cls(
            position=GainRule.from_table(t.table("position"), d.position),
            heading=GainRule.from_table(t.table("heading"), d.heading),
            max_coast=t.float("max_coast", d.max_coast, nonnegative=True),
            jacobian=JacobianSettings.from_table(t.table("jacobian")),
            jv_prior=t.float("jv_prior", None, positive=True),
            jphi_prior=t.float("jphi_prior", None),
        )
        t.done()
        if spec.jphi_prior == 0.0:
            raise InputError(f"{t.where}.jphi_prior: must be nonzero (its sign is the image's handedness)")
        return spec

    def pose_filter(self, n: int, dt: float) -> PoseFilter:
        return PoseFilter.from_rules(n, dt, self.position, self.heading, self.max_coast)
