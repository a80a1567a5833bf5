"""Benchmark: rest-to-rest planning, flexctrl plan_move against a direct scipy QP, IPOPT and solve_ocp.

The problem (issue 6/14)
    The paper's arm (bundled model, 4 elements, undamped), rigid mode + 4
    flexible modes, torque held over each of N = 200 intervals, 0.5 rad in
    T = 2.5 s, |tau| <= 0.5 N m, minimum energy  int tau^2 dt,  every kept
    mode at rest at T.  This is a convex QP: N unknowns, 10 equality rows
    (the terminal state), box bounds.

Rows (all on exactly this problem, same run, threads pinned, paired medians)
    flexctrl QP      ``fc.plan_move(..., hold="zero", smoothing=0.0)``: the
                     active-set QP on the closed-form KKT system (the whole call).
    scipy SLSQP      what a careful user writes: the terminal map
                     ``x_N = A_eq u`` of the exact-ZOH discrete plant
                     (``fc.plant(..., dt=T/N)``, built before the timer) and
                     ``scipy.optimize.minimize(method="SLSQP")`` with the
                     analytic gradient, the analytic constraint Jacobian and
                     the bounds: the strongest direct baseline.
    flexctrl IPOPT   ``plan_move(..., solver="ipopt")``: the NLP transcription.
    solve_ocp        ``control.optimal.solve_ocp`` on the same discrete plant
                     (finite-difference gradients; a few rounds only).
    The default smooth plan (piecewise-linear torque, rate penalty) is timed
    too, for information: it is a different (smoother) problem.

Agreement: the largest torque difference to the flexctrl QP, and each
torque's terminal-state error through the discrete plant.

Run:  python bench/bench_planner.py [--rounds 9]
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import casadi
import control.optimal as opt
import numpy as np
import scipy.optimize

import flexctrl as fc

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _benchutil import fmt_time, machine_info, paired  # noqa: E402

ANGLE, T, TORQUE_MAX, N_MODES, N = 0.5, 2.5, 0.5, 4, 200


def target_state() -> np.ndarray:
    xf = np.zeros(2 * (N_MODES + 1))
    xf[0] = ANGLE
    return xf


def terminal_map(Pd) -> np.ndarray:
    """A_eq with x_N = A_eq u for the discrete plant (columns A^(N-1-k) B)."""
    A, B = np.asarray(Pd.A), np.asarray(Pd.B)[:, 0]
    cols = np.empty((A.shape[0], N))
    col = B.copy()
    for k in range(N - 1, -1, -1):
        cols[:, k] = col
        col = A @ col
    return cols


def scipy_qp(A_eq: np.ndarray, dt: float) -> np.ndarray:
    """min dt sum u^2, A_eq u = x_f, |u| <= tau_max: SLSQP with analytic derivatives."""
    xf = target_state()
    scale = np.maximum(np.abs(A_eq).max(axis=1), 1e-300)  # rows to O(1), as any careful user would
    A_s, b_s = A_eq / scale[:, None], xf / scale
    res = scipy.optimize.minimize(
        lambda u: dt * u @ u, np.zeros(N), jac=lambda u: 2 * dt * u, method="SLSQP",
        bounds=[(-TORQUE_MAX, TORQUE_MAX)] * N,
        constraints=[{"type": "eq", "fun": lambda u: A_s @ u - b_s, "jac": lambda u: A_s}],
        options={"ftol": 1e-12, "maxiter": 200})  # 2 iterations; 1e-15 hits the limit
    return res.x


def solve_ocp(Pd, dt: float) -> np.ndarray:
    timepts = np.arange(N + 1) * dt
    xf = target_state()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = opt.solve_ocp(Pd, timepts, np.zeros(Pd.nstates), opt.quadratic_cost(Pd, None, dt),
                            [opt.input_range_constraint(Pd, [-TORQUE_MAX], [TORQUE_MAX])],
                            terminal_constraints=[opt.state_range_constraint(Pd, xf, xf)], print_summary=False)
    return np.atleast_1d(np.asarray(res.inputs, dtype=float)).ravel()[:N]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=9, help="paired rounds of the fast rows (default 9)")
    ap.add_argument("--no-solve-ocp", action="store_true", help="skip solve_ocp (~15 s a solve)")
    args = ap.parse_args()
    print("== bench_planner: fixed-time minimum-energy plan, 200 intervals, rigid + 4 modes ==")
    print(machine_info())
    print(f"casadi     {casadi.__version__}")
    fe = fc.assemble(fc.load_arm(fc.bundled_model()))
    modes = fc.modal_analysis(fe)
    dt = T / N
    Pd = fc.plant(fe, N_MODES, ["hub_angle"], modes=modes, dt=dt)
    A_eq = terminal_map(Pd)
    common = dict(final_time=T, torque_max=TORQUE_MAX, n_modes=N_MODES, intervals=N, modes=modes)
    qp = lambda: fc.plan_move(fe, ANGLE, hold="zero", smoothing=0.0, **common).torque  # noqa: E731
    qp()  # first call of the process (imports, caches): not timed
    fast = paired({"flexctrl QP": qp, "scipy SLSQP (analytic derivatives)": lambda: scipy_qp(A_eq, dt),
                   "flexctrl IPOPT (NLP)": lambda: fc.plan_move(fe, ANGLE, hold="zero", smoothing=0.0,
                                                                  solver="ipopt", **common).torque,
                   "flexctrl default smooth plan": lambda: fc.plan_move(fe, ANGLE, **common).torque},
                  args.rounds, budget_s=30.0)
    slow = {} if args.no_solve_ocp else paired({"flexctrl QP": qp, "python-control solve_ocp": lambda: solve_ocp(Pd, dt)},
                                                2, budget_s=60.0)
    reference = fast["flexctrl QP"]["result"]
    print(f"\n{'row':<38} {'median [s]':>11} {'/ flexctrl QP (paired median)':>30} {'max |du| [N m]':>15} "
          f"{'final-state err':>16}")
    for name, row in [*fast.items(), *[(k, v) for k, v in slow.items() if k != "flexctrl QP"]]:
        u = row["result"]
        err = np.abs(A_eq @ u - target_state()).max() if u.size == N else float("nan")
        du = np.abs(u - reference).max() if u.size == N else float("nan")
        print(f"{name:<38} {fmt_time(row['median']):>11} {row['ratio']:>29.1f}x {du:>15.1e} {err:>16.1e}"
              f"   ({row['pairs']} pairs)")
    ratio = fast["scipy SLSQP (analytic derivatives)"]["ratio"]
    print(f"\nflexctrl QP is {ratio:.1f}x faster than the direct scipy QP (paired median; issue 14 asks >= 2x): "
          f"{'PASS' if ratio >= 2 else 'FAIL'}")


if __name__ == "__main__":
    main()
