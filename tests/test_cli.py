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
from conftest import MODELS, strict_loads

PAPER = str(MODELS / "bazezew_pinpin.toml")


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize("name", ["models/bazezew_pinpin.toml", "bazezew_pinpin", "bazezew_pinpin.toml"])
def test_a_bundled_model_named_where_there_is_no_such_file(capsys, tmp_path, monkeypatch, name):
    # after pip install the README's `flexctrl modes models/bazezew_pinpin.toml` runs from a folder without models/:
    # the bundled file stands in, and says so; the same numbers as the file named by its path
    monkeypatch.chdir(tmp_path)
    code, out, err = run(capsys, "modes", name, "--json", "--elements", "8")
    assert code == 0 and err.startswith(f"flexctrl: no {name} here: the bundled bazezew_pinpin.toml (")
    _, direct, _ = run(capsys, "modes", PAPER, "--json", "--elements", "8")
    assert json.loads(out)["frequencies_rad_s"] == json.loads(direct)["frequencies_rad_s"]
    code, _, err = run(capsys, "modes", "models/no_such_model.toml")
    assert code == 2 and "cannot read model file" in err and "bundled" not in err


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
    assert code == 2 and "--dt 5: expected dt <= t_end = 2 s" in err
    assert not (tmp_path / "out").exists()


def test_bad_model_file_exits_2_with_one_line_and_no_traceback(write_model):
    path = write_model(replace={"elements = 4": "elements = -3"})
    proc = subprocess.run([sys.executable, "-m", "flexctrl.cli", "modes", str(path)], capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.strip() == f"flexctrl: error: {path}: [mesh] elements = -3: expected an integer >= 1"
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize("argv, message", [
    (["modes", PAPER, "--elements", "0"], "flexctrl: error: modes: argument --elements: '0': expected a whole number >= 1 "
                                          "(see flexctrl modes --help)\n"),
    (["simulate", PAPER, "--dt", "nan"], "flexctrl: error: simulate: argument --dt: 'nan': expected a finite number > 0 "
                                         "(see flexctrl simulate --help)\n"),
    (["frobnicate"], "flexctrl: error: argument command: invalid choice: 'frobnicate'"),
])
def test_bad_options_are_refused_in_one_line(capsys, argv, message):
    assert main(argv) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.startswith(message) and err.count("\n") == 1


def test_help_and_version_return_0(capsys):
    assert main(["--version"]) == 0 and capsys.readouterr().out.startswith("flexctrl ")
    assert main(["modes", "--help"]) == 0 and "--n-modes" in capsys.readouterr().out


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


@pytest.mark.parametrize("argv", [
    ["--help"],
    ["control", "--help"],
    ["modes", "no-such-model.toml"],  # a refusal: the file is missing
    ["control", PAPER, "--design", "lqr", "--spec", "nope"],  # a refusal of the spec, from the model file alone
    ["plan", PAPER, "--angle", "0.5"],  # a refusal: neither --time nor --min-time
])
def test_help_and_refusals_start_without_scipy(argv):
    """Issue 24: every command starts in <= 0.5 s. Python + numpy take ~0.13 s here, scipy.sparse alone ~0.25 s
    more, so the parser, the model file's checks and the refusals must not import scipy."""
    from test_init import loaded_heavy_modules

    code = ("import contextlib, io\nfrom flexctrl.cli import main\n"
            "with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()), "
            f"contextlib.suppress(SystemExit):\n    main({argv!r})")
    assert loaded_heavy_modules(code, heavy=("scipy",)) == []


@pytest.mark.parametrize("argv, message", [
    (["simulate", PAPER, "--dt", "1e-9"], r"^--dt 1e-09 with \[scenario\.paper\] t_end 2 s is 2e\+09 steps \(\d+ GiB of "
                                          r"outputs\); the limit is 1e\+07 steps and 4 GiB: use a larger --dt"),
    (["simulate", PAPER, "--t-end", "1e6"], r"^\[scenario\.paper\] dt 0\.0001 with --t-end 1e\+06 s is 1e\+10 steps"),
    (["modes", PAPER, "--elements", "1000000"], r"^--elements 1000000 is 2e\+06 DOFs; the limit is 20000 elements"),
    (["control", PAPER, "--design", "lqr", "--t-end", "1e5"], r"^\[control\.lqr\] dt 0\.0001 with --t-end 1e\+05 s is "
                                                              r"1e\+09 steps"),
    (["control", PAPER, "--design", "lqr", "--target", "1e9"], r"^--target 1e\+09 rad with \[control\.lqr\] torque_max "
                                                               r"1 N m needs 6e\+04 s even for a rigid arm"),
    (["control", PAPER, "--design", "lqg", "--torque-max", "1e-300"], r"with --torque-max 1e-300 N m needs 1\.342e\+150 s"),
    # the design is made and verified on [control.lqr] verify_elements = 32, not on the [mesh] of 4 elements
    (["control", PAPER, "--design", "lqr", "--n-modes", "10000"], r"^--n-modes 10000: expected at most 64 \(the "
                                                                  r"flexible DOFs of this 32-element model\)"),
    (["control", PAPER, "--design", "lqr", "--elements", "4", "--n-modes", "9"], r"^--n-modes 9: expected at most 8"),
    (["plan", PAPER, "--angle", "0.5", "--time", "1e5"], r"^--time 100000: a move of 1e\+05 s is replayed .*1e\+10 steps"),
    (["plan", PAPER, "--angle", "1e9", "--min-time"], r"^--angle 1e\+09 with --torque-max 0\.5 \(at least the rigid "
                                                      r"bang-bang\): a move of 8\.485e\+04 s"),
    (["plan", PAPER, "--angle", "0.5", "--time", "2.5", "--intervals", "1000000"], r"^--intervals 1000000: the limit is "
                                                                                   r"5000 intervals"),
    (["plan", PAPER, "--angle", "0.5", "--time", "2.5", "--intervals", "17"], r"^--intervals 17: a rest-to-rest plan of "
                                                                              r"8 modes has 18 end conditions"),
    (["plan", PAPER, "--angle", "0.5", "--min-time", "--intervals", "8"], r"^--intervals 8: a rest-to-rest plan of 4 "
                                                                          r"modes has 10 end conditions, so it needs at "
                                                                          r"least 10 intervals"),
    (["plan", PAPER, "--angle", "0.5", "--time", "2.5", "--n-modes", "10000"], r"^--n-modes 10000: expected at most 8"),
    # flexctrl.planner's aliasing refusal, named as the command line names it
    (["plan", PAPER, "--elements", "32", "--angle", "3", "--time", "2.5", "--intervals", "120", "--torque-max", "20",
      "--n-modes", "6"], r"^--intervals 120: flexible mode 5 \(604\.5 rad/s\) .* use --intervals 119 or 122, "
                         r"--intervals >= 682 .*, --n-modes <= 4$"),
    (["modes", PAPER, "--out", "/proc/x"], r"^--out /proc/x: cannot write there"),
    # named as the command line names them (they said n_modes = 20, spin = 1000.0)
    (["control", PAPER, "--design", "lqr", "--sensors", "encoder"], r"^--sensors encoder: only for --design lqg "
                                                                     r"or mpc \(an LQR reads the plant's modal states"),
    (["modes", PAPER, "--n-modes", "20"], r"^--n-modes 20: expected at most 8 \(the flexible DOFs of this 4-element"),
    (["modes", PAPER, "--spin", "1000"], r"^--spin 1000: the centrifugal pull stretches the arm"),
])
def test_requests_that_cannot_be_met_are_refused_before_they_run(capsys, tmp_path, argv, message):
    import re
    import time

    start = time.process_time()  # CPU time, not wall: a busy box (load >= 7) must not fail a refusal
    code, out, err = run(capsys, *argv)
    assert code == 2 and out == ""
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("flexctrl: error: "), err
    assert re.search(message, lines[0][len("flexctrl: error: "):]), lines[0]
    assert "flexctrl-stage" not in err
    assert time.process_time() - start < 2.0  # s of CPU: refused from the request, before the heavy work


def test_control_checks_n_modes_on_the_mesh_it_designs_on_and_assembles_it_once(capsys, monkeypatch):
    # models/bazezew_pinpin.toml: [mesh] elements = 4 (8 flexible modes), [control.lqg] verify_elements = 32
    # (64): 10 modes is a valid design there, and compare_move gets that 32-element model (so it does not
    # re-mesh), assembled once
    import flexctrl.fe as fe_module
    import flexctrl.workflows as cl

    assembled, seen = [], []
    real = fe_module.assemble  # the command imports it when it runs, after the model file is checked
    monkeypatch.setattr(fe_module, "assemble", lambda arm: assembled.append(arm.elements) or real(arm))

    class Stop(BaseException):  # not an Exception: main reports those as internal errors
        pass

    def fake_compare_move(fe, spec, **kwargs):
        seen.append((fe.n_elements, spec.n_modes))
        raise Stop

    monkeypatch.setattr(cl, "compare_move", fake_compare_move)
    with pytest.raises(Stop):
        main(["control", PAPER, "--design", "lqg", "--n-modes", "10"])
    assert assembled == [32] and seen == [(32, 10)]


def test_control_target_zero_stays_put(capsys):
    code, out, _ = run(capsys, "control", PAPER, "--design", "lqr", "--target", "0", "--t-end", "1", "--json")
    assert code == 0
    summary = strict_loads(out)
    assert summary["target_rad"] == 0.0 and summary["bangbang_time_s"] == 0.0
    # nothing drives an arm at rest toward 0 rad: torque, angle and tip stay exactly zero (no noise in this spec)
    assert summary["closed_loop"]["peak_torque_nm"] == 0.0 and summary["closed_loop"]["final_hub_angle_rad"] == 0.0
    assert summary["vibration_reduction"] is None  # no open-loop vibration to reduce: null, not NaN


@pytest.mark.parametrize("argv", [
    ["modes", PAPER, "--json"],
    ["simulate", PAPER, "--t-end", "0.2", "--dt", "1e-3", "--json"],
    ["pzmap", PAPER, "--output", "tip_position", "--json"],
    ["control", PAPER, "--design", "lqg", "--t-end", "2", "--json"],
])
def test_json_output_is_strict(capsys, argv):
    code, out, _ = run(capsys, *argv)
    assert code in (0, 1)
    strict_loads(out)


def test_json_files_name_the_published_folder(capsys, tmp_path):
    code, out, _ = run(capsys, "simulate", PAPER, "--t-end", "0.2", "--dt", "1e-3", "--out", str(tmp_path / "o"), "--json")
    assert code == 0
    files = strict_loads(out)["files"]
    assert files and all(f.startswith(str(tmp_path / "o") + "/") for f in files)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["o"]


def test_ctrl_c_exits_130_with_one_line_and_no_traceback(tmp_path):
    import os
    import signal

    # a 100 s closed loop reports progress once the heavy work has started
    proc = subprocess.Popen([sys.executable, "-m", "flexctrl.cli", "control", PAPER, "--design", "lqr", "--elements", "64",
                             "--t-end", "100", "--out", str(tmp_path / "out")], stderr=subprocess.PIPE,
                            stdout=subprocess.DEVNULL, text=True, env={**os.environ, "PYTHONPATH": str(MODELS.parent)})
    first = proc.stderr.readline()
    assert first.startswith("closed loop:"), first
    proc.send_signal(signal.SIGINT)
    rest = proc.stderr.read()
    assert proc.wait(timeout=20) == 130
    lines = [ln for ln in rest.splitlines() if not ln.startswith("closed loop:")]
    assert lines == ["flexctrl: interrupted (Ctrl-C)"] and "Traceback" not in rest
    assert list(tmp_path.iterdir()) == []


def test_sigterm_while_writing_exits_143_and_leaves_no_staging_folder(capsys, tmp_path, monkeypatch):
    import os
    import signal

    import flexctrl.plots

    def killed_while_plotting(modes, path):
        path.write_bytes(b"half a PNG")
        os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(flexctrl.plots, "plot_mode_shapes", killed_while_plotting)
    before = signal.getsignal(signal.SIGTERM)
    code, out, err = run(capsys, "modes", PAPER, "--out", str(tmp_path / "out"))
    assert code == 143 and err == "flexctrl: terminated (SIGTERM)\n"
    assert list(tmp_path.iterdir()) == []  # neither out nor .out.flexctrl-stage-*
    assert signal.getsignal(signal.SIGTERM) is before  # main() restores the caller's handler


@pytest.mark.parametrize("damping", ["modal_ratio = 1.5", "modal_ratio = [0.5, 1.0, 3.0]", "rayleigh = [0.0, 1e-3]"])
def test_overdamped_arms_give_numbers_not_nan(write_model, capsys, damping):
    # overdamped and critically damped modes are physical (and allowed by docs/model-file.md): every result a
    # finite number in strict JSON; the rigid move of the paper's bang-bang is theta = 0.1 * 0.25^2 / 0.9 rad
    path = write_model(replace={"[mesh]": f"[damping]\n{damping}\n[mesh]"})
    code, out, _ = run(capsys, "simulate", str(path), "--elements", "8", "--json")
    summary = strict_loads(out)
    assert code == 0 and all(v is not None for v in summary.values())
    # (measured 4e-8 off: (dt / duration)^2 of the 1e-4 s grid)
    assert_allclose(summary["rigid_angle_final"], 0.1 * 0.25**2 / 0.9, rtol=1e-6)
    code, out, _ = run(capsys, "control", str(path), "--design", "lqr", "--elements", "8", "--json")
    summary = strict_loads(out)
    assert code in (0, 1)
    assert all(v is not None for v in summary["closed_loop"].values() if not isinstance(v, bool))


def _lapack_fails(*args, **kwargs):
    raise np.linalg.LinAlgError("Eigenvalues did not converge")


def test_internal_error_is_not_the_users(capsys, monkeypatch):
    # a LAPACK failure inside the modal analysis is flexctrl's problem, not a refused request
    # (flexctrl.errors; the exit statuses in flexctrl.cli's docstring)
    import scipy.linalg

    monkeypatch.setattr(scipy.linalg, "eigh", _lapack_fails)
    monkeypatch.delenv("FLEXCTRL_DEBUG", raising=False)
    code, out, err = run(capsys, "modes", PAPER, "--json")
    assert code == 3 and out == ""
    assert err.splitlines() == ["flexctrl: internal error: LinAlgError: Eigenvalues did not converge "
                                "(run with --debug for the traceback)"]


@pytest.mark.parametrize("where", ["after", "before", "environment"])
def test_debug_prints_the_traceback(capsys, monkeypatch, where):
    import scipy.linalg

    monkeypatch.setattr(scipy.linalg, "eigh", _lapack_fails)
    argv = ["modes", PAPER, "--json"]
    if where == "after":
        argv.append("--debug")
    elif where == "before":
        argv.insert(0, "--debug")
    else:
        monkeypatch.setenv("FLEXCTRL_DEBUG", "1")
    code, _, err = run(capsys, *argv)
    assert code == 3
    assert "Traceback (most recent call last)" in err and "_lapack_fails" in err
    assert err.splitlines()[-1] == "flexctrl: internal error: LinAlgError: Eigenvalues did not converge"


def test_refused_request_still_exits_2(capsys):
    code, out, err = run(capsys, "modes", PAPER, "--spin", "-1")
    assert code == 2 and out == ""
    assert err.splitlines() == ["flexctrl: error: --spin -1.0: expected a finite hub rate >= 0 [rad/s]"]


def test_modes_spin_out_writes_its_table(capsys, tmp_path):
    # issue 24: `modes --spin --out DIR` wrote nothing and said nothing; the CSV holds what JSON prints
    code, out, _ = run(capsys, "modes", PAPER, "--spin", "3", "--elements", "8", "--out", str(tmp_path), "--json")
    data = strict_loads(out)
    assert code == 0 and data["files"] == [str(tmp_path / "spin_frequencies.csv")]
    with open(tmp_path / "spin_frequencies.csv") as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["mode", "omega_rad_s", "f_hz", "at_rest_rad_s"]
    table = np.array(rows[1:], dtype=float)
    assert_allclose(table[:, 1], data["frequencies_rad_s"], rtol=1e-11)  # written to 12 significant digits
    # at rest, the hub clamped to the shaft: the clamped-free (cantilever) beam, omega_1 = 1.8751^2 sqrt(EI/rhoA)/L^2
    assert_allclose(table[0, 3], 1.875104**2 * np.sqrt(20.0 / 0.8) / 1.5**2, rtol=1e-4)


@pytest.mark.parametrize("zeta, declared, expected", [
    (None, 1e-3, "no modal damping up to 0.5 makes the undamped loop stable: NOT spillover-robust"),
    (1e-10, 1e-3, "undamped it needs zeta <= 1e-10, the least resolved (spillover-robust"),  # the bisection's floor
    (2.2e-6, 1e-3, "undamped it needs zeta >= 2.2e-06 (spillover-robust"),
    (1e-10, None, "damping margin zeta* <= 1e-10 (spillover-robust"),
])
def test_the_stability_line_says_what_the_damping_margin_means(zeta, declared, expected):
    # the review found "undamped it needs zeta >= 1e-10" (1e-10 is where the bisection stops: an upper bound) and
    # "no modal damping up to 0.5 makes undamped it stable"
    from flexctrl.cli import stability_line

    summary = {"stability": "stable", "unstable_modes": [], "marginal_modes": 0, "damping_margin": zeta,
               "verify_damping": declared, "spillover_robust": zeta is not None and zeta <= 1e-4,
               "max_pole_abs": 0.999396}
    assert expected in stability_line(summary)


@pytest.mark.parametrize("radius, shown", [(0.999396, "0.999396"), (1 - 3e-9, "0.9999999970"), (1.0, "1.000000")])
def test_a_pole_radius_is_printed_with_the_digits_that_tell_it_from_one(radius, shown):
    from flexctrl.cli import stability_line

    summary = {"stability": "stable", "unstable_modes": [], "marginal_modes": 0, "damping_margin": 2e-6,
               "verify_damping": 1e-3, "spillover_robust": True, "max_pole_abs": radius}
    assert f"max |z| = {shown};" in stability_line(summary)


def test_control_says_which_payload_s_design_a_scheduled_spec_ran(capsys, write_model):
    # a 0.3 kg arm on the schedule [0, 0.5]: 0.5 is nearer (0.2 kg against 0.3 kg), so its design runs; the review
    # found the control text and JSON silent about it
    path = write_model(replace={"tip_mass = 0.0          # kg": "tip_mass = 0.3          # kg"})
    code, out, _ = run(capsys, "control", str(path), "--design", "lqg", "--schedule", "0,0.5", "--t-end", "2", "--json")
    assert code == 0
    assert json.loads(out)["schedule"] == {"payloads_kg": [0.0, 0.5], "designed_at_kg": 0.5, "arm_tip_mass_kg": 0.3}
    code, out, _ = run(capsys, "control", str(path), "--design", "lqg", "--schedule", "0,0.5", "--t-end", "2")
    assert "scheduled on 2 payloads (0..0.5 kg): the arm's tip mass 0.3 kg runs the design of 0.5 kg" in out
