"""The performance suite's cases, ``visform bench [--quick] [--json] [--only NAME]``:
one module per topic, each registering its cases on import (this package
imports them all; what the cases share is in ``shared``).

Every figure is timed on one core (BLAS/OpenMP pools and OpenCV limited to one
thread), after a warm-up, over repeated runs; it reports the median and the
spread (quartiles, min, max) and, where a feature issue names one, the target
and a baseline measured in the same run. Figures are timed by the process's
CPU clock, which on one thread is the core's time and which other processes
on a shared machine disturb far less than the wall clock; the wall clock's
median is kept beside it, and a case that got less than 80 % of a core is
flagged. A case whose module does not exist yet is reported as skipped with
the ImportError, never faked.

Figures (``NAME.median_UNIT`` and friends in the JSON):

- ``stage.*``: each stage of the camera loop per frame, on paper-experiment's
  camera (640x480, 3 robots): render (no effects, the scenario's effects, all
  effects), full-frame colour classification, full-frame blob labelling,
  tracking (tracked robots; first acquisition: blobs and pairing), estimation,
  control, physics over one frame period (in free flight where nothing can
  touch, against pymunk stepped every physics step: ``stage.physics.pymunk``),
  logging.
- ``world_step.nN``: one control step of the world for the scaling cases' grid
  of N robots, free flight against pymunk every physics step.
- ``tracker.WxH_nN``: tracker throughput on decoded frames (synthetic frames,
  mild noise and blur) against per-colour full-frame ``cv2.inRange`` +
  ``cv2.connectedComponentsWithStats``.
- ``control_step.nN``: formation law and robot laws of N robots against the
  same step with a dense ``numpy.linalg.solve`` of J.
- ``closed_loop.*``: simulated seconds per second of ``visform.session.driver.run``
  (physics, sensing, control and logging; no figures, no video), by CPU time
  less that of set-up, and by the loop's own ``wall_time_s``; plus the time
  of each stage inside the loop. ``closed_loop.arena_*`` (``arena``): the
  world plane through several cameras over one floor, beside one camera over
  arena-2cam's floor in the same run (the cost per camera).
- ``offline_tracking.FMT``: `visform track` of a 1280x720 file (decoding in a
  reader thread ahead of the tracker) against decoding it alone, by the wall
  clock (the ratio's target) and by CPU time, and the floor of the wall
  ratio that the CPU time of `visform track` sets on this machine's cores;
  for mp4v also decoding alone and `visform track --decode-threads 1` on one
  FFmpeg thread (the baseline stays OpenCV's default of one thread per CPU),
  and decoding on one thread while another process tracks on the other core:
  the contention floor, what sharing the machine alone costs the decoder.
- ``sweep.*``: a run inside a Dask worker against the same run alone, the
  start-up, wind-down and overhead of ``visform sweep`` as a command against
  ``visform run``, the built-in latency-noise sweep with one and two workers,
  runs per second of a steady sweep on a LocalCluster of one and of two
  worker processes (wall clock), the scheduler's overhead per task and the
  projected speed-up of larger clusters (``visform.apps.bench.sweep``).
- ``startup.*``: CPU seconds of `visform --help`, `visform scenarios`,
  importing the loop and a 0.1 s run of paper-sim1, each in a fresh
  interpreter, against ``python -c "import numpy"`` in turn with them
  (``visform.apps.bench.startup``).
- ``memory.closed_loop.*``: peak resident memory of a closed-loop run in a
  fresh process, and its growth over the run.
- ``live.*``: `visform rig` and `visform live` in two processes (``live``).
- ``auth.*``: authenticated commands (protocol version 2) against version 1 on
  the command path, and the loop's latency with a slow view client (``auth``).
- ``workbench.seek_1280x720``: the workbench's random access to a frame of a
  1280x720 video against stepping to the next one (``workbench``).
"""

from visform.apps.bench.cases import (  # noqa: F401  (each registers its cases, in this order)
    stages,
    tracker,
    control,
    loop,
    scale,
    log,
    startup,
    sweep,
    offline,
    memory,
    live,
    auth,
    workbench,
    arena,
)
