"""Benchmark: one sample of the exported C controller against a numpy step, the bundled LQG.

The bundled LQG of ``models/bazezew_pinpin.toml`` (rigid + 6 modes, 2nd-order
roll-off, 16 states, hub encoder, 1 kHz), with integral action (17 states) and
back-calculation anti-windup as a second case.  Target (issue 22): <= 2 µs per
C call.

- flexctrl: ``NAME_step`` of :func:`flexctrl.export.export_c`, compiled with
  ``cc -std=c99 -O2``, called in a C loop over the test vectors (readings of a
  closed-loop run, cycled), timed by ``clock_gettime`` over >= 1e6 calls; best
  and median of the rounds.
- the strongest Python baseline: the closed-loop engine's own step (one
  ``numpy`` matrix-vector product ``[x⁺; u] = [[A, B], [C, D]] [x; u]`` and a
  clip), and :func:`flexctrl.export.saturated_step`, in a Python loop over the
  same readings.  The rounds alternate C and numpy (paired: the ratio is the
  median of per-round ratios).

Run:  python bench/bench_export.py [--rounds 5]
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import flexctrl as fc
from flexctrl.closed_loop import simulate_closed_loop
from flexctrl.workflows import verification_model
from flexctrl.control_law import back_calculation, controller_matrices, saturated_step
from flexctrl.export import export_c

sys.path.insert(0, str(Path(__file__).resolve().parent))
try:
    from _benchutil import machine_info  # noqa: E402
except SystemExit:  # no threadpoolctl: the step is one small matvec, below any BLAS threading; say how it ran
    def machine_info() -> str:
        import os
        return (f"numpy {np.__version__}; threadpoolctl missing, BLAS threads from the environment: "
                f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')} "
                f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}")

BENCH_C = r"""#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "NAME.h"
int main(int argc, char **argv)
{
    long calls = atol(argv[1]), n = 0, k;
    static double ys[100000][NAME_NY > 0 ? NAME_NY : 1], ts[100000];
    char line[1 << 16];
    FILE *f = fopen("test_vectors.csv", "r");
    struct timespec a, b;
    NAME_state s;
    double sum = 0.0;
    int j;
    if (!f || !fgets(line, sizeof line, f)) return 2;
    while (n < 100000 && fgets(line, sizeof line, f)) {
        char *p = line, *e;
        for (j = 0; j < NAME_NY; ++j) { ys[n][j] = strtod(p, &e); p = e + 1; }
        ts[n++] = strtod(p, &e);
    }
    NAME_init(&s);
    clock_gettime(CLOCK_MONOTONIC, &a);
    for (k = 0; k < calls; ++k) sum += NAME_step(&s, ys[k % n], ts[k % n]);
    clock_gettime(CLOCK_MONOTONIC, &b);
    printf("%.6g %.17g\n", ((b.tv_sec - a.tv_sec) * 1e9 + (b.tv_nsec - a.tv_nsec)) / calls, sum);
    return 0;
}
"""


def numpy_engine_step(K, readings, target, torque_max):
    """The closed-loop engine's per-sample arithmetic (flexctrl.closed_loop.simulate_closed_loop's decide)."""
    A, B, C, D = controller_matrices(K)
    n_x = A.shape[0]
    M = np.block([[A, B], [C, D]])
    z = np.zeros(M.shape[1])
    z[-1] = target
    start = time.perf_counter()
    for s in range(readings.shape[1]):
        z[n_x:-1] = readings[:, s]
        nxt = M @ z
        z[:n_x] = nxt[:n_x]
        min(max(float(nxt[-1]), -torque_max), torque_max)
    return (time.perf_counter() - start) / readings.shape[1]


def numpy_saturated_step(K, readings, target, torque_max, aw):
    A, B, C, D = controller_matrices(K)
    x = np.zeros(A.shape[0])
    u = np.zeros(B.shape[1])
    u[-1] = target
    start = time.perf_counter()
    for s in range(readings.shape[1]):
        u[:-1] = readings[:, s]
        x, _, _ = saturated_step(A, B, C, D, x, u, torque_max, aw)
    return (time.perf_counter() - start) / readings.shape[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--calls", type=int, default=2_000_000)
    args = parser.parse_args()
    cc = shutil.which("cc")
    if cc is None:
        sys.exit("bench_export: no C compiler 'cc'")
    print(machine_info())
    print(subprocess.run([cc, "--version"], capture_output=True, text=True).stdout.splitlines()[0])
    arm = fc.load_arm(fc.bundled_model())
    for integral in (None, 1e3):
        spec = dataclasses.replace(arm.controls["lqg"], integral=integral)
        fe = verification_model(arm, spec)
        modes = fc.modal_analysis(fe, method="dense")
        design = fc.design_controller(fe, spec, modes=modes)
        K = design.controller
        run = simulate_closed_loop(fe, K, 2.0, spec.dt, target=spec.target, torque_max=spec.torque_max, modes=modes)
        k_i = None if integral is None else -design.regulator.K[0, -1]
        aw_gain = None if integral is None else 100.0
        aw = None if integral is None else back_calculation(K, aw_gain, integral_gain=k_i)
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "c"
            export_c(K, "lqg", out, torque_max=spec.torque_max, anti_windup_gain=aw_gain, integral_gain=k_i,
                     test_run=run)
            (out / "bench.c").write_text(BENCH_C.replace("NAME", "lqg").replace("lqg_NY", "LQG_NY"))
            subprocess.run([cc, "-std=c99", "-O2", "lqg.c", "bench.c", "-lm", "-o", "bench"], cwd=out, check=True)
            c_ns, np_ns, sat_ns, ratios = [], [], [], []
            for _ in range(args.rounds):
                line = subprocess.run(["./bench", str(args.calls)], cwd=out, capture_output=True, text=True,
                                      check=True).stdout.split()
                c_ns.append(float(line[0]))
                np_ns.append(1e9 * numpy_engine_step(K, run.measurements, spec.target, spec.torque_max))
                sat_ns.append(1e9 * numpy_saturated_step(K, run.measurements, spec.target, spec.torque_max, aw))
                ratios.append(np_ns[-1] / c_ns[-1])
        label = f"LQG {K.nstates} states" + (", integral + anti-windup" if integral else "")
        print(f"\n{label}: {K.nstates} x {K.ninputs} step, {args.calls} C calls a round, {args.rounds} rounds")
        print(f"  C NAME_step            best {min(c_ns):8.1f} ns  median {statistics.median(c_ns):8.1f} ns "
              f"(target <= 2000 ns: {'met' if statistics.median(c_ns) <= 2000 else 'MISSED'})")
        print(f"  numpy engine step      best {min(np_ns):8.1f} ns  median {statistics.median(np_ns):8.1f} ns")
        print(f"  numpy saturated_step   best {min(sat_ns):8.1f} ns  median {statistics.median(sat_ns):8.1f} ns")
        print(f"  numpy engine / C       {statistics.median(ratios):.1f}x (median of paired rounds)")


if __name__ == "__main__":
    main()
