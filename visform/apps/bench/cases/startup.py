"""`startup.*`: the start-up of the commands in fresh interpreters
(measured by ``visform.apps.bench.startup``)."""

from __future__ import annotations

from visform.apps.bench.harness import Budget, Figure, case

@case("startup")
def _start_up(b: Budget) -> list[Figure]:
    from visform.apps.bench.startup import start_up
    return start_up(b)
