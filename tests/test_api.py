"""The public Python API and the command line's front door: the README's API
example runs as printed, the package root exports what it promises, and bad or
absurd scenario values stop at load time with the file and field named."""

from __future__ import annotations

import os
import pathlib
import re
import subprocess
import sys
import tomllib

import pytest

import visform
from visform.apps.cli import main
from visform.calibrate.file import dumps
from visform.sim import scenario

README = pathlib.Path(__file__).parents[1] / "README.md"


def _api_example() -> str:
    text = README.read_text()
    section = text[text.index("## Python API"):text.index("## Scenario files")]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


@pytest.mark.slow
def test_readme_api_example_runs_and_converges(tmp_path):
    # The example's proportional law on paper-experiment (30 s): measured final
    # error norm 0.05 px from 257 px; the bar is the seed law's 2 px settle band.
    p = subprocess.run([sys.executable, "-c", _api_example()], cwd=tmp_path, capture_output=True,
                       text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    initial, final = (float(x) for x in re.findall(r"[\d.]+", p.stdout.split("->")[0] + p.stdout.split("->")[1])[:2])
    assert initial > 100 and final < 2.0, p.stdout
    assert (tmp_path / "runs" / "proportional" / "log.csv").exists()
    assert p.stderr == ""                                   # no warning reaches the terminal


def test_package_root_exports_resolve():
    for name in visform.__all__:
        assert getattr(visform, name) is not None, name
    with pytest.raises(AttributeError):
        visform.no_such_name  # noqa: B018


def test_version_and_help(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0 and capsys.readouterr().out.strip() == f"visform {visform.__version__}"
    with pytest.raises(SystemExit):
        main(["--help"])
    assert "Vision-in-the-loop formation control" in capsys.readouterr().out


@pytest.mark.parametrize("name", ["paper-sim1", "paper-experiment"])
@pytest.mark.parametrize("keys, field", [
    ({"bogus_key": 1, "max_coast": 0.5}, "estimation.bogus_key: unknown key"),
    ({"max_coast": -5}, "estimation.max_coast: must be >= 0, got -5"),
])
def test_bad_estimation_table_is_exit_2_in_both_planes(tmp_path, capsys, name, keys, field):
    data = tomllib.loads(scenario.builtin_path(name).read_text())
    data.setdefault("estimation", {}).update(keys)
    path = tmp_path / "bad.toml"
    path.write_text(dumps(data))
    assert main(["run", str(path), "--no-video", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("visform: error: bad.toml: ") and field in err and err.count("\n") == 1, err
    assert not (tmp_path / "o" / "log.csv").exists()


def test_absurd_gain_is_rejected_at_load(tmp_path, capsys):
    # kg = 1e308 used to run: overflow warnings, NaN voltages set to 0 V by the
    # guard, a formation that silently never moves.
    text = scenario.builtin_path("paper-sim1").read_text()
    text = re.sub(r"kg = \[[^\]]*\]", "kg = [1e308, 30, 30, 30, 15, 15]", text, count=1)
    path = tmp_path / "absurd.toml"
    path.write_text(text)
    assert main(["run", str(path), "--no-video", "--out", str(tmp_path / "o")]) == 2
    assert "absurd.toml: controller.kg[0]: must be <= 1e+06" in capsys.readouterr().err


def test_import_world_loads_no_opencv():
    code = "import sys, visform.world; assert 'cv2' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, env={**os.environ})
