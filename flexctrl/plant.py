"""Reduction of the FE arm to a python-control plant.

:func:`plant` returns a :class:`control.StateSpace` in modal coordinates with
named signals: input ``torque`` [N m], outputs chosen from
:data:`PLANT_OUTPUTS`, states ``rigid_angle`` [rad], ``eta_1`` … (mass-normalised
modal coordinates) and their rates.  The rigid mode is kept exactly as a double
integrator ``φ̈ = τ / I_O``.  Options: a static correction (residual flexibility
of the truncated modes as a feedthrough ``D``), balanced truncation of the
flexible part (the rigid mode is split off first), and exact zero-order-hold
discretisation mode by mode (no matrix exponential of a stiff ``A``).

:func:`full_plant` exports the whole FE model (all DOFs) for comparison, and
:func:`transmission_zeros` computes the zeros of the FE model itself from the
second-order pencil ``[[K + s² M, −B], [c, 0]]``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ._validate import expect_type
from .fe import FEModel, assemble
from .signals import OUTPUTS, PLANT_OUTPUTS, PLANT_UNITS
from .modal import ModalResult, modal_analysis
from .model import Arm
from .newmark import zoh_amplification
from .errors import RequestError

if TYPE_CHECKING:
    import control

__all__ = [
    "PLANT_OUTPUTS",
    "PLANT_UNITS",
    "full_plant",
    "plant",
    "plant_matrices",
    "modal_io",
    "zoh_blocks",
    "static_flexibility",
    "transmission_zeros",
]

def _check_outputs(outputs: Sequence[str]) -> list[str]:
    if isinstance(outputs, str):
        outputs = [outputs]
    outputs = list(outputs)
    if not outputs:
        raise RequestError("outputs = []: expected at least one output name")
    for name in outputs:
        if name not in PLANT_OUTPUTS:
            raise RequestError(f"output {name!r}: expected one of {', '.join(PLANT_OUTPUTS)}")
    return outputs


def output_row(fe: FEModel, name: str) -> tuple[np.ndarray, int]:
    """Row acting on q, and the derivative order it reads (0, 1 or 2)."""
    if name == "tip_acceleration":
        return fe.outputs["tip_position"], 2
    if name.endswith("_rate"):
        return fe.outputs[name[: -len("_rate")]], 1
    return fe.outputs[name], 0


def static_flexibility(fe: FEModel) -> np.ndarray:
    """Quasi-static elastic response to a unit torque, with inertia relief.

    ``u = Σ_flexible φ_k φ_kᵀ B / ω_k²`` computed without modes: the torque's
    rigid-body part is removed, ``K u = B − M r (rᵀB)/(rᵀMr)`` is solved on the
    elastic block (positive definite) and ``u`` is made M-orthogonal to the
    rigid mode ``r = e_φ``.

    Parameters
    ----------
    fe : FEModel

    Returns
    -------
    u : ndarray, shape (n_dof,)
        Generalised displacement per unit torque [per N m].
    """
    M = fe.M.tocsr()
    m0 = float(M[0, 0])
    Mr = M[:, [0]].toarray().ravel()
    f_el = fe.B - Mr * fe.B[0] / m0
    u = np.zeros(fe.n_dof)
    u[1:] = spla.spsolve(sp.csc_matrix(fe.K.tocsr()[1:, 1:]), f_el[1:])
    return u - np.eye(fe.n_dof)[0] * (Mr @ u) / m0


def _modal_matrices(fe: FEModel, modes: ModalResult, outputs: list[str], static_correction: bool):
    """A, B, C, D of the modal plant with states [rigid_angle, eta..., rates]."""
    n = modes.omega.size
    b, C, D = modal_io(fe, modes, outputs, static_correction=static_correction)
    A = np.zeros((2 * n, 2 * n))
    A[:n, n:] = np.eye(n)
    A[n:, :n] = -np.diag(modes.omega**2)
    A[n:, n:] = -np.diag(modes.modal_damping)
    B = np.concatenate([np.zeros(n), b])[:, None]
    return A, B, C, D


def modal_io(fe: FEModel, modes: ModalResult, outputs: Sequence[str], *, static_correction: bool = False):
    """Input and output maps of the modal plant, without its (diagonal) dynamics.

    Parameters
    ----------
    fe : FEModel
    modes : ModalResult
        The modes kept (rigid first).
    outputs : sequence of str
        Names from :data:`PLANT_OUTPUTS`.
    static_correction : bool
        As for :func:`plant`.

    Returns
    -------
    b : ndarray, shape (n,)
        Torque into each mode's acceleration, ``η̈_k = … + b_k τ`` (the rigid one in rad/s² per N m).
    C : ndarray, shape (n_y, 2 n)
        Outputs from the states ``[rigid_angle, eta_1…, rates…]``.
    D : ndarray, shape (n_y, 1)
    """
    outputs = list(outputs)
    n = modes.omega.size
    Phi = modes.shapes.copy()
    # rigid state in radians, phi = eta_0 / sqrt(I_O): its shape is e_phi and phi'' = B_phi tau / I_O
    Phi[:, 0] *= np.sqrt(fe.hub_axis_inertia)
    b = Phi.T @ fe.B
    b[0] /= fe.hub_axis_inertia
    w2 = modes.omega**2
    c_modal = modes.modal_damping
    C = np.zeros((len(outputs), 2 * n))
    D = np.zeros((len(outputs), 1))
    residual = None
    for i, name in enumerate(outputs):
        row, order = output_row(fe, name)
        g = row @ Phi
        if order == 0:
            C[i, :n] = g
            if static_correction:
                if residual is None:
                    kept = Phi[:, 1:] @ (b[1:] / w2[1:])
                    residual = static_flexibility(fe) - kept
                D[i, 0] = row @ residual
        elif order == 1:
            C[i, n:] = g
        else:
            C[i, :n] = -g * w2
            C[i, n:] = -g * c_modal
            D[i, 0] = g @ b
    return b, C, D


def state_names(n_flex: int) -> list[str]:
    """The modal plant's state names: positions ``rigid_angle, eta_1 … eta_n``, then their ``*_rate``."""
    pos = ["rigid_angle", *(f"eta_{k}" for k in range(1, n_flex + 1))]
    rate = ["rigid_rate", *(f"eta_{k}_rate" for k in range(1, n_flex + 1))]
    return pos + rate


def modal_state(name: str) -> tuple[int, int] | None:
    """What a name of :func:`state_names` reads: the mode (0 the rigid one) and the order (0 position, 1 rate).

    Returns
    -------
    (mode, order) or None
        ``None`` for a name that is not a modal state.
    """
    order, base = (1, name[: -len("_rate")]) if name.endswith("_rate") else (0, name)
    if base in ("rigid_angle", "rigid"):  # "rigid" from "rigid_rate"
        return 0, order
    if base.startswith("eta_") and base[4:].isdigit() and int(base[4:]) >= 1:
        return int(base[4:]), order
    return None


def _zoh(A: np.ndarray, B: np.ndarray, n: int, dt: float, modes: ModalResult) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH discretisation, mode by mode (the modal A is block-structured)."""
    Az, Bz = zoh_blocks(modes.omega, modes.modal_damping, B[n:, 0], dt)
    Ad = np.zeros_like(A)
    Bd = np.zeros_like(B)
    i = np.arange(n)
    for r in range(2):
        for c in range(2):
            Ad[i + r * n, i + c * n] = Az[:, r, c]
        Bd[i + r * n, 0] = Bz[:, r]
    return Ad, Bd


def zoh_blocks(omega: np.ndarray, c: np.ndarray, b: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Each mode's exact zero-order-hold step, ``[η, η̇]_{k+1} = A_k [η, η̇]_k + B_k τ_k``.

    Parameters
    ----------
    omega, c : ndarray, shape (n,)
        Natural frequencies [rad/s] and modal damping ``2 ζ ω`` [1/s].
    b : ndarray, shape (n,)
        Torque into each mode's acceleration.
    dt : float
        Sample time [s].

    Returns
    -------
    A : ndarray, shape (n, 2, 2)
    B : ndarray, shape (n, 2)
    """
    w, c, b = (np.asarray(x, dtype=float) for x in (omega, c, b))
    A = np.zeros((w.size, 2, 2))
    B = np.zeros((w.size, 2))
    free = (w == 0) & (c == 0)
    # a free mode (the rigid one) is a double integrator: not diagonalisable, so apart
    A[free] = [[1.0, dt], [0.0, 1.0]]
    B[free] = np.stack([dt**2 / 2 * b[free], dt * b[free]], axis=1)
    idx = np.flatnonzero(~free)
    if idx.size:
        Az, _, l0 = zoh_amplification(w[idx], c[idx], dt)
        A[idx] = Az[:, :2, :2]
        B[idx] = l0[:, :2] * b[idx, None]
    return A, B


def _balanced(A, B, C, D, n_keep: int):
    """Square-root balanced truncation of a stable system to ``n_keep`` states."""
    P = la.solve_continuous_lyapunov(A, -B @ B.T)
    Q = la.solve_continuous_lyapunov(A.T, -C.T @ C)
    # symmetric square roots via eigen-decomposition tolerate semi-definite round-off
    def root(X):
        e, V = la.eigh((X + X.T) / 2)
        return V * np.sqrt(np.clip(e, 0, None))
    R, S = root(P), root(Q)
    U, hsv, Vt = la.svd(S.T @ R)
    if hsv[n_keep - 1] <= 1e-14 * hsv[0]:
        raise RequestError(f"n_modes = {n_keep // 2}: balanced truncation has only numerically zero Hankel values left")
    Sigma = np.diag(hsv[:n_keep] ** -0.5)
    T = R @ Vt[:n_keep].T @ Sigma
    Ti = Sigma @ U[:, :n_keep].T @ S.T
    return Ti @ A @ T, Ti @ B, C @ T, D, hsv


def plant(
    model: Arm | FEModel,
    n_modes: int | None = None,
    outputs: Sequence[str] = ("hub_angle", "tip_position"),
    *,
    static_correction: bool = False,
    reduction: str = "modal",
    dt: float | None = None,
    modes: ModalResult | None = None,
    name: str | None = None,
) -> control.StateSpace:
    """The arm as a python-control state-space plant.

    Parameters
    ----------
    model : Arm or FEModel
        The arm (assembled if an :class:`Arm`).
    n_modes : int, optional
        Flexible modes kept, ``1 <= n_modes <= n_dof - 1`` (default:
        ``min(10, n_dof - 1)``); the rigid mode is always included.  With
        ``n_dof - 1`` the plant is the full FE model in modal coordinates.
    outputs : sequence of str
        Names from :data:`PLANT_OUTPUTS`.
    static_correction : bool
        Add the truncated modes' quasi-static response of displacement
        outputs as a feedthrough ``D``, so their low-frequency gains are exact.
    reduction : {"modal", "balanced"}
        ``balanced``: balanced truncation of the damped flexible part of the
        complete modal model to ``2 n_modes`` states (the rigid mode is kept
        exactly and separately; states are then named ``x_k``).
    dt : float, optional
        Sample time [s] for a discrete-time plant with zero-order hold
        (exact per mode; ``modal`` reduction only).
    modes : ModalResult, optional
        Precomputed modes of ``model`` to reuse.
    name : str, optional
        System name (default from the arm's name).

    Returns
    -------
    control.StateSpace
        Input ``torque``, the chosen outputs, named states.

    Raises
    ------
    ValueError
        Unknown output, ``n_modes`` out of range, unknown reduction, a sample
        time <= 0, or balanced truncation of an undamped arm.
    """
    import control  # python-control takes ~1 s to import: only where a StateSpace is built

    expect_type("plant(model)", model, (Arm, FEModel))
    fe = assemble(model) if isinstance(model, Arm) else model
    A, B, C, D, states = plant_matrices(fe, n_modes, outputs, static_correction=static_correction,
                                        reduction=reduction, dt=dt, modes=modes)
    return control.ss(A, B, C, D, *([dt] if dt is not None else []), inputs=["torque"],
                      outputs=_check_outputs(outputs), states=states, name=name or fe.arm.name)


def plant_matrices(
    fe: FEModel,
    n_modes: int | None = None,
    outputs: Sequence[str] = ("hub_angle", "tip_position"),
    *,
    static_correction: bool = False,
    reduction: str = "modal",
    dt: float | None = None,
    modes: ModalResult | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """The matrices and state names of :func:`plant`, without python-control.

    Same parameters and checks as :func:`plant` (``fe`` assembled).

    Returns
    -------
    A, B, C, D : ndarray, shapes (n_x, n_x), (n_x, 1), (n_y, n_x), (n_y, 1)
    states : list of str, length n_x
    """
    outputs = _check_outputs(outputs)
    n_max = fe.n_dof - 1
    if n_modes is None:
        n_modes = min(10, n_max)
    if isinstance(n_modes, bool) or not isinstance(n_modes, (int, np.integer)) or not 1 <= n_modes <= n_max:
        raise RequestError(
            f"n_modes = {n_modes!r}: expected an integer from 1 to {n_max} "
            f"(the flexible modes of this {fe.n_elements}-element model)"
        )
    if reduction not in ("modal", "balanced"):
        raise RequestError(f"reduction = {reduction!r}: expected 'modal' or 'balanced'")
    if dt is not None and (not np.isfinite(dt) or dt <= 0):
        raise RequestError(f"dt = {dt!r}: expected a sample time > 0 [s]")

    if reduction == "balanced":
        if dt is not None:
            raise RequestError("dt: discretise a balanced plant with control.c2d; expected reduction='modal'")
        full = modes if (modes is not None and modes.complete) else modal_analysis(fe)
        if np.any(full.modal_damping[full.n_rigid:] <= 0):
            raise RequestError(
                "reduction = 'balanced': the flexible modes are undamped, so their Gramians do not "
                "exist; add [damping] to the model or use reduction='modal'"
            )
        A, B, C, D = _modal_matrices(fe, full, outputs, False)
        n = full.omega.size
        rigid = [0, n]
        flex = [i for i in range(2 * n) if i not in rigid]
        Ar, Br, Cr, Dr, _ = _balanced(A[np.ix_(flex, flex)], B[flex], C[:, flex], D, 2 * n_modes)
        A2 = la.block_diag(A[np.ix_(rigid, rigid)], Ar)
        B2 = np.vstack([B[rigid], Br])
        C2 = np.hstack([C[:, rigid], Cr])
        states = ["rigid_angle", "rigid_rate", *(f"x_{k}" for k in range(1, 2 * n_modes + 1))]
        return A2, B2, C2, Dr, states

    if modes is None or modes.omega.size < n_modes + 1:
        modes = modal_analysis(fe, n_modes)
    elif modes.omega.size > n_modes + 1:
        modes = _truncate(modes, n_modes)
    A, B, C, D = _modal_matrices(fe, modes, outputs, static_correction)
    if dt is not None:
        A, B = _zoh(A, B, modes.omega.size, float(dt), modes)
    return A, B, C, D, state_names(n_modes)


def _truncate(modes: ModalResult, n_modes: int) -> ModalResult:
    k = modes.n_rigid + n_modes
    return dataclasses.replace(modes, omega=modes.omega[:k], shapes=modes.shapes[:, :k],
                               modal_damping=modes.modal_damping[:k], complete=False)


def full_plant(fe: FEModel, outputs: Sequence[str] = OUTPUTS, name: str | None = None) -> control.StateSpace:
    """The whole FE model as a state space, states ``[q, q̇]`` (all DOFs).

    Parameters
    ----------
    fe : FEModel
        Assembled model; modal damping is turned into the equivalent dense ``C``.
    outputs : sequence of str
        Displacement outputs from :data:`flexctrl.OUTPUTS`.
    name : str, optional

    Returns
    -------
    control.StateSpace
        ``A = [[0, I], [−M⁻¹K, −M⁻¹C]]``, input ``torque``.
    """
    import control

    outputs = list(outputs)
    Cy = fe.output_matrix(outputs)
    M = fe.M.toarray()
    K = fe.K.toarray()
    if fe.C is not None:
        Cd = fe.C.toarray()
    else:
        m = modal_analysis(fe, method="dense")
        MPhi = M @ m.shapes
        Cd = MPhi @ np.diag(m.modal_damping) @ MPhi.T
    n = fe.n_dof
    lu = la.cho_factor(M)
    A = np.zeros((2 * n, 2 * n))
    A[:n, n:] = np.eye(n)
    A[n:, :n] = -la.cho_solve(lu, K)
    A[n:, n:] = -la.cho_solve(lu, Cd)
    B = np.concatenate([np.zeros(n), la.cho_solve(lu, fe.B)])[:, None]
    C = np.hstack([Cy, np.zeros_like(Cy)])
    states = [*fe.dof_names, *(f"{d}_rate" for d in fe.dof_names)]
    return control.ss(A, B, C, np.zeros((len(outputs), 1)), inputs=["torque"], outputs=outputs,
                      states=states, name=name or f"{fe.arm.name} (full FE)")


def transmission_zeros(fe: FEModel, output: str) -> np.ndarray:
    """Zeros of torque → ``output`` of the undamped FE model, sorted by magnitude.

    The zeros are the ``s`` at which ``[[K + s² M, −B], [c, 0]]`` is singular;
    with ``λ = −s²`` that is the generalised eigenproblem
    ``[[K, −B], [c, 0]] v = λ [[M, 0], [0, 0]] v``.

    Parameters
    ----------
    fe : FEModel
        Model (its damping is ignored).
    output : str
        A displacement output from :data:`flexctrl.OUTPUTS`.

    Returns
    -------
    zeros : ndarray of complex, shape (n_z,)
        Both roots ``±√(−λ)`` of each finite ``λ``.
    """
    if output not in OUTPUTS:
        raise RequestError(f"output {output!r}: expected one of {', '.join(OUTPUTS)}")
    n = fe.n_dof
    L = np.zeros((n + 1, n + 1))
    L[:n, :n] = fe.K.toarray()
    L[:n, n] = -fe.B
    L[n, :n] = fe.outputs[output]
    R = np.zeros_like(L)
    R[:n, :n] = fe.M.toarray()
    lam = la.eigvals(L, R)
    lam = lam[np.isfinite(lam)]
    lam = lam[np.abs(lam) < 1e12 * max(1.0, np.abs(lam).min(initial=1.0))]
    s = np.sqrt(-lam.astype(complex))
    zeros = np.concatenate([s, -s])
    return zeros[np.argsort(np.abs(zeros), kind="stable")]
