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
  Runge–Kutta substeps under the held torque) and its Jacobians ``A_k``,
  ``B_k`` along the motion ``x̄`` the planned torque (its mean over each period)
  drives from rest, by CasADi's automatic differentiation;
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
"""

from __future__ import annotations

from collections.abc import Mapping

import casadi as ca
import numpy as np

from ._validate import positive_number, whole_number
from .design import lqr_weights
from .errors import RequestError
from .modal import modal_analysis
from .nl_planner import NonlinearPlan, PlanningModel
from .plant import plant
from .tvlqr import TrackingLQG, TrajectoryModel, tracking_lqg

__all__ = ["planning_weights", "sample_map", "shaft_reading", "trajectory_model", "tvlqg_controller"]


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


def trajectory_model(pm: PlanningModel, plan: NonlinearPlan, angle: float, sample_time: float = 1e-3,
                     substeps: int = 2) -> TrajectoryModel:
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
        Runge–Kutta steps per period (:func:`sample_map`).

    Returns
    -------
    TrajectoryModel
    """
    step, shaft = sample_map(pm, sample_time, substeps), shaft_reading(pm)
    n_t = max(1, round(plan.final_time_s / sample_time))
    u = plan.profile().cell_means(np.arange(n_t + 1) * sample_time)[None, :]
    n_x = pm.n_states
    x = np.zeros((n_x, n_t + 1))
    A, B = np.empty((n_t, n_x, n_x)), np.empty((n_t, n_x, 1))
    for k in range(n_t):  # the motion the held torques drive from rest, and its Jacobians
        nxt, A_k, B_k = step(x[:, k], u[0, k])
        x[:, k + 1], A[k], B[k] = np.asarray(nxt).ravel(), np.asarray(A_k), np.asarray(B_k)
    c = np.zeros((n_x, n_t))
    goal = np.zeros(n_x)
    goal[0] = angle
    c[:, -1] = x[:, -1] - goal  # the planning model's own motion against the goal: the last sample's defect
    x[:, -1] = goal
    _, A_goal, B_goal = step(goal, 0.0)
    y, C = np.empty((1, n_t + 1)), np.empty((n_t + 1, 1, n_x))
    for k in range(n_t + 1):
        psi, C_k = shaft(x[:, k])
        y[0, k], C[k] = float(psi), np.asarray(C_k)
    # the encoder also sees the root bent at once by the torque through the modes left out (quasi-static)
    D = np.asarray(plant(pm.nl.fe, pm.n_modes, ["hub_angle"], static_correction=True).D, dtype=float)
    return TrajectoryModel(A=A, B=B, C=C, x=x, u=u, y=y, c=c, A_goal=np.asarray(A_goal), B_goal=np.asarray(B_goal),
                           u_goal=np.zeros(1), D=D)


def tvlqg_controller(plan: NonlinearPlan, angle: float, *, weights: Mapping[str, float], process_noise: float,
                     sensor_noise: float, torque_max: float, sample_time: float = 1e-3,
                     substeps: int = 2) -> tuple[TrackingLQG, TrajectoryModel]:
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

    Returns
    -------
    controller : TrackingLQG
        A :class:`flexctrl.closed_loop.SampledController` reading ``hub_angle``.
    model : TrajectoryModel
    """
    if not isinstance(plan, NonlinearPlan) or plan.model is None:
        raise RequestError("plan: expected a plan made on the nonlinear arm (plan_move(..., model='nonlinear'))")
    pm = plan.model
    model = trajectory_model(pm, plan, angle, sample_time, substeps)
    Q, R = planning_weights(pm, weights)
    W = positive_number("process_noise", process_noise, "a variance > 0 [(N m)^2]") * model.B_goal @ model.B_goal.T
    W += 1e-12 * np.abs(W).max() * np.eye(W.shape[0])  # every state a little uncertain: the DAREs well posed
    V = np.array([[positive_number("sensor_noise", sensor_noise, "a variance > 0 [rad^2]")]])
    controller = tracking_lqg(model, Q, R, W, V, sample_time=sample_time, input_labels=["hub_angle"],
                              torque_max=torque_max)
    return controller, model
