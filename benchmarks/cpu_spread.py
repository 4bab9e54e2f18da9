"""Measure how far the reference scenarios' logs move when OpenCV and numpy pick
other SIMD kernels, as other CPUs would: ``python benchmarks/cpu_spread.py
[--out DIR] [--scenario NAME ...]``.

Each scenario is run once per kernel choice in CHOICES, in its own process
(OpenCV and numpy read the choice when they load), and the distinct logs, with
the reference in tests/data/reference-logs (written on another machine), are
compared pair by pair. It prints, per quantity of tests/test_reference_logs.py,
the largest difference over all rows and robots, and the summary figures'
differences: the measured spread its tolerances are set from. For scale, the
last row is the same run with the next seed (another draw of the sensor
noise): a change of behaviour the tolerances should catch.

OPENCV_CPU_DISABLE takes OpenCV's names of x86 features (``cv2.getCPUFeaturesLine()``
marks those it turned off with ``?``; it warns about names it does not know, as
on other architectures, and ignores them); NPY_DISABLE_CPU_FEATURES numpy's
(``np.show_runtime()``).
"""

from __future__ import annotations

import argparse
import gzip
import json
import os
import pathlib
import subprocess
import sys
import tempfile

HERE = pathlib.Path(__file__).resolve().parent
REFERENCE = HERE.parent / "tests" / "data" / "reference-logs"
sys.path.insert(0, str(HERE.parent / "tests"))
from test_reference_logs import QUANTITIES, SUMMARY, quantity_differences, read_log, summary_figures  # noqa: E402

# name -> (environment, Python run first in the child process)
CHOICES = {
    "default": ({}, ""),
    "opencv no AVX2": ({"OPENCV_CPU_DISABLE": "AVX2,FMA3"}, ""),
    "opencv no AVX": ({"OPENCV_CPU_DISABLE": "AVX2,FMA3,FP16,AVX"}, ""),
    "opencv SSE3 only": ({"OPENCV_CPU_DISABLE": "AVX2,FMA3,FP16,AVX,POPCNT,SSE4.2,SSE4.1"}, ""),
    "opencv unoptimized": ({}, "import cv2; cv2.setUseOptimized(False)\n"),
    "numpy no X86_V3": ({"NPY_DISABLE_CPU_FEATURES": "X86_V3"}, ""),
    "both baseline": ({"OPENCV_CPU_DISABLE": "AVX2,FMA3,FP16,AVX,POPCNT,SSE4.2,SSE4.1",
                       "NPY_DISABLE_CPU_FEATURES": "X86_V3"}, "import cv2; cv2.setUseOptimized(False)\n"),
}
SCALE = "seed + 1"     # for scale: the same run with another noise draw (a change of behaviour)
RUN = """
import pathlib, sys
from visform.sim import scenario
from visform.session.driver import run
s = scenario.load(sys.argv[1])
run(s.with_overrides(seed=s.seed + int(sys.argv[3])), pathlib.Path(sys.argv[2]), video=False, progress=False)
"""


def run_choice(name: str, choice: str, out: pathlib.Path) -> pathlib.Path:
    env, first = CHOICES.get(choice, CHOICES["default"])
    d = out / name / choice.replace(" ", "-")
    d.mkdir(parents=True, exist_ok=True)
    if not (d / "log.csv").exists():
        subprocess.run([sys.executable, "-c", first + RUN, name, str(d), str(int(choice == SCALE))],
                       env={**os.environ, **env}, check=True)
    return d / "log.csv"


def differences(a: dict, b: dict) -> dict[str, float]:
    d = quantity_differences(a, b)
    fa, fb = summary_figures(a), summary_figures(b)
    d.update({k: 0.0 if fa[k] == fb[k] else abs(fa[k] - fb[k]) for k in SUMMARY})     # inf == inf: never settles
    return d


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=pathlib.Path, default=pathlib.Path(tempfile.gettempdir()) / "visform-cpu-spread",
                   help="where the logs go (kept: a second call reuses them)")
    p.add_argument("--scenario", nargs="*", default=["paper-experiment", "experiment-faults"])
    args = p.parse_args()
    report = {}
    for name in args.scenario:
        logs = {c: run_choice(name, c, args.out).read_bytes() for c in CHOICES}
        logs["reference"] = gzip.decompress((REFERENCE / f"{name}.csv.gz").read_bytes())
        distinct = {}                     # log bytes -> the choices that wrote them
        for c, text in logs.items():
            distinct.setdefault(text, []).append(c)
        print(f"\n{name}: {len(distinct)} distinct logs: " + "; ".join(" = ".join(cs) for cs in distinct.values()))
        tables = [(cs[0], read_log(text)) for text, cs in distinct.items()]
        rows = {}
        for i, (ca, a) in enumerate(tables):
            for cb, b in tables[i + 1:]:
                rows[f"{ca} / {cb}"] = differences(a, b)
        cols = list(QUANTITIES) + list(SUMMARY)
        rows["largest"] = {k: max((r[k] for r in rows.values()), default=0.0) for k in cols}
        rows[f"default / {SCALE}"] = differences(read_log(logs["default"]),
                                                 read_log(run_choice(name, SCALE, args.out).read_bytes()))
        report[name] = rows
        width = max(map(len, rows)) + 2
        print(f"largest |difference| between them:\n{'':{width}s}" + "".join(f"{c[:13]:>14s}" for c in cols))
        for pair, d in rows.items():
            print(f"{pair:{width}s}" + "".join(f"{d[k]:14.3g}" for k in cols))
    (args.out / "spread.json").write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
