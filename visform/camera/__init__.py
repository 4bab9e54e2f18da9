"""Camera stage: world-to-image homography (pure functions), the renderer of
synthetic BGR frames and its image effects. In: true poses (n, 3). Out: frames
(H, W, 3) uint8 and projected labels.

- `spec`: CameraSpec (pose or matrix -> homography), EffectsSpec (the marker
  geometry is shared: `visform.common.specs.MarkerGeometry`).
- `homography`: project / unproject points and headings, Jacobian, J_v
  (`local_scale`) and J_phi (`heading_rate_scale`), world <-> ideal pixels.
- `lens`: OpenCV's standard and fisheye distortion models (distort /
  undistort points and poses, remap maps) and `Lens`; raw <-> ideal pixels.
- `render`: `Renderer(camera, markers, colours, effects, seed, arena)` with
  `render(poses, t)` and `labels(poses, t)`.
- `raster`, `scene`, `effects`: sub-pixel AA drawing, the static floor and
  distractors, the image effects.
- `poles`: poles that push robots about (occluders following robots over
  stretches of frames), for datasets.
- `codec`: a real 4:2:0 video round trip (H.264 / HEVC through PyAV, mp4v
  through OpenCV): the frames a user's `visform track` would see.
- `board`: a chessboard lying on the floor or held in front of the camera
  (geometry, texture, its image through the lens), for calibration."""
