"""Frequency-domain analysis of plants against the full FE model.

- :func:`frequency_grid`: a log grid refined around every lightly damped pole
  and zero, so no resonance peak or anti-resonance notch is stepped over.
- :func:`fe_frequency_response`: the full FE model's exact response
  ``c (K − ω² M + i ω C)⁻¹ B`` by sparse solves (no modes, no truncation).
- :func:`reduction_report`: for each output, how far a reduced plant's
  frequency response is from the full model's over a band.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .fe import FEModel
from .modal import modal_analysis
from .plant import PLANT_OUTPUTS, output_row, plant
from ._validate import positive_number, whole_number
from .errors import RequestError

__all__ = ["fe_frequency_response", "frequency_grid", "pole_zero_pairs", "reduction_report", "state_space_zeros"]


def frequency_grid(
    w_min: float,
    w_max: float,
    resonances: Sequence[float] = (),
    damping: float = 1e-3,
    n_base: int = 400,
    n_resonance: int = 40,
) -> np.ndarray:
    """Frequencies [rad/s] for Bode plots of lightly damped structures.

    Parameters
    ----------
    w_min, w_max : float
        Band [rad/s], ``0 < w_min < w_max``.
    resonances : sequence of float
        Pole and zero frequencies |s| [rad/s] to refine around (not included
        themselves: an undamped response is infinite there).
    damping : float
        Relative half-width scale of the refinement, ~ the damping ratio; the
        points reach ``±damping`` and ``±0.3`` relative distance geometrically.
    n_base, n_resonance : int
        Log-spaced points over the band, and points per resonance.

    Returns
    -------
    omega : ndarray, ascending, unique
    """
    positive_number("w_min", w_min, "a frequency > 0 [rad/s]")
    positive_number("w_max", w_max, "a frequency > 0 [rad/s]")
    if not w_min < w_max:
        raise RequestError(f"band = ({w_min!r}, {w_max!r}): expected 0 < w_min < w_max [rad/s]")
    whole_number("n_base", n_base, 1)
    whole_number("n_resonance", n_resonance, 0)
    positive_number("damping", damping, "a damping ratio >= 0", allow_zero=True)
    base = np.geomspace(w_min, w_max, n_base)
    offsets = np.geomspace(max(damping, 1e-9) * 1e-2, 0.3, n_resonance // 2)
    extra = [w * (1 + sign * offsets) for w in resonances if w_min <= w <= w_max for sign in (-1, 1)]
    grid = np.concatenate([base, *extra])
    grid = grid[(grid >= w_min) & (grid <= w_max)]
    return np.unique(grid)


def state_space_zeros(A: np.ndarray, B: np.ndarray, C: np.ndarray, D: np.ndarray) -> np.ndarray:
    """Invariant zeros of a square system: the finite ``s`` at which ``[[A − s I, B], [C, D]]`` is singular.

    The generalised eigenvalues of ``([[A, B], [C, D]], [[I, 0], [0, 0]])`` by
    QZ (Emami-Naeini & Van Dooren), the method python-control uses without slycot.

    Parameters
    ----------
    A, B, C, D : ndarray, shapes (n, n), (n, m), (m, n), (m, m)

    Returns
    -------
    zeros : ndarray of complex, shape (n_z,)
    """
    n, m = B.shape
    if C.shape[0] != m:
        raise RequestError(f"C has {C.shape[0]} outputs for {m} inputs: expected a square system")
    L = np.block([[A, B], [C, D]])
    E = np.zeros_like(L)
    E[:n, :n] = np.eye(n)
    lam = la.eigvals(L, E)
    return lam[np.isfinite(lam)].astype(complex)


def pole_zero_pairs(sys) -> dict[str, list[list[float]]]:
    """Poles and zeros as ``[real, imag]`` pairs [rad/s], sorted by magnitude.

    Parameters
    ----------
    sys : control.StateSpace or tuple (A, B, C, D)
        A SISO system (the tuple as :func:`flexctrl.plant_matrices` gives it,
        so no python-control is needed).

    Returns
    -------
    dict
        ``{"poles": [...], "zeros": [...]}``.
    """
    def pairs(values):
        values = np.asarray(values, dtype=complex)
        values = values[np.lexsort((values.imag, values.real, np.abs(values)))]
        return [[float(v.real), float(v.imag)] for v in values]

    A, B, C, D = (sys.A, sys.B, sys.C, sys.D) if hasattr(sys, "A") else sys[:4]
    A, B, C, D = (np.asarray(x, dtype=float) for x in (A, B, C, D))
    return {"poles": pairs(la.eigvals(A)), "zeros": pairs(state_space_zeros(A, B, C, D))}


def fe_frequency_response(fe: FEModel, output: str, omega: np.ndarray) -> np.ndarray:
    """Exact frequency response torque → ``output`` of the full FE model.

    Parameters
    ----------
    fe : FEModel
    output : str
        Any name in :data:`flexctrl.PLANT_OUTPUTS`.
    omega : array_like, shape (n_w,)
        Frequencies [rad/s], > 0.

    Returns
    -------
    H : ndarray of complex, shape (n_w,)
    """
    if output not in PLANT_OUTPUTS:
        raise RequestError(f"output {output!r}: expected one of {', '.join(PLANT_OUTPUTS)}")
    row, order = output_row(fe, output)
    M, K = fe.M.tocsc(), fe.K.tocsc()
    if fe.C is not None:
        C = fe.C.tocsc()
    else:  # modal damping: C = M Φ diag(c) Φᵀ M, applied as a dense low-rank term
        m = modal_analysis(fe, method="dense")
        MPhi = M @ m.shapes
        C = sp.csc_matrix(MPhi @ np.diag(m.modal_damping) @ MPhi.T)
    H = np.empty(np.size(omega), dtype=complex)
    for k, w in enumerate(np.asarray(omega, dtype=float)):
        Z = (K - w**2 * M + 1j * w * C).tocsc()
        H[k] = row @ spla.spsolve(Z, fe.B.astype(complex)) * (1j * w) ** order
    return H


def reduction_report(
    fe: FEModel,
    n_modes: Sequence[int],
    outputs: Sequence[str] = ("hub_angle", "tip_position", "tip_deflection", "root_moment"),
    band: tuple[float, float] | None = None,
    static_correction: bool = False,
) -> dict:
    """Frequency-response error of reduced plants against the full FE model.

    Parameters
    ----------
    fe : FEModel
    n_modes : sequence of int
        Model orders (flexible modes) to assess.
    outputs : sequence of str
    band : (float, float), optional
        Band [rad/s]; default from a quarter of the first to twice the highest
        kept flexible frequency.
    static_correction : bool
        Assess plants with the static correction.

    Returns
    -------
    dict
        ``{"band_rad_s": [lo, hi], "orders": {n: {output: {"peak_relative_error",
        "h2_relative_error"}}}}``: ``max |G_r − G| / max |G|`` over the grid
        (pointwise ratios are meaningless at the undamped notches), and
        ``(∫|G_r − G|² d ln ω / ∫|G|² d ln ω)^½``.
    """
    import control  # python-control takes ~1 s to import

    modes = modal_analysis(fe, max(n_modes))
    if band is None:
        band = (modes.flexible_omega[0] / 4, 2 * modes.flexible_omega[max(n_modes) - 1])
    # exclude resonances themselves: both responses are infinite there when undamped
    omega = frequency_grid(*band, resonances=modes.flexible_omega, n_resonance=20)
    omega = omega[np.min(np.abs(omega[:, None] / modes.flexible_omega[None, :] - 1), axis=1) > 1e-6]
    exact = {o: fe_frequency_response(fe, o, omega) for o in outputs}
    report = {"band_rad_s": [float(band[0]), float(band[1])], "orders": {}}
    for n in n_modes:
        P = plant(fe, n, outputs, modes=modes, static_correction=static_correction)
        H = control.frequency_response(P, omega)
        entry = {}
        for i, o in enumerate(outputs):
            G = np.asarray(H.complex[i, 0]) if len(outputs) > 1 else np.asarray(H.complex).ravel()
            err = np.abs(G - exact[o])
            weight = np.gradient(np.log(omega))
            entry[o] = {
                "peak_relative_error": float(np.max(err) / np.max(np.abs(exact[o]))),
                "h2_relative_error": float(np.sqrt(np.sum(err**2 * weight) / np.sum(np.abs(exact[o]) ** 2 * weight))),
            }
        report["orders"][int(n)] = entry
    return report
