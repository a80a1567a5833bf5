"""Benchmark: one MPC sample (QP update + warm start + solve) by solver and form, and python-control's MPC.

Problem (issue 22): the bundled arm ``models/bazezew_pinpin.toml`` on 32
elements with 0.1 % modal damping, the bundled LQR weights, prediction model
rigid + 6 modes, horizon N = 50 at 1 kHz, |τ| ≤ 1 N m, |τ̇| ≤ 50 N m/s
(optionally a soft tip-deflection bound), full state.  The problem sequence is
one closed-loop 0.5 rad move: :class:`flexctrl.mpc.MPCController` (as shipped)
drives the full 32-element modal plant, sampled exactly, and the
``(e_0, u_prev)`` of every sample is recorded.  Every variant then solves the
same sequence, each warm-starting from its own previous solution where the
solver can:

- ``flexctrl``: :meth:`MPCController.solve` as shipped (PIQP's dense solver on the condensed QP);
- ``flexctrl-osqp``: the same with ``qp_solver="osqp"`` (OSQP on the condensed QP, shifted warm start);
- ``osqp-sparse``: OSQP on the sparse form (states as unknowns, dynamics as equality rows);
- ``piqp-dense`` / ``piqp-sparse``: PIQP (interior point: no warm start);
- ``proxsuite-dense`` / ``proxsuite-sparse``: ProxSuite's ProxQP, warm-started with the shifted solution
  (sparse: opt-in with ``--proxsuite-sparse``, ~100 ms a sample).

Pairing: at every sample all variants solve in turn (the order rotates with
the sample), so load on this shared machine hits them alike; the ratio is the
median over samples of ``t_variant / t_flexctrl``.  Both wall time
(``perf_counter``) and the thread's CPU time (``thread_time``) are recorded:
on a loaded 2-core box the wall-time tail is the scheduler's (the process is
descheduled mid-solve), the CPU-time tail is the algorithm's.  Accuracy: the
largest ``|u_0 − u_0*|`` over the sequence against a tight PIQP solve
(1e-10), untimed.

The user's baseline: python-control's ``control.optimal.solve_ocp`` (what
``create_mpc_iosystem`` calls at each sample) on the same QP — the plant
augmented with the last torque so the rate bound is a trajectory
constraint, the same stage, terminal (DARE) cost and bounds — at a few
samples of the sequence, paired with ``flexctrl`` at the same samples.

With ``--blocks`` the horizon is move-blocked (10 single samples, then blocks growing by 1.3 up to 200, as
in tests/test_mpc.py); the sparse forms (14 N states as unknowns) are then left out and the accuracy
yardstick is the condensed QP by PIQP at 1e-10 without the shortcut.  ``--settle``: the settling table of
issue 22's move (LQR unclipped / clipped / MPC by horizon and blocking), docs/export-notes.md.

Run:  taskset -c 0 python bench/bench_mpc.py [--samples 3000] [--rounds 2] [--ocp-samples 5] [--tip 0.02]
      taskset -c 0 python bench/bench_mpc.py --horizon 2000 --blocks --rate 200 --tip 0.045 --tip-weight 1e3 \
            --slack-weight 1e6 --tip-stride 5 --ocp-samples 0
      python bench/bench_mpc.py --settle
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp

import flexctrl as fc
from flexctrl.design import lqr_weights
from flexctrl.model import Damping
from flexctrl.mpc import growing_move_blocks, mpc_controller
from flexctrl.plant import plant

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _benchutil import machine_info  # noqa: E402

EPS = 1e-6  # absolute and relative tolerance given to every solver (their residual norms differ; accuracy is reported)


class Condensed:
    """The condensed QP's data from the public :meth:`MPCController.qp` / ``bounds``: ``min ½zᵀPz + (q0 + F e0)ᵀz``."""

    def __init__(self, m):
        n = m.plant.nstates
        base = m.qp(np.zeros(n), 0.0)
        self.m, self.N = m, m.horizon
        self.P, self.G, self.q0 = base["P"], base["G"], base["q"]
        self.F = np.column_stack([m.qp(np.eye(n)[i], 0.0)["q"] - self.q0 for i in range(n)])

    def data(self, e0, u_prev):
        lo, hi = self.m.bounds(e0, u_prev)
        return self.q0 + self.F @ e0, lo, hi

    def shift(self, z):
        return self.m.shifted(z)


class Sparse:
    """The same QP with the states as unknowns: ``w = [x_1 … x_N, u_0 … u_{N−1}, s]``.

    Rows: dynamics ``x_k − A x_{k−1} − B u_{k−1} = 0`` (``A e0`` on the right of the first) and, with move
    blocking, ``u_k = u_{k−1}`` inside a block; then rate ``u_k − u_{k−1}`` on every sample, then (soft tip)
    ``±δ_k − s ≤ δ_max`` on the MPC's tip grid; the torque and slack bounds are bounds on ``w``.
    """

    def __init__(self, m, Q, R):
        A, B = np.asarray(m.plant.A), np.asarray(m.plant.B)
        n, N = A.shape[0], m.horizon
        self.n, self.N, self.A, self.m = n, N, A, m
        soft = m.tip_deflection_max is not None
        ns = 1 if soft else 0
        self.nx, self.ns = n * N, ns
        Z = sp.csc_matrix
        self.P = 2 * sp.block_diag([*[Z(Q)] * (N - 1), Z(m.S), R[0, 0] * sp.eye(N), Z((ns, ns))], format="csc")
        self.c = np.concatenate([np.zeros(self.nx + N), np.full(ns, m.slack_weight)])
        diff = (sp.eye(N) - sp.eye(N, k=-1)).tocsr()
        starts = set(np.cumsum([0, *m.blocks[:-1]]).tolist())
        held = [k for k in range(1, N) if k not in starts]
        self.Aeq = sp.vstack([sp.hstack([sp.eye(self.nx) - sp.kron(sp.eye(N, k=-1), A), -sp.kron(sp.eye(N), Z(B)),
                                         Z((self.nx, ns))]),
                              sp.hstack([Z((len(held), self.nx)), diff[held], Z((len(held), ns))])], format="csc")
        self.n_eq = self.Aeq.shape[0]
        rows = [sp.hstack([Z((N, self.nx)), diff, Z((N, ns))])]
        dm = m.torque_rate_max * m.plant.dt if m.torque_rate_max is not None else np.inf
        self.h_l, self.h_u = [np.full(N, -dm)], [np.full(N, dm)]
        if soft:
            d = np.asarray(m.plant.C)[m.plant.output_labels.index("tip_deflection")]
            dx = sp.kron(sp.eye(N), Z(d[None])).tocsr()[m.tip_points - 1]
            nt = len(m.tip_points)
            ones = Z(np.ones((nt, 1)))
            rows += [sp.hstack([dx, Z((nt, N)), -ones]), sp.hstack([-dx, Z((nt, N)), -ones])]
            self.h_l += [np.full(2 * nt, -np.inf)]
            self.h_u += [np.full(2 * nt, m.tip_deflection_max)]
        self.Gin = sp.vstack(rows, format="csc")
        self.h_l, self.h_u = np.concatenate(self.h_l), np.concatenate(self.h_u)
        tm = m.torque_max
        self.x_l = np.concatenate([np.full(self.nx, -np.inf), np.full(N, -tm), np.zeros(ns)])
        self.x_u = np.concatenate([np.full(self.nx, np.inf), np.full(N, tm), np.full(ns, np.inf)])

    def data(self, e0, u_prev):
        b = np.zeros(self.n_eq)
        b[:self.n] = self.A @ e0
        h_l, h_u = self.h_l.copy(), self.h_u.copy()
        h_l[0] += u_prev
        h_u[0] += u_prev
        return b, h_l, h_u

    def u0(self, w):
        return float(w[self.nx])

    def shift(self, w):
        n, nx, N = self.n, self.nx, self.N
        x, u, s = w[:nx], w[nx:nx + N], w[nx + N:]
        return np.concatenate([x[n:], x[-n:], u[1:], u[-1:], s])


def osqp_settings(**extra):
    return {"verbose": False, "warm_starting": True, "polishing": False, "max_iter": 4000, "eps_abs": EPS,
            "eps_rel": EPS, **extra}


class FlexctrlStep:
    name = "flexctrl"

    def __init__(self, m, name="flexctrl"):
        self.m, self.name = m, name

    def reset(self):
        self.m.reset()

    def __call__(self, e0, u_prev):
        z, _ = self.m.solve(e0, u_prev)
        return float(z[0]) if z is not None else np.nan


class OSQPSparse:
    name = "osqp-sparse"

    def __init__(self, s: Sparse, settings):
        import osqp

        self.s = s
        nw = s.P.shape[0]
        self.M = sp.vstack([s.Aeq, s.Gin, sp.eye(nw)], format="csc")
        self.solver = osqp.OSQP()
        b, h_l, h_u = s.data(np.zeros(s.n), 0.0)
        self.solver.setup(P=sp.triu(s.P, format="csc"), q=s.c, A=self.M, l=self._l(b, h_l), u=self._u(b, h_u),
                          **settings)
        self.w = None

    def _l(self, b, h_l):
        return np.concatenate([b, h_l, self.s.x_l])

    def _u(self, b, h_u):
        return np.concatenate([b, h_u, self.s.x_u])

    def reset(self):
        self.w = None

    def __call__(self, e0, u_prev):
        b, h_l, h_u = self.s.data(e0, u_prev)
        self.solver.update(l=self._l(b, h_l), u=self._u(b, h_u))
        if self.w is not None:
            self.solver.warm_start(x=self.s.shift(self.w))
        res = self.solver.solve()
        if res.info.status not in ("solved", "solved inaccurate"):
            return np.nan
        self.w = res.x
        return self.s.u0(res.x)


class PIQPDense:
    name = "piqp-dense"

    def __init__(self, c: Condensed, eps=EPS):
        import piqp

        self.c, self.piqp = c, piqp
        self.solver = piqp.DenseSolver()
        self.solver.settings.eps_abs, self.solver.settings.eps_rel = eps, eps
        q, lo, hi = c.data(np.zeros(c.F.shape[1]), 0.0)
        self.solver.setup(c.P, q, None, None, c.G, lo, hi)

    def reset(self):
        pass

    def __call__(self, e0, u_prev):
        q, lo, hi = self.c.data(e0, u_prev)
        self.solver.update(c=q, h_l=lo, h_u=hi)
        if self.solver.solve() != self.piqp.PIQP_SOLVED:
            return np.nan
        return float(self.solver.result.x[0])


class PIQPSparse:
    name = "piqp-sparse"

    def __init__(self, s: Sparse):
        import piqp

        self.s, self.piqp = s, piqp
        self.solver = piqp.SparseSolver()
        self.solver.settings.eps_abs, self.solver.settings.eps_rel = EPS, EPS
        b, h_l, h_u = s.data(np.zeros(s.n), 0.0)
        self.solver.setup(s.P, s.c, s.Aeq, b, s.Gin, h_l, h_u, s.x_l, s.x_u)

    def reset(self):
        pass

    def __call__(self, e0, u_prev):
        b, h_l, h_u = self.s.data(e0, u_prev)
        self.solver.update(b=b, h_l=h_l, h_u=h_u)
        if self.solver.solve() != self.piqp.PIQP_SOLVED:
            return np.nan
        return self.s.u0(self.solver.result.x)


class ProxDense:
    name = "proxsuite-dense"

    def __init__(self, c: Condensed):
        from proxsuite import proxqp

        self.c, self.proxqp = c, proxqp
        n, m = c.P.shape[0], c.G.shape[0]
        self.qp = proxqp.dense.QP(n, 0, m)
        self.qp.settings.eps_abs, self.qp.settings.eps_rel = EPS, EPS
        q, lo, hi = c.data(np.zeros(c.F.shape[1]), 0.0)
        self.qp.init(c.P, q, None, None, c.G, lo, hi)
        self.z = None

    def reset(self):
        self.z = None

    def __call__(self, e0, u_prev):
        q, lo, hi = self.c.data(e0, u_prev)
        self.qp.update(g=q, l=np.maximum(lo, -1e20), u=np.minimum(hi, 1e20))
        if self.z is None:
            self.qp.solve()
        else:
            self.qp.solve(self.c.shift(self.z), None, None)
        if self.qp.results.info.status != self.proxqp.PROXQP_SOLVED:
            return np.nan
        self.z = np.array(self.qp.results.x)
        return float(self.z[0])


class ProxSparse:
    name = "proxsuite-sparse"

    def __init__(self, s: Sparse):
        from proxsuite import proxqp

        self.s, self.proxqp = s, proxqp
        nw = s.P.shape[0]
        self.C = sp.vstack([s.Gin, sp.eye(nw)], format="csc")
        self.qp = proxqp.sparse.QP(nw, s.Aeq.shape[0], self.C.shape[0])
        self.qp.settings.eps_abs, self.qp.settings.eps_rel = EPS, EPS
        b, lo, hi = self._data(np.zeros(s.n), 0.0)
        self.qp.init(s.P, s.c, s.Aeq, b, self.C, lo, hi)
        self.w = None

    def _data(self, e0, u_prev):
        b, h_l, h_u = self.s.data(e0, u_prev)
        big = 1e20
        return (b, np.maximum(np.concatenate([h_l, self.s.x_l]), -big),
                np.minimum(np.concatenate([h_u, self.s.x_u]), big))

    def reset(self):
        self.w = None

    def __call__(self, e0, u_prev):
        b, lo, hi = self._data(e0, u_prev)
        self.qp.update(b=b, l=lo, u=hi)
        if self.w is None:
            self.qp.solve()
        else:
            self.qp.solve(self.s.shift(self.w), None, None)
        if self.qp.results.info.status != self.proxqp.PROXQP_SOLVED:
            return np.nan
        self.w = np.array(self.qp.results.x)
        return self.s.u0(self.w)


def build(args):
    """The arm (32 elements, 0.1 % modal damping), its modes, the shipped MPC and the bundled LQR's weights."""
    arm = fc.load_arm(fc.bundled_model())
    spec = arm.controls["lqr"]
    arm = dataclasses.replace(arm, elements=32, damping=Damping(modal_ratio=(1e-3,)))
    fe = fc.assemble(arm)
    modes = fc.modal_analysis(fe, method="dense")
    weights = {**spec.weights, **({"tip_position": args.tip_weight} if args.tip_weight is not None else {})}
    blocks = growing_move_blocks(args.horizon) if args.blocks else None
    kw = dict(sample_time=1e-3, horizon=args.horizon, weights=weights, torque_max=1.0,
              torque_rate_max=args.rate, tip_deflection_max=args.tip, modes=modes, slack_weight=args.slack_weight,
              move_blocks=blocks, tip_stride=args.tip_stride, shortcut=not args.no_shortcut)
    m = mpc_controller(fe, 6, **kw)
    Q, R = lqr_weights(fe, 6, modes=modes, **weights)
    m_osqp = mpc_controller(fe, 6, **kw, qp_solver="osqp", settings=args.osqp)
    return fe, modes, m, m_osqp, Q, R, kw


def record_sequence(fe, modes, m, samples, target=0.5):
    """(e0, u_prev) of a closed-loop move: the shipped MPC on the full modal plant of ``fe``, sampled exactly."""
    full = plant(fe, fe.n_dof - 1, ["hub_angle"], dt=m.plant.dt, modes=modes)
    A, B = np.asarray(full.A), np.asarray(full.B)[:, 0]
    pick = [list(full.state_labels).index(s) for s in m.plant.state_labels]
    x = np.zeros(full.nstates)
    m.reset()
    seq, torques = [], []
    for _ in range(samples):
        e0 = x[pick].copy()
        e0[m.plant.state_labels.index("rigid_angle")] -= target
        seq.append((e0, m.u_prev))
        u = m.step(x[pick], target)
        torques.append(u)
        x = A @ x + B * u
    m.reset()
    return seq, np.array(torques), x[pick]


def paired_run(variants, seq, rounds):
    """Wall and CPU seconds per sample and variant, and the first torques; variants alternate within each sample."""
    names = [v.name for v in variants]
    wall = {k: [] for k in names}
    cpu = {k: [] for k in names}
    u0 = {k: np.empty(len(seq)) for k in names}
    for _ in range(rounds):
        for v in variants:
            v.reset()
        for i, (e0, u_prev) in enumerate(seq):
            for j in range(len(variants)):
                v = variants[(i + j) % len(variants)]
                c0, t0 = time.thread_time(), time.perf_counter()
                u = v(e0, u_prev)
                t1, c1 = time.perf_counter(), time.thread_time()
                wall[v.name].append(t1 - t0)
                cpu[v.name].append(c1 - c0)
                u0[v.name][i] = u
    return wall, cpu, u0


def ocp_baseline(m, Q, R, seq, picks, settings):
    """python-control's solve_ocp on the same QP at the samples ``picks``: seconds and first torques."""
    import control
    import control.optimal as opt
    from scipy.optimize import LinearConstraint

    A, B = np.asarray(m.plant.A), np.asarray(m.plant.B)
    n, N, dt = A.shape[0], m.horizon, m.plant.dt
    # state [e; u_{k−1}], input u_k: the rate bound is a linear constraint on (state, input)
    Aa = np.block([[A, np.zeros((n, 1))], [np.zeros((1, n + 1))]])
    Ba = np.vstack([B, [[1.0]]])
    sys_a = control.ss(Aa, Ba, np.eye(n + 1), 0, dt)
    Qa = np.zeros((n + 1, n + 1))
    Qa[:n, :n] = Q
    Sa = np.zeros((n + 1, n + 1))
    Sa[:n, :n] = m.S
    cost = opt.quadratic_cost(sys_a, Qa, R)
    terminal = opt.quadratic_cost(sys_a, Sa, 0)
    dm = m.torque_rate_max * dt
    row = np.zeros((1, n + 2))
    row[0, n], row[0, n + 1] = -1.0, 1.0
    constraints = [opt.input_range_constraint(sys_a, [-m.torque_max], [m.torque_max]),
                   (LinearConstraint, row, [-dm], [dm])]
    timepts = np.arange(N + 1) * dt
    times, u0 = [], []
    for i in picks:
        e0, u_prev = seq[i]
        start = time.perf_counter()
        res = opt.solve_ocp(sys_a, timepts, np.concatenate([e0, [u_prev]]), cost, constraints,
                            terminal_cost=terminal, print_summary=False, **settings)
        times.append(time.perf_counter() - start)
        u0.append(float(np.atleast_2d(res.inputs)[0, 0]) if res.success else np.nan)
    return np.array(times), np.array(u0)


def tight_condensed_reference(fe, kw, seq):
    """u_0 of the condensed QP by PIQP at 1e-10, no shortcut (untimed): the yardstick where the sparse form is too big."""
    m = mpc_controller(fe, 6, **{**kw, "shortcut": False}, settings={"eps_abs": 1e-10, "eps_rel": 1e-10,
                                                                      "max_iter": 500})
    return np.array([(lambda z: float(z[0]) if z is not None else np.nan)(m.solve(e0, u_prev)[0])
                     for e0, u_prev in seq])


def tight_reference(s: Sparse, seq):
    """u_0 of a sparse PIQP solve at 1e-11 for every sample (untimed): the accuracy yardstick.

    Sparse, not condensed: on the condensed Hessian PIQP's interior point loses ~1e-5 near the torque bound
    whatever its tolerance (measured: 2.5e-5 N m at 1e-6 … 1e-10), the sparse form agrees with OSQP to 1e-8.
    """
    ref = PIQPSparse(s)
    ref.solver.settings.eps_abs, ref.solver.settings.eps_rel = 1e-11, 1e-12
    return np.array([ref(e0, u_prev) for e0, u_prev in seq])


def stats_ms(t):
    t = np.asarray(t) * 1e3
    return np.median(t), np.percentile(t, 99), np.max(t)


def report(wall, cpu, u0, u_ref, base="flexctrl"):
    print(f"{'variant':18s} {'wall median/p99/max [ms]':>27s} {'cpu median/p99/max [ms]':>26s}"
          f" {'ratio med':>9s} {'ratio p99':>9s} {'max|u0-u0*|':>12s} {'failed':>6s} {'descheduled':>11s}")
    base_w = np.asarray(wall[base])
    for name in wall:
        w, c = np.asarray(wall[name]), np.asarray(cpu[name])
        ratio = statistics.median(w / base_w)
        err = np.nanmax(np.abs(u0[name] - u_ref))
        print(f"{name:18s} {'%7.3f %7.3f %7.3f' % stats_ms(w):>27s} {'%7.3f %7.3f %7.3f' % stats_ms(c):>26s}"
              f" {ratio:9.2f} {np.percentile(w, 99) / np.percentile(base_w, 99):9.2f} {err:12.2e}"
              f" {int(np.sum(~np.isfinite(u0[name]))):6d} {np.mean(w - c > 5e-4):11.2%}")


def settling_table(tip_weights=(100.0, 1e3, 1e4)):
    """Issue 22's move (32 elements, 0.1 % damping, state measured, 200 N m/s, tip bound 45 mm, rho 1e6 1/m):
    settling and residual of the LQR unclipped and clipped at 1 N m and of the MPC by horizon and blocking."""
    from flexctrl.design import design_controller
    from flexctrl.workflows import verify_move

    arm = fc.load_arm(fc.bundled_model())
    spec = arm.controls["lqr"]
    fe = fc.verification_model(arm, spec)
    modes = fc.modal_analysis(fe, method="dense")
    judged = fc.assemble(spec.declared_arm(fe.arm))
    jm = fc.modal_analysis(judged, method="dense")
    print(f"{'weights tip_position':>20s} {'controller':34s} {'settle [s]':>10s} {'residual rms [m]':>16s} "
          f"{'peak defl [m]':>13s} {'QP p99 [ms]':>11s} {'run [s]':>7s}")
    for tw in tip_weights:
        w = {**spec.weights, "tip_position": tw}
        for label, tm in (("LQR unclipped", 1e6), ("LQR clipped 1 N m", 1.0)):
            s_ = dataclasses.replace(spec, weights=w, torque_max=tm)
            c, met = verify_move(judged, design_controller(fe, s_, modes).controller, s_, jm)
            print(f"{tw:20g} {label:34s} {met.settling_time_s:10.3f} {met.residual_tip_rms_m:16.2e} "
                  f"{met.peak_tip_deflection_m:13.4f}")
        for N, blocks in ((50, None), (500, growing_move_blocks(500)), (1000, growing_move_blocks(1000)),
                          (2000, growing_move_blocks(2000))):
            start = time.perf_counter()
            m = mpc_controller(fe, 6, sample_time=1e-3, horizon=N, weights=w, torque_max=1.0, torque_rate_max=200.0,
                               tip_deflection_max=0.045, slack_weight=1e6, modes=modes, move_blocks=blocks,
                               tip_stride=None if blocks is None else 5)
            c, met = verify_move(judged, m, dataclasses.replace(spec, weights=w, design="mpc"), jm)
            label = f"MPC N={N}" + (f", {len(m.blocks)} blocks" if blocks else "") + f", fb {m.fallback_samples}"
            print(f"{tw:20g} {label:34s} {met.settling_time_s:10.3f} {met.residual_tip_rms_m:16.2e} "
                  f"{met.peak_tip_deflection_m:13.4f} {m.solve_time_summary()['p99']:11.2f} "
                  f"{time.perf_counter() - start:7.1f}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--samples", type=int, default=3000, help="closed-loop samples (1 kHz)")
    ap.add_argument("--rounds", type=int, default=2, help="passes over the sequence")
    ap.add_argument("--horizon", type=int, default=50)
    ap.add_argument("--rate", type=float, default=50.0, help="torque-rate bound [N m/s]")
    ap.add_argument("--tip", type=float, default=None, help="soft tip-deflection bound [m] (default: none)")
    ap.add_argument("--tip-weight", type=float, default=None, help="LQR tip_position weight (default: bundled 100)")
    ap.add_argument("--slack-weight", type=float, default=1e4, help="exact-penalty weight [1/m]")
    ap.add_argument("--tip-stride", type=int, default=None, help="deflection grid [samples] (default ceil(N/400))")
    ap.add_argument("--blocks", action="store_true", help="move blocking: 10 single samples, then x1.3 up to 200")
    ap.add_argument("--no-shortcut", action="store_true", help="solve every QP (no unconstrained shortcut)")
    ap.add_argument("--ocp-samples", type=int, default=5, help="samples solved by python-control (0: skip)")
    ap.add_argument("--alt-osqp", type=json.loads, default=None,
                    help='add the shipped MPC on OSQP with these settings as "flexctrl-osqp-alt", JSON')
    ap.add_argument("--proxsuite-sparse", action="store_true", help="add ProxSuite sparse (slow: use --samples 300)")
    ap.add_argument("--only", default=None, help="comma-separated variant names")
    ap.add_argument("--osqp", type=json.loads, default={}, help='OSQP settings of "flexctrl-osqp", JSON')
    ap.add_argument("--settle", action="store_true", help="only the settling table of issue 22's move")
    args = ap.parse_args(argv)
    print(machine_info())
    if args.settle:
        settling_table()
        return
    fe, modes, m, m_osqp, Q, R, kw = build(args)
    seq, torques, x_end = record_sequence(fe, modes, m, args.samples)
    print(f"problem    rigid + 6 modes, N = {args.horizon}, 1 kHz, |u| <= 1 N m, |du/dt| <= {args.rate} N m/s, "
          f"tip bound {args.tip} m; {len(seq)} samples of a 0.5 rad move on 32 elements, 0.1 % damping: "
          f"final hub angle {x_end[0]:.4f} rad, max |u| {np.max(np.abs(torques)):.3f} N m, "
          f"max |du|/dt {np.max(np.abs(np.diff(np.r_[0, torques]))) / 1e-3:.1f} N m/s")
    c = Condensed(m)
    sparse_ok = args.horizon <= 200  # states as unknowns: 14 N of them; at N = 2000 a sample takes seconds
    s = Sparse(m, Q, R) if sparse_ok else None
    variants = [FlexctrlStep(m), FlexctrlStep(m_osqp, "flexctrl-osqp"), PIQPDense(c)]
    if sparse_ok:
        variants += [OSQPSparse(s, osqp_settings()), PIQPSparse(s)]
    try:
        variants.append(ProxDense(c))
    except ImportError:
        print("proxsuite not installed: proxsuite-dense skipped")
    if args.alt_osqp is not None:  # the shipped MPC with other OSQP settings, paired with the default
        variants.append(FlexctrlStep(mpc_controller(fe, 6, **kw, qp_solver="osqp", settings=args.alt_osqp),
                                     "flexctrl-osqp-alt"))
    if args.proxsuite_sparse:  # ~100 ms a sample (58 inner / 13 outer iterations): opt in, on a short sequence
        variants.append(ProxSparse(s))
    if args.only:
        keep = {"flexctrl", "flexctrl-osqp-alt", *args.only.split(",")}
        variants = [v for v in variants if v.name in keep]
    u_ref = tight_reference(s, seq) if sparse_ok else tight_condensed_reference(fe, kw, seq)
    solved = np.mean([m.solve(e0, u_prev)[1] != "unconstrained" for e0, u_prev in seq]) if m.shortcut else 1.0
    m.reset()
    print(f"blocks     {len(m.blocks)} moves over {m.horizon} samples; tip grid {len(m.tip_points)} points; "
          f"QP solved on {solved:.1%} of the samples (the rest: the unconstrained minimiser meets every bound)")
    wall, cpu, u0 = paired_run(variants, seq, args.rounds)
    print(f"timing     {args.rounds} round(s) x {len(seq)} samples, paired per sample; ratio = median of "
          f"t/t_flexctrl; u0* from {'sparse PIQP at 1e-11' if sparse_ok else 'condensed PIQP at 1e-10'}; descheduled = share of samples with wall - cpu > 0.5 ms")
    report(wall, cpu, u0, u_ref)
    if args.ocp_samples and not args.blocks:
        picks = np.linspace(0, len(seq) - 1, args.ocp_samples).astype(int)
        t_ocp, u_ocp = ocp_baseline(m, Q, R, seq, picks, {})
        step = FlexctrlStep(m)
        t_fc = []
        for i in picks:  # the same samples, warm start from the shifted previous sample's solution
            m.reset()
            step(*seq[max(i - 1, 0)])
            start = time.perf_counter()
            step(*seq[i])
            t_fc.append(time.perf_counter() - start)
        err = np.nanmax(np.abs(u_ocp - u_ref[picks]))
        print(f"python-control solve_ocp (SLSQP) at {len(picks)} samples: median {np.median(t_ocp) * 1e3:.1f} ms, "
              f"max {np.max(t_ocp) * 1e3:.1f} ms; flexctrl at the same samples median {np.median(t_fc) * 1e3:.3f} ms;"
              f" ratio {np.median(t_ocp) / np.median(t_fc):.0f}x; max |u0 - u0*| = {err:.2e} N m")


if __name__ == "__main__":
    main()
