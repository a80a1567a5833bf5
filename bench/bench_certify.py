"""Benchmark: the robustness certificate (issue 19) in this process against a 2-worker local Dask cluster.

The issue's target: the certificate (65 arms + outward search, 32 elements) <= 60 s on two cores.

The certificate
    ``[control.lqg_robust]`` of models/bazezew_pinpin.toml, designed once on the nominal 32-element arm
    (as ``flexctrl control --certify`` does), certified over its ``robust`` box (tip mass 0-1.2 kg x E
    1.8e11-2.2e11 Pa) on the default 13 x 5 grid with 0.1 % modal damping: per arm the full-order
    verdict, the 5 s move with the fixed design and with the per-arm redesign, the rigid bang-bang, GM/PM;
    then the outward search along both keys (185 more verdicts) and the worst arm's undamped zeta*.

The alternative
    The same call with ``workers=0``: every arm one after the other in this process (one BLAS thread), the
    certificate as it ran before it could use Dask.

Timed, paired (the calls alternate within each round; the ratio is the median over rounds of
t_dask / t_serial)
    - ``certify(..., workers=0)``;
    - ``certify(..., workers=N)`` for each N of ``--workers`` (default 2): the whole call, the local cluster's
      start and close included (``--workers 0,1,2``: one worker measures the engine's own cost, without a
      second process competing for the cores).

``--phases``: on one open 2-worker cluster, the grid's arms on the cluster, then the outward search on the
cluster (its 4 sides as 4 tasks) against the same search in this process, paired; and the cluster's start.

Every round checks that the two certificates are the same (arms, verdicts, numbers to 1e-9, holds_to).
Run: ``python bench/bench_certify.py [--rounds 3] [--elements 32] [--workers 0,1,2] [--phases]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import itertools
import math
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _benchutil import machine_info, paired  # noqa: E402

import flexctrl as fc  # noqa: E402
from flexctrl.workflows import verification_model  # noqa: E402

certify_module = importlib.import_module("flexctrl.certify")  # flexctrl.certify is also the function's name
ZETA = 1e-3


def same_certificate(a, b) -> float:
    """Largest relative difference of the two certificates' per-arm numbers; raises if anything else differs."""
    assert [dict(x.values) for x in a.arms] == [dict(x.values) for x in b.arms], "arms differ"
    assert [x.stability for x in a.arms] == [x.stability for x in b.arms], "verdicts differ"
    assert [x.redesign_stability for x in a.arms] == [x.redesign_stability for x in b.arms], "redesign verdicts differ"
    assert dict(a.holds_to) == dict(b.holds_to), f"holds_to differ: {dict(a.holds_to)} vs {dict(b.holds_to)}"
    worst = 0.0
    for x, y in zip(a.arms, b.arms):
        for f in dataclasses.fields(x):
            u, v = getattr(x, f.name), getattr(y, f.name)
            if isinstance(u, float) and math.isfinite(u):
                worst = max(worst, abs(u - v) / max(abs(u), 1e-300))
    assert worst <= 1e-9, f"numbers differ by {worst:.3g}"
    return worst


def setup(elements: int):
    arm = fc.load_arm(fc.bundled_model())
    spec = dataclasses.replace(arm.controls["lqg_robust"], verify_elements=elements)
    fe = verification_model(arm, spec)
    design = fc.design_controller(fe, spec, fc.modal_analysis(fe, method="dense"))
    return arm, spec, design


def main_phases(arm, spec, design, rounds: int) -> None:
    """On one open 2-worker cluster: the grid and the search each in this process against on the workers."""
    c = certify_module
    design, nominal = c._as_design(arm, design, spec)
    box = c.check_ranges(nominal, spec.robust)
    grid, damping = c.checked_grid(box, None, ZETA)
    points = c.grid_values(box, grid)
    flags = {"redesign": True, "bangbang": True, "margins": True}
    jobs = [(design, dict(zip(box, combo))) for combo in itertools.product(*points.values())]
    serial = c._Runner()
    start = time.perf_counter()
    with c._runner(2, None, len(jobs)) as runner:
        started = time.perf_counter() - start
        print(f"\ncluster start (2 workers, flexctrl imported on each): {started:.2f} s", flush=True)
        g = paired({"grid in this process": lambda: c._judge_arms(serial, nominal, jobs, damping, flags, False),
                    "grid on 2 workers": lambda: c._judge_arms(runner, nominal, jobs, damping, flags, False)},
                   rounds, budget_s=1e9)
        arms = g["grid in this process"]["result"]
        verdicts = {c._key(a.values): a.stability == "stable" for a in arms}

        def search(where):
            return c._start_search(where, design, nominal, box, points, damping, 1.0, 1 / 16)(dict(verdicts))

        r = paired({"search in this process": lambda: search(serial), "search on 2 workers": lambda: search(runner)},
                   rounds, budget_s=1e9)
    for name, v in {**g, **r}.items():
        print(f"{name}: median {v['median']:.2f} s, times {['%.2f' % x for x in v['times']]}, ratio {v['ratio']:.3f}")
    a, b = (v["result"] for v in r.values())
    assert a == b, f"the searches differ: {a} vs {b}"
    print(f"load now {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--elements", type=int, default=32)
    parser.add_argument("--workers", default="0,2",
                        help="comma-separated workers= values, timed in alternation (the first is the reference)")
    parser.add_argument("--phases", action="store_true", help="time the grid and the search on one cluster")
    args = parser.parse_args()
    print(machine_info())
    arm, spec, design = setup(args.elements)
    if args.phases:
        main_phases(arm, spec, design, args.rounds)
        return

    def run(workers):
        return fc.certify(arm, design, spec.robust, damping=ZETA, spec=spec, workers=workers)

    label = {0: "serial (workers=0)"}
    names = {w: label.get(w, f"dask (workers={w})") for w in (int(x) for x in args.workers.split(","))}
    r = paired({name: (lambda w=w: run(w)) for w, name in names.items()}, args.rounds, budget_s=1e9)
    reference = r[next(iter(r))]["result"]
    print(f"\ncertificate: {reference.n_arms} arms, {args.elements} elements, stable {reference.stable_fraction:.3f}, "
          f"holds_to {dict(reference.holds_to)}")
    for name, v in r.items():
        print(f"{name}: median {v['median']:.2f} s, times {['%.2f' % x for x in v['times']]}, same certificate "
              f"(numbers within {same_certificate(reference, v['result']):.1e} relative); ratio to the first "
              f"(median of {v['pairs']} pairs): {v['ratio']:.3f}")
    print(f"load now {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
