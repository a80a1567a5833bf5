"""The TV-LQG along a plan made on the nonlinear arm (issue 20, item 2): the linearisation against finite
differences of the period map, the encoder's reading and the payload's dynamics against nl_model's
independent formulations, the parameter-estimating filter on an exact linear case, and the headline slew
tracked on the 32-element referee."""

import dataclasses

import numpy as np
import pytest
from numpy.testing import assert_allclose

import flexctrl as fc
from flexctrl.errors import RequestError
from flexctrl.metrics import residual_after
from flexctrl.nl_model import equations_of_motion, nonlinear_model, nonlinear_outputs
from flexctrl.nl_planner import dynamics_on_basis
from flexctrl.nl_tracking import sample_map, shaft_reading, tvlqg_controller
from flexctrl.planner import plan_move
from flexctrl.tvlqr import TrajectoryModel, tracking_lqg

from conftest import MODELS

PAPER = str(MODELS / "bazezew_pinpin.toml")
#: The headline move (issue 20's): 3 rad in 1.2 s under |τ| <= 20 N m, no hub inertia.
ANGLE, TIME, TORQUE = 3.0, 1.2, 20.0
#: The tracking design (chosen on the headline payload run; the bundled LQG's are 100, 10, 1 and 1e-3).
WEIGHTS = {"tip_position": 1e5, "modal_energy": 300.0, "torque": 1.0}
ROLL_OFF = {"frequency": 50.0, "order": 2}


@pytest.fixture(scope="module")
def tracked():
    fe = fc.assemble(fc.load_arm(PAPER, elements=32))
    plan = plan_move(fe, ANGLE, final_time=TIME, torque_max=TORQUE, n_modes=4, intervals=120, model="nonlinear")
    controller, model = tvlqg_controller(plan, ANGLE, weights=WEIGHTS, process_noise=1e-2, sensor_noise=1e-6,
                                         torque_max=TORQUE, payload_std=0.2, roll_off=ROLL_OFF)
    return fe, plan, controller, model


def test_period_jacobians_match_finite_differences_of_the_period_map(tracked):
    # the model's A_k, B_k (zero-order hold of the midpoint linearisation) against central differences of
    # sample_map's Runge-Kutta period map at the planned states; the two discretisations differ by
    # O(h² ‖∂J/∂t‖) (measured 1.8e-5 relative at worst over the slew), 1e-4 here
    _, plan, controller, model = tracked
    pm = plan.model
    step = sample_map(pm, 1e-3)
    n_x, eps = pm.n_states, 1e-6
    for k in (0, 300, 600, 1100):
        x, u = model.x[:n_x, k], model.u[0, k]
        nxt = np.asarray(step(x, u)[0]).ravel()
        assert_allclose(model.x[:n_x, k + 1], nxt, rtol=1e-12, atol=1e-12)  # the rollout is that map's
        fd = np.column_stack([(np.asarray(step(x + eps * e, u)[0]) - np.asarray(step(x - eps * e, u)[0])).ravel()
                              / (2 * eps) for e in np.eye(n_x)])
        fd_u = (np.asarray(step(x, u + eps)[0]) - np.asarray(step(x, u - eps)[0])).ravel() / (2 * eps)
        assert_allclose(model.A[k, :n_x, :n_x], fd, rtol=0, atol=1e-4 * np.abs(fd).max())
        B_arm = model.B[k, :n_x, 0] / controller.D_f[0, 0]  # the model's input is the roll-off's command
        assert_allclose(B_arm, fd_u, rtol=0, atol=1e-4 * np.abs(fd_u).max())


def test_shaft_reading_is_the_referees_hub_angle(tracked):
    # CasADi's φ + asin(Ψ_root η) against nl_model.nonlinear_outputs (numpy) at bent planned states,
    # and its Jacobian against central differences
    _, plan, _, model = tracked
    pm = plan.model
    k = pm.n_modes
    shaft = shaft_reading(pm)
    x = model.x[:pm.n_states, ::200]
    e = pm.basis @ x[1:k + 1]
    assert np.abs(e).max() > 0.05  # really bent
    want = nonlinear_outputs(pm.nl, x[0], e)["hub_angle"]
    got = np.array([float(shaft(x[:, j])[0]) for j in range(x.shape[1])])
    assert_allclose(got, want, rtol=1e-13, atol=1e-14)
    eps = 1e-7
    j = 3
    fd = [(float(shaft(x[:, j] + eps * d)[0]) - float(shaft(x[:, j] - eps * d)[0])) / (2 * eps)
          for d in np.eye(pm.n_states)]
    assert_allclose(np.asarray(shaft(x[:, j])[1]).ravel(), fd, atol=1e-8)


def test_dynamics_on_basis_is_the_loaded_meshs_equations_on_the_subspace(tracked):
    # the payload's dynamics (Lagrange by automatic differentiation, tip mass 0.3 kg) against nl_model's
    # hand-derived M(q), f of the loaded planning mesh projected by P = diag(1, Ψ)
    _, plan, _, _ = tracked
    pm = plan.model
    k = pm.n_modes
    nl = nonlinear_model(dataclasses.replace(pm.nl.fe.arm, tip_mass=0.3))
    rng = np.random.default_rng(2)
    xi, xid = np.r_[0.7, 0.08 * rng.standard_normal(k)], np.r_[4.0, rng.standard_normal(k)]
    P = np.zeros((nl.n_dof, k + 1))
    P[0, 0], P[1:, 1:] = 1.0, pm.basis
    M, f = equations_of_motion(nl, P @ xi, P @ xid, 7.0)
    want = np.linalg.solve(P.T @ M @ P, P.T @ f)
    got = np.asarray(dynamics_on_basis(pm, 0.3)(np.r_[xi, xid], 7.0)).ravel()
    assert_allclose(got[:k + 1], xid, rtol=0, atol=0)
    assert_allclose(got[k + 1:], want, rtol=1e-10, atol=1e-10 * np.abs(want).max())
    with pytest.raises(RequestError, match="tip_mass"):
        dynamics_on_basis(pm, -0.1)


def test_parameter_state_is_estimated_and_the_gains_hand_over():
    # an exact linear case: a rigid body (J = 1 kg m², 1 ms) driven by a planned torque, with a constant
    # unknown p adding p·e_k to its velocity along the plan; the filter, told p's prior, estimates p
    # (noise-free readings: to the filter's own convergence), and the last TV-LQR gains on the body's
    # states are the goal's DARE gains (the Riccati recursion converges there; the parameter is idle)
    h, n_t = 1e-3, 400
    A1 = np.array([[1.0, h], [0.0, 1.0]])
    B1 = np.array([[h * h / 2], [h]])
    u = np.sin(np.linspace(0, 2 * np.pi, n_t))[None, :]
    A = np.zeros((n_t, 3, 3))
    A[:, :2, :2], A[:, 2, 2] = A1, 1.0
    A[:, 1, 2] = h * u[0]  # the parameter acts like a torque proportional to the planned one
    B = np.zeros((n_t, 3, 1))
    B[:, :2] = B1
    x = np.zeros((3, n_t + 1))
    for k in range(n_t):
        x[:2, k + 1] = A1 @ x[:2, k] + B1[:, 0] * u[0, k]
    C = np.zeros((n_t + 1, 1, 3))
    C[:, 0, 0] = 1.0
    model = TrajectoryModel(A=A, B=B, C=C, x=x, u=u, y=x[:1], c=np.zeros((3, n_t)),
                            A_goal=np.block([[A1, np.zeros((2, 1))], [np.zeros((1, 2)), np.eye(1)]]),
                            B_goal=np.vstack([B1, [[0.0]]]), u_goal=np.zeros(1))
    Q = np.diag([100.0, 1.0, 0.0])
    ctl = tracking_lqg(model, Q, np.eye(1), np.diag([1e-10, 1e-10, 0.0]), np.array([[1e-8]]), sample_time=h,
                       input_labels=["hub_angle"], parameter_covariance=[[1.0]])
    import scipy.linalg as la
    S = la.solve_discrete_are(A1, B1, Q[:2, :2], np.eye(1))
    K = la.solve(1.0 + B1.T @ S @ B1, B1.T @ S @ A1)
    assert_allclose(ctl.lqr.K[-1, :, :2], K, rtol=1e-6)
    assert_allclose(ctl.K_goal, np.hstack([K, [[0.0]]]), rtol=1e-12)
    # the true system: p = 0.5, no noise; feed the filter the readings it would see
    p, z = 0.5, np.zeros(2)
    for k in range(n_t):
        tau = ctl.step(np.array([z[0]]))
        z = A1 @ z + B1[:, 0] * tau + np.array([0.0, h * u[0, k] * p])
    assert_allclose(ctl.x_hat[2], p, rtol=1e-3)
    with pytest.raises(RequestError, match="parameter_covariance"):
        tracking_lqg(model, np.eye(3), np.eye(1), np.eye(3), np.eye(1), sample_time=h, input_labels=["y"],
                     parameter_covariance=[[1.0]])  # a weighted parameter


def test_roll_off_states_are_scipys_butterworth(tracked):
    # the feedback's path through the model's filter states (command -> applied torque) against
    # scipy.signal.butter's digital design (bilinear, prewarped at the corner) run by lfilter
    import scipy.signal
    _, plan, controller, model = tracked
    n_x, n_f = plan.model.n_states, ROLL_OFF["order"]
    f = slice(n_x, n_x + n_f)
    v = np.random.default_rng(5).standard_normal(200)
    z, applied = np.zeros(n_f), np.empty(200)
    for k in range(200):
        applied[k] = controller.C_f[0, f] @ z + controller.D_f[0, 0] * v[k]
        z = model.A[k, f, f] @ z + model.B[k, f, 0] * v[k]
    b, a = scipy.signal.butter(n_f, ROLL_OFF["frequency"] / (2 * np.pi), fs=1e3)
    assert_allclose(applied, scipy.signal.lfilter(b, a, v), rtol=0, atol=1e-10)
    # the arm sees the filter's output: its coupling is the arm's own input column times C_f
    B_arm = model.B[:, :n_x, 0] / controller.D_f[0, 0]
    assert_allclose(model.A[:, :n_x, f], B_arm[:, :, None] * controller.C_f[0, f], rtol=1e-12)
    assert np.abs(model.A[:, f, :n_x]).max() == 0 and np.abs(model.A[:, f, -1]).max() == 0
    with pytest.raises(RequestError, match="roll_off"):
        tvlqg_controller(plan, ANGLE, weights=WEIGHTS, process_noise=1e-2, sensor_noise=1e-6, torque_max=TORQUE,
                         roll_off={"corner": 50.0})


def test_tvlqg_brings_the_headline_slew_home_with_an_unknown_payload(tracked):
    # issue 20's target on the 32-element referee (dt 1e-4): a 0.1 kg tip mass the plan and the model did
    # not know, the encoder's noise 1e-4 rad: within 2 mrad of the goal, <= 2 mm RMS at the tip over the
    # second after the move (open loop the same slew ends at 2.39 rad, 898 mm)
    fe, _, controller, _ = tracked
    loaded = fc.assemble(dataclasses.replace(fe.arm, tip_mass=fe.arm.tip_mass + 0.1))
    r = fc.simulate_closed_loop(loaded, controller, TIME + 1.0, 1e-4, target=ANGLE, torque_max=TORQUE,
                                sensor_noise=1e-4, seed=0, nonlinear=True)
    res = residual_after(r.t, r.y, fe.arm.length * ANGLE, TIME)
    assert res["residual_tip_rms_m"] <= 2e-3
    assert abs(r.y["hub_angle"][-1] - ANGLE) <= 2e-3
    assert np.abs(r.u).max() <= TORQUE + 1e-12


def test_rolled_off_estimate_stays_exact_through_saturation():
    # an exact linear case: a rigid body (J = 1 kg m², 1 ms) driven through a first-order roll-off on the
    # feedback, the planned torque above the limit for a third of the move; from the true state and with
    # noise-free readings the prediction must be the body's own motion under the torque applied (clipped),
    # sample for sample (the innovation stays zero): the recursion of z⁺ = A z + B τ, to round-off
    from flexctrl.design import roll_off_filter
    h, n_t, limit = 1e-3, 300, 1.0
    A1, B1 = np.array([[1.0, h], [0.0, 1.0]]), np.array([[h * h / 2], [h]])
    F = roll_off_filter(50.0, 1, h)
    Af, Bf, Cf, Df = (np.asarray(a, dtype=float) for a in (F.A, F.B, F.C, F.D))
    A_aug = np.block([[A1, B1 @ Cf], [np.zeros((1, 2)), Af]])
    B_aug = np.vstack([B1 @ Df, Bf])
    u = 1.5 * np.sin(np.linspace(0, 2 * np.pi, n_t))[None, :]
    x = np.zeros((3, n_t + 1))
    for k in range(n_t):
        x[:2, k + 1] = A1 @ x[:2, k] + B1[:, 0] * u[0, k]
    C = np.broadcast_to(np.array([[1.0, 0.0, 0.0]]), (n_t + 1, 1, 3)).copy()
    model = TrajectoryModel(A=np.broadcast_to(A_aug, (n_t, 3, 3)).copy(), B=np.broadcast_to(B_aug, (n_t, 3, 1)).copy(),
                            C=C, x=x, u=u, y=x[:1], c=np.zeros((3, n_t)), A_goal=A_aug, B_goal=B_aug,
                            u_goal=np.zeros(1))
    B_tau = np.zeros((n_t + 1, 3, 1))
    B_tau[:, :2] = B1
    C_f = np.hstack([np.zeros((1, 2)), Cf])
    ctl = tracking_lqg(model, np.diag([100.0, 1.0, 0.0]), np.eye(1), 1e-6 * B_aug @ B_aug.T + 1e-12 * np.eye(3),
                       np.array([[1e-8]]), sample_time=h, input_labels=["hub_angle"], torque_max=limit,
                       output=(C_f, Df, B_tau))
    z, clipped = np.zeros(2), 0
    for k in range(n_t + 20):
        tau = ctl.step(np.array([z[0]]))
        clipped += abs(tau) >= limit
        z = A1 @ z + B1[:, 0] * tau
        assert_allclose(ctl.x_hat[:2], z, rtol=0, atol=1e-12 * max(1.0, np.abs(z).max()))
    assert clipped > 50  # the limit was really held


def test_along_a_slow_move_the_tv_lqr_gain_is_the_linear_designs():
    # issue 20: a slow, small move (0.1 rad in 3 s, peak rate ~0.05 rad/s: the centrifugal stiffening is
    # ~omega^2 / omega_1^2 ~ 2e-6 of the first mode's) linearised along its nonlinear plan, with the bundled
    # LQG's weights: mid-move the TV-LQR gain is the steady LQR of the linear modal plant of the same mesh
    # (flexctrl.plant + lqr_weights + dlqr: another formulation), carried to the planning coordinates by
    # z = T xi (the same subspace at rest). Tolerance 1e-3 of the gain's size: the rigid-rate and bending
    # terms of the slow move and the midpoint discretisation, measured 6.7e-6
    import control

    from flexctrl.nl_tracking import planning_weights, trajectory_model
    from flexctrl.tvlqr import finite_horizon_lqr

    fe = fc.assemble(fc.load_arm(PAPER, elements=8))
    plan = plan_move(fe, 0.1, final_time=3.0, torque_max=0.5, n_modes=3, intervals=120, model="nonlinear")
    pm = plan.model
    weights = {"tip_position": 100.0, "modal_energy": 10.0, "torque": 1.0}
    model = trajectory_model(pm, plan, 0.1)
    Q, R = planning_weights(pm, weights)
    Q = (Q + Q.T) / 2  # Tᵀ Q_z T is symmetric to round-off; python-control wants it exactly
    S = control.dlqr(model.A_goal, model.B_goal, Q, R)[1]
    K_mid = finite_horizon_lqr(model.A, model.B, Q, R, S, c=model.c).K[model.u.shape[1] // 2]
    # the linear design: the modal plant of the planning mesh, sampled by the same period
    k = pm.n_modes
    modes = fc.modal_analysis(pm.nl.fe, method="dense")
    P = fc.plant(pm.nl.fe, k, ["hub_angle"], modes=modes, dt=1e-3)
    Q_z, R_z = fc.lqr_weights(pm.nl.fe, k, modes=modes, **weights)
    K_z = control.dlqr(P.A, P.B, Q_z, R_z)[0]
    Phi = np.array(modes.shapes[:, :k + 1])
    Phi[:, 0] *= np.sqrt(pm.nl.fe.hub_axis_inertia)
    basis = np.zeros((pm.nl.fe.n_dof, k + 1))
    basis[0, 0], basis[1:, 1:] = 1.0, pm.basis
    T = np.kron(np.eye(2), np.linalg.lstsq(Phi, basis, rcond=None)[0])
    assert_allclose(K_mid, K_z @ T, rtol=0, atol=1e-3 * np.abs(K_z @ T).max())
