"""Geometrically nonlinear referee: the same arm at fast, large motion.

Formulation (floating frame with foreshortening)
------------------------------------------------
The arm's frame turns by the angle ``φ`` (exact: no small angle anywhere in
the rigid rotation).  In the frame, a beam point at ``x`` sits at
``(x + u(x), v(x))`` with the elastic deflection ``v = N e`` on the same
Hermite mesh, frames and coordinates ``q = [φ, e]`` as :mod:`flexctrl.fe`, and
the inextensible foreshortening ``u(x) = -½ ∫₀ˣ v'² ds``.  The kinetic energy
``½ ∫ ρA |ṙ|² dx`` (plus hub inertia on the shaft angle ``φ + v'(0)``, tip
mass at ``(L + u(L), v(L))`` and tip inertia on ``φ + v'(L)``) is kept to
second order in the elastic coordinates:

    T = ½ q̇ᵀ M q̇ + ½ φ̇² eᵀ D e,    D = M_v − K_G,    V = ½ eᵀ K e,

where ``M, K`` (and ``B``, ``C``) are exactly the linear FE model's, ``M_v`` is
the translational mass of the deflection (``∫ ρA v²`` + tip mass; the
in-plane centrifugal softening) and ``K_G = ∫ P(x) N'ᵀ N' dx`` is the
geometric stiffness of the centrifugal axial force per unit rate²,
``P(x) = ∫ₓᴸ ρA s ds + m_tip L`` (the foreshortening term ``2 x u``; this is
what removes the Kane–Ryan–Banerjee (1987) spurious softening of linear
floating-frame models).  Lagrange's equations:

    d/dt[(I_O + eᵀDe) φ̇ + M_cᵀ ė] = τ            (φ is cyclic: momentum form)
    M_c φ̈ + M_ee ë + C q̇ + K e − φ̇² D e = B_e τ

with the hub torque's work on the shaft angle (``B`` as in the linear model:
in the chord frame it enters the φ and θ₀ equations).  The deflection-
dependent hub inertia ``eᵀDe`` and its Coriolis term ``2 φ̇ eᵀDė`` are in the
φ equation; centrifugal stiffening and softening in the elastic ones.  At rest
(``φ̇ = 0``) the equations are today's linear FE model exactly.

Neglected: terms of third and higher order in the deflection (the Coriolis
forces ``2 φ̇ u̇`` on the foreshortening, ``u̇²``, the exact arc-length
relation beyond ``u = -½∫v'²``, elastic slopes taken as ``v'`` rather than
``arcsin v'``), axial elasticity (``EA → ∞``), shear and rotary inertia of the
beam (Euler–Bernoulli, as the linear model), gravity and out-of-plane motion.
Relative errors are therefore of order ``(v'_max)²``; both frames agree to
that order.

Outputs at any angle: ``hub_angle = φ + θ₀`` (shaft; φ is continuous, so
unwrapped), ``chord_angle = φ + atan2(v_L, L + u_L)``, ``tip_position = L ×
chord_angle``, ``tip_deflection`` (signed distance of the tip from the line
through the hub along the shaft angle), ``root_moment = EI v''(0)`` and the
inertial tip position ``tip_x, tip_y`` (rest ``(L, 0)``).

Integrator
----------
The trapezoidal rule (Newmark average acceleration, β = 1/4, γ = 1/2) on the
momentum form: ``p_{n+1} − p_n = h/2 (g_n + g_{n+1}) + h B τ̄_n`` with the
torque held at its interval mean ``τ̄_n`` and ``q_{n+1} − q_n = h/2 (q̇_n +
q̇_{n+1})``.  The φ row is ``p_{n+1} − p_n = h τ̄_n`` exactly (undamped), so
the angular momentum about the hub equals ``∫ τ dt`` at every step to the
Newton tolerance (round-off).  For linear systems the rule conserves energy
exactly; here energy balances the torque's work to ``O(h²)``.

Given the new rate ``ω = φ̇_{n+1}`` the elastic equations are linear in
``e_{n+1}`` with matrix ``A₀ − (h/2) ω² D``; ``A₀ = (2/h) M_ee + C_ee +
(h/2) K_ee`` and ``D`` are diagonalised together once (``Ψᵀ A₀ Ψ = I``,
``Ψᵀ D Ψ = diag δ``), so each step is one dense product and an exact scalar
Newton iteration on ``ω`` (quadratic convergence, typically 1–2 iterations).
Cost per step is ``O(n_e²)`` (fine to a few hundred elements).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp

from .elements import element_geometric_stiffness
from .fe import OUTPUTS, FEModel, _assemble_w, _mesh, assemble, scatter_elements
from .model import Arm
from .simulation import SimulationResult, _Progress, _zoh_free_mode, time_grid
from .torque import TorqueProfile, sample_torque

__all__ = [
    "ClosedLoopPlant",
    "LINEARITY_LIMIT",
    "NONLINEAR_OUTPUTS",
    "SLOPE_LIMIT",
    "NewtonError",
    "NonlinearModel",
    "NonlinearResult",
    "NonlinearStepper",
    "equations_of_motion",
    "linearity_line",
    "linearity_study",
    "linearity_verdict",
    "nonlinear_model",
    "nonlinear_outputs",
    "simulate_nonlinear",
    "spinning_frequencies",
]

#: Outputs of a nonlinear run: the linear model's plus the inertial tip position.
NONLINEAR_OUTPUTS = (*OUTPUTS, "tip_x", "tip_y")
#: Largest relative linear-vs-nonlinear difference for which the linear model is called valid.
LINEARITY_LIMIT = 0.05
#: Largest elastic slope [rad] at which the second-order model itself is trusted (neglected terms ~ slope²).
SLOPE_LIMIT = 0.5
#: Beyond this elastic slope [rad] a run is refused as outside the model (or diverged).
SLOPE_REFUSED = 1.0


class NewtonError(ValueError):
    """The implicit step did not converge (too large a step for the motion)."""


@dataclass(frozen=True, eq=False)
class NonlinearModel:
    """The quadratic (in deflection) terms added to a linear FE model.

    Attributes
    ----------
    fe : FEModel
        The linear model at rest in the chord frame (its ``M, C, K, B`` are used unchanged).
    translational_mass : scipy.sparse.csr_array, shape (n_e, n_e)
        ``M_v``: ``eᵀ M_v e = ∫ ρA v² dx + m_tip v_L²`` [kg].
    centrifugal_stiffness : scipy.sparse.csr_array, shape (n_e, n_e)
        ``K_G`` per unit rate², ``∫ P N'ᵀ N' dx`` [kg m²/m²].
    foreshortening : scipy.sparse.csr_array, shape (n_e, n_e)
        ``G``: the tip moves in by ``u_L = -½ eᵀ G e`` [1/m].
    root_slope, tip_offset : ndarray, shape (n_e,)
        Rows giving ``θ₀ = v'(0)`` [rad] and ``v(L)`` [m] from ``e``.
    slopes : ndarray of int
        Indices in ``e`` of the nodal elastic slopes ``v'`` (all nodes but the tip's are there).
    """

    fe: FEModel
    translational_mass: sp.csr_array
    centrifugal_stiffness: sp.csr_array
    foreshortening: sp.csr_array
    root_slope: np.ndarray
    tip_offset: np.ndarray
    slopes: np.ndarray

    @functools.cached_property  # constant for the model, and read at every closed-loop sample
    def D(self) -> sp.csr_array:
        """``M_v − K_G``: ``½ φ̇² eᵀ D e`` is the kinetic energy of the rotation-deflection coupling."""
        return (self.translational_mass - self.centrifugal_stiffness).tocsr()

    @property
    def n_dof(self) -> int:
        """Generalised coordinates, as the linear model."""
        return self.fe.n_dof


def nonlinear_model(model: FEModel | Arm) -> NonlinearModel:
    """The nonlinear model of an arm (or of its assembled linear FE model).

    The elastic coordinates are always the chord frame's (``v = 0`` at hub
    and tip, so the frame turns with the hub-to-tip line), whatever frame the
    model file chose: both frames span the same Hermite space, so the linear
    model and every output are the same, but in the tangent frame the frame
    rate is the shaft rate, which rings at the mesh's highest modes when the
    hub has no inertia, and the ``φ̇² D`` terms pump that ringing (measured:
    the undamped tangent-frame run of the paper's arm at 5 N m diverged in one
    step; with hub inertia the frames agree to third order).

    Parameters
    ----------
    model : FEModel or Arm

    Returns
    -------
    NonlinearModel
    """
    arm = model.arm if isinstance(model, FEModel) else model
    # the chord frame whatever the file says: its rate is the arm's mean rotation, smooth
    return _quadratic_terms(model if isinstance(model, FEModel) and model.frame == "chord" else assemble(
        dataclasses.replace(arm, frame="chord")))


def _quadratic_terms(fe: FEModel) -> NonlinearModel:
    """The second-order terms in ``fe``'s own frame."""
    arm = fe.arm
    x, le, rho_a, _ = _mesh(arm)
    M_w, _, _, _, _ = _assemble_w(arm)
    n_w = M_w.shape[0]
    rotary = np.zeros(n_w)
    rotary[1], rotary[-1] = arm.hub_inertia, arm.tip_inertia
    Mv_w = M_w - sp.diags_array(rotary)  # hub and tip inertia are rotary: no ∫ v² part
    # centrifugal axial force per unit rate², P(x) = ∫_x^L ρA s ds + m_tip L, at each element's right end
    pieces = rho_a * (x[1:] ** 2 - x[:-1] ** 2) / 2
    P_right = arm.tip_mass * arm.length + np.concatenate([np.cumsum(pieces[::-1])[::-1][1:], [0.0]])
    kg = np.array([element_geometric_stiffness(L_e, (p + r * (xr**2 - xl**2) / 2, -r * xl * L_e, -r * L_e**2 / 2))
                   for L_e, p, r, xl, xr in zip(le, P_right, rho_a, x[:-1], x[1:])])
    g = np.array([element_geometric_stiffness(L_e) for L_e in le])
    S = fe.T[:, 1:]
    project = lambda A: (S.T @ A @ S).tocsr()  # noqa: E731  (W-space -> elastic coordinates)
    return NonlinearModel(
        fe=fe,
        translational_mass=project(Mv_w),
        centrifugal_stiffness=project(scatter_elements(kg)),
        foreshortening=project(scatter_elements(g)),
        root_slope=np.asarray(S[[1], :].todense()).ravel(),
        tip_offset=np.asarray(S[[n_w - 2], :].todense()).ravel(),
        slopes=np.array([i - 1 for i, name in enumerate(fe.dof_names) if name.startswith("theta_")]),
    )


def _quadratic(A: sp.csr_array, e: np.ndarray) -> np.ndarray:
    """``eᵀ A e`` for each column of ``e`` (n_e,) or (n_e, n_t)."""
    return np.sum(e * (A @ e), axis=0)


def nonlinear_outputs(model: NonlinearModel, phi: np.ndarray, e: np.ndarray) -> dict[str, np.ndarray]:
    """Outputs of :data:`NONLINEAR_OUTPUTS`, exact at any angle.

    Parameters
    ----------
    model : NonlinearModel
    phi : ndarray, shape (n_t,)
        Frame angle [rad].
    e : ndarray, shape (n_e, n_t)
        Elastic coordinates.

    Returns
    -------
    dict of str to ndarray, shape (n_t,)
    """
    fe = model.fe
    L = fe.arm.length
    theta0 = model.root_slope @ e
    X = L - 0.5 * _quadratic(model.foreshortening, e)
    Y = model.tip_offset @ e
    chord = phi + np.arctan2(Y, X)
    c, s = np.cos(phi), np.sin(phi)
    return {
        "hub_angle": phi + theta0,
        "chord_angle": chord,
        "tip_position": L * chord,
        "tip_deflection": -np.sin(theta0) * X + np.cos(theta0) * Y,
        "root_moment": fe.outputs["root_moment"][1:] @ e,
        "tip_x": c * X - s * Y,
        "tip_y": s * X + c * Y,
    }


def equations_of_motion(model: NonlinearModel, q: np.ndarray, qd: np.ndarray, tau: float
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Continuous-time equations ``M(q) q̈ = f(q, q̇, τ)`` (for checks and other integrators).

    Parameters
    ----------
    model : NonlinearModel
    q, qd : ndarray, shape (n_dof,)
        Coordinates ``[φ, e]`` and rates.
    tau : float
        Hub torque [N m].

    Returns
    -------
    M : ndarray, shape (n_dof, n_dof)
        Configuration-dependent mass matrix (``M[0, 0] = I_O + eᵀDe``).
    f : ndarray, shape (n_dof,)
        Generalised forces: torque, damping, stiffness, centrifugal and Coriolis.
    """
    fe = model.fe
    D = model.D
    e, ed, w = q[1:], qd[1:], qd[0]
    M = fe.M.toarray()
    De = D @ e
    M[0, 0] += e @ De
    f = fe.B * tau - fe.K @ q
    if fe.C is not None:
        f = f - fe.C @ qd
    f[0] -= 2 * w * (De @ ed)
    f[1:] += w * w * De
    return M, f


@dataclass(frozen=True, eq=False)
class NonlinearResult(SimulationResult):
    """A nonlinear run: :class:`flexctrl.SimulationResult` plus its checks.

    ``y`` holds :data:`NONLINEAR_OUTPUTS`; ``u`` the torque held over each step
    (interval means).  ``method`` is ``"nonlinear"`` (``"linear"`` for the
    same scheme on the linear model), ``scheme`` ``"trapezoidal"``.

    Attributes
    ----------
    momentum : ndarray, shape (n_t,)
        Angular momentum about the hub from the states, ``(I_O + eᵀDe) φ̇ + M_cᵀ ė`` [N m s].
    impulse : ndarray, shape (n_t,)
        ``∫₀ᵗ τ dt`` of the held torque [N m s].
    hub_rate : ndarray, shape (n_t,)
        Shaft rate [rad/s].
    newton_iterations : int
        Total Newton iterations.
    linearity : mapping or None
        :func:`linearity_verdict` against the linear model under the same input and scheme
        (``peak_rate_rad_s``: the largest rotation rate of the arm as a whole, angular momentum
        over the current inertia ``I_O + eᵀDe``; smooth, unlike the shaft rate).
    linear : mapping of str to ndarray or None
        That linear run's outputs.
    """

    momentum: np.ndarray
    impulse: np.ndarray
    hub_rate: np.ndarray
    newton_iterations: int
    linearity: Mapping | None
    linear: Mapping[str, np.ndarray] | None

    def summary(self) -> dict:
        """The linear run's summary keys plus ``tip_x_final``, ``tip_y_final`` and ``linearity``."""
        out = super().summary()
        out["tip_x_final"] = float(self.y["tip_x"][-1])
        out["tip_y_final"] = float(self.y["tip_y"][-1])
        out["newton_iterations"] = self.newton_iterations
        if self.linearity is not None:
            out["linearity"] = dict(self.linearity)
        return out


def linearity_verdict(nonlinear: Mapping[str, np.ndarray], linear: Mapping[str, np.ndarray],
                      peak_rate: float, slope: float = 0.0, limit: float = LINEARITY_LIMIT) -> dict:
    """Is the linear model still true?  Largest difference of the same input, relative to the peak.

    Parameters
    ----------
    nonlinear, linear : mapping of str to ndarray, shape (n_t,)
        ``tip_deflection`` and ``hub_angle`` of both runs.
    peak_rate : float
        Largest rotation rate of the nonlinear run [rad/s].
    slope : float
        Largest elastic slope of the nonlinear run [rad].
    limit : float
        Largest relative difference called valid.

    Returns
    -------
    dict
        ``tip_deflection_rel``, ``hub_angle_rel``, ``peak_rate_rad_s``, ``valid`` (the linear
        model), and ``elastic_slope_max_rad``, ``referee_valid`` (the nonlinear model itself:
        slopes up to :data:`SLOPE_LIMIT`).
    """
    out = {}
    for name in ("tip_deflection", "hub_angle"):
        peak = float(np.max(np.abs(nonlinear[name])))
        diff = float(np.max(np.abs(nonlinear[name] - linear[name])))
        out[f"{name}_rel"] = diff / peak if peak > 0 else 0.0
    out["peak_rate_rad_s"] = float(peak_rate)
    out["valid"] = bool(max(out["tip_deflection_rel"], out["hub_angle_rel"]) <= limit)
    out["elastic_slope_max_rad"] = float(slope)
    out["referee_valid"] = bool(slope <= SLOPE_LIMIT)
    return out


def linearity_line(verdict: Mapping) -> str:
    """The one printed line of a linearity verdict."""
    state = "valid" if verdict["valid"] else f"NOT valid (above {100 * LINEARITY_LIMIT:g} %)"
    line = (f"linearity: linear model {state}: tip deflection off by {100 * verdict['tip_deflection_rel']:.3g} %, "
            f"hub angle by {100 * verdict['hub_angle_rel']:.3g} % of peak; peak rate "
            f"{verdict['peak_rate_rad_s']:.3g} rad/s")
    if not verdict.get("referee_valid", True):
        line += (f"; the nonlinear referee itself is stretched (elastic slope {verdict['elastic_slope_max_rad']:.3g} "
                 f"rad > {SLOPE_LIMIT:g})")
    return line


class NonlinearStepper:
    """The trapezoidal momentum scheme, stepped with held torques (state: the arm's motion).

    Parameters
    ----------
    model : NonlinearModel
    dt : float
        Step [s].
    linear : bool
        Drop the quadratic terms (``D = 0``): the linear FE model under the same scheme.
    q0, qd0 : array_like, shape (n_dof,), optional
        Initial coordinates and rates (default rest).
    max_iterations : int
        Newton iterations per step before :class:`NewtonError`.
    """

    def __init__(self, model: NonlinearModel, dt: float, *, linear: bool = False,
                 q0: np.ndarray | None = None, qd0: np.ndarray | None = None, max_iterations: int = 25) -> None:
        fe = model.fe
        if fe.C is None:
            raise ValueError("nonlinear model: modal damping ([damping] modal_ratio) is defined on the linear "
                             "modes; expected rayleigh damping or none")
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt = {dt!r}: expected a finite time > 0 [s]")
        self.model, self.h, self.linear, self.max_iterations = model, float(dt), linear, max_iterations
        h = self.h
        M, C, K = fe.M.toarray(), fe.C.toarray(), fe.K.toarray()
        n_e = fe.n_dof - 1
        D = np.zeros((n_e, n_e)) if linear else model.D.toarray()
        A0 = (2 / h) * M[1:, 1:] + C[1:, 1:] + (h / 2) * K[1:, 1:]
        delta, Psi = la.eigh(D, A0)
        self.Psi, self.delta = Psi, delta
        self.D = sp.csr_array(D)
        self.P1 = 2 * (Psi.T @ ((2 / h) * M[1:, 1:] + C[1:, 1:]) @ Psi) - np.eye(n_e)
        self.P2 = 2 * (Psi.T @ M[1:, 1:] @ Psi)
        self.m_plus = Psi.T @ (M[1:, 0] + (h / 2) * C[1:, 0])
        self.m_minus = Psi.T @ (M[1:, 0] - (h / 2) * C[1:, 0])
        self.m = Psi.T @ M[1:, 0]
        self.c_tilde = Psi.T @ C[1:, 0]
        self.b_tilde = h * (Psi.T @ fe.B[1:])
        self.B0 = float(fe.B[0])
        self.J0 = M[0, 0] + (h / 2) * C[0, 0]
        self.C00 = C[0, 0]
        self.damped = bool(np.any(C))
        q0 = np.zeros(fe.n_dof) if q0 is None else np.asarray(q0, dtype=float)
        qd0 = np.zeros(fe.n_dof) if qd0 is None else np.asarray(qd0, dtype=float)
        for name, v in (("q0", q0), ("qd0", qd0)):
            if v.shape != (fe.n_dof,) or not np.all(np.isfinite(v)):
                raise ValueError(f"{name} has shape {v.shape}: expected {fe.n_dof} finite values (n_dof)")
        to_xi = Psi.T @ A0  # Ψ⁻¹ = Ψᵀ A₀
        self.t = 0.0
        self.phi, self.omega, self.omega_prev = float(q0[0]), float(qd0[0]), float(qd0[0])
        self.xi, self.xid = to_xi @ q0[1:], to_xi @ qd0[1:]
        self.p = float((M[0, 0] + q0[1:] @ (D @ q0[1:])) * qd0[0] + M[0, 1:] @ qd0[1:])
        self.iterations = 0

    def _fail(self, what: str, residual: float) -> NewtonError:
        return NewtonError(f"nonlinear step at t = {self.t:.6g} s: {what} (momentum residual {residual:.3g} N m s); "
                           f"use a smaller --dt (now {self.h:g} s)")

    def run(self, tau: np.ndarray, record: bool = True) -> tuple[np.ndarray, ...] | None:
        """Advance one step per held torque.

        Parameters
        ----------
        tau : array_like, shape (n_steps,)
            Torque held over each step [N m].
        record : bool
            Return the states after each step.

        Returns
        -------
        phi, omega : ndarray, shape (n_steps,)
        xi, xid : ndarray, shape (n_steps, n_e)
            Diagonalised elastic coordinates and rates (``e = Ψ ξ``).
        p : ndarray, shape (n_steps,)
            Angular momentum about the hub [N m s]; all None without ``record``.

        Raises
        ------
        NewtonError
            Newton did not converge, or the state stopped being finite.
        """
        tau = np.asarray(tau, dtype=float)
        n = tau.size
        n_e = self.xi.size
        if record:
            phis, omegas, ps = np.empty(n), np.empty(n), np.empty(n)
            xis, xids = np.empty((n, n_e)), np.empty((n, n_e))
        h, hh, two_h = self.h, self.h / 2, 2 / self.h
        P1, P2, delta, m_plus, m_minus, b_tilde = self.P1, self.P2, self.delta, self.m_plus, self.m_minus, self.b_tilde
        J0, c_tilde, C00, damped, linear, B0 = self.J0, self.c_tilde, self.C00, self.damped, self.linear, self.B0
        hd = hh * delta
        mm = two_h * (m_plus @ m_plus)
        phi, omega, omega_prev, xi, xid, p = self.phi, self.omega, self.omega_prev, self.xi, self.xid, self.p
        iterations = 0
        max_it = self.max_iterations
        for k in range(n):
            tk = tau[k]
            z = P1 @ xi + P2 @ xid + b_tilde * tk + m_minus * omega
            known = p + h * B0 * tk
            if damped:
                known -= hh * (C00 * omega + c_tilde @ xid)
            target = known + m_plus @ (two_h * xi + xid)
            if linear:
                w = (target - two_h * (m_plus @ z)) / (J0 - mm)
                xn = z - m_plus * w
                iterations += 1
            else:
                z += (omega * omega) * (hd * xi)
                w = 2 * omega - omega_prev  # linear extrapolation: O(h²) from the root
                for it in range(max_it):
                    den = 1 - (w * w) * hd
                    xn = (z - m_plus * w) / den
                    dx = delta * xn
                    J = J0 + dx @ xn
                    elastic = two_h * (m_plus @ xn)
                    F = J * w + elastic - target
                    dxi = (h * w * dx - m_plus) / den
                    Fp = J + 2 * w * (dx @ dxi) + two_h * (m_plus @ dxi)
                    step = F / Fp
                    w -= step
                    # quadratic convergence: after a relative step of 1e-8 the iterate is at round-off;
                    # a residual at round-off of its terms is converged whatever the step
                    if abs(step) <= 1e-8 * (abs(w) + abs(omega)) or abs(F) <= 1e-14 * (
                            abs(J * w) + abs(elastic) + abs(target)):
                        break
                else:
                    self.t += k * h
                    raise self._fail(f"Newton did not converge in {max_it} iterations", abs(F))
                iterations += it + 1
                den = 1 - (w * w) * hd
                if not (math.isfinite(w) and den.min() > 0.5):
                    self.t += k * h
                    raise self._fail("the implicit step has no nearby solution", abs(F) if math.isfinite(F) else math.inf)
                xn = (z - m_plus * w) / den
            xid = two_h * (xn - xi) - xid
            xi = xn
            phi += hh * (omega + w)
            omega_prev, omega = omega, w
            p = known
            if damped:
                p -= hh * (C00 * w + c_tilde @ xid)
            if record:
                phis[k], omegas[k], ps[k] = phi, w, p
                xis[k], xids[k] = xi, xid
        if not math.isfinite(phi) or not np.all(np.isfinite(xi)):
            raise self._fail("the state is not finite", math.inf)
        self.t += n * h
        self.phi, self.omega, self.omega_prev, self.xi, self.xid, self.p = phi, omega, omega_prev, xi, xid, p
        self.iterations += iterations
        return (phis, omegas, xis, xids, ps) if record else None


def _energies(model: NonlinearModel, D: sp.csr_array, phi, omega, e, ed, u_held, shaft):
    fe = model.fe
    qd = np.vstack([omega, ed])
    kinetic = 0.5 * np.sum(qd * (fe.M @ qd), axis=0) + 0.5 * omega**2 * _quadratic(D, e)
    strain = 0.5 * _quadratic(fe.K[1:, 1:], e)
    work = np.concatenate([[0.0], np.cumsum(u_held[:-1] * np.diff(shaft))])
    return {"kinetic": kinetic, "strain": strain, "work": work,
            "dissipated": work - (kinetic + strain) + (kinetic[0] + strain[0])}


def simulate_nonlinear(
    model: NonlinearModel | FEModel | Arm,
    torque: TorqueProfile | Callable[[float], float] | np.ndarray,
    t_end: float,
    dt: float,
    *,
    q0: np.ndarray | None = None,
    qd0: np.ndarray | None = None,
    linear: bool = False,
    linearity: bool = True,
    outputs: Sequence[str] = NONLINEAR_OUTPUTS,
    states: bool = False,
    energy: bool = False,
    progress: bool = False,
) -> NonlinearResult:
    """Simulate the geometrically nonlinear arm under a hub torque.

    Parameters
    ----------
    model : NonlinearModel, FEModel or Arm
    torque : TorqueProfile, callable or array_like, shape (n_t,)
        Hub torque [N m], held over each step at its interval mean (a callable
        at the interval midpoint; an array: the held values, the last unused).
    t_end, dt : float
        Final time and largest step [s] (uniform grid as :func:`flexctrl.simulate`).
    q0, qd0 : array_like, shape (n_dof,), optional
        Initial coordinates and rates (default rest).
    linear : bool
        Run the linear FE model with the same scheme instead.
    linearity : bool
        Also run the linear model under the same input and scheme and give the verdict.
    outputs : sequence of str
        Names from :data:`NONLINEAR_OUTPUTS`.
    states : bool
        Also return ``q, qd`` (``qdd`` is None).
    energy : bool
        Also return kinetic and strain energy, the torque's work and the balance ``dissipated``.
    progress : bool
        Progress to stderr.

    Returns
    -------
    NonlinearResult

    Raises
    ------
    NewtonError
        The implicit step did not converge (names the time; use a smaller dt).
    ValueError
        Bad times, torque, outputs, initial conditions or damping.
    """
    nl = model if isinstance(model, NonlinearModel) else nonlinear_model(model)
    outputs = list(outputs)
    unknown = [n for n in outputs if n not in NONLINEAR_OUTPUTS]
    if unknown:
        raise ValueError(f"output {unknown[0]!r}: expected one of {', '.join(NONLINEAR_OUTPUTS)}")
    t = time_grid(t_end, dt)
    h = float(t[1] - t[0])
    u = sample_torque(torque, t, rule="interval")
    start = time.perf_counter()
    stepper = NonlinearStepper(nl, h, linear=linear, q0=q0, qd0=qd0)
    tick = _Progress(progress, u.size - 1, "nonlinear" if not linear else "linear")
    chunk = max(1, (u.size - 1) // 10)
    pieces = [(np.array([stepper.phi]), np.array([stepper.omega]), stepper.xi[None, :], stepper.xid[None, :],
               np.array([stepper.p]))]
    for s in range(0, u.size - 1, chunk):
        pieces.append(stepper.run(u[s:min(s + chunk, u.size - 1)]))
        tick(min(s + chunk, u.size - 1))
    phi, omega = np.concatenate([p[0] for p in pieces]), np.concatenate([p[1] for p in pieces])
    p_carried = np.concatenate([p[4] for p in pieces])
    e = stepper.Psi @ np.concatenate([p[2] for p in pieces]).T
    ed = stepper.Psi @ np.concatenate([p[3] for p in pieces]).T
    wall = time.perf_counter() - start
    fe = nl.fe
    if linear:
        q = np.vstack([phi, e])
        y_all = dict(zip(OUTPUTS, fe.output_matrix() @ q))
        c, s_ = np.cos(phi), np.sin(phi)
        X, Y = fe.arm.length + 0 * phi, nl.tip_offset @ e
        y_all |= {"tip_x": c * X - s_ * Y, "tip_y": s_ * X + c * Y}
    else:
        y_all = nonlinear_outputs(nl, phi, e)
    slope = float(np.max(np.abs(e[nl.slopes]))) if nl.slopes.size else 0.0
    if slope > SLOPE_REFUSED:
        k = int(np.argmax(np.max(np.abs(e[nl.slopes]), axis=0) > SLOPE_REFUSED))
        raise NewtonError(f"nonlinear run left the model's range at t = {t[k]:.6g} s: elastic slope {slope:.3g} rad "
                          f"(the model keeps terms to second order in the deflection; expected below "
                          f"{SLOPE_REFUSED:g} rad): the motion is too violent or diverged; use a smaller --dt "
                          f"(now {h:g} s) or less torque")
    hub_rate = omega + nl.root_slope @ ed
    inertia = fe.M[0, 0] + _quadratic(stepper.D, e)
    momentum = inertia * omega + np.asarray(fe.M[[0], 1:] @ ed).ravel()
    impulse = np.concatenate([[0.0], np.cumsum(h * fe.B[0] * u[:-1])]) + momentum[0]
    verdict = linear_y = None
    if linearity and not linear:
        lin = simulate_nonlinear(nl, u, t[-1], h, q0=q0, qd0=qd0, linear=True, linearity=False)
        linear_y = MappingProxyType(dict(lin.y))
        verdict = MappingProxyType(linearity_verdict(y_all, lin.y, float(np.max(np.abs(p_carried / inertia))), slope))
    energies = None
    if energy:
        energies = MappingProxyType(_energies(nl, stepper.D, phi, omega, e, ed, u, y_all["hub_angle"]))
    return NonlinearResult(
        t=t,
        u=u,
        y=MappingProxyType({n: y_all[n] for n in outputs}),
        rigid_angle=_zoh_free_mode(u / fe.hub_axis_inertia, h, float(fe.outputs["hub_angle"] @ (np.zeros(fe.n_dof) if q0 is None else q0)))[0],
        q=np.vstack([phi, e]) if states else None,
        qd=np.vstack([omega, ed]) if states else None,
        qdd=None,
        energy=energies,
        dt=h,
        method="linear" if linear else "nonlinear",
        scheme="trapezoidal",
        wall_time_s=wall,
        momentum=momentum,
        impulse=impulse,
        hub_rate=hub_rate,
        newton_iterations=stepper.iterations,
        linearity=verdict,
        linear=linear_y,
    )


def linearity_study(model: NonlinearModel | FEModel | Arm, torques: Sequence[float], *, duration: float = 1.0,
                    t_end: float = 2.0, dt: float = 2e-4) -> dict:
    """Where the linear model stops being true: spin-ups of growing torque, linear against nonlinear.

    Parameters
    ----------
    model : NonlinearModel, FEModel or Arm
    torques : sequence of float
        Torques [N m], each held for ``duration`` from rest, ascending.
    duration, t_end, dt : float
        Torque duration, run length and step [s].

    Returns
    -------
    dict
        ``torque_nm`` and, per torque, the :func:`linearity_verdict` entries as lists
        (``tip_deflection_rel``, ``hub_angle_rel``, ``peak_rate_rad_s``, ``valid``,
        ``elastic_slope_max_rad``), plus ``limit`` and ``first_invalid_torque_nm`` /
        ``first_invalid_rate_rad_s`` (``None`` if every run stayed valid), ``wall_time_s``.
    """
    nl = model if isinstance(model, NonlinearModel) else nonlinear_model(model)
    start = time.perf_counter()
    verdicts = [simulate_nonlinear(nl, TorqueProfile("pulse", amplitude=float(tau), duration=duration), t_end, dt,
                                   outputs=["hub_angle"]).linearity for tau in torques]
    out = {"torque_nm": [float(tau) for tau in torques], "limit": LINEARITY_LIMIT}
    for key in ("tip_deflection_rel", "hub_angle_rel", "peak_rate_rad_s", "valid", "elastic_slope_max_rad"):
        out[key] = [v[key] for v in verdicts]
    invalid = [k for k, v in enumerate(verdicts) if not v["valid"]]
    out["first_invalid_torque_nm"] = out["torque_nm"][invalid[0]] if invalid else None
    out["first_invalid_rate_rad_s"] = out["peak_rate_rad_s"][invalid[0]] if invalid else None
    out["wall_time_s"] = time.perf_counter() - start
    return out


class ClosedLoopPlant:
    """The nonlinear arm as the plant of a sampled-data loop (state: its motion).

    The interface :func:`flexctrl.simulate_closed_loop` drives (``output``,
    ``run_held``, ``held_outputs``, as :class:`flexctrl.ModalPropagator`):
    at each sample the rows are read, ``decide`` picks the torque and it is
    held for ``n_sub`` steps.  Rows named like an FE output read the exact
    nonlinear output; any other row (modal states, rates, the tip acceleration)
    reads its linear weights ``W`` on the modes of ``fe``, applied to the
    nonlinear state projected on those modes (rates and accelerations of the
    outputs are thus linear in the state: exact for the hub angle and, in the
    chord frame, for the tip position; second-order accurate otherwise).

    Parameters
    ----------
    fe : FEModel
        The model the controller was designed on (its frame and modes).
    modes : ModalResult
        Complete modal basis of ``fe`` (mass-normalised).
    names : sequence of str
        Row names: :data:`flexctrl.OUTPUTS` first, then the measured inputs.
    W : ndarray, shape (n_rows, 3, n_modes)
        Weights of each row on the modal displacement, rate and acceleration.
    dt : float
        Integration step [s].
    """

    def __init__(self, fe: FEModel, modes, names: Sequence[str], W: np.ndarray, dt: float) -> None:
        self.nl = nonlinear_model(fe)
        self.stepper = NonlinearStepper(self.nl, dt)
        self.names = list(names)
        # nonlinear coordinates (chord frame) -> the design model's coordinates -> its modes
        R = np.linalg.lstsq(fe.T.toarray(), self.nl.fe.T.toarray(), rcond=None)[0]
        to_modes = modes.shapes.T @ fe.M.toarray() @ R
        self.G = [W[:, order] @ to_modes for order in range(3)]
        self.exact = np.array([n in OUTPUTS for n in self.names])
        self.needs_acceleration = bool(np.any(W[~self.exact, 2]))
        self.u = 0.0

    def _state(self) -> tuple[np.ndarray, np.ndarray]:
        st = self.stepper
        return (np.concatenate([[st.phi], st.Psi @ st.xi]), np.concatenate([[st.omega], st.Psi @ st.xid]))

    def output(self) -> np.ndarray:
        """Every row now (accelerations under the torque held before now)."""
        q, qd = self._state()
        y = self.G[0] @ q + self.G[1] @ qd
        if self.needs_acceleration:
            M, f = equations_of_motion(self.nl, q, qd, self.u)
            y += self.G[2] @ np.linalg.solve(M, f)
        exact = nonlinear_outputs(self.nl, q[:1], q[1:, None])
        y[self.exact] = [exact[n][0] for n in np.array(self.names)[self.exact]]
        return y

    def run_held(self, n_samples: int, n_steps: int, rows: np.ndarray, decide, keep_states: bool = False) -> tuple:
        """Read, decide, hold: ``n_samples`` intervals of ``n_steps`` steps.

        Returns
        -------
        y : ndarray, shape (n_rows, n_samples n_steps)
            Every row after each step (measured rows held from their last reading).
        None
        u_hist : ndarray, shape (n_samples,)
            The torque held over each interval.
        """
        if keep_states:
            raise ValueError("energy: the closed-loop energy balance is for the linear model; the nonlinear "
                             "open-loop run (simulate_nonlinear(..., energy=True)) has its own")
        rows = np.asarray(rows)
        n_out = int(self.exact[: len(OUTPUTS)].sum())
        u_hist = np.empty(n_samples)
        held = np.empty((rows.size, n_samples))
        pieces = []
        for s in range(n_samples):
            reading = self.output()[rows]
            held[:, s] = reading
            self.u = u_hist[s] = float(decide(s, reading))
            pieces.append(self.stepper.run(np.full(n_steps, self.u)))
        phi = np.concatenate([p[0] for p in pieces])
        e = self.stepper.Psi @ np.concatenate([p[2] for p in pieces]).T
        y = np.empty((len(self.names), phi.size))
        exact = nonlinear_outputs(self.nl, phi, e)
        y[:n_out] = [exact[n] for n in self.names[:n_out]]
        y[rows] = np.repeat(held, n_steps, axis=1)
        L = self.nl.fe.arm.length
        #: the inertial tip after each step, with the start: columns the linear loop does not have
        self.tip = {name: np.concatenate([[start], exact[name]]) for name, start in (("tip_x", L), ("tip_y", 0.0))}
        slope = float(np.max(np.abs(e[self.nl.slopes]))) if self.nl.slopes.size else 0.0
        if slope > SLOPE_REFUSED:
            raise NewtonError(f"nonlinear closed loop left the model's range: elastic slope {slope:.3g} rad "
                              f"(expected below {SLOPE_REFUSED:g} rad); use a smaller dt or less torque")
        return y, None, u_hist

    def held_outputs(self, y: np.ndarray, free, u_hist, n_steps: int) -> np.ndarray:
        """The rows :meth:`run_held` already computed."""
        return y


def spinning_frequencies(model: FEModel | Arm, spin: float, n_modes: int | None = None) -> np.ndarray:
    """In-plane natural frequencies of the arm with its hub driven at a constant rate.

    The hub is clamped to a shaft turning at ``spin`` (the tangent frame,
    ``φ = Ω t``); about the straight arm the elastic equations are
    ``M_ee ë + (K + Ω² K_G − Ω² M_v) e = 0``: centrifugal stiffening and the
    in-plane softening.  The Coriolis force acts only on axial motion, which
    the inextensible beam does not have (it is of second order), so it does not
    enter.  ``spin = 0`` gives the clamped-free frequencies.

    Parameters
    ----------
    model : FEModel or Arm
    spin : float
        Hub rate Ω [rad/s], finite and >= 0.
    n_modes : int, optional
        How many frequencies (default all).

    Returns
    -------
    omega : ndarray, shape (n_modes,)
        Frequencies in the rotating frame [rad/s], ascending.

    Raises
    ------
    ValueError
        ``spin`` not a finite rate >= 0, or an arm that buckles at this rate.
    """
    if isinstance(spin, bool) or not isinstance(spin, (int, float, np.floating)) or not math.isfinite(spin) or spin < 0:
        raise ValueError(f"spin = {spin!r}: expected a finite hub rate >= 0 [rad/s]")
    arm = model.arm if isinstance(model, FEModel) else model
    nl = _quadratic_terms(assemble(dataclasses.replace(arm, frame="tangent")))
    fe = nl.fe
    K = fe.K[1:, 1:] - spin**2 * nl.D
    lam = la.eigh(K.toarray(), fe.M[1:, 1:].toarray(), eigvals_only=True)
    if lam[0] <= 0:
        raise ValueError(f"spin = {spin!r}: the arm has no stable in-plane equilibrium at this rate "
                         f"(lowest eigenvalue {lam[0]:.3g} 1/s²)")
    return np.sqrt(lam[: n_modes or lam.size])
