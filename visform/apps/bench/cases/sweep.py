"""`sweep.*`: sweeps on Dask (measured by ``visform.apps.bench.sweep``)."""

from __future__ import annotations

from visform.apps.bench.harness import Budget, Figure, Skipped, case

@case("sweep")
def _sweep(b: Budget) -> list[Figure | Skipped]:
    from visform.apps.bench.sweep import all_figures
    return all_figures(b)
