"""Vision stage: colour classes, blobs, bar pairing, pose from bars, search
windows. In: BGR frames and the robots' marker colours. Out: per-robot image
measurements (u, v, heading) with a detected flag.

Modules:

- `colours`: `MarkerColours` (id, front RGB, back RGB), `ColourClasses` (one
  lookup table over quantised BGR classifies every marker colour in one pass,
  by normalised chromaticity, so lighting ramps and exposure changes do not
  matter), validation of ``robots`` lists;
- `blobs`: many equal patches labelled by one connected-components call
  (a mosaic), nearest-blob selection, coverage-weighted sub-pixel centroids;
- `tracker`: `Tracker(robots, frame_size, colour_classes=None).update(frame)
  -> Detections(detected, uv, heading)`: bar patches around predicted
  positions, full-frame search for lost robots, unique pairing, edge and
  occlusion handling;
- `evaluate`: the metrics of `visform eval` (`score`, `evaluate`);
- `benchmark`: speed and accuracy against per-colour inRange + connected
  components and against OpenCV's ArUco detector;
- `synthetic`: an independent frame generator (robots in pixels, exact
  supersampled anti-aliasing, ArUco robots, clutter and degradations) for
  tests and benchmarks.
"""
