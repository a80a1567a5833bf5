"""Tracking a planned fast move: time-varying LQR and Kalman filtering along the plan.

A fast slew leaves the linearisation at rest behind: the centrifugal
stiffening and the foreshortening of a spinning arm change its modes along
the move.  Linearised along the planned trajectory ``(x̄_k, ū_k)`` instead, the
arm is a linear *time-varying* system in the deviations from the plan,

    δx_{k+1} = A_k δx_k + B_k δu_k + c_k,        y_k = ȳ_k + C_k δx_k + D u_{k−1} + v_k,

with ``c_k = f(x̄_k, ū_k) − x̄_{k+1}`` the plan's defect on the model it is
tracked on (zero for a plan that is exact on it), ``ȳ_k = h(x̄_k)`` the
readings of the planned states (the hub angle ``φ + asin v'(0)`` is not
linear in the elastic coordinates) and ``D u_{k−1}`` what the torque held
over the last period adds to them through the modes the model leaves out.  This module holds the two
backward/forward recursions a tracking LQG needs, as Drake's finite-horizon
LQR writes them (affine term included), and the controller that runs them:

- :func:`finite_horizon_lqr`: the discrete Riccati recursion backwards from a
  terminal cost ``P_N`` — the DARE at the goal, so that at the end of the plan
  the gain *is* the regulator's and the hand-over is seamless — giving the
  gains ``K_k`` and the feedforward ``k_k`` of ``δu_k = −K_k δx_k − k_k``;
- :func:`tv_kalman`: the Kalman filter's covariance recursion forwards
  (predictor form, as :func:`flexctrl.design.kalman`), giving the gains ``L_k``
  of ``x̂_{k+1} = x̄_{k+1} + A_k (x̂_k − x̄_k) + B_k (u_k − ū_k) + c_k + L_k (y_k − ŷ_k)``;
- :class:`TrackingLQG` (made by :func:`tracking_lqg` from a
  :class:`TrajectoryModel`): both, stepped sample by sample with the torque
  saturated and the filter fed the torque applied, then the steady regulator
  and filter of the goal from the last sample on.  It is a
  :class:`flexctrl.closed_loop.SampledController`, so the loop runs it on the
  full FE model or on the nonlinear referee like any design.

The recursions depend on the model only, not on the data: they run once, off
line, and a sample costs two small matrix–vector products.

Matrix sequences are stacked on the *first* axis, ``(n_t, n, n)`` (numpy's
matrix products broadcast over it); signals keep time on the last axis,
``(n, n_t)``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg as la

from ._validate import positive_number
from .errors import RequestError

__all__ = ["KalmanSequence", "LQRSequence", "TrackingLQG", "TrajectoryModel", "finite_horizon_lqr", "tracking_lqg",
           "tv_kalman"]


def _sequence(name: str, value, n_t: int | None, shape: tuple[int, ...]) -> np.ndarray:
    """A stack of ``n_t`` matrices of ``shape``, or one matrix repeated; finite, float."""
    a = np.asarray(value, dtype=float)
    if a.ndim == len(shape):
        if n_t is None:
            raise RequestError(f"{name}: a single matrix needs the horizon from another argument")
        a = np.broadcast_to(a, (n_t, *shape))
    if a.shape[1:] != shape or (n_t is not None and a.shape[0] != n_t):
        want = f"({n_t if n_t is not None else 'n_t'}, {', '.join(map(str, shape))})"
        raise RequestError(f"{name}: shape {a.shape}: expected {want} or {shape}")
    if not np.all(np.isfinite(a)):
        raise RequestError(f"{name}: expected finite values")
    return a


def _symmetric_psd(name: str, value, n: int, *, definite: bool) -> np.ndarray:
    a = np.asarray(value, dtype=float)
    if a.shape != (n, n) or not np.all(np.isfinite(a)):
        raise RequestError(f"{name}: expected a finite ({n}, {n}) matrix, got shape {a.shape}")
    a = (a + a.T) / 2
    smallest = la.eigvalsh(a)[0]
    floor = n * np.finfo(float).eps * max(1.0, np.abs(a).max())
    if smallest < (floor if definite else -floor):
        raise RequestError(f"{name}: smallest eigenvalue {smallest:.3g}: expected a symmetric positive "
                           f"{'definite' if definite else 'semidefinite'} matrix")
    return a


@dataclass(frozen=True)
class LQRSequence:
    """The finite-horizon LQR along a trajectory: ``δu_k = −K[k] δx_k − k[k]``.

    Attributes
    ----------
    K : ndarray, shape (n_t, n_u, n_x)
        Feedback gains per sample.
    k : ndarray, shape (n_u, n_t)
        Feedforward (the affine term's answer; zero for an exact plan).
    P : ndarray, shape (n_t + 1, n_x, n_x)
        Cost-to-go Hessians, ``P[n_t]`` the terminal one.
    s : ndarray, shape (n_x, n_t + 1)
        Cost-to-go linear terms (``V_k(δx) = δxᵀ P_k δx + 2 s_kᵀ δx + const``).
    """

    K: np.ndarray
    k: np.ndarray
    P: np.ndarray
    s: np.ndarray


def finite_horizon_lqr(A, B, Q, R, P_final, c=None) -> LQRSequence:
    """The discrete Riccati recursion backwards along a trajectory, with an affine term.

    Minimises ``Σ_k (δx_kᵀ Q δx_k + δu_kᵀ R δu_k) + δx_Nᵀ P_final δx_N`` subject to
    ``δx_{k+1} = A_k δx_k + B_k δu_k + c_k`` (Drake's ``FiniteHorizonLinearQuadraticRegulator``
    in discrete time).

    Parameters
    ----------
    A : array_like, shape (n_t, n_x, n_x) or (n_x, n_x)
        State matrices along the trajectory (one matrix: the same at every sample).
    B : array_like, shape (n_t, n_x, n_u) or (n_x, n_u)
        Input matrices [state unit / N m].
    Q : array_like, shape (n_x, n_x)
        State weight, symmetric positive semidefinite.
    R : array_like, shape (n_u, n_u)
        Input weight [1/(N m)²], symmetric positive definite.
    P_final : array_like, shape (n_x, n_x)
        Terminal cost, symmetric positive semidefinite (the DARE of the goal hands over to its regulator).
    c : array_like, shape (n_x, n_t), optional
        The plan's defect on the model, ``f(x̄_k, ū_k) − x̄_{k+1}`` (default zero).

    Returns
    -------
    LQRSequence
    """
    A, B = np.asarray(A, dtype=float), np.asarray(B, dtype=float)
    stacked = [m.shape[0] for m in (A, B) if m.ndim == 3]
    if not stacked or B.ndim < 2:
        raise RequestError(f"A, B: shapes {A.shape}, {B.shape}: expected a sequence of matrices (n_t, n_x, n_x) "
                           "or (n_t, n_x, n_u) for at least one of them")
    n_t, n_x, n_u = stacked[0], A.shape[-1], B.shape[-1]
    A = _sequence("A", A, n_t, (n_x, n_x))
    B = _sequence("B", B, n_t, (n_x, n_u))
    Q = _symmetric_psd("Q", Q, n_x, definite=False)
    R = _symmetric_psd("R", R, n_u, definite=True)
    P = _symmetric_psd("P_final", P_final, n_x, definite=False)
    c = np.zeros((n_x, n_t)) if c is None else np.asarray(c, dtype=float)
    if c.shape != (n_x, n_t) or not np.all(np.isfinite(c)):
        raise RequestError(f"c: shape {c.shape}: expected finite values of shape ({n_x}, {n_t})")
    Ks, ks = np.empty((n_t, n_u, n_x)), np.empty((n_u, n_t))
    Ps, ss = np.empty((n_t + 1, n_x, n_x)), np.empty((n_x, n_t + 1))
    s = np.zeros(n_x)
    Ps[n_t], ss[:, n_t] = P, s
    for i in range(n_t - 1, -1, -1):
        Ai, Bi = A[i], B[i]
        g = s + P @ c[:, i]  # the next cost-to-go's gradient at the defect
        PB = P @ Bi
        lu = la.cho_factor(R + Bi.T @ PB)
        K = la.cho_solve(lu, PB.T @ Ai)
        k = la.cho_solve(lu, Bi.T @ g)
        closed = Ai - Bi @ K
        # Joseph-like symmetric form: P = Q + Kᵀ R K + (A − B K)ᵀ P (A − B K), exact for any K and PSD in
        # floating point, where the textbook difference form loses symmetry over thousands of samples
        P = Q + K.T @ R @ K + closed.T @ P @ closed
        P = (P + P.T) / 2
        s = closed.T @ g  # the terms in k cancel at the optimum: Kᵀ R k = (A − B K)ᵀ P B k
        Ks[i], ks[:, i], Ps[i], ss[:, i] = K, k, P, s
    return LQRSequence(K=Ks, k=ks, P=Ps, s=ss)


@dataclass(frozen=True)
class KalmanSequence:
    """The time-varying Kalman filter (predictor form) along a trajectory.

    Attributes
    ----------
    L : ndarray, shape (n_t, n_x, n_y)
        Filter gains: ``x̂_{k+1} = … + L[k] (y_k − ŷ_k)``.
    P : ndarray, shape (n_t + 1, n_x, n_x)
        Covariances of the predicted state ``x̂_k`` (``P[0]`` the initial one).
    """

    L: np.ndarray
    P: np.ndarray


def tv_kalman(A, C, W, V, P0) -> KalmanSequence:
    """The Kalman filter's covariance recursion forwards along a trajectory (predictor form).

    For ``x_{k+1} = A_k x_k + B_k u_k + w_k``, ``y_k = C_k x_k + v_k`` with ``w ~ N(0, W)``,
    ``v ~ N(0, V)``: ``L_k = A_k P_k C_kᵀ (C_k P_k C_kᵀ + V)⁻¹`` and
    ``P_{k+1} = A_k P_k A_kᵀ + W − L_k (C_k P_k C_kᵀ + V) L_kᵀ`` (as :func:`flexctrl.design.kalman` in
    the steady state).

    Parameters
    ----------
    A : array_like, shape (n_t, n_x, n_x)
        State matrices along the trajectory.
    C : array_like, shape (n_t, n_y, n_x) or (n_y, n_x)
        Sensor rows along the trajectory (one matrix: the same at every sample).
    W : array_like, shape (n_x, n_x)
        Process-noise covariance per sample, symmetric positive semidefinite.
    V : array_like, shape (n_y, n_y)
        Sensor-noise covariance [sensor unit²], symmetric positive definite.
    P0 : array_like, shape (n_x, n_x)
        Covariance of the initial estimate.

    Returns
    -------
    KalmanSequence
    """
    A = np.asarray(A, dtype=float)
    if A.ndim != 3:
        raise RequestError(f"A: shape {A.shape}: expected a sequence of matrices (n_t, n_x, n_x)")
    n_t, n_x = A.shape[0], A.shape[-1]
    A = _sequence("A", A, n_t, (n_x, n_x))
    C = np.atleast_2d(np.asarray(C, dtype=float))
    n_y = C.shape[-2]
    C = _sequence("C", C, n_t, (n_y, n_x))
    W = _symmetric_psd("W", W, n_x, definite=False)
    V = _symmetric_psd("V", V, n_y, definite=True)
    P = _symmetric_psd("P0", P0, n_x, definite=False)
    Ls, Ps = np.empty((n_t, n_x, n_y)), np.empty((n_t + 1, n_x, n_x))
    Ps[0] = P
    for i in range(n_t):
        Ci = C[i]
        S = Ci @ P @ Ci.T + V
        L = la.solve(S, Ci @ P @ A[i].T, assume_a="pos").T
        closed = A[i] - L @ Ci
        P = closed @ P @ closed.T + W + L @ V @ L.T  # Joseph form: symmetric, PSD in floating point
        P = (P + P.T) / 2
        Ls[i], Ps[i + 1] = L, P
    return KalmanSequence(L=Ls, P=Ps)


@dataclass(frozen=True)
class TrajectoryModel:
    """A planned move and the model linearised along it, sampled at the controller's period.

    Attributes
    ----------
    A : ndarray, shape (n_t, n_x, n_x)
        ``∂f/∂x`` of the sampled dynamics ``x_{k+1} = f(x_k, u_k)`` at ``(x̄_k, ū_k)``.
    B : ndarray, shape (n_t, n_x, n_u)
        ``∂f/∂u`` there [state unit / N m].
    C : ndarray, shape (n_t + 1, n_y, n_x)
        ``∂h/∂x`` of the readings ``y = h(x)`` at ``x̄_k`` (the last at the goal).
    x : ndarray, shape (n_x, n_t + 1)
        Planned states, ``x[:, n_t]`` the goal (an equilibrium under ``u_goal``).
    u : ndarray, shape (n_u, n_t)
        Planned torques [N m].
    y : ndarray, shape (n_y, n_t + 1)
        The readings of the planned states, ``h(x̄_k)`` (a reading is ``h(x_k) + D u_{k−1}``).
    c : ndarray, shape (n_x, n_t)
        The plan's defect on the model, ``f(x̄_k, ū_k) − x̄_{k+1}``.
    A_goal, B_goal : ndarray, shape (n_x, n_x), (n_x, n_u)
        The sampled model linearised at the goal (the regulator's plant).
    u_goal : ndarray, shape (n_u,)
        The torque that holds the goal [N m] (zero at rest).
    D : ndarray, shape (n_y, n_u)
        What the torque held over the last period adds to the readings: the quasi-static response of the
        modes the model leaves out (:func:`flexctrl.plant`'s static correction; zero by default).  A torque
        at the hub bends the root at once, and the encoder sees it (on the paper's arm, 3.2 mrad per N m
        with four modes kept).
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    x: np.ndarray
    u: np.ndarray
    y: np.ndarray
    c: np.ndarray
    A_goal: np.ndarray
    B_goal: np.ndarray
    u_goal: np.ndarray
    D: np.ndarray | None = None

    def __post_init__(self) -> None:
        n_t, n_x, n_u = self.B.shape
        n_y = self.C.shape[1]
        if self.D is None:
            object.__setattr__(self, "D", np.zeros((n_y, n_u)))
        want = {"A": (n_t, n_x, n_x), "B": (n_t, n_x, n_u), "C": (n_t + 1, n_y, n_x), "x": (n_x, n_t + 1),
                "u": (n_u, n_t), "y": (n_y, n_t + 1), "c": (n_x, n_t), "A_goal": (n_x, n_x), "B_goal": (n_x, n_u),
                "u_goal": (n_u,), "D": (n_y, n_u)}
        for name, shape in want.items():
            value = getattr(self, name)
            if value.shape != shape or not np.all(np.isfinite(value)):
                raise RequestError(f"TrajectoryModel.{name}: shape {value.shape}: expected finite values of "
                                   f"shape {shape}")

    @classmethod
    def linear(cls, A, B, C, u) -> "TrajectoryModel":
        """A plan run open loop on a discrete LTI model from rest: the states it implies, no defect.

        Parameters
        ----------
        A, B, C : array_like, shape (n_x, n_x), (n_x, n_u), (n_y, n_x)
            Discrete model (e.g. ``flexctrl.plant(fe, n_modes, sensors, dt=…)``).
        u : array_like, shape (n_u, n_t)
            Torque per sample [N m]; the move ends at rest with zero torque.
        """
        A, B, C, u = (np.atleast_2d(np.asarray(m, dtype=float)) for m in (A, B, C, u))
        n_t = u.shape[1]
        x = np.zeros((A.shape[0], n_t + 1))
        for k in range(n_t):
            x[:, k + 1] = A @ x[:, k] + B @ u[:, k]
        return cls(A=np.broadcast_to(A, (n_t, *A.shape)).copy(), B=np.broadcast_to(B, (n_t, *B.shape)).copy(),
                   C=np.broadcast_to(C, (n_t + 1, *C.shape)).copy(), x=x, u=u, y=C @ x, c=np.zeros((A.shape[0], n_t)),
                   A_goal=A, B_goal=B, u_goal=np.zeros(B.shape[1]))


class TrackingLQG:
    """Time-varying LQG tracking of a planned move, then the goal's steady LQG (state: estimate, sample).

    At sample ``k < n_t`` it commands ``u_k = ū_k − K_k (x̂_k − x̄_k) − k_k``, saturated; from ``n_t`` on
    the regulator of the goal, ``u = ū_goal − K_goal (x̂ − x̄_goal)``.  The estimate is propagated along
    the plan with the torque applied (saturated), so a saturation does not fool the filter.  Made by
    :func:`tracking_lqg`.

    Parameters
    ----------
    model : TrajectoryModel
    lqr : LQRSequence
        Along the plan (:func:`finite_horizon_lqr`).
    kalman : KalmanSequence
        Along the plan (:func:`tv_kalman`).
    K_goal : ndarray, shape (n_u, n_x)
        The goal's steady regulator gain.
    L_goal : ndarray, shape (n_x, n_y)
        The goal's steady filter gain (predictor form).
    sample_time : float
        [s].
    input_labels : sequence of str
        The sensors, in the order of ``C``'s rows.
    torque_max : float, optional
        Saturation [N m].
    x0 : ndarray, shape (n_x,), optional
        Initial estimate (default the plan's start).
    output : tuple of ndarray, shapes (n_u, n_x), (n_u, n_u), (n_t + 1, n_x, n_u), optional
        ``(C_f, D_f, B_τ)``: the feedback reaches the arm through a filter whose states are among the model's
        (a roll-off, :func:`flexctrl.design.roll_off_filter`): the torque applied is
        ``ū + C_f δx̂ + D_f (u − ū)``, ``u`` the command the model's ``B`` takes (default: ``u`` itself).
        Saturation clips the applied torque, and the estimate takes what was clipped off through ``B_τ[k]``
        (a torque's own column: the arm's rows, not the filter's, whose states see the command).
    """

    def __init__(self, model: TrajectoryModel, lqr: LQRSequence, kalman: KalmanSequence, K_goal, L_goal,
                 sample_time: float, input_labels: Sequence[str], torque_max: float | None = None,
                 x0=None, output=None) -> None:
        n_t = model.u.shape[1]
        if not lqr.K.shape[0] == kalman.L.shape[0] == n_t:
            raise RequestError(f"TrackingLQG: the LQR ({lqr.K.shape[0]} samples), Kalman ({kalman.L.shape[0]}) and "
                               f"plan ({n_t}) sequences must cover the same samples")
        self.model, self.lqr, self.kalman, self.n_t = model, lqr, kalman, n_t
        self.K_goal, self.L_goal = np.asarray(K_goal, dtype=float), np.asarray(L_goal, dtype=float)
        self.dt = positive_number("sample_time", sample_time, "a sample time > 0 [s]")
        self.input_labels = tuple(input_labels)
        if len(self.input_labels) != model.C.shape[1]:
            raise RequestError(f"input_labels: {len(self.input_labels)} names for {model.C.shape[1]} sensor rows")
        self.torque_max = None if torque_max is None else positive_number("torque_max", torque_max)
        self.x0 = model.x[:, 0].copy() if x0 is None else np.asarray(x0, dtype=float)
        n_u, n_x = model.u.shape[0], model.x.shape[0]
        zero = (np.zeros((n_u, n_x)), np.eye(n_u), np.zeros((n_t + 1, n_x, n_u)))
        C_f, D_f, B_tau = zero if output is None else (np.asarray(o, dtype=float) for o in output)
        if C_f.shape != (n_u, n_x) or D_f.shape != (n_u, n_u) or B_tau.shape != (n_t + 1, n_x, n_u):
            raise RequestError(f"output: shapes {C_f.shape}, {D_f.shape}, {B_tau.shape}: expected ({n_u}, {n_x}), "
                               f"({n_u}, {n_u}) and ({n_t + 1}, {n_x}, {n_u})")
        self.C_f, self.D_f, self.B_tau, self.filtered = C_f, D_f, B_tau, output is not None
        self.reset()

    def reset(self) -> None:
        self.x_hat, self.sample = self.x0.copy(), 0
        self.u_last = np.zeros(self.model.u.shape[0])  # at rest before the move

    def _saturate(self, u: np.ndarray) -> np.ndarray:
        return u if self.torque_max is None else np.clip(u, -self.torque_max, self.torque_max)

    def step(self, readings: np.ndarray, target: float = 0.0) -> float:
        """One sample: the sensors' readings (n_y,) → the torque to apply [N m] (the plan sets the target)."""
        m, k = self.model, min(self.sample, self.n_t)
        dx = self.x_hat - m.x[:, k]
        innovation = np.asarray(readings, dtype=float) - m.y[:, k] - m.C[k] @ dx - m.D @ self.u_last
        u_bar = m.u[:, k] if k < self.n_t else m.u_goal
        command = u_bar - (self.lqr.K[k] @ dx + self.lqr.k[:, k] if k < self.n_t else self.K_goal @ dx)
        clipped = np.zeros(self.model.x.shape[0])
        if self.filtered:
            wanted = u_bar + self.C_f @ dx + self.D_f @ (command - u_bar)
            u = self._saturate(wanted)
            clipped = self.B_tau[k] @ (u - wanted)
        else:  # the model's input is the applied torque: the filter is fed it saturated
            command = u = self._saturate(command)
        if k < self.n_t:
            self.x_hat = (m.x[:, k + 1] + m.A[k] @ dx + m.B[k] @ (command - u_bar) + m.c[:, k]
                          + self.kalman.L[k] @ innovation + clipped)
        else:
            self.x_hat = (m.x[:, k] + m.A_goal @ dx + m.B_goal @ (command - u_bar) + self.L_goal @ innovation
                          + clipped)
        self.sample += 1
        self.u_last = u
        return float(u[0])


def tracking_lqg(model: TrajectoryModel, Q, R, W, V, *, sample_time: float, input_labels: Sequence[str],
                 torque_max: float | None = None, P0=None, parameter_covariance=None, output=None) -> TrackingLQG:
    """The TV-LQG that tracks a plan and hands over to the goal's steady LQG.

    The regulator's terminal cost is the DARE of the goal (so the last gains are the goal regulator's),
    the filter starts from the steady covariance at the start (the arm at rest before the move) unless
    ``P0`` is given.

    Parameters
    ----------
    model : TrajectoryModel
    Q, R : array_like, shape (n_x, n_x), (n_u, n_u)
        LQR weights (as :func:`flexctrl.lqr_weights` gives them).
    W, V : array_like, shape (n_x, n_x), (n_y, n_y)
        Process- and sensor-noise covariances per sample.
    sample_time : float
        [s].
    input_labels : sequence of str
        The sensors, in the order of the rows of ``model.C``.
    torque_max : float, optional
        Saturation [N m].
    P0 : array_like, shape (n_x, n_x), optional
        Covariance of the initial estimate.
    parameter_covariance : array_like, shape (n_p, n_p), optional
        The last ``n_p`` states are constant parameters the plan did not know (a payload's mass), estimated
        by the filter from this prior: they act along the plan (``A[k]``'s last columns) but neither at the
        goal nor through ``B``, so they are not weighted (``Q``'s block zero), the goal's DAREs are solved
        on the other states and its gains see no parameter; the parameters' rows of ``W`` make them a
        random walk (zero: constant).
    output : tuple of ndarray, optional
        The feedback's filter (:class:`TrackingLQG`'s ``output``).

    Returns
    -------
    TrackingLQG
    """
    n_t, n_x = model.u.shape[1], model.x.shape[0]
    if parameter_covariance is not None:
        return _tracking_with_parameters(model, Q, R, W, V, parameter_covariance, sample_time=sample_time,
                                         input_labels=input_labels, torque_max=torque_max, P0=P0, output=output)
    Q = _symmetric_psd("Q", Q, n_x, definite=False)
    R = _symmetric_psd("R", R, model.u.shape[0], definite=True)
    W = _symmetric_psd("W", W, n_x, definite=False)
    V = _symmetric_psd("V", V, model.C.shape[1], definite=True)
    S = la.solve_discrete_are(model.A_goal, model.B_goal, Q, R)
    K_goal = la.solve(R + model.B_goal.T @ S @ model.B_goal, model.B_goal.T @ S @ model.A_goal, assume_a="pos")
    C_goal = model.C[n_t]
    Pe = la.solve_discrete_are(model.A_goal.T, C_goal.T, W, V)
    L_goal = model.A_goal @ Pe @ C_goal.T @ la.inv(C_goal @ Pe @ C_goal.T + V)
    if P0 is None:
        P0 = la.solve_discrete_are(model.A[0].T, model.C[0].T, W, V)
    lqr_seq = finite_horizon_lqr(model.A, model.B, Q, R, S, c=model.c)
    kalman_seq = tv_kalman(model.A, model.C[:n_t], W, V, P0)
    return TrackingLQG(model, lqr_seq, kalman_seq, K_goal, L_goal, sample_time, input_labels, torque_max=torque_max,
                       output=output)


def _tracking_with_parameters(model: TrajectoryModel, Q, R, W, V, parameter_covariance, *, sample_time: float,
                              input_labels: Sequence[str], torque_max: float | None, P0, output) -> TrackingLQG:
    """:func:`tracking_lqg` with the last ``n_p`` states constant parameters (its ``parameter_covariance``)."""
    n_t, n_x = model.u.shape[1], model.x.shape[0]
    n_p = np.atleast_2d(np.asarray(parameter_covariance, dtype=float)).shape[0]
    if not 0 < n_p < n_x:
        raise RequestError(f"parameter_covariance: {n_p} parameters of {n_x} states: expected 1 to {n_x - 1}")
    prior = _symmetric_psd("parameter_covariance", np.atleast_2d(parameter_covariance), n_p, definite=True)
    Q = _symmetric_psd("Q", Q, n_x, definite=False)
    n = n_x - n_p
    goal_acts = np.abs(model.A_goal[:n, n:]).max() + np.abs(model.B_goal[n:]).max() + np.abs(model.B[:, n:]).max()
    if np.abs(Q[n:]).max() > 0 or goal_acts > 0 or np.abs(model.A_goal[n:, n:] - np.eye(n_p)).max() > 0:
        raise RequestError("parameter_covariance: the last states must be constant, unweighted and idle at the goal "
                           "(Q's, B's and A_goal's parameter entries zero, A_goal's parameter block the identity)")
    base = TrajectoryModel(A=model.A[:, :n, :n], B=model.B[:, :n], C=model.C[:, :, :n], x=model.x[:n], u=model.u,
                           y=model.y, c=model.c[:n], A_goal=model.A_goal[:n, :n], B_goal=model.B_goal[:n],
                           u_goal=model.u_goal, D=model.D)
    W = _symmetric_psd("W", W, n_x, definite=False)
    goal = tracking_lqg(base, Q[:n, :n], R, W[:n, :n], V, sample_time=sample_time, input_labels=input_labels,
                        P0=None if P0 is None else np.asarray(P0, dtype=float)[:n, :n])
    S = la.block_diag(goal.lqr.P[n_t], np.zeros((n_p, n_p)))  # the goal's DARE: the parameters are idle there
    P0 = la.block_diag(goal.kalman.P[0], prior) if P0 is None else P0
    lqr_seq = finite_horizon_lqr(model.A, model.B, Q, R, S, c=model.c)
    kalman_seq = tv_kalman(model.A, model.C[:n_t], W, V, P0)
    K_goal = np.hstack([goal.K_goal, np.zeros((goal.K_goal.shape[0], n_p))])
    L_goal = np.vstack([goal.L_goal, np.zeros((n_p, goal.L_goal.shape[1]))])
    return TrackingLQG(model, lqr_seq, kalman_seq, K_goal, L_goal, sample_time, input_labels, torque_max=torque_max,
                       output=output)
