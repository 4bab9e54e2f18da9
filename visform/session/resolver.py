"""The one resolver of a run's or a track's rig (:class:`visform.common.rig.Rig`).

:func:`resolve` reads a scenario, a calibration file, a markers file, a
region-of-interest file and a frame source's own description (a dataset's
meta.json), with one precedence for every field:

    explicit arguments (the command line's --markers, --roi)
    > the calibration file (``calibration=``, else the scenario's ``calibration`` key)
    > the scenario, or the frame source (a dataset's meta.json)

It is the only reader of those files for runs and tracks; errors name the
parameter (``calibration``, ``markers``, ``roi``) and the file's field.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np

from visform.common.errors import InputError
from visform.common.rig import CameraRig, Rig, RobotRig
from visform.common.specs import MotorModel
from visform.common.tables import load_csv_rows
from visform.common.types import Matrix3, Points, Vector
from visform.io.markers import (DEFAULT_TEAM, calibration_marker, calibration_roi, calibration_teams,
                                read_markers, read_roi)

if TYPE_CHECKING:
    from visform.calibrate.file import Calibration
    from visform.sim.scenario import Scenario
    from visform.vision.colours import MarkerColours


def resolve(scenario: "Scenario | None" = None, *, calibration: "str | Path | Calibration | None" = None,
            markers: str | Path | None = None, roi: str | Path | None = None, source=None,
            robots: "Sequence[MarkerColours] | None" = None, size: tuple[int, int] | None = None,
            camera_sizes: Sequence[tuple[int, int]] | None = None, camera_fps: float | None = None) -> Rig:
    """The rig of a run (`scenario`) or of a track (`source`, the opened frame
    source: its size and rate, and what a dataset's meta.json carries).
    `calibration`: a calibration file (or one already read; None: the
    scenario's ``calibration`` key, if any); `markers`: a markers file (robots'
    colours and the marker model); `roi`: a CSV of ``u,v`` polygon points;
    `robots`: the robots' colours when nothing else gives them (a formation
    file's); `size`: the frames' size when a live camera gives it (else the
    scenario's camera's, or the source's). `camera_sizes`: the frames' sizes
    of several sources (live cameras, recorded files; at `camera_fps`), one per
    camera of the calibration's ``[[cameras]]`` list in its order: the rig's
    cameras are then the calibration's. Precedence: `markers`/`roi` >
    calibration > scenario/source."""
    if scenario is None and source is None:
        raise ValueError("resolve: a scenario or a source is needed")
    cal = _calibration(calibration if calibration is not None else
                       (scenario.calibration if scenario is not None else None))
    if scenario is not None:
        size = scenario.camera.size if size is None else size
        fps, latency = scenario.camera.fps, scenario.camera.latency_frames
        specs = scenario.cameras
        from visform.vision.colours import MarkerColours

        colours = tuple(MarkerColours(r.id, r.front, r.back) for r in scenario.robots)
        models: dict[int, MotorModel] = {r.id: r.model for r in scenario.robots}
        marker = None if scenario.markers.model == "bars" else scenario.markers
        H, lens = None, None                      # the scenario's camera is the truth: never read here
    else:
        size, fps, latency = tuple(source.size) if size is None else size, float(source.fps), 0
        colours = source.robots
        models = {}
        dataset = getattr(source, "dataset", None)
        marker = dataset.marker if dataset is not None else None
        H, lens = getattr(source, "homography", None), getattr(source, "lens", None)
        specs = ()
    where = f"scenario {scenario.name}'s camera" if scenario is not None else str(getattr(source, "name", "the source"))
    classes = None
    if cal is not None:
        from visform.calibrate.colours import classes_from_calibration

        if cal.camera is not None and len(specs) <= 1:
            H = cal.camera.homography if cal.camera.homography is not None else H
            lens = _calibrated_lens(cal, size, where) or lens
        marker = calibration_marker(cal) or marker
        classes = classes_from_calibration(cal)
        models.update(cal.robots)
    teams = calibration_teams(cal)
    if markers is not None:
        m = read_markers(markers)
        colours, marker = m.robots, m.model or marker
        teams.update(m.teams)
    if colours is None:
        colours = tuple(robots) if robots is not None else None
    if colours is None:
        raise InputError(f"markers: a markers file is needed for {where} (an image folder carries no colours)",
                         "markers")
    polygon = read_roi_file(roi, size) if roi is not None else calibration_roi(cal, size)
    cameras = (CameraRig(tuple(size), fps, H, lens, polygon, latency),)
    if camera_sizes is not None:
        cameras = _source_cameras(cal, camera_sizes, camera_fps or cameras[0].fps)
    elif len(specs) > 1:
        cameras = _scenario_cameras(scenario, cal)
    rigged = tuple(RobotRig(c.id, c, models.get(c.id), teams.get(c.id, DEFAULT_TEAM)) for c in colours)
    jv = jphi = None
    if scenario is not None:
        jv, jphi = jacobian_priors(scenario, cameras[0].homography)
    return Rig(rigged, cameras, marker, classes, jv, jphi, None if cal is None else cal.path,
               None if cal is None else cal.key_file)


def _scenario_cameras(scenario: "Scenario", cal: "Calibration | None") -> tuple[CameraRig, ...]:
    """The rig's cameras of a scenario with several: each calibrated by the
    calibration file's camera of the same id (never by the simulator's truth)."""
    cameras = []
    for spec in scenario.cameras:
        c = cal.camera_of(spec.id) if cal is not None else None
        if c is None or c.homography is None:
            where = f"{cal.path}: cameras" if cal is not None else f"scenario {scenario.name}: calibration"
            raise InputError(f"{where}: camera {spec.id} has no calibrated homography "
                             "(each of several cameras needs its [[cameras]] entry, matched by id)", "calibration")
        lens = _calibrated_lens(cal, spec.size, f"scenario {scenario.name}'s camera {spec.id}", c)
        cameras.append(CameraRig(spec.size, spec.fps, c.homography, lens, None, spec.latency_frames, spec.id))
    return tuple(cameras)


def _source_cameras(cal: "Calibration | None", sizes: Sequence[tuple[int, int]], fps: float) -> tuple[CameraRig, ...]:
    """The rig's cameras for several sources, one per camera of the
    calibration's [[cameras]] list in its order, each with its homography
    (and lens), checked against the source's frame size."""
    k = len(sizes)
    if cal is None:
        raise InputError(f"calibration: {k} sources need a calibration file with a [[cameras]] list "
                         "(one camera per source, in its order)", "calibration")
    if len(cal.cameras) != k:
        have = ("no camera" if not cal.cameras else "one [camera]" if len(cal.cameras) == 1
                else f"{len(cal.cameras)} cameras")
        raise InputError(f"{cal.path}: cameras: {k} sources but the calibration has {have} "
                         "(one [[cameras]] entry per source, in the same order)", "calibration")
    cameras = []
    for i, (c, size) in enumerate(zip(cal.cameras, sizes)):
        if c.homography is None:
            raise InputError(f"{cal.path}: cameras: camera {c.id} has no calibrated homography "
                             f"(source {i + 1} is camera {c.id})", "calibration")
        if c.image_size is not None and tuple(c.image_size) != tuple(size):
            raise InputError(f"{cal.path}: cameras: camera {c.id} was calibrated on {c.image_size[0]}x"
                             f"{c.image_size[1]} frames, source {i + 1} gives {size[0]}x{size[1]}", "calibration")
        cameras.append(CameraRig(tuple(size), fps, c.homography, c.lens, None, 0, c.id))
    return tuple(cameras)


def _calibration(value) -> "Calibration | None":
    if value is None:
        return None
    if isinstance(value, (str, Path)):
        from visform.calibrate.file import read_calibration

        return read_calibration(value)
    return value


def _calibrated_lens(cal: "Calibration", size: tuple[int, int], where: str, cam=None):
    """The lens model of the calibration's camera `cam` (default its first),
    checked against the frames' `size`; None without one."""
    cam = cal.camera if cam is None else cam
    if cam is None or cam.lens is None:
        return None
    if tuple(cam.image_size) != tuple(size):
        raise InputError(f"{cal.path}: camera.image_size: the lens was calibrated on "
                         f"{cam.image_size[0]}x{cam.image_size[1]} frames, {where} gives {size[0]}x{size[1]}")
    return cam.lens


def read_roi_file(path: str | Path, size: tuple[int, int]) -> Points:
    """A region of interest from a CSV of clicked points (header ``u,v``)."""
    rows = [r for r in load_csv_rows(path) if any(c.strip() for c in r)]
    if not rows or [c.strip() for c in rows[0]] != ["u", "v"]:
        raise InputError(f"{path}: header must be u,v")
    pts = []
    for line, r in enumerate(rows[1:], start=2):
        try:
            pts.append([float(c) for c in r])
        except ValueError:
            raise InputError(f"{path}: line {line}: u, v must be numbers, got {r!r}") from None
    return read_roi(pts, str(path), size)


def jacobian_priors(s: "Scenario", H: Matrix3 | None) -> tuple[Vector | None, Vector | None]:
    """J_v and J_phi starting values: the configured guesses, else the local
    Jacobians of the calibrated homography `H` at the image centre (never the
    true camera, which only the renderer knows); None where neither is given."""
    from visform.camera.homography import unproject
    from visform.estimation.jacobian import homography_jacobians

    n, est = s.n, s.estimation
    if s.plane != "image" or (H is None and (est.jv_prior is None or est.jphi_prior is None)):
        return None, None          # none known: the camera's estimator refuses to start without them
    if H is not None:
        centre = unproject(H, np.array([[s.camera.width / 2, s.camera.height_px / 2]]))
        jv, jphi = homography_jacobians(H, np.repeat(centre, n, axis=0), np.zeros(n))
    jv = np.full(n, est.jv_prior) if est.jv_prior is not None else jv
    jphi = np.full(n, est.jphi_prior) if est.jphi_prior is not None else jphi
    return jv, jphi
