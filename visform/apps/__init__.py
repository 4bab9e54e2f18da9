"""The commands: the `visform` CLI (`cli`) and what each subcommand runs
(`run`, `track`, `evaluate`, `dataset_make`, `rig`, `bench`). Each is a thin
composition of the layers below."""
