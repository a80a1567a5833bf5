"""Benchmark: a 1000-sample Monte Carlo robustness sweep of the bundled LQG on Dask.

The issue's spec (issue 12): 1 000 Monte Carlo samples of the bundled LQG on a
32-element arm, payload and stiffness varied, 3 s moves at 1 kHz: <= 60 s wall
on this 2-core machine; speed-up from 1 to 2 local workers >= 1.7x; per-sample
time against a plain loop of the same verification in one process (the ratio
is the engine's overhead: <= 1.1x at 2 workers, per core-second).

The sweep
    ``[control.lqg]`` of models/bazezew_pinpin.toml, designed once on the
    nominal 32-element arm; every sample is the full 32-element FE model with
    ``arm.tip_mass ~ uniform(0, 0.2) kg`` and ``arm.youngs_modulus ~
    normal(2e11, 1e10) Pa`` (seed 1): its three-way full-order verdict
    (flexctrl.stability) and a 3 s closed-loop move at 1 kHz (integration
    step 1e-4 s, hub-encoder noise as the spec says).

The alternative (what a user without the engine writes)
    A plain loop over the same samples in one process, one BLAS thread:
    ``for i, values in enumerate(samples): evaluate_sample(setup, i, values)``
    (the same per-sample verification the workers run, so the ratio is the
    engine's cost alone: scheduling, pickling, worker start, CSV rows, tail).

Timed
    - plain loop on the first ``--baseline`` samples, before and after the
      sweeps (the median per-sample time of the two runs is used: the machine
      is shared, and this brackets the sweeps);
    - ``run_sweep`` with a local cluster of 1 and of 2 single-threaded worker
      processes: whole call (cluster start included) and engine time (first
      batch sent to last row written).

Speed-up = 1-worker engine time / 2-worker engine time.  Overhead per
core-second = 2 x (2-worker engine time) / (samples x plain per-sample time).
With ``--samples`` below 1000 the 1000-sample wall time is extrapolated from
the 2-worker engine time per sample plus the measured cluster start, and
marked "(scaled)".  Run once: ``python bench/bench_sweep.py [--samples N]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from threadpoolctl import threadpool_limits  # noqa: E402

from _benchutil import machine_info  # noqa: E402

import flexctrl.sweep as sw  # noqa: E402
from flexctrl.model import bundled_model, load_arm  # noqa: E402


def plain_loop(setup, samples) -> tuple[float, float]:
    """Per-sample wall and CPU time [s] of the verification in this process."""
    start, cpu = time.perf_counter(), time.process_time()
    for i, values in enumerate(samples):
        sw.evaluate_sample(setup, i, values)
    return (time.perf_counter() - start) / len(samples), (time.process_time() - cpu) / len(samples)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=1000)
    parser.add_argument("--baseline", type=int, default=40, help="samples of the plain loop (each side)")
    parser.add_argument("--elements", type=int, default=32)
    parser.add_argument("--t-end", type=float, default=3.0)
    args = parser.parse_args()
    threadpool_limits(limits=1)
    print(machine_info())

    arm = load_arm(bundled_model(), elements=args.elements)
    spec = next(c for c in arm.controls.values() if c.design == "lqg")
    spec = dataclasses.replace(spec, t_end=args.t_end)
    setup = sw.make_setup(arm, "lqg", spec=spec)
    varies = [sw.parse_vary("arm.tip_mass=uniform:0:0.2"), sw.parse_vary("arm.youngs_modulus=normal:2e11:1e10")]
    samples = sw.monte_carlo_samples(varies, args.samples, seed=1)
    print(f"\nbundled LQG ({spec.n_modes} modes, {'+'.join(spec.sensors)}), {args.elements} elements, "
          f"{args.t_end:g} s at {1 / spec.sample_time:g} Hz (dt {spec.dt:g} s), {args.samples} Monte Carlo samples")

    base = samples[: args.baseline]
    before = plain_loop(setup, base)
    print(f"plain loop, one process, 1 BLAS thread: {before[0]:.4f} s per sample, {before[1]:.4f} s CPU "
          f"({len(base)} samples)")

    runs = {}
    with tempfile.TemporaryDirectory() as tmp:
        for workers in (1, 2):
            start = time.perf_counter()
            result = sw.run_sweep(setup, samples, Path(tmp) / f"w{workers}", workers=workers, progress=True,
                                  kind="monte_carlo")
            total = time.perf_counter() - start
            runs[workers] = (total, result)
            print(f"{workers} worker(s): {total:.2f} s whole call, engine {result.engine_wall_s:.2f} s, compute "
                  f"{result.compute_s:.2f} s on the workers ({result.compute_cpu_s:.2f} s CPU), scheduler overhead "
                  f"{100 * result.engine_overhead:.1f} % of compute "
                  f"(stable fraction {result.summary()['stable_fraction']})")
        same = (Path(tmp) / "w1" / "sweep.csv").read_bytes() == (Path(tmp) / "w2" / "sweep.csv").read_bytes()
    after = plain_loop(setup, base)
    print(f"plain loop again: {after[0]:.4f} s per sample, {after[1]:.4f} s CPU")
    per_sample = float(np.median([before[0], after[0]]))
    per_sample_cpu = float(np.median([before[1], after[1]]))

    (_, r1), (t2, r2) = runs[1], runs[2]
    speedup = r1.engine_wall_s / r2.engine_wall_s
    overhead = 2 * r2.engine_wall_s / (args.samples * per_sample)
    start_cost = t2 - r2.engine_wall_s
    wall_1000 = t2 if args.samples == 1000 else start_cost + r2.engine_wall_s / args.samples * 1000
    print("\nresults (one run each; the machine is shared, see the load average above)")
    print(f"  CSV identical with 1 and 2 workers: {same}")
    print(f"  1000 samples, 2 workers, wall: {wall_1000:.1f} s{'' if args.samples == 1000 else ' (scaled)'}"
          f"  [target <= 60 s]")
    print(f"  speed-up 1 -> 2 workers (engine time): {speedup:.2f}x  [target >= 1.7x]")
    print(f"  engine cost per core-second vs the plain loop: {overhead:.3f}x  [target <= 1.1x]")
    print(f"  the same in CPU time (workers' CPU / plain loop's CPU): "
          f"{r2.compute_cpu_s / (args.samples * per_sample_cpu):.3f}x; worker CPU / worker wall "
          f"{r2.compute_cpu_s / r2.compute_s:.2f} (below 1: the cores were shared)")
    print(f"  scheduler overhead (2 workers): {100 * r2.engine_overhead:.1f} % of compute  [target < 5 %]")
    print(f"  cluster start + teardown (2 workers): {start_cost:.2f} s; BLAS threads per worker: 1")


if __name__ == "__main__":
    main()
