"""Controller design: Riccati solutions, separation principle, observers."""


import dataclasses

import control
import numpy as np
import pytest
import scipy.linalg as la
from numpy.testing import assert_allclose

import flexctrl as fc


@pytest.fixture(scope="module")
def setup():
    fe = fc.assemble(fc.load_arm(fc.bundled_model(), elements=8))
    modes = fc.modal_analysis(fe)
    P = fc.plant(fe, 4, ["hub_angle", "tip_position", "root_moment", "tip_acceleration"], modes=modes)
    Pd = fc.plant(fe, 4, ["hub_angle", "tip_position", "root_moment", "tip_acceleration"], modes=modes, dt=1e-3)
    Q, R = fc.lqr_weights(fe, 4, tip_position=100.0, modal_energy=10.0, modes=modes)
    return fe, modes, P, Pd, Q, R


def test_continuous_lqr_solves_the_care_and_matches_python_control(setup):
    _, _, P, _, Q, R = setup
    reg = fc.lqr(P, Q, R)
    A, B = P.A, P.B
    residual = A.T @ reg.S + reg.S @ A - reg.S @ B @ la.solve(R, B.T) @ reg.S + Q
    assert np.abs(residual).max() < 1e-8 * np.abs(Q).max()
    K_ct, _, _ = control.lqr(A, B, Q, R)
    assert_allclose(reg.K, K_ct, rtol=1e-7)
    assert np.all(reg.poles.real < 0)


def test_discrete_lqr_solves_the_dare_and_matches_python_control(setup):
    _, _, _, Pd, Q, R = setup
    reg = fc.lqr(Pd, Q, R)
    A, B, S = Pd.A, Pd.B, reg.S
    residual = A.T @ S @ A - S - A.T @ S @ B @ la.solve(R + B.T @ S @ B, B.T @ S @ A) + Q
    assert np.abs(residual).max() < 1e-8 * np.abs(S).max()
    K_ct, _, _ = control.dlqr(A, B, Q, R)
    assert_allclose(reg.K, K_ct, rtol=1e-6)
    assert np.all(np.abs(reg.poles) < 1)


@pytest.mark.parametrize("discrete", [False, True])
def test_lqg_poles_are_regulator_and_observer_poles(setup, discrete):
    # separation principle on the design plant
    _, _, P, Pd, Q, R = setup
    plant = Pd if discrete else P
    reg = fc.lqr(plant, Q, R)
    obs = fc.kalman(plant, "encoder", 1e-2, 1e-6)
    K = fc.lqg(reg, obs)
    assert K.input_labels == ["hub_angle", "target"] and K.output_labels == ["torque"]
    loop = control.feedback(plant[["hub_angle"], :], K[:, ["hub_angle"]], sign=+1)
    expected = np.concatenate([reg.poles, obs.poles])
    got = loop.poles()
    assert_allclose(np.sort_complex(got), np.sort_complex(expected), rtol=1e-6, atol=1e-9)


def test_kalman_gain_matches_python_control_lqe(setup):
    _, _, P, _, _, _ = setup
    obs = fc.kalman(P, "encoder+strain", 0.3, [1e-6, 1e-4])
    # python-control insists on exact symmetry of G QN G^T, which B 0.3 B^T misses by round-off
    GQG = 0.3 * P.B @ P.B.T
    L_ct, _, _ = control.lqe(P.A, np.eye(P.nstates), P[["hub_angle", "root_moment"], :].C,
                             (GQG + GQG.T) / 2, np.diag([1e-6, 1e-4]))
    assert_allclose(obs.L, L_ct, rtol=1e-6)


def test_luenberger_places_the_poles(setup):
    _, _, _, Pd, _, _ = setup
    target = np.abs(np.linalg.eigvals(Pd.A)).max() * 0.95 * np.exp(1j * np.linspace(0.05, 0.6, 5))
    poles = np.concatenate([target, target.conj()])
    obs = fc.luenberger(Pd, "encoder", poles)
    assert_allclose(np.sort_complex(obs.poles), np.sort_complex(poles), rtol=1e-8)


def _estimation_run(Pd, obs, steps, seed, w_std, v_std, x0):
    """Discrete plant with disturbance torque and sensor noise; observer in predictor form."""
    rng = np.random.default_rng(seed)
    A, B = Pd.A, Pd.B
    Cs = obs.plant.C
    x, xh = x0.copy(), np.zeros_like(x0)
    err = np.empty(steps)
    for k in range(steps):
        y = Cs @ x + v_std * rng.standard_normal(Cs.shape[0])
        err[k] = np.linalg.norm(x - xh)
        xh = A @ xh + obs.L @ (y - Cs @ xh)
        x = A @ x + B[:, 0] * (w_std * rng.standard_normal())
    return err


def test_observer_error_converges_without_noise(setup):
    _, _, _, Pd, _, _ = setup
    obs = fc.kalman(Pd, "encoder+strain", 1e-2, [1e-6, 1e-4])
    x0 = np.random.default_rng(3).normal(size=Pd.nstates) * 1e-3
    err = _estimation_run(Pd, obs, 6000, 0, 0.0, 0.0, x0)
    # decays at least as fast as the slowest observer pole predicts
    rate = np.abs(obs.poles).max()
    assert err[-1] < 1e-4 * err[0]
    assert err[-1] <= err[0] * rate**6000 * 1e3


def test_kalman_beats_an_arbitrary_luenberger_under_noise(setup):
    # same noise realisations; the Kalman filter is the minimum-variance estimator for them
    _, _, _, Pd, _, _ = setup
    w_std, v_std = 0.1, 1e-3
    kal = fc.kalman(Pd, "encoder", w_std**2, v_std**2)
    radius = np.abs(kal.poles)
    luen = fc.luenberger(Pd, "encoder", 0.98 * kal.poles / radius * radius.min())
    x0 = np.zeros(Pd.nstates)
    rms = {}
    for name, obs in (("kalman", kal), ("luenberger", luen)):
        e = _estimation_run(Pd, obs, 20000, 7, w_std, v_std, x0)[2000:]
        rms[name] = np.sqrt(np.mean(e**2))
    assert rms["kalman"] < 0.8 * rms["luenberger"]  # measured: about 0.3x


def test_integral_action_adds_a_state(setup):
    _, _, _, Pd, Q, R = setup
    reg = fc.lqr(Pd, Q, R, integral=1.0)
    assert reg.K.shape == (1, Pd.nstates + 1) and np.all(np.abs(reg.poles) < 1)
    K = fc.lqg(reg, fc.kalman(Pd, "encoder", 1e-2, 1e-6))
    assert K.state_labels[-1] == "hub_angle_integral"
    sf = fc.state_feedback(reg)
    assert sf.input_labels[-2:] == ["hub_angle", "target"]


@pytest.mark.parametrize(
    "Q, R, message",
    [
        (np.eye(3), np.eye(1), r"Q has shape \(3, 3\): expected \(10, 10\)"),
        (-np.eye(10), np.eye(1), r"Q: expected positive semi-definite"),
        (np.eye(10), np.zeros((1, 1)), r"R: expected positive definite"),
        (np.eye(10), np.eye(2), r"R has shape \(2, 2\): expected \(1, 1\)"),
        (np.diag([0.0] + [1.0] * 9), np.eye(1), r"the weights do not see the marginal mode"),
    ],
)
def test_bad_weights(setup, Q, R, message):
    _, _, P, _, _, _ = setup
    with pytest.raises(ValueError, match=message):
        fc.lqr(P, Q, R)


@pytest.mark.parametrize("dt, n_modes, weights", [
    (None, 22, {"tip_position": 1.0, "modal_energy": 1e-3}),
    (None, 40, {"tip_position": 100.0, "modal_energy": 10.0}),
    (1e-4, 40, {"tip_position": 100.0, "modal_energy": 10.0}),
    (None, 40, {"hub_angle": 1.0, "modal_energy": 1.0}),
])
def test_lqr_on_many_modes_of_the_converged_arm_is_not_refused(dt, n_modes, weights):
    """Every mode's energy and the rigid angle are weighted, so (A, Q^½) is detectable and LQR theory
    gives a stabilising gain: the closed loop's poles are the check.  The detectability test on Q^½ (a
    modal-energy weight of ω² ~ 1e9 beside the angle's 100) refused these as 'the weights do not see'."""
    fe = fc.assemble(fc.load_arm(fc.bundled_model(), elements=32))
    modes = fc.modal_analysis(fe)
    P = fc.plant(fe, n_modes, ["hub_angle", "tip_position"], modes=modes, dt=dt)
    Q, R = fc.lqr_weights(fe, n_modes, modes=modes, **weights)
    poles = np.linalg.eigvals(np.asarray(P.A) - np.asarray(P.B) @ fc.lqr(P, Q, R).K)
    assert (np.abs(poles).max() < 1) if dt else (poles.real.max() < 0)


@pytest.mark.parametrize("dt", [None, 1e-3])
def test_detectability_does_not_depend_on_sensor_units(setup, dt):
    """The PBH rank is invariant to output scaling: the hub encoder beside a tip accelerometer (a row a
    million times larger in SI) still sees every mode, and the accelerometer alone still cannot see the
    rigid angle (an acceleration does not know where the arm is)."""
    fe, modes, _, _, _, _ = setup
    P = fc.plant(fe, 6, ["hub_angle", "tip_acceleration"], modes=modes, dt=dt)  # refused before the scaling
    observer = fc.kalman(P, ["hub_angle", "tip_acceleration"], 1e-2, [1e-6, 1e-2])
    stable = np.abs(observer.poles) < 1 if dt else observer.poles.real < 0
    assert stable.all()
    with pytest.raises(ValueError, match=r"sensors \['tip_acceleration'\]: undetectable"):
        fc.kalman(P, ["tip_acceleration"], 1e-2, 1e-2)


@pytest.mark.parametrize("dt", [None, 1e-3, 1e-4])
@pytest.mark.parametrize("n_modes", [6, 15, 22])
def test_detectability_is_each_modes_visibility(dt, n_modes):
    """In modal coordinates a mode (distinct frequency) is detectable exactly when some sensor row has a
    nonzero entry on its displacement or rate: the PBH test must agree for every sensor set, whatever the
    units or the mesh (on the undamped 32-element arm every mode is marginal: over 1-40 modes the stacked
    PBH test on raw rows refused 197-246 of 600 such sets per sample time, the hub encoder alone at 22)."""
    import itertools

    from flexctrl.design import _unseen_modes

    names = ["tip_position", "tip_deflection", "root_moment", "tip_acceleration", "hub_angle"]
    arm = fc.load_arm(fc.bundled_model(), elements=32)
    P = fc.plant(arm, n_modes, names, dt=dt)
    A, C, n = np.asarray(P.A), np.asarray(P.C), n_modes + 1
    omega = fc.modal_analysis(fc.assemble(arm)).omega[:n]  # rigid 0, then the kept modes [rad/s]

    def frequency(lam: complex) -> float:  # the mode an eigenvalue belongs to: |Im s|, or |arg z| / dt
        return abs(lam.imag) if dt is None else abs(np.angle(lam)) / dt

    for r in (1, 2):
        for rows in itertools.combinations(range(len(names)), r):
            Cs = C[list(rows)]
            rel = np.abs(Cs) / np.linalg.norm(Cs, axis=1, keepdims=True)
            seen = np.maximum(rel[:, :n], rel[:, n:]).max(axis=0) > 1e-8
            seen[0] = rel[:, 0].max() > 1e-12  # the rigid angle: only an angle sensor sees it
            unseen = _unseen_modes(A, Cs, dt is not None)
            assert bool(unseen) == (not seen.all()), [names[i] for i in rows]
            # and which: each unseen mode's pair of eigenvalues (the rigid mode's double one), none other
            expected = np.sort(np.repeat(omega[~seen], 2))
            assert_allclose(np.sort([frequency(lam) for lam in unseen]), expected, rtol=1e-6, atol=1e-6,
                            err_msg=str([names[i] for i in rows]))


def test_undetectable_and_unknown_sensors(setup):
    fe, modes, P, _, _, _ = setup
    Pd = fc.plant(fe, 4, ["tip_deflection", "hub_angle"], modes=modes)
    with pytest.raises(ValueError, match=r"sensors \['tip_deflection'\]: undetectable"):
        fc.kalman(Pd, ["tip_deflection"], 1e-2, 1e-6)
    with pytest.raises(ValueError, match=r"sensor 'gyro': expected one of the sets encoder"):
        fc.kalman(P, ["gyro"], 1e-2, 1e-6)
    with pytest.raises(ValueError, match=r"sensor 'root_moment': the design plant has outputs"):
        fc.kalman(Pd, "encoder+strain", 1e-2, 1e-6)
    with pytest.raises(ValueError, match=r"poles: expected 10 observer poles, got 3"):
        fc.luenberger(P, "encoder", [-1, -2, -3])
    with pytest.raises(ValueError, match=r"sensor_noise: expected positive definite"):
        fc.kalman(P, "encoder", 1e-2, 0.0)


def test_bad_physical_weights(setup):
    fe, modes, *_ = setup
    with pytest.raises(ValueError, match=r"weight tip_position = -1\.0: expected a finite number >= 0"):
        fc.lqr_weights(fe, 4, tip_position=-1.0, modes=modes)
    with pytest.raises(ValueError, match=r"weight torque = 0\.0: expected a finite number > 0"):
        fc.lqr_weights(fe, 4, torque=0.0, modes=modes)


def test_continuous_lqr_return_difference_and_margins(setup):
    # Kalman's inequality: |1 + L(jw)| >= 1 for a continuous LQR loop broken at the input, hence
    # |S| <= 1, a phase margin >= 60 deg and an infinite gain margin (Anderson & Moore, Ch. 5)
    fe, modes, P, _, Q, R = setup
    reg = fc.lqr(P, Q, R)
    design = fc.Design(fc.ControlSpec(), fc.state_feedback(reg), P, reg, None, tuple(P.state_labels))
    a = fc.loop_analysis(design, omega=np.geomspace(0.1, 1e4, 4000))
    assert a.peak_sensitivity <= 1 + 1e-6
    assert a.phase_margin >= 60 - 1e-6 and not np.isfinite(a.gain_margin)


@pytest.mark.parametrize("name", ["lqr", "lqg"])
def test_discrete_margins_obey_the_nyquist_distance_bounds(name):
    # if the Nyquist curve keeps a distance d = 1 / max|S| from -1, then GM >= 1 / (1 - d) and
    # PM >= 2 asin(d / 2): the margins and the sensitivity are computed apart, so this checks both
    arm = fc.load_arm(fc.bundled_model())
    a = fc.loop_analysis(fc.design_controller(fc.assemble(arm), arm.controls[name]))
    d = 1 / a.peak_sensitivity
    assert a.gain_margin >= 1 / (1 - d) * (1 - 1e-3)
    assert a.phase_margin >= np.degrees(2 * np.arcsin(d / 2)) * (1 - 1e-3)
    assert 1 < a.gain_margin < np.inf and 0 < a.phase_margin < 90


@pytest.mark.parametrize("term", ["tip_position", "hub_angle", "tip_deflection", "modal_energy", "rigid_rate"])
def test_every_lqr_weight_is_the_cost_it_names(term):
    # J's integrand from its definition (lqr_weights' docstring), evaluated on random modal states
    # x = [rigid_angle, eta_k..., rigid_rate, eta_k_rate...] with outputs from the FE output rows (y = C_fe Phi eta)
    # and omega_k from an independent dense eigen-solve: x^T Q x must equal it for each weight alone
    fe = fc.assemble(fc.load_arm(fc.bundled_model()))
    n = 4
    Q, R = fc.lqr_weights(fe, n, **{term: 2.5})
    P = fc.plant(fe, n, ["tip_position"])
    labels = list(P.state_labels)
    modes = fc.modal_analysis(fe, method="dense")
    omega = modes.flexible_omega[:n]
    # an output term is (c x)^2 with c the plant's output row over the states; c itself checked against physics:
    # a rigid rotation phi moves the tip by L phi, turns the hub by phi and deflects nothing, and each mode
    # contributes the FE output row on its mass-normalised shape (up to the mode's sign, which is a convention)
    rigid = {"tip_position": fe.arm.length, "hub_angle": 1.0, "tip_deflection": 0.0}
    if term in rigid:
        c = np.asarray(fc.plant(fe, n, [term]).C)[0]
        assert_allclose(c[labels.index("rigid_angle")], rigid[term], rtol=1e-12, atol=1e-12)
        flex = [labels.index(f"eta_{k}") for k in range(1, n + 1)]
        assert_allclose(np.abs(c[flex]), np.abs(fe.output_matrix([term])[0] @ modes.shapes[:, 1:n + 1]), rtol=1e-9)
        assert np.all(c[[labels.index("rigid_rate"), *(labels.index(f"eta_{k}_rate") for k in range(1, n + 1))]] == 0)
    rng = np.random.default_rng(3)
    for x in rng.standard_normal((5, 2 * (n + 1))):
        pos = np.array([x[labels.index("rigid_angle")], *(x[labels.index(f"eta_{k}")] for k in range(1, n + 1))])
        rate = np.array([x[labels.index("rigid_rate")], *(x[labels.index(f"eta_{k}_rate")] for k in range(1, n + 1))])
        if term in rigid:
            cost = (c @ x) ** 2
        elif term == "modal_energy":
            cost = np.sum(rate[1:] ** 2 + omega**2 * pos[1:] ** 2)
        else:
            cost = rate[0] ** 2
        assert_allclose(x @ Q @ x, 2.5 * cost, rtol=1e-9)
    assert R.shape == (1, 1) and R[0, 0] == 1.0


# --- spillover remedies (issue 10): each changes the controller as its theory says ----------------------


@pytest.fixture(scope="module")
def arm32_design():
    arm = fc.load_arm(fc.bundled_model(), elements=32)
    fe = fc.assemble(arm)
    return fe, fc.modal_analysis(fe, method="dense")


@pytest.mark.parametrize("order", [1, 2, 3])
def test_roll_off_filter_is_the_analogue_butterworth_at_the_warped_frequency(order):
    # Tustin with the corner prewarped maps s = w_w j exactly, w_w = (2/T) tan(wT/2) scaled so w_c is fixed:
    # |F| = 1 / sqrt(1 + (w_w / w_c)^(2n)) (Butterworth), unit DC gain, -3 dB at the corner
    T, wc = 1e-3, 100.0
    F = fc.roll_off_filter(wc, order, T)
    w = np.array([1.0, 30.0, 100.0, 300.0, 1000.0, 3000.0])
    warped = wc * np.tan(w * T / 2) / np.tan(wc * T / 2)
    H = np.asarray(control.frequency_response(F, w).complex).ravel()
    assert_allclose(np.abs(H), 1 / np.sqrt(1 + (warped / wc) ** (2 * order)), rtol=1e-9)


@pytest.mark.parametrize("order", [1, 2, 3])
def test_roll_off_makes_the_controller_gain_fall_at_the_filters_order(arm32_design, order):
    # LQG from the encoder on rigid + 2 modes with and without a roll-off at 30 rad/s: well above the
    # corner the ratio of the two controllers' gains falls as (w_c / w_w)^n, n the filter's order
    # (measured slope over 1000..2000 rad/s in the warped frequency of the Tustin map)
    fe, modes = arm32_design
    base = fc.ControlSpec(name="x", design="lqg", n_modes=2, process_noise=1e-3)
    T = base.sample_time
    w = np.array([1000.0, 2000.0])
    warped = 2 / T * np.tan(w * T / 2)

    def gain(spec):
        K = fc.design_controller(fe, spec, modes).controller
        return np.abs(np.asarray(control.frequency_response(K[0, 0], w).complex).ravel())

    ratio = gain(dataclasses.replace(base, roll_off={"frequency": 30.0, "order": order})) / gain(base)
    slope = np.diff(np.log(ratio)) / np.diff(np.log(warped))
    assert_allclose(slope, -order, atol=0.05)


def test_truncated_band_variance_is_the_lightly_damped_oscillators_white_noise_response(arm32_design):
    # one mode, held white torque of variance W per sample T, omega T << 1: the continuous result for
    # eta'' + 2 zeta w eta' + w^2 eta = b u with white u of intensity W T is var = b^2 W T / (4 zeta w^3)
    # (Crandall & Mark, Random Vibration); the hub angle reads c eta. Mode 5 (604 rad/s) at T = 1e-5.
    fe, modes = arm32_design
    T, zeta, k = 1e-5, 0.02, 5
    one_mode = (fc.truncated_band_variance(fe, ["hub_angle"], k - 1, T, zeta, modes=modes)
                - fc.truncated_band_variance(fe, ["hub_angle"], k, T, zeta, modes=modes))
    phi = modes.shapes[:, k]
    b, c, w = phi @ fe.B, fe.outputs["hub_angle"] @ phi, modes.omega[k]
    assert_allclose(one_mode, c**2 * b**2 * T / (4 * zeta * w**3), rtol=2e-2)


def test_truncation_noise_raises_the_kalman_sensor_noise_and_slows_the_observer(arm32_design):
    # the truncated band as sensor noise: the filter trusts the encoder less, so its gain on it is smaller
    fe, modes = arm32_design
    base = fc.ControlSpec(name="x", design="lqg", n_modes=4, process_noise=1e-2)
    plain = fc.design_controller(fe, base, modes)
    noisy = fc.design_controller(fe, dataclasses.replace(base, truncation_noise=1e-3), modes)
    added = 1e-2 * fc.truncated_band_variance(fe, ["hub_angle"], 4, 1e-3, 1e-3, modes=modes)
    explicit = fc.design_controller(fe, dataclasses.replace(base, sensor_noise=(1e-6 + added[0],)), modes)
    assert_allclose(noisy.observer.L, explicit.observer.L, rtol=1e-9)
    assert np.linalg.norm(noisy.observer.L) < np.linalg.norm(plain.observer.L)


def test_residual_mode_filter_leaves_the_residual_modes_exactly_where_they_are():
    # rigid + 4 modes regulated, modes 5..8 only observed, on the 4-element arm (8 modes: nothing else is
    # truncated). The regulator gain on the residual states is zero, so A - B K is block triangular and the
    # residual modes keep their open-loop ZOH eigenvalues exp(±j w T): the loop does not touch them.
    fe = fc.assemble(fc.load_arm(fc.bundled_model()))
    modes = fc.modal_analysis(fe)
    spec = fc.ControlSpec(name="rmf", design="lqg", n_modes=4, residual_modes=4)
    d = fc.design_controller(fe, spec, modes)
    assert d.observer.plant.nstates == 2 * 9 and d.plant.nstates == 2 * 5
    v = fc.closed_loop_verdict(fe, d.controller, modes=modes)
    assert v.stability == "marginal"
    assert_allclose(sorted(m["omega_rad_s"] for m in v.marginal_modes), modes.flexible_omega[4:], rtol=1e-12)
    for w in modes.flexible_omega[4:]:
        assert np.abs(v.poles - np.exp(1j * w * spec.sample_time)).min() < 1e-9


@pytest.mark.parametrize("kwargs, message", [
    ({"roll_off": {"frequency": 4000.0}}, r"roll_off.frequency = 4000.0: expected below the Nyquist frequency"),
    ({"roll_off": {"frequency": 100.0, "order": 9}}, r"roll_off.order = 9: expected an integer from 1 to 8"),
    ({"roll_off": {"frequency": 100.0, "slope": 2}}, r"roll_off: unknown key 'slope'"),
    ({"roll_off": {"frequency": -1.0}}, r"roll_off.frequency = -1.0: expected a finite number > 0"),
    ({"roll_off": 100.0}, r"roll_off = 100.0: expected an inline table"),
    ({"truncation_noise": 0.0}, r"truncation_noise = 0.0: expected a finite number > 0"),
    ({"residual_modes": -1}, r"residual_modes = -1: expected an integer >= 0"),
    ({"verify_elements": 0}, r"verify_elements = 0: expected an integer >= 1"),
    ({"design": "lqr", "roll_off": {"frequency": 100.0}}, r"roll_off = .*: only for design = 'lqg'"),
    ({"design": "lqr", "residual_modes": 2}, r"residual_modes = 2: only for design = 'lqg'"),
])
def test_bad_spillover_options(kwargs, message):
    with pytest.raises(fc.ModelFileError, match=message):
        fc.ControlSpec(name="x", **kwargs)


@pytest.mark.parametrize("key, what", [("sensor_noise", "variance"), ("noise_std", "standard deviation")])
def test_one_noise_value_for_sensors_of_different_units_is_refused(key, what):
    # a new user's `sensors = "encoder+strain"` kept the spec's scalar sensor_noise = 1e-6 (rad^2) and the Kalman
    # filter took 1e-6 (N m)^2 for the root moment too: the loop came out unstable (|z| 1.09) with no word why
    from flexctrl.workflows import verify_move

    arm = dataclasses.replace(fc.load_arm(fc.bundled_model()), elements=8)
    fe = fc.assemble(arm)
    spec = dataclasses.replace(arm.controls["lqg"], sensors=("encoder+strain",), verify_elements=None, t_end=0.5,
                               sensor_noise=(1e-6, 1e-2), noise_std=(1e-4, 1e-2))
    spec = dataclasses.replace(spec, **{key: (getattr(spec, key)[0],)})
    message = (rf"^\[control\.lqg\] {key} = .*: one value for sensors of different units \(hub_angle \[rad\], "
               rf"root_moment \[N m\]\): expected a list, one {what} per sensor")
    with pytest.raises(fc.RequestError, match=message):
        design = fc.design_controller(fe, spec)
        verify_move(fe, design.controller, spec)
