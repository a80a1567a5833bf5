"""The discrete control law as it runs on the target: one sample, the drive's saturation, anti-windup.

Every design here ends as one discrete linear system clocked at the sample
time ``T``; per sample, with ``u = [y…, target]`` in the controller's input
order::

    command  = C x + D u                       (N m, what the linear law asks)
    torque   = min(max(command, −τ_max), τ_max) (what the drive can give)
    x⁺       = A x + B u + a (torque − command)

``a`` is zero without anti-windup.  With integral action (the state
``hub_angle_integral`` = ``∫(hub_angle − target) dt``) a saturated drive
lets the integral grow while the arm cannot follow: it winds up and the move
overshoots.  **Back-calculation** (Åström & Hägglund, *Advanced PID
Control*, 2006, §3.5): the integrator is driven back by the excess
``torque − command`` at the tracking rate ``k_aw = 1/T_t`` [1/s]; in the
integrator's torque units ``v = k_i ξ`` the update is
``v⁺ = v + k_i h e + k_aw h (torque − command)``, so ``a = e_ξ k_aw h / k_i``
(:func:`back_calculation`).  The closed-loop engine
(:func:`flexctrl.simulate_closed_loop`) and the exported C code
(:mod:`flexctrl.export`) run this same sample.

The same law has many realizations ``(T⁻¹AT, T⁻¹B, CT, D)``, equal in
exact arithmetic but not in floating point: a controller that carries
lightly damped estimates of the arm's modes and a high-order roll-off
filter, in the design's coordinates, turns the last-bit differences of two
summation orders into torque differences of 1e-10 (a 4th-order roll-off).
The **balanced** realization (Moore 1981: the controllability and
observability Gramians equal and diagonal) is among the least sensitive to
round-off (Mullis & Roberts 1976 give the optimum; balanced is within a
small factor of it): :func:`balanced_realization`.
"""

from __future__ import annotations

import control
import numpy as np
import scipy.linalg as la

from ._validate import expect_type, finite_array, positive_number
from .design import estimate_name
from .errors import RequestError

__all__ = ["INTEGRAL_STATE", "back_calculation", "balanced_realization", "controller_matrices", "saturated_step"]

#: The integral-action state of :func:`flexctrl.lqr` / :func:`flexctrl.lqg` that anti-windup acts on.
INTEGRAL_STATE = "hub_angle_integral"


def saturated_step(A: np.ndarray, B: np.ndarray, C: np.ndarray, D: np.ndarray, x: np.ndarray, u_in: np.ndarray,
                   torque_max: float | None, aw: np.ndarray | None) -> tuple[np.ndarray, float, float]:
    """One sample of a discrete controller with output saturation and back-calculation anti-windup.

    ``command = C x + D u``, ``torque = clip(command, ±torque_max)``,
    ``x⁺ = A x + B u + aw (torque − command)``; the sums in this order
    (``C x`` then ``D u``; ``A x`` then ``B u``) are the ones the exported C
    code evaluates.

    Parameters
    ----------
    A : ndarray, shape (n_x, n_x)
    B : ndarray, shape (n_x, n_u)
    C : ndarray, shape (1, n_x)
    D : ndarray, shape (1, n_u)
        The controller's matrices (see :func:`controller_matrices`).
    x : ndarray, shape (n_x,)
        Controller state before the sample.
    u_in : ndarray, shape (n_u,)
        Inputs in the controller's input order (readings and target) [sensor units, rad].
    torque_max : float or None
        Saturation [N m] (None: none).
    aw : ndarray, shape (n_x,), or None
        Anti-windup vector (:func:`back_calculation`); None: off.

    Returns
    -------
    x_next : ndarray, shape (n_x,)
    torque : float
        Applied (saturated) torque [N m].
    command : float
        The linear law's command [N m].
    """
    command = float((C @ x + D @ u_in)[0])
    x_next = A @ x + B @ u_in
    torque = command if torque_max is None else min(max(command, -torque_max), torque_max)
    if aw is not None:
        x_next = x_next + aw * (torque - command)
    return x_next, torque, command


def controller_matrices(controller: control.StateSpace) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``A, B, C, D`` of a discrete one-output controller as 2-D float arrays (shapes as in :func:`saturated_step`).

    Raises
    ------
    RequestError
        Not discrete, not one output, or a non-finite entry.
    """
    expect_type("controller", controller, control.StateSpace)
    if not controller.isdtime(strict=True):
        raise RequestError("controller: expected a discrete-time system (dt = the sample time)")
    if controller.noutputs != 1:
        raise RequestError(f"controller has {controller.noutputs} outputs: expected one, the torque")
    n, m = controller.nstates, controller.ninputs
    shapes = {"A": (n, n), "B": (n, m), "C": (1, n), "D": (1, m)}
    return tuple(finite_array(f"controller {k}", np.asarray(getattr(controller, k), dtype=float).reshape(s))
                 for k, s in shapes.items())


def back_calculation(controller: control.StateSpace, anti_windup_gain: float, *,
                     integral_gain: float | None = None) -> np.ndarray:
    """The anti-windup vector ``a`` of back-calculation on the integral state (module docstring).

    Parameters
    ----------
    controller : control.StateSpace
        Discrete, with the state ``hub_angle_integral``.
    anti_windup_gain : float
        Tracking rate ``k_aw = 1/T_t`` [1/s], ``0 < k_aw · T ≤ 1``.
    integral_gain : float, optional
        ``k_i``: the torque per unit integral state the regulator commands [N m / (rad s)], i.e.
        ``−Design.regulator.K[0, -1]``.  Default: the controller's output-row entry on the integral,
        which is ``k_i`` for :func:`flexctrl.state_feedback` and :func:`flexctrl.lqg`; behind a roll-off
        filter that entry is only the filter's feedthrough times ``k_i``, so it must be given.

    Returns
    -------
    ndarray, shape (n_x,)
        ``k_aw T / k_i`` on the integral state, zero elsewhere.
    """
    _, _, C, _ = controller_matrices(controller)
    labels = list(controller.state_labels)
    if INTEGRAL_STATE not in labels:
        raise RequestError(f"anti_windup_gain: the controller has no state {INTEGRAL_STATE!r} "
                           "(anti-windup acts on integral action: design with integral = ...)")
    h = float(controller.dt)
    gain = positive_number("anti_windup_gain", anti_windup_gain, f"a tracking rate > 0 and <= 1/sample_time = {1 / h:.6g} [1/s]")
    if gain * h > 1 + 1e-12:
        raise RequestError(f"anti_windup_gain = {anti_windup_gain!r}: expected a tracking rate > 0 and "
                           f"<= 1/sample_time = {1 / h:.6g} [1/s]")
    i = labels.index(INTEGRAL_STATE)
    if integral_gain is None:
        if any(s.startswith(estimate_name("roll_off_")) for s in labels):
            raise RequestError("integral_gain: expected the regulator's torque per unit integral (-K[0, -1] of "
                               "Design.regulator) for a controller with a roll-off filter")
        k_i = float(C[0, i])
    else:
        k_i = float(finite_array("integral_gain", integral_gain, shape=()))
    if k_i == 0:
        raise RequestError("integral_gain = 0: expected the nonzero torque per unit integral state [N m / (rad s)]")
    a = np.zeros(C.shape[1])
    a[i] = gain * h / k_i
    return a


def balanced_realization(controller: control.StateSpace) -> control.StateSpace | None:
    """The controller in balanced coordinates, or None where it has none (not strictly stable, or not minimal).

    Square-root balancing (Laub, Heath, Paige & Ward 1987): the discrete Gramians ``W_c = A W_c Aᵀ + B Bᵀ``,
    ``W_o = Aᵀ W_o A + Cᵀ C``, their Cholesky factors ``L_c``, ``L_o``, the SVD ``L_oᵀ L_c = U Σ Vᵀ``, and
    ``T = L_c V Σ^{-1/2}``: both Gramians of ``(T⁻¹AT, T⁻¹B, CT, D)`` are ``Σ``, the Hankel singular values.

    Parameters
    ----------
    controller : control.StateSpace
        Discrete, at least one state.

    Returns
    -------
    control.StateSpace or None
        The same inputs, outputs and ``dt``; states ``balanced_1 …``.  None when the spectral radius of ``A``
        is not below 1 (an integrator: no Gramians) or a Gramian is not positive definite (a state the law
        cannot reach or see).
    """
    A, B, C, D = controller_matrices(controller)
    if A.shape[0] == 0 or np.max(np.abs(np.linalg.eigvals(A))) >= 1 - 1e-9:
        return None
    try:
        factors = [la.cholesky(_symmetric(la.solve_discrete_lyapunov(M, N @ N.T)), lower=True)
                   for M, N in ((A, B), (A.T, C.T))]
    except la.LinAlgError:
        return None
    Lc, Lo = factors
    U, hsv, Vt = la.svd(Lo.T @ Lc)
    if hsv.min() <= 1e-12 * hsv.max():
        return None
    T = Lc @ Vt.T / np.sqrt(hsv)
    T_inv = (U / np.sqrt(hsv)).T @ Lo.T
    return control.ss(T_inv @ A @ T, T_inv @ B, C @ T, D, controller.dt, inputs=list(controller.input_labels),
                      outputs=list(controller.output_labels), states=[f"balanced_{i}" for i in range(1, A.shape[0] + 1)],
                      name=controller.name)


def _symmetric(W: np.ndarray) -> np.ndarray:
    return (W + W.T) / 2
