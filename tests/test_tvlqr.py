"""flexctrl.tvlqr: the time-varying LQR and Kalman recursions against independent formulations.

References: the batch (stacked) least-squares / QP forms of the same finite-horizon problems (any
optimal-control or estimation text, e.g. Anderson & Moore, *Optimal Filtering*, 1979, ch. 3 and 7;
Bertsekas, *Dynamic Programming*, vol. 1, 4.1), python-control's ``dlqr`` and scipy's DARE solver for the
steady state.
"""

import control
import numpy as np
import pytest
import scipy.linalg as la
from numpy.testing import assert_allclose

from flexctrl.errors import RequestError
from flexctrl.tvlqr import TrackingLQG, TrajectoryModel, finite_horizon_lqr, tracking_lqg, tv_kalman


def random_tv_system(seed, n_t, n_x, n_u):
    rng = np.random.default_rng(seed)
    A = np.eye(n_x) + 0.3 * rng.standard_normal((n_t, n_x, n_x))
    B = rng.standard_normal((n_t, n_x, n_u))
    G = rng.standard_normal((n_x, n_x))
    Q = G @ G.T / n_x
    H = rng.standard_normal((n_u, n_u))
    R = H @ H.T + 0.5 * np.eye(n_u)
    F = rng.standard_normal((n_x, n_x))
    return rng, A, B, Q, R, F @ F.T


def batch_lqr_inputs(A, B, Q, R, P_final, c, x0):
    """The same problem as one QP in the stacked inputs: x = Φ x0 + Γ u + Ψ c, cost quadratic in u."""
    n_t, n_x, n_u = B.shape
    Phi = np.zeros(((n_t + 1) * n_x, n_x))
    Gam = np.zeros(((n_t + 1) * n_x, n_t * n_u))
    Psi = np.zeros(((n_t + 1) * n_x, n_t * n_x))
    Phi[:n_x] = np.eye(n_x)
    for k in range(n_t):
        rows, prev = slice((k + 1) * n_x, (k + 2) * n_x), slice(k * n_x, (k + 1) * n_x)
        Phi[rows] = A[k] @ Phi[prev]
        Gam[rows] = A[k] @ Gam[prev]
        Gam[rows, k * n_u:(k + 1) * n_u] += B[k]
        Psi[rows] = A[k] @ Psi[prev]
        Psi[rows, k * n_x:(k + 1) * n_x] += np.eye(n_x)
    Qbar = la.block_diag(*([Q] * n_t), P_final)
    Rbar = la.block_diag(*([R] * n_t))
    free = Phi @ x0 + Psi @ c.T.ravel()
    u = np.linalg.solve(Gam.T @ Qbar @ Gam + Rbar, -Gam.T @ Qbar @ free)
    return u.reshape(n_t, n_u).T


def test_affine_time_varying_lqr_is_the_batch_qp_optimum():
    # the recursion's closed loop from x0 gives the inputs of the stacked QP to round-off
    n_t, n_x, n_u = 15, 4, 2
    rng, A, B, Q, R, P_final = random_tv_system(1, n_t, n_x, n_u)
    c = 0.1 * rng.standard_normal((n_x, n_t))
    x0 = rng.standard_normal(n_x)
    seq = finite_horizon_lqr(A, B, Q, R, P_final, c=c)
    x, u = x0.copy(), np.empty((n_u, n_t))
    for k in range(n_t):
        u[:, k] = -seq.K[k] @ x - seq.k[:, k]
        x = A[k] @ x + B[k] @ u[:, k] + c[:, k]
    assert_allclose(u, batch_lqr_inputs(A, B, Q, R, P_final, c, x0), rtol=1e-9, atol=1e-11)


def test_affine_term_is_what_the_cost_to_go_says():
    # V_0(x0) - V_0(0) = x0' P_0 x0 + 2 s_0' x0 (the constant cancels): checked against the batch cost
    n_t, n_x, n_u = 12, 3, 1
    rng, A, B, Q, R, P_final = random_tv_system(2, n_t, n_x, n_u)
    c = 0.2 * rng.standard_normal((n_x, n_t))
    seq = finite_horizon_lqr(A, B, Q, R, P_final, c=c)

    def optimal_cost(x0):
        u = batch_lqr_inputs(A, B, Q, R, P_final, c, x0)
        x, cost = x0.copy(), 0.0
        for k in range(n_t):
            cost += x @ Q @ x + u[:, k] @ R @ u[:, k]
            x = A[k] @ x + B[k] @ u[:, k] + c[:, k]
        return cost + x @ P_final @ x

    x0 = rng.standard_normal(n_x)
    assert_allclose(optimal_cost(x0) - optimal_cost(np.zeros(n_x)), x0 @ seq.P[0] @ x0 + 2 * seq.s[:, 0] @ x0,
                    rtol=1e-9)


def test_tracking_lqg_on_its_own_model_commands_the_batch_optimum():
    # the plant is the model (deviations obey A_k, B_k with the plan's defect c_k, readings y_k + C_k dx), the
    # estimate starts exact, no noise: the innovations stay zero and the torques are the plan's plus the
    # stacked QP's optimum (the readings' torque feedthrough D included)
    n_t, n_x = 20, 4
    rng, A, B, Q, R, P_final = random_tv_system(6, n_t, n_x, 1)
    C = rng.standard_normal((n_t + 1, 1, n_x))
    model = TrajectoryModel(A=A, B=B, C=C, x=rng.standard_normal((n_x, n_t + 1)), u=rng.standard_normal((1, n_t)),
                            y=rng.standard_normal((1, n_t + 1)), c=0.1 * rng.standard_normal((n_x, n_t)),
                            A_goal=A[-1], B_goal=B[-1], u_goal=np.zeros(1), D=np.array([[0.7]]))
    x0 = model.x[:, 0] + rng.standard_normal(n_x)
    lqr_seq = finite_horizon_lqr(A, B, Q, R, P_final, c=model.c)
    kf = tv_kalman(A, C[:n_t], 0.1 * np.eye(n_x), np.eye(1), np.eye(n_x))
    controller = TrackingLQG(model, lqr_seq, kf, np.zeros((1, n_x)), np.zeros((n_x, 1)), 1e-3, ["y"], x0=x0)
    x, u = x0.copy(), np.empty((1, n_t))
    for k in range(n_t):  # a reading carries D times the torque held over the period before it (0 at first)
        u[:, k] = controller.step(model.y[:, k] + C[k] @ (x - model.x[:, k]) + model.D @ (u[:, k - 1] if k else np.zeros(1)))
        x = model.x[:, k + 1] + A[k] @ (x - model.x[:, k]) + B[k] @ (u[:, k] - model.u[:, k]) + model.c[:, k]
    expected = model.u + batch_lqr_inputs(A, B, Q, R, P_final, model.c, x0 - model.x[:, 0])
    assert_allclose(u, expected, rtol=1e-9, atol=1e-11)
    controller.reset()  # a second run from rest is the same run
    assert_allclose(controller.step(model.y[:, 0] + C[0] @ (x0 - model.x[:, 0])), u[0, 0], rtol=1e-15)


def arm_plant(n_modes=4, dt=1e-3):
    import flexctrl as fc

    fe = fc.assemble(fc.load_arm(fc.bundled_model()))
    P = fc.plant(fe, n_modes, ["hub_angle"], dt=dt)
    Q, R = fc.lqr_weights(fe, n_modes, tip_position=100.0, modal_energy=1.0)
    return fe, P, np.asarray(P.A), np.asarray(P.B), np.asarray(P.C), Q, R


def test_with_the_goals_dare_as_terminal_cost_every_gain_is_the_steady_lqr():
    # LTI: the DARE's solution is a fixed point of the recursion, so K_k = dlqr's K at every sample
    _, _, A, B, _, Q, R = arm_plant()
    K_inf, S, _ = control.dlqr(A, B, Q, R)
    seq = finite_horizon_lqr(np.broadcast_to(A, (200, *A.shape)), B, Q, R, S)
    assert_allclose(seq.K, np.broadcast_to(K_inf, seq.K.shape), rtol=1e-6, atol=1e-9 * np.abs(K_inf).max())
    assert_allclose(seq.P[0], S, rtol=1e-6, atol=1e-9 * np.abs(S).max())


def test_riccati_recursion_converges_to_the_steady_gain():
    # from a zero terminal cost the gain far from the end is the infinite-horizon one (dlqr) to 1e-6
    rng = np.random.default_rng(3)
    A = np.eye(4) + 0.2 * rng.standard_normal((4, 4))
    B = rng.standard_normal((4, 1))
    Q, R = np.eye(4), np.eye(1)
    K_inf, _, _ = control.dlqr(A, B, Q, R)
    seq = finite_horizon_lqr(np.broadcast_to(A, (400, 4, 4)), B, Q, R, np.zeros((4, 4)))
    assert_allclose(seq.K[0], K_inf, rtol=1e-6)
    assert not np.allclose(seq.K[-1], K_inf, rtol=1e-3)  # the end is not steady: the test can tell


def test_tv_kalman_prediction_is_the_batch_least_squares_estimate():
    # the predictor-form filter's x_N (from y_0 .. y_{N-1}) and its covariance are the maximum a posteriori
    # estimate of the stacked Gaussian problem and the inverse Hessian's last block
    n_t, n_x, n_y = 10, 3, 1
    rng, A, B, _, _, _ = random_tv_system(4, n_t, n_x, 1)
    C = rng.standard_normal((n_y, n_x))
    G = rng.standard_normal((n_x, n_x))
    W = G @ G.T / n_x + 0.1 * np.eye(n_x)
    V = np.array([[0.3]])
    m0, P0 = rng.standard_normal(n_x), np.eye(n_x)
    u = rng.standard_normal((1, n_t))
    x = rng.multivariate_normal(m0, P0)
    y = np.empty((n_y, n_t))
    for k in range(n_t):
        y[:, k] = C @ x + rng.multivariate_normal(np.zeros(n_y), V)
        x = A[k] @ x + B[k] @ u[:, k] + rng.multivariate_normal(np.zeros(n_x), W)
    seq = tv_kalman(A, C, W, V, P0)
    x_hat = m0.copy()
    for k in range(n_t):
        x_hat = A[k] @ x_hat + B[k] @ u[:, k] + seq.L[k] @ (y[:, k] - C @ x_hat)
    # batch: unknowns x_0 .. x_N, whitened residuals of the prior, the dynamics and the readings
    n = (n_t + 1) * n_x
    rows, rhs = [], []
    Wi, Vi, Pi = (la.cholesky(la.inv(M)) for M in (W, V, P0))  # upper factors: r' M^-1 r = |U r|^2
    prior = np.zeros((n_x, n))
    prior[:, :n_x] = np.eye(n_x)
    rows.append(Pi @ prior)
    rhs.append(Pi @ m0)
    for k in range(n_t):
        dyn = np.zeros((n_x, n))
        dyn[:, (k + 1) * n_x:(k + 2) * n_x] = np.eye(n_x)
        dyn[:, k * n_x:(k + 1) * n_x] = -A[k]
        rows.append(Wi @ dyn)
        rhs.append(Wi @ (B[k] @ u[:, k]))
        obs = np.zeros((n_y, n))
        obs[:, k * n_x:(k + 1) * n_x] = C
        rows.append(Vi @ obs)
        rhs.append(Vi @ y[:, k])
    J, r = np.vstack(rows), np.concatenate(rhs)
    estimate = np.linalg.lstsq(J, r, rcond=None)[0]
    assert_allclose(x_hat, estimate[-n_x:], rtol=1e-9, atol=1e-12)
    assert_allclose(seq.P[-1], la.inv(J.T @ J)[-n_x:, -n_x:], rtol=1e-8)


def test_from_the_steady_covariance_every_filter_gain_is_the_steady_kalman_gain():
    # LTI (the arm's reduced plant): the filter DARE's solution is a fixed point of the covariance recursion
    _, _, A, _, C, _, _ = arm_plant()
    W, V = np.diag(np.full(A.shape[0], 1e-6)), np.array([[1e-8]])
    P = la.solve_discrete_are(A.T, C.T, W, V)
    L_inf = A @ P @ C.T @ la.inv(C @ P @ C.T + V)
    seq = tv_kalman(np.broadcast_to(A, (300, *A.shape)), C, W, V, P)
    assert_allclose(seq.L, np.broadcast_to(L_inf, seq.L.shape), rtol=1e-6, atol=1e-9 * np.abs(L_inf).max())


def test_tv_kalman_converges_to_the_steady_filter():
    rng = np.random.default_rng(5)
    A = np.eye(4) + 0.2 * rng.standard_normal((4, 4))
    C = rng.standard_normal((1, 4))
    W, V = 0.1 * np.eye(4), np.array([[0.01]])
    P = la.solve_discrete_are(A.T, C.T, W, V)
    L_inf = A @ P @ C.T @ la.inv(C @ P @ C.T + V)
    seq = tv_kalman(np.broadcast_to(A, (400, 4, 4)), C, W, V, 10 * np.eye(4))
    assert_allclose(seq.L[-1], L_inf, rtol=1e-6)
    assert not np.allclose(seq.L[0], L_inf, rtol=1e-3)  # the start is not steady: the test can tell


def test_tracking_lqg_follows_a_plan_on_the_full_model_with_a_payload_error():
    # a linear plan (0.5 rad in 2.5 s, |tau| <= 0.5 N m) on the 32-element arm with the declared 0.1 % damping,
    # carrying 0.1 kg that neither the plan nor the filter knows. Open loop, the same torque turns the heavier
    # arm by 0.5 I / (I + m L^2) (the rigid impulse balance); tracked from the hub encoder (1e-4 rad noise)
    # with the bundled LQG's weights and a quiet noise model, the hub ends within 2 mrad of the goal (issue 20's
    # TV-LQG bound) and the tip rings less than open loop
    import dataclasses

    import flexctrl as fc
    from flexctrl.model import declared_damping

    arm = fc.load_arm(fc.bundled_model())
    spec = arm.controls["lqg"]
    fe = fc.assemble(arm)
    n_modes, dt, n_t = spec.n_modes, spec.sample_time, 2500
    plan = fc.plan_move(fe, 0.5, final_time=n_t * dt, torque_max=0.5, n_modes=8)
    u_plan = plan.profile().cell_means(np.arange(n_t + 1) * dt)[None, :]  # each sample's mean torque
    P = fc.plant(fe, n_modes, ["hub_angle"], dt=dt)
    model = TrajectoryModel.linear(P.A, P.B, P.C, u_plan)  # the plan as the reduced model moves under it
    assert_allclose(model.y[0, -1], 0.5, rtol=1e-6)  # the rigid impulse balance (1.2e-8 measured: the planner)
    Q, R = fc.lqr_weights(fe, n_modes, **spec.weights)
    B = np.asarray(P.B)
    # a quiet disturbance torque (the unscheduled bundled LQG's of wave 2: this filter has no roll-off after it)
    W = 1e-3 * B @ B.T + 1e-14 * np.eye(B.shape[0])
    V = np.diag(np.atleast_1d(np.asarray(spec.sensor_noise, dtype=float)))
    controller = tracking_lqg(model, Q, R, W, V, sample_time=dt, input_labels=["hub_angle"],
                              torque_max=spec.torque_max)
    K_goal, _, _ = control.dlqr(P.A, P.B, Q, R)
    assert_allclose(controller.lqr.K[-1], K_goal, rtol=1e-6)  # issue 20: the last gain is the goal's LQR
    loaded_arm = dataclasses.replace(arm, tip_mass=arm.tip_mass + 0.1, elements=32)
    loaded = fc.assemble(declared_damping(loaded_arm, 1e-3))
    tracked = fc.simulate_closed_loop(loaded, controller, 6.0, 1e-4, target=0.5, torque_max=spec.torque_max,
                                      sensor_noise=1e-4, seed=0)
    open_loop = fc.simulate(loaded, plan.profile(), 6.0, 1e-4)
    inertia = fe.hub_axis_inertia
    rigid = 0.5 * inertia / (inertia + 0.1 * arm.length**2)
    assert_allclose(open_loop.y["hub_angle"][-1], rigid, rtol=2e-3)  # tolerance: the ringing, ~1e-4 rad
    final = tracked.y["hub_angle"][-1000:].mean()
    assert abs(final - 0.5) < 2e-3, final
    late = tracked.t > 5.0
    assert np.sqrt(np.mean(tracked.y["tip_deflection"][late] ** 2)) \
        < np.sqrt(np.mean(open_loop.y["tip_deflection"][late] ** 2))


@pytest.mark.parametrize("call, match", [
    (lambda: finite_horizon_lqr(np.eye(2), np.ones((2, 1)), np.eye(2), np.eye(1), np.eye(2)), "a sequence"),
    (lambda: finite_horizon_lqr(np.zeros((3, 2, 2)), np.ones((2, 1)), np.eye(2), -np.eye(1), np.eye(2)),
     r"R: smallest eigenvalue -1: expected a symmetric positive definite"),
    (lambda: finite_horizon_lqr(np.zeros((3, 2, 2)), np.ones((2, 1)), np.eye(2), np.eye(1), np.eye(2),
                                c=np.zeros((2, 4))), r"c: shape \(2, 4\): expected finite values of shape \(2, 3\)"),
    (lambda: tv_kalman(np.zeros((3, 2, 2)), np.ones((1, 2)), np.eye(2), np.zeros((1, 1)), np.eye(2)),
     "V: smallest eigenvalue 0"),
    (lambda: tv_kalman(np.full((3, 2, 2), np.nan), np.ones((1, 2)), np.eye(2), np.eye(1), np.eye(2)),
     "A: expected finite values"),
])
def test_bad_input_is_one_line_naming_the_argument(call, match):
    with pytest.raises(RequestError, match=match):
        call()
