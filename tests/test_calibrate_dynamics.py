"""Motor-model identification (seed eq. 6) from simulated step responses: the seed's
constants are recovered within 5 %; degenerate logs fail cleanly."""

import csv
import json
import tomllib

import numpy as np
import pytest

from visform.apps import cli
from visform.calibrate.dynamics import fit_motor_model, simulate_poses
from visform.camera.spec import CameraSpec
from visform.common.errors import InputError
from visform.common.specs import MotorModel

# Seed, section IV: robots 1 and 2, and robot 3 (K_v in m/(s V), SI throughout).
SEED = [MotorModel(0.0119, 0.132, 0.17, 0.365), MotorModel(0.0119, 0.132, 0.17, 0.365),
        MotorModel(0.0128, 0.14, 0.22, 0.4)]
DT = 1.0 / 30.0
# The step-test scenario's schedule: [t_start, uR, uL], held until the next start.
SCHEDULE = np.array([[0.0, 0, 0], [0.5, 2.5, 2.5], [2.5, 0, 0], [3.5, 2, -2], [5.5, 0, 0],
                     [6.5, 3, 1.5], [8.0, -2, -2], [9.0, 0, 0]])


def _voltages(t):
    k = np.searchsorted(SCHEDULE[:, 0], t + 1e-9, side="right") - 1
    return SCHEDULE[k, 1], SCHEDULE[k, 2]


def _truth(model, pose0, seconds=10.0, sub=40):
    """Exact eq. (6) rates (first-order responses), poses integrated in `sub` midpoint
    sub-steps per sample: an integration independent of the library's."""
    steps = int(round(seconds / DT))
    t = np.arange(steps) * DT
    uR, uL = _voltages(t)
    x, y, phi = pose0
    v = w = 0.0
    out = []
    h = DT / sub
    for k in range(steps):
        out.append((x, y, phi))
        up, um = uR[k] + uL[k], uR[k] - uL[k]
        for _ in range(sub):
            v1 = model.Kv * up + (v - model.Kv * up) * np.exp(-h / model.Tv)
            w1 = model.Kphi * um + (w - model.Kphi * um) * np.exp(-h / model.Tphi)
            vm, wm = (v + v1) / 2, (w + w1) / 2
            x += vm * np.cos(phi + wm * h / 2) * h
            y += vm * np.sin(phi + wm * h / 2) * h
            phi += wm * h
            v, w = v1, w1
    return t, uR, uL, np.array(out)


@pytest.mark.parametrize("robot", [0, 1, 2], ids=["robot1", "robot2", "robot3"])
def test_recovers_the_seeds_constants(robot):
    # Measurement noise: 1 mm in position, 0.01 rad in heading (seeded).
    rng = np.random.default_rng(10 + robot)
    t, uR, uL, P = _truth(SEED[robot], (-0.5, 0.35 - 0.35 * robot, 0.0))
    meas = P + rng.normal(0, 1, P.shape) * [1e-3, 1e-3, 0.01]
    meas[rng.random(len(t)) < 0.05] = np.nan          # 5 % missed detections
    fit = fit_motor_model(t, uR, uL, *meas.T)
    for k in ("Kv", "Tv", "Kphi", "Tphi"):
        true, est, se = getattr(SEED[robot], k), getattr(fit.model, k), getattr(fit.stderr, k)
        assert est == pytest.approx(true, rel=0.05), k
        assert 0 < se < 0.05 * true and abs(est - true) < 5 * se, (k, est, se)
    # The residuals are the measurement noise: RMS of the 2-D position residual ~ 1 mm sqrt(2).
    assert fit.rms_position == pytest.approx(1e-3 * np.sqrt(2), rel=0.15)
    assert fit.rms_heading == pytest.approx(0.01, rel=0.15)


def test_simulation_matches_the_independent_integration():
    m = SEED[2]
    t, uR, uL, P = _truth(m, (0.1, -0.2, 2.0))
    sim, v, w = simulate_poses(DT, uR, uL, m, (0.1, -0.2, 2.0))
    assert np.abs(sim[:, :2] - P[:, :2]).max() < 2e-6          # m, over ~12 cm of travel
    assert np.abs(sim[:, 2] - P[:, 2]).max() < 1e-6            # rad; the reference is trapezoidal
    # At t = 2.5 s (after 2 s of u+ = 5 V): v = Kv u+ (1 - exp(-2 / Tv)), the first-order step.
    k = int(round(2.5 / DT))
    assert v[k] == pytest.approx(m.Kv * 5 * (1 - np.exp(-2.0 / m.Tv)), rel=1e-9)


def test_degenerate_logs():
    t, uR, uL, P = _truth(SEED[0], (0, 0, 0))
    with pytest.raises(InputError, match="no speed step"):
        fit_motor_model(t, np.ones_like(t), np.ones_like(t), *P.T)
    with pytest.raises(InputError, match="no turning step"):
        fit_motor_model(t, uR * 0 + 2.0 * (t > 1), uL * 0 + 2.0 * (t > 1), *P.T)
    with pytest.raises(InputError, match="too short"):
        fit_motor_model(t[:20], uR[:20], uL[:20], *P[:20].T)
    gone = P.copy()
    gone[10:] = np.nan
    with pytest.raises(InputError, match="only 10 measured samples"):
        fit_motor_model(t, uR, uL, *gone.T)
    still = np.tile(P[:1], (len(t), 1)) + np.random.default_rng(0).normal(0, 1e-3, P.shape)
    with pytest.raises(InputError, match="not determined|not identifiable|did not converge"):
        fit_motor_model(t, uR, uL, *still.T)    # voltages applied, robot never moves


# --- the command on a step-test log -------------------------------------------------------

H_TILTED = CameraSpec(tilt_deg=25.0, yaw_deg=15.0, height=1.5).homography()


def _image(H, P):
    def proj(xy):
        p = np.column_stack([xy, np.ones(len(xy))]) @ H.T
        return p[:, :2] / p[:, 2:]
    q = proj(P[:, :2])
    d = proj(P[:, :2] + 1e-5 * np.column_stack([np.cos(P[:, 2]), np.sin(P[:, 2])])) - q
    return np.column_stack([q, np.arctan2(d[:, 1], d[:, 0])])


def _write_run(folder, H, seed=4):
    """A log.csv + summary.json as `visform run step-test` writes them: truth columns
    (deliberately wrong here, to show they are not read), the camera's measurement in
    pixels with 0.3 px / 0.01 rad noise, and the voltages."""
    rng = np.random.default_rng(seed)
    starts = [(-0.2, -0.5, 0.0), (-0.2, -0.75, 0.3), (-0.2, -1.0, -0.2)]
    runs = [_truth(m, p) for m, p in zip(SEED, starts)]
    t = runs[0][0]
    header = ["t"] + [f"{c}{i}" for i in (1, 2, 3) for c in ("x", "y", "phi", "mu", "mv", "mphi", "uR", "uL")]
    header += [f"e{k}" for k in range(1, 7)]
    cols = [t]
    for _, uR, uL, P in runs:
        z = _image(H, P) + rng.normal(0, 1, P.shape) * [0.3, 0.3, 0.01]
        z[rng.random(len(t)) < 0.03] = np.nan
        cols += [P[:, 0] * 0 + 9.0, P[:, 1] * 0 - 9.0, P[:, 2] * 0, z[:, 0], z[:, 1], z[:, 2], uR, uL]
    cols += [t * 0] * 6
    folder.mkdir(parents=True, exist_ok=True)
    with (folder / "log.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        for row in np.column_stack(cols):
            w.writerow(["" if not np.isfinite(v) else f"{v:.9g}" for v in row])
    (folder / "summary.json").write_text(json.dumps({"scenario": "step-test", "plane": "image",
                                                     "homography": H.tolist()}))


def test_command_on_an_image_plane_log(tmp_path, capsys):
    run = tmp_path / "run"
    _write_run(run, H_TILTED)
    out = tmp_path / "cal.toml"
    out.write_text('[camera]\nhomography = [[400.0, 0.0, 319.5], [0.0, -400.0, 239.5], [0.0, 0.0, 1.0]]\n')
    assert cli.main(["calibrate", "dynamics", str(run), "--out", str(out)]) == 0
    assert "Kphi" in capsys.readouterr().out
    data = tomllib.loads(out.read_text())
    assert data["camera"]["homography"][0][0] == 400.0           # kept
    for i, m in enumerate(SEED):
        got = data["robots"][str(i + 1)]
        for k in ("Kv", "Tv", "Kphi", "Tphi"):
            assert got[k] == pytest.approx(getattr(m, k), rel=0.05), (i + 1, k)
        assert data["dynamics"]["robots"][str(i + 1)]["Kv_se"] > 0
    assert (tmp_path / "cal-dynamics.png").stat().st_size > 10_000


def test_command_with_calibration_homography(tmp_path, capsys):
    run = tmp_path / "run"
    _write_run(run, H_TILTED, seed=5)
    (run / "summary.json").unlink()
    cal = tmp_path / "rig.toml"
    cal.write_text("[camera]\nhomography = " + json.dumps(H_TILTED.tolist()) + "\n")
    assert cli.main(["calibrate", "dynamics", str(run / "log.csv"), "--calibration", str(cal),
                     "--out", str(cal)]) == 0
    data = tomllib.loads(cal.read_text())
    assert data["robots"]["3"]["Kphi"] == pytest.approx(0.22, rel=0.05)


@pytest.mark.parametrize("edit,message", [
    (lambda d: (d / "log.csv").write_text("t,mu1,mv1,mphi1,uR1\n0,1,2,3,4\n"), "missing column uL1"),
    (lambda d: (d / "log.csv").write_text("t,x1,y1\n0,1,2\n"), "missing column mu1"),
    (lambda d: (d / "summary.json").unlink(), "no summary.json"),
    (lambda d: (d / "summary.json").write_text('{"plane": "image"}'), "homography: missing"),
    (lambda d: (d / "log.csv").unlink(), "no such file"),
    (lambda d: (d / "log.csv").write_text(
        "\n".join((d / "log.csv").read_text().splitlines()[:15]) + "\n"), "too short"),
], ids=["missing-uL", "not-a-run-log", "no-summary", "no-homography", "no-log", "too-short"])
def test_command_degenerate_input_exits_2(tmp_path, capsys, edit, message):
    run = tmp_path / "run"
    _write_run(run, H_TILTED)
    edit(run)
    assert cli.main(["calibrate", "dynamics", str(run), "--out", str(tmp_path / "o.toml")]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
