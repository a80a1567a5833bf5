"""C export (flexctrl.export): the compiled C controller against the Python one, and back-calculation anti-windup.

Oracles: the exported C compiled by the system compiler and run on the test vectors (an exact replay:
the same sums in the same order, so only round-off may differ, 1e-12 of the largest torque); the
closed-loop engine's own commands (flexctrl.closed_loop, sample by sample with ``energy=True``); the
closed-form relaxation of the back-calculation tracking loop; the issue-22 criterion for anti-windup
(overshoot < 5 % on the 0.5 rad move with integral = 1e3, torque_max = 1).
"""

import dataclasses
import shutil
import subprocess
from pathlib import Path

import control
import numpy as np
import pytest
from numpy.testing import assert_allclose

import flexctrl as fc
from flexctrl.closed_loop import simulate_closed_loop
from flexctrl.workflows import verification_model
from flexctrl.errors import RequestError
from flexctrl.control_law import back_calculation, controller_matrices, saturated_step
from flexctrl.export import export_c, replay

CC = shutil.which("cc")
needs_cc = pytest.mark.skipif(CC is None, reason="no system C compiler 'cc' on PATH")
TARGET, TORQUE_MAX, T_RUN = 0.5, 1.0, 2.0


@pytest.fixture(scope="module")
def arm():
    return fc.load_arm(fc.bundled_model())


@pytest.fixture(scope="module")
def fe_modes(arm):
    fe = verification_model(arm, arm.controls["lqg"])  # the 32-element arm both bundled designs verify on
    return fe, fc.modal_analysis(fe, method="dense")


def _design(arm, fe_modes, name, integral=None):
    fe, modes = fe_modes
    spec = dataclasses.replace(arm.controls[name], integral=integral)
    return spec, fc.design_controller(fe, spec, modes=modes)


def _run(fe_modes, controller, spec):
    fe, modes = fe_modes
    # energy=True: the engine's sample-by-sample path, one matrix-vector product per sample
    return simulate_closed_loop(fe, controller, T_RUN, spec.dt, target=TARGET, torque_max=TORQUE_MAX,
                                modes=modes, energy=True)


def _compile_and_dump(folder: Path, name: str) -> tuple[np.ndarray, subprocess.CompletedProcess]:
    flags = ["-std=c99", "-Wall", "-Wextra", "-pedantic", "-Werror", "-O2"]
    subprocess.run([CC, *flags, f"{name}.c", "driver.c", "-lm", "-o", "driver"], cwd=folder, check=True,
                   capture_output=True, text=True)
    run = subprocess.run(["./driver", "test_vectors.csv", "--dump"], cwd=folder, capture_output=True, text=True)
    lines = run.stdout.splitlines()
    return np.array([float(v) for v in lines[:-1]]), run


def _vectors(folder: Path) -> tuple[list[str], np.ndarray]:
    text = (folder / "test_vectors.csv").read_text().splitlines()
    return text[0].split(","), np.array([[float(v) for v in row.split(",")] for row in text[1:]])


CASES = [  # (design, integral weight, anti-windup tracking rate [1/s])
    ("lqg", None, None),  # roll-off filter, 16 states, encoder
    ("lqr", None, None),  # static state feedback: 14 modal states in, no controller state
    ("lqr", 1e3, 100.0),  # integral action with back-calculation
    ("lqg", 1e3, 100.0),  # integral action behind the roll-off filter
]


@needs_cc
@pytest.mark.parametrize("name, integral, aw", CASES)
def test_c_matches_python_over_a_closed_loop_run(arm, fe_modes, tmp_path, name, integral, aw):
    spec, design = _design(arm, fe_modes, name, integral)
    K = design.controller
    run = _run(fe_modes, K, spec)
    k_i = None if integral is None else -design.regulator.K[0, -1]
    files = export_c(K, name, tmp_path / "out", torque_max=TORQUE_MAX, anti_windup_gain=aw, integral_gain=k_i,
                     test_run=run)
    assert [f.name for f in files] == [f"{name}.h", f"{name}.c", "driver.c", "test_vectors.csv"]
    header, table = _vectors(tmp_path / "out")
    sensors = [n for n in K.input_labels if n != "target"]
    assert header == [*sensors, "target", "torque"]
    assert table.shape == (run.t_sample.size, len(sensors) + 2)
    assert_allclose(table[:, :-2].T, run.measurements, rtol=0, atol=0)  # %.17g reads back exactly
    # the torque column is the Python controller on the run's readings
    aw_vec = None if aw is None else back_calculation(K, aw, integral_gain=k_i)
    torque, command = replay(K, run.measurements, TARGET, torque_max=TORQUE_MAX, aw=aw_vec)
    assert_allclose(table[:, -1], torque, rtol=0, atol=0)
    assert np.sum(np.abs(command) > TORQUE_MAX) >= 50, "the run must saturate"
    c_torque, proc = _compile_and_dump(tmp_path / "out", name)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    # exact replay, only the round-off of the sums may differ: 1e-12 of the largest torque
    assert_allclose(c_torque, torque, rtol=1e-12, atol=1e-12 * np.abs(torque).max())
    assert proc.stdout.splitlines()[-1].startswith(f"samples {run.t_sample.size} ")
    if aw is None:
        # without anti-windup the Python controller is the engine's: its commands and applied torques
        n_sub = round(spec.sample_time / spec.dt)
        assert_allclose(command, run.u_command[:-1:n_sub], rtol=1e-12, atol=1e-12 * np.abs(command).max())
        assert_allclose(torque, run.u[:-1:n_sub], rtol=1e-12, atol=1e-12)
    else:
        # anti-windup changed the state: it acted on this run
        plain, _ = replay(K, run.measurements, TARGET, torque_max=TORQUE_MAX)
        assert np.abs(plain - torque).max() > 1e-3


@needs_cc
@pytest.mark.parametrize("name, integral, aw", [CASES[0], CASES[3]])
def test_c_matches_python_on_random_readings(arm, fe_modes, tmp_path, name, integral, aw):
    spec, design = _design(arm, fe_modes, name, integral)
    K = design.controller
    k_i = None if integral is None else -design.regulator.K[0, -1]
    rng = np.random.default_rng(7)
    n = 3000
    # readings no simulation produced: steps and white noise in the hub angle, a changing target
    readings = np.repeat(rng.uniform(-1, 1, n // 100), 100)[None, :] + 0.05 * rng.standard_normal((1, n))
    targets = np.repeat(rng.uniform(-2, 2, n // 500), 500)
    export_c(K, name, tmp_path / "rand", torque_max=TORQUE_MAX, anti_windup_gain=aw, integral_gain=k_i,
             test_run=np.vstack([readings, targets]))
    aw_vec = None if aw is None else back_calculation(K, aw, integral_gain=k_i)
    torque, command = replay(K, readings, targets, torque_max=TORQUE_MAX, aw=aw_vec)
    assert np.sum(np.abs(command) > TORQUE_MAX) > 100
    c_torque, proc = _compile_and_dump(tmp_path / "rand", name)
    assert proc.returncode == 0, proc.stdout
    assert_allclose(c_torque, torque, rtol=1e-12, atol=1e-12 * np.abs(torque).max())
    # and the default test vectors (seeded random readings) replay too
    export_c(K, name, tmp_path / "default", torque_max=TORQUE_MAX, anti_windup_gain=aw, integral_gain=k_i)
    c_default, proc = _compile_and_dump(tmp_path / "default", name)
    assert proc.returncode == 0, proc.stdout
    assert_allclose(c_default, _vectors(tmp_path / "default")[1][:, -1], rtol=1e-12, atol=1e-12)


@needs_cc
def test_c_uses_no_library_beyond_fmin_fmax_fabs(arm, fe_modes, tmp_path):
    spec, design = _design(arm, fe_modes, "lqg", 1e3)
    export_c(design.controller, "ctl", tmp_path, torque_max=1.0, anti_windup_gain=50.0,
             integral_gain=-design.regulator.K[0, -1])
    subprocess.run([CC, "-std=c99", "-pedantic", "-Werror", "-O0", "-c", "ctl.c"], cwd=tmp_path, check=True)
    nm = shutil.which("nm")
    if nm is None:
        pytest.skip("no 'nm' to list the object's undefined symbols")
    undefined = subprocess.run([nm, "-u", "ctl.o"], cwd=tmp_path, capture_output=True, text=True, check=True)
    symbols = {line.split()[-1] for line in undefined.stdout.splitlines() if line.strip()}
    assert symbols <= {"fmin", "fmax", "fabs"}, symbols  # no malloc, no other libm
    assert "malloc" not in (tmp_path / "ctl.c").read_text()


def test_back_calculation_relaxes_the_command_at_the_tracking_rate(arm, fe_modes):
    # closed form: with constant readings and the drive saturated, command_k - c* = (1 - k_aw h)^k (command_0 - c*),
    # c* = torque_max + k_i h e / (k_aw h) (the tracking loop's fixed point, Astrom & Hagglund 2006, sec. 3.5)
    spec, design = _design(arm, fe_modes, "lqr", 1e3)
    K = design.controller
    A, B, C, D = controller_matrices(K)
    k_aw, h = 200.0, spec.sample_time
    aw = back_calculation(K, k_aw)
    u = np.zeros(K.ninputs)
    names = list(K.input_labels)
    u[names.index("target")] = 0.5  # at rest at 0: the error e = hub - target = -0.5
    x = np.zeros(1)
    commands = []
    for _ in range(60):
        x, torque, command = saturated_step(A, B, C, D, x, u, 1.0, aw)
        assert torque == 1.0
        commands.append(command)
    k_i = C[0, 0]
    fixed = 1.0 + k_i * h * (-0.5) / (k_aw * h)
    k = np.arange(60)
    assert_allclose(commands, fixed + (1 - k_aw * h) ** k * (commands[0] - fixed), rtol=1e-12)


@pytest.mark.parametrize("name", ["lqr", "lqg"])
def test_anti_windup_overshoot_below_5_percent_on_the_full_modal_plant(arm, fe_modes, name):
    # issue 22: integral = 1e3, torque_max = 1, 0.5 rad move: overshoot < 5 % with anti-windup. The arm is every
    # FE mode of the 32-element model, sampled exactly (zero-order hold) at the controller's period.
    fe, modes = fe_modes
    spec, design = _design(arm, fe_modes, name, 1e3)
    K = design.controller
    A, B, C, D = controller_matrices(K)
    sensors = [n for n in K.input_labels if n != "target"]
    full = fc.plant(fe, fe.n_dof - 1, ["hub_angle"], modes=modes, dt=spec.sample_time)
    Ap, Bp, Cp = (np.asarray(m) for m in (full.A, full.B, full.C))
    rows = [Cp[0] if s == "hub_angle" else np.eye(Ap.shape[0])[full.state_labels.index(s)] for s in sensors]
    read = np.array(rows)
    aw = back_calculation(K, 100.0, integral_gain=-design.regulator.K[0, -1])
    peaks = {}
    for label, a in (("off", None), ("on", aw)):
        xp, xc, hub = np.zeros(Ap.shape[0]), np.zeros(A.shape[0]), []
        for _ in range(4000):
            y = read @ xp
            xc, torque, _ = saturated_step(A, B, C, D, xc, np.append(y, TARGET), TORQUE_MAX, a)
            xp = Ap @ xp + Bp[:, 0] * torque
            hub.append(float(Cp[0] @ xp))
        peaks[label] = max(hub)
        final = hub[-1]
    assert peaks["off"] > 1.5 * TARGET  # the windup the issue measured
    assert peaks["on"] < 1.05 * TARGET, peaks
    assert_allclose(final, TARGET, atol=1e-3)  # integral action still removes the offset


def test_refused_requests(arm, fe_modes, tmp_path):
    spec, design = _design(arm, fe_modes, "lqg")
    K = design.controller
    with pytest.raises(RequestError, match=r"name = 'my-lqg': expected a C identifier"):
        export_c(K, "my-lqg", tmp_path)
    with pytest.raises(RequestError, match=r"name = 'double': expected a C identifier"):
        export_c(K, "double", tmp_path)
    with pytest.raises(RequestError, match="anti_windup_gain: expected a torque_max"):
        export_c(K, "k", tmp_path, anti_windup_gain=10.0)
    with pytest.raises(RequestError, match="no state 'hub_angle_integral'"):
        export_c(K, "k", tmp_path, torque_max=1.0, anti_windup_gain=10.0)
    with pytest.raises(RequestError, match=r"torque_max = -1.0: expected a torque > 0 \[N m\]"):
        export_c(K, "k", tmp_path, torque_max=-1.0)
    _, integ = _design(arm, fe_modes, "lqg", 1e3)
    with pytest.raises(RequestError, match="integral_gain: expected the regulator's torque per unit integral"):
        export_c(integ.controller, "k", tmp_path, torque_max=1.0, anti_windup_gain=10.0)
    with pytest.raises(RequestError, match=r"anti_windup_gain = 2000.0: expected a tracking rate > 0 and <= "
                                           r"1/sample_time = 1000 \[1/s\]"):
        export_c(integ.controller, "k", tmp_path, torque_max=1.0, anti_windup_gain=2000.0, integral_gain=-30.0)
    with pytest.raises(RequestError, match="expected a discrete-time system"):
        export_c(control.ss([[0.0]], [[1.0, 1.0]], [[1.0]], [[0.0, 0.0]]), "k", tmp_path)
    with pytest.raises(RequestError, match=r"test_run has shape \(3, 4\): expected a ClosedLoopResult or rows"):
        export_c(K, "k", tmp_path, test_run=np.zeros((3, 4)))
    assert not any(tmp_path.iterdir())  # nothing written by a refused request


def test_output_written_whole_or_not_at_all(arm, fe_modes, tmp_path, monkeypatch):
    _, design = _design(arm, fe_modes, "lqg")
    calls = []
    original = Path.write_text

    def failing(self, text, *args, **kwargs):
        calls.append(self.name)
        if self.name == "driver.c":
            raise OSError(28, "No space left on device")
        return original(self, text, *args, **kwargs)

    monkeypatch.setattr(Path, "write_text", failing)
    with pytest.raises(OSError, match="No space left on device"):
        export_c(design.controller, "lqg", tmp_path / "out", torque_max=1.0)
    assert "driver.c" in calls
    assert not (tmp_path / "out").exists()
    assert [p.name for p in tmp_path.iterdir()] == []  # no staging folder left either
