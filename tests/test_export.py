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
from flexctrl.export import export_c, exported_realization, replay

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
    # the torque column is the Python controller, in the realization written, on the run's readings
    aw_vec = None if aw is None else back_calculation(K, aw, integral_gain=k_i)
    written = exported_realization(K, aw_vec)
    assert (written is K) == (aw is not None or name == "lqr")  # balanced unless anti-windup or no state
    torque, command = replay(written, run.measurements, TARGET, torque_max=TORQUE_MAX, aw=aw_vec)
    assert_allclose(table[:, -1], torque, rtol=0, atol=0)
    assert np.sum(np.abs(command) > TORQUE_MAX) >= 50, "the run must saturate"
    c_torque, proc = _compile_and_dump(tmp_path / "out", name)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    # exact replay, only the round-off of the sums may differ: 1e-12 of the largest torque
    assert_allclose(c_torque, torque, rtol=1e-12, atol=1e-12 * np.abs(torque).max())
    assert proc.stdout.splitlines()[-1].startswith(f"samples {run.t_sample.size} ")
    if aw is None:
        # without anti-windup the Python controller is the engine's: its commands and applied torques, in the
        # design's own realization (the engine's)
        n_sub = round(spec.sample_time / spec.dt)
        torque, command = replay(K, run.measurements, TARGET, torque_max=TORQUE_MAX)
        assert_allclose(command, run.u_command[:-1:n_sub], rtol=1e-12, atol=1e-12 * np.abs(command).max())
        assert_allclose(torque, run.u[:-1:n_sub], rtol=1e-12, atol=1e-12)
    else:
        # anti-windup changed the state: it acted on this run
        plain, _ = replay(K, run.measurements, TARGET, torque_max=TORQUE_MAX)
        assert np.abs(plain - torque).max() > 1e-3


#: A 4th-order roll-off at 50 rad/s: written in the design's coordinates its C torque differed from Python's by
#: 4.3e-10 of the largest on these readings (the self-check's bound is 1e-12); balanced, 8.8e-14.
STEEP_ROLL_OFF = {"frequency": 50.0, "order": 4}


@needs_cc
@pytest.mark.parametrize("name, integral, aw, roll_off", [(*CASES[0], None), (*CASES[3], None),
                                                          (*CASES[0], STEEP_ROLL_OFF)])
def test_c_matches_python_on_random_readings(arm, fe_modes, tmp_path, name, integral, aw, roll_off):
    spec, design = _design(arm, fe_modes, name, integral)
    if roll_off is not None:
        design = fc.design_controller(fe_modes[0], dataclasses.replace(spec, roll_off=roll_off), modes=fe_modes[1])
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
    torque, command = replay(exported_realization(K, aw_vec), readings, targets, torque_max=TORQUE_MAX, aw=aw_vec)
    assert np.sum(np.abs(command) > TORQUE_MAX) > 100
    c_torque, proc = _compile_and_dump(tmp_path / "rand", name)
    assert proc.returncode == 0, proc.stdout
    assert_allclose(c_torque, torque, rtol=1e-12, atol=1e-12 * np.abs(torque).max())
    # and the default test vectors (seeded random readings) replay too
    export_c(K, name, tmp_path / "default", torque_max=TORQUE_MAX, anti_windup_gain=aw, integral_gain=k_i)
    c_default, proc = _compile_and_dump(tmp_path / "default", name)
    assert proc.returncode == 0, proc.stdout
    assert_allclose(c_default, _vectors(tmp_path / "default")[1][:, -1], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("roll_off", [None, STEEP_ROLL_OFF])
def test_the_written_realization_is_the_same_law_balanced(arm, fe_modes, roll_off):
    # a similarity transform leaves the transfer function alone: the frequency responses agree to the round-off of
    # evaluating (zI - A)^-1 B in the design's coordinates (eigenvector condition up to 4e8: 1e-16 x 4e8 ~ 4e-8
    # worst case), relative to the largest where the roll-off takes the gain down to round-off (1e-13 at Nyquist);
    # balanced: both Gramians, solved here by scipy from the written matrices, are one diagonal matrix (Moore 1981),
    # as nearly as the design's Gramians it was computed from allow (1e-16 x eigenvector condition 4e8, times the
    # Lyapunov operator's 1 / (1 - rho^2) ~ 500 for poles at |z| = 0.999: 2e-5 of the largest entry)
    import scipy.linalg as la

    spec, _ = _design(arm, fe_modes, "lqg")
    K = fc.design_controller(fe_modes[0], dataclasses.replace(spec, roll_off=roll_off), modes=fe_modes[1]).controller
    written = exported_realization(K)
    assert written is not K and list(written.input_labels) == list(K.input_labels)
    omega = np.logspace(-2, np.log10(0.99 * np.pi / K.dt), 60)
    H, H_written = (control.frequency_response(S, omega).complex[0] for S in (K, written))
    assert_allclose(H_written, H, rtol=5e-8, atol=1e-12 * np.abs(H).max())
    A, B, C = (np.asarray(getattr(written, k)) for k in "ABC")
    Wc, Wo = la.solve_discrete_lyapunov(A, B @ B.T), la.solve_discrete_lyapunov(A.T, C.T @ C)
    scale = np.abs(Wc).max()
    assert_allclose(Wc, Wo, rtol=0, atol=2e-5 * scale)
    assert_allclose(Wc, np.diag(np.diag(Wc)), rtol=0, atol=2e-5 * scale)
    assert np.all(np.diff(np.diag(Wc)) <= 0)  # the Hankel singular values, largest first


def test_an_integrator_or_anti_windup_is_written_as_designed(arm, fe_modes):
    # no Gramians for an integrator (a pole at z = 1), and anti-windup acts on the design's integral state
    spec, design = _design(arm, fe_modes, "lqg", 1e3)
    K = design.controller
    assert np.max(np.abs(np.linalg.eigvals(np.asarray(K.A)))) >= 1 - 1e-9
    assert exported_realization(K) is K
    _, plain = _design(arm, fe_modes, "lqg")
    assert exported_realization(plain.controller, np.zeros(plain.controller.nstates)) is plain.controller


def _undefined_symbols(folder) -> set[str]:
    """The symbols ``ctl.c`` in ``folder``, compiled strictly, leaves to be linked (skips without ``nm``)."""
    subprocess.run([CC, "-std=c99", "-pedantic", "-Werror", "-O0", "-c", "ctl.c"], cwd=folder, check=True)
    nm = shutil.which("nm")
    if nm is None:
        pytest.skip("no 'nm' to list the object's undefined symbols")
    undefined = subprocess.run([nm, "-u", "ctl.o"], cwd=folder, capture_output=True, text=True, check=True)
    return {line.split()[-1] for line in undefined.stdout.splitlines() if line.strip()}


@needs_cc
def test_c_uses_no_library_beyond_fmin_fmax_fabs(arm, fe_modes, tmp_path):
    spec, design = _design(arm, fe_modes, "lqg", 1e3)
    export_c(design.controller, "ctl", tmp_path, torque_max=1.0, anti_windup_gain=50.0,
             integral_gain=-design.regulator.K[0, -1])
    symbols = _undefined_symbols(tmp_path)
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


# --- MPC: the QP data, the Kalman filter and the step in C (the QP solver is not exported) -------------------------


@pytest.fixture(scope="module")
def mpc_parts(arm):
    # the 8-element arm (a fast closed-loop run); the MPC with the encoder's Kalman filter, blocking, every bound
    from flexctrl.mpc import mpc_design

    spec = dataclasses.replace(arm.controls["lqg"], name="mpc", design="mpc", roll_off=None, schedule=None, process_noise=1e-3, verify_elements=8,
                               t_end=1.0, torque_rate_max=200.0, tip_deflection_max=0.03, slack_weight=1e5,
                               horizon=300, move_blocks=(1, 1, 1, 2, 3, 5, 8, 13, 21, 34, 55, 89))
    fe = verification_model(arm, spec)
    modes = fc.modal_analysis(fe, method="dense")
    return spec, fe, modes, mpc_design(fe, spec, modes).controller


def _c_mpc(folder: Path, name: str, flag: str) -> tuple[list[str], subprocess.CompletedProcess]:
    flags = ["-std=c99", "-Wall", "-Wextra", "-pedantic", "-Werror", "-O2"]
    subprocess.run([CC, *flags, f"{name}.c", "driver.c", "-lm", "-o", "driver"], cwd=folder, check=True,
                   capture_output=True, text=True)
    run = subprocess.run(["./driver", "test_vectors.csv", flag], cwd=folder, capture_output=True, text=True)
    return run.stdout.splitlines(), run


@needs_cc
@pytest.mark.parametrize("max_iter", [None, 1])  # 1: every QP fails, the fallback gives those torques
def test_c_mpc_replays_a_closed_loop_run_with_the_unconstrained_qp_and_fallback_torques(mpc_parts, tmp_path,
                                                                                        max_iter):
    # exact replay: the C estimate, QP data, unconstrained minimiser and fallback give the Python torques to
    # 1e-12 of the largest, and the same kind (unconstrained / QP / fallback) on every sample; where Python's QP
    # solver gave the torque, the recorded one stands in for a solver (the C has none: MPC_SOLVER_NOTE)
    from flexctrl.export import export_mpc_c, mpc_replay
    from flexctrl.mpc import mpc_controller
    from flexctrl.workflows import verify_move

    spec, fe, modes, m = mpc_parts
    if max_iter is not None:
        m = mpc_controller(fe, m.plant.nstates // 2 - 1, sample_time=m.dt, horizon=m.horizon, weights=spec.weights,
                           torque_max=m.torque_max, torque_rate_max=m.torque_rate_max,
                           tip_deflection_max=m.tip_deflection_max, slack_weight=m.slack_weight,
                           observer=m.observer, sensors=m.observer.sensors, modes=modes, move_blocks=m.blocks,
                           settings={"max_iter": max_iter})
    closed, _ = verify_move(fe, m, spec, modes)
    files = export_mpc_c(m, "mpc", tmp_path / "out", test_run=closed)
    assert [f.name for f in files] == ["mpc.h", "mpc.c", "QP.md", "driver.c", "test_vectors.csv"]
    torque, kind = mpc_replay(m, closed.measurements, spec.target)
    n_sub = round(spec.sample_time / spec.dt)
    assert_allclose(torque, closed.u[:-1:n_sub], rtol=0, atol=0)  # the replay is the run's controller
    counts = np.bincount(kind, minlength=3)
    assert counts[1 if max_iter is None else 2] >= 100 and (max_iter is not None or counts[0] >= 100), counts
    lines, proc = _c_mpc(tmp_path / "out", "mpc", "--dump")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    c = np.array([[float(v) for v in line.split()] for line in lines[:-1]])
    assert_allclose(c[:, 0], torque, rtol=1e-12, atol=1e-12 * np.abs(torque).max())
    assert_allclose(c[:, 1], kind, rtol=0, atol=0)
    assert lines[-1].endswith("wrong_kind 0")


@needs_cc
def test_c_mpc_qp_data_equal_pythons_on_random_readings(mpc_parts, tmp_path):
    # the QP of every sample (q, l, u) from the C against MPCController.qp at the same estimate and last torque,
    # on readings no simulation produced (1e-12 of each vector's scale; no bound: +-1e30 in C, +-inf in Python)
    from flexctrl.export import export_mpc_c

    spec, fe, modes, m = mpc_parts
    rng = np.random.default_rng(11)
    n = 200
    readings = np.cumsum(0.02 * rng.standard_normal((1, n)), axis=1)
    targets = np.repeat(rng.uniform(-1, 1, n // 40), 40)
    export_mpc_c(m, "mpc", tmp_path / "out", test_run=np.vstack([readings, targets]))
    lines, proc = _c_mpc(tmp_path / "out", "mpc", "--dump-qp")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    c = np.array([[float(v) for v in line.split()] for line in lines[:-1]])
    e_r = np.eye(m.plant.nstates)[m.plant.state_labels.index("rigid_angle")]
    m.reset()
    expected = []
    for s in range(n):
        qp = m.qp(m.x_hat - targets[s] * e_r, m.u_prev)
        expected.append(np.concatenate([qp["q"], np.clip(qp["l"], -1e30, 1e30), np.clip(qp["u"], -1e30, 1e30)]))
        m.step(readings[:, s], targets[s])
    expected = np.array(expected)
    assert c.shape == expected.shape
    assert_allclose(c, expected, rtol=1e-12, atol=1e-12 * np.abs(np.where(np.abs(expected) < 1e29, expected, 0)).max())
    # and the torques and their kinds replay on these readings too
    lines, proc = _c_mpc(tmp_path / "out", "mpc", "--dump")
    assert proc.returncode == 0 and lines[-1].endswith("wrong_kind 0"), proc.stdout


@needs_cc
def test_c_mpc_uses_no_library_beyond_fabs(mpc_parts, tmp_path):
    from flexctrl.export import export_mpc_c

    export_mpc_c(mpc_parts[3], "ctl", tmp_path, test_run=np.zeros((2, 3)))
    symbols = _undefined_symbols(tmp_path)
    assert symbols <= {"fabs"}, symbols


@needs_cc
def test_c_mpc_refuses_the_unconstrained_minimiser_where_only_the_tip_bound_breaks(arm, fe_modes, tmp_path):
    # state feedback, random states: on some the unconstrained minimiser meets the torque and rate bounds but not
    # the tip bound, so the QP (not the minimiser) must give the torque, in C as in Python (the kinds must agree)
    from flexctrl.export import export_mpc_c, mpc_replay
    from flexctrl.mpc import mpc_controller

    fe, modes = fe_modes
    m = mpc_controller(fe, 4, sample_time=1e-3, horizon=30, weights=arm.controls["lqr"].weights, torque_max=1.0,
                       torque_rate_max=200.0, tip_deflection_max=2e-3, slack_weight=1e6, modes=modes,
                       move_blocks=(1, 1, 2, 4))
    rng = np.random.default_rng(3)
    states = np.array([s * rng.standard_normal(m.plant.nstates) for s in np.geomspace(1e-5, 3e-2, 60)]).T
    rows = np.vstack([states, np.zeros(states.shape[1])])
    torque, kind = mpc_replay(m, states, 0.0)
    data = m.affine_qp()
    only_tip = 0
    for s in np.flatnonzero(kind == 1):  # the u_prev of sample s is the torque of sample s - 1
        e0, u_prev = states[:, s], (torque[s - 1] if s else 0.0)
        Gz = data["G"] @ (data["z_free"] @ e0)
        lo, hi = data["l_0"] + data["l_e"] @ e0 + data["l_u"] * u_prev, data["u_0"] + data["u_e"] @ e0 + data["u_u"] * u_prev
        ok = (Gz >= lo) & (Gz <= hi)
        only_tip += bool(ok[:2 * data["moves"]].all() and not ok.all())
    assert only_tip >= 3, only_tip
    export_mpc_c(m, "ctl", tmp_path, test_run=rows)
    lines, proc = _c_mpc(tmp_path, "ctl", "--dump")
    assert proc.returncode == 0 and lines[-1].endswith("wrong_kind 0"), proc.stdout


@needs_cc
def test_c_mpc_with_osqps_generated_solver_replays_the_python_osqp_mpc(arm, fe_modes, tmp_path):
    # the bonus of issue 22: qp_solver = "osqp" without the tip bound, OSQP's own code generation behind
    # mpc_osqp_solve, the whole MPC in C on the readings of a closed-loop run against the Python MPC's torques.
    # With adaptive_rho off both run the same ADMM iterations (embedded OSQP cannot adapt rho): 1e-12 relative
    from flexctrl.export import export_mpc_c, mpc_replay
    from flexctrl.mpc import mpc_controller

    fe, modes = fe_modes
    m = mpc_controller(fe, 4, sample_time=1e-3, horizon=40, weights=arm.controls["lqr"].weights, torque_max=1.0,
                       torque_rate_max=200.0, modes=modes, move_blocks=(1, 1, 2, 4, 8), qp_solver="osqp",
                       settings={"adaptive_rho": False})
    A, B = np.asarray(m.plant.A), np.asarray(m.plant.B)[:, 0]
    x, states = np.zeros(m.plant.nstates), []
    m.reset()
    for _ in range(1200):  # the state-feedback MPC on its own plant: a 0.5 rad move
        states.append(x.copy())
        x = A @ x + B * m.step(x, 0.5)
    states = np.array(states).T
    torque, kind = mpc_replay(m, states, 0.5)
    assert np.sum(kind == 1) >= 50 and np.sum(kind == 0) >= 50, np.bincount(kind)
    files = export_mpc_c(m, "mpc", tmp_path, test_run=np.vstack([states, np.full(1200, 0.5)]))
    assert {"mpc_osqp.c", "driver_osqp.c", "osqp"} <= {f.name for f in files}
    sources = ["mpc.c", "mpc_osqp.c", "osqp/mpc_osqp_workspace.c",
               *sorted(str(p.relative_to(tmp_path)) for p in (tmp_path / "osqp" / "src").glob("[a-z]*.c")), "driver_osqp.c"]
    subprocess.run([CC, "-std=c99", "-O2", "-Iosqp", "-Iosqp/inc/public", "-Iosqp/inc/private", *sources, "-lm",
                    "-o", "driver_osqp"], cwd=tmp_path, check=True, capture_output=True, text=True)
    run = subprocess.run(["./driver_osqp", "test_vectors.csv", "--dump"], cwd=tmp_path, capture_output=True, text=True)
    c = np.array([[float(v) for v in line.split()] for line in run.stdout.splitlines()[:-1]])
    assert_allclose(c[:, 0], torque, rtol=1e-12, atol=1e-12)
    assert_allclose(c[:, 1], kind, rtol=0, atol=0)
