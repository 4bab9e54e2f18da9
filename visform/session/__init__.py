"""Session layer: between the loop's stages and the commands.

- `resolver`: :func:`resolve` reads a scenario, a calibration file, a
  markers file, a region of interest and a frame source's description into
  one :class:`visform.common.rig.Rig` (the only reader of those files);
- `driver`: :func:`drive` owns a run's lifecycle (stop signals, progress, the
  step loop, the atomic summary, figures) for every command; :func:`run`
  resolves, assembles and drives a simulated run;
- `track`: :func:`track`, a video or dataset through the perception into
  poses.csv (what ``visform track`` runs).
"""
