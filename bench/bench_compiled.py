"""Bench: what the compiled-code cache costs a run (issue 24: the hardened cache).

The nonlinear residual of the paper's arm (``--elements``, default 32) is
made ready by :class:`flexctrl.nonlinear.NonlinearStepper` with
``backend="compiled"``, each time in a fresh Python process (what a user's run
is): once in an empty cache (code generation, the compiler, the checks, the
load) and then from the warm cache (code generation, the checks, the checksum
and the load).  The time is the constructor's alone, measured inside the child
process (imports excluded); the median of ``--repeats`` rounds is reported.

Run: ``PYTHONPATH=. python bench/bench_compiled.py [--repeats 5] [--elements 32]``
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

CHILD = """
import sys, time
from flexctrl import bundled_model, load_arm
from flexctrl.nonlinear import NonlinearStepper, nonlinear_model
model = nonlinear_model(load_arm(bundled_model(), elements={elements}))
started = time.perf_counter()
stepper = NonlinearStepper(model, 1e-4, backend="compiled")
print(time.perf_counter() - started, stepper.backend)
"""


def ready_time(elements: int, cache: str) -> float:
    """Seconds for a fresh process to make the residual ready with the cache ``cache``."""
    env = dict(os.environ, FLEXCTRL_CACHE_DIR=cache, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    done = subprocess.run([sys.executable, "-c", CHILD.format(elements=elements)], env=env, check=True,
                          capture_output=True, text=True)
    seconds, backend = done.stdout.split(maxsplit=1)
    if backend.strip() != "compiled":
        sys.exit(f"bench: not compiled: {backend.strip()}")
    return float(seconds)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--elements", type=int, default=32)
    args = parser.parse_args()
    built, loaded = [], []
    for _ in range(args.repeats):
        with tempfile.TemporaryDirectory() as empty:
            cache = str(Path(empty) / "cache")
            built.append(ready_time(args.elements, cache))  # the first run on a machine
            loaded.append(ready_time(args.elements, cache))  # every later run
    print(f"flexctrl   {Path(__import__('flexctrl').__file__).parent}")
    print(f"elements   {args.elements}, {args.repeats} rounds, one fresh process each")
    print(f"built      median {statistics.median(built):.3f} s  (min {min(built):.3f}, max {max(built):.3f})")
    print(f"from cache median {statistics.median(loaded):.3f} s  (min {min(loaded):.3f}, max {max(loaded):.3f})")


if __name__ == "__main__":
    main()
