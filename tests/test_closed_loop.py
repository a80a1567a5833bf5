"""Closed loop on the full FE model: moves, spillover, the sampled-data loop itself."""

import dataclasses
import json

import control
import numpy as np
import pytest
from numpy.testing import assert_allclose

import flexctrl as fc
from flexctrl.cli import main
from flexctrl.workflows import compare_move


@pytest.fixture(scope="module")
def paper():
    arm = fc.load_arm(fc.bundled_model())
    fe = fc.assemble(arm)
    return arm, fe, fc.modal_analysis(fe)


@pytest.mark.parametrize("name, declared, verdict", [("lqr", True, "stable"), ("lqg", True, "stable"),
                                                      ("lqr", False, "marginal"), ("lqg", False, "unstable")])
def test_controllers_move_the_papers_arm_and_kill_the_vibration(paper, name, declared, verdict):
    # [control.lqr] / [control.lqg] of models/bazezew_pinpin.toml: 0.5 rad, |tau| <= 1 N m, 1 kHz, rigid + 6
    # modes, verified on the converged 32-element arm (verify_elements); LQG from the hub encoder alone
    # (noisy). On the arm the specs declare (verify_damping = 1e-3) both are stable; on the undamped
    # idealisation the LQR leaves 58 modes untouched (marginal) and the roll-off LQG's spillover needs a
    # damping of ~2e-6 to vanish. Measured undamped: residual tip vibration 257x (LQG) and 343x (LQR) below
    # the rigid bang-bang move's, which never decays (no damping).
    arm, fe, modes = paper
    spec = arm.controls[name] if declared else dataclasses.replace(arm.controls[name], verify_damping=None)
    c = compare_move(fe, spec, modes)
    assert c.verify_damping == (1e-3 if declared else None)
    assert c.elements == 32 and c.stability == verdict and c.spillover_robust
    ol, cl = c.metrics["open_loop"], c.metrics["closed_loop"]
    assert abs(cl["final_hub_angle_rad"] - 0.5) < 1e-3
    assert ol["residual_tip_rms_m"] > 30 * cl["residual_tip_rms_m"]
    # undamped, the bang-bang's ringing never leaves the 2 % band; 0.1 % damping lets it in (2.78 s, measured)
    assert cl["settling_time_s"] < 3.0 and ol["settling_time_s"] > (2.5 if declared else 4.0)
    assert cl["peak_torque_nm"] <= 1.0 + 1e-12 and np.all(np.abs(c.closed_loop.u) <= 1.0)


def test_an_lqg_that_ignores_the_flexible_modes_is_worse(paper):
    # designed on the rigid double integrator alone (hub encoder), then run on the full model
    arm, fe, modes = paper
    spec = arm.controls["lqg"]
    Ts = spec.sample_time
    I_O = fe.hub_axis_inertia
    rigid = control.c2d(control.ss([[0, 1], [0, 0]], [[0], [1 / I_O]], [[1, 0]], [[0]], inputs=["torque"],
                                   outputs=["hub_angle"], states=["rigid_angle", "rigid_rate"]), Ts)
    reg = fc.lqr(rigid, np.diag([100 * 1.5**2, 0.0]), np.eye(1))
    K = fc.lqg(reg, fc.kalman(rigid, "encoder", spec.process_noise, 1e-6))
    poles = fc.full_order_poles(fe, K, modes=modes)
    aware = compare_move(fe, spec, modes)
    r = fc.simulate_closed_loop(fe, K, spec.t_end, spec.dt, target=0.5, torque_max=1.0, modes=modes)
    rigid_metrics = fc.move_metrics(r.t, r.y, r.u, 0.5, 1.5, 0.75 * spec.t_end)
    worse_vibration = rigid_metrics["residual_tip_rms_m"] > 3 * aware.metrics["closed_loop"]["residual_tip_rms_m"]
    assert worse_vibration or np.abs(poles).max() >= 1.0


def test_a_spillover_prone_design_is_flagged_and_does_blow_up():
    # 16 undamped elements, 4 modes in the design, an aggressive Kalman filter on the encoder
    fe = fc.assemble(fc.load_arm(fc.bundled_model(), elements=16))
    modes = fc.modal_analysis(fe)
    Pd = fc.plant(fe, 4, ["hub_angle", "tip_position"], dt=1e-3, modes=modes)
    reg = fc.lqr(Pd, *fc.lqr_weights(fe, 4, tip_position=10, modal_energy=1, modes=modes))
    K = fc.lqg(reg, fc.kalman(Pd, "encoder", 1.0, 1e-8))
    assert np.all(np.abs(np.concatenate([reg.poles, fc.kalman(Pd, "encoder", 1.0, 1e-8).poles])) < 1)
    rho = np.abs(fc.full_order_poles(fe, K, modes=modes)).max()
    assert rho > 1.01  # measured 1.029
    r = fc.simulate_closed_loop(fe, K, 2.0, 1e-4, modes=modes, target=0.0,
                                feedforward=np.r_[0.05, np.zeros(1999)])
    tip = np.abs(r.y["tip_deflection"])
    assert tip[-1000:].max() > 100 * tip[:1000].max()  # grows as rho^k predicts


def test_sampled_loop_matches_python_control_on_the_full_plant(paper):
    # independent: python-control's discrete feedback of the exact-ZOH full modal plant with the
    # same controller, at the sample instants (exact integrator scheme, no saturation)
    arm, fe, modes = paper
    design = fc.design_controller(fe, arm.controls["lqg"], modes)
    K = design.controller
    r = fc.simulate_closed_loop(fe, K, 1.0, 1e-4, target=0.3, modes=modes, scheme="exact")
    full = fc.plant(fe, fe.n_dof - 1, ["hub_angle", "tip_position"], modes=modes, dt=K.dt)
    Kc = K
    n = full.nstates
    A = np.block([[full.A + full.B @ Kc.D[:, :1] @ full.C[:1], full.B @ Kc.C],
                  [Kc.B[:, :1] @ full.C[:1], Kc.A]])
    Bt = np.vstack([full.B @ Kc.D[:, 1:], Kc.B[:, 1:]])
    x = np.zeros(A.shape[0])
    tips = []
    for _ in range(r.t_sample.size):
        tips.append(full.C[1] @ x[:n])
        x = A @ x + Bt[:, 0] * 0.3
    assert_allclose(r.y["tip_position"][::10][: len(tips)], tips, rtol=0, atol=1e-9)


def test_noise_is_reproducible_and_saturation_and_delay_act(paper):
    arm, fe, modes = paper
    K = fc.design_controller(fe, arm.controls["lqg"], modes).controller
    kw = dict(target=0.05, modes=modes, sensor_noise=1e-3)
    a = fc.simulate_closed_loop(fe, K, 0.5, 1e-4, seed=1, **kw)
    b = fc.simulate_closed_loop(fe, K, 0.5, 1e-4, seed=1, **kw)
    c = fc.simulate_closed_loop(fe, K, 0.5, 1e-4, seed=2, **kw)
    d = fc.simulate_closed_loop(fe, K, 0.5, 1e-4, seed=1, delay=3, **kw)
    assert np.array_equal(a.y["tip_position"], b.y["tip_position"])
    assert not np.array_equal(a.y["tip_position"], c.y["tip_position"])
    assert np.all(d.measurements[:, :3] == 0) and not np.allclose(d.u, a.u)
    s = fc.simulate_closed_loop(fe, K, 0.5, 1e-4, target=0.5, modes=modes, torque_max=0.4)
    assert np.all(np.abs(s.u) <= 0.4) and np.abs(s.u_command).max() > 0.4


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(dt=3e-4), r"sample_time = 0\.001: expected a whole multiple of dt = 0\.0003"),
        (dict(torque_max=0.0), r"torque_max = 0\.0: expected a torque > 0"),
        (dict(delay=-1), r"delay = -1: expected a whole number of samples >= 0"),
        (dict(sensor_noise=-1.0), r"sensor_noise = -1\.0: expected standard deviations >= 0"),
        (dict(t_end=0.0), r"t_end = 0\.0: expected a time > 0"),
    ],
)
def test_bad_closed_loop_input(paper, kwargs, message):
    arm, fe, modes = paper
    K = fc.design_controller(fe, arm.controls["lqg"], modes).controller
    args = dict(t_end=0.1, dt=1e-4) | kwargs
    with pytest.raises(ValueError, match=message):
        fc.simulate_closed_loop(fe, K, args.pop("t_end"), args.pop("dt"), modes=modes, **args)


def test_controllers_must_be_discrete_and_read_known_signals(paper):
    _, fe, modes = paper
    cont = control.ss([[-1.0]], [[1.0]], [[1.0]], [[0.0]], inputs=["hub_angle"], outputs=["torque"])
    with pytest.raises(ValueError, match=r"controller: expected a discrete-time system"):
        fc.simulate_closed_loop(fe, cont, 0.1, 1e-4, modes=modes)
    odd = control.ss(np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), [[1.0]], 1e-3, inputs=["gyro"],
                     outputs=["torque"])
    with pytest.raises(ValueError, match=r"controller input 'gyro': expected an FE output, a modal state"):
        fc.simulate_closed_loop(fe, odd, 0.1, 1e-4, modes=modes)


def test_control_spec_validation(write_model):
    path = write_model(replace={'design = "lqg"': 'design = "hinf"'})
    with pytest.raises(fc.ModelFileError, match=r"\[control\.lqg\] design = 'hinf': expected 'lqr', 'lqg' or 'mpc'"):
        fc.load_arm(path)
    path = write_model(replace={"weights = { tip_position = 100.0, modal_energy = 10.0, torque = 1.0 }  #":
                                "weights = { tip_position = 100.0, colour = 1.0 }  #"})
    with pytest.raises(fc.ModelFileError, match=r"weights: unknown key 'colour'"):
        fc.load_arm(path)
    path = write_model(replace={"sample_time = 1.0e-3         # s": "sample_time = -1.0e-3"})
    with pytest.raises(fc.ModelFileError, match=r"\[control\.lqg\] sample_time = -0\.001: expected a finite number > 0"):
        fc.load_arm(path)


def test_cli_control_json_and_csv(capsys, tmp_path):
    code = main(["control", str(fc.bundled_model()), "--design", "lqg", "--t-end", "3", "--verify-damping", "0",
                 "--out", str(tmp_path), "--json"])
    out = capsys.readouterr().out
    data = json.loads(out)
    # the undamped arm: unstable by a spillover that a modal damping of ~2e-6 removes, exit 1 as promised
    assert code == 1 and data["stability"] == "unstable" and data["spillover_robust"] is True
    assert set(data) >= {"open_loop", "closed_loop", "closed_loop_stable", "damping_margin", "unstable_modes"}
    for run in ("open_loop", "closed_loop"):
        assert set(data[run]) == {"settling_time_s", "peak_tip_deflection_m", "residual_tip_rms_m",
                                  "residual_tip_peak_m", "peak_torque_nm", "final_hub_angle_rad", "energy_j"}
    assert data["closed_loop_stable"] is False
    lines = (tmp_path / "response.csv").read_text().splitlines()
    assert lines[0] == ("t,torque,hub_angle,chord_angle,tip_position,tip_deflection,root_moment,rigid_angle,"
                        "torque_command,hub_angle_estimate,tip_position_estimate")
    # the observer tracks the full model: the estimate ends near the true tip position
    last = np.array(lines[-1].split(","), dtype=float)
    assert abs(last[10] - last[4]) < 1e-3 * abs(last[4])
    assert (tmp_path / "comparison.png").stat().st_size > 1000


def test_cli_control_unknown_sensor(capsys):
    code = main(["control", str(fc.bundled_model()), "--design", "lqg", "--sensors", "gyro"])
    assert code == 2 and "sensor 'gyro'" in capsys.readouterr().err


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(target=float("nan")), r"\[control\.x\] target = nan: expected a finite angle"),
        (dict(dt=2e-3), r"dt = 0\.002: expected dt <= sample_time = 0\.001"),
        (dict(sample_time=10.0), r"sample_time = 10\.0: expected <= t_end = 5\.0"),
        (dict(n_modes=0), r"n_modes = 0: expected an integer >= 1"),
        (dict(torque_max=-1.0), r"torque_max = -1\.0: expected a finite number > 0"),
        (dict(delay=-2), r"delay = -2: expected an integer >= 0"),
        (dict(noise_std=(-1.0,)), r"noise_std = -1\.0: expected a finite number >= 0"),
        (dict(weights={"torque": 0.0}), r"weights\.torque = 0\.0: expected a finite number > 0"),
    ],
)
def test_control_spec_branches(kwargs, message):
    with pytest.raises(fc.ModelFileError, match=message):
        fc.ControlSpec(name="x", **kwargs)


def test_design_refuses_more_modes_than_the_mesh_has(paper):
    _, fe, modes = paper
    with pytest.raises(ValueError, match=r"n_modes = 9: expected at most 8"):
        fc.design_controller(fe, fc.ControlSpec(name="big", n_modes=9), modes)


@pytest.mark.parametrize("scheme", ["newmark", "exact"])
def test_closed_loop_energy_balance(paper, scheme):
    # undamped full model: kinetic + strain energy at each sample equals the work the held torque
    # has done on the shaft angle (average acceleration and the exact flow both conserve it)
    arm, fe, modes = paper
    K = fc.design_controller(fe, arm.controls["lqg"], modes).controller
    r = fc.simulate_closed_loop(fe, K, 1.0, 1e-4, target=0.3, torque_max=1.0, modes=modes, scheme=scheme,
                                energy=True)
    e = r.energy
    total = e["kinetic"] + e["strain"]
    assert total.max() > 1e-3
    assert_allclose(total, e["work"], rtol=0, atol=1e-9 * total.max())
    assert_allclose(e["dissipated"], 0.0, atol=1e-9 * total.max())


@pytest.mark.parametrize("k", [1, 3])
def test_delay_of_k_samples_is_the_hub_angle_k_samples_earlier(paper, k):
    # a static gain on the hub encoder, u_s = g * theta(t_{s-k}) + ff_s: with a delay of k samples the command at
    # sample s must be g times the physical hub angle (the FE output history) k samples earlier, 0 before
    arm, fe, modes = paper
    Ts, dt, g = 1e-3, 1e-4, -0.2
    gain = control.ss([[0.0]], [[0.0]], [[0.0]], [[g]], Ts, inputs=["hub_angle"], outputs=["torque"])
    n_s = 400
    ff = np.where(np.arange(n_s) < 100, 0.05, 0.0)
    r = fc.simulate_closed_loop(fe, gain, n_s * Ts, dt, modes=modes, delay=k, feedforward=ff)
    n_sub = round(Ts / dt)
    hub_at_samples = r.y["hub_angle"][::n_sub][:n_s]
    expected = np.concatenate([np.zeros(k), g * hub_at_samples[:-k]]) + ff
    assert_allclose(r.u_command[::n_sub][:n_s], expected, rtol=1e-12, atol=1e-15)
    # and not the k - 1 or k + 1 shift: the move makes consecutive samples differ
    for wrong in (k - 1, k + 1):
        shifted = np.concatenate([np.zeros(wrong), g * hub_at_samples[:n_s - wrong]]) + ff
        assert np.max(np.abs(r.u_command[::n_sub][:n_s] - shifted)) > 1e-7


@pytest.mark.parametrize("name", ["lqr", "lqg"])
def test_integral_action_removes_a_constant_disturbance_torque(paper, name):
    # a constant disturbance d at the plant input (feedforward the controller does not see). Without integral
    # action state feedback settles where the rigid-angle gain balances it, K_phi (phi - target) = d (no net
    # torque at rest, flexible modes undeflected); with it the hub angle goes to the target (internal model
    # principle)
    import dataclasses

    arm, fe, modes = paper
    d, target, t_end = 0.05, 0.5, 8.0
    n_s = round(t_end / 1e-3)
    finals = {}
    for integral in (None, 1e3):
        # all 8 modes of this 4-element mesh in the design, no roll-off (the bundled specs are made for the
        # 32-element arm): no truncated mode rings undamped on top of the offset, and the loop settles in 8 s
        extra = {"roll_off": None, "process_noise": 1e-2} if name == "lqg" else {}
        spec = dataclasses.replace(arm.controls[name], integral=integral, n_modes=8, verify_elements=None, **extra)
        design = fc.design_controller(fe, spec, modes)
        r = fc.simulate_closed_loop(fe, design.controller, t_end, 1e-4, target=target, modes=modes,
                                    feedforward=np.full(n_s, d))
        finals[integral] = r.y["hub_angle"][-1]
        if integral is None:
            K_phi = design.regulator.K[0, design.regulator.plant.state_labels.index("rigid_angle")]
    if name == "lqr":
        assert_allclose(finals[None] - target, d / K_phi, rtol=1e-3)  # 4.5e-3 rad; tolerance: the 8 s transient
    assert abs(finals[None] - target) > 1e-3  # the disturbance is felt without integral action
    assert abs(finals[1e3] - target) < 1e-6  # measured 2e-8 after 8 s (closed-loop time constant ~0.5 s)


@pytest.mark.parametrize("options", [
    dict(torque_max=1.0),                                          # saturation active at the start
    dict(torque_max=1.0, sensor_noise=1e-4, delay=2),             # delayed noisy measurements
    dict(torque_max=None, scheme="exact", feedforward="sine", reference="noise", delay=1),
])
def test_block_loop_equals_the_sample_by_sample_loop(options):
    """Issue 14: the loop run 64 samples at a time (linear algebra per block, one clip per sample) against
    ModalPropagator.run_held stepping every sample (energy=True takes that path): same run to round-off."""
    arm = dataclasses.replace(fc.load_arm(fc.bundled_model(), elements=12), damping=fc.Damping(modal_ratio=(0.005,)))
    fe = fc.assemble(arm)
    modes = fc.modal_analysis(fe)
    K = fc.design_controller(fe, dataclasses.replace(arm.controls["lqg"], t_end=0.45), modes).controller
    n_s = 450  # 7 blocks and a partial one
    options = dict(options)
    if options.get("feedforward") == "sine":
        options["feedforward"] = 0.1 * np.sin(np.arange(n_s) * 0.02)
    if options.get("reference") == "noise":
        options["reference"] = 1e-3 * np.random.default_rng(3).normal(size=(1, n_s))
    kwargs = dict(target=0.5, modes=modes, **options)
    blocks = fc.simulate_closed_loop(fe, K, 0.45, 1e-4, **kwargs)
    steps = fc.simulate_closed_loop(fe, K, 0.45, 1e-4, energy=True, **kwargs)
    for name in fc.OUTPUTS:
        assert_allclose(blocks.y[name], steps.y[name], rtol=0, atol=1e-10 * np.abs(steps.y[name]).max())
    for a, b in ((blocks.u, steps.u), (blocks.u_command, steps.u_command), (blocks.measurements, steps.measurements),
                 (blocks.controller_states, steps.controller_states)):
        assert_allclose(a, b, rtol=0, atol=1e-10 * max(1.0, np.abs(b).max()))
    two = fc.simulate_closed_loop(fe, K, 0.45, 1e-4, outputs=["tip_position"], **kwargs)
    assert list(two.y) == ["tip_position"]
    assert_allclose(two.y["tip_position"], blocks.y["tip_position"], rtol=0, atol=1e-12)


def test_back_calculation_in_the_loop_stops_the_windup():
    # issue 22: LQR with integral action (integral = 1e3) and torque_max = 1 on a 0.5 rad move. Without
    # anti-windup the integral winds up while the torque is saturated and the hub overshoots; with
    # back-calculation (Astrom & Hagglund 2006, 3.5; flexctrl.control_law) the overshoot stays below 5 %
    # (the bound), and the engine's run equals control_law.saturated_step applied sample by sample
    from flexctrl.control_law import back_calculation, controller_matrices, saturated_step

    arm = fc.load_arm(fc.bundled_model())
    fe = fc.assemble(dataclasses.replace(arm, elements=8))
    spec = fc.ControlSpec(name="pi", design="lqr", integral=1e3, torque_max=1.0, target=0.5, t_end=6.0)
    design = fc.design_controller(fe, spec)
    K = design.controller
    aw = back_calculation(K, 100.0, integral_gain=-design.regulator.K[0, -1])
    runs = {name: fc.simulate_closed_loop(fe, K, spec.t_end, 1e-4, target=0.5, torque_max=1.0, anti_windup=a)
            for name, a in (("wound", None), ("aw", aw))}
    overshoot = {name: r.y["hub_angle"].max() / 0.5 - 1 for name, r in runs.items()}
    assert overshoot["wound"] > 0.2 and overshoot["aw"] < 0.05
    r = runs["aw"]
    A, B, C, D = controller_matrices(K)
    x = np.zeros(K.nstates)
    applied = []
    for s in range(r.t_sample.size):
        u_in = np.append(r.measurements[:, s], 0.5) if "target" in K.input_labels else r.measurements[:, s]
        x, torque, _ = saturated_step(A, B, C, D, x, u_in, 1.0, aw)
        applied.append(torque)
    n_sub = round(r.sample_time / r.dt)
    assert_allclose(r.u[:-1:n_sub], applied, rtol=1e-9, atol=1e-12)


class _LinearStepped:
    """The same discrete linear law as a SampledController (not a control.StateSpace): an independent path."""

    def __init__(self, K):
        self.dt, self.input_labels = float(K.dt), list(K.input_labels)
        self.A, self.B, self.C, self.D = (np.asarray(m, dtype=float) for m in (K.A, K.B, K.C, K.D))
        self.reset()

    def reset(self):
        self.x = np.zeros(self.A.shape[0])

    def step(self, readings, target):
        u_in = np.array([target if n == "target" else 0.0 for n in self.input_labels])
        u_in[[i for i, n in enumerate(self.input_labels) if n != "target"]] = readings
        command = float((self.C @ self.x + self.D @ u_in)[0])
        self.x = self.A @ self.x + self.B @ u_in
        return command


def test_a_stepped_controller_runs_as_its_linear_twin(paper):
    # the SampledController protocol (a controller that is not one linear system, e.g. an MPC): stepping the
    # bundled LQG's own matrices sample by sample gives the StateSpace path's torques (the same arithmetic,
    # regrouped: to round-off), with noise, saturation and a delay
    arm, fe, modes = paper
    spec = arm.controls["lqg"]
    fe32 = fc.verification_model(arm, spec)
    K = fc.design_controller(fe32, spec).controller
    kwargs = dict(target=0.5, torque_max=1.0, sensor_noise=1e-4, delay=1, seed=3)
    linear = fc.simulate_closed_loop(fe32, K, 1.0, 1e-4, **kwargs)
    stepped = fc.simulate_closed_loop(fe32, _LinearStepped(K), 1.0, 1e-4, **kwargs)
    assert np.abs(linear.u).max() == 1.0  # the saturation acts
    assert_allclose(stepped.u, linear.u, rtol=0, atol=1e-9)
    assert_allclose(stepped.y["tip_position"], linear.y["tip_position"], rtol=0, atol=1e-10)
    assert stepped.controller_states.shape == (0, linear.t_sample.size)
