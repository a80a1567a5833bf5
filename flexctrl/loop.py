"""The loop closed: a plant and a controller as one system, and its classical margins.

Two questions are asked of every design.  On the *full* FE model: where do the
closed-loop poles go?  :func:`full_order_loop` builds the state matrix of the
complete modal plant (every FE mode, exact ZOH at the controller's sample
time) closed by the controller, which reads its inputs by name — plant
outputs or modal states — through an optional measurement delay line;
:func:`flexctrl.closed_loop_verdict` and :mod:`flexctrl.modal_loop` judge it.
On the design plant: how much gain and phase can the loop lose?
:func:`loop_analysis` breaks it at the plant input (the torque).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import control
import numpy as np

from ._validate import expect_type
from .analysis import frequency_grid
from .design import Design
from .errors import RequestError
from .fe import FEModel
from .modal import ModalResult, modal_analysis
from .plant import PLANT_OUTPUTS, plant

__all__ = [
    "FullOrderLoop",
    "LoopAnalysis",
    "close_loop",
    "controller_parts",
    "full_order_loop",
    "full_order_poles",
    "loop_analysis",
    "read_rows",
]


def full_order_poles(fe: FEModel, controller: control.StateSpace, *, modes: ModalResult | None = None,
                     delay: int = 0) -> np.ndarray:
    """Closed-loop poles of the *full* FE model with a (reduced-order) controller.

    The full model is the complete modal plant (every FE mode, exact ZOH at the
    controller's sample time if it is discrete); the controller reads its
    inputs by name — plant outputs or modal states — and ``target`` is held
    at zero.  Poles outside the stability region reveal spillover of the
    truncated modes; :func:`flexctrl.closed_loop_verdict` tells round-off on
    the boundary from real spillover.

    Parameters
    ----------
    fe : FEModel
    controller : control.StateSpace
        Output ``torque``; inputs as for :func:`flexctrl.simulate_closed_loop`.
    modes : ModalResult, optional
        Complete modal basis of ``fe`` to reuse.
    delay : int
        Measurement delay in samples (discrete controllers).

    Returns
    -------
    poles : ndarray of complex
        s-plane poles (continuous) or z-plane poles (discrete).
    """
    expect_type("full_order_poles(fe)", fe, FEModel)
    expect_type("full_order_poles(controller)", controller, control.StateSpace)
    return np.linalg.eigvals(full_order_loop(fe, controller, modes=modes, delay=delay).A)


@dataclass(frozen=True, eq=False)
class FullOrderLoop:
    """The full FE model closed by a controller, as one state matrix.

    Attributes
    ----------
    A : ndarray, shape (n, n)
        Closed-loop state matrix; the first ``n_plant`` states are the full
        modal plant's ``[rigid_angle, eta_1…, rates…]``, then the controller's
        states, then the measurement delay line.
    n_plant : int
        States of the full plant (``2 · modes``).
    B : ndarray, shape (n_plant, 1)
        Torque input of the plant (its control path).
    Cy : ndarray, shape (n_y, n_plant)
        What the controller reads of the plant (its observation path).
    U : ndarray, shape (n,)
        The torque as a function of the closed-loop state (the loop's control path).
    omega : ndarray, shape (n_plant // 2,)
        Natural frequency of each FE mode [rad/s].
    """

    A: np.ndarray
    n_plant: int
    B: np.ndarray
    Cy: np.ndarray
    U: np.ndarray
    omega: np.ndarray


def full_order_loop(fe: FEModel, controller: control.StateSpace, *, modes: ModalResult | None = None,
                    delay: int = 0) -> FullOrderLoop:
    """The closed-loop state matrix of the full FE model with a controller (see :func:`full_order_poles`).

    Parameters
    ----------
    fe : FEModel
    controller : control.StateSpace
    modes : ModalResult, optional
        Complete modal basis of ``fe`` (its ``modal_damping`` is the full model's damping).
    delay : int
        Measurement delay in samples (discrete controllers).

    Returns
    -------
    FullOrderLoop
    """
    expect_type("full_order_loop(fe)", fe, FEModel)
    expect_type("full_order_loop(controller)", controller, control.StateSpace)
    if modes is None or not modes.complete:
        modes = modal_analysis(fe, method="dense")
    names, Ac, Bc, Cc, Dc = controller_parts(controller)
    outputs = [n for n in names if n in PLANT_OUTPUTS] or ["hub_angle"]
    discrete = controller.isdtime(strict=True)
    if delay and not discrete:
        raise RequestError("delay: only for discrete controllers")
    full = plant(fe, fe.n_dof - 1, outputs, modes=modes, dt=controller.dt if discrete else None)
    A, B = np.asarray(full.A), np.asarray(full.B)
    Cy, Dy = read_rows(names, np.asarray(full.C), np.asarray(full.D), full.output_labels, full.state_labels)
    Acl, U, _, _ = close_loop(A, B, Cy, Dy, Ac, Bc, Cc, Dc, delay)
    return FullOrderLoop(A=Acl, n_plant=A.shape[0], B=B, Cy=Cy, U=U, omega=np.asarray(modes.omega, dtype=float))


def controller_parts(controller: control.StateSpace) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The feedback part of a controller: the names it reads (``target`` dropped) and ``Ac, Bc, Cc, Dc`` on them."""
    names = [n for n in controller.input_labels if n != "target"]
    keep = [controller.input_labels.index(n) for n in names]
    Ac, Bc, Cc, Dc = (np.asarray(m, dtype=float) for m in (controller.A, controller.B, controller.C, controller.D))
    return names, Ac, Bc[:, keep], Cc, Dc[:, keep]


def read_rows(names: Sequence[str], C: np.ndarray, D: np.ndarray, output_labels: Sequence[str],
              state_labels: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """What a controller reads of a plant: ``y = Cy x + Dy τ``, one row per name (an output or a state).

    Parameters
    ----------
    names : sequence of str
    C, D : ndarray, shapes (n_out, n_x), (n_out, 1)
        The plant's outputs ``output_labels``.
    output_labels, state_labels : sequence of str

    Returns
    -------
    Cy : ndarray, shape (len(names), n_x)
    Dy : ndarray, shape (len(names), 1)
    """
    Cy = np.zeros((len(names), C.shape[1]))
    Dy = np.zeros((len(names), 1))
    states = {s: i for i, s in enumerate(state_labels)}
    for r, n in enumerate(names):
        if n in PLANT_OUTPUTS:
            i = list(output_labels).index(n)
            Cy[r], Dy[r, 0] = C[i], D[i, 0]
        elif n in states:
            Cy[r, states[n]] = 1.0
        else:
            raise RequestError(f"controller input {n!r}: not an output or modal state of the full model")
    return Cy, Dy


def close_loop(A: np.ndarray, B: np.ndarray, Cy: np.ndarray, Dy: np.ndarray, Ac: np.ndarray, Bc: np.ndarray,
               Cc: np.ndarray, Dc: np.ndarray, delay: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A plant ``(A, B, Cy, Dy)`` closed by a controller ``(Ac, Bc, Cc, Dc)``, with an extra measurement ``w``.

    ``w`` is added to what the controller reads (at the input of the delay
    line, if any): the closed loop is ``X⁺ = Acl X + E w``, ``τ = U X + DT w``.
    With ``delay`` samples the controller reads ``Cy x`` through a shift
    register (the plant's feedthrough ``Dy`` does not enter it).

    Returns
    -------
    Acl : ndarray, shape (n, n)
        States ``[plant…, controller…, delay line…]``.
    U : ndarray, shape (n,)
    E : ndarray, shape (n, n_y)
    DT : ndarray, shape (n_y,)
    """
    nx, nc, n_y = A.shape[0], Ac.shape[0], Cy.shape[0]
    if delay:
        # measurement shift register of `delay` samples between plant and controller
        n_d = delay * n_y
        Dreg = np.zeros((n_d, n_d))
        Dreg[n_y:, :-n_y] = np.eye(n_d - n_y) if n_d > n_y else Dreg[n_y:, :-n_y]
        Ereg = np.zeros((n_d, nx))
        Ereg[:n_y] = Cy
        sel = np.zeros((n_y, n_d))
        sel[:, -n_y:] = np.eye(n_y)
        U = np.hstack([np.zeros(nx), Cc[0], (Dc @ sel)[0]])
        top = np.hstack([A, B @ Cc, B @ Dc @ sel])
        mid = np.hstack([np.zeros((nc, nx)), Ac, Bc @ sel])
        bot = np.hstack([Ereg, np.zeros((n_d, nc)), Dreg])
        E = np.zeros((nx + nc + n_d, n_y))
        E[nx + nc:nx + nc + n_y] = np.eye(n_y)
        return np.vstack([top, mid, bot]), U, E, np.zeros(n_y)
    if np.any(Dy) and np.any(Dc):
        # y = Cy x + Dy u, u = Cc xc + Dc y  ->  u = (1 - Dc Dy)^-1 (Cc xc + Dc Cy x)
        gain = 1.0 / (1.0 - float(Dc @ Dy))
    else:
        gain = 1.0
    U = gain * np.hstack([(Dc @ Cy)[0], Cc[0]])
    top = np.hstack([A + gain * B @ Dc @ Cy, gain * B @ Cc])
    bottom = np.hstack([Bc @ Cy + gain * Bc @ Dy @ Dc @ Cy, Ac + gain * Bc @ Dy @ Cc])
    DT = gain * Dc[0]
    E = np.vstack([B @ DT[None, :], Bc + Bc @ Dy @ DT[None, :]])
    return np.vstack([top, bottom]), U, E, DT


@dataclass(frozen=True, eq=False)
class LoopAnalysis:
    """Classical margins of a loop broken at the plant input (the torque).

    Attributes
    ----------
    loop : control.StateSpace
        Loop transfer ``L = −C(z) P(z)`` from the torque back to the torque
        (negative-feedback convention, so ``1 + L`` is the return difference).
    gain_margin : float
        [-], ``inf`` if the phase never crosses −180°.
    phase_margin : float
        [deg].
    crossover_rad_s : float
        Gain crossover frequency [rad/s].
    omega : ndarray
        Frequencies of the sensitivity [rad/s].
    sensitivity : ndarray
        ``|S(jω)| = |1 / (1 + L)|``.
    peak_sensitivity : float
        ``max |S|`` (1 / the distance of the Nyquist curve to −1).
    """

    loop: control.StateSpace
    gain_margin: float
    phase_margin: float
    crossover_rad_s: float
    omega: np.ndarray
    sensitivity: np.ndarray
    peak_sensitivity: float


def loop_analysis(design: Design, omega: np.ndarray | None = None) -> LoopAnalysis:
    """Gain and phase margins and the sensitivity at the plant input of a design.

    The loop is the design plant with the controller (the ``target`` input
    held at zero); for a state-feedback design the controller reads the
    plant's states.

    Parameters
    ----------
    design : Design
    omega : ndarray, optional
        Frequencies [rad/s] for the sensitivity (default: log grid to Nyquist).

    Returns
    -------
    LoopAnalysis
    """
    P = design.plant
    K = design.linear_law
    names = [n for n in K.input_labels if n != "target"]
    rows, feed = [], []
    for n in names:
        if n in P.output_labels:
            i = P.output_labels.index(n)
            rows.append(np.asarray(P.C)[i])
            feed.append(np.asarray(P.D)[i, 0])
        else:
            e = np.zeros(P.nstates)
            e[P.state_labels.index(n)] = 1.0
            rows.append(e)
            feed.append(0.0)
    meas = control.ss(P.A, P.B, np.array(rows), np.array(feed)[:, None], *([P.dt] if P.isdtime(strict=True) else []))
    idx = [K.input_labels.index(n) for n in names]
    Kc = control.ss(K.A, np.asarray(K.B)[:, idx], K.C, np.asarray(K.D)[:, idx],
                    *([K.dt] if K.isdtime(strict=True) else []))
    L = -(Kc * meas)  # torque -> sensors -> torque, sign for negative feedback
    if omega is None:
        top = np.pi / P.dt if P.isdtime(strict=True) else 1e4
        poles = np.abs(np.log(P.poles().astype(complex)) / P.dt) if P.isdtime(strict=True) else np.abs(P.poles())
        omega = frequency_grid(1e-2, 0.999 * top, resonances=poles[poles > 1e-2], damping=1e-4, n_base=2000)
    H = np.asarray(control.frequency_response(L, omega).complex).ravel()
    S = np.abs(1 / (1 + H))
    # margins read off the dense grid: python-control's polynomial/FRD search is thrown off by the
    # plant's poles on the stability boundary (rigid double integrator, undamped modes)
    mag, phase = np.abs(H), np.angle(H, deg=True)
    cross = np.flatnonzero(np.diff(np.sign(mag - 1.0)) != 0)
    pm, wc = np.inf, np.nan
    for i in cross:
        f = np.log(mag[i]) / (np.log(mag[i]) - np.log(mag[i + 1]))
        ph = phase[i] + f * (((phase[i + 1] - phase[i] + 180) % 360) - 180)
        margin = ((ph + 180) % 360 + 360) % 360
        margin = min(margin, 360 - margin)
        if margin < pm:
            pm, wc = margin, float(np.exp(np.log(omega[i]) + f * np.log(omega[i + 1] / omega[i])))
    flips = np.flatnonzero((np.diff(np.sign(H.imag)) != 0) & (H.real[:-1] < 0))
    gm = np.inf
    for i in flips:
        f = H.imag[i] / (H.imag[i] - H.imag[i + 1])
        re = H.real[i] + f * (H.real[i + 1] - H.real[i])
        if re < 0:
            gm = min(gm, 1 / abs(re))
    return LoopAnalysis(L, float(gm), float(pm), float(wc), omega, S, float(S.max()))
