"""The checks every `visform live` makes alike, with one source (an
image-plane scenario) and with two (a world-plane one): one line naming what
is at fault, exit 2, refused before any source is opened; a flag refused
before the output folder is made."""

from __future__ import annotations

import pytest
from floor_helpers import LIVE_SCENARIO

from visform.apps import cli
from visform.sim import scenario

PUSH = "\n[[faults.push]]\nrobot = 1\nt = 1.0\nimpulse = [0.05, 0.0]\n"


def scenario_file(tmp_path, sources: int, extra: str = "") -> str:
    """paper-experiment (one source) or the two-camera live scenario, with `extra` appended."""
    text = scenario.builtin_path("paper-experiment").read_text() if sources == 1 else LIVE_SCENARIO
    path = tmp_path / "s.toml"
    path.write_text(text + extra)
    return str(path)


@pytest.mark.parametrize("sources", [1, 2])
@pytest.mark.parametrize("case, message", [
    ("faults", "s.toml: faults: a live run injects no faults (remove the [faults] table)"),
    ("formation", "give the formation in "),
    ("no link", "live: where are the robots? --link udp://HOST:PORT | serial://DEVICE?baud=N, or --dry-run"),
    ("view host", "live: --view-host needs --view PORT"),
    ("out", ": cannot write there: "),
])
def test_a_live_commands_shared_checks_are_one_line_exit_2(tmp_path, capsys, sources, case, message):
    path = scenario_file(tmp_path, sources, PUSH if case == "faults" else "")
    out = tmp_path / "o"
    args = ["--dry-run"]
    if case == "formation":          # the other plane's units: px on the floor, m in the image
        formation = tmp_path / "f.toml"
        units, desired = ("m", "[0.1, 0.1, 0.2, 0.1, 0.15, 0.2]") if sources == 1 else ("px", "[100, 100, 150, 100, 125, 140]")
        formation.write_text(f'desired = {desired}\nunits = "{units}"\n')
        args += ["--formation", str(formation)]
        message += "px" if sources == 1 else "m"
    if case == "no link":
        args = []
    if case == "view host":
        args += ["--view-host", "127.0.0.1"]
    if case == "out":
        (tmp_path / "a-file").write_text("")
        out = tmp_path / "a-file" / "o"
    capsys.readouterr()
    argv = ["live", *(str(tmp_path / f"c{k}.mkv") for k in range(sources)), "--scenario", path, "--out", str(out)]
    assert cli.main(argv + args) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and "Traceback" not in err, err
    if case != "out":
        assert not out.exists()
