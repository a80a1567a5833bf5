"""CasADi planner: rest-to-rest moves against rigid-body bounds, shapers and full-model replays."""

import dataclasses
import json
import math
import re

import casadi
import numpy as np
import pytest
from numpy.testing import assert_allclose

import flexctrl as fc
import flexctrl.planner as planner_module
from flexctrl.cli import main
from flexctrl.metrics import residual_after
from flexctrl.workflows import replay_moves


@pytest.fixture(scope="module")
def paper():
    arm = fc.load_arm(fc.bundled_model())
    fe = fc.assemble(arm)
    return arm, fe, fc.modal_analysis(fe)


def rigid_min_time(theta, I_O, tau):
    # bang-bang of a rigid body: theta = 2 * 1/2 (tau / I_O) (T/2)^2
    return 2 * math.sqrt(theta * I_O / tau)


def test_fixed_time_plan_leaves_the_full_model_at_rest(paper):
    # issue: 0.5 rad in 2.5 s, |tau| <= 0.5 N m, residual at least 100x below the rigid bang-bang
    # of the same duration, replayed by Newmark on the full FE model (measured: ~2000x)
    _, fe, modes = paper
    plan = fc.plan_move(fe, 0.5, final_time=2.5, torque_max=0.5, n_modes=8, modes=modes)
    assert plan.status == "optimal" and plan.solver_status == "QP optimal"
    # the final angle on the full FE model in physical coordinates (Newmark, no modal basis, dt = 1e-5:
    # the top mode's (2136 rad/s) Newmark period error, (omega dt)^2 / 12, leaves it ringing: measured
    # 1.3e-7 rad), not on the plan's own outputs
    full = fc.simulate(fe, plan.profile(), 2.5, 1e-5, method="physical", outputs=["hub_angle"])
    assert_allclose(full.y["hub_angle"][-1], 0.5, rtol=0, atol=1e-6)
    rep = replay_moves(fe, plan, 0.5, modes=modes, n_modes=8)
    assert rep["plan"]["residual_tip_rms_m"] * 100 < rep["bangbang"]["residual_tip_rms_m"]
    assert abs(rep["plan"]["final_hub_angle_rad"] - 0.5) < 1e-4
    # the shapers cancel the first mode only: between the two
    assert rep["plan"]["residual_tip_rms_m"] < rep["zvd"]["residual_tip_rms_m"] < rep["bangbang"]["residual_tip_rms_m"]


def test_plan_is_exact_for_the_plant_it_was_made_on(paper):
    # the exact-ZOH replay of the plan on a model with the same modes ends at rest to round-off
    _, fe, modes = paper
    plan = fc.plan_move(fe, 0.5, final_time=2.5, torque_max=0.5, n_modes=8, modes=modes)
    r = fc.simulate(fe, plan.profile(), 4.0, 1e-4, modes=modes, scheme="exact")
    after = r.t >= 2.5
    assert np.abs(r.y["tip_deflection"][after]).max() < 1e-10
    assert_allclose(r.y["hub_angle"][after], 0.5, rtol=1e-10)


def test_minimum_time_respects_the_rigid_bound_and_shrinks_with_torque(paper):
    _, fe, modes = paper
    times = []
    for tau in (0.5, 1.0):
        plan = fc.plan_move(fe, 0.5, final_time=None, objective={"time": 1.0, "energy": 1e-3}, torque_max=tau,
                            n_modes=4, modes=modes)
        assert plan.status == "optimal"  # its torque bound: test_torque_bound_holds_on_a_torque_that_reproduces_the_plan
        bound = rigid_min_time(0.5, fe.hub_axis_inertia, tau)
        assert bound * (1 - 1e-3) <= plan.final_time_s <= 1.15 * bound
        times.append(plan.final_time_s)
    assert times[1] < times[0]


def _no_ipopt(*args, **kwargs):
    raise AssertionError("the request reached IPOPT")


@pytest.mark.parametrize("final_time, bound", [(1.0, "1.897"), (1.896, "1.897")])
def test_impossible_move_is_refused_before_any_solve(paper, monkeypatch, final_time, bound):
    # a rigid arm's bang-bang, 2 sqrt(theta I_O / tau) = 2 sqrt(0.5 * 0.9 / 0.5) = 1.897 s, is a lower
    # bound whatever the flexible modes do (the rigid mode is a double integrator with I_O)
    _, fe, modes = paper
    assert_allclose(rigid_min_time(0.5, fe.hub_axis_inertia, 0.5), 1.8974, rtol=1e-4)
    monkeypatch.setattr(casadi, "Opti", _no_ipopt)
    with pytest.raises(fc.RequestError, match=rf"^angle 0\.5 rad with torque_max 0\.5 N m needs {bound} s even for "
                       rf"a rigid arm .* longer than final_time = {final_time:g} s"):
        fc.plan_move(fe, 0.5, final_time=final_time, torque_max=0.5, n_modes=4, modes=modes, solver="ipopt")


def _rigid_lp_feasible(angle, inertia, tau, rate, T, n=2000):
    """Whether a piecewise-linear torque (n intervals, zero at both ends, |tau| and |d tau/dt| bounded)
    moves a rigid body by ``angle`` from rest to rest in ``T`` -- an LP (scipy's HiGHS), independent of
    the planner's closed form."""
    from scipy.optimize import linprog

    h = T / n
    t = np.linspace(0.0, T, n + 1)[1:-1]  # the inner nodes, the unknowns
    # rest: the impulse h sum(tau) = 0; the angle (1/I) int (T - t) tau dt, exact for hat functions
    A_eq = np.vstack([np.full(n - 1, h), h * (T - t) / inertia])
    diff = np.diff(np.eye(n + 1)[:, 1:-1], axis=0)  # tau_{k+1} - tau_k, k = 0 .. n-1
    res = linprog(np.zeros(n - 1), A_ub=np.vstack([diff, -diff]), b_ub=np.full(2 * n, rate * h),
                  A_eq=A_eq, b_eq=[0.0, angle], bounds=(-tau, tau), method="highs")
    return res.status == 0


def test_torque_rate_limited_rigid_bound_is_the_lp_optimum_and_refused_below(paper, monkeypatch):
    # the S-curve's closed form (a = tau / rate = 0.25 s, T = a + sqrt(a^2 + 4 theta I_O / tau) = 2.164 s)
    # against the rigid LP: infeasible 0.5 % below it, feasible 0.5 % above (2000 intervals)
    _, fe, modes = paper
    T = fc.planner.rate_limited_move_time(0.5, fe.hub_axis_inertia, 0.5, 2.0)
    assert_allclose(T, 0.25 + math.sqrt(0.25**2 + 4 * 0.5 * 0.9 / 0.5), rtol=1e-12)
    assert not _rigid_lp_feasible(0.5, fe.hub_axis_inertia, 0.5, 2.0, 0.995 * T)
    assert _rigid_lp_feasible(0.5, fe.hub_axis_inertia, 0.5, 2.0, 1.005 * T)
    # the triangle (the torque never reaches its bound): 4 (theta I_O / (2 rate))^(1/3) = 3.065 s at rate 0.5
    T_tri = fc.planner.rate_limited_move_time(0.5, fe.hub_axis_inertia, 0.5, 0.5)
    assert not _rigid_lp_feasible(0.5, fe.hub_axis_inertia, 0.5, 0.5, 0.995 * T_tri)
    assert _rigid_lp_feasible(0.5, fe.hub_axis_inertia, 0.5, 0.5, 1.005 * T_tri)
    monkeypatch.setattr(casadi, "Opti", _no_ipopt)
    with pytest.raises(fc.RequestError, match=r"torque_rate_max 2 N m/s needs 2\.164 s even for a rigid arm"):
        fc.plan_move(fe, 0.5, final_time=0.995 * T, torque_max=0.5, torque_rate_max=2.0, n_modes=4, modes=modes)


def test_minimum_time_to_an_absurd_angle_is_refused_before_any_solve(paper, monkeypatch):
    # 1e6 rad at 0.5 N m: the rigid bang-bang alone takes 2 sqrt(1e6 * 0.9 / 0.5) = 2683 s, 13.4 s per interval
    # against a first flexible period of 2 pi / 34.28 = 0.183 s (measured before this check: 184 s of IPOPT)
    _, fe, modes = paper
    monkeypatch.setattr(casadi, "Opti", _no_ipopt)
    with pytest.raises(fc.RequestError, match=r"^angle = 1e\+06 rad: .* at least 2683 s .* first flexible period "
                                              r"\(0\.183 s\)"):
        fc.plan_move(fe, 1e6, final_time=None, objective="time", n_modes=4, modes=modes)
    # 50 rad: 19 s, 0.095 s intervals, more than half of 0.183 s; 400 intervals would resolve it
    with pytest.raises(fc.RequestError, match=r"use intervals >= 208, "):
        fc.plan_move(fe, 50.0, final_time=None, objective="time", n_modes=4, modes=modes)


@pytest.mark.parametrize("kind", ["zv", "zvd"])
@pytest.mark.parametrize("zeta", [0.0, 0.05])
def test_shapers_cancel_a_single_mode(kind, zeta):
    # closed form: a unit impulse train with ZV / ZVD amplitudes leaves a damped oscillator at rest
    # (Singer & Seering 1990): sum_i A_i exp(zeta w t_i) exp(i w_d t_i) = 0
    w = 20.0
    times, amps = fc.shaper_impulses(w, zeta, kind)
    wd = w * math.sqrt(1 - zeta**2)
    residual = np.sum(amps * np.exp(zeta * w * times) * np.exp(1j * wd * times))
    assert abs(residual) < 1e-12 and math.isclose(amps.sum(), 1.0)
    if kind == "zvd":  # and its derivative with respect to w (robustness)
        assert abs(np.sum(amps * times * np.exp(zeta * w * times) * np.exp(1j * wd * times))) < 1e-12


@pytest.mark.parametrize("zeta", [0.0, 0.03])
@pytest.mark.parametrize("kind", ["zv", "zvd"])
def test_shaped_bang_bang_leaves_one_mode_at_rest(paper, kind, zeta):
    # closed form for one mode x'' + 2 zeta w x' + w^2 x = u: after the last step, the free
    # oscillation left by steps du_j at t_j has complex amplitude ~ sum_j du_j exp(s t_j),
    # s = zeta w + i w_d -- zero for a shaped command, not for the plain bang-bang
    _, fe, modes = paper
    w = modes.flexible_omega[0]
    s_ = zeta * w + 1j * w * math.sqrt(1 - zeta**2)
    bang = fc.bangbang_plan(fe, 0.5, final_time=2.0)
    shaped = fc.input_shaped_plan(bang, w, zeta, kind)

    def residual(times, values):
        du = np.diff(np.concatenate([[0.0], values, [0.0]]))
        return abs(np.sum(du * np.exp(s_ * np.asarray(times))))

    plain = residual([0.0, 1.0, 2.0], [bang.amplitude, -bang.amplitude])
    assert residual(shaped.times, shaped.values) < 1e-10 * plain
    # the shaper keeps the move: same impulse-weighted travel, longer by its own length
    assert_allclose(shaped.integral(10.0), 0.0, atol=1e-12)
    half = math.pi / (w * math.sqrt(1 - zeta**2))
    assert_allclose(shaped.duration, 2.0 + (half if kind == "zv" else 2 * half), rtol=1e-12)


def test_robust_plan_tolerates_payload_where_the_nominal_does_not(paper):
    arm, fe, modes = paper
    variants = [fc.assemble(dataclasses.replace(arm, tip_mass=m)) for m in (0.02, 0.04)]
    nominal = fc.plan_move(fe, 0.5, final_time=2.0, torque_max=0.6, n_modes=2, modes=modes)
    robust = fc.plan_move(fe, 0.5, final_time=2.0, torque_max=0.6, n_modes=2, modes=modes, variants=variants,
                          objective={"energy": 1e-6, "vibration": 1.0})
    assert nominal.status == robust.status == "optimal"

    def worst_vibration(plan):
        worst = 0.0
        for v in variants:
            r = fc.simulate(v, plan.profile(), 3.5, 1e-4, scheme="exact", outputs=["tip_deflection"])
            worst = max(worst, np.abs(r.y["tip_deflection"][r.t >= 2.0]).max())
        return worst

    assert worst_vibration(robust) < 0.5 * worst_vibration(nominal)


def test_torque_rate_bound_is_respected(paper):
    _, fe, modes = paper
    plan = fc.plan_move(fe, 0.5, final_time=2.5, torque_max=0.5, torque_rate_max=2.0, n_modes=4, modes=modes)
    h = plan.t[1] - plan.t[0]
    steps = np.abs(np.diff(np.concatenate([[0.0], plan.torque, [0.0]])))
    assert plan.status == "optimal" and steps.max() <= 2.0 * h * (1 + 1e-6)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(torque_max=0.0), r"torque_max = 0\.0: expected a torque bound > 0"),
        (dict(final_time=-1.0), r"final_time = -1\.0: expected a duration > 0"),
        (dict(intervals=1), r"intervals = 1: expected an integer >= 2"),
        (dict(objective="comfort"), r"objective 'comfort': expected 'energy', 'vibration' or 'time'"),
        (dict(final_time=None), r"final_time = None \(free\) needs a 'time' term"),
        (dict(n_modes=99), r"n_modes = 99: expected an integer from 0 to 8"),
        (dict(angle=float("nan")), r"^angle = nan: expected a finite target angle \[rad\]$"),
        (dict(angle=float("inf")), r"^angle = inf: expected a finite target angle"),
        (dict(angle="0.5"), r"^angle = '0\.5': expected a finite target angle"),
        (dict(angle=True), r"^angle = True: expected a finite target angle"),
        (dict(angle=np.array(0.5)), r"^angle = array\(0\.5\): expected a finite target angle"),
        (dict(final_time=float("nan")), r"^final_time = nan: expected a duration > 0 \[s\]$"),
        (dict(final_time="2.5"), r"^final_time = '2\.5': expected a duration > 0"),
        (dict(final_time=True), r"^final_time = True: expected a duration > 0"),
        (dict(final_time=np.array(2.5)), r"^final_time = array\(2\.5\): expected a duration > 0"),
        (dict(torque_max=float("inf")), r"^torque_max = inf: expected a torque bound > 0"),
        (dict(torque_rate_max="fast"), r"^torque_rate_max = 'fast': expected a bound > 0"),
        (dict(tip_deflection_max=-1e-3), r"^tip_deflection_max = -0\.001: expected a bound > 0"),
        (dict(intervals=200.0), r"^intervals = 200\.0: expected an integer >= 2"),
        (dict(intervals=True), r"^intervals = True: expected an integer >= 2"),
        (dict(n_modes=4.0), r"^n_modes = 4\.0: expected an integer from 0 to 8"),
        (dict(max_iter=0), r"^max_iter = 0: expected an IPOPT iteration limit >= 1"),
        (dict(objective=3), r"^objective = 3: expected 'energy', 'vibration', 'time' or a mapping"),
        (dict(objective={"energy": float("nan")}), r"^objective weight energy = nan: expected >= 0"),
    ],
)
def test_bad_plan_input(paper, kwargs, message):
    _, fe, modes = paper
    args = dict(final_time=2.5, angle=0.5) | kwargs
    with pytest.raises(fc.RequestError, match=message):
        fc.plan_move(fe, modes=modes, **args)


def test_cli_plan_json(capsys, tmp_path):
    code = main(["plan", str(fc.bundled_model()), "--angle", "0.5", "--time", "2.5", "--out", str(tmp_path), "--json"])
    data = json.loads(capsys.readouterr().out)
    assert code == 0 and data["status"] == "optimal"
    for key in ("final_time_s", "solve_time_s", "iterations", "torque_peak_nm"):
        assert key in data
    assert set(data["replay"]) >= {"plan", "plan_lqr", "bangbang", "zv", "zvd"}
    # the model error the plan_model_error / plan_lqr rows are run with is said, not hidden (workflows.payload_error)
    assert data["model_error"] == {"tip_mass_added_kg": 0.05}
    for entry in data["replay"].values():
        assert set(entry) >= {"residual_tip_rms_m", "residual_tip_peak_m", "final_hub_angle_rad"}
    assert (tmp_path / "plan.csv").is_file() and (tmp_path / "plan_comparison.png").is_file()


def test_cli_plan_below_the_rigid_bound_is_refused(capsys):
    # the user's request cannot be met by physics (rigid bang-bang 1.897 s > 1.0 s): refused, exit 2, no IPOPT run
    code = main(["plan", str(fc.bundled_model()), "--angle", "0.5", "--time", "1.0", "--json"])
    captured = capsys.readouterr()
    assert code == 2 and captured.out == ""
    assert "needs 1.897 s even for a rigid arm" in captured.err


def test_tip_deflection_bound_is_respected_in_the_plan_and_the_replay(paper):
    _, fe, modes = paper
    # unsmoothed: 0.6 of the smoothed plan's own (lower) peak deflection is not reachable
    free = fc.plan_move(fe, 0.5, final_time=2.5, torque_max=0.5, n_modes=8, modes=modes, smoothing=0.0)
    bound = 0.6 * np.abs(free.outputs["tip_deflection"]).max()
    plan = fc.plan_move(fe, 0.5, final_time=2.5, torque_max=0.5, n_modes=8, modes=modes, tip_deflection_max=bound,
                        smoothing=0.0)
    assert plan.status == "optimal"
    assert np.abs(plan.outputs["tip_deflection"]).max() <= bound * (1 + 1e-6)
    # at the nodes and the quarter points, where the bound is imposed, by the independent expm replay on the
    # planning model (8 modes: here the whole 4-element model): the peak there is the bound (it is active)
    # to 1e-4 -- IPOPT relaxes each constraint bound by 1e-8 absolute (bound_relax_factor, |bound| < 1),
    # 1e-5 of this ~1e-3 m bound, with a 10x margin; measured 7.5e-7 above it
    _, _, C, _, _ = fc.plant_matrices(fe, 8, ["tip_deflection"], modes=modes)
    points = _exact_replay(fe, modes, 8, plan, fractions=(0.25, 0.5, 0.75, 1.0))
    peak = np.abs(np.einsum("j,fjk->fk", C.ravel(), points)).max()
    assert_allclose(peak, bound, rtol=1e-4)
    # the bound is imposed at nodes and quarter points; in between, the top mesh modes (2136 rad/s,
    # a 2.9 ms period against 12.5 ms intervals) overshoot it: measured 8 % on the exact replay
    r = fc.simulate(fe, plan.profile(), 3.0, 1e-5, modes=modes, scheme="exact", outputs=["tip_deflection"])
    assert np.abs(r.y["tip_deflection"]).max() <= 1.1 * bound
    assert np.abs(r.y["tip_deflection"]).max() < 0.7 * np.abs(free.outputs["tip_deflection"]).max()


@pytest.mark.parametrize("hold, smoothing", [("zero", 0.0), ("linear", 0.08)])
def test_the_energy_qp_gives_the_nlp_plans_torque(paper, hold, smoothing):
    """Issue 14: the convex QP (active set, closed-form KKT) and IPOPT on the NLP transcription, same torque to 1e-8.

    ``("zero", 0.0)`` is the plan before the QP existed (held torque, pure ∫τ² dt).
    """
    _, fe, modes = paper
    kwargs = dict(final_time=2.5, torque_max=0.5, n_modes=8, modes=modes, hold=hold, smoothing=smoothing)
    qp = fc.plan_move(fe, 0.5, solver="qp", **kwargs)
    nlp = fc.plan_move(fe, 0.5, solver="ipopt", **kwargs)
    assert qp.solver_status == "QP optimal" and nlp.solver_status == "Solve_Succeeded"
    assert_allclose(qp.torque, nlp.torque, rtol=0, atol=1e-8)
    assert_allclose(qp.objective, nlp.objective, rtol=1e-10)


def test_the_energy_qp_with_active_torque_bounds(paper):
    """0.5 rad in 2.0 s needs the bound (rigid bang-bang needs 0.44 N m of 0.5); IPOPT's relaxed bounds (1e-8) limit the match."""
    _, fe, modes = paper
    kwargs = dict(final_time=2.0, torque_max=0.5, n_modes=8, modes=modes)
    qp = fc.plan_move(fe, 0.5, solver="qp", **kwargs)
    nlp = fc.plan_move(fe, 0.5, solver="ipopt", **kwargs)
    assert qp.iterations > 1 and np.abs(qp.torque).max() == 0.5  # the active set moved; the bound holds exactly
    assert_allclose(qp.torque, nlp.torque, rtol=0, atol=1e-6)
    # exact for its own plant: the replay on the planning model ends at rest
    r = fc.simulate(fe, qp.profile(), 3.0, 1e-4, modes=modes, scheme="exact")
    assert np.abs(r.y["tip_deflection"][r.t >= 2.0]).max() < 1e-9


def test_smooth_plan_on_four_modes_survives_truncation_on_the_32_element_arm():
    """Issue 10, item 5: rigid + 4 modes planned, replayed on the 32-element arm: >= 1000x below bang-bang, |tau| <= tau_max."""
    from flexctrl.workflows import replay_runs

    fe = fc.assemble(fc.load_arm(fc.bundled_model(), elements=32))
    modes = fc.modal_analysis(fe)
    plan = fc.plan_move(fe, 0.5, final_time=2.5, torque_max=0.5, n_modes=4, modes=modes)
    runs = replay_runs(fe, plan, 0.5, modes=modes)
    residual = {}
    for name in ("plan", "bangbang"):
        r, end = runs[name]
        residual[name] = np.sqrt(np.mean((r.y["tip_position"][r.t >= end] - 0.5 * fe.arm.length) ** 2))
    assert residual["plan"] * 1000 <= residual["bangbang"]  # measured 2100x (held torque: 40x)
    assert np.abs(runs["plan"][0].u).max() <= 0.5  # every replay sample
    assert plan.torque[0] == plan.torque[-1] == 0.0


@pytest.mark.parametrize("kwargs, message", [
    (dict(hold="cubic"), r"hold = 'cubic': expected 'linear' or 'zero'"),
    (dict(smoothing=-0.1), r"smoothing = -0.1: expected a fraction of the move time >= 0"),
    (dict(smoothing=float("nan")), r"smoothing = nan: expected"),
    (dict(solver="osqp"), r"solver = 'osqp': expected 'auto', 'qp' or 'ipopt'"),
    (dict(solver="qp", torque_rate_max=1.0), r"solver = 'qp': expected a fixed-time, energy-only plan"),
])
def test_bad_plan_options(paper, kwargs, message):
    _, fe, modes = paper
    with pytest.raises(ValueError, match=message):
        fc.plan_move(fe, 0.5, final_time=2.5, modes=modes, **kwargs)


def _exact_replay(fe, modes, n_modes, plan, fractions=(1.0,)):
    """The plan's torque replayed on the modal plant by an independent exact method.

    ``scipy.linalg.expm`` of the augmented ``[[A, B, 0], [0, 0, 1], [0, 0, 0]]`` (state, torque, torque rate:
    a first-order hold) or ``[[A, B], [0, 0]]`` (held torque) over each interval, from ``flexctrl.plant``'s own
    matrices, not the planner's closed-form flows.  Returns the states at ``t_k + f h`` for each fraction
    ``f``, shape (len(fractions), 2 (n_modes + 1), N + 1) (the first column: rest; ``f = 1``: the nodes).
    """
    from scipy.linalg import expm

    A, B, _, _, _ = fc.plant_matrices(fe, n_modes, ["hub_angle"], modes=modes)
    n, N = A.shape[0], plan.t.size - 1
    h = plan.t[1] - plan.t[0]
    M = np.zeros((n + 2, n + 2))
    M[:n, :n], M[:n, n] = A, B.ravel()
    M[n, n + 1] = 1.0
    u = plan.torque
    rate = np.diff(u) / h if plan.hold == "linear" else np.zeros(N)
    maps = [expm(M * f * h) for f in fractions]
    out = np.zeros((len(fractions), n, N + 1))
    x = np.zeros(n)
    for k in range(N):
        z = np.concatenate([x, [u[k], rate[k]]])
        for i, E in enumerate(maps):
            out[i, :, k + 1] = (E @ z)[:n]
        x = out[fractions.index(1.0), :, k + 1] if 1.0 in fractions else (maps[-1] @ z)[:n]
    return out


@pytest.mark.parametrize("case", ["qp", "ipopt_linear", "ipopt_zero", "min_time"])
def test_planned_states_at_every_node_are_the_exact_replay_of_its_torque(paper, case):
    # issue 24: only the final state was checked, where a wrong ramp term can cancel; here every node of the
    # plan's states against the expm replay (round-off: expm of the 18-state plant with omega h up to 27,
    # ~1e-13 of each state's peak; the tolerance 1e-9 of it leaves room for IPOPT's tol 1e-10 on the
    # scaled constraints)
    _, fe, modes = paper
    kwargs = {"qp": dict(final_time=2.5, n_modes=8),
              "ipopt_linear": dict(final_time=2.5, n_modes=8, solver="ipopt", torque_rate_max=2.0),
              "ipopt_zero": dict(final_time=2.5, n_modes=8, solver="ipopt", hold="zero"),
              "min_time": dict(final_time=None, objective={"time": 1.0, "energy": 1e-3}, n_modes=4)}[case]
    plan = fc.plan_move(fe, 0.5, torque_max=0.5, modes=modes, **kwargs)
    assert plan.status == "optimal"
    replay = _exact_replay(fe, modes, kwargs["n_modes"], plan)[0]
    peak = np.abs(replay).max(axis=1, keepdims=True)
    assert_allclose(plan.states / peak, replay / peak, rtol=0, atol=1e-9)  # measured <= 3e-10 (QP's FFT)
    # and the replay ends at rest at the angle (the plant's rigid state is the rigid mode's angle); a torque
    # clipped by IPOPT's bound relaxation (1e-8 of torque_max) leaves it off by 2e-7 of a state's peak (measured)
    assert_allclose(replay[:, -1] / peak.ravel(), np.eye(replay.shape[0])[0] * 0.5 / peak.ravel(), rtol=0, atol=1e-6)


@pytest.mark.parametrize("case", ["min_time", "active_bound"])
def test_torque_bound_holds_on_a_torque_that_reproduces_the_plan(paper, case):
    # the returned torque is clipped to the bound; that cannot hide a violation only if the clipped torque
    # is still the one whose exact replay (expm, independent) gives the plan's states and ends at rest:
    # clipping moves it by IPOPT's bound relaxation (1e-8 of torque_max) at most
    _, fe, modes = paper
    n_modes = 4 if case == "min_time" else 8
    kwargs = (dict(final_time=None, objective={"time": 1.0, "energy": 1e-3}) if case == "min_time"
              else dict(final_time=2.0, solver="ipopt"))
    plan = fc.plan_move(fe, 0.5, torque_max=0.5, n_modes=n_modes, modes=modes, **kwargs)
    assert plan.status == "optimal"
    assert np.abs(plan.torque).max() <= 0.5
    assert np.abs(plan.torque).max() >= 0.5 * (1 - 1e-6)  # the bound is active: the test is about it
    replay = _exact_replay(fe, modes, n_modes, plan)[0]
    peak = np.abs(replay).max(axis=1, keepdims=True)
    assert_allclose(plan.states / peak, replay / peak, rtol=0, atol=1e-9)
    assert_allclose(replay[0, -1], 0.5, rtol=1e-8)


@pytest.mark.parametrize("call, message", [
    (lambda fe: fc.bangbang_plan(fe, float("nan"), torque_max=0.5), r"^angle = nan: expected a finite target angle"),
    (lambda fe: fc.bangbang_plan(fe, 0.5, final_time=0.0), r"^final_time = 0\.0: expected a duration > 0"),
    (lambda fe: fc.bangbang_plan(fe, 0.5, torque_max="1"), r"^torque_max = '1': expected a torque bound > 0"),
    (lambda fe: fc.shaper_impulses(0.0), r"^omega = 0\.0: expected a natural frequency > 0"),
    (lambda fe: fc.shaper_impulses(30.0, 1.0), r"^zeta = 1\.0: expected a damping ratio from 0 to below 1$"),
    (lambda fe: fc.shaper_impulses(30.0, float("nan")), r"^zeta = nan: expected a damping ratio"),
])
def test_bad_baseline_input_is_named(paper, call, message):
    with pytest.raises(fc.RequestError, match=message):
        call(paper[1])


# -- intervals that alias a kept mode (3 rad in 2.5 s at 120 intervals: "optimal", 18.7 N m, 52 mm on the referee) --

ALIAS_MOVE = dict(final_time=2.5, torque_max=20.0, n_modes=6)


@pytest.fixture(scope="module")
def arm32():
    fe = fc.assemble(fc.load_arm(fc.bundled_model(), elements=32))
    return fe, fc.modal_analysis(fe)


@pytest.mark.parametrize("rate", [None, 200.0], ids=["qp", "ipopt_rate_limited"])
def test_intervals_that_alias_a_kept_mode_to_under_a_cycle_are_refused(arm32, rate):
    fe, modes = arm32
    # counted here from the modes alone: mode 5 makes omega T / 2 pi cycles over the move, 2.0045 per interval
    # at N = 120, i.e. the node grid sees it as a mode of |m - 240| = 0.54 cycles over the move
    m5 = modes.omega[5] * 2.5 / (2 * math.pi)
    assert round(m5 / 120) == 2 and abs(m5 - 240) < 1
    with pytest.raises(fc.RequestError, match=rf"^intervals = 120: flexible mode 5 \(604\.5 rad/s\) makes "
                                              rf"{m5 / 120:.4f} cycles per interval .* {abs(m5 - 240):.2f} cycles "
                                              rf"over the 2\.5 s move.*; use intervals = \d+ or \d+, "
                                              rf"intervals >= {math.ceil(modes.omega[6] * 2.5 / math.pi)} .*"
                                              rf"n_modes <= 4$"):
        fc.plan_move(fe, 3.0, intervals=120, torque_rate_max=rate, modes=modes, **ALIAS_MOVE)


def test_the_intervals_the_refusal_names_plan_the_move_a_resolving_grid_plans(arm32, monkeypatch):
    fe, modes = arm32
    with pytest.raises(fc.RequestError) as refused:
        fc.plan_move(fe, 3.0, intervals=120, modes=modes, **ALIAS_MOVE)
    below, above = (int(n) for n in re.search(r"use intervals = (\d+) or (\d+)", str(refused.value)).groups())
    # the oracle: the plan on a grid where every kept mode is under half a cycle per interval (no alias at all)
    resolving = math.ceil(modes.omega[6] * 2.5 / math.pi)
    reference = fc.plan_move(fe, 3.0, intervals=resolving, modes=modes, **ALIAS_MOVE)

    def replayed_residual(plan):  # on the full FE model, over the second after the move
        r = fc.simulate(fe, plan.profile(), 3.5, 1e-4, modes=modes, outputs=["tip_position", "hub_angle"])
        return residual_after(r.t, r.y, fe.arm.length * 3.0, 2.5)["residual_tip_rms_m"]

    for n in (below, above):
        plan = fc.plan_move(fe, 3.0, intervals=n, modes=modes, **ALIAS_MOVE)
        assert plan.status == "optimal"
        # measured: the peak within 13 % and the energy within 18 % of the reference at >= 1.46 alias cycles
        assert_allclose(np.abs(plan.torque).max(), np.abs(reference.torque).max(), rtol=0.2)
        assert_allclose(plan.objective, reference.objective, rtol=0.25)
        assert replayed_residual(plan) < 2 * replayed_residual(reference)
    # and what the refusal stops: without it, an "optimal" plan at 7x the reference's peak torque
    monkeypatch.setattr(planner_module, "_check_aliasing", lambda req, nominal: None)
    aliased = fc.plan_move(fe, 3.0, intervals=120, modes=modes, **ALIAS_MOVE)
    assert aliased.status == "optimal" and np.abs(aliased.torque).max() > 5 * np.abs(reference.torque).max()


@pytest.mark.parametrize("cycles", [0.37, 1.0, 1.5, 2.0, 2.73])
def test_a_node_s_hat_torque_leaves_an_undamped_mode_as_its_spectrum_says(cycles):
    # closed form: the hat torque (1 at a node, linear to 0 at its neighbours h away) is h sinc²(omega h / 2)
    # at omega, so the mode's state after it, x(2h) = ∫ hat(s) (sin, omega cos)(omega (2h - s)) / omega ds, is
    # h sinc²(omega h / 2) (sin(omega h) / omega, cos(omega h)): zero whenever omega h = 2 pi j (j >= 1)
    h = 0.01
    w = 2 * math.pi * cycles / h
    omega, c = np.array([w]), np.array([0.0])
    E11, E12, E21, E22, G1, G2 = (np.asarray(x, dtype=float) for x in planner_module._zoh_blocks(omega, c, h, np))
    R1, R2 = (np.asarray(x, dtype=float) for x in planner_module._ramp_blocks(omega, c, h, G1, G2))
    d1, v1 = R1, R2  # interval 0: from 0 up to 1
    d2 = E11 * d1 + E12 * v1 + (G1 - R1)  # interval 1: from 1 down to 0
    v2 = E21 * d1 + E22 * v1 + (G2 - R2)
    sinc2 = (math.sin(w * h / 2) / (w * h / 2)) ** 2
    scale = h / w  # the size of d for a unit torque over h
    assert_allclose([d2[0] / scale, v2[0] / h], [sinc2 * math.sin(w * h), sinc2 * math.cos(w * h)],
                    rtol=0, atol=1e-12)


def test_the_nonlinear_planner_s_warm_start_steps_around_aliased_intervals(arm32):
    # plan_nonlinear's linear warm start (rigid + 8 modes on the nonlinear plan's 120 intervals) was refused
    # at 3 rad in 2.5 s; it takes the nearest intervals the refusal names instead (interpolated onto the grid)
    from flexctrl import nl_planner

    fe, _ = arm32
    with pytest.raises(planner_module.AliasedIntervals) as refused:
        fc.plan_move(fe, 3.0, final_time=2.5, torque_max=20.0, n_modes=8, intervals=120)
    assert refused.value.n_modes == 4 and refused.value.intervals
    plan = nl_planner._fixed_time_linear_plan(fe, 3.0, 2.5, 20.0, None, 8, 120)
    assert plan.status == "optimal" and plan.t.size - 1 == min(refused.value.intervals, key=lambda m: abs(m - 120))
    assert_allclose(plan.t[-1], 2.5, rtol=1e-12)
