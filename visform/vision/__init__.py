"""Vision stage: colour classes, blobs, mark pairing, pose from the marks,
search windows. In: BGR frames, the robots' marker colours and the marker
model (bars, dots, halves). Out: per-robot image measurements (u, v,
heading) with a detected flag.

Modules:

- `colours`: `MarkerColours` (id, front RGB, back RGB), `ColourClasses` (one
  lookup table over quantised BGR classifies every marker colour in one pass,
  by normalised chromaticity, so lighting ramps and exposure changes do not
  matter), validation of ``robots`` lists;
- `blobs`: many equal patches labelled by one connected-components call
  (a mosaic), nearest-blob selection, coverage-weighted sub-pixel centroids;
- `chroma`: the chroma siting offset of 4:2:0 video, measured online from
  marks with luma contrast (chroma minus luma centroid) and taken off every
  mark centroid, so positions stay unbiased under compressed video;
- `tracker`: `Tracker(robots, frame_size, colour_classes=None, params=...,
  marker=None, px_per_unit=None, roi=None, mirrored=False).update(frame) ->
  Detections(detected, uv, heading)`: mark patches around predicted
  positions, full-frame search for lost robots, unique pairing, clutter
  rejection, edge and occlusion handling;
- `tracker_setup`: the tracker for a marker model seen through a camera
  view (`make_tracker`, `tracker_options`): the marks' size in px
  (`px_per_unit`) and the view's handedness (`mirrored`) from a homography;
- `explain`: why the tracker did not find a robot (`visform track
  --explain`): the first of its acquisition stages that loses it;
- `synthetic`: an independent frame generator (robots in pixels, exact
  supersampled anti-aliasing, ArUco robots, clutter and degradations) for
  tests and benchmarks.

(The metrics of `visform eval` are in `visform.apps.evaluate`, the tracker's
benchmarks in `visform.apps.bench`.)
"""
