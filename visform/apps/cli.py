"""The `visform` command: a thin argparse front. Each subcommand calls one
library function, imported only when that subcommand runs.

Exit status: 0 success, 2 bad input (one line on stderr), 1 internal error,
130 interrupted.
"""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys
import threading
import traceback

from visform.common.errors import InputError

# BLAS and OpenMP pools, held to one thread unless the user's environment sets
# them: every array here is small or batched per robot, and a pool's idle
# threads spin between calls on the other core (on 2 cores the 30-robot 1080p
# camera loop took twice the CPU and twice the wall time with OpenBLAS's default)
THREAD_POOLS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                "NUMEXPR_NUM_THREADS", "VECLIB_MAXIMUM_THREADS")


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return value


def _nonnegative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text!r}")
    return value


def _positive_int(text: str) -> int:
    value = _nonnegative_int(text)
    if value == 0:
        raise argparse.ArgumentTypeError("must be >= 1, got 0")
    return value


def _port(text: str) -> int:
    value = _nonnegative_int(text)
    if value > 65535:
        raise argparse.ArgumentTypeError(f"must be a port 0..65535, got {text!r}")
    return value


def _percent(text: str) -> int:
    value = _positive_int(text)
    if value > 100:
        raise argparse.ArgumentTypeError(f"must be 1..100, got {text!r}")
    return value


class _Parser(argparse.ArgumentParser):
    """argparse, but usage errors are one line and exit 2."""

    def error(self, message: str) -> None:  # noqa: D102
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        sys.exit(2)


DESCRIPTION = ("Vision-in-the-loop formation control of non-holonomic mobile robots: run the "
               "seed paper's closed loop on synthetic video, track recorded footage, calibrate "
               "a camera rig and benchmark it.")


def build_parser() -> argparse.ArgumentParser:
    from visform import __version__

    p = _Parser(prog="visform", description=DESCRIPTION,
                epilog="`visform COMMAND --help` describes each command; `visform run` with no "
                       "arguments runs the seed's laboratory experiment.")
    p.add_argument("--version", action="version", version=f"visform {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    run = sub.add_parser("run", help="run a closed-loop scenario")
    run.add_argument("scenario", nargs="?", default="paper-experiment",
                     help="built-in name or TOML path (default: paper-experiment)")
    run.add_argument("--out", help="output directory (default runs/<scenario>-<timestamp>)")
    run.add_argument("--no-video", action="store_true", help="do not write video.mp4")
    run.add_argument("--no-figures", action="store_true",
                     help="do not draw trajectories.png and errors.png (no matplotlib: a quick smoke run)")
    run.add_argument("--no-safety", action="store_true", help="turn the scenario's [safety] filter off")
    run.add_argument("--assignment", choices=("fixed", "optimal"),
                     help="robot-to-slot assignment instead of the scenario's")
    run.add_argument("--record", metavar="FILE.mkv", help="record the camera stream losslessly (FFV1)")
    run.add_argument("--calibration", metavar="FILE", help="calibration TOML file")
    run.add_argument("--duration", type=_positive_float, metavar="S", help="simulated seconds")
    run.add_argument("--seed", type=_nonnegative_int, metavar="N", help="random seed")
    run.add_argument("--view", type=_port, metavar="PORT",
                     help="serve the live view on 127.0.0.1:PORT (0: any) and run in real time")
    run.add_argument("--log-format", choices=("csv", "npz"), default="csv",
                     help="log.csv (default) or log.npz (one float64 array per column, same names)")
    run.add_argument("--log-every", type=_positive_int, default=1, metavar="K",
                     help="log every K-th control step (default 1: every step)")
    run.set_defaults(handler="visform.apps.run:run_command")

    scen = sub.add_parser("scenarios", help="list the built-in scenarios")
    scen.set_defaults(handler="visform.apps.cli:scenarios_command")

    track = sub.add_parser("track", help="track robots in a video, image folder, dataset or camera")
    track.add_argument("source", nargs="+",
                       help="video file, image folder, dataset folder, or cam:N; several synchronised files "
                            "(one per camera of the --calibration's [[cameras]], in its order): one floor")
    track.add_argument("--markers", metavar="FILE", help="JSON file with the robots' colours")
    track.add_argument("--calibration", metavar="FILE", help="calibration TOML file")
    track.add_argument("--formation", metavar="FILE", help="desired formation (scenario or TOML)")
    track.add_argument("--out", default="track-out", help="output directory (default track-out)")
    track.add_argument("--video", action="store_true", help="write annotated.mp4")
    track.add_argument("--publish", metavar="udp://HOST:PORT | ssl://HOST:PORT",
                       help="send each frame's poses: one JSON line (udp://) or an SSL-Vision packet (ssl://)")
    track.add_argument("--explain", action="store_true",
                       help="say why each robot not found was lost: poses.csv's lost column, explain.csv and a "
                            "summary per robot")
    track.add_argument("--roi", metavar="CSV", help="region of interest: clicked polygon points (u,v per line)")
    track.add_argument("--decode-threads", type=int, metavar="N",
                       help="FFmpeg threads decoding a video file (default 0: OpenCV's, one per CPU)")
    track.set_defaults(handler="visform.apps.track:track_command")

    ev = sub.add_parser("eval", help="score the tracker on a labelled-frames dataset")
    ev.add_argument("dataset", help="labelled-frames dataset folder")
    ev.add_argument("--json", action="store_true", help="print one JSON object")
    ev.set_defaults(handler="visform.apps.evaluate:eval_command")

    wb = sub.add_parser("workbench", help="a page on 127.0.0.1 to click, calibrate, label and check a rig")
    wb.add_argument("source", help="what `visform track` takes: video file, image folder, dataset folder, "
                                   "cam:N or a stream URL")
    wb.add_argument("--markers", metavar="FILE", help="JSON file with the robots' colours (and marker model)")
    wb.add_argument("--calibration", metavar="FILE", help="calibration TOML to check with until one is made")
    wb.add_argument("--out", default="workbench", metavar="DIR",
                    help="folder of the files the page writes (default workbench)")
    wb.add_argument("--port", type=_port, default=8765, help="port on 127.0.0.1 (0: any free; default 8765)")
    wb.set_defaults(handler="visform.apps.workbench.server:workbench_command")

    cal = sub.add_parser("calibrate", help="camera, colour and motor-model calibration")
    calsub = cal.add_subparsers(dest="what", required=True, parser_class=_Parser)
    cam = calsub.add_parser("camera", help="world-to-image homography, intrinsics and lens distortion")
    src = cam.add_mutually_exclusive_group()
    src.add_argument("--points", metavar="CSV", action="append",
                     help="correspondences with header x,y,u,v (m, px); once per camera for several "
                          "cameras over one floor (one floor frame)")
    src.add_argument("--board", metavar="SOURCE", action="append",
                     help="chessboard views: an image, a folder of images or a video; the floor view "
                          "(--floor, else the first) gives the homography; once per camera for several")
    cam.add_argument("--board-spec", metavar="TOML", help="board size, square size and pose on the floor")
    cam.add_argument("--floor", metavar="IMAGE", action="append",
                     help="with --board: the view of the board on the floor (once per camera: a board "
                          "seen by several cameras at once)")
    cam.add_argument("--lens-model", choices=("standard", "fisheye"), default="standard",
                     help="with --board: the distortion model to fit (default standard)")
    cam.add_argument("--lines", metavar="CSV", action="append",
                     help="plumb-line distortion from points along floor-straight lines (line,u,v); "
                          "with --points also the homography")
    cam.add_argument("--focal-px", type=float, metavar="F",
                     help="with --lines: the focal length the coefficients refer to (default: the "
                          "image's half diagonal); with --board: the lens's, held if the views cannot fix it")
    cam.add_argument("--image-size", type=int, nargs=2, metavar=("W", "H"), action="append",
                     help="the size of the frames the points were clicked on (with --lines: needed; with "
                          "--points: the view's extent, for the overlaps)")
    cam.add_argument("--distortion", metavar="FILE", action="append",
                     help="with --points: a calibration file whose [camera] lens model undistorts the points "
                          "(several cameras: once per camera, or one file with their [[cameras]])")
    cam.add_argument("--ids", type=int, nargs="+", metavar="N",
                     help="the cameras' ids, one per --points/--board/--lines (default 1, 2, ...): written "
                          "into the file's [[cameras]] list, replacing those ids and keeping the others")
    cam.add_argument("--out", required=True, metavar="FILE", help="calibration TOML to write")
    cam.set_defaults(handler="visform.calibrate.camera:calibrate_camera_command")
    col = calsub.add_parser("colours", help="colour classes for the lighting seen")
    col.add_argument("source", help="dataset folder, or frames (folder or video)")
    col.add_argument("--clicks", metavar="CSV", help="frame,robot,u,v rough robot positions")
    col.add_argument("--markers", metavar="FILE", help="JSON file with the robots' colours (frames carry none)")
    col.add_argument("--out", required=True, metavar="FILE", help="calibration TOML to write")
    col.set_defaults(handler="visform.calibrate.colours:calibrate_colours_command")
    dyn = calsub.add_parser("dynamics", help="motor-model constants from a step-test log")
    dyn.add_argument("log", help="log.csv of `visform run step-test`, or a run directory")
    dyn.add_argument("--out", required=True, metavar="FILE", help="calibration TOML to write")
    dyn.add_argument("--calibration", metavar="FILE",
                     help="take the homography from this file's [camera] (default: the log's summary.json)")
    dyn.set_defaults(handler="visform.calibrate.dynamics:calibrate_dynamics_command")

    ds = sub.add_parser("dataset", help="labelled-frames datasets")
    dssub = ds.add_subparsers(dest="what", required=True, parser_class=_Parser)
    mk = dssub.add_parser("make", help="render a labelled-frames dataset from a scenario")
    mk.add_argument("scenario", help="built-in name or TOML path")
    mk.add_argument("--out", required=True, metavar="DIR", help="dataset folder to write")
    mk.add_argument("--frames", type=_positive_int, default=100, metavar="N", help="frames (default 100)")
    mk.add_argument("--seed", type=_nonnegative_int, metavar="N", help="random seed (default: the scenario's)")
    fx = mk.add_argument_group("effects (override the scenario's [effects])")
    fx.add_argument("--noise", type=float, metavar="SIGMA", help="Gaussian sensor noise, grey levels")
    fx.add_argument("--blur", type=float, metavar="SIGMA", help="Gaussian blur, px")
    fx.add_argument("--gradient", type=float, metavar="F", help="lighting ramp across the frame, fraction")
    fx.add_argument("--vignette", type=float, metavar="F", help="darkening at the corners, fraction")
    fx.add_argument("--brightness", type=float, metavar="F", help="global brightness oscillation, fraction")
    fx.add_argument("--jpeg", type=_nonnegative_int, metavar="Q", help="JPEG quality 1-100 (0: off)")
    fx.add_argument("--distractors", type=_nonnegative_int, metavar="N", help="marker-coloured clutter objects")
    fx.add_argument("--occluders", type=_nonnegative_int, metavar="N",
                    help="N random rectangles crossing the view (replace the scenario's)")
    fx.add_argument("--floor", metavar="KIND", help="plain, texture, or an image file")
    fx.add_argument("--tint", type=float, metavar="F",
                    help="colour-temperature ramp across the frame (red and blue gains 1 -/+ F/2)")
    fx.add_argument("--veil", type=float, metavar="F", help="whitish veil growing to the corners, fraction of white")
    fx.add_argument("--poles", type=_nonnegative_int, metavar="N",
                    help="N poles that follow robots touching their marks (added to the scenario's occluders)")
    fx.add_argument("--codec", choices=("none", "h264", "hevc", "mp4v"),
                    help="pass the whole frames through a real 4:2:0 codec (h264, hevc: PyAV; mp4v: OpenCV)")
    fx.add_argument("--crf", type=_nonnegative_int, metavar="N", help="the codec's constant rate factor 0-51")
    fx.add_argument("--chroma-location", choices=("left", "center", "topleft"),
                    help="chroma siting of the h264/hevc encoding (default left)")
    mk.add_argument("--board-views", type=_nonnegative_int, default=0, metavar="N",
                    help="also write DIR/board-views/: N views of the scenario's [board] held at random "
                         "tilts, and the board on the floor (board-floor.png), for calibrate camera --board")
    mk.set_defaults(handler="visform.apps.dataset_make:make_command")

    live = sub.add_parser("live", help="the closed loop on a real rig, in real time")
    live.add_argument("source", nargs="+",
                      help="cam:N, a stream URL (http://.../stream.mjpg, rtsp://...), a video file, "
                           "or ssl://HOST:PORT (SSL-Vision packets; a world-plane --scenario); several "
                           "cameras over one floor: one per camera of the --calibration's [[cameras]], in "
                           "its order (a world-plane --scenario)")
    live.add_argument("--scenario", default="paper-experiment",
                      help="the robots, gains, models and formation (default paper-experiment)")
    live.add_argument("--formation", metavar="FILE",
                      help="desired formation in px (m with ssl://) (overrides the scenario's)")
    live.add_argument("--calibration", metavar="FILE", help="calibration TOML file (homography, colours, models)")
    dest = live.add_mutually_exclusive_group()
    dest.add_argument("--link", metavar="URL", help="the robots: udp://HOST:PORT[?per=robot] or serial://DEVICE?baud=N")
    dest.add_argument("--dry-run", action="store_true", help="print the commands instead of sending them")
    live.add_argument("--duration", type=_positive_float, metavar="S", help="seconds (default: the scenario's)")
    live.add_argument("--out", help="output directory (default runs/live-<scenario>-<timestamp>)")
    live.add_argument("--no-video", action="store_true", help="do not write video.mp4")
    live.add_argument("--view", type=_port, metavar="PORT", help="serve the live view on 127.0.0.1:PORT (0: any)")
    live.add_argument("--publish", metavar="udp://HOST:PORT | ssl://HOST:PORT",
                      help="send each frame's poses as track --publish does (a camera source)")
    live.add_argument("--view-host", metavar="ADDR",
                      help="serve the live view on ADDR instead (an address of this machine on the lab's network), behind a token printed at start")
    live.add_argument("--key", metavar="FILE",
                      help="the link key (32 bytes, mode 600): authenticated packets, protocol version 2 "
                           "(default: the calibration's [link] key_file)")
    live.set_defaults(handler="visform.apps.live:live_command")

    rig = sub.add_parser("rig", help="the simulator as a rig: real-time world, MJPEG camera, robot link")
    rig.add_argument("scenario", help="built-in name or TOML path (an image-plane scenario, or a world-plane "
                                      "one with sensing = \"cameras\": a stream per camera)")
    rig.add_argument("--port", type=_port, default=8080,
                     help="camera HTTP port on 127.0.0.1 (0: any free; default 8080); several cameras on "
                          "PORT, PORT+1, ...")
    rig.add_argument("--link", default="udp://127.0.0.1:9000", metavar="URL",
                     help="where the robots listen: udp://HOST:PORT (default udp://127.0.0.1:9000), "
                          "serial://DEVICE?baud=N, or serial://pty (a new pseudo-terminal)")
    rig.add_argument("--duration", type=_positive_float, metavar="S", help="wall seconds (default: until Ctrl-C)")
    rig.add_argument("--out", metavar="DIR", help="write truth.csv and rig.json there")
    rig.add_argument("--jpeg-quality", type=_percent, default=90, metavar="Q", help="camera JPEG quality (default 90)")
    rig.add_argument("--host", metavar="ADDR",
                     help="serve the camera on ADDR instead of 127.0.0.1 (an address of this machine on the lab's network), behind a token printed at start")
    rig.add_argument("--key", metavar="FILE",
                     help="the link key (32 bytes, mode 600): the robots take protocol version 2 only")
    rig.set_defaults(handler="visform.apps.rig:rig_command")

    sw = sub.add_parser("sweep", help="many runs over a grid or sample of scenario keys, on Dask")
    sw.add_argument("sweep", nargs="?", help="sweep TOML file or built-in name (see --list)")
    sw.add_argument("--list", action="store_true", help="list the built-in sweeps")
    where = sw.add_mutually_exclusive_group()
    where.add_argument("--workers", type=_positive_int, metavar="N",
                       help="local worker processes (default: one per core)")
    where.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="use this running Dask cluster")
    sw.add_argument("--out", metavar="DIR", help="output directory (default sweeps/<name>)")
    sw.add_argument("--keep-runs", action="store_true", help="keep each run's outputs in DIR/runs/<key>/")
    sw.set_defaults(handler="visform.apps.sweep.command:sweep_command")

    bench = sub.add_parser("bench", help="the performance suite")
    bench.add_argument("--quick", action="store_true", help="short runs (under a minute)")
    bench.add_argument("--json", action="store_true", help="print one JSON object")
    bench.add_argument("--only", metavar="NAME[,NAME...]",
                       help="run only the benchmarks whose name contains NAME (any of several, comma-separated)")
    bench.add_argument("--markdown", nargs="?", const="", metavar="FILE.json",
                       help="print the table as Markdown; given a saved --json output, render it without measuring")
    bench.set_defaults(handler="visform.apps.bench:bench_command")
    return p


def scenarios_command(args: argparse.Namespace) -> int:
    for name, plane, n, description in builtin_listing():
        print(f"{name:<20} {plane:<6} n={n:<3} {description}")
    return 0


def builtin_listing() -> list[tuple[str, str, int, str]]:
    """(name, plane, robots, description) of each built-in scenario, read
    from its file's top-level keys and its count of ``[[robots]]`` tables
    without parsing (or validating) the rest: listing them costs no numpy
    and no validation of 14 files (tests/test_scenario.py checks the listing
    against ``scenario.load``)."""
    import re
    import tomllib
    from importlib import resources

    rows = []
    for entry in sorted(resources.files("visform.scenarios").iterdir(), key=lambda e: e.name):
        if not entry.name.endswith(".toml"):
            continue
        text = entry.read_text(encoding="utf-8")
        first_table = re.search(r"^\[", text, re.MULTILINE)     # top-level keys come before any table
        top = tomllib.loads(text[:first_table.start() if first_table else len(text)])
        robots = len(re.findall(r"^\[\[robots\]\]", text, re.MULTILINE))
        rows.append((entry.name[:-5], top["plane"], robots, top.get("description", "")))
    return rows


def _terminate(signum, frame):  # noqa: ARG001
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    for name in THREAD_POOLS:          # read when numpy loads (a process that has it already keeps its pools)
        os.environ.setdefault(name, "1")
    args = build_parser().parse_args(argv)
    module, func = args.handler.split(":")
    # SIGTERM ends every subcommand as Ctrl-C does: outputs closed, exit 130 (an
    # ignored SIGTERM stays ignored; signals are only caught in the main thread).
    catch = (threading.current_thread() is threading.main_thread()
             and signal.getsignal(signal.SIGTERM) is not signal.SIG_IGN)
    previous = signal.signal(signal.SIGTERM, _terminate) if catch else None
    try:
        import numpy as np

        with np.errstate(all="ignore"):    # no numpy warning reaches a user's terminal
            return int(getattr(importlib.import_module(module), func)(args) or 0)
    except InputError as exc:
        sys.stderr.write("visform: error: {}\n".format(exc.as_flag().replace("\n", "\\n")))   # one line
        return 2
    except KeyboardInterrupt:
        sys.stderr.write("visform: interrupted\n")
        return 130
    except BrokenPipeError:
        return 0
    except Exception:  # an internal error: keep the traceback for the bug report
        traceback.print_exc()
        sys.stderr.write("visform: internal error (exit 1); please report it with the traceback above\n")
        return 1
    finally:
        if catch:
            signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)


if __name__ == "__main__":
    sys.exit(main())
