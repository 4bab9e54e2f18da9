"""Calibration: camera homography, colour classes and motor-model identification,
each writing its own table of a calibration TOML file."""
