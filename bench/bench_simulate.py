"""Benchmark: 2 s of the paper's bang-bang manoeuvre, flexctrl simulate against python-control and scipy.

Same run, BLAS threads pinned, each baseline paired with a flexctrl call
(median of the per-pair ratios).  2 s at dt = 1e-4 (20 000 steps), the
paper's torque (bang-bang +-0.1 N m over 0.5 s), the full FE model of 4, 64
and 256 elements, undamped; whole calls timed, modal analysis included.

Rows
    flexctrl newmark   ``fc.simulate(fe, torque, 2.0, 1e-4)``: the paper's
                       integrator (its period error dephases the top mesh modes:
                       see the error column).
    flexctrl exact     ``scheme="exact"``: each mode's exact flow under the held
                       torque; the equal-accuracy row for the baselines' ratios.
    forced_response    ``control.forced_response`` on the full model exported as
                       a StateSpace (x = [q, qd]), torque at the grid points.
    lsim               ``scipy.signal.lsim`` on the same matrices.
The no-cliff check: ``simulate`` at 400 and 401 elements, paired
(issue 14: <= 1.5; it was 9.7 when 401 switched to the physical stepper).

Accuracy: max |y - y_ref| / max |y_ref| of hub angle and tip position against
the exact solution of the same FE model under the exact piecewise-constant
torque by modal superposition (computed here from the condensed inverse
eigenproblem, independently of flexctrl's solvers).

Run:  python bench/bench_simulate.py [--quick] [--rounds 3]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import control
import numpy as np
import scipy.linalg as la
import scipy.signal

import flexctrl as fc

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _benchutil import fmt_time, machine_info, paired, rel_err  # noqa: E402

T_END, DT = 2.0, 1e-4
SIZES = (4, 64, 256)
ACCURACY_OUTPUTS = ("hub_angle", "tip_position")
IDX = {name: fc.OUTPUTS.index(name) for name in ACCURACY_OUTPUTS}


def bangbang_steps(torque: fc.TorqueProfile) -> tuple[np.ndarray, np.ndarray]:
    """Switch times [s] and held levels [N m] of a bang-bang profile."""
    if torque.profile != "bangbang":
        raise ValueError(f"expected the paper's bang-bang torque, got {torque.profile!r}")
    a, d = torque.amplitude, torque.duration
    return np.array([0.0, d / 2, d]), np.array([a, -a, 0.0])


def state_space(fe: fc.FEModel) -> control.StateSpace:
    """The full-order undamped FE model as a continuous StateSpace, outputs fc.OUTPUTS."""
    M, K = fe.M.toarray(), fe.K.toarray()
    n = fe.n_dof
    A = np.block([[np.zeros((n, n)), np.eye(n)], [-la.solve(M, K, assume_a="pos"), np.zeros((n, n))]])
    B = np.concatenate([np.zeros(n), la.solve(M, fe.B, assume_a="pos")])[:, None]
    C = np.hstack([fe.output_matrix(), np.zeros((len(fc.OUTPUTS), n))])
    return control.ss(A, B, C, np.zeros((C.shape[0], 1)))


def modal_reference(fe: fc.FEModel, t: np.ndarray, switch_times, levels, chunk: int = 2048) -> np.ndarray:
    """Exact outputs (fc.OUTPUTS, n_t) of M q'' + K q = B u, u piecewise constant, from rest.

    The rigid mode is q = e_0 exactly (K's first row and column are zero).  For
    the flexible modes, with m0 = M[0, 0] and c = M[0, 1:], the elastic part v
    solves the condensed inverse problem (M_ee - c c^T / m0) v = mu K_ee v,
    mu = 1 / omega^2, whose largest mu (the low modes) stay accurate where
    cond(K) ~ N^4, and phi = -c.v / m0.  A step du at t_s adds du b_i
    (1 - cos(omega_i (t - t_s))) / omega_i^2 to flexible mode i and
    du b_0 (t - t_s)^2 / 2 to the rigid one.
    """
    M, K = fe.M.toarray(), fe.K.toarray()
    m0, c = M[0, 0], M[0, 1:]
    mu, V = la.eigh(M[1:, 1:] - np.outer(c, c) / m0, K[1:, 1:])  # V^T K_ee V = I, V^T M_red V = mu
    V = V / np.sqrt(mu)  # mass-normalised
    omega = 1.0 / np.sqrt(mu)
    Phi = np.vstack([-(c @ V) / m0, V])
    Cq = fe.output_matrix()
    gain = (Cq @ Phi) * (Phi.T @ fe.B) / omega**2  # static output of each mode per unit torque
    rigid = Cq[:, 0] * fe.B[0] / m0
    y = np.zeros((Cq.shape[0], t.size))
    for t_s, du in zip(switch_times, np.diff(levels, prepend=0.0)):
        tau = np.clip(t - t_s, 0.0, None)
        y += du * rigid[:, None] * tau**2 / 2
        for s in range(0, t.size, chunk):
            sl = slice(s, s + chunk)
            y[:, sl] += du * gain @ (1.0 - np.cos(omega[:, None] * tau[None, sl]))
    return y


def errors(Y: np.ndarray, Y_ref: np.ndarray) -> tuple[float, float]:
    """(hub_angle, tip_position) errors of stacked fc.OUTPUTS rows."""
    return tuple(rel_err(Y[IDX[k]], Y_ref[IDX[k]]) for k in ACCURACY_OUTPUTS)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="4 and 64 elements only, no cliff check")
    ap.add_argument("--rounds", type=int, default=3, help="paired rounds (default 3)")
    args = ap.parse_args()
    print("== bench_simulate: 2 s at dt = 1e-4 (20 000 steps), the paper's bang-bang, full FE model ==")
    print(machine_info())
    path = fc.bundled_model()
    torque = fc.load_arm(path).scenarios["paper"].torque
    switch_times, levels = bangbang_steps(torque)
    t = fc.time_grid(T_END, DT)
    u_points = torque(t)
    print(f"\n{'elements':>8} {'row':<18} {'median [s]':>11} {'/ flexctrl exact':>17} {'hub err':>9} {'tip err':>9}")
    for n_el in SIZES[:2] if args.quick else SIZES:
        fe = fc.assemble(fc.load_arm(path, elements=n_el))
        sys_c = state_space(fe)
        A, B, C, D = (np.asarray(m) for m in (sys_c.A, sys_c.B, sys_c.C, sys_c.D))
        Y_ref = modal_reference(fe, t, switch_times, levels)
        calls = {
            "flexctrl exact": lambda: fc.simulate(fe, torque, T_END, DT, scheme="exact").outputs(fc.OUTPUTS),
            "flexctrl newmark": lambda: fc.simulate(fe, torque, T_END, DT).outputs(fc.OUTPUTS),
            "forced_response": lambda: np.asarray(control.forced_response(sys_c, T=t, U=u_points).outputs),
            "lsim": lambda: scipy.signal.lsim((A, B, C, D), u_points, t)[1].T,
        }
        rows = paired(calls, args.rounds, budget_s=60.0)
        for name, row in rows.items():
            e_hub, e_tip = errors(row["result"], Y_ref)
            print(f"{n_el:>8} {name:<18} {fmt_time(row['median']):>11} {row['ratio']:>16.2f}x {e_hub:>9.1e} "
                  f"{e_tip:>9.1e}   ({row['pairs']} pairs)")
    if not args.quick:
        fe400, fe401 = (fc.assemble(fc.load_arm(path, elements=n)) for n in (400, 401))
        cliff = paired({"400": lambda: fc.simulate(fe400, torque, T_END, DT),
                        "401": lambda: fc.simulate(fe401, torque, T_END, DT)}, args.rounds, budget_s=60.0)
        ratio = cliff["401"]["ratio"]
        print(f"\nno cliff: simulate at 401 / 400 elements = {ratio:.2f} (paired median; methods "
              f"{cliff['400']['result'].method}, {cliff['401']['result'].method}; issue 14 asks <= 1.5): "
              f"{'PASS' if ratio <= 1.5 else 'FAIL'}")


if __name__ == "__main__":
    main()
