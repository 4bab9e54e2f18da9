"""The commands: the `visform` CLI and what each subcommand runs (run, track,
eval, dataset make, bench)."""
