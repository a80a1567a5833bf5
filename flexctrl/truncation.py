"""Truncation study: how a reduced design fares on the full FE model over mesh × design modes.

:func:`truncation_study` designs the same :class:`flexctrl.ControlSpec` on
rigid + ``k`` modes for each ``k`` and verifies it on the full model of each
mesh: the damping margin ζ* (spillover, see :mod:`flexctrl.stability`), the
verdict, and the residual vibration against the rigid bang-bang.  A user
picks ``n_modes`` at a glance: the smallest ``k`` whose column is
spillover-robust (ζ* ≤ 1e-4) and reduces the vibration enough on the
converged meshes.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .workflows import compare_move
from .fe import assemble
from .modal import modal_analysis
from .model import Arm, ControlSpec
from .stability import ROBUST_DAMPING
from .errors import RequestError

__all__ = ["STUDY_ELEMENTS", "STUDY_MODES", "TruncationStudy", "truncation_study"]

#: Meshes of the study (elements).
STUDY_ELEMENTS = (8, 16, 32, 64, 128)

#: Design-plant mode counts of the study.
STUDY_MODES = (2, 3, 4, 6)


@dataclass(frozen=True, eq=False)
class TruncationStudy:
    """ζ*, verdict and vibration reduction of one spec over mesh × design modes.

    Attributes
    ----------
    spec : ControlSpec
    elements : tuple of int
        Meshes (rows).
    n_modes : tuple of int
        Design-plant flexible modes (columns).
    damping_margin : ndarray, shape (n_elements, n_modes)
        ζ* [-] (``inf``: no damping up to 0.5 stabilises; ``nan``: the mesh has too few modes).
    reduction : ndarray, shape (n_elements, n_modes)
        Residual tip vibration of the rigid bang-bang over the closed loop's [-].
    stability : tuple of tuple of str
        Verdict of the undamped full-order loop (``"n/a"`` where the mesh has too few modes).
    wall_time_s : float
    """

    spec: ControlSpec
    elements: tuple[int, ...]
    n_modes: tuple[int, ...]
    damping_margin: np.ndarray
    reduction: np.ndarray
    stability: tuple[tuple[str, ...], ...]
    wall_time_s: float

    def summary(self) -> dict:
        """JSON-ready (``null`` for ``inf``/``nan``)."""
        def clean(a):
            return [[float(v) if np.isfinite(v) else None for v in row] for row in a]

        return {"spec": self.spec.name, "elements": list(self.elements), "n_modes": list(self.n_modes),
                "damping_margin": clean(self.damping_margin), "vibration_reduction": clean(self.reduction),
                "stability": [list(r) for r in self.stability], "robust_threshold": ROBUST_DAMPING,
                "wall_time_s": self.wall_time_s}

    def table(self) -> str:
        """Text table: one row per mesh, ``ζ* / reduction`` per mode count."""
        head = f"{'elements':>8} | " + " | ".join(f"{f'rigid + {k} modes':^22}" for k in self.n_modes)
        lines = [f"truncation study of [control.{self.spec.name}]: zeta* (damping margin) / residual vibration "
                 f"reduction vs the rigid bang-bang; * = spillover-robust (zeta* <= {ROBUST_DAMPING:g})", head,
                 "-" * len(head)]
        for i, n_el in enumerate(self.elements):
            cells = []
            for j in range(len(self.n_modes)):
                z, r = self.damping_margin[i, j], self.reduction[i, j]
                if np.isnan(z):
                    cells.append(f"{'n/a':^22}")
                    continue
                zs = "none" if np.isinf(z) else f"{z:.2g}"
                mark = "*" if z <= ROBUST_DAMPING else " "
                cells.append(f"{zs:>9}{mark} / {r:>8.3g}x")
            lines.append(f"{n_el:>8} | " + " | ".join(cells))
        return "\n".join(lines)


def truncation_study(arm: Arm, spec: ControlSpec, *, elements: Sequence[int] = STUDY_ELEMENTS,
                     n_modes: Sequence[int] = STUDY_MODES, rtol: float = 0.05,
                     progress: bool = False) -> TruncationStudy:
    """Design ``spec`` on each ``n_modes`` and verify it on the full model of each mesh.

    Parameters
    ----------
    arm : Arm
        The arm (its mesh is replaced by each of ``elements``).
    spec : ControlSpec
        Design to study (its ``n_modes`` and ``verify_elements`` are replaced).
    elements : sequence of int
        Meshes, each >= 1.
    n_modes : sequence of int
        Design-plant flexible mode counts, each >= 1.
    rtol : float
        Relative precision of each ζ* (the table shows two digits).
    progress : bool
        One line per mesh on stderr.

    Returns
    -------
    TruncationStudy
    """
    elements, n_modes = tuple(elements), tuple(n_modes)
    for name, values in (("elements", elements), ("n_modes", n_modes)):
        if not values or any(isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1 for v in values):
            raise RequestError(f"{name} = {values!r}: expected a non-empty list of whole numbers >= 1")
    start = time.perf_counter()
    zeta = np.full((len(elements), len(n_modes)), np.nan)
    reduction = np.full_like(zeta, np.nan)
    verdicts = []
    for i, n_el in enumerate(elements):
        fe = assemble(dataclasses.replace(arm, elements=int(n_el)))
        modes = modal_analysis(fe, method="dense")
        row = []
        for j, k in enumerate(n_modes):
            if k + spec.residual_modes > fe.n_dof - 1:
                row.append("n/a")
                continue
            c = compare_move(fe, dataclasses.replace(spec, n_modes=int(k), verify_elements=None), modes,
                             zeta_rtol=rtol)
            zeta[i, j] = c.damping_margin
            reduction[i, j] = c.summary()["vibration_reduction"]
            row.append(c.stability)
        verdicts.append(tuple(row))
        if progress:
            print(f"truncation study: {n_el} elements done ({time.perf_counter() - start:.1f} s)",
                  file=sys.stderr, flush=True)
    return TruncationStudy(spec, elements, n_modes, zeta, reduction, tuple(verdicts), time.perf_counter() - start)
