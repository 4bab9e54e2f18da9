"""The commands: the `visform` CLI (`cli`) and what each subcommand runs
(`run`, `track`, `evaluate`, `dataset_make`, `rig`, `live` (with `live_ssl` for
an ssl:// source), `view`, `sweep`, `bench`; `formation_file` reads the formation files of `track` and `live`).
Each is a thin composition of the layers below."""
