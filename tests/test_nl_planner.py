"""Plans optimised on the nonlinear arm (issue 20, items 1 and 3): the planning model's equations, the
transcription against an exact replay, and the headline slew on the 32-element referee."""

import json

import numpy as np
import pytest
from numpy.testing import assert_allclose

import flexctrl as fc
from flexctrl.cli import main
from flexctrl.errors import RequestError
from flexctrl.metrics import residual_after
from flexctrl.nl_model import equations_of_motion
from flexctrl.nl_planner import NonlinearPlan, planning_model, reduction_error, replay_planning_model
from flexctrl.nonlinear import simulate_nonlinear
from flexctrl.planner import plan_move
from flexctrl.workflows import residual_limited_times
from conftest import MODELS

PAPER = str(MODELS / "bazezew_pinpin.toml")
#: The headline move: 3 rad in 1.2 s under |τ| <= 20 N m (issue 20's), no hub inertia.
ANGLE, TIME, TORQUE = 3.0, 1.2, 20.0


def _subspace(pm):
    P = np.zeros((pm.nl.n_dof, pm.n_modes + 1))
    P[0, 0], P[1:, 1:] = 1.0, pm.basis
    return P


def test_planning_equations_are_the_full_meshs_on_the_subspace():
    # independent formulations: nl_model's hand-derived M(q), f (numpy, tested against the referee's
    # residual) projected by P = diag(1, Ψ) (Lagrange on q = P ξ) against Lagrange by automatic
    # differentiation of the energies; at a fast, strongly bent state (slopes ~0.3 rad, 4 rad/s)
    arm = fc.load_arm(PAPER, elements=8)
    pm = planning_model(fc.assemble(arm), n_modes=4, elements=8)
    rng = np.random.default_rng(20)
    xi = np.r_[0.7, 0.08 * rng.standard_normal(4)]
    xid = np.r_[4.0, rng.standard_normal(4)]
    M, f = (np.asarray(a, dtype=float) for a in pm.terms(xi, xid, 7.0))
    P = _subspace(pm)
    M_full, f_full = equations_of_motion(pm.nl, P @ xi, P @ xid, 7.0)
    assert np.abs(pm.basis @ xi[1:]).max() > 0.05  # really bent
    assert_allclose(M, P.T @ M_full @ P, rtol=1e-12, atol=1e-13 * np.abs(M_full).max())
    assert_allclose(f.ravel(), P.T @ f_full, rtol=1e-11, atol=1e-12 * np.abs(P.T @ f_full).max())


def test_planning_model_at_rest_has_the_linear_frequencies():
    # linearised about rest the exact kinematics are the linear FE model, and the modes span an invariant
    # subspace: the k frequencies are the linear model's (modal_analysis) to round-off
    pm = planning_model(fc.assemble(fc.load_arm(PAPER, elements=8)), n_modes=3, elements=8)
    x = np.zeros(pm.n_states)
    eps = 1e-7
    n = pm.n_modes + 1
    A = np.column_stack([(np.asarray(pm.dynamics(x + eps * e, 0.0)) - np.asarray(pm.dynamics(x - eps * e, 0.0))).ravel()
                         / (2 * eps) for e in np.eye(pm.n_states)])
    lam = np.sort(np.abs(np.linalg.eigvals(A[n:, :n])))
    assert_allclose(np.sqrt(lam[1:]), pm.omega, rtol=1e-6)  # central differences: ~1e-9 of ω²
    assert lam[0] < 1e-6 * lam[1]  # and the rigid mode


@pytest.fixture(scope="module")
def referee_arm():
    return fc.assemble(fc.load_arm(PAPER, elements=32))


@pytest.fixture(scope="module")
def headline(referee_arm):
    fe = referee_arm
    plan = plan_move(fe, ANGLE, final_time=TIME, torque_max=TORQUE, n_modes=4, intervals=120, model="nonlinear")
    # the referee at dt = 2e-4 (its default is 1e-4): on the linear plan's replay the residual differs by
    # 2e-7 m between the two (measured), 1e-5 of the numbers compared here
    runs = {name: simulate_nonlinear(fe, p.profile(), TIME + 1.0, 2e-4, outputs=["tip_position", "hub_angle"],
                                     linearity=False)
            for name, p in (("plan", plan), ("linear_plan", plan.linear_plan))}
    residual = {name: residual_after(r.t, r.y, fe.arm.length * ANGLE, TIME) for name, r in runs.items()}
    return fe, plan, runs, residual


def test_nonlinear_plan_is_rest_to_rest_on_the_referee_where_the_linear_plan_is_not(headline):
    fe, plan, runs, residual = headline
    assert isinstance(plan, NonlinearPlan) and plan.status == "optimal"
    assert np.abs(plan.torque).max() <= TORQUE
    assert np.abs(plan.torque).max() > 0.4 * TORQUE  # a fast move: the limits matter
    lin, nl = residual["linear_plan"]["residual_tip_rms_m"], residual["plan"]["residual_tip_rms_m"]
    # measured: linear plan 13.4 mm RMS over the second after the move, nonlinear plan 0.34 mm (39x)
    assert lin > 5e-3  # the linear plan is measurably not rest-to-rest on the referee
    assert nl <= 1e-3  # the 1 mm
    assert nl <= lin / 20
    assert_allclose(residual["plan"]["final_hub_angle_rad"], ANGLE, atol=2e-3)


def test_planned_motion_is_an_exact_replay_of_its_torque(headline):
    # the transcription's check: the planned states at the nodes against the planning model driven by the
    # planned torque and integrated by an adaptive 8th-order method (rtol 1e-7), independently of the
    # Hermite–Simpson constraints.  Hermite–Simpson's error at h = 10 ms (measured): 1.4e-4 of the slew in
    # φ, 4e-4 of its extent in the first mode; its top modes (ω h = 2.3, 4) are off by more and are not
    # compared (their share of the tip motion is the next check's)
    fe, plan, runs, _ = headline
    replay = replay_planning_model(plan.model, plan, rtol=1e-7)
    scale = np.abs(replay).max(axis=1)
    assert_allclose(plan.states[0], replay[0], atol=5e-4 * scale[0])
    assert_allclose(plan.states[1], replay[1], atol=2e-3 * scale[1])
    L = fe.arm.length
    out = plan.model.outputs(replay)
    flex = np.abs(out["tip_position"] - L * out["hub_angle"]).max()
    assert_allclose(plan.outputs["tip_position"], out["tip_position"], atol=5e-3 * flex)
    # and the planning model against the 32-element referee on the same torque (the reduction's error)
    error = reduction_error(plan, runs["plan"])
    assert error["tip_position_max_m"] <= 0.01 * error["elastic_tip_peak_m"]


def test_nonlinear_model_refuses_what_it_does_not_offer():
    fe = fc.assemble(fc.load_arm(PAPER))
    with pytest.raises(RequestError, match="model = 'quadratic'"):
        plan_move(fe, 1.0, final_time=1.0, model="quadratic")
    with pytest.raises(RequestError, match="final_time = None without a 'time' objective"):
        plan_move(fe, 1.0, final_time=None, model="nonlinear")
    with pytest.raises(RequestError, match="variants"):
        plan_move(fe, 1.0, final_time=1.0, variants=[fe], model="nonlinear")
    # the rigid bound, before any solve (3 rad at 20 N m needs 0.735 s: 2 sqrt(θ I_O / τ), I_O = 0.9 kg m²)
    with pytest.raises(RequestError, match="needs 0.7348 s even for a rigid arm"):
        plan_move(fe, 3.0, final_time=0.7, torque_max=20.0, model="nonlinear")
    # intervals too long for the first mode (34.3 rad/s: 40 intervals of 2 s span 1.7 rad each)
    with pytest.raises(RequestError, match=r"intervals = 40: each spans 1.7\d* rad .* intervals >= 69"):
        plan_move(fe, 1.0, final_time=2.0, torque_max=2.0, intervals=40, model="nonlinear")


def test_cli_plan_model_nonlinear_replays_every_move_on_the_referee(capsys):
    code = main(["plan", PAPER, "--angle", "0.3", "--time", "0.6", "--torque-max", "5", "--intervals", "60",
                 "--n-modes", "2", "--model", "nonlinear", "--json"])
    out, _ = capsys.readouterr()
    assert code == 0
    data = json.loads(out)
    assert data["model"] == "nonlinear" and data["status"] == "optimal"
    assert list(data["replay"]) == ["plan", "linear_plan", "bangbang", "zv", "zvd", "plan_tvlqg"]
    for name, m in data["replay"].items():
        for key in ("residual_tip_rms_m", "residual_tip_peak_m", "final_hub_angle_rad", "move_time_s"):
            assert key in m, (name, key)
        assert name == "plan_tvlqg" or m["linearity"]["referee_valid"]
    # the TV-LQG's replay is its own run (an unknown 0.1 kg, encoder noise): the referee followed it
    assert data["replay"]["plan_tvlqg"]["diverged"] is False
    assert data["replay"]["plan_tvlqg"]["residual_tip_rms_m"] != data["replay"]["plan"]["residual_tip_rms_m"]
    assert data["replay"]["plan"]["move_time_s"] == data["replay"]["bangbang"]["move_time_s"] == 0.6
    rms = {name: m["residual_tip_rms_m"] for name, m in data["replay"].items()}
    # each entry is its own run: the plans far calmer than the rigid bang-bang of the same time (measured
    # 0.17 mm and ~0.2 mm against 15 mm), and the two plans different torques
    assert max(rms["plan"], rms["linear_plan"]) < rms["bangbang"] / 10
    assert rms["plan"] != rms["linear_plan"]
    assert data["reduction_error"]["tip_position_max_m"] < 0.05 * data["reduction_error"]["elastic_tip_peak_m"]


def test_cli_plan_model_refusals(capsys):
    assert main(["plan", PAPER, "--angle", "0.5", "--time", "1", "--verify-damping", "1e-3",
                 "--model", "nonlinear"]) == 2
    assert "--verify-damping: not offered with --model nonlinear" in capsys.readouterr().err
    assert main(["plan", PAPER, "--angle", "0.5", "--time", "1", "--model", "quadratic"]) == 2
    assert "invalid choice: 'quadratic'" in capsys.readouterr().err
    # the linear plan's work budget holds here too, before CasADi is asked
    assert main(["plan", PAPER, "--angle", "0.5", "--time", "1", "--model", "nonlinear", "--intervals", "100000"]) == 2
    assert capsys.readouterr().err.startswith("flexctrl: error: --intervals 100000: the limit is 5000 intervals")


def test_minimum_time_is_above_the_rigid_bound_and_not_above_the_linear_plans():
    # a rigid arm's shortest rest-to-rest time within |τ| <= 2 N m and |τ̇| <= 20 N m/s is the S-curve's
    # T = a + sqrt(a² + 4 θ I_O / τ_max), a = τ_max / τ̇_max (closed form; I_O = ρ A L³ / 3 = 0.9 kg m²):
    # no arm, however it bends, beats it (its angular momentum is ∫ τ dt)
    fe = fc.assemble(fc.load_arm(PAPER))
    a = 2.0 / 20.0
    rigid = a + np.sqrt(a * a + 4 * 0.5 * 0.9 / 2.0)
    plan = plan_move(fe, 0.5, final_time=None, objective="time", torque_max=2.0, torque_rate_max=20.0,
                     intervals=50, n_modes=1, model="nonlinear")
    assert plan.status == "optimal"
    assert rigid * 0.999 <= plan.final_time_s <= plan.linear_plan.final_time_s * (1 + 1e-6)
    assert plan.final_time_s < 1.1 * rigid  # and near it (measured: 1.0600 s against 1.0539 s; linear 1.0606 s)
    assert np.abs(np.diff(plan.torque)).max() <= 20.0 * plan.final_time_s / 50 * (1 + 1e-6)


def test_minimum_time_at_the_same_residual_limit_nonlinear_no_longer_than_linear_above_rigid(referee_arm):
    # issue 20's minimum-time check: both plans replayed on the 32-element referee and held to the issue's limit
    # (1 mm RMS of the tip over the second after the move).  The move is half the headline's angle and torques
    # (1.5 rad, 10 N m, 100 N m/s: the same rigid times) with a small planning model (2 modes, 60 intervals), so
    # that the whole check takes 14 s (24 s with the box busy; the plan is most of it); the 3 rad one is in
    # bench/bench_nl_planner.py --residual-limit.  The bounds are closed forms (I_O = ρ A L³ / 3 = 0.9 kg m²):
    # bang-bang 2 sqrt(θ I_O / τ_max) and the S-curve a + sqrt(a² + 4 θ I_O / τ_max), a = τ_max / τ̇_max.
    angle, torque, rate, limit = 1.5, 10.0, 100.0, 1e-3
    found = residual_limited_times(referee_arm, angle, torque_max=torque, torque_rate_max=rate, residual_limit=limit,
                                   n_modes=2, intervals=60, step=0.25, tolerance=0.05, dt=2e-4)
    a = torque / rate
    assert_allclose(found.rigid_bangbang_s, 2 * np.sqrt(angle * 0.9 / torque), rtol=1e-12)
    assert_allclose(found.rigid_scurve_s, a + np.sqrt(a * a + 4 * angle * 0.9 / torque), rtol=1e-12)
    T_nl, T_lin = found.nonlinear_time_s, found.linear_time_s
    # measured: T_nl 0.8584 s (0.76 mm), T_lin in (1.310, 1.342] s (0.96 mm at 1.342 s; 1.2 mm at 1.310 s)
    assert found.nonlinear_plan.status == "optimal" and len(found.nonlinear_scan) == 1  # the minimum-time plan
    # the rigid bound holds for any arm (its angular momentum is ∫ τ dt); IPOPT may sit 1e-3 under it
    assert found.rigid_bangbang_s < found.rigid_scurve_s * 0.999 <= T_nl
    assert T_nl <= T_lin
    # the search's own account: every linear time tried below the bracket is over the limit, the bracket
    # is the bisection's tolerance wide, and both residuals are under the limit
    low, high = found.linear_bracket_s
    assert high == T_lin and 0 < high - low <= 0.05 * (1 + 1e-9)
    assert all(r > limit for T, r, _ in found.linear_scan if T <= low * (1 + 1e-12))
    assert found.nonlinear_residual_m <= limit and found.linear_residual_m <= limit
    for plan in (found.nonlinear_plan, found.linear_plan):  # the same limits (piecewise-linear torques)
        assert np.abs(plan.torque).max() <= torque
        assert np.abs(np.diff(plan.torque) / np.diff(plan.t)).max() <= rate * (1 + 1e-6)
    # and the two judged plans replayed again at the referee's default step (1e-4 s against the search's
    # 2e-4 s): the residuals agree to 5 % (the step's share, measured 2e-7 m on the 1.2 s plan) and stay under
    for plan, judged in ((found.nonlinear_plan, found.nonlinear_residual_m),
                         (found.linear_plan, found.linear_residual_m)):
        T = plan.final_time_s
        run = simulate_nonlinear(referee_arm, plan.profile(), T + 1.0, 1e-4, outputs=["tip_position", "hub_angle"],
                                 linearity=False)
        rms = residual_after(run.t, run.y, referee_arm.arm.length * angle, T)["residual_tip_rms_m"]
        assert_allclose(rms, judged, rtol=0.05)
        assert rms <= limit


def test_minimum_time_plan_over_the_limit_gives_way_to_the_first_fixed_time_plan_within_it(referee_arm):
    # when the nonlinear minimum-time plan misses the limit (here one assumed mode on 0.5 rad under 2 N m and
    # 20 N m/s: 0.27 mm after 1.0601 s, measured, against a 0.2 mm limit), the search goes on with fixed-time
    # nonlinear plans from its time, a grid of `step`: the first judged within the limit is T_nl, and the
    # linear plans (rigid + 8 modes, on the same grid from the S-curve bound) are held to the same limit.
    # 5 s (11 s busy).  Measured: T_nl 1.3101 s (0.12 mm), T_lin 1.3039 s (0.047 mm): at this slow a move the
    # linear plan of more modes is as good, and the two agree to the grid's step.
    step, limit = 0.25, 2e-4
    found = residual_limited_times(referee_arm, 0.5, torque_max=2.0, torque_rate_max=20.0, residual_limit=limit,
                                   n_modes=1, intervals=50, step=step, tolerance=step, dt=2e-4)
    (T_min, r_min, status), *rest = found.nonlinear_scan
    assert status == "optimal" and r_min > limit  # the premise: the minimum-time plan misses the limit
    assert all(r > limit for _, r, _ in rest[:-1]) and rest[-1][1] <= limit
    assert_allclose(found.nonlinear_time_s, T_min + len(rest) * step, rtol=1e-12)  # tolerance = step: no bisection
    assert found.nonlinear_plan.final_time_s == found.nonlinear_time_s and found.nonlinear_plan.status == "optimal"
    assert found.nonlinear_residual_m == rest[-1][1]
    # the kept plan replayed again at the referee's default step (1e-4 s against 2e-4 s): within 5 %, under the limit
    plan = found.nonlinear_plan
    run = simulate_nonlinear(referee_arm, plan.profile(), plan.final_time_s + 1.0, 1e-4,
                             outputs=["tip_position", "hub_angle"], linearity=False)
    rms = residual_after(run.t, run.y, referee_arm.arm.length * 0.5, plan.final_time_s)["residual_tip_rms_m"]
    assert_allclose(rms, found.nonlinear_residual_m, rtol=0.05)
    assert rms <= limit
    assert found.rigid_scurve_s < found.nonlinear_time_s <= found.linear_time_s + step


def test_residual_limited_times_refuses_a_bad_search_before_any_plan():
    fe = fc.assemble(fc.load_arm(PAPER))
    with pytest.raises(RequestError, match="residual_limit"):
        residual_limited_times(fe, 3.0, torque_max=20.0, residual_limit=0.0)
    with pytest.raises(RequestError, match="angle = 0.0: expected a finite, nonzero"):
        residual_limited_times(fe, 0.0, torque_max=20.0)
    with pytest.raises(RequestError, match=r"tolerance = 0.2: expected a bracket width <= step = 0.1"):
        residual_limited_times(fe, 3.0, torque_max=20.0, step=0.1, tolerance=0.2)
    # 3 rad under 20 N m and 200 N m/s: the S-curve needs 0.8416 s, no search below it
    with pytest.raises(RequestError, match=r"t_max = 0.9: expected more than the rigid bound 0.8416 s \+ step 0.1 s"):
        residual_limited_times(fe, 3.0, torque_max=20.0, torque_rate_max=200.0, t_max=0.9)
