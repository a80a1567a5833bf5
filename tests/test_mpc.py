"""Linear MPC (flexctrl.mpc): its QP against an independent formulation, its linear law, its fallback.

Oracles: the principle of
optimality (with the DARE's terminal cost, the unconstrained first move is the LQR's, -K e0); the
full-order verdict of flexctrl.stability on the linear law.
"""

import numpy as np
import pytest
from numpy.testing import assert_allclose

import flexctrl as fc
from flexctrl.workflows import verification_model
from flexctrl.errors import RequestError
from flexctrl.mpc import growing_move_blocks, mpc_controller
from flexctrl.stability import closed_loop_verdict

N = 30
TIGHT = {"eps_abs": 1e-11, "eps_rel": 1e-11, "max_iter": 200000, "polishing": True}  # OSQP
TIGHT_SOLVER = {"osqp": {"eps_abs": 1e-10, "eps_rel": 1e-10, "max_iter": 100000, "polishing": True},
                "piqp": {"eps_abs": 1e-10, "eps_rel": 1e-10, "max_iter": 500}}


@pytest.fixture(scope="module")
def setup():
    arm = fc.load_arm(fc.bundled_model())
    spec = arm.controls["lqr"]
    fe = verification_model(arm, spec)
    return arm, spec, fe, fc.modal_analysis(fe, method="dense")


def _mpc(setup, **kw):
    _, spec, fe, modes = setup
    args = dict(sample_time=spec.sample_time, horizon=N, weights=spec.weights, torque_max=1.0, modes=modes,
                settings=TIGHT_SOLVER.get(kw.get("qp_solver", "piqp"), {}))
    args.update(kw)
    return mpc_controller(fe, 4, **args)


@pytest.mark.parametrize("qp_solver, shortcut", [("piqp", False), ("osqp", False), ("piqp", True)])
def test_unconstrained_first_move_is_the_lqr(setup, qp_solver, shortcut):
    # principle of optimality: with terminal cost S (the DARE's), the finite-horizon optimum is the LQR law; the
    # shortcut (the unconstrained minimiser, used when it meets every bound) must give it too, without a solver
    m = _mpc(setup, torque_max=1e6, qp_solver=qp_solver, shortcut=shortcut,
             **({"settings": TIGHT} if qp_solver == "osqp" else {}))
    e0 = np.zeros(m.plant.nstates)
    e0[0] = -1e-3  # 1 mrad from the target: far from every bound
    z, status = m.solve(e0, 0.0)
    assert status == ("unconstrained" if shortcut else "solved")
    assert_allclose(z[0], -(m.K @ e0)[0], rtol=1e-6)
    assert_allclose(m.free_gain, m.K, rtol=1e-8)


@pytest.mark.parametrize("qp_solver", ["piqp", "osqp"])
def test_solver_failure_falls_back_to_the_clipped_lqr_and_is_counted(setup, qp_solver):
    m = _mpc(setup, torque_rate_max=40.0, settings={"max_iter": 1}, qp_solver=qp_solver)
    x = np.zeros(m.plant.nstates)
    torque = m.step(x, 0.5)
    assert m.fallback_samples == 1
    e0 = -0.5 * np.eye(m.plant.nstates)[m.plant.state_labels.index("rigid_angle")]
    lqr = float(-(m.K @ e0)[0])
    assert lqr > 0.04
    assert torque == pytest.approx(min(lqr, 40.0 * 1e-3))  # the LQR, clipped to the rate bound from rest


def test_linear_law_is_the_lqr_and_its_full_order_verdict(setup):
    _, spec, fe, modes = setup
    m = _mpc(setup)
    law = m.linear_law()
    K = np.asarray(law.D)[:, :-1]
    assert_allclose(K, -m.K, rtol=1e-8)  # unblocked: the first move of H⁻¹F is the LQR gain (principle of optimality)
    verdict = closed_loop_verdict(fe, law, modes=modes)
    assert verdict.stability != "unstable"


@pytest.mark.parametrize("kw, match", [
    ({"horizon": 0}, r"horizon = 0: expected a whole number of samples from 1 to 2000"),
    ({"torque_max": 0.0}, r"torque_max = 0.0: expected a torque > 0 \[N m\]"),
    ({"torque_rate_max": -1.0}, r"torque_rate_max = -1.0: expected a torque rate > 0"),
    ({"horizon": 10**6}, r"horizon = 1000000: expected a whole number of samples from 1 to 2000"),
    ({"tip_deflection_max": 0.0}, r"tip_deflection_max = 0.0: expected a deflection > 0 \[m\]"),
    # a hard bound infeasible at the start: the first QP would have no solution
    ({"initial_torque": 1.5}, r"initial_torque = 1.5: expected a torque within the hard bound \|τ\| <= torque_max = 1 N m"),
    ({"initial_torque": float("nan")}, r"initial_torque = nan: expected a torque within the hard bound"),
    ({"qp_solver": "cvxopt"}, r"qp_solver = 'cvxopt': expected 'piqp' or 'osqp'"),
    ({"settings": {"polishing": True}}, r"settings: 'polishing' is not a PIQP setting"),
    ({"move_blocks": (10, 30)}, r"move_blocks = \[10, 30\]: they sum to 40 samples, expected at most horizon = 30"),
    ({"move_blocks": (2, 0)}, r"move_blocks = 0: expected whole numbers of samples >= 1"),
    ({"move_blocks": ()}, r"move_blocks = \(\): expected a list of whole numbers of samples >= 1"),
    ({"tip_deflection_max": 0.01, "tip_stride": 0}, r"tip_stride = 0: expected a whole number >= 1 and <= 30"),
])
def test_refused(setup, kw, match):
    with pytest.raises(RequestError, match=match):
        _mpc(setup, **kw)


def _sparse_qp(A, B, Q, R, S, d, e0, u_prev, N, torque_max, rate_step, dmax, rho, starts, tip_points):
    """The MPC's QP written from its definition (module docstring of flexctrl.mpc), states kept as unknowns.

    Unknowns ``w = [x_1 … x_N, u_0 … u_{N−1}, s]``: one torque per sample, the dynamics as equality rows, the
    blocking as equalities ``u_k = u_{k−1}`` inside a block (``starts``: the samples where a block starts), the
    rate bound on every sample, the deflection bound at ``tip_points`` (1-based samples) with one slack.
    Nothing is condensed.  Returns PIQP's arguments ``(P, c, A_eq, b_eq, G, h_l, h_u, x_l, x_u)``.
    """
    import scipy.sparse as sp

    n = A.shape[0]
    nx, nt = N * n, len(tip_points)
    Z = sp.csc_matrix
    P = 2 * sp.block_diag([*[Z(Q)] * (N - 1), Z(S), R[0, 0] * sp.eye(N), Z((1, 1))], format="csc")
    c = np.concatenate([np.zeros(nx + N), [rho]])
    held = [k for k in range(1, N) if k not in set(starts)]
    diff = (sp.eye(N) - sp.eye(N, k=-1)).tocsr()  # row k: u_k − u_{k−1} (row 0: u_0, u_prev on the right)
    # x_k − A x_{k−1} − B u_{k−1} = 0 (k = 1 … N), x_0 = e0 on the right; then the blocking
    A_eq = sp.vstack([sp.hstack([sp.eye(nx) - sp.kron(sp.eye(N, k=-1), A), -sp.kron(sp.eye(N), Z(B)), Z((nx, 1))]),
                      sp.hstack([Z((len(held), nx)), diff[held], Z((len(held), 1))])], format="csc")
    b_eq = np.concatenate([A @ e0, np.zeros(nx - n + len(held))])
    dx = sp.kron(sp.eye(N), Z(d[None])).tocsr()[np.asarray(tip_points) - 1]
    ones = Z(np.ones((nt, 1)))
    G = sp.vstack([sp.hstack([Z((N, nx)), diff, Z((N, 1))]),  # u_k − u_{k−1}
                   sp.hstack([dx, Z((nt, N)), -ones]),  # δ_k − s ≤ δ_max
                   sp.hstack([-dx, Z((nt, N)), -ones])], format="csc")  # −δ_k − s ≤ δ_max
    h_l = np.concatenate([np.full(N, -rate_step), np.full(2 * nt, -np.inf)])
    h_u = np.concatenate([np.full(N, rate_step), np.full(2 * nt, dmax)])
    h_l[0] += u_prev
    h_u[0] += u_prev
    x_l = np.concatenate([np.full(nx, -np.inf), np.full(N, -torque_max), [0.0]])
    x_u = np.concatenate([np.full(nx, np.inf), np.full(N, torque_max), [np.inf]])
    return P, c, A_eq, b_eq, G, h_l, h_u, x_l, x_u


@pytest.mark.parametrize("qp_solver, blocks, stride, torque_max, u_prev", [
    ("piqp", None, None, 1.0, -0.5), ("osqp", None, None, 1.0, -0.5),
    # blocked (8 moves): from rest the rate bound binds on 4 blocks, the torque bound on one, 3 are free
    ("piqp", (1, 1, 1, 2, 3, 5, 8), 3, 0.95, 0.0),
])
def test_qp_solution_equals_an_independent_sparse_formulation_with_every_bound_active(setup, qp_solver, blocks,
                                                                                       stride, torque_max, u_prev):
    # Independent formulation: the same optimal-control problem written from its definition with the states as
    # unknowns (no condensing, no Φ/Γ), one torque per sample (blocking as equality rows, the rate bound on every
    # sample), the terminal weight from scipy's DARE (not flexctrl.design.lqr), solved by PIQP's sparse interior
    # point (the MPC's: OSQP's ADMM or PIQP's dense one, on the condensed QP).  A strictly convex QP has one
    # minimiser: both must give it.
    import scipy.linalg as la

    piqp = pytest.importorskip("piqp")
    from flexctrl.design import lqr_weights

    _, spec, fe, modes = setup
    rate, dmax, rho = 200.0, 5e-3, 100.0
    m = _mpc(setup, torque_max=torque_max, torque_rate_max=rate, tip_deflection_max=dmax, slack_weight=rho,
             qp_solver=qp_solver, move_blocks=blocks, tip_stride=stride)
    P = m.plant
    e0 = np.zeros(P.nstates)
    e0[P.state_labels.index("rigid_angle")] = -0.02  # rad from the target
    e0[P.state_labels.index("rigid_rate")] = -0.2  # rad/s, moving away from it
    z, status = m.solve(e0, u_prev)  # u_prev: N m applied last; the rate bound binds on the way up
    assert status == "solved"

    A, B = np.asarray(P.A), np.asarray(P.B)
    Q, R = lqr_weights(fe, 4, modes=modes, **spec.weights)
    S = la.solve_discrete_are(A, B, Q, R)
    d = np.asarray(P.C)[P.output_labels.index("tip_deflection")]
    lengths = list(blocks or ()) + [N - sum(blocks or ())] if blocks else [1] * N  # MATLAB's: a last block fills N
    starts = np.cumsum([0, *lengths[:-1]])
    tip_points = np.arange(1, N + 1) if stride is None else sorted({*range(stride, N + 1, stride), N})
    solver = piqp.SparseSolver()
    solver.settings.eps_abs, solver.settings.eps_rel = 1e-11, 1e-12
    solver.setup(*_sparse_qp(A, B, Q, R, S, d, e0, u_prev, N, torque_max, rate * P.dt, dmax, rho, starts,
                             tip_points))
    assert solver.solve() == piqp.PIQP_SOLVED
    w = solver.result.x
    u, s = w[N * P.nstates:-1], w[-1]
    # the bounds the comparison is about are active at the independent solution
    step = np.diff(np.concatenate([[u_prev], u]))
    assert np.sum(np.abs(u) > torque_max - 1e-7) >= 1  # torque bound binding
    assert np.sum(np.abs(step) > rate * P.dt - 1e-7) >= 1  # rate bound binding
    assert s > 1e-6  # soft deflection bound active (the slack pays)
    free = (np.abs(u) < torque_max - 1e-4) & (np.abs(step) < rate * P.dt - 1e-4)
    assert np.sum(free[starts]) >= 3  # and free moves
    assert len(m.blocks) == len(lengths)
    assert_allclose(np.repeat(z[:len(lengths)], lengths), u, rtol=0, atol=1e-6)  # N m, every sample
    assert_allclose(z[len(lengths):], [s], rtol=0, atol=1e-6)  # m


def test_piqp_without_a_rate_limit_is_quiet_and_agrees_with_osqp(setup, capfd):
    # without a rate limit the rate rows have no bound on either side; PIQP, given them, zeroed them and printed
    # a note to stderr at every setup (2530 lines in one `control --design mpc`).  Oracle: OSQP's ADMM on the same
    # QP (a strictly convex QP has one minimiser), with the torque bound active so that the solvers do run
    e0 = np.zeros(_mpc(setup).plant.nstates)
    solutions = {}
    for solver in ("piqp", "osqp"):
        m = _mpc(setup, qp_solver=solver, shortcut=False)
        e0[m.plant.state_labels.index("rigid_angle")] = -0.5  # rad from the target: the torque bound binds
        solutions[solver], status = m.solve(e0, 0.0)
        assert status == "solved"
        m.reset()
    assert np.abs(solutions["piqp"]).max() == pytest.approx(1.0, abs=1e-6)  # N m: at the bound
    assert_allclose(solutions["piqp"], solutions["osqp"], rtol=0, atol=1e-6)  # N m
    assert capfd.readouterr().err == ""


def test_osqp_not_installed_is_one_line_naming_the_extra(setup, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "osqp", None)  # as on an install without the extra
    with pytest.raises(RequestError, match=r'^qp_solver = "osqp": OSQP is not installed; expected pip install '
                                           r'"flexctrl\[mpc\]"'):
        _mpc(setup, qp_solver="osqp")


def test_initial_torque_is_where_the_rate_bound_starts(setup):
    # the first move may leave the torque applied before it by at most τ̇_max T (the definition of the rate bound)
    m = _mpc(setup, torque_rate_max=40.0, initial_torque=-0.3)
    assert m.u_prev == -0.3
    torque = m.step(np.zeros(m.plant.nstates), 0.5)  # the move wants +1 N m at once
    assert m.fallback_samples == 0
    assert_allclose(torque, -0.3 + 40.0 * 1e-3, rtol=0, atol=1e-6)


@pytest.mark.parametrize("qp_solver", ["piqp", "osqp"])
def test_reset_replays_a_run_exactly(setup, qp_solver):
    # exact replay: after reset() the same readings give the same torques bit for bit (no solver state carried over)
    m = _mpc(setup, torque_rate_max=40.0, settings={}, qp_solver=qp_solver)
    A, B = np.asarray(m.plant.A), np.asarray(m.plant.B)[:, 0]

    def run():
        m.reset()
        x, torques = np.zeros(m.plant.nstates), []
        for _ in range(40):
            torques.append(m.step(x, 0.5))
            x = A @ x + B * torques[-1]
        return np.array(torques)

    first = run()
    assert_allclose(run(), first, rtol=0, atol=0)


@pytest.mark.parametrize("qp_solver", ["piqp", "osqp"])
def test_a_non_finite_reading_holds_the_last_torque_and_is_counted(setup, qp_solver):
    # no QP can be built from a NaN state: the drive must not be sent NaN; the sample is counted, the loop goes on
    m = _mpc(setup, torque_rate_max=40.0, settings={}, qp_solver=qp_solver)
    x = np.zeros(m.plant.nstates)
    first = m.step(x, 0.5)
    x[1] = np.nan
    assert m.step(x, 0.5) == first
    assert m.fallback_samples == 1


def test_mpc_settles_20_percent_faster_than_the_clipped_lqr_with_the_same_weights(setup):
    # Issue 22's headline: the 0.5 rad move on the bundled arm (32 elements, the declared 0.1 % damping), the
    # drive's |tau| <= 1 N m and |dtau/dt| <= 200 N m/s at every sample, the soft tip bound active; the MPC must
    # settle >= 20 % sooner than the LQR with the same weights clipped at 1 N m, run here on the same arm, with
    # less residual vibration, and its unconstrained law must not be judged unstable. Both read the exact state.
    # The weights: the bundled ones with a 10x tip weight. With the bundled ones the target is out of reach for
    # any controller with that cost: the LQR unclipped (6.6 N m peak) settles in 1.52 s against 1.84 s clipped,
    # 17 % (docs/export-notes.md). The MPC: a 2 s horizon (the move's length) in 36 blocks growing from 1 ms.
    import dataclasses

    from flexctrl.design import design_controller
    from flexctrl.workflows import verify_move

    _, spec, fe, modes = setup
    weights = {**spec.weights, "tip_position": 1e3}
    lqr_spec = dataclasses.replace(spec, weights=weights)  # t_end 5 s: the residual over 3.75-5 s, both settled
    judged = fc.assemble(lqr_spec.declared_arm(fe.arm))
    judged_modes = fc.modal_analysis(judged, method="dense")
    rate, dmax, horizon = 200.0, 0.045, 2000
    m = mpc_controller(fe, 6, sample_time=spec.sample_time, horizon=horizon, weights=weights, torque_max=1.0,
                       torque_rate_max=rate, tip_deflection_max=dmax, slack_weight=1e6, modes=modes,
                       move_blocks=growing_move_blocks(horizon), tip_stride=5)
    lqr = design_controller(fe, lqr_spec, modes).controller
    clipped, lqr_move = verify_move(judged, lqr, lqr_spec, judged_modes)
    run, mpc_move = verify_move(judged, m, lqr_spec, judged_modes)

    u = run.u[:-1:round(spec.sample_time / spec.dt)]  # the torque held over each sample
    assert np.abs(u).max() <= 1.0 + 1e-9
    assert np.abs(np.diff(np.concatenate([[0.0], u]))).max() <= rate * spec.sample_time * (1 + 1e-9)
    assert m.fallback_samples == 0
    # the tip bound is active: the first plan (from rest) predicts the deflection up to the bound, and would
    # exceed it without the bound
    e0 = -0.5 * np.eye(m.plant.nstates)[m.plant.state_labels.index("rigid_angle")]
    m.reset()
    z, _ = m.solve(e0, 0.0)
    assert np.abs(m.predicted_tip_deflection(e0, z)[1]).max() >= dmax - 1e-6
    free = mpc_controller(fe, 6, sample_time=spec.sample_time, horizon=horizon, weights=weights, torque_max=1.0,
                          torque_rate_max=rate, modes=modes, move_blocks=growing_move_blocks(horizon))
    zf, _ = free.solve(e0, 0.0)
    assert np.abs(free.predicted_tip_deflection(e0, zf)[1]).max() > 1.1 * dmax
    assert mpc_move.peak_tip_deflection_m < lqr_move.peak_tip_deflection_m

    assert np.isfinite(lqr_move.settling_time_s)
    assert mpc_move.settling_time_s <= 0.8 * lqr_move.settling_time_s
    assert mpc_move.residual_tip_rms_m < lqr_move.residual_tip_rms_m
    verdict = closed_loop_verdict(judged, m.linear_law(), modes=judged_modes)
    assert verdict.stability != "unstable"
    print(f"settling MPC {mpc_move.settling_time_s:.3f} s, clipped LQR {lqr_move.settling_time_s:.3f} s; residual "
          f"{mpc_move.residual_tip_rms_m:.2e} / {lqr_move.residual_tip_rms_m:.2e} m; peak deflection "
          f"{mpc_move.peak_tip_deflection_m:.4f} / {lqr_move.peak_tip_deflection_m:.4f} m; {verdict.stability}")


def test_the_unconstrained_shortcut_gives_the_solvers_solution(setup):
    # a convex QP whose unconstrained minimiser meets every bound has that minimiser as its solution: with and
    # without the shortcut the same states must give the same moves (1e-6 N m: PIQP's tolerance), and the
    # shortcut must be taken on some states and refused on the others (a bound it would break, the tip's included)
    rng = np.random.default_rng(3)
    kw = dict(torque_rate_max=200.0, tip_deflection_max=2e-3, slack_weight=1e6, move_blocks=(1, 1, 2, 4))
    fast, slow = _mpc(setup, **kw), _mpc(setup, shortcut=False, **kw)
    taken = {"unconstrained": 0, "solved": 0}
    for scale in np.geomspace(1e-5, 3e-2, 24):
        e0 = scale * rng.standard_normal(fast.plant.nstates)
        z1, s1 = fast.solve(e0, 0.0)
        z2, s2 = slow.solve(e0, 0.0)
        assert s2 == "solved"
        taken[s1] += 1
        assert_allclose(z1[:-1], z2[:-1], rtol=0, atol=1e-6)
    assert taken["unconstrained"] >= 3 and taken["solved"] >= 3, taken


@pytest.mark.parametrize("blocks, match", [
    ((20, 40), r"\[control.lqg\] move_blocks: they sum to 60 samples: expected at most horizon = 50"),
    ((1, 0.5), r"\[control.lqg\] move_blocks = 0.5: expected whole numbers of samples >= 1 and <= horizon = 50"),
    ("1,2", r"\[control.lqg\] move_blocks = '1,2': expected a list of whole numbers of samples >= 1"),
])
def test_a_spec_with_bad_move_blocks_is_refused(blocks, match):
    with pytest.raises(fc.ModelFileError, match=match):
        fc.ControlSpec(name="lqg", design="mpc", move_blocks=blocks)


def test_move_blocks_from_the_command_line(capsys):
    from flexctrl.cli import main

    code = main(["control", str(fc.bundled_model()), "--design", "mpc", "--move-blocks", "1,x"])
    err = capsys.readouterr().err
    assert code == 2 and "--move-blocks" in err and "expected whole numbers of samples >= 1" in err
    code = main(["control", str(fc.bundled_model()), "--design", "mpc", "--horizon", "10", "--move-blocks", "4,8"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "move_blocks: they sum to 12 samples" in err, err
