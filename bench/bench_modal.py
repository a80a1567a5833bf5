"""Benchmark: the first 10 modes of the paper's arm, flexctrl against sparse eigsh and dense eigh.

For meshes of 100 ... 10 000 Hermite elements of the bundled Bazezew arm
(L = 1.5 m, EI = 20 N m^2, rhoA = 0.8 kg/m, hinged-free), same run, BLAS
threads pinned, each baseline paired with a flexctrl call (median of the
per-pair ratios):

- flexctrl: ``fc.modal_analysis(fe, 10)``; the column says which path ran
  (``dense`` LAPACK up to 200 elastic DOFs, ``sparse`` shift-invert Lanczos
  with the rigid mode split off exactly above).
- the strongest baseline a user would write: ``scipy.sparse.linalg.eigsh(K,
  11, M, sigma=-1)`` on the sparse matrices (shift-invert below the singular
  rigid mode, which comes back as round-off around 0).
- ``scipy.linalg.eigh(K, M, subset_by_index=[0, 10])`` on the dense matrices,
  up to ``--dense-max`` elements.

Accuracy: the first flexible frequency against the closed-form hinged-free
value (``fc.uniform_arm_frequencies``).  The mesh error of mode 1 is about
0.0165 / N^4 (1.7e-9 at 100 elements); beyond that the column shows round-off
(cond(K) ~ N^4).

Run:  python bench/bench_modal.py [--quick] [--rounds 5]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import scipy.linalg as la
import scipy.sparse.linalg as spla

import flexctrl as fc

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _benchutil import fmt_time, machine_info, paired  # noqa: E402

SIZES = (100, 300, 1000, 3000, 10000)
QUICK_SIZES = (100, 1000, 10000)
N_MODES = 10


def first_flexible(w2: np.ndarray) -> float:
    """The first nonzero frequency of an eigenvalue list that includes the rigid mode's round-off."""
    return float(np.sqrt(np.sort(w2)[1]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="sizes 100, 1000, 10000 only")
    ap.add_argument("--rounds", type=int, default=5, help="paired rounds (default 5)")
    ap.add_argument("--dense-max", type=int, default=300, help="largest mesh for the dense eigh row (default 300)")
    args = ap.parse_args()
    print("== bench_modal: first 10 modes, flexctrl modal_analysis vs scipy eigsh (shift-invert) and dense eigh ==")
    print(machine_info())
    path = fc.bundled_model()
    arm = fc.load_arm(path)
    s = arm.segments[0]
    w_exact = fc.uniform_arm_frequencies(arm.length, s.EI, s.rhoA, n=1)[0]
    print(f"\n{'elements':>8} {'n_dof':>6} {'flexctrl [s]':>13} {'path':>7} {'eigsh [s]':>10} {'eigsh/fc':>9} "
          f"{'eigh [s]':>9} {'eigh/fc':>8} {'w1 err fc':>10} {'w1 err eigsh':>12}")
    for n_el in QUICK_SIZES if args.quick else SIZES:
        fe = fc.assemble(fc.load_arm(path, elements=n_el))
        K, M = fe.K.tocsc(), fe.M.tocsc()
        calls = {"fc": lambda: fc.modal_analysis(fe, N_MODES),
                 "eigsh": lambda: spla.eigsh(K, N_MODES + 1, M, sigma=-1.0, which="LM")[0]}
        if n_el <= args.dense_max:
            Kd, Md = K.toarray(), M.toarray()
            calls["eigh"] = lambda: la.eigh(Kd, Md, subset_by_index=[0, N_MODES], eigvals_only=True)
        rows = paired(calls, args.rounds, budget_s=30.0)
        modes = rows["fc"]["result"]
        path_used = "dense" if fe.n_dof - 1 <= 200 else "sparse"
        eigh = rows.get("eigh")
        eigh_time = fmt_time(eigh["median"]) if eigh else "-"
        eigh_ratio = f"{eigh['ratio']:.1f}x" if eigh else "-"
        print(f"{n_el:>8} {fe.n_dof:>6} {fmt_time(rows['fc']['median']):>13} {path_used:>7} "
              f"{fmt_time(rows['eigsh']['median']):>10} {rows['eigsh']['ratio']:>8.2f}x "
              f"{eigh_time:>9} {eigh_ratio:>8} "
              f"{modes.omega[1] / w_exact - 1:>+10.1e} {first_flexible(rows['eigsh']['result']) / w_exact - 1:>+12.1e}"
              f"   ({rows['fc']['pairs']} pairs)")
    print("\nratios = baseline time / flexctrl time, median over pairs (> 1: flexctrl faster).")


if __name__ == "__main__":
    main()
