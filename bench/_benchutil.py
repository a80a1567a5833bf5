"""Small helpers shared by the benchmark scripts in this folder (not a test module).

Every bench pins the BLAS thread pools with :func:`pin_threads` (OpenBLAS's
two threads on two shared cores swing medium LAPACK calls 2-100x) and times
each baseline *paired* with a flexctrl run (:func:`paired`): the calls
alternate within each round, and the reported ratio is the median over
rounds of ``t_baseline / t_flexctrl``, so load that comes and goes hits both
sides of a pair alike.
"""

from __future__ import annotations

import os
import platform
import statistics
import sys
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import scipy

try:
    from threadpoolctl import threadpool_info, threadpool_limits
except ImportError:  # pragma: no cover - the bench extra installs it
    sys.exit("bench: threadpoolctl is needed to pin BLAS threads: pip install '.[bench]'")


def pin_threads(n: int = 1) -> str:
    """Limit every BLAS/OpenMP pool of the process to ``n`` threads; the pools, one line each."""
    threadpool_limits(n)
    pools = threadpool_info()
    lines = [f"threads    {pool.get('internal_api')} {pool.get('version')} num_threads={pool.get('num_threads')}"
             for pool in pools]
    if not pools:
        lines = ["threads    no BLAS pool found by threadpoolctl"]
    if any(pool.get("num_threads") != n for pool in pools):
        lines.append(f"threads    WARNING: a pool is not at {n} thread(s)")
    return "\n".join(lines)


def machine_info(threads: int = 1) -> str:
    """Versions, CPU count, load and the pinned BLAS threading, one item per line."""
    import control

    import flexctrl

    lines = [
        f"python     {sys.version.split()[0]} ({platform.python_implementation()}, {platform.machine()}, {platform.system()})",
        f"numpy      {np.__version__}",
        f"scipy      {scipy.__version__}",
        f"control    {control.__version__}",
        f"flexctrl   {flexctrl.__version__}",
    ]
    affinity = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    lines.append(f"cpu count  {os.cpu_count()} (usable by this process: {affinity})")
    if hasattr(os, "getloadavg"):
        lines.append("load avg   " + " ".join(f"{x:.2f}" for x in os.getloadavg())
                     + " (1, 5, 15 min; other work on the machine skews times: ratios are paired medians)")
    lines.append(pin_threads(threads))
    return "\n".join(lines)


def paired(calls: Mapping[str, Callable[[], Any]], rounds: int, budget_s: float = 20.0,
           reference: str | None = None) -> dict[str, dict]:
    """Time the ``calls`` in alternation, ``rounds`` times (fewer once ``budget_s`` is spent, at least 2).

    Returns, per name: ``times`` (s), ``median``, ``result`` (of the last call) and, against the
    ``reference`` call (default: the first), ``ratio`` = median over rounds of ``t / t_reference``
    and ``pairs`` (the rounds).
    """
    names = list(calls)
    reference = reference or names[0]
    times = {name: [] for name in names}
    results = {}
    spent, done = 0.0, 0
    for _ in range(max(2, rounds)):
        for name in names:
            start = time.perf_counter()
            results[name] = calls[name]()
            elapsed = time.perf_counter() - start
            times[name].append(elapsed)
            spent += elapsed
        done += 1
        if done >= 2 and spent >= budget_s:
            break
    out = {}
    for name in names:
        ratios = [t / r for t, r in zip(times[name], times[reference])]
        out[name] = {"times": times[name], "median": statistics.median(times[name]), "result": results[name],
                     "ratio": statistics.median(ratios), "pairs": done}
    return out


def best_of(fn: Callable[[], Any], repeats: int, budget_s: float = 5.0) -> tuple[float, Any]:
    """Best wall time of up to ``repeats`` calls of ``fn`` (for set-up costs that are not compared)."""
    best, spent, result = np.inf, 0.0, None
    for _ in range(max(1, repeats)):
        start = time.perf_counter()
        result = fn()
        elapsed = time.perf_counter() - start
        best, spent = min(best, elapsed), spent + elapsed
        if spent >= budget_s:
            break
    return best, result


def fmt_time(seconds: float) -> str:
    """Seconds with three significant digits."""
    return f"{seconds:.3g}"


def rel_err(y: np.ndarray, y_ref: np.ndarray) -> float:
    """max |y - y_ref| / max |y_ref|."""
    return float(np.max(np.abs(np.asarray(y) - np.asarray(y_ref))) / np.max(np.abs(y_ref)))
