"""Input and output: frame sources (video, image folder, dataset, camera,
stream), markers files, run logs, labelled-frames datasets, and the robots'
wire link.

Modules: ``sources`` (frame sources), ``read_ahead`` (decoding in a thread
ahead of the consumer), ``live_camera`` (the newest frame of a live source),
``stream_server`` (MJPEG stream and live status over HTTP), ``markers`` (the
markers file), ``runlog`` and ``npz_columns`` (the run log, csv or npz),
``dataset`` (labelled-frames datasets), ``pose_publisher`` (poses out over
UDP), ``ssl_vision`` and the package ``ssl_proto`` (SSL-Vision's detection
packets out and in), ``robot_link`` (the robots' wire protocol and links)."""
