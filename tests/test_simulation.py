"""Newmark simulation of the full FE model: conservation, convergence, exact references."""

import dataclasses

import numpy as np
import pytest
import scipy.sparse as sp
from numpy.testing import assert_allclose

import flexctrl as fc
import reference

BANGBANG = fc.TorqueProfile("bangbang", amplitude=0.1, duration=0.5)


def paper_fe(**changes):
    return fc.assemble(dataclasses.replace(fc.load_arm(fc.bundled_model()), **changes))


def exact(fe, t, names=("tip_position", "hub_angle")):
    """Matrix-exponential solution of the same FE model under the exact bang-bang torque."""
    return reference.exact_lti_response(fe.M.toarray(), fe.K.toarray(), fe.B, t, [0.0, 0.25, 0.5],
                                        [0.1, -0.1, 0.0], fe.output_matrix(list(names)))


@pytest.mark.parametrize("method", ["modal", "physical"])
def test_undamped_average_acceleration_conserves_discrete_energy(method):
    # trapezoidal rule: E = 1/2 v'Mv + 1/2 d'Kd is invariant in free vibration, and its change
    # equals the discrete work sum 1/2 (u_n + u_n+1)(theta_n+1 - theta_n) under load
    r = fc.simulate(paper_fe(elements=8), BANGBANG, 2.0, 1e-4, method=method, energy=True)
    e = r.energy
    total = e["kinetic"] + e["strain"]
    after = r.t > 0.5
    assert_allclose(total[after], total[after][0], rtol=1e-10)
    assert_allclose(total, e["work"], rtol=1e-10, atol=1e-10 * total.max())
    assert_allclose(e["dissipated"], 0.0, atol=1e-10 * total.max())


def test_damping_dissipates_and_closes_the_energy_balance():
    # average acceleration's exact discrete balance: E_n+1 - E_n = work_n - h/4 (v_n + v_n+1)' C (v_n + v_n+1),
    # with modal damping C = M Phi diag(2 zeta omega) Phi' M: the dissipated energy the simulation reports
    # (work - change of energy) must equal this sum, computed here from the rates and zeta = 0.02
    zeta = 0.02
    fe = paper_fe(elements=8, damping=fc.Damping(modal_ratio=(zeta,)))
    r = fc.simulate(fe, BANGBANG, 2.0, 1e-4, energy=True, states=True)
    e = r.energy
    modes = fc.modal_analysis(fe, method="dense")
    eta_rate = modes.shapes.T @ (fe.M @ r.qd)  # modal rates of mass-normalised modes
    mean = 0.5 * (eta_rate[:, 1:] + eta_rate[:, :-1])
    power = (2 * zeta * modes.omega)[:, None] * mean**2  # the rigid mode (omega = 0) is undamped
    dissipated = np.concatenate([[0.0], np.cumsum(r.dt * power.sum(axis=0))])
    assert_allclose(e["dissipated"], dissipated, rtol=1e-9, atol=1e-12 * e["work"].max())
    assert e["dissipated"][-1] > 0.5 * (e["work"][-1] - (e["kinetic"] + e["strain"])[-1])  # most of it is gone


def _sine_reference(fe, amplitude, Omega, t_end, names):
    """Matrix exponential of the FE model driven by amplitude sin(Omega t), the sine as two extra states."""
    import scipy.linalg as la

    M, K, B, n = fe.M.toarray(), fe.K.toarray(), fe.B, fe.n_dof
    A = np.zeros((2 * n + 2, 2 * n + 2))
    A[:n, n:2 * n] = np.eye(n)
    A[n:2 * n, :n] = -np.linalg.solve(M, K)
    A[n:2 * n, 2 * n] = np.linalg.solve(M, B) * amplitude
    A[2 * n, 2 * n + 1], A[2 * n + 1, 2 * n] = Omega, -Omega  # (sin, cos)' = Omega (cos, -sin)
    x0 = np.zeros(2 * n + 2)
    x0[2 * n + 1] = 1.0
    return fe.output_matrix(list(names)) @ (la.expm(A * t_end) @ x0)[:n]


@pytest.mark.parametrize("method", ["modal", "physical"])
@pytest.mark.parametrize("alpha", [-0.1, -0.3])
def test_hht_alpha_under_load_converges_at_second_order(method, alpha):
    # HHT-alpha is second-order accurate with the load at t_n+1+alpha, i.e. (1 + alpha) f_n+1 - alpha f_n
    # (Hilber, Hughes & Taylor 1977); any other weighting of the load leaves an O(alpha dt) error: first order.
    # Reference: the matrix exponential of the same FE model under 0.1 sin(20 t); dt <= 2e-4 keeps the
    # 2-element mesh's top mode (554 rad/s) in the asymptotic range (omega dt <= 0.11)
    fe = paper_fe(elements=2)
    names = ("tip_position", "hub_angle")
    ref = _sine_reference(fe, 0.1, 20.0, 1.0, names)
    errors = []
    for dt in (2e-4, 1e-4, 5e-5):
        r = fc.simulate(fe, lambda t: 0.1 * np.sin(20.0 * t), 1.0, dt, alpha=alpha, method=method, outputs=names)
        errors.append(np.abs(r.outputs()[:, -1] - ref).max() / np.abs(ref).max())
    slopes = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert_allclose(slopes, 2.0, atol=0.15)  # measured 2.03-2.08


@pytest.mark.parametrize("steps_per_quarter", [12_500, 12_499])
def test_second_order_convergence_in_dt(steps_per_quarter):
    # against the exact matrix-exponential response of the same FE model.  With 12 499 steps per
    # 0.25 s the switches fall inside cells, where the cell-mean sampling keeps second order.
    # dt <= 2e-5 puts even the 4-element mesh's highest mode (2136 rad/s) in the asymptotic range.
    fe = paper_fe()
    errors = []
    for refine in (1, 2, 4):
        r = fc.simulate(fe, BANGBANG, 1.0, 0.25 / (steps_per_quarter * refine), outputs=["tip_position", "hub_angle"])
        ref = exact(fe, r.t[::50])
        errors.append(np.abs(r.outputs()[:, ::50] - ref).max() / np.abs(ref).max())
    slopes = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert_allclose(slopes, 2.0, atol=0.1)


def test_small_dt_agrees_with_the_exact_solution():
    fe = paper_fe()
    r = fc.simulate(fe, BANGBANG, 2.0, 2.5e-6, outputs=["tip_position", "hub_angle"])
    ref = exact(fe, r.t[::400])
    scale = np.abs(ref).max(axis=1)
    assert_allclose(r.outputs()[:, ::400] / scale[:, None], ref / scale[:, None], rtol=0, atol=2e-4)


def test_at_the_papers_dt_newmark_error_is_the_period_error_of_the_highest_modes():
    # dt = 1e-4: the collocated hub angle carries the 4-element mesh's top modes (to 2136 rad/s),
    # whose Newmark period error (omega dt)^2 / 12 dephases them within 2 s; the exact modal
    # scheme has no period error and, with the switches on the grid, matches the reference
    fe = paper_fe()
    newmark = fc.simulate(fe, BANGBANG, 2.0, 1e-4, outputs=["tip_position", "hub_angle"])
    exact_scheme = fc.simulate(fe, BANGBANG, 2.0, 1e-4, outputs=["tip_position", "hub_angle"], scheme="exact")
    ref = exact(fe, newmark.t)
    scale = np.abs(ref).max(axis=1)[:, None]
    err_newmark = np.abs(newmark.outputs() - ref).max(axis=1) / scale[:, 0]
    assert_allclose(exact_scheme.outputs() / scale, ref / scale, rtol=0, atol=1e-10)
    assert 1e-3 < err_newmark[1] < 0.2  # hub angle: measured 5.4 %


def test_exact_scheme_keeps_the_impulse_of_switches_between_nodes():
    fe = paper_fe()
    r = fc.simulate(fe, BANGBANG, 2.0, 3e-4, outputs=["tip_position"], scheme="exact")
    ref = exact(fe, r.t, ("tip_position",))
    assert_allclose(r.outputs() / np.abs(ref).max(), ref / np.abs(ref).max(), rtol=0, atol=2e-4)


def test_chord_and_tangent_frames_give_the_same_response():
    a = fc.simulate(paper_fe(elements=16, frame="chord"), BANGBANG, 1.0, 2e-4)
    b = fc.simulate(paper_fe(elements=16, frame="tangent"), BANGBANG, 1.0, 2e-4)
    for name in fc.OUTPUTS:
        assert_allclose(a.y[name], b.y[name], rtol=0, atol=1e-8 * np.abs(a.y[name]).max())


def test_a_very_stiff_arm_follows_the_rigid_arm():
    arm = fc.load_arm(fc.bundled_model())
    stiff = dataclasses.replace(arm.segments[0], youngs_modulus=2e17)
    r = fc.simulate(fc.assemble(dataclasses.replace(arm, segments=(stiff,))), BANGBANG, 1.0, 1e-4)
    assert_allclose(r.y["hub_angle"], r.rigid_angle, rtol=0, atol=1e-5 * r.rigid_angle.max())
    assert_allclose(r.y["tip_position"], 1.5 * r.rigid_angle, rtol=0, atol=1e-5 * 1.5 * r.rigid_angle.max())


def test_rigid_reference_is_the_closed_form_bang_bang_move():
    # I_O phi'' = tau: phi(0.5) = A d^2 / (4 I_O) with d = 0.5 s, at rest afterwards
    # (Newmark: second order, (dt / d)^2 = 4e-8; the exact scheme: to round-off)
    final = 0.1 * 0.25 / (4 * 0.9)
    assert_allclose(fc.simulate(paper_fe(), BANGBANG, 2.0, 1e-4).rigid_angle[-1], final, rtol=1e-7)
    assert_allclose(fc.simulate(paper_fe(), BANGBANG, 2.0, 1e-4, scheme="exact").rigid_angle[-1], final, rtol=1e-12)


def test_papers_qualitative_result_tip_moves_backwards_first():
    # seed paper, Conclusion: "for the first few hundredths of a second ... the linear displacement
    # tends to be negative with a very small magnitude", then the arm vibrates about its position
    r = fc.simulate(paper_fe(), BANGBANG, 2.0, 1e-4)
    early = r.t < 0.05
    assert r.y["tip_position"][early].min() < 0 < r.y["hub_angle"][early].max()
    late = r.t > 0.6
    mean_tip = r.y["tip_position"][late].mean()
    assert abs(mean_tip - 1.5 * r.rigid_angle[-1]) < 0.1 * 1.5 * r.rigid_angle[-1]
    assert np.ptp(r.y["tip_position"][late]) > 0.05 * mean_tip  # still vibrating: undamped


def test_hht_alpha_damps_the_highest_mesh_modes_only():
    # measured with the physical stepper: free vibration started in one mode at a time, its
    # modal energy 1/2 (eta_dot^2 + omega^2 eta^2) tracked through the states
    fe = paper_fe(elements=32)
    modes = fc.modal_analysis(fe)

    def energy_left(j, t_end):
        q0 = modes.shapes[:, j] * 1e-3
        n_t = fc.time_grid(t_end, 1e-4).size
        r = fc.simulate(fe, np.zeros(n_t), t_end, 1e-4, q0=q0, alpha=-0.3, method="physical", states=True)
        eta = modes.shapes[:, j] @ (fe.M @ r.q)
        eta_d = modes.shapes[:, j] @ (fe.M @ r.qd)
        e = 0.5 * (eta_d**2 + modes.omega[j] ** 2 * eta**2)
        return e[-1] / e[0]

    assert energy_left(-1, 0.01) < 1e-10  # highest mode, omega dt = 1.2e3: gone in 100 steps
    kept = energy_left(1, 1.0)
    # HHT's algorithmic damping ratio for small omega dt is ~ -alpha (omega dt) / 2 = 5e-4 here
    # (Hughes, The Finite Element Method, Sec. 9.3): energy ratio exp(-2 zeta omega t) ~ 0.966
    assert 0.95 < kept < 1.0


@pytest.mark.parametrize("alpha", [0.0, -0.1])
def test_modal_convolution_equals_stepping_the_physical_model(alpha):
    fe = paper_fe(elements=8, damping=fc.Damping(rayleigh=(0.2, 1e-4)))
    rng = np.random.default_rng(0)
    q0, qd0 = 1e-3 * rng.normal(size=fe.n_dof), 1e-2 * rng.normal(size=fe.n_dof)
    sine = fc.TorqueProfile("sine", amplitude=0.1, duration=0.3, frequency=4.0)
    a = fc.simulate(fe, sine, 0.5, 1e-4, q0=q0, qd0=qd0, alpha=alpha, method="modal")
    b = fc.simulate(fe, sine, 0.5, 1e-4, q0=q0, qd0=qd0, alpha=alpha, method="physical")
    for name in fc.OUTPUTS:
        assert_allclose(a.y[name], b.y[name], rtol=0, atol=1e-9 * np.abs(b.y[name]).max())


def test_states_are_returned_on_request():
    fe = paper_fe()
    r = fc.simulate(fe, BANGBANG, 0.2, 1e-3, states=True)
    assert r.q.shape == (fe.n_dof, r.t.size) == r.qdd.shape
    assert_allclose(fe.outputs["tip_position"] @ r.q, r.y["tip_position"], rtol=1e-10, atol=1e-15)
    assert fc.simulate(fe, BANGBANG, 0.2, 1e-3).q is None


def test_modal_propagator_steps_the_same_solution():
    fe = paper_fe(elements=16)
    r = fc.simulate(fe, BANGBANG, 1.0, 1e-4)
    m = fc.modal_analysis(fe)
    W = np.zeros((len(fc.OUTPUTS), 3, m.omega.size))
    W[:, 0] = fe.output_matrix() @ m.shapes
    prop = fc.ModalPropagator(m.omega, m.modal_damping, m.shapes.T @ fe.B, W, r.dt, 0.25, 0.5, 0.0, u0=r.u[0])
    y = np.column_stack([prop.output()] + [prop.step(u) for u in r.u[1:]])
    scale = np.abs(r.outputs()).max(axis=1, keepdims=True)
    assert_allclose(y / scale, r.outputs() / scale, rtol=0, atol=1e-11)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(t_end=0.0), r"t_end = 0\.0: expected a finite time > 0"),
        (dict(t_end=np.nan), r"t_end = nan"),
        (dict(t_end="2.0"), r"^t_end = '2\.0': expected a finite time > 0 \[s\]$"),
        (dict(dt=True), r"^dt = True: expected a finite time > 0 \[s\]$"),
        (dict(dt=-1e-4), r"dt = -0\.0001: expected a finite time > 0"),
        (dict(dt=3.0), r"dt = 3\.0: expected dt <= t_end = 2\.0"),
        (dict(beta=0.1), r"beta = 0\.1, gamma = 0\.5: expected the unconditionally stable range"),
        (dict(gamma=0.4), r"gamma = 0\.4"),
        (dict(alpha=-0.5), r"alpha = -0\.5: expected HHT-alpha in \[-1/3, 0\]"),
        (dict(method="rk4"), r"method = 'rk4'"),
        (dict(scheme="rk4"), r"scheme = 'rk4': expected 'newmark' or 'exact'"),
        (dict(scheme="exact", energy=True), r"scheme = 'exact': expected method='modal' without states"),
        (dict(outputs=["tip_speed"]), r"output 'tip_speed'"),
        (dict(q0=np.zeros(3)), r"q0 has shape \(3,\): expected 9 finite values"),
        (dict(torque=lambda t: np.inf), r"torque at t = 0 s is inf"),
    ],
)
def test_bad_input(kwargs, message):
    args = dict(torque=BANGBANG, t_end=2.0, dt=1e-4) | kwargs
    with pytest.raises(ValueError, match=message):
        fc.simulate(paper_fe(), args.pop("torque"), args.pop("t_end"), args.pop("dt"), **args)


def test_physical_method_needs_a_damping_matrix():
    fe = paper_fe(damping=fc.Damping(modal_ratio=(0.01,)))
    with pytest.raises(ValueError, match=r"modal damping .* is defined on modes"):
        fc.simulate(fe, BANGBANG, 0.1, 1e-3, method="physical")


@pytest.mark.parametrize("scheme", ["newmark", "exact"])
def test_held_input_advance_equals_stepping(scheme):
    fe = paper_fe(elements=8, damping=fc.Damping(modal_ratio=(0.01,)))
    m = fc.modal_analysis(fe)
    W = np.zeros((len(fc.OUTPUTS), 3, m.omega.size))
    W[:, 0] = fe.output_matrix() @ m.shapes
    W[0, 2] = 0.3 * (fe.outputs["tip_position"] @ m.shapes)  # an acceleration-reading output too
    make = lambda: fc.ModalPropagator(m.omega, m.modal_damping, m.shapes.T @ fe.B, W, 1e-4, scheme=scheme)  # noqa: E731
    a, b = make(), make()
    ya, yb = [], []
    for u in (0.2, -0.1, 0.05):
        a.set_input(u)
        b.set_input(u)
        ya.append(a.advance(u, 10))
        yb.append(np.column_stack([b.step(u) for _ in range(10)]))
    ya, yb = np.hstack(ya), np.hstack(yb)
    scale = np.abs(yb).max(axis=1, keepdims=True)
    assert_allclose(ya / scale, yb / scale, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match=r"advance\(u = 1\.0\): the held input is 0\.05; call set_input first"):
        a.advance(1.0, 3)


def _closed_form_modal_response(fe, modes, t, switch_times, levels, names):
    """Σ over the FE modes of closed-form damped-oscillator step responses (reference.damped_oscillator_step)."""
    steps = np.diff(np.concatenate([[0.0], levels]))
    y = np.zeros((len(names), t.size))
    C = fe.output_matrix(list(names))
    for k in range(modes.omega.size):
        g = (C @ modes.shapes[:, k]) * (modes.shapes[:, k] @ fe.B)
        for t_s, du in zip(switch_times, steps):
            if modes.omega[k] == 0:  # the rigid rotation: a double integral of the step
                x = np.where(t >= t_s, (t - t_s) ** 2 / 2, 0.0)
            else:
                x = reference.damped_oscillator_step(modes.omega[k], modes.damping_ratio[k - 1], t - t_s)
            y += g[:, None] * du * x[None, :]
    return y


@pytest.mark.parametrize("damping", [
    fc.Damping(modal_ratio=(1.0,)),         # every flexible mode critically damped
    fc.Damping(modal_ratio=(0.5, 1.0, 3.0)),  # under-, critically and overdamped modes together
    fc.Damping(rayleigh=(0.0, 1e-3)),        # stiffness-proportional: the upper modes overdamped
])
def test_overdamped_and_critically_damped_modes_follow_the_closed_form_oscillator(damping):
    """The exact scheme against the closed-form step responses of each damped mode (no NaN, no refusal)."""
    fe = paper_fe(elements=6, damping=damping)
    modes = fc.modal_analysis(fe, method="dense")
    assert np.any(modes.damping_ratio >= 1.0)
    names = ("tip_position", "hub_angle")
    r = fc.simulate(fe, BANGBANG, 0.8, 1e-3, scheme="exact", modes=modes, outputs=names)
    expected = _closed_form_modal_response(fe, modes, r.t, [0.0, 0.25, 0.5], [0.1, -0.1, 0.0], names)
    for i, name in enumerate(names):
        assert np.all(np.isfinite(r.y[name]))
        assert_allclose(r.y[name], expected[i], rtol=0, atol=1e-10 * np.abs(expected[i]).max())


@pytest.mark.parametrize("zeta", [1.0, 2.0])
def test_newmark_on_critically_and_overdamped_modes_equals_the_physical_stepper(zeta):
    """Modal Newmark (repeated poles summed by matrix powers) against Newmark on M, C, K directly."""
    fe = paper_fe(elements=6, damping=fc.Damping(modal_ratio=(zeta,)))
    modes = fc.modal_analysis(fe, method="dense")
    MPhi = fe.M @ modes.shapes
    C = MPhi @ np.diag(modes.modal_damping) @ MPhi.T  # the same modal damping as a physical matrix
    physical = dataclasses.replace(fe, C=sp.csr_array(C))
    a = fc.simulate(fe, BANGBANG, 0.6, 1e-3, modes=modes, method="modal")
    b = fc.simulate(physical, BANGBANG, 0.6, 1e-3, method="physical")
    for name in fc.OUTPUTS:
        assert np.all(np.isfinite(a.y[name]))
        assert_allclose(a.y[name], b.y[name], rtol=0, atol=1e-9 * np.abs(b.y[name]).max())


def test_memoryless_poles_are_exactly_the_instantaneous_accelerations():
    """Average acceleration, undamped: per mode one zero pole (a_{n+1} is a function of d, v, f) and two on |λ| = 1."""
    from flexctrl.newmark import diagonal_poles, memoryless, modal_amplification

    fe = paper_fe(elements=256)
    omega = fc.modal_analysis(fe, method="dense").flexible_omega
    A, l1, l0 = modal_amplification(omega, np.zeros_like(omega), 1e-4, 0.25, 0.5, 0.0)
    poles = diagonal_poles(A, l1, l0, np.zeros((omega.size, 3)))  # one pole of each conjugate pair
    zero = memoryless(poles["lam"])
    assert_allclose(np.bincount(poles["mode"][zero], minlength=omega.size), 1)  # one zero pole per mode
    assert_allclose(np.abs(poles["lam"][~zero]), 1.0, rtol=0, atol=1e-12)


@pytest.mark.parametrize("elements", [400, 401])
def test_auto_method_has_no_cliff_at_the_old_dense_limit(elements):
    """Issue 14: 401 elements used to switch to the physical stepper, 9.7x slower; both sides now take one path."""
    fe = paper_fe(elements=elements, damping=fc.Damping(rayleigh=(0.0, 1e-6)))
    assert fc.auto_method(fe, 20_000) == "modal"  # the paper's 2 s at 1e-4


def test_modal_damping_and_the_exact_scheme_always_take_the_modal_path():
    fine = paper_fe(elements=600, damping=fc.Damping(modal_ratio=(0.01,)))
    assert fine.C is None and fc.auto_method(fine, 10) == "modal"  # no physical C exists
    rayleigh = paper_fe(elements=600, damping=fc.Damping(rayleigh=(0.0, 1e-6)))
    assert fc.auto_method(rayleigh, 10) == "physical"  # ten steps: not worth an eigen-solve of 1201 DOFs
    assert fc.auto_method(rayleigh, 10, scheme="exact") == "modal"


def test_a_modal_damped_arm_above_the_old_dense_limit_simulates():
    """Above 800 elastic DOFs simulate used to refuse modal damping (the physical stepper needs C)."""
    fe = paper_fe(elements=401, damping=fc.Damping(modal_ratio=(0.02,)))
    modes = fc.modal_analysis(fe, method="dense")
    assert fc.auto_method(fe, 20) == "modal"
    r = fc.simulate(fe, BANGBANG, 0.02, 1e-3, modes=modes)
    MPhi = fe.M @ modes.shapes
    physical = dataclasses.replace(fe, C=sp.csr_array((MPhi * modes.modal_damping) @ MPhi.T))
    b = fc.simulate(physical, BANGBANG, 0.02, 1e-3, method="physical")  # the same damping as a matrix
    for name in ("hub_angle", "tip_position"):
        assert_allclose(r.y[name], b.y[name], rtol=0, atol=1e-8 * np.abs(b.y[name]).max())
