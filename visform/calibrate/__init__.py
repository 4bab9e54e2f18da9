"""Calibration: camera homography, lens distortion, colour classes and
motor-model identification, each writing its own table of a calibration TOML
file.

Modules: ``file`` (the calibration file), ``camera`` (homography and lens from
points or a chessboard), ``plumbline`` (distortion from straight lines),
``colours`` (colour classes from frames), ``marks`` (a robot's marks found by
the marker model's shape), ``dynamics`` (motor models from a step response)."""
