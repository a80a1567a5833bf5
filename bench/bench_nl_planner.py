"""Benchmark: a fast slew planned on the nonlinear arm, against the linear plan, verified on the referee.

The problem (issue 20)
    The paper's arm (bundled model, no hub inertia), the referee on 32
    elements, 3 rad rest-to-rest in 1.2 s with |tau| <= 20 N m, minimum
    energy (the linear planner's objective, smoothing 0.08).

Rows (same run, BLAS pinned to one thread, paired medians)
    linear plan      ``plan_move(fe, ...)`` on rigid + 8 modes of the 32-element
                     linear model: what flexctrl offered before (the QP).
    nonlinear plan   ``plan_move(fe, ..., model="nonlinear")`` cold: the
                     planning model (8-element mesh, rigid + k assumed modes,
                     exact kinematics) built, the linear warm start, IPOPT on
                     Hermite–Simpson collocation with N intervals (rows: N = 120
                     with 4 modes, the test's; N = 300 with 6, the default modes).
    Then every move replayed on the 32-element referee at dt = 1e-4
    (``plan_nonlinear_and_replay``): nonlinear plan, linear plan, bang-bang,
    ZV, ZVD; their residual tip vibration over the 2 s after each move; the
    planning model's error against the referee on the planned torque; and
    the planning model's own residual under an exact replay (the
    transcription's share of the residual).

Then the minimum-time slew under a torque-rate bound (``--rate``), nonlinear against linear.

``--residual-limit M`` instead: issue 20's minimum-time comparison at equal residual
(``flexctrl.workflows.residual_limited_times``): 3 rad under 20 N m and ``--rate``,
the nonlinear minimum-time plan (``--modes``/``--intervals``, first of each) and
the shortest linear plan (rigid + 8 modes) both within M m RMS of tip error over
the second after the move on the 32-element referee (dt ``--dt``), found by a
scan of step ``--step`` from the rigid S-curve bound and bisection to
``--tolerance``; every time tried is printed with its residual.

Run:  python bench/bench_nl_planner.py [--rounds 2] [--intervals 120 300 --modes 4 6] [--rate 200]
      python bench/bench_nl_planner.py --residual-limit 1e-3 --modes 6 --intervals 120 [--step 0.1 --tolerance 0.01]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _benchutil import machine_info, paired  # noqa: E402

import flexctrl as fc  # noqa: E402
from flexctrl.metrics import residual_after  # noqa: E402
from flexctrl.nl_planner import replay_planning_model  # noqa: E402
from flexctrl.planner import plan_move  # noqa: E402
from flexctrl.workflows import plan_nonlinear_and_replay  # noqa: E402

ANGLE, TIME, TORQUE = 3.0, 1.2, 20.0


def planning_residual(plan) -> float:
    """RMS tip residual over 1 s after the move of the planning model itself under an exact replay."""
    pm = plan.model
    tail = TIME + np.linspace(0.0, 1.0, 101)[1:]
    free = fc.Plan(t=np.concatenate([plan.t, tail]), torque=np.concatenate([plan.torque, np.zeros(tail.size)]),
                   states=plan.states, outputs={}, status="optimal", solver_status="", iterations=0,
                   solve_time_s=0.0, final_time_s=TIME, objective=0.0, hold="linear")
    out = pm.outputs(replay_planning_model(pm, free, rtol=1e-9))
    return residual_after(free.t, out, pm.nl.length * ANGLE, TIME)["residual_tip_rms_m"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=2, help="paired rounds of the plan timings (default 2)")
    ap.add_argument("--intervals", type=int, nargs="+", default=[120, 300],
                    help="collocation intervals (default 120 300)")
    ap.add_argument("--modes", type=int, nargs="+", default=[4, 6],
                    help="assumed modes, one per --intervals (default 4 6)")
    ap.add_argument("--rate", type=float, default=200.0, help="torque-rate bound of the minimum-time row [N m/s]")
    ap.add_argument("--residual-limit", type=float, default=None,
                    help="the minimum-time comparison at this referee residual limit [m] (only that)")
    ap.add_argument("--step", type=float, default=0.1, help="its scan step [s] (default 0.1)")
    ap.add_argument("--tolerance", type=float, default=0.01, help="its bisection tolerance [s] (default 0.01)")
    ap.add_argument("--dt", type=float, default=1e-4, help="its referee step [s] (default 1e-4)")
    args = ap.parse_args()
    print(machine_info())
    fe = fc.assemble(fc.load_arm(fc.bundled_model(), elements=32))
    if args.residual_limit is not None:
        equal_residual(fe, args)
        return
    for N, k in zip(args.intervals, args.modes):
        print(f"\n== 3 rad in 1.2 s, |tau| <= 20 N m, N = {N} intervals, rigid + {k} modes ==")
        timed = paired({"linear plan": lambda: plan_move(fe, ANGLE, final_time=TIME, torque_max=TORQUE, n_modes=8,
                                                         intervals=N),
                        "nonlinear plan (cold)": lambda: plan_move(fe, ANGLE, final_time=TIME, torque_max=TORQUE,
                                                                   n_modes=k, intervals=N, model="nonlinear")},
                       rounds=args.rounds, budget_s=60.0)
        plan = timed["nonlinear plan (cold)"]["result"]
        for name, row in timed.items():
            print(f"  {name:<24} median {row['median']:.3g} s over {row['pairs']} rounds "
                  f"(x{row['ratio']:.3g} the linear plan)")
        print(f"  nonlinear plan: {plan.status}, {plan.iterations} IPOPT iterations, IPOPT {plan.solve_time_s:.3g} s, "
              f"peak torque {np.abs(plan.torque).max():.4g} N m")
        start = time.perf_counter()
        run = plan_nonlinear_and_replay(fe, ANGLE, final_time=TIME, torque_max=TORQUE, n_modes=k, intervals=N)
        print(f"  plan + 5 referee replays (32 elements, dt 1e-4): {time.perf_counter() - start:.3g} s")
        base = run.replay["plan"]["residual_tip_rms_m"]
        for name, m in run.replay.items():
            print(f"  {name:<12} residual tip rms {m['residual_tip_rms_m']:.3e} m, "
                  f"peak {m['residual_tip_peak_m']:.3e} m,"
                  f" final hub {m['final_hub_angle_rad']:.5f} rad, move {m['move_time_s']:.3f} s,"
                  f" x{m['residual_tip_rms_m'] / base:.3g} the nonlinear plan's")
        err = run.plan.reduction_error
        print(f"  reduction error on the planned torque: tip {err['tip_position_max_m']:.3e} m, hub "
              f"{err['hub_angle_max_rad']:.3e} rad (elastic tip motion peaks at {err['elastic_tip_peak_m']:.3g} m)")
        print(f"  planning model's own residual under an exact replay (the transcription's share): "
              f"{planning_residual(run.plan):.3e} m rms")
    if args.rate is not None:
        minimum_time(fe, args.rate, args.intervals[0])


def minimum_time(fe, rate: float, N: int) -> None:
    """The minimum-time slew under |tau| <= 20 N m and |dtau/dt| <= rate, nonlinear against linear."""
    from flexctrl.planner import rate_limited_move_time

    print(f"\n== minimum time, 3 rad, |tau| <= 20 N m, |dtau/dt| <= {rate:g} N m/s, N = {N} ==")
    start = time.perf_counter()
    run = plan_nonlinear_and_replay(fe, ANGLE, final_time=None, torque_max=TORQUE, torque_rate_max=rate,
                                    n_modes=4, intervals=N)
    plan = run.plan
    print(f"  plan + 5 referee replays: {time.perf_counter() - start:.3g} s (IPOPT {plan.solve_time_s:.3g} s, "
          f"{plan.iterations} iterations, {plan.status})")
    print(f"  T: nonlinear {plan.final_time_s:.5f} s, linear {plan.linear_plan.final_time_s:.5f} s, rigid S-curve "
          f"{rate_limited_move_time(ANGLE, fe.hub_axis_inertia, TORQUE, rate):.5f} s")
    for name in ("plan", "linear_plan"):
        m = run.replay[name]
        print(f"  {name:<12} residual tip rms {m['residual_tip_rms_m']:.3e} m, peak {m['residual_tip_peak_m']:.3e} m, "
              f"move {m['move_time_s']:.4f} s")


def equal_residual(fe, args) -> None:
    """Issue 20's minimum-time comparison: the shortest nonlinear and linear plans within the same referee limit."""
    from threadpoolctl import threadpool_limits

    from flexctrl.workflows import residual_limited_times

    N, k = args.intervals[0], args.modes[0]
    print(f"\n== shortest 3 rad slews within {args.residual_limit:g} m RMS over 1 s after the move (referee 32 el, "
          f"dt {args.dt:g} s), |tau| <= 20 N m, |dtau/dt| <= {args.rate:g} N m/s; nonlinear: {k} modes, N = {N} ==")
    start = time.perf_counter()
    with threadpool_limits(1):
        found = residual_limited_times(fe, ANGLE, torque_max=TORQUE, torque_rate_max=args.rate,
                                       residual_limit=args.residual_limit, n_modes=k, intervals=N, step=args.step,
                                       tolerance=args.tolerance, dt=args.dt)
    wall = time.perf_counter() - start
    plan = found.nonlinear_plan
    kept = "the minimum-time plan" if len(found.nonlinear_scan) == 1 else "a fixed-time plan (the min-time one missed)"
    print(f"  whole search {wall:.3g} s; the nonlinear plan kept is {kept}: IPOPT {plan.solve_time_s:.3g} s, "
          f"{plan.iterations} iterations ({plan.status})")
    for T, r, status in found.nonlinear_scan:
        print(f"  nonlinear T {T:.5f} s  residual {r:.3e} m  {status}")
    for T, r, status in found.linear_scan:
        print(f"  linear    T {T:.5f} s  residual {r:.3e} m  {status}")
    print(f"  rigid bang-bang {found.rigid_bangbang_s:.5f} s, rigid S-curve {found.rigid_scurve_s:.5f} s")
    low, high = found.linear_bracket_s
    T_nl, T_lin = found.nonlinear_time_s, found.linear_time_s
    print(f"  T_nl {T_nl:.5f} s ({found.nonlinear_residual_m:.3e} m); T_lin {T_lin:.5f} s"
          f" ({found.linear_residual_m:.3e} m), bracket ({low:.5f}, {high:.5f}] s (step {found.step_s:g} s, tolerance "
          f"{found.tolerance_s:g} s); T_lin / T_nl = {T_lin / T_nl:.3g}")


if __name__ == "__main__":
    main()
