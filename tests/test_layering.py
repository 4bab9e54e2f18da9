"""The package's layers: a package imports only packages of a lower layer (and
itself), so the dependency graph is one-way and has no cycle. Imports under
``if TYPE_CHECKING:`` are for type checkers only and are not counted.

Layers, bottom up (README, "Layout"): common; the stages world, camera,
formation; estimation and vision (they read camera geometry); io and report;
calibrate; sim; session; apps; envs. The package root (the public API) may import any.
"""

from __future__ import annotations

import ast
import pathlib

import pytest

import visform

ROOT = pathlib.Path(visform.__file__).parent
LAYER = {
    "common": 0,
    "world": 1, "camera": 1, "formation": 1,
    "estimation": 2, "vision": 2,
    "io": 3, "report": 3,
    "calibrate": 4,
    "sim": 5, "scenarios": 5,
    "session": 6,
    "apps": 7,
    "envs": 8,
}


def _runtime_imports(tree: ast.AST):
    """(line, module) of every visform import outside ``if TYPE_CHECKING:``."""
    skip: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            skip.update(id(n) for b in node.body for n in ast.walk(b))
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module == "visform":       # from visform import x: x is a package
                yield from ((node.lineno, f"visform.{a.name}") for a in node.names
                            if not a.name.startswith("__"))           # __version__: the root's own
            elif node.module.startswith("visform."):
                yield node.lineno, node.module
        elif isinstance(node, ast.Import):
            yield from ((node.lineno, a.name) for a in node.names if a.name.startswith("visform."))


def violations(root: pathlib.Path = ROOT) -> list[str]:
    bad = []
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root)
        if len(rel.parts) == 1:            # visform/__init__.py, __main__.py: the top
            continue
        here = rel.parts[0]
        if here not in LAYER:
            bad.append(f"{rel}: package {here!r} has no layer (add it to LAYER)")
            continue
        for line, module in _runtime_imports(ast.parse(path.read_text(), str(path))):
            there = module.split(".")[1]
            if there == here:
                continue
            if there not in LAYER or LAYER[there] >= LAYER[here]:
                bad.append(f"{rel}:{line}: {here} (layer {LAYER[here]}) imports {module} "
                           f"(layer {LAYER.get(there, '?')})")
    return bad


def test_every_import_goes_down_a_layer():
    assert violations() == []


def test_the_check_catches_a_back_import(tmp_path):
    """The same check on a copy of the world stage that imports the camera."""
    pkg = tmp_path / "visform"
    (pkg / "world").mkdir(parents=True)
    (pkg / "world" / "bad.py").write_text("from visform.camera.render import Renderer\n")
    (pkg / "common").mkdir()
    (pkg / "common" / "ok.py").write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from visform.sim.scenario import Scenario\n")
    assert violations(pkg) == ["world/bad.py:1: world (layer 1) imports visform.camera.render (layer 1)"]


@pytest.mark.parametrize("stage", ["world", "formation", "common"])
def test_low_layers_load_without_opencv(stage):
    """`import visform.world` must not load OpenCV (a subprocess: a clean sys.modules)."""
    import subprocess
    import sys

    code = f"import sys, visform.{stage}; assert 'cv2' not in sys.modules, sorted(m for m in sys.modules if 'visform' in m)"
    subprocess.run([sys.executable, "-c", code], check=True)


HEAVY = ("scipy", "matplotlib", "osqp", "dask", "distributed", "cv2", "gymnasium", "av")


@pytest.mark.parametrize("code", [
    "import visform.sim.loop",                                    # the loop: numpy and pymunk only
    "import visform.apps.cli as c; c.build_parser()",             # visform --help
    "import visform.apps.cli as c, io, contextlib\n"              # visform scenarios
    "with contextlib.redirect_stdout(io.StringIO()): c.main(['scenarios'])",
    "import visform.apps.cli as c, io, contextlib, os, tempfile\n"  # a smoke run without its figures
    "with tempfile.TemporaryDirectory() as d, contextlib.redirect_stdout(io.StringIO()):\n"
    "    assert c.main(['run', 'paper-sim1', '--duration', '0.1', '--no-figures', '--out', d]) == 0\n"
    "    assert sorted(os.listdir(d)) == ['log.csv', 'summary.json'], os.listdir(d)",
])
def test_start_up_loads_no_heavy_library(code):
    """Start-up stays short: the libraries that take longer to load than numpy
    (scipy, matplotlib, OSQP, Dask, OpenCV, ...) load where they are used, not
    on the way to the loop or the CLI (a subprocess: a clean sys.modules)."""
    import subprocess
    import sys

    check = f"{code}\nimport sys; bad = sorted({{m.split('.')[0] for m in sys.modules}} & set({HEAVY!r})); assert not bad, bad"
    subprocess.run([sys.executable, "-c", check], check=True)


def array_aliases(root: pathlib.Path = ROOT) -> list[str]:
    """`rel:line name` of every module-level ``Name = NDArray[...]`` (or an
    annotated one) outside common/types.py, the one home of the array types."""
    bad = []
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root).as_posix()
        if rel == "common/types.py":
            continue
        for node in ast.parse(path.read_text(), str(path)).body:
            if isinstance(node, ast.Assign):
                targets, value = node.targets, node.value
            elif isinstance(node, ast.AnnAssign) and node.value is not None:
                targets, value = [node.target], node.value
            else:
                continue
            if isinstance(value, ast.Subscript) and ast.unparse(value.value).split(".")[-1] == "NDArray":
                bad.extend(f"{rel}:{node.lineno} {ast.unparse(t)}" for t in targets)
    return bad


def test_array_types_are_defined_in_common_types_only():
    assert array_aliases() == []


def test_the_alias_check_catches_one(tmp_path):
    """The same check on a copy with a plain, an annotated and a ``npt.`` alias."""
    (tmp_path / "vision").mkdir()
    (tmp_path / "vision" / "bad.py").write_text(
        "import numpy as np\nimport numpy.typing as npt\nfrom numpy.typing import NDArray\n"
        "Frame = NDArray[np.uint8]\nPoints: object = npt.NDArray[np.float64]\n"
        "def f(x: NDArray[np.uint8]) -> None:\n    y = NDArray[np.uint8]\n")
    (tmp_path / "common").mkdir()
    (tmp_path / "common" / "types.py").write_text(
        "import numpy as np\nfrom numpy.typing import NDArray\nFrame = NDArray[np.uint8]\n")
    assert array_aliases(tmp_path) == ["vision/bad.py:4 Frame", "vision/bad.py:5 Points"]
