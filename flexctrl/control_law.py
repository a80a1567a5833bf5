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
"""

from __future__ import annotations

import control
import numpy as np

from ._validate import expect_type, finite_array, positive_number
from .design import estimate_name
from .errors import RequestError

__all__ = ["INTEGRAL_STATE", "back_calculation", "controller_matrices", "saturated_step"]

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
