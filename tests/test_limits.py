"""Work budgets: requests too large for the machine are refused before any heavy work, naming size and limit."""

import dataclasses
import time

import numpy as np
import pytest

import flexctrl as fc
from flexctrl import limits


@pytest.fixture(scope="module")
def fe():
    return fc.assemble(fc.load_arm(fc.bundled_model()))


def test_steps_message_names_both_times_the_size_and_the_limit():
    # 2 s / 1e-9 s = 2e9 steps; one float64 row per step is 8 bytes: 14.9 GiB
    with pytest.raises(ValueError, match=r"^--dt 1e-09 with --t-end 2 s is 2e\+09 steps \(14\.9 GiB of outputs\); "
                                         r"the limit is 1e\+07 steps and 4 GiB: use a larger --dt or a shorter --t-end$"):
        limits.check_steps(2.0, 1e-9, rows=1, dt_name="--dt", t_end_name="--t-end")


@pytest.mark.parametrize("t_end, dt, rows, steps", [(2.0, 1e-4, 8, 20_000), (1.0, 1e-7, 1, 10_000_000),
                                                     (float("nan"), 1e-4, 8, 0), (2.0, 0.0, 8, 0)])
def test_steps_within_the_limit_or_left_to_the_callers_own_check(t_end, dt, rows, steps):
    assert limits.check_steps(t_end, dt, rows=rows) == steps


def test_memory_limit_applies_below_the_step_limit():
    # 1e6 steps of 1000 rows: 7.45 GiB > 4 GiB although 1e6 < 1e7 steps
    with pytest.raises(ValueError, match=r"1e\+06 steps \(7\.45 GiB of outputs\)"):
        limits.check_steps(1.0, 1e-6, rows=1000)


def test_simulate_refuses_a_huge_grid_at_once(fe):
    start = time.process_time()  # CPU time: a busy box must not fail a refusal
    with pytest.raises(ValueError, match=r"^dt 1e-09 with t_end 2 s is 2e\+09 steps .* the limit is 1e\+07 steps"):
        fc.simulate(fe, fe.arm.scenarios["paper"].torque, 2.0, 1e-9)
    with pytest.raises(ValueError, match=r"dt 0\.0001 with t_end 1e\+06 s is 1e\+10 steps"):
        fc.simulate(fe, np.zeros(3), 1e6, 1e-4)
    assert time.process_time() - start < 0.5  # s of CPU: refused from the request alone, nothing allocated


def test_states_count_in_the_memory_budget():
    fe = fc.assemble(dataclasses.replace(fc.load_arm(fc.bundled_model()), elements=900))
    # (3 x 1801 DOFs + 5 outputs + t, u, rigid) rows x 2e5 steps x 8 B = 8.06 GiB
    with pytest.raises(ValueError, match=r"2e\+05 steps \(8\.06 GiB of outputs\)"):
        fc.simulate(fe, lambda t: 0.0, 2.0, 1e-5, states=True)


def test_closed_loop_and_compare_move_refuse_long_runs(fe):
    with pytest.raises(fc.ModelFileError, match=r"^\[control\.default\] dt 0\.0001 with t_end 1e\+05 s is 1e\+09 steps"):
        fc.ControlSpec(design="lqr", t_end=1e5)
    design = fc.design_controller(fe, fc.ControlSpec(design="lqr"))
    with pytest.raises(ValueError, match=r"^dt 1e-06 with t_end 1e\+04 s is 1e\+10 steps"):
        fc.simulate_closed_loop(fe, design.controller, 1e4, 1e-6)


@pytest.mark.parametrize("target, torque_max, needs", [(1e9, 1.0, "6e\\+04 s"), (0.5, 1e-300, "1\\.342e\\+150 s")])
def test_a_move_longer_than_the_run_is_refused(fe, target, torque_max, needs):
    # rigid bang-bang time 2 sqrt(theta I_O / tau_max), I_O = rho A L^3 / 3 = 0.9 kg m^2 for the paper's arm
    spec = fc.ControlSpec(design="lqr", target=target, torque_max=torque_max)
    with pytest.raises(ValueError, match=f"needs {needs} even for a rigid arm .*I_O = 0\\.9 kg m\\^2.*longer than "
                                         f"t_end = 5 s"):
        fc.compare_move(fe, spec)


def test_move_time_is_the_rigid_bang_bang_time():
    # half the angle under +tau, half under -tau: theta/2 = (tau/I) (T/2)^2 / 2  =>  T = 2 sqrt(theta I / tau)
    assert limits.check_move_time(0.5, 1.0, 0.9, 5.0) == pytest.approx(2 * np.sqrt(0.45), rel=1e-15)
    assert limits.check_move_time(0.0, 1.0, 0.9, 5.0) == 0.0


def test_elements_refused_above_the_limit_and_warned_above_roundoff():
    with pytest.raises(ValueError, match=r"^--elements 1000000 is 2e\+06 DOFs; the limit is 20000 elements"):
        limits.check_elements(10**6, name="--elements")
    with pytest.warns(RuntimeWarning, match=r"elements = 2000: above 1000 elements round-off"):
        limits.check_elements(2000)
    with pytest.raises(fc.ModelFileError, match=r"\[mesh\] elements = 100000000000000000000 is 2e\+20 DOFs"):
        dataclasses.replace(fc.load_arm(fc.bundled_model()), elements=10**20)
    # an integer beyond float64 is still refused in one short line (it overflowed the DOF count's format)
    with pytest.raises(fc.RequestError, match=r"^elements = an integer of 401 digits is ~1e\+400 DOFs; the limit") as info:
        limits.check_elements(10**400)
    assert len(str(info.value)) < 200


@pytest.mark.parametrize("intervals, n_states, free, hold, message", [
    (6000, 10, False, "linear", r"^intervals = 6000: the limit is 5000 intervals"),
    (9, 10, False, "zero", r"^intervals = 9: a rest-to-rest plan of 4 modes has 10 end conditions, so it needs at "
                           r"least 10 intervals \(one torque each\)"),
    (8, 10, True, "zero", r"needs at least 9 intervals \(one torque each, plus the free duration\)"),
    (10, 10, False, "linear", r"needs at least 11 intervals \(one torque per inner node, zero at both ends\)"),
])
def test_intervals_outside_the_plan_s_degrees_of_freedom(intervals, n_states, free, hold, message):
    with pytest.raises(ValueError, match=message):
        limits.check_intervals(intervals, n_states, free_time=free, hold=hold)


def test_intervals_at_the_degrees_of_freedom_are_accepted():
    limits.check_intervals(10, 10, free_time=False, hold="zero")
    limits.check_intervals(9, 10, free_time=True, hold="zero")
    limits.check_intervals(11, 10, free_time=False, hold="linear")


def test_plan_move_refuses_below_its_degrees_of_freedom_and_solves_at_them(fe):
    # 8 modes: 18 end conditions; the default linear hold has intervals - 1 unknown torques. Measured on
    # IPOPT: 18 intervals -> Not_Enough_Degrees_Of_Freedom (with an uninitialised iteration count), 19 -> solved
    with pytest.raises(ValueError, match=r"^intervals = 18: .* 8 modes has 18 end conditions, so it needs at least 19"):
        fc.plan_move(fe, 0.5, final_time=2.5, n_modes=8, intervals=18)
    plan = fc.plan_move(fe, 0.5, final_time=2.5, n_modes=8, intervals=19)
    assert plan.solver_status != "Not_Enough_Degrees_Of_Freedom" and plan.iterations >= 0


def test_replay_budget_names_the_move():
    # 1e5 s + one period of the first mode (2 pi / 34.28 rad/s) + 2 s, at 1e-5 s: 1e10 steps
    with pytest.raises(ValueError, match=r"^--time 1e\+05: a move of 1e\+05 s is replayed .* over 1e\+05 s at "
                                         r"dt = 1e-05 s, 1e\+10 steps .*the limit is 1e\+07 steps"):
        limits.check_replay(1e5, 34.28, duration_name="--time 1e+05")
    assert limits.check_replay(2.5, 34.28) == int(np.ceil((4.5 + 2 * np.pi / 34.28) / 1e-5))
