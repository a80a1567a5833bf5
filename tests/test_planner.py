"""CasADi planner: rest-to-rest moves against rigid-body bounds, shapers and full-model replays."""

import dataclasses
import json
import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

import flexctrl as fc
from flexctrl.cli import main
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
    assert np.all(np.abs(plan.torque) <= 0.5)
    assert_allclose(plan.outputs["hub_angle"][-1], 0.5, rtol=1e-9)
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
        assert plan.status == "optimal" and np.abs(plan.torque).max() <= tau
        bound = rigid_min_time(0.5, fe.hub_axis_inertia, tau)
        assert bound * (1 - 1e-3) <= plan.final_time_s <= 1.15 * bound
        times.append(plan.final_time_s)
    assert times[1] < times[0]


def test_impossible_move_is_reported_infeasible(paper):
    # 0.5 rad in 1.0 s needs 4 theta I_O / T^2 = 1.8 N m even for a rigid arm
    _, fe, modes = paper
    plan = fc.plan_move(fe, 0.5, final_time=1.0, torque_max=0.5, n_modes=4, modes=modes)
    assert plan.status == "infeasible"
    assert "Infeasible" in plan.solver_status
    assert "needs at least 1.8 N m" in plan.message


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
    ],
)
def test_bad_plan_input(paper, kwargs, message):
    _, fe, modes = paper
    args = dict(final_time=2.5) | kwargs
    with pytest.raises(ValueError, match=message):
        fc.plan_move(fe, 0.5, modes=modes, **args)


def test_cli_plan_json(capsys, tmp_path):
    code = main(["plan", str(fc.bundled_model()), "--angle", "0.5", "--time", "2.5", "--out", str(tmp_path), "--json"])
    data = json.loads(capsys.readouterr().out)
    assert code == 0 and data["status"] == "optimal"
    for key in ("final_time_s", "solve_time_s", "iterations", "torque_peak_nm"):
        assert key in data
    assert set(data["replay"]) >= {"plan", "plan_lqr", "bangbang", "zv", "zvd"}
    for entry in data["replay"].values():
        assert set(entry) >= {"residual_tip_rms_m", "residual_tip_peak_m", "final_hub_angle_rad"}
    assert (tmp_path / "plan.csv").is_file() and (tmp_path / "plan_comparison.png").is_file()


def test_cli_plan_infeasible(capsys):
    code = main(["plan", str(fc.bundled_model()), "--angle", "0.5", "--time", "1.0", "--json"])
    data = json.loads(capsys.readouterr().out)
    assert code == 1 and data["status"] == "infeasible" and data["replay"] is None


def test_tip_deflection_bound_is_respected_in_the_plan_and_the_replay(paper):
    _, fe, modes = paper
    # unsmoothed: 0.6 of the smoothed plan's own (lower) peak deflection is not reachable
    free = fc.plan_move(fe, 0.5, final_time=2.5, torque_max=0.5, n_modes=8, modes=modes, smoothing=0.0)
    bound = 0.6 * np.abs(free.outputs["tip_deflection"]).max()
    plan = fc.plan_move(fe, 0.5, final_time=2.5, torque_max=0.5, n_modes=8, modes=modes, tip_deflection_max=bound,
                        smoothing=0.0)
    assert plan.status == "optimal"
    assert np.abs(plan.outputs["tip_deflection"]).max() <= bound * (1 + 1e-6)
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
