"""The flexctrl command line: outputs promised by the issues, clear errors, no half-written files."""

import csv
import json
import subprocess
import sys

import numpy as np
import pytest
from numpy.testing import assert_allclose

import flexctrl as fc
from flexctrl.cli import main
from conftest import MODELS

PAPER = str(MODELS / "bazezew_pinpin.toml")


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_modes_json(capsys):
    code, out, _ = run(capsys, "modes", PAPER, "--json", "--elements", "16", "--n-modes", "4")
    assert code == 0
    data = json.loads(out)
    assert data["n_dof"] == 33 and data["rigid_modes"] == 1 and data["elements"] == 16
    freqs = np.array(data["frequencies_rad_s"])
    assert freqs.size == 4 and np.all(np.diff(freqs) > 0)
    assert_allclose(data["frequencies_hz"], freqs / (2 * np.pi), rtol=1e-15)
    # closed-form hinged-free value, 16 elements converge to ~3e-6 (h^4)
    assert_allclose(freqs[0], fc.uniform_arm_frequencies(1.5, 20.0, 0.8, n=1)[0], rtol=1e-5)


def test_modes_table_and_plot(capsys, tmp_path):
    code, out, _ = run(capsys, "modes", PAPER, "--out", str(tmp_path))
    assert code == 0 and "closed form" in out and "rigid modes: 1" in out
    assert (tmp_path / "mode_shapes.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_simulate_writes_csv_figures_and_json(capsys, tmp_path):
    code, out, _ = run(capsys, "simulate", PAPER, "--t-end", "0.6", "--dt", "1e-3", "--out", str(tmp_path), "--json")
    assert code == 0
    summary = json.loads(out)
    for key in ("t_end", "steps", "tip_position_final", "tip_position_min", "hub_angle_final", "wall_time_s"):
        assert key in summary
    assert summary["steps"] == 600 and summary["t_end"] == 0.6
    with open(tmp_path / "response.csv") as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["t", "torque", "hub_angle", "chord_angle", "tip_position", "tip_deflection",
                       "root_moment", "rigid_angle"]
    data = np.array(rows[1:], dtype=float)
    assert data.shape == (601, 8)
    assert_allclose(data[-1, 4], summary["tip_position_final"], rtol=1e-11)
    # the same numbers as the Python API
    r = fc.simulate(fc.assemble(fc.load_arm(PAPER)), fc.load_arm(PAPER).scenarios["paper"].torque, 0.6, 1e-3)
    assert_allclose(data[:, 4], r.y["tip_position"], rtol=1e-11, atol=1e-15)
    for name in ("fig5_rigid_motion", "fig6_tip_displacement", "fig7_hub_rotation"):
        assert (tmp_path / f"{name}.png").stat().st_size > 1000


def test_simulate_unknown_scenario(capsys):
    code, _, err = run(capsys, "simulate", PAPER, "--scenario", "fast")
    assert code == 2 and "--scenario 'fast': expected one of paper" in err


def test_failed_run_leaves_no_files(capsys, tmp_path):
    code, _, err = run(capsys, "simulate", PAPER, "--dt", "5", "--out", str(tmp_path / "out"))
    assert code == 2 and "dt = 5.0: expected dt <= t_end = 2.0" in err
    assert not (tmp_path / "out").exists()


def test_bad_model_file_exits_2_with_one_line_and_no_traceback(write_model):
    path = write_model(replace={"elements = 4": "elements = -3"})
    proc = subprocess.run([sys.executable, "-m", "flexctrl.cli", "modes", str(path)], capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.strip() == f"flexctrl: error: {path}: [mesh] elements = -3: expected an integer >= 1"
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize("argv, message", [
    (["modes", PAPER, "--elements", "0"], "expected a whole number >= 1"),
    (["simulate", PAPER, "--dt", "nan"], "expected a finite number > 0"),
])
def test_bad_options_are_refused_by_argparse(capsys, argv, message):
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2 and message in capsys.readouterr().err


def test_pzmap_json_and_plot(capsys, tmp_path):
    code, out, _ = run(capsys, "pzmap", PAPER, "--output", "hub_angle", "--n-modes", "3", "--elements", "16",
                       "--out", str(tmp_path), "--json")
    assert code == 0
    data = json.loads(out)
    poles = np.array(data["poles"])
    zeros = np.array(data["zeros"])
    assert poles.shape == (8, 2) and np.all(np.diff(np.hypot(*poles.T)) >= -1e-9)
    assert_allclose(poles[:2], 0.0, atol=1e-12)  # the rigid double integrator
    # collocated: zeros on the imaginary axis, interlacing with the poles
    assert_allclose(zeros[:, 0], 0.0, atol=1e-8)
    w_p, w_z = np.unique(np.round(np.abs(poles[2:, 1]), 6)), np.unique(np.round(np.abs(zeros[:, 1]), 6))
    assert np.all(w_z[:3] < w_p[:3]) and np.all(w_p[:2] < w_z[1:3])
    assert (tmp_path / "pzmap_hub_angle.png").stat().st_size > 1000


def test_bode_writes_a_png(capsys, tmp_path):
    code, out, _ = run(capsys, "bode", PAPER, "--output", "tip_position", "--n-modes", "2", "--out", str(tmp_path))
    assert code == 0 and (tmp_path / "bode_tip_position.png").stat().st_size > 1000


def test_plant_commands_refuse_too_many_modes(capsys):
    code, _, err = run(capsys, "pzmap", PAPER, "--output", "hub_angle", "--n-modes", "9")
    assert code == 2 and "--n-modes 9: expected at most 8" in err



@pytest.mark.parametrize("argv", [
    ["modes", PAPER, "--json"],
    ["modes", PAPER],
    ["simulate", PAPER, "--json"],
    ["pzmap", PAPER, "--output", "tip_position", "--json"],
    ["--help"],
    ["plan", PAPER, "--angle", "0.5"],  # a refusal: neither --time nor --min-time
    ["control", PAPER, "--design", "lqr", "--spec", "nope"],  # a refusal
])
def test_light_commands_import_no_heavy_package(argv):
    """python-control alone costs 1.25 s of start-up (issue 14): these commands must not load it."""
    from test_init import loaded_heavy_modules

    code = ("import contextlib, io\nfrom flexctrl.cli import main\n"
            "with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()), "
            f"contextlib.suppress(SystemExit):\n    main({argv!r})")
    assert loaded_heavy_modules(code) == []
