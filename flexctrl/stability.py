"""Honest stability verdicts of a reduced controller on the full FE model, and its damping margin.

A reduced digital controller closed around *every* mode of the FE model has
three possible outcomes, and :func:`closed_loop_verdict` tells them apart:

- ``"stable"``: every closed-loop eigenvalue strictly inside the unit circle;
- ``"marginal"``: the rest inside, but some on the circle to working
  precision, and each of those belongs to a mode the loop does not couple to:
  the mode commands no torque (no observation path into the feedback: e.g.
  the truncated undamped modes under state feedback of the kept modes, or a
  residual mode an observer tracks but the regulator ignores), or the torque
  cannot reach it (no control path);
- ``"unstable"``: some eigenvalue outside the circle by more than round-off,
  or on it while the loop couples to it (the loop touches it and cannot be
  shown to leave it alone).

"On the circle to working precision" uses each eigenvalue's condition number
``κ_k = 1 / |y_kᴴ x_k|`` (unit left/right eigenvectors) of the balanced
closed-loop matrix ``Â``: ``| |z_k| − 1 | ≤ 10 · n · eps · ‖Â‖₁ · κ_k``, the
first-order bound on how far round-off of a backward-stable eigensolver can
move it.

The eigenvalues come from the loop's structure by default (``method="auto"``,
:mod:`flexctrl.modal_loop`): the controller with the low and strongly coupled
modes is solved densely, every other FE mode's pole pair from its own scalar
characteristic equation, so a 1024-element loop costs a fraction of a second
instead of a 4114-state nonsymmetric eigen-solve.  The verdict's rules are the
same: the same bound ``10 · n · eps · ‖Â‖₁ · κ_k`` (``κ_k`` and ``‖Â‖₁`` from
the loop balanced block by block — a property of the loop matrix, so a shift
the structured solve resolves below it still counts as round-off, as it would
for any backward-stable solver on that matrix) and the same control and
observation path test on the eigenvectors.  ``method="dense"`` keeps the one
dense eigen-solve; it is the tests' oracle (same verdicts, poles to 1e-9 on
32–256 elements) and the fallback where a mode's coupling is not small.

With a sampled controller and an undamped fine mesh, spillover onto some
truncated modes is unavoidable (see ``shared/reference/numerics-notes.md``);
what a design can achieve is spillover so weak that vanishing structural
damping removes it.  :func:`damping_margin` measures that: ζ*, the smallest
uniform modal damping ratio added to the full model's flexible modes that
makes the full-order loop stable.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from dataclasses import dataclass

import control
import numpy as np
import scipy.linalg as la

from .loop import FullOrderLoop, full_order_loop
from .fe import FEModel
from .modal import ModalResult, modal_analysis
from .modal_loop import PATH_TOL, loop_spectrum, modal_loop  # one tolerance: the two verdicts agree
from ._validate import finite_array, positive_number
from .errors import RequestError

__all__ = ["AUTO_DENSE_STATES", "METHODS", "STABILITY", "ROBUST_DAMPING", "ZETA_FLOOR", "Verdict", "closed_loop_verdict",
           "damping_margin", "with_modal_damping"]

#: The three verdicts, from best to worst.
STABILITY = ("stable", "marginal", "unstable")

#: Ways to find the closed-loop eigenvalues (``method=``).
METHODS = ("auto", "structured", "dense")

#: Loops up to this many states are solved densely by ``method="auto"`` (measured, one BLAS thread, the
#: bundled LQG: verdict 12.4 ms dense / 12.7 ms structured at 146 states (32 elements), 42 / 20 ms at 274;
#: ζ* 0.07 s dense / 0.14 s structured at 146 states, 0.41 / 0.20 s at 274 (bench/bench_verdict.py)).
AUTO_DENSE_STATES = 160

#: A design is called spillover-robust when ζ* is at most this (far below a real structure's 1e-3 … 1e-2).
ROBUST_DAMPING = 1e-4

#: Smallest ζ* resolved: a loop stable with this much damping reports it (an upper bound).
ZETA_FLOOR = 1e-10

#: Modes listed in ``unstable_modes`` / ``marginal_modes``.
_N_LISTED = 5


@dataclass(frozen=True, eq=False)
class Verdict:
    """Stability of the full-order closed loop, with its evidence.

    Attributes
    ----------
    stability : {"stable", "marginal", "unstable"}
    max_abs_z : float
        Spectral radius of the closed loop (z-plane).
    poles : ndarray of complex, shape (n,)
        Closed-loop eigenvalues (z-plane).
    unstable_modes : tuple of dict
        The worst few eigenvalues outside the circle (or on it and coupled),
        worst first, one per FE mode: ``{"omega_rad_s", "abs_z"}`` with the
        natural frequency of the FE mode the eigenvector lives on [rad/s].
    marginal_modes : tuple of dict
        The same for the uncoupled eigenvalues on the circle (all of them, by frequency).
    tolerance : ndarray, shape (n,)
        Round-off bound of each eigenvalue's modulus.
    method : {"dense", "structured"}
        How the eigenvalues were found (see :func:`closed_loop_verdict`).
    """

    stability: str
    max_abs_z: float
    poles: np.ndarray
    unstable_modes: tuple[dict, ...]
    marginal_modes: tuple[dict, ...] = ()
    tolerance: np.ndarray | None = None
    method: str = "dense"

    @property
    def stable(self) -> bool:
        """True only for ``"stable"``."""
        return self.stability == "stable"

    def summary(self) -> dict:
        """JSON-ready: ``stability``, ``max_pole_abs``, ``unstable_modes``, ``marginal_modes`` (count)."""
        return {"stability": self.stability, "max_pole_abs": self.max_abs_z,
                "unstable_modes": [dict(m) for m in self.unstable_modes],
                "marginal_modes": len(self.marginal_modes)}


def with_modal_damping(modes: ModalResult, zeta: float) -> ModalResult:
    """The modal basis with a uniform damping ratio ``zeta`` added to every flexible mode.

    Parameters
    ----------
    modes : ModalResult
    zeta : float
        Added modal damping ratio [-], >= 0.

    Returns
    -------
    ModalResult
        Same shapes and frequencies; ``modal_damping`` increased by ``2 ζ ω``.
    """
    if not math.isfinite(zeta) or zeta < 0:
        raise RequestError(f"zeta = {zeta!r}: expected a damping ratio >= 0")
    return dataclasses.replace(modes, modal_damping=modes.modal_damping + 2 * zeta * modes.omega)


def _one_blas_thread():
    """One BLAS thread for the mid-size eigen-solves (threadpoolctl, if installed).

    Measured on a shared 2-core box: OpenBLAS's threads swing ``eig`` of a few
    hundred states 2–100× in wall time; one thread is as fast unloaded.
    """
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # optional: without it the BLAS default applies
        return contextlib.nullcontext()
    return threadpool_limits(1, user_api="blas")


def _check_discrete(controller: control.StateSpace) -> None:
    if not isinstance(controller, control.StateSpace):
        raise TypeError(f"controller: expected a control.StateSpace, got {type(controller).__name__}")
    if not controller.isdtime(strict=True):
        raise RequestError("controller: expected a discrete-time system (dt = the sample time); "
                         "the verdict is on the sampled loop")
    for name in ("A", "B", "C", "D"):
        finite_array(f"controller {name}", np.asarray(getattr(controller, name), dtype=float))


def _mode_of(loop: FullOrderLoop, v: np.ndarray) -> int:
    """The FE mode that carries most of an eigenvector's plant part (modal energy ω²|η|² + |η̇|²)."""
    n = loop.n_plant // 2
    w = loop.omega
    energy = (w**2) * np.abs(v[:n]) ** 2 + np.abs(v[n:loop.n_plant]) ** 2
    return int(np.argmax(energy))


def _uncoupled(loop: FullOrderLoop, right: np.ndarray, left: np.ndarray) -> bool:
    """The loop leaves this eigenvalue where the open-loop plant has it.

    Either the mode commands no torque (``U x = 0`` along the right
    eigenvector: the plant part then moves as in open loop, e.g. a mode the
    controller does not read, or reads into states it does not feed back), or
    the torque cannot reach it (left eigenvector with ``yᴴ B = 0`` on the plant
    and nothing on the controller).
    """
    p = loop.n_plant
    silent = abs(loop.U @ right) <= PATH_TOL * np.linalg.norm(loop.U) * np.linalg.norm(right)
    yp, yr = left[:p], left[p:]
    unreachable = (abs(np.vdot(yp, loop.B[:, 0])) <= PATH_TOL * np.linalg.norm(loop.B) * np.linalg.norm(yp)
                   and np.linalg.norm(yr) <= PATH_TOL * np.linalg.norm(left))
    return bool(silent or unreachable)


def _judge(poles: np.ndarray, gap: np.ndarray, tol: np.ndarray, omega: np.ndarray, uncoupled, mode_of,
           method: str) -> Verdict:
    """The three-way verdict from each eigenvalue's ``|z| − 1``, its round-off bound and its coupling.

    ``uncoupled(k)`` and ``mode_of(k)`` are asked only about the eigenvalues that need them
    (on the circle; listed).
    """
    outside = np.flatnonzero(gap > tol)
    on_circle = np.flatnonzero(np.abs(gap) <= tol)
    flags = {int(k): bool(uncoupled(k)) for k in on_circle}
    coupled = [k for k in on_circle if not flags[int(k)]]
    marginal = np.asarray([k for k in on_circle if flags[int(k)]], dtype=int)
    bad = np.concatenate([outside, np.asarray(coupled, dtype=int)]).astype(int)
    stability = "unstable" if bad.size else ("marginal" if marginal.size else "stable")

    def listed(idx: np.ndarray, by: str) -> tuple[dict, ...]:
        """One entry per FE mode (conjugate pairs merged), worst |z| first or by frequency."""
        best: dict[int, float] = {}
        for k in idx:
            m = int(mode_of(k))
            best[m] = max(best.get(m, 0.0), float(1.0 + gap[k]))
        items = [{"omega_rad_s": float(omega[m]), "abs_z": z} for m, z in best.items()]
        items.sort(key=(lambda d: -d["abs_z"]) if by == "abs_z" else (lambda d: d["omega_rad_s"]))
        return tuple(items[:_N_LISTED] if by == "abs_z" else items)

    return Verdict(
        stability=stability,
        max_abs_z=float(1.0 + gap.max(initial=-1.0)),
        poles=poles,
        unstable_modes=listed(bad, "abs_z"),
        marginal_modes=listed(marginal, "omega"),
        tolerance=tol,
        method=method,
    )


def _verdict(loop: FullOrderLoop) -> Verdict:
    """The dense verdict: one balanced eigen-solve of the whole loop matrix, with left and right vectors."""
    n = loop.A.shape[0]
    Ab, T = la.matrix_balance(loop.A, permute=False, scale=True)
    poles, left_b, right_b = la.eig(Ab, left=True, right=True)
    # condition numbers on the balanced matrix (unit eigenvectors from LAPACK)
    kappa = 1.0 / np.maximum(np.abs(np.einsum("ij,ij->j", left_b.conj(), right_b)), 1e-300)
    tol = 10 * n * np.finfo(float).eps * np.linalg.norm(Ab, 1) * kappa
    t = np.diag(T)[:, None]                # the balancing is a diagonal scaling
    right = t * right_b                    # back to the loop's own coordinates
    left = left_b / t                      # T⁻ᴴ y
    return _judge(poles, np.abs(poles) - 1.0, tol, loop.omega,
                  lambda k: _uncoupled(loop, right[:, k], left[:, k]), lambda k: _mode_of(loop, right[:, k]), "dense")


def _structured(fe: FEModel, controller: control.StateSpace, modes: ModalResult, delay: int,
                hint: dict | None = None) -> Verdict | None:
    """The verdict from the loop's structure (:mod:`flexctrl.modal_loop`), or None where it does not apply.

    ``hint`` carries the core of the previous solve to the next (a bisection's loops differ only in damping).
    """
    spectrum = loop_spectrum(modal_loop(fe, controller, modes, delay), core=None if hint is None else hint.get("core"))
    if spectrum is None:
        return None
    if hint is not None:
        hint["core"] = spectrum.core
    return _judge(spectrum.poles, spectrum.gap, spectrum.tolerance, np.asarray(modes.omega, dtype=float),
                  lambda k: spectrum.uncoupled[k], lambda k: spectrum.mode[k], "structured")


def _small(modes: ModalResult, controller: control.StateSpace, delay: int) -> bool:
    """A loop the dense eigen-solve finishes faster than the structured one (``method="auto"``)."""
    return 2 * modes.omega.size + controller.nstates + delay * controller.ninputs <= AUTO_DENSE_STATES


def _check_method(method: str) -> None:
    if method not in METHODS:
        raise RequestError(f"method = {method!r}: expected one of {', '.join(map(repr, METHODS))}")


def _any_verdict(fe: FEModel, controller: control.StateSpace, modes: ModalResult, delay: int, method: str) -> Verdict:
    if method == "auto" and _small(modes, controller, delay):
        method = "dense"
    if method != "dense":
        v = _structured(fe, controller, modes, delay)
        if v is not None:
            return v
        if method == "structured":
            raise RequestError("method = 'structured': a mode's coupling is not small enough for the structured "
                             "eigen-solve (its core would exceed CORE_LIMIT states); expected method='dense' or 'auto'")
    return _verdict(full_order_loop(fe, controller, modes=modes, delay=delay))


def closed_loop_verdict(fe: FEModel, controller: control.StateSpace, *, modes: ModalResult | None = None,
                        delay: int = 0, method: str = "auto") -> Verdict:
    """Three-way stability verdict of a discrete controller on the full FE model.

    Parameters
    ----------
    fe : FEModel
    controller : control.StateSpace
        Discrete controller, output ``torque``, inputs by name (plant outputs,
        modal states, ``target``), as for :func:`flexctrl.simulate_closed_loop`.
    modes : ModalResult, optional
        Complete modal basis of ``fe`` to reuse (its damping is the model's;
        see :func:`with_modal_damping`).
    delay : int
        Measurement delay [samples].
    method : {"auto", "structured", "dense"}
        ``"dense"``: one balanced eigen-solve of the whole loop matrix with
        left and right eigenvectors (``O(n³)``; the oracle).  ``"structured"``:
        the controller and the low or strongly coupled modes solved densely,
        every other mode's pole pair from its own scalar characteristic
        equation (:func:`flexctrl.modal_loop.loop_spectrum`; ``O(n²)``), the
        same round-off bound and coupling test; an error where the structure
        does not apply.  ``"auto"``: dense up to :data:`AUTO_DENSE_STATES` loop
        states (where it is faster), else structured, and dense where that does not apply.

    Returns
    -------
    Verdict
    """
    _check_discrete(controller)
    _check_method(method)
    if modes is None or not modes.complete:
        modes = modal_analysis(fe, method="dense")
    with _one_blas_thread():
        return _any_verdict(fe, controller, modes, delay, method)


def damping_margin(fe: FEModel, controller: control.StateSpace, *, modes: ModalResult | None = None,
                   delay: int = 0, rtol: float = 0.01, zeta_max: float = 0.5,
                   verdict: Verdict | None = None, method: str = "auto") -> float:
    """ζ*: the smallest uniform modal damping ratio that makes the full-order loop stable.

    The ratio is added to every flexible mode of the full model (on top of
    its own damping).  0 if the loop is not unstable without it; ``inf`` if
    it is still unstable with ``zeta_max`` (the instability is not spillover).
    Found by geometric bisection on the verdict of the damped loop.

    Parameters
    ----------
    fe : FEModel
    controller : control.StateSpace
        Discrete controller (see :func:`closed_loop_verdict`).
    modes : ModalResult, optional
        Complete modal basis of ``fe``.
    delay : int
        Measurement delay [samples].
    rtol : float
        Relative width of the final bracket, > 0.
    zeta_max : float
        Largest damping ratio tried, > 0.
    verdict : Verdict, optional
        :func:`closed_loop_verdict` of the same loop (same ``fe``, ``controller``,
        ``modes``, ``delay``), to reuse instead of solving it again.
    method : {"auto", "structured", "dense"}
        As for :func:`closed_loop_verdict`; damping enters each mode's own 2×2
        block, so a structured bisection step costs one structured solve.

    Returns
    -------
    float
        ζ* [-], within ``rtol`` (relative) of the exact threshold: the upper
        end of the final bracket, so the loop is stable at the returned value
        (a loop already stable with 1e-10 reports 1e-10, an upper bound).
    """
    _check_discrete(controller)
    _check_method(method)
    rtol = positive_number("rtol", rtol, "a relative tolerance > 0 and < 1")
    zeta_max = positive_number("zeta_max", zeta_max, "a damping ratio > 0 and <= 1")
    if rtol >= 1:
        raise RequestError(f"rtol = {rtol!r}: expected a relative tolerance > 0 and < 1")
    if zeta_max > 1:  # beyond critical damping every mode is overdamped: no spillover question is left
        raise RequestError(f"zeta_max = {zeta_max!r}: expected a damping ratio > 0 and <= 1")
    if modes is None or not modes.complete:
        modes = modal_analysis(fe, method="dense")

    with _one_blas_thread():
        return _bisect(fe, controller, modes, delay, rtol, zeta_max, verdict, method)


def _bisect(fe: FEModel, controller: control.StateSpace, modes: ModalResult, delay: int, rtol: float,
            zeta_max: float, undamped: Verdict | None, method: str) -> float:
    def verdict(zeta: float) -> Verdict:
        return _any_verdict(fe, controller, with_modal_damping(modes, zeta), delay, method)

    if undamped is None:
        undamped = _any_verdict(fe, controller, modes, delay, method)
    if undamped.stability != "unstable":
        return 0.0
    # with damping nothing is left on the circle, so the bracket needs eigenvalues only (no eigenvectors,
    # ~2x cheaper): outside by more than the undamped loop's largest round-off bound is unstable
    band = float(np.max(undamped.tolerance))
    hint: dict = {}
    confirmed: dict[float, str] = {}

    if method == "auto" and _small(modes, controller, delay):
        method = "dense"

    def unstable(zeta: float) -> bool:
        if method != "dense":  # a structured step needs no eigenvectors of the big matrix anyway
            v = _structured(fe, controller, with_modal_damping(modes, zeta), delay, hint)
            if v is not None:  # the full verdict at once (cheap here), so no confirmation is needed below
                confirmed[zeta] = v.stability
                return v.stability == "unstable"
            if method == "structured":
                return verdict(zeta).stability == "unstable"  # raises the structured path's error
        A = full_order_loop(fe, controller, modes=with_modal_damping(modes, zeta), delay=delay).A
        return bool(np.abs(la.eigvals(la.matrix_balance(A, permute=False, scale=True)[0])).max() > 1 + band)

    # bracket around the first-order estimate: damping ζ moves an undamped z = e^{jωT} to |z| = e^{-ζωT},
    # so mode k pushed out to |z_k| needs ζ ≈ ln|z_k| / (ω_k T); the bracket then widens by factors of 4
    T = float(controller.dt)
    guesses = [math.log(m["abs_z"]) / (m["omega_rad_s"] * T) for m in undamped.unstable_modes if m["omega_rad_s"] > 0]
    guess = min(max(guesses, default=1e-6), zeta_max)
    guess = max(guess, ZETA_FLOOR)
    lo, hi = guess / 1.5, guess * 1.5
    if unstable(min(hi, zeta_max)):
        lo = hi
        while True:
            if lo >= zeta_max:
                return math.inf
            hi = min(4 * lo, zeta_max)
            if not unstable(hi):
                break
            lo = hi
    else:
        hi = min(hi, zeta_max)
        while lo > ZETA_FLOOR and not unstable(lo):
            hi, lo = lo, lo / 4
        if lo <= ZETA_FLOOR:
            return ZETA_FLOOR
    while hi / lo > 1 + rtol:
        mid = math.sqrt(lo * hi)
        if unstable(mid):
            lo = mid
        else:
            hi = mid
    # the returned ζ* must pass the full verdict too (it differs from the band test only within round-off)
    while (confirmed[hi] if hi in confirmed else verdict(hi).stability) == "unstable" and hi < zeta_max:
        hi = min(hi * (1 + rtol), zeta_max)
    return hi
