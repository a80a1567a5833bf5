"""Tracking a plan made on the nonlinear arm: the TV-LQG along a fast slew (issue 20, item 2).

A plan from :func:`flexctrl.nl_planner.plan_nonlinear` is rest-to-rest on its
planning model (rigid + k assumed modes with the exact kinematics).  On the real
arm a payload nobody weighed, the truncated modes and the encoder's noise push
it off; feedback along the move is what brings it home.  The arm spun up to
10 rad/s and bent to slopes of 0.3 rad is not the arm at rest, so the feedback
is designed on the planning model *linearised along the plan*, sample by
sample:

- the sampled dynamics ``x_{k+1} = F(x_k, u_k)`` (the planning model's
  ``ẋ = f(x, τ)`` integrated over one controller period by classical
  Runge–Kutta substeps under the held torque) along the motion ``x̄`` the
  planned torque (its mean over each period) drives from rest, and ``A_k``,
  ``B_k``: the zero-order hold of ``f``'s Jacobian (CasADi's automatic
  differentiation) at the period's midpoint, within 1.8e-5 of the period map's
  own Jacobians at a quarter of their cost;
- the hub encoder's reading ``ψ = φ + asin v'(0)`` (the shaft angle: not
  linear in the elastic coordinates) and its Jacobian ``C_k``, plus the
  root's quasi-static bend under the torque held over the last period, which
  the modes left out carry (the linear static correction: on the paper's arm
  3.2 mrad per N m against four modes, 34 mrad in the 3 rad slew — measured
  against the referee, where it leaves 1.7 mrad);
- the goal, ``φ = angle`` with the arm straight and at rest, held by zero
  torque; what the planning model's own motion misses of it (the plan's
  transcription error) is the defect of the last sample.

On that :class:`flexctrl.tvlqr.TrajectoryModel` the weights are the linear
design's (:func:`flexctrl.lqr_weights`: tip position, modal energy, torque),
carried from the modal coordinates of the planning mesh at rest to the
planning model's coordinates ``[φ, η]`` (the same subspace: exact), and the
noise model is the LQG's (a disturbance torque, the encoder's variance).
:func:`flexctrl.tvlqr.tracking_lqg` then gives the TV-LQR with the goal's DARE
as terminal cost and the time-varying Kalman filter; after the move the goal's
steady LQG holds it.

Two additions make it hold against what the plan did not know (measured on the
paper's arm, 3 rad in 1.2 s under 20 N m, a 0.1 kg payload and the encoder's
1e-4 rad noise on the 32-element referee, ``bench/bench_nl_tracking.py``):

- the payload as a state (``payload_std``): a tip mass acts like a torque
  proportional to the acceleration, and strongly (at a bent state spinning at
  2 rad/s under 5 N m, 0.1 kg at the tip takes the chord angle's acceleration
  from 104 to 40 rad/s²); the filter estimates it along the move, where the
  acceleration makes it observable.  Its effect is far from linear in the
  mass, so the model's column is a secant at the prior's standard deviation
  and the estimate is an effective one (0.38 kg for the true 0.1 kg with the
  secant at 0.2 kg; 0.24 kg with it at 0.1 kg);
- a roll-off on the feedback (``roll_off``), its states in the model, so the
  faster observer and tighter tip weight the payload needs do not drive the
  referee's undamped higher modes (without it the referee's Newton fails
  mid-move).

With :data:`TRACKING_DESIGN` the slew ends 0.3 mrad from the goal with 1.7 mm
RMS left at the tip (the open-loop plan: 2.39 rad, 898 mm).
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType

import casadi as ca
import numpy as np
import scipy.linalg as la

from ._validate import positive_number, whole_number
from .design import lqr_weights, roll_off_filter
from .errors import RequestError
from .modal import modal_analysis
from .nl_planner import NonlinearPlan, PlanningModel, dynamics_on_basis
from .plant import plant
from .tvlqr import TrackingLQG, TrajectoryModel, tracking_lqg

__all__ = ["ENCODER_NOISE_STD", "PAYLOAD_ERROR_KG", "TRACKING_DESIGN", "planning_weights", "sample_map",
           "shaft_reading", "trajectory_model", "tvlqg_controller"]

#: The tracking design of ``plan --model nonlinear``'s ``plan_tvlqg`` (keyword arguments of
#: :func:`tvlqg_controller`), chosen on issue 20's headline (the paper's arm, 3 rad in 1.2 s under 20 N m,
#: an unknown 0.1 kg, encoder noise 1e-4 rad; 32-element referee).  Measured there: -0.30 mrad, 1.67 mm
#: RMS (4 planning modes), -0.33 mrad, 1.37 mm (6); 0.52 mrad, 0.41 mm without the payload.  What did not:
#: the bundled LQG's weights (100, 10, 1; 1e-3) without the payload state, 197-350 mm; with it, 11-13 mm
#: (the goal's observer, 3 s⁻¹, too slow to damp the loaded arm); a faster observer or a tip weight of 1e5
#: without the roll-off, the referee's Newton failing mid-move (spillover into its undamped modes).
TRACKING_DESIGN = MappingProxyType({
    "weights": MappingProxyType({"tip_position": 1e5, "modal_energy": 300.0, "torque": 1.0}),
    "process_noise": 1e-2, "sensor_noise": 1e-6, "payload_std": 0.2,
    "roll_off": MappingProxyType({"frequency": 50.0, "order": 2})})
#: The payload the plan did not know [kg] and the encoder's noise [rad] of the ``plan_tvlqg`` replay (issue 20).
PAYLOAD_ERROR_KG, ENCODER_NOISE_STD = 0.1, 1e-4


def sample_map(pm: PlanningModel, sample_time: float, substeps: int = 2) -> ca.Function:
    """``(x, u) -> (F, ∂F/∂x, ∂F/∂u)``: one controller period of the planning model under a held torque.

    Parameters
    ----------
    pm : PlanningModel
    sample_time : float
        [s].
    substeps : int
        Classical Runge–Kutta steps per period (2 at 1 ms: the k = 4 model's top mode, ~400 rad/s, has
        ω h = 0.2, where RK4's error per step is ~(ω h)⁵/120 = 3e-6).

    Returns
    -------
    casadi.Function
    """
    h = positive_number("sample_time", sample_time, "a time > 0 [s]") / whole_number("substeps", substeps, 1, 1000)
    x, u = ca.SX.sym("x", pm.n_states), ca.SX.sym("u")
    z = x
    for _ in range(substeps):
        k1 = pm.dynamics(z, u)
        k2 = pm.dynamics(z + h / 2 * k1, u)
        k3 = pm.dynamics(z + h / 2 * k2, u)
        k4 = pm.dynamics(z + h * k3, u)
        z = z + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("nl_track_sample", [x, u], [z, ca.jacobian(z, x), ca.jacobian(z, u)])


def shaft_reading(pm: PlanningModel) -> ca.Function:
    """``x -> (ψ, ∂ψ/∂x)``: the hub encoder's shaft angle ``φ + asin v'(0)`` [rad] of the planning model."""
    names = pm.nl.fe.dof_names
    if pm.nl.fe.frame != "chord" or "theta_0" not in names:
        raise RequestError("nonlinear tracking: expected the chord frame's coordinates (theta_0 the hub slope)")
    row = pm.basis[names.index("theta_0") - 1]  # the elastic coordinates are q[1:]
    x = ca.SX.sym("x", pm.n_states)
    k = pm.n_modes
    psi = x[0] + ca.asin(ca.dot(ca.DM(row), x[1:k + 1]))
    return ca.Function("nl_track_shaft", [x], [psi, ca.jacobian(psi, x)])


def planning_weights(pm: PlanningModel, weights: Mapping[str, float]) -> tuple[np.ndarray, np.ndarray]:
    """:func:`flexctrl.lqr_weights` in the planning model's coordinates ``[φ, η, φ̇, η̇]``.

    At rest the planning subspace ``q = P ξ`` (``P = diag(1, Ψ)``) is the span of the rigid and the first k
    flexible modes of the planning mesh, so the modal coordinates are ``z = Φ⁺ P ξ`` exactly and
    ``Q_ξ = Tᵀ Q_z T`` with ``T = diag(Φ⁺ P, Φ⁺ P)``.

    Parameters
    ----------
    pm : PlanningModel
    weights : mapping
        Keyword arguments of :func:`flexctrl.lqr_weights` (``tip_position``, ``modal_energy``, ``torque`` …).

    Returns
    -------
    Q : ndarray, shape (n_states, n_states)
    R : ndarray, shape (1, 1)
    """
    fe, k = pm.nl.fe, pm.n_modes
    modes = modal_analysis(fe, method="dense")
    Q_z, R = lqr_weights(fe, k, modes=modes, **dict(weights))
    Phi = np.array(modes.shapes[:, :k + 1], dtype=float)
    Phi[:, 0] *= np.sqrt(fe.hub_axis_inertia)  # the plant's rigid state is the angle (flexctrl.plant.modal_io)
    P = np.zeros((fe.n_dof, k + 1))
    P[0, 0], P[1:, 1:] = 1.0, pm.basis
    T1 = np.linalg.lstsq(Phi, P, rcond=None)[0]
    T = np.kron(np.eye(2), T1)
    return T.T @ Q_z @ T, R


def _rollout(dynamics: ca.Function, n_x: int, sample_time: float, substeps: int) -> ca.Function:
    """``(x, u) -> x⁺``: classical Runge–Kutta over one period under a held torque (no Jacobians: cheap)."""
    h = sample_time / substeps
    x, u = ca.SX.sym("x", n_x), ca.SX.sym("u")
    z = x
    for _ in range(substeps):
        k1 = dynamics(z, u)
        k2 = dynamics(z + h / 2 * k1, u)
        k3 = dynamics(z + h / 2 * k2, u)
        k4 = dynamics(z + h * k3, u)
        z = z + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("nl_track_rollout", [x, u], [z])


def _held_jacobians(pm: PlanningModel, x_mid: np.ndarray, u: np.ndarray, sample_time: float):
    """``A_k, B_k`` of a period: the zero-order hold of ``ẋ = f(x, τ)`` linearised at the period's midpoint.

    ``expm([[J_x, J_u], [0, 0]] h)`` is exact for the linearisation there and second order in ``h`` along
    the moving state; against :func:`sample_map`'s Jacobians it differs by 1.8e-5 (relative, largest over
    the 3 rad / 1.2 s slew) for a quarter of the cost (one Jacobian of ``f`` instead of eight).
    """
    n_x, n_t = pm.n_states, u.shape[1]
    x, tau = ca.SX.sym("x", n_x), ca.SX.sym("u")
    f = pm.dynamics(x, tau)
    jac = ca.Function("nl_track_jac", [x, tau], [ca.jacobian(f, x), ca.jacobian(f, tau)]).map(n_t)
    J_x, J_u = (np.asarray(m) for m in jac(x_mid, u))
    block = np.zeros((n_t, n_x + 1, n_x + 1))
    block[:, :n_x, :n_x] = J_x.reshape(n_x, n_t, n_x).transpose(1, 0, 2) * sample_time
    block[:, :n_x, n_x] = J_u.T * sample_time
    held = la.expm(block)
    return held[:, :n_x, :n_x], held[:, :n_x, n_x:]


def _roll_off(roll_off: Mapping[str, float], sample_time: float):
    """:func:`flexctrl.design.roll_off_filter` of a spec-like ``{"frequency": rad/s, "order": n}`` (order 2 by default)."""
    if not isinstance(roll_off, Mapping) or "frequency" not in roll_off or set(roll_off) - {"frequency", "order"}:
        raise RequestError(f"roll_off = {roll_off!r}: expected a mapping with frequency [rad/s] and optionally order")
    return roll_off_filter(roll_off["frequency"], roll_off.get("order", 2), sample_time)


def trajectory_model(pm: PlanningModel, plan: NonlinearPlan, angle: float, sample_time: float = 1e-3,
                     substeps: int = 2, payload: float | None = None,
                     roll_off: Mapping[str, float] | None = None) -> TrajectoryModel:
    """The planning model linearised along a plan, per controller period (module docstring).

    Parameters
    ----------
    pm : PlanningModel
    plan : NonlinearPlan
    angle : float
        The goal [rad].
    sample_time : float
        Controller period [s]; the plan's duration is rounded to whole periods.
    substeps : int
        Runge–Kutta steps per period of the planned motion (:func:`sample_map`).
    payload : float, optional
        [kg]: append a state, the tip mass the plan did not know, constant; its column of ``A_k`` is the
        secant ``(F_m(x̄_k, ū_k) − F(x̄_k, ū_k)) / m`` of the period map with ``m`` more at the tip
        (:func:`flexctrl.nl_planner.dynamics_on_basis`).  At the goal (at rest, no torque) it does nothing.
    roll_off : mapping, optional
        ``{"frequency": rad/s, "order": n}`` (a spec's ``roll_off``): the feedback reaches the arm through
        :func:`flexctrl.design.roll_off_filter`, whose states follow the arm's (before the payload's); the
        model's input is then the command, the plan's torque passing the filter by.

    Returns
    -------
    TrajectoryModel
    """
    h = positive_number("sample_time", sample_time, "a time > 0 [s]")
    substeps = whole_number("substeps", substeps, 1, 1000)
    F = None if roll_off is None else _roll_off(roll_off, h)  # refused before the work
    n_t = max(1, round(plan.final_time_s / h))
    u = plan.profile().cell_means(np.arange(n_t + 1) * h)[None, :]
    n_x = pm.n_states
    step = _rollout(pm.dynamics, n_x, h, substeps)
    x = np.zeros((n_x, n_t + 1))
    x[:, 1:] = np.asarray(step.mapaccum(n_t)(np.zeros(n_x), u))  # the motion the held torques drive from rest
    A, B = _held_jacobians(pm, (x[:, :-1] + x[:, 1:]) / 2, u, h)
    c = np.zeros((n_x, n_t))
    goal = np.zeros(n_x)
    goal[0] = angle
    c[:, -1] = x[:, -1] - goal  # the planning model's own motion against the goal: the last sample's defect
    start = x[:, :-1]
    x[:, -1] = goal
    A_goal, B_goal = (m[0] for m in _held_jacobians(pm, goal[:, None], np.zeros((1, 1)), h))
    shaft = shaft_reading(pm).map(n_t + 1)
    y, C = (np.asarray(m) for m in shaft(x))
    C = C.reshape(n_t + 1, 1, n_x)
    # the encoder also sees the root bent at once by the torque through the modes left out (quasi-static)
    D = np.asarray(plant(pm.nl.fe, pm.n_modes, ["hub_angle"], static_correction=True).D, dtype=float)
    if F is not None:
        Af, Bf, Cf, Df = (np.asarray(a, dtype=float) for a in (F.A, F.B, F.C, F.D))
        n_f = Af.shape[0]
        A = np.block([[A, B @ Cf], [np.zeros((n_t, n_f, n_x)), np.broadcast_to(Af, (n_t, n_f, n_f))]])
        B = np.concatenate([B @ Df, np.broadcast_to(Bf, (n_t, n_f, 1))], axis=1)
        A_goal, B_goal = np.block([[A_goal, B_goal @ Cf], [np.zeros((n_f, n_x)), Af]]), np.vstack([B_goal @ Df, Bf])
        C = np.concatenate([C, np.zeros((n_t + 1, 1, n_f))], axis=2)
        x, c = np.vstack([x, np.zeros((n_f, n_t + 1))]), np.vstack([c, np.zeros((n_f, n_t))])
    if payload is not None:
        m = positive_number("payload", payload, "a mass > 0 [kg]")
        loaded = _rollout(dynamics_on_basis(pm, pm.nl.fe.arm.tip_mass + m), n_x, h, substeps).map(n_t)
        E = np.zeros((n_t, A.shape[1], 1))
        E[:, :n_x, 0] = ((np.asarray(loaded(start, u)) - np.asarray(step.map(n_t)(start, u))) / m).T
        n = A.shape[1]
        A = np.concatenate([np.concatenate([A, E], axis=2), np.zeros((n_t, 1, n + 1))], axis=1)
        A[:, n, n] = 1.0
        A_goal = la.block_diag(A_goal, 1.0)
        B, B_goal = (np.concatenate([b, np.zeros((*b.shape[:-2], 1, 1))], axis=-2) for b in (B, B_goal))
        C = np.concatenate([C, np.zeros((n_t + 1, 1, 1))], axis=2)
        x, c = np.vstack([x, np.zeros((1, n_t + 1))]), np.vstack([c, np.zeros((1, n_t))])
    return TrajectoryModel(A=A, B=B, C=C, x=x, u=u, y=y, c=c, A_goal=A_goal, B_goal=B_goal, u_goal=np.zeros(1), D=D)


def tvlqg_controller(plan: NonlinearPlan, angle: float, *, weights: Mapping[str, float], process_noise: float,
                     sensor_noise: float, torque_max: float, sample_time: float = 1e-3, substeps: int = 2,
                     payload_std: float | None = None,
                     roll_off: Mapping[str, float] | None = None) -> tuple[TrackingLQG, TrajectoryModel]:
    """The TV-LQG from the hub encoder that tracks a nonlinear plan, then holds its goal.

    Parameters
    ----------
    plan : NonlinearPlan
        From :func:`flexctrl.plan_move` with ``model="nonlinear"`` (it carries its planning model).
    angle : float
        The goal [rad].
    weights : mapping
        The linear design's weights (:func:`flexctrl.lqr_weights`; a spec's ``weights``).
    process_noise : float
        Variance of a disturbance torque per sample [(N m)²] (a spec's ``process_noise``).
    sensor_noise : float
        Variance of the encoder's reading [rad²] (a spec's ``sensor_noise``).
    torque_max : float
        Saturation [N m].
    sample_time : float
        [s].
    substeps : int
        Runge–Kutta steps per period.
    payload_std : float, optional
        Standard deviation [kg] of a tip mass the plan did not know: the filter estimates it along the move
        (a constant state, :func:`trajectory_model`'s ``payload``) and the TV-LQR answers it.  A payload
        acts like a torque proportional to the acceleration; a torque disturbance of the process noise's
        size cannot stand for it (measured, 0.1 kg on the 3 rad / 1.2 s slew: 197-350 mm left without
        it), and a process noise large enough to let the filter follow it spills over into the modes the
        model leaves out.
    roll_off : mapping, optional
        ``{"frequency": rad/s, "order": n}``: the feedback passes a Butterworth low-pass the model knows
        (:func:`trajectory_model`), so a faster filter does not drive the modes it leaves out.

    Returns
    -------
    controller : TrackingLQG
        A :class:`flexctrl.closed_loop.SampledController` reading ``hub_angle``.
    model : TrajectoryModel
    """
    if not isinstance(plan, NonlinearPlan) or plan.model is None:
        raise RequestError("plan: expected a plan made on the nonlinear arm (plan_move(..., model='nonlinear'))")
    pm = plan.model
    prior = None if payload_std is None else positive_number("payload_std", payload_std, "a mass > 0 [kg]")
    model = trajectory_model(pm, plan, angle, sample_time, substeps, payload=prior, roll_off=roll_off)
    Q_x, R = planning_weights(pm, weights)
    n_x, n = pm.n_states, model.x.shape[0]
    Q = np.zeros((n, n))
    Q[:n_x, :n_x] = Q_x  # the filter's states and the payload are not weighted
    goal = np.zeros((n_x, 1))
    goal[0] = angle
    b = np.zeros((n, 1))
    b[:n_x] = _held_jacobians(pm, goal, np.zeros((1, 1)), sample_time)[1][0]  # a torque on the arm itself
    W = positive_number("process_noise", process_noise, "a variance > 0 [(N m)^2]") * b @ b.T
    W[:n_x, :n_x] += 1e-12 * np.abs(W).max() * np.eye(n_x)  # every state a little uncertain: the DAREs well posed
    V = np.array([[positive_number("sensor_noise", sensor_noise, "a variance > 0 [rad^2]")]])
    output = None
    if roll_off is not None:
        C_f = np.zeros((1, n))
        F = _roll_off(roll_off, sample_time)
        C_f[0, n_x:n_x + F.nstates] = np.asarray(F.C, dtype=float)
        D_f = np.asarray(F.D, dtype=float)
        B_tau = np.zeros((model.u.shape[1] + 1, n, 1))  # a torque on the arm itself: B = B_arm D_f on its rows
        B_tau[:-1, :n_x] = model.B[:, :n_x] / D_f[0, 0]
        B_tau[-1, :n_x] = model.B_goal[:n_x] / D_f[0, 0]
        output = (C_f, D_f, B_tau)
    controller = tracking_lqg(model, Q, R, W, V, sample_time=sample_time, input_labels=["hub_angle"],
                              torque_max=torque_max, parameter_covariance=None if prior is None else [[prior ** 2]],
                              output=output)
    return controller, model
