"""Benchmark: a reduced LQG in closed loop with the full 64-element arm, flexctrl against lifted baselines.

The loop
    ``[control.lqg]`` of the bundled model on 64 elements (129 DOFs, 258
    states) with 0.5 % modal damping: LQG on rigid + 8 modes from the hub
    encoder at 1 kHz, target 0.5 rad, |tau| <= 1 N m (saturation active at
    the start), no sensor noise, torque held (ZOH) between samples; 3 s, the
    outputs (hub angle, tip position) at every integration step dt = 1e-4.

Rows (same run, BLAS threads pinned, each baseline paired with a flexctrl run)
    flexctrl exact      ``fc.simulate_closed_loop(..., scheme="exact", outputs=(hub_angle, tip_position))``
                        (modes given; the two outputs the baselines compute).
    flexctrl newmark    the default scheme (the paper's integrator, dt² period error).
    hand-lifted numpy   the strongest thing a user would write: the complete modal
                        plant discretised exactly (``fc.plant(..., dt=1e-3)``), a
                        numpy loop over the 3000 samples (``x = Ad x + Bd u``, the
                        controller's state update, ``clip``), and the 10 sub-step
                        outputs of every sample from the lifted output map
                        ``y_j = C Ad_sub^j x + C Σ Ad_sub^i Bd_sub u`` as one matrix
                        product after the loop.  Exact for the held torque, like
                        flexctrl ``exact``.
    lifted iosys        the same lifted 1 kHz plant (outputs = the 10 sub-step
                        outputs) as a ``control.StateSpace`` and the saturated
                        controller as a ``control.nlsys``, through
                        ``control.interconnect`` + ``control.input_output_response``.
    (--interconnect)    the older baseline: plant at 1e-4, the controller run at
                        1e-4 with a hold, 30 000 nonlinear steps (~3 s).

Accuracy: max |y - y_exact| / max |y_exact| against flexctrl ``exact``.

Run:  python bench/bench_closed_loop.py [--rounds 7] [--interconnect]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import control
import numpy as np

import flexctrl as fc

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _benchutil import fmt_time, machine_info, paired, rel_err  # noqa: E402

ELEMENTS, DAMPING = 64, 0.005
T_END, DT = 3.0, 1e-4
TARGET, TORQUE_MAX = 0.5, 1.0
OUTPUTS = ("hub_angle", "tip_position")


class Lifted:
    """The complete modal plant, exact ZOH at the sample time, with the sub-step outputs lifted."""

    def __init__(self, fe, modes, K):
        self.Ts = float(K.dt)
        self.n_sub = round(self.Ts / DT)
        n = fe.n_dof - 1
        sensors = [s for s in K.input_labels if s != "target"]
        Pd = fc.plant(fe, n, [*OUTPUTS, *sensors], modes=modes, dt=self.Ts)
        self.Ad, self.Bd = np.asarray(Pd.A), np.asarray(Pd.B)[:, 0]
        self.c_sens = np.asarray(Pd.C)[len(OUTPUTS):]
        sub = fc.plant(fe, n, list(OUTPUTS), modes=modes, dt=DT)
        As, Bs, Cs = np.asarray(sub.A), np.asarray(sub.B)[:, 0], np.asarray(sub.C)
        rows_x, rows_u, P, S = [], [], np.eye(As.shape[0]), np.zeros(As.shape[0])
        for _ in range(self.n_sub):
            S, P = As @ S + Bs, As @ P
            rows_x.append(Cs @ P)
            rows_u.append(Cs @ S)
        self.CX, self.CU = np.vstack(rows_x), np.concatenate(rows_u)  # (n_sub n_out, n_x), step-major
        self.Ac, self.Bc, self.Cc, self.Dc = (np.asarray(m, dtype=float) for m in (K.A, K.B, K.C, K.D))
        self.names = list(K.input_labels)

    def numpy_loop(self, n_s: int) -> np.ndarray:
        x, xc = np.zeros(self.Ad.shape[0]), np.zeros(self.Ac.shape[0])
        X, U = np.empty((x.size, n_s)), np.empty(n_s)
        inp = np.zeros(len(self.names))
        sens = [i for i, n in enumerate(self.names) if n != "target"]
        inp[self.names.index("target")] = TARGET
        for s in range(n_s):
            inp[sens] = self.c_sens @ x
            u = min(max(float((self.Cc @ xc + self.Dc @ inp)[0]), -TORQUE_MAX), TORQUE_MAX)
            xc = self.Ac @ xc + self.Bc @ inp
            X[:, s], U[s] = x, u
            x = self.Ad @ x + self.Bd * u
        return self.outputs(X, U)

    def outputs(self, X, U) -> np.ndarray:
        Y = self.CX @ X + self.CU[:, None] * U[None, :]  # (n_sub * n_out, n_s)
        return Y.reshape(self.n_sub, len(OUTPUTS), -1).transpose(1, 2, 0).reshape(len(OUTPUTS), -1)

    def iosys(self, K):
        """Lifted plant and saturated controller as python-control systems, interconnected."""
        labels = [f"{o}_{j}" for j in range(1, self.n_sub + 1) for o in OUTPUTS]
        sensors = [s for s in self.names if s != "target"]
        plant = control.ss(self.Ad, self.Bd[:, None], np.vstack([self.CX, self.c_sens]),
                           np.concatenate([self.CU, np.zeros(len(sensors))])[:, None], self.Ts,
                           inputs=["torque"], outputs=[*labels, *sensors], name="lifted")
        Ac, Bc, Cc, Dc = self.Ac, self.Bc, self.Cc, self.Dc
        ctrl = control.nlsys(lambda t, x, u, p: Ac @ x + Bc @ u,
                             lambda t, x, u, p: np.clip(Cc @ x + Dc @ u, -TORQUE_MAX, TORQUE_MAX),
                             dt=self.Ts, inputs=self.names, outputs=["torque"], states=Ac.shape[0], name="lqg")
        loop = control.interconnect([plant, ctrl], inputs=["target"], outputs=labels, name="loop")

        def run(n_s):
            res = control.input_output_response(loop, np.arange(n_s) * self.Ts, TARGET)
            Y = np.asarray(res.outputs)  # (n_sub * n_out, n_s), step-major
            return Y.reshape(self.n_sub, len(OUTPUTS), -1).transpose(1, 2, 0).reshape(len(OUTPUTS), -1)
        return run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=7, help="paired rounds (default 7)")
    ap.add_argument("--interconnect", action="store_true", help="also the 30 000-step interconnect baseline")
    args = ap.parse_args()
    print("== bench_closed_loop: LQG on the full 64-element arm, 3 s at 1 kHz (dt = 1e-4) ==")
    print(machine_info())
    arm = dataclasses.replace(fc.load_arm(fc.bundled_model(), elements=ELEMENTS),
                              damping=fc.Damping(modal_ratio=(DAMPING,)))
    fe = fc.assemble(arm)
    modes = fc.modal_analysis(fe)
    spec = dataclasses.replace(arm.controls["lqg"], t_end=T_END, noise_std=(0.0,))
    K = fc.design_controller(fe, spec, modes).controller
    lifted = Lifted(fe, modes, K)
    n_s = round(T_END / lifted.Ts)
    print(f"model      {fe.n_elements} elements, {2 * fe.n_dof} states; controller {K.nstates} states, "
          f"inputs {list(K.input_labels)}, Ts = {lifted.Ts:g} s, {n_s} samples, {n_s * lifted.n_sub} steps")

    def flex(scheme):
        r = fc.simulate_closed_loop(fe, K, T_END, DT, target=TARGET, torque_max=TORQUE_MAX, modes=modes,
                                    scheme=scheme, outputs=OUTPUTS)  # the two outputs the baselines give
        return np.array([r.y[o][1:] for o in OUTPUTS])

    calls = {"flexctrl exact": lambda: flex("exact"), "flexctrl newmark": lambda: flex("newmark"),
             "hand-lifted numpy loop": lambda: lifted.numpy_loop(n_s),
             "lifted plant, input_output_response": lambda run=lifted.iosys(K): run(n_s)}
    flex("exact")  # warm-up
    rows = paired(calls, args.rounds, budget_s=60.0)
    if args.interconnect:
        rows.update({k: v for k, v in paired({"flexctrl exact": lambda: flex("exact"),
                                               "interconnect at 1e-4 (30 000 steps)": interconnect_run(fe, modes, K)},
                                              2, budget_s=60.0).items() if k != "flexctrl exact"})
    ref = rows["flexctrl exact"]["result"]
    print(f"\n{'row':<40} {'median [s]':>11} {'/ flexctrl exact':>17} {'hub err':>9} {'tip err':>9}")
    for name, row in rows.items():
        Y = row["result"]
        errs = [rel_err(Y[i], ref[i]) for i in range(len(OUTPUTS))]
        print(f"{name:<40} {fmt_time(row['median']):>11} {row['ratio']:>16.2f}x {errs[0]:>9.1e} {errs[1]:>9.1e}"
              f"   ({row['pairs']} pairs)")
    ratio = rows["hand-lifted numpy loop"]["ratio"]
    print(f"\nflexctrl exact vs the hand-lifted numpy loop: {ratio:.2f}x (paired median; issue 14 asks >= 2x): "
          f"{'PASS' if ratio >= 2 else 'FAIL'}")


def interconnect_run(fe, modes, K):
    """The older baseline: plant discretised at 1e-4, the 1 kHz controller run at 1e-4 with a hold."""
    P = fc.plant(fe, fe.n_dof - 1, list(OUTPUTS), modes=modes, dt=DT)
    Ac, Bc, Cc, Dc = (np.asarray(m, dtype=float) for m in (K.A, K.B, K.C, K.D))
    n_sub, nc = round(float(K.dt) / DT), Ac.shape[0]

    def sample(t):
        return round(t / DT) % n_sub == 0

    def command(x, u):
        return np.clip(Cc @ x[:nc] + Dc @ u, -TORQUE_MAX, TORQUE_MAX)

    ctrl = control.nlsys(lambda t, x, u, p: np.concatenate([Ac @ x[:nc] + Bc @ u, command(x, u)]) if sample(t) else x,
                         lambda t, x, u, p: command(x, u) if sample(t) else x[nc:], dt=DT,
                         inputs=list(K.input_labels), outputs=["torque"], states=nc + 1, name="held")
    loop = control.interconnect([P, ctrl], inputs=["target"], outputs=list(OUTPUTS), name="loop")

    def run():
        res = control.input_output_response(loop, np.arange(round(T_END / DT) + 1) * DT, TARGET)
        return np.asarray(res.outputs)[:, 1:]
    return run


if __name__ == "__main__":
    main()
