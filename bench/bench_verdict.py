"""Benchmark: the full-order closed-loop verdict and ζ*, structured against the dense eigen-solve.

The bundled LQG of ``models/bazezew_pinpin.toml`` (rigid + 6 modes, 2nd-order
roll-off, 1 kHz, 16 controller states) closed around every FE mode of the
undamped arm, 64 ... 1024 elements (258 ... 4114 loop states), same run, BLAS
threads pinned, each baseline paired with a flexctrl call (median of the
per-pair ratios):

- flexctrl: ``closed_loop_verdict(fe, K, modes=modes)`` (the structured
  solve: the controller and low modes densely, every other mode's pole pair
  from its scalar characteristic equation), from the FE model and its modes.
- the strongest baseline a user would write: ``scipy.linalg.eigvals`` of the
  assembled closed-loop matrix (eigenvalues only, no verdict; the matrix is
  built outside the timing), and python-control ``feedback(P, K, 1).poles()``
  on the same discrete plant (up to ``--control-max`` elements);
- flexctrl's own dense verdict (``method="dense"``: balanced ``eig`` with left
  and right vectors, the test oracle).

Agreement: the largest distance between matched poles of the structured and
the dense solve, and whether the verdict strings agree.  Then ζ* (damping
margin), structured against the dense bisection up to ``--margin-max``
elements, and ``flexctrl control MODEL --design lqg --elements N --json`` end
to end (a fresh process, one BLAS thread) at 512 and 1024 elements.

Run:  python bench/bench_verdict.py [--quick] [--rounds 3]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import scipy.linalg as la
from scipy.optimize import linear_sum_assignment

import flexctrl as fc
from flexctrl.loop import full_order_loop
from flexctrl.modal_loop import loop_spectrum, modal_loop
from flexctrl.stability import closed_loop_verdict, damping_margin

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _benchutil import fmt_time, machine_info, paired  # noqa: E402

SIZES = (64, 128, 256, 512, 1024)
QUICK_SIZES = (64, 256, 1024)
ROOT = Path(__file__).resolve().parent.parent


def python_control_loop(fe, modes, K):
    """python-control's closed loop of the same discrete full plant and the controller's feedback part."""
    import control

    P = fc.plant(fe, fe.n_dof - 1, ["hub_angle"], modes=modes, dt=K.dt)
    Kfb = control.ss(K.A, np.asarray(K.B)[:, [0]], K.C, np.asarray(K.D)[:, [0]], K.dt)
    return lambda: control.feedback(P, Kfb, sign=1).poles()


def end_to_end(elements: int, runs: int) -> float:
    """Median wall time of ``flexctrl control`` in a fresh process with one BLAS thread."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1",
           "MKL_NUM_THREADS": "1"}
    argv = [sys.executable, "-m", "flexctrl.cli", "control", str(fc.bundled_model()), "--design", "lqg",
            "--elements", str(elements), "--json"]
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        subprocess.run(argv, env=env, capture_output=True, check=False)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="sizes 64, 256, 1024 only")
    ap.add_argument("--rounds", type=int, default=3, help="paired rounds (default 3)")
    ap.add_argument("--control-max", type=int, default=512, help="largest mesh for python-control (default 512)")
    ap.add_argument("--margin-max", type=int, default=128, help="largest mesh for the dense zeta* (default 128)")
    ap.add_argument("--runs", type=int, default=2, help="end-to-end runs per size (default 2)")
    args = ap.parse_args()
    print("== bench_verdict: full-order verdict, structured vs dense eigen-solves (bundled LQG, undamped arm) ==")
    print(machine_info())
    print(f"{'elements':>8} {'states':>6} {'structured':>10} {'eigvals':>9} {'ratio':>6} {'control':>9} {'ratio':>6} "
          f"{'dense':>8} {'ratio':>6} {'core':>5} {'max |dz|':>9} verdict")
    for n in (QUICK_SIZES if args.quick else SIZES):
        arm = fc.load_arm(fc.bundled_model(), elements=n)
        fe = fc.assemble(arm)
        modes = fc.modal_analysis(fe, method="dense")
        K = fc.design_controller(fe, dataclasses.replace(arm.controls["lqg"], verify_elements=None), modes).controller
        A = full_order_loop(fe, K, modes=modes).A
        calls = {"structured": lambda: closed_loop_verdict(fe, K, modes=modes, method="structured"),
                 "eigvals": lambda: la.eigvals(A)}
        if n <= args.control_max:
            calls["control"] = python_control_loop(fe, modes, K)
        calls["dense"] = lambda: closed_loop_verdict(fe, K, modes=modes, method="dense")
        r = paired(calls, args.rounds, budget_s=60.0)
        s, d = r["structured"]["result"], r["dense"]["result"]
        dist = np.abs(d.poles[:, None] - s.poles[None, :])
        rows, cols = linear_sum_assignment(dist)
        core_modes = int(loop_spectrum(modal_loop(fe, K, modes)).core.sum())
        ctrl = (f"{fmt_time(r['control']['median']):>9} {r['control']['ratio']:>5.1f}x" if "control" in r
                else f"{'-':>9} {'-':>6}")
        print(f"{n:>8} {A.shape[0]:>6} {fmt_time(r['structured']['median']):>10} "
              f"{fmt_time(r['eigvals']['median']):>9} {r['eigvals']['ratio']:>5.1f}x {ctrl} "
              f"{fmt_time(r['dense']['median']):>8} {r['dense']['ratio']:>5.1f}x {core_modes:>5} "
              f"{dist[rows, cols].max():>9.1e} {s.stability}/{d.stability} ({r['structured']['pairs']} pairs)")
    print("\nzeta* (damping margin, rtol 1 %):")
    for n in (QUICK_SIZES if args.quick else SIZES):
        arm = fc.load_arm(fc.bundled_model(), elements=n)
        fe = fc.assemble(arm)
        modes = fc.modal_analysis(fe, method="dense")
        K = fc.design_controller(fe, dataclasses.replace(arm.controls["lqg"], verify_elements=None), modes).controller
        calls = {"structured": lambda: damping_margin(fe, K, modes=modes, method="structured")}
        if n <= args.margin_max:
            calls["dense"] = lambda: damping_margin(fe, K, modes=modes, method="dense")
        r = paired(calls, 2 if n > args.margin_max else args.rounds, budget_s=60.0)
        line = f"{n:>8} el: structured {fmt_time(r['structured']['median'])} s, zeta* = {r['structured']['result']:.4g}"
        if "dense" in r:
            line += (f"; dense bisection {fmt_time(r['dense']['median'])} s ({r['dense']['ratio']:.1f}x), "
                     f"zeta* = {r['dense']['result']:.4g}")
        print(line)
    print("\nflexctrl control MODEL --design lqg --elements N --json, end to end (fresh process, 1 BLAS thread):")
    for n in (512, 1024):
        print(f"{n:>8} el: {end_to_end(n, args.runs):.2f} s (median of {args.runs}; targets 5 s / 15 s)")


if __name__ == "__main__":
    main()
