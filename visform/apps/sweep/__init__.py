"""`visform sweep`: robustness studies, many closed-loop runs of one base
scenario over a grid or a random sample of its keys, on Dask distributed.

spec (the sweep file, key paths, every run resolved and validated first) ->
engine (one Dask task per run: worker.run_task) -> table (results.csv,
resumable by run key) -> figures (metric against a parameter, heat maps,
summary.md).
"""
