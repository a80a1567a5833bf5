"""Geometrically nonlinear referee: the same arm at fast, large motion.

Formulation (floating frame, exact inextensible kinematics)
-----------------------------------------------------------
The arm's frame turns by the angle ``φ`` (exact: no small angle anywhere in
the rigid rotation).  In the frame, the beam point at arc length ``s`` sits at
``r(s) = (s + u(s), v(s))``: the lateral deflection ``v = N e`` lives on the
same Hermite mesh, frame and coordinates ``q = [φ, e]`` as :mod:`flexctrl.fe`,
and inextensibility fixes the axial one exactly,

    u(s) = ∫₀ˢ (√(1 − v'²) − 1) ds,        curvature κ = v'' / √(1 − v'²),

so ``v' = sin θ`` with ``θ`` the elastic rotation of the cross-section.  The
energies are kept whole, with no truncation in the deflection:

    T = ½ ∫ ρA |ṙ + φ̇ ẑ × r|² ds + ½ I_hub ψ̇² + ½ m_tip |ṙ_L + φ̇ ẑ × r_L|² + ½ I_tip ψ̇_L²,
    V = ½ ∫ EI κ² ds,

with the shaft angle ``ψ = φ + asin v'(0)`` (on which the hub torque does its
work, so in the chord frame it enters the φ and θ₀ equations, as ``B`` does)
and the tip section's angle ``ψ_L = φ + asin v'(L)``.  Every term a spinning
beam needs follows from ``T`` without being chosen: deflection-dependent hub
inertia, Coriolis and centrifugal forces, the centrifugal stiffening through
the foreshortening ``u`` (so the Kane–Ryan–Banerjee (1987) spurious softening
of linear floating-frame models does not occur), and the nonlinear inertia of
the foreshortening itself.  Linearised about rest the equations are today's
linear FE model ``M, K, B`` exactly; linearised about a steady spin they give
:func:`spinning_frequencies`.

Why whole energies rather than a second-order expansion: the expansion's
kinetic energy ``½ φ̇² eᵀ(M_v − K_G)e`` is not a sum of squares, and on a fine
mesh the foreshortening term ``−K_G`` makes it indefinite (measured on the
paper's arm, no hub inertia, 5 N m: divergent within 0.1 s from 48 elements,
and 40 % of peak tip deflection away from Exudyn's exact ANCF cable at 32).
Here ``T = ½ q̇ᵀ M(q) q̇`` with ``M(q) = ∫ ρA Jᵀ J`` positive definite.

Integrals use ``max(5, mass_quadrature)`` Gauss points per element; the
foreshortening ``u`` at each point integrates the Lagrange interpolant of
``√(1 − v'²) − 1`` through the element's Gauss points (exact for the quartic
``−v'²/2``, hence the exact centrifugal stiffness; at elastic slopes of 0.7
the 5-point rule is still 2.5e-4 off in the kinetic energy, 8 points 4e-6:
``[mesh] mass_quadrature`` raises it).  Neglected: axial
elasticity (``EA → ∞``), shear and rotary inertia of the beam (Euler–
Bernoulli, as the linear model), gravity and out-of-plane motion.  The
coordinates need ``|v'| < 1`` (elastic rotation below 90° from the frame); a
run beyond :data:`SLOPE_LIMIT` is called outside the referee's validity and
one beyond :data:`SLOPE_REFUSED` is refused.

Outputs at any angle: ``hub_angle = ψ`` (φ is continuous, so unwrapped),
``chord_angle = φ + atan2(v_L, L + u_L)``, ``tip_position = L × chord_angle``,
``tip_deflection`` (signed distance of the tip from the line through the hub
along the shaft), ``root_moment = EI κ(0)`` and the inertial tip position
``tip_x, tip_y`` (rest ``(L, 0)``).

Integrator
----------
The trapezoidal rule (Newmark average acceleration, β = 1/4, γ = 1/2) on the
momentum form: with ``p = ∂T/∂q̇`` and ``F = ∂T/∂q − ∂V/∂q − C q̇``,
``p_{n+1} − p_n = h/2 (F_n + F_{n+1}) + h/2 (Q_n + Q_{n+1}) τ̄_n`` with the
torque held at its interval mean ``τ̄_n`` (``Q = ∂ψ/∂q``) and ``q_{n+1} − q_n
= h/2 (q̇_n + q̇_{n+1})``.  φ is cyclic and ``Q_φ = 1``, so the φ row is
``p_φ,n+1 − p_φ,n = h τ̄_n`` exactly (undamped); since ``p_φ`` is linear in
``φ̇`` it is solved for ``φ̇_{n+1}`` exactly at every Newton iterate, and the
angular momentum about the hub equals ``∫ τ dt`` at every step to round-off.
For linear systems the rule conserves energy exactly; here energy balances
the torque's work to ``O(h²)``.  Newton runs on the elastic rows (φ
eliminated) with the Jacobian ``(2/h) M(q) + C + (h/2) K_t(q) − (h/2) φ̇² D``
condensed on φ (modified Newton: refactored when an iteration contracts by
less than a factor 10, and every 100 steps), started from the linear model's
step plus the nonlinear run's last departure from it (the top modes a torque
step rings are near-linear; the departure changes little in a step, but not
smoothly: extrapolating it linearly or quadratically was measured worse, 3.38
and 3.53 iterations per step against 3.26).  Each iterate is one call of the
step's residual, a CasADi function built from the same formulas as
:class:`_Kinematics` (:func:`_residual_function`), compiled to machine code
where a C compiler is found (:mod:`flexctrl._compiled`; 0.3 s once per mesh).
Measured on the paper's arm, 32 elements, dt = 1e-4, 5 N m: 3.3 iterations
per step, 60–80 µs per step compiled, 0.22 ms on CasADi's virtual machine (0.45
ms as numpy array operations: their per-call overhead, not arithmetic, was the
cost).  On fine meshes the dense Newton matrix dominates instead (``M(q)`` is
full: the foreshortening couples every point to all the slopes inboard of it;
on 256 elements its refactoring is most of the 3 ms a step takes).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import math
import numbers
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType

import casadi as ca
import numpy as np
import scipy.linalg as la
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ._compiled import compile_function
from .elements import element_geometric_stiffness, hermite_shape, hermite_shape_d, hermite_shape_dd
from .fe import OUTPUTS, FEModel, assemble_w, mesh_coordinates, assemble, scatter_elements
from .model import Arm
from .simulation import SimulationResult, initial_conditions, Progress, zoh_free_mode, time_grid
from .torque import TorqueProfile, sample_torque
from .errors import RequestError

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
#: Largest elastic rotation [rad] (asin v', relative to the frame) at which the referee is called valid:
#: beyond it the coordinates near their limit (v' → 1 at 90°) and Newton needs ever smaller steps.
SLOPE_LIMIT = 1.0
#: Beyond this elastic rotation [rad] a run is refused as outside the model (or diverged).
SLOPE_REFUSED = 1.4
#: Newton refactors its matrix when an iteration shrinks the residual by less than this factor.
_REFACTOR = 0.1
#: ... and at the start of a step once its matrix is this many steps old.
_REFACTOR_AGE = 100


class NewtonError(ValueError):
    """The implicit step did not converge (too large a step for the motion)."""


@dataclass(frozen=True, eq=False)
class NonlinearModel:
    """The arm's exact kinematics sampled at Gauss points, beside its linear FE model.

    Points are ordered element by element, ``n_q`` per element (``n_pts = n_el n_q``).

    Attributes
    ----------
    fe : FEModel
        The linear model at rest in the chord frame (its ``M, C, K, B`` are the linearisation).
    shapes : scipy.sparse.csr_array or ndarray, shape (3 n_pts, n_e)
        Rows giving ``v, v', v''`` at the points from ``e`` (dense on small meshes); ``shapes_t`` its
        transpose.
    integral : ndarray, shape (n_pts + 1, n_pts), or None
        ``∫₀ˢ f ds`` at every point and (last row) to the tip, from ``f`` at the points (None on
        meshes too fine for a dense matrix: then a running sum does it).
    s : ndarray, shape (n_pts,)
        Arc length of each point [m].
    mass, bending : ndarray, shape (n_pts,)
        ``ρA`` [kg/m] and ``EI`` [N m²] times the quadrature weight [m].
    element_length : ndarray, shape (n_el,)
        [m].
    weights : ndarray, shape (n_q,)
        Gauss weights on the unit element.
    partial : ndarray, shape (n_q, n_q)
        ``∫₀^{ξ_g} ℓ_j dξ``: integrals of the Lagrange basis through the points up to each point.
    root, tip : int
        Indices in ``e`` of the hub slope ``v'(0)`` and the tip slope ``v'(L)``.
    root_moment : ndarray, shape (n_e,)
        ``EI v''(0)`` from ``e`` [N m].
    spin_stiffness : scipy.sparse.csr_array, shape (n_e, n_e)
        ``D = M_v − K_G``: ``½ φ̇² eᵀ D e`` is the second-order part of the rotation's kinetic energy
        (used by Newton's Jacobian).
    slopes : ndarray of int
        Indices in ``e`` of the nodal elastic slopes (all nodes but the tip's are there).
    element_dofs : ndarray of int, shape (n_el, 4)
        Index in ``e`` of each element's ``v, θ`` at its two nodes (−1 where the frame fixes it to 0).
    element_shapes : ndarray, shape (3, n_el, n_q, 4)
        Hermite values of ``v, v', v''`` at each element's points from its four nodal values (the blocks
        of :attr:`shapes`).
    """

    fe: FEModel
    shapes: sp.csr_array | np.ndarray
    shapes_t: sp.csr_array | np.ndarray
    integral: np.ndarray | None
    s: np.ndarray
    mass: np.ndarray
    bending: np.ndarray
    element_length: np.ndarray
    weights: np.ndarray
    partial: np.ndarray
    root: int
    tip: int
    root_moment: np.ndarray
    spin_stiffness: sp.csr_array
    slopes: np.ndarray
    element_dofs: np.ndarray
    element_shapes: np.ndarray

    @property
    def n_dof(self) -> int:
        """Generalised coordinates, as the linear model."""
        return self.fe.n_dof

    @property
    def n_points(self) -> int:
        """Quadrature points along the beam."""
        return self.s.size

    @functools.cached_property  # every Jacobian and every equations_of_motion call (the closed loop's samples)
    def dense_rows(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``v, v', v''`` rows of :attr:`shapes` as dense arrays, each (n_pts, n_e)."""
        n = self.n_points
        rows = self.shapes if isinstance(self.shapes, np.ndarray) else self.shapes.toarray()
        return rows[:n], rows[n:2 * n], rows[2 * n:]

    @functools.cached_property  # whole histories: a sparse product is 15x fewer flops than the dense rows
    def sparse_shapes(self) -> sp.csr_array:
        """:attr:`shapes` as a sparse array (for products with whole histories)."""
        return sp.csr_array(self.shapes)

    @functools.cached_property  # read twice per Newton iteration; Arm.length sums the segments each time
    def length(self) -> float:
        """Arm length [m]."""
        return self.fe.arm.length


def nonlinear_model(model: FEModel | Arm) -> NonlinearModel:
    """The nonlinear model of an arm (or of its assembled linear FE model).

    The elastic coordinates are always the chord frame's (``v = 0`` at hub
    and tip, so the frame turns with the hub-to-tip line), whatever frame the
    model file chose: both frames span the same Hermite space, so the linear
    model and every output are the same, and the chord frame keeps the elastic
    slopes (``|v'| < 1`` is the coordinates' range) smallest.

    Parameters
    ----------
    model : FEModel or Arm

    Returns
    -------
    NonlinearModel
    """
    arm = model.arm if isinstance(model, FEModel) else model
    fe = model if isinstance(model, FEModel) and model.frame == "chord" else assemble(
        dataclasses.replace(arm, frame="chord"))
    x, le, rho_a, ei = mesh_coordinates(arm)
    n_el, n_w = le.size, 2 * (le.size + 1)
    n_q = max(5, arm.mass_quadrature)
    points, w = np.polynomial.legendre.leggauss(n_q)
    xi, w = (points + 1) / 2, w / 2
    V = np.vander(xi, n_q, increasing=True)
    powers = np.arange(1, n_q + 1)
    partial = (xi[:, None] ** powers / powers) @ np.linalg.inv(V)
    column = np.full(n_w, -1)
    free = np.flatnonzero(np.asarray(fe.T[:, 1:].sum(axis=1)).ravel())
    column[free] = np.arange(free.size)
    blocks, element_shapes = [], []
    dofs = (2 * np.repeat(np.arange(n_el), n_q))[:, None] + np.arange(4)
    cols = column[dofs]
    for shape in (hermite_shape, hermite_shape_d, hermite_shape_dd):
        values = np.concatenate([shape(xi, L_e) for L_e in le])  # (n_el n_q, 4)
        element_shapes.append(values.reshape(n_el, n_q, 4))
        keep = cols >= 0
        rows = np.broadcast_to(np.arange(n_el * n_q)[:, None], dofs.shape)
        blocks.append(sp.csr_array((values[keep], (rows[keep], cols[keep])), shape=(n_el * n_q, free.size)))
    dof = {name: i - 1 for i, name in enumerate(fe.dof_names)}
    shapes = sp.vstack(blocks).tocsr()
    n_pts = n_el * n_q
    if n_pts <= _DENSE_INTEGRAL_POINTS:  # small: a dense product costs less than sparse dispatch, per step
        shapes = shapes.toarray()
    # ∫₀ˢ as one matrix: earlier elements whole (Gauss weights), the point's own element up to it
    element = np.repeat(np.arange(n_el), n_q)
    integral = None
    if n_pts <= _DENSE_INTEGRAL_POINTS:
        integral = np.zeros((n_pts + 1, n_pts))
        whole = (le[:, None] * w).ravel()
        integral[:n_pts] = np.where(element[None, :] < element[:, None], whole[None, :], 0.0)
        for k in range(n_el):
            integral[k * n_q:(k + 1) * n_q, k * n_q:(k + 1) * n_q] = le[k] * partial
        integral[n_pts] = whole
    return NonlinearModel(
        fe=fe,
        shapes=shapes,
        shapes_t=np.ascontiguousarray(shapes.T) if isinstance(shapes, np.ndarray) else shapes.T.tocsr(),
        integral=integral,
        s=(x[:-1, None] + le[:, None] * xi).ravel(),
        mass=(rho_a[:, None] * le[:, None] * w).ravel(),
        bending=(ei[:, None] * le[:, None] * w).ravel(),
        element_length=le,
        weights=w,
        partial=partial,
        root=dof["theta_0"],
        tip=dof[f"theta_{n_el}"],
        root_moment=np.asarray(fe.outputs["root_moment"][1:], dtype=float),
        spin_stiffness=_spin_stiffness(fe),
        slopes=np.array([i - 1 for i, name in enumerate(fe.dof_names) if name.startswith("theta_")]),
        element_dofs=column[2 * np.arange(n_el)[:, None] + np.arange(4)],
        element_shapes=np.stack(element_shapes),
    )


def _spin_stiffness(fe: FEModel) -> sp.csr_array:
    """``D = M_v − K_G`` in ``fe``'s elastic coordinates: the second-order terms of the spin.

    ``eᵀ M_v e = ∫ ρA v² + m_tip v_L²`` (the in-plane centrifugal softening) and
    ``K_G = ∫ P N'ᵀ N'`` with the centrifugal axial force per unit rate²
    ``P(x) = ∫ₓᴸ ρA s ds + m_tip L`` (the stiffening).
    """
    arm = fe.arm
    x, le, rho_a, _ = mesh_coordinates(arm)
    M_w, _, _, _, _ = assemble_w(arm)
    rotary = np.zeros(M_w.shape[0])
    rotary[1], rotary[-1] = arm.hub_inertia, arm.tip_inertia
    Mv_w = M_w - sp.diags_array(rotary)  # hub and tip inertia are rotary: no ∫ v² part
    pieces = rho_a * (x[1:] ** 2 - x[:-1] ** 2) / 2
    P_right = arm.tip_mass * arm.length + np.concatenate([np.cumsum(pieces[::-1])[::-1][1:], [0.0]])
    kg = np.array([element_geometric_stiffness(L_e, (p + r * (xr**2 - xl**2) / 2, -r * xl * L_e, -r * L_e**2 / 2))
                   for L_e, p, r, xl, xr in zip(le, P_right, rho_a, x[:-1], x[1:])])
    S = fe.T[:, 1:]
    return (S.T @ (Mv_w - scatter_elements(kg)) @ S).tocsr()


def _integrate(model: NonlinearModel, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``∫₀ˢ f`` at every point and to the tip, from ``f`` at the points; ``f`` shape (..., n_pts)."""
    le = model.element_length
    flat = f.reshape(-1, model.weights.size)  # one matrix product, not a stack of tiny ones (histories)
    whole = (flat @ model.weights).reshape(*f.shape[:-1], le.size) * le
    ends = np.cumsum(whole, axis=-1)
    inside = (flat @ model.partial.T).reshape(*f.shape[:-1], le.size, -1) * le[:, None]
    return ((ends - whole)[..., None] + inside).reshape(f.shape), ends[..., -1]


def _integrate_adjoint(model: NonlinearModel, d: np.ndarray, d_tip) -> np.ndarray:
    """Transpose of :func:`_integrate`: ``Σ d·∫₀ˢ f + d_tip ∫₀ᴸ f = Σ g·f``; returns ``g``, shape (..., n_pts)."""
    le = model.element_length
    d = d.reshape(*d.shape[:-1], le.size, -1)
    sums = d.sum(axis=-1)
    beyond = sums.sum(axis=-1, keepdims=True) - np.cumsum(sums, axis=-1) + np.asarray(d_tip)[..., None]
    g = (beyond[..., None] * model.weights + d @ model.partial) * le[:, None]
    return g.reshape(*d.shape[:-2], -1)


_SLOPE2_REFUSED = math.sin(SLOPE_REFUSED) ** 2
#: Up to this many points ``∫₀ˢ`` is one dense product (fewer array operations per step than a running sum).
_DENSE_INTEGRAL_POINTS = 800
#: Up to this many coordinates the linear step is dense (LAPACK getrs beats SuperLU's per-call cost).
_DENSE_LINEAR_DOF = 400


def _integral_columns(m: NonlinearModel, f: np.ndarray) -> np.ndarray:
    """``∫₀ˢ`` of the columns of ``f`` (n_pts, k) at every point, then to the tip: shape (n_pts + 1, k)."""
    if m.integral is not None:
        return m.integral @ f
    inside, tip = _integrate(m, f.T)
    return np.vstack([inside.T, tip[None, :]])


def _integral_adjoint_columns(m: NonlinearModel, d: np.ndarray) -> np.ndarray:
    """Transpose of :func:`_integral_columns`: ``d`` (n_pts + 1, k) -> (n_pts, k)."""
    if m.integral is not None:
        return m.integral.T @ d
    return _integrate_adjoint(m, d[:-1].T, d[-1]).T


def _slopes_in_range(vp: np.ndarray) -> bool:
    return bool(np.all(vp * vp < _SLOPE2_REFUSED))


class _Kinematics:
    """The arm's exact kinematics at one elastic state (``e, ė``): everything but the frame rate.

    ``p_φ = inertia · φ̇ + offset`` (linear in the rate), and :meth:`finish` gives the elastic
    momenta and forces for a rate.  The numpy reference of the stepper's CasADi residual
    (:func:`_residual_function`, tested equal to it), used for initial states and energies.
    """

    __slots__ = ("m", "n", "v", "vd", "X", "ud", "uL", "udL", "slope_factor", "rate_factor", "coef", "bend_slope",
                 "t0", "td0", "c0", "tL", "tdL", "cL", "inertia", "offset", "kb", "inv_c", "vpp", "slope2")

    def __init__(self, m: NonlinearModel, e: np.ndarray, ed: np.ndarray) -> None:
        arm = m.fe.arm
        n = m.n_points
        state = np.empty((e.size, 2))
        state[:, 0], state[:, 1] = e, ed
        Y = m.shapes @ state
        v, vp, vpp, vd, vpd = Y[:n, 0], Y[n:2 * n, 0], Y[2 * n:, 0], Y[:n, 1], Y[n:2 * n, 1]
        s2 = vp * vp
        # the points and the two end sections (their slopes enter the hub and tip inertia terms)
        self.slope2 = max(s2.max(initial=0.0), e[m.root] ** 2, e[m.tip] ** 2)
        if not self.slope2 < _SLOPE2_REFUSED:
            raise FloatingPointError("elastic slope out of range")
        c = np.sqrt(1 - s2)
        inv_c = 1 / c
        f = np.empty((n, 2))
        f[:, 0] = c - 1
        self.slope_factor = -vp * inv_c  # ∂√(1 − v'²)/∂v'
        f[:, 1] = self.slope_factor * vpd
        U = _integral_columns(m, f)
        self.X, self.ud = m.s + U[:n, 0], U[:n, 1]
        self.uL, self.udL = U[n, 0], U[n, 1]
        XL = m.length + self.uL
        self.v, self.vd, self.n, self.m = v, vd, n, m
        self.rate_factor = -vpd * inv_c**3  # ∂u̇'/∂v'
        self.kb = kb = m.bending * vpp * inv_c  # EI κ w
        self.inv_c, self.vpp = inv_c, vpp
        self.coef = coef = np.empty((3 * n, 2))
        coef[2 * n:, 0] = 0.0
        coef[2 * n:, 1] = -kb * inv_c
        self.bend_slope = kb * vpp * vp * inv_c**3
        self.t0, self.td0 = e[m.root], ed[m.root]
        self.tL, self.tdL = e[m.tip], ed[m.tip]
        self.c0, self.cL = math.sqrt(1 - self.t0**2), math.sqrt(1 - self.tL**2)
        mv = m.mass * v
        self.inertia = (float(m.mass @ (self.X * self.X) + mv @ v) + arm.tip_mass * XL * XL
                        + arm.hub_inertia + arm.tip_inertia)
        self.offset = (float(m.mass @ (self.X * vd) - mv @ self.ud) + arm.hub_inertia * self.td0 / self.c0
                       + arm.tip_inertia * self.tdL / self.cL)

    def finish(self, w: float) -> tuple[np.ndarray, np.ndarray]:
        """Elastic momenta ``∂T/∂ė`` and forces ``∂T/∂e − ∂V/∂e`` (no damping) at the frame rate ``w``."""
        m, n = self.m, self.n
        arm = m.fe.arm
        mass = m.mass
        mVx = mass * (self.ud - w * self.v)
        mVy = mass * (self.vd + w * self.X)
        d = np.empty((n + 1, 2))
        d[:n, 0], d[:n, 1] = mVx, w * mVy
        d[n, 0], d[n, 1] = arm.tip_mass * self.udL, arm.tip_mass * w * w * (m.length + self.uL)
        g = _integral_adjoint_columns(m, d)  # the foreshortening's adjoint: how ∫₀ˢ of each point's slope term is weighted
        coef = self.coef
        coef[:n, 0], coef[:n, 1] = mVy, -w * mVx
        coef[n:2 * n, 0] = self.slope_factor * g[:, 0]
        coef[n:2 * n, 1] = self.rate_factor * g[:, 0] + self.slope_factor * g[:, 1] - self.bend_slope
        out = m.shapes_t @ coef
        p_e, force = out[:, 0], out[:, 1]
        for inertia, i, t, td, ci in ((arm.hub_inertia, m.root, self.t0, self.td0, self.c0),
                                      (arm.tip_inertia, m.tip, self.tL, self.tdL, self.cL)):
            if inertia:
                rate = w + td / ci
                p_e[i] += inertia * rate / ci
                force[i] += inertia * rate * t * td / ci**3
        return p_e, force

    def strain_energy(self) -> float:
        return 0.5 * float(self.kb @ (self.vpp * self.inv_c))


def _damping_pattern(m: NonlinearModel) -> sp.csc_array:
    C = sp.csc_array(m.fe.C)
    C.eliminate_zeros()
    C.sort_indices()  # CasADi's column-compressed order
    return C


def _residual_data(m: NonlinearModel, h: float) -> tuple[np.ndarray, np.ndarray]:
    """The numbers :func:`_residual_function` reads: the arm's, and each element's (one column each).

    Returns
    -------
    arm : ndarray, shape (5 + nnz(C),)
        ``h, L, m_tip, I_hub, I_tip`` and the damping matrix's nonzeros.
    elements : ndarray, shape (n_col n_el,)
        Per element (column-major): the Hermite values of ``v, v', v''`` at its points (3 n_q × 4), ``ρA w``,
        ``EI w``, ``s`` at the points, its length, and the quadrature's ``partial`` (n_q²) and weights.
    """
    arm = m.fe.arm
    n_el, n_q = m.element_length.size, m.weights.size
    columns = np.hstack([
        m.element_shapes.transpose(1, 0, 3, 2).reshape(n_el, -1),  # per element: v, v', v'' blocks, column-major
        m.mass.reshape(n_el, n_q), m.bending.reshape(n_el, n_q), m.s.reshape(n_el, n_q), m.element_length[:, None],
        np.broadcast_to(m.partial.ravel(order="F"), (n_el, n_q * n_q)), np.broadcast_to(m.weights, (n_el, n_q)),
    ])
    return (np.concatenate([[h, m.length, arm.tip_mass, arm.hub_inertia, arm.tip_inertia], _damping_pattern(m).data]),
            np.ascontiguousarray(columns).ravel())


_RESIDUALS: dict = {}  # one function per structure, for the process


def _residual_function(m: NonlinearModel, backend: str = "auto", note=None) -> tuple:
    """The trapezoidal step's elastic residual as one CasADi function, compiled where possible.

    Arguments ``(x, z0, tau, arm, elements)``: the iterate ``e_{n+1}`` (n_e), the previous state
    ``z0 = [q, q̇, p, F]`` (4 n_dof), the held torque and :func:`_residual_data`.  Results ``(R, z1, info)``:
    the elastic rows' residual (n_e), the state the iterate implies (φ row solved exactly), and
    ``[max |R|, scale, max v'², inertia, u_L]`` with ``scale = 2 max |p_e + h/2 F_e| + h |τ|`` (Newton's
    tolerance is ``rtol · scale``), the arm's inertia about the hub and the tip's foreshortening (recorded
    with the state).  The same arithmetic as :class:`_Kinematics` (its check).  Only the mesh's structure
    is built in (every arm of the same mesh and damping pattern shares one function), and the elements
    are two loops (``mapaccum``: hub to tip for the foreshortening's running integral, tip to hub for its
    adjoint), so the time to compile it hardly grows with the mesh (0.30 s on 32 elements, 0.38 s on 256;
    straight-line code took 4.8 s and 114 s).  CasADi's
    virtual machine runs the expanded scalar graph (its faster form there).
    """
    C = _damping_pattern(m)
    key = (m.element_dofs.tobytes(), m.weights.size, C.indptr.tobytes(), C.indices.tobytes(), m.root, m.tip)
    if key not in _RESIDUALS:
        # named by its structure: libraries of two structures loaded side by side export different symbols
        name = f"flexctrl_nonlinear_residual_{hashlib.sha256(repr(key).encode()).hexdigest()[:12]}"
        _RESIDUALS[key] = _build_residual(name, m.element_dofs, m.weights.size, C, m.root, m.tip)
    function = _RESIDUALS[key]
    how = "casadi-vm (asked for)"
    if backend != "vm":
        built, how = compile_function(function, note)
        if how == "compiled":
            return built, how
        if backend == "compiled":
            raise RequestError(f"backend = 'compiled': the nonlinear residual could not be compiled: {how}")
    if (key, "expanded") not in _RESIDUALS:
        _RESIDUALS[key, "expanded"] = function.expand()
    return _RESIDUALS[key, "expanded"], how


def _element_kernels(n_q: int) -> tuple[ca.Function, ca.Function]:
    """One element's share of the residual, as the two passes along the arm need it.

    ``outward(acc, a, ȧ, column)``: its kinematics from its four nodal values ``a`` and rates; ``acc`` carries
    from the hub ``[u, u̇, Σ ρA(X² + v²), Σ ρA(X v̇ − v u̇), max v'²]`` (``u, u̇`` at the element's hub end,
    the sums over the elements before it), and the points' ``v, v̇, X, u̇``,
    slope and rate factors and bending terms go on to the second pass.  ``inward(acc, local, column, φ̇)``:
    its momenta and forces on its four nodal values; ``acc`` carries from the tip the foreshortening's
    adjoint (what lies beyond the element).  The formulas are :class:`_Kinematics`'s.
    """
    SX = ca.SX
    q = n_q
    column = SX.sym("column", 15 * q + 1 + q * q + q)
    at = 0

    def take(size):
        nonlocal at
        at += size
        return column[at - size:at]

    N, Nd, Ndd = (ca.reshape(take(4 * q), q, 4) for _ in range(3))
    mass, bending, s, le = take(q), take(q), take(q), take(1)
    partial, weights = ca.reshape(take(q * q), q, q), take(q)
    acc, a, ad = SX.sym("acc", 5), SX.sym("a", 4), SX.sym("ad", 4)
    v, vp, vpp, vd, vpd = ca.mtimes(N, a), ca.mtimes(Nd, a), ca.mtimes(Ndd, a), ca.mtimes(N, ad), ca.mtimes(Nd, ad)
    inv_c = 1 / ca.sqrt(1 - vp * vp)
    slope_factor = -vp * inv_c  # ∂√(1 − v'²)/∂v'
    f, fd = 1 / inv_c - 1, slope_factor * vpd
    X = s + acc[0] + le * ca.mtimes(partial, f)
    ud = acc[1] + le * ca.mtimes(partial, fd)
    kb = bending * vpp * inv_c  # EI κ w
    passed = ca.vertcat(acc[0] + le * ca.dot(weights, f), acc[1] + le * ca.dot(weights, fd),
                        acc[2] + ca.dot(mass, X * X + v * v), acc[3] + ca.dot(mass, X * vd - v * ud),
                        ca.fmax(acc[4], ca.mmax(vp * vp)))
    local = ca.vertcat(v, vd, X, ud, slope_factor, -vpd * inv_c**3, kb * inv_c, kb * vpp * vp * inv_c**3)
    outward = ca.Function("outward", [acc, a, ad, column], [passed, local])
    beyond, local, w = SX.sym("beyond", 2), SX.sym("local", 8 * q), SX.sym("w")
    v, vd, X, ud, slope_factor, rate_factor, bend, bend_slope = (local[k * q:(k + 1) * q] for k in range(8))
    mVx, mVy = mass * (ud - w * v), mass * (vd + w * X)
    g0 = le * (beyond[0] * weights + ca.mtimes(partial.T, mVx))
    g1 = le * (beyond[1] * weights + ca.mtimes(partial.T, w * mVy))
    momenta = ca.mtimes(N.T, mVy) + ca.mtimes(Nd.T, slope_factor * g0)
    forces = (ca.mtimes(N.T, -w * mVx) + ca.mtimes(Nd.T, rate_factor * g0 + slope_factor * g1 - bend_slope)
              - ca.mtimes(Ndd.T, bend))
    inward = ca.Function("inward", [beyond, local, column, w],
                         [beyond + ca.vertcat(ca.sum1(mVx), w * ca.sum1(mVy)), ca.vertcat(momenta, forces)])
    return outward, inward


def _build_residual(name: str, element_dofs: np.ndarray, n_q: int, C: sp.csc_array, root: int, tip: int
                    ) -> ca.Function:
    MX, SX = ca.MX, ca.SX
    n_el = element_dofs.shape[0]
    n_e = int(element_dofs.max()) + 1
    n = n_e + 1
    outward, inward = _element_kernels(n_q)
    rows, cols = np.nonzero(element_dofs.ravel()[:, None] == np.arange(n_e)[None, :])
    gather = ca.DM(sp.csc_matrix((np.ones(rows.size), (rows, cols)), shape=(4 * n_el, n_e)))  # e -> nodal values

    def unit(i):
        return ca.DM(sp.csc_matrix(([1.0], ([i], [0])), shape=(n_e, 1)))

    # C q̇ as straight-line code on C's pattern (nonzeros an argument)
    nonzeros, rate, rates = SX.sym("c", C.nnz), SX.sym("w"), SX.sym("ed", n_e)
    C_sx = SX(ca.Sparsity(n, n, C.indptr.tolist(), C.indices.tolist()), nonzeros)
    damping = ca.Function("damping", [nonzeros, rate, rates],
                          [ca.densify(C_sx[0, 0]), ca.densify(ca.mtimes(C_sx, ca.vertcat(rate, rates)))])
    x, z0, tau = MX.sym("x", n_e), MX.sym("z0", 4 * n), MX.sym("tau")
    arm = MX.sym("arm", 5 + C.nnz)
    columns = MX.sym("elements", outward.size1_in(3), n_el)
    h, L, tip_mass, hub_inertia, tip_inertia = (arm[k] for k in range(5))
    q0, qd0, p0, F0 = (z0[k * n:(k + 1) * n] for k in range(4))
    hh = h / 2
    known = p0 + hh * F0
    known_e = known[1:] + unit(root) * (hh * tau / ca.sqrt(1 - q0[1 + root] ** 2))
    e, ed = x, (2 / h) * (x - q0[1:]) - qd0[1:]
    passed, local = outward.mapaccum("outward_pass", n_el)(
        MX.zeros(5), ca.reshape(ca.mtimes(gather, e), 4, n_el), ca.reshape(ca.mtimes(gather, ed), 4, n_el), columns)
    uL, udL, inertia, offset, slope2 = (passed[k, -1] for k in range(5))
    XL = L + uL
    t0, td0, tL, tdL = e[root], ed[root], e[tip], ed[tip]
    c0, cL = ca.sqrt(1 - t0**2), ca.sqrt(1 - tL**2)
    inertia = inertia + tip_mass * XL * XL + hub_inertia + tip_inertia
    offset = offset + hub_inertia * td0 / c0 + tip_inertia * tdL / cL
    C00, Ced = damping(arm[5:], 0, ed)
    w = (known[0] + h * tau - offset - hh * Ced[0]) / (inertia + hh * C00)  # the φ row, exactly
    _, Cqd = damping(arm[5:], w, ed)
    back = list(range(n_el - 1, -1, -1))
    _, nodal = inward.mapaccum("inward_pass", n_el)(
        ca.vertcat(tip_mass * udL, tip_mass * w * w * XL), local[:, back], columns[:, back], ca.repmat(w, 1, n_el))
    nodal = nodal[:, back]
    rate0, rateL = w + td0 / c0, w + tdL / cL
    p_e = (ca.mtimes(gather.T, ca.vec(nodal[:4, :])) + unit(root) * (hub_inertia * rate0 / c0)
           + unit(tip) * (tip_inertia * rateL / cL))
    F_e = (ca.mtimes(gather.T, ca.vec(nodal[4:, :])) + unit(root) * (hub_inertia * rate0 * t0 * td0 / c0**3)
           + unit(tip) * (tip_inertia * rateL * tL * tdL / cL**3) - Cqd[1:])
    R = p_e - hh * F_e - known_e - unit(root) * (hh * tau / c0)
    z1 = ca.vertcat(q0[0] + hh * (qd0[0] + w), e, w, ed, inertia * w + offset, p_e, -Cqd[0], F_e)
    slope2 = ca.fmax(slope2, ca.fmax(t0**2, tL**2))  # the end sections too (c0, cL)
    info = ca.vertcat(ca.mmax(ca.fabs(R)), 2 * ca.mmax(ca.fabs(known_e)) + h * ca.fabs(tau), slope2, inertia, uL)
    return ca.Function(name, [x, z0, tau, arm, columns],
                       [ca.densify(R), ca.densify(z1), ca.densify(info)])  # dense: the caller's arrays are read whole


def _dense_terms(m: NonlinearModel, e: np.ndarray, ed: np.ndarray, w: float) -> dict:
    """``M(q)``, the elastic tangent stiffness ``K_t(e)``, the bending force ``∂V/∂e`` and the
    velocity-dependent inertia forces, dense (for Jacobians and the continuous equations)."""
    arm = m.fe.arm
    N, Nd, Ndd = m.dense_rows
    v, vp, vpp, vd, vpd = N @ e, Nd @ e, Ndd @ e, N @ ed, Nd @ ed
    c = np.sqrt(1 - vp * vp)
    (u, ud, udd), (uL, udL, uddL) = _integrate(m, np.stack([c - 1, -vp * vpd / c, -vpd * vpd / c**3]))
    X = m.s + u
    G, GL = _integrate(m, ((-vp / c)[:, None] * Nd).T)  # ∂u/∂e at the points (n_e, n_pts) and the tip
    Jx, Jy = np.column_stack([-v, G.T]), np.column_stack([X, N])
    M = (Jx.T * m.mass) @ Jx + (Jy.T * m.mass) @ Jy
    # velocity-dependent parts of the frame-component accelerations (J̇ q̇ and the frame's rotation)
    bx, by = udd - 2 * w * vd - w * w * X, 2 * w * ud - w * w * v
    inertia_force = Jx.T @ (m.mass * bx) + Jy.T @ (m.mass * by)
    XL = arm.length + uL
    jx, jy = np.concatenate([[0.0], GL]), np.zeros(M.shape[0])
    jy[0] = XL
    M += arm.tip_mass * (np.outer(jx, jx) + np.outer(jy, jy))
    inertia_force += arm.tip_mass * (jx * (uddL - w * w * XL) + jy * (2 * w * udL))
    for inertia, i in ((arm.hub_inertia, m.root), (arm.tip_inertia, m.tip)):
        if inertia:
            t, td = e[i], ed[i]
            ci = math.sqrt(1 - t * t)
            j = np.zeros(M.shape[0])
            j[0], j[1 + i] = 1.0, 1 / ci
            M += inertia * np.outer(j, j)
            inertia_force += inertia * j * (t * td * td / ci**3)
    kappa = vpp / c
    a = Ndd / c[:, None] + (vpp * vp / c**3)[:, None] * Nd  # ∂κ/∂e
    cross = (Ndd.T * (m.bending * kappa * vp / c**3)) @ Nd
    K_t = ((a.T * m.bending) @ a + cross + cross.T
           + (Nd.T * (m.bending * kappa * vpp * (1 / c**3 + 3 * vp**2 / c**5))) @ Nd)
    return {"M": M, "K_t": K_t, "bending": a.T @ (m.bending * kappa), "inertia_force": inertia_force,
            "root_cos": math.sqrt(1 - e[m.root] ** 2)}


def nonlinear_outputs(model: NonlinearModel, phi: np.ndarray, e: np.ndarray,
                      tip_shortening: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Outputs of :data:`NONLINEAR_OUTPUTS`, exact at any angle.

    Parameters
    ----------
    model : NonlinearModel
    phi : ndarray, shape (n_t,)
        Frame angle [rad].
    e : ndarray, shape (n_e, n_t)
        Elastic coordinates.
    tip_shortening : ndarray, shape (n_t,), optional
        The tip's foreshortening ``u_L = ∫₀ᴸ (√(1 − v'²) − 1) ds`` [m] where known (a stepper records it);
        computed from ``e`` otherwise.

    Returns
    -------
    dict of str to ndarray, shape (n_t,)
    """
    L = model.fe.arm.length
    n = model.n_points
    uL = tip_shortening
    if uL is None:
        vp = (model.sparse_shapes[n:2 * n] @ e).T  # (n_t, n_pts)
        _, uL = _integrate(model, np.sqrt(np.clip(1 - vp * vp, 0.0, None)) - 1)
    theta0 = np.arcsin(np.clip(e[model.root], -1.0, 1.0))
    X, Y = L + uL, np.zeros_like(uL)  # chord frame: v(L) = 0
    chord = phi + np.arctan2(Y, X)
    c, s = np.cos(phi), np.sin(phi)
    return {
        "hub_angle": phi + theta0,
        "chord_angle": chord,
        "tip_position": L * chord,
        "tip_deflection": -np.sin(theta0) * X + np.cos(theta0) * Y,
        "root_moment": (model.root_moment @ e) / np.cos(theta0),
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
        Configuration-dependent mass matrix ``∫ ρA Jᵀ J`` (+ hub, tip).
    f : ndarray, shape (n_dof,)
        Generalised forces: torque, damping, bending, centrifugal and Coriolis (``f = Q τ − C q̇ +
        ∂T/∂q − ∂V/∂q − Ṁ q̇``).
    """
    fe = model.fe
    if not _slopes_in_range(model.shapes[model.n_points:2 * model.n_points] @ q[1:]):
        raise RequestError(f"q: elastic slope beyond sin({SLOPE_REFUSED:g} rad): outside the model's range")
    d = _dense_terms(model, q[1:], qd[1:], qd[0])
    f = -d["inertia_force"]
    f[0] += tau
    f[1 + model.root] += tau / d["root_cos"]
    f[1:] -= d["bending"]
    if fe.C is not None:
        f = f - fe.C @ qd
    return d["M"], f
@dataclass(frozen=True, eq=False)
class NonlinearResult(SimulationResult):
    """A nonlinear run: :class:`flexctrl.SimulationResult` plus its checks.

    ``y`` holds :data:`NONLINEAR_OUTPUTS`; ``u`` the torque held over each step
    (interval means).  ``method`` is ``"nonlinear"`` (``"linear"`` for the
    same scheme on the linear model), ``scheme`` ``"trapezoidal"``.

    Attributes
    ----------
    momentum : ndarray, shape (n_t,)
        Angular momentum about the hub, ``p_φ = ∂T/∂φ̇`` [N m s], as each step's φ row carried it (equal to
        its value recomputed from the states to round-off; the tests do that).
    impulse : ndarray, shape (n_t,)
        ``∫₀ᵗ τ dt`` of the held torque [N m s].
    hub_rate : ndarray, shape (n_t,)
        Shaft rate [rad/s].
    newton_iterations : int
        Total Newton iterations.
    backend : str
        How the residual was evaluated (:attr:`NonlinearStepper.backend`).
    linearity : mapping or None
        :func:`linearity_verdict` against the linear model under the same input and scheme
        (``peak_rate_rad_s``: the largest rotation rate of the arm as a whole, angular momentum
        over the arm's current inertia about the hub; smooth, unlike the shaft rate).
    linear : mapping of str to ndarray or None
        That linear run's outputs.
    """

    momentum: np.ndarray
    impulse: np.ndarray
    hub_rate: np.ndarray
    newton_iterations: int
    backend: str
    linearity: Mapping | None
    linear: Mapping[str, np.ndarray] | None

    def summary(self) -> dict:
        """The linear run's summary keys plus ``tip_x_final``, ``tip_y_final``, ``newton_iterations``,
        ``nonlinear_backend`` and ``linearity``."""
        out = super().summary()
        out["tip_x_final"] = float(self.y["tip_x"][-1])
        out["tip_y_final"] = float(self.y["tip_y"][-1])
        out["newton_iterations"] = self.newton_iterations
        out["nonlinear_backend"] = self.backend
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

    Each Newton iterate is one call of the step's residual, a CasADi function
    (:func:`_residual_function`): machine code where a C compiler is found
    (built once per mesh and cached, :mod:`flexctrl._compiled`), else CasADi's
    virtual machine.  Both are the arithmetic of :class:`_Kinematics` to round-off.

    Parameters
    ----------
    model : NonlinearModel
    dt : float
        Step [s].
    linear : bool
        The linear FE model (``M, C, K, B`` at rest) under the same scheme instead.
    q0, qd0 : array_like, shape (n_dof,), optional
        Initial coordinates and rates (default rest).
    max_iterations : int
        Newton iterations per step before :class:`NewtonError`.
    rtol : float
        Newton's tolerance on the elastic momentum residual, relative to the momenta in play (the φ row
        is solved exactly whatever it is).
    backend : {"auto", "compiled", "vm"}
        How the residual is evaluated: compiled if possible (``"auto"``), compiled or an error
        (``"compiled"``), or always CasADi's virtual machine (``"vm"``).
    note : callable, optional
        Called with one line before a compilation (0.3 s, once per mesh and machine).

    Attributes
    ----------
    q, qd, p, F : ndarray, shape (n_dof,)
        Coordinates, rates, momenta ``∂T/∂q̇`` and forces ``∂T/∂q − ∂V/∂q − C q̇`` now (views of one array,
        updated in place).
    backend : str
        ``"compiled"``, ``"casadi-vm (<why>)"`` or ``"linear"``.
    recorded : ndarray, shape (3,)
        What the residual computed beside the present state: ``max v'²``, the inertia about the hub
        [kg m²] and the tip's foreshortening ``u_L`` [m].
    """

    def __init__(self, model: NonlinearModel, dt: float, *, linear: bool = False,
                 q0: np.ndarray | None = None, qd0: np.ndarray | None = None, max_iterations: int = 25,
                 rtol: float = 1e-8, backend: str = "auto", note: Callable[[str], None] | None = None) -> None:
        fe = model.fe
        if fe.C is None:
            raise RequestError("nonlinear model: modal damping ([damping] modal_ratio) is defined on the linear "
                             "modes; expected rayleigh damping or none")
        if not (math.isfinite(dt) and dt > 0):
            raise RequestError(f"dt = {dt!r}: expected a finite time > 0 [s]")
        if isinstance(rtol, bool) or not (isinstance(rtol, numbers.Real) and 0 < rtol < 1):
            raise RequestError(f"rtol = {rtol!r}: expected a relative tolerance in (0, 1)")
        if backend not in ("auto", "compiled", "vm"):
            raise RequestError(f"backend = {backend!r}: expected 'auto', 'compiled' or 'vm'")
        self.model, self.h, self.linear, self.max_iterations = model, float(dt), linear, max_iterations
        self.rtol = float(rtol)
        n = fe.n_dof
        q0, qd0 = initial_conditions(n, q0, qd0)
        self.z = np.zeros(4 * n)
        self.q, self.qd, self.p, self.F = (self.z[k * n:(k + 1) * n] for k in range(4))
        self.q[:], self.qd[:] = q0, qd0
        self.t = 0.0
        self.iterations = 0
        self.factorisations = 0
        h = self.h
        # the linear step (the linear run, and the nonlinear predictor); dense where that is cheaper per call
        A = ((2 / h) * fe.M + fe.C + (h / 2) * fe.K).tocsc()
        if n <= _DENSE_LINEAR_DOF:
            # q_{n+1} − q_n = A⁻¹ (2 M q̇_n − h K q_n + h B τ): one product with [q, q̇] and the torque's column
            lu = la.lu_factor(A.toarray())
            self._advance = la.lu_solve(lu, np.hstack([-h * fe.K.toarray(), 2 * fe.M.toarray()]))
            self._advance_torque = la.lu_solve(lu, h * np.asarray(fe.B, dtype=float))
        else:
            self._advance, solve = None, spla.splu(A).solve
            self._solve_linear = lambda tau: solve(2 * (fe.M @ self.qd) - h * (fe.K @ self.q) + (h * tau) * fe.B)
        if linear:
            self.p[:] = fe.M @ self.qd
            self.backend = "linear"
            self._info = np.full(5, np.nan)  # nothing recorded beyond the state
            return
        try:
            kin = _Kinematics(model, self.q[1:], self.qd[1:])
        except FloatingPointError:
            raise RequestError(f"q0: elastic slope beyond sin({SLOPE_REFUSED:g} rad): outside the model's range") from None
        p_e, force = kin.finish(self.qd[0])
        self.p[:] = np.concatenate([[kin.inertia * self.qd[0] + kin.offset], p_e])
        self.F[:] = -(fe.C @ self.qd)
        self.F[1:] += force
        function, self.backend = _residual_function(model, backend, note)
        # the residual reads and writes these arrays in place (no per-call conversion)
        self._x, self._tau = np.empty(n - 1), np.zeros(1)
        self._data = _residual_data(model, h)
        self._R, self._z1, self._info = np.empty(n - 1), np.empty(4 * n), np.empty(5)
        self._info[2:] = kin.slope2, kin.inertia, kin.uL  # what a step records, for the initial state
        self._buffer, self._evaluate = function.buffer()
        for k, a in enumerate((self._x, self.z, self._tau, *self._data)):
            self._buffer.set_arg(k, memoryview(a))
        for k, a in enumerate((self._R, self._z1, self._info)):
            self._buffer.set_res(k, memoryview(a))
        # predictor: the linear model's step from the present state plus the nonlinear model's last
        # departure from it (the top modes the step rings are near-linear; the departure changes little)
        self._departure = np.zeros(n - 1)
        self.C = fe.C.toarray()
        self._spin_stiffness = model.spin_stiffness.toarray()  # densified once, not at every refactoring
        self._lu, self._age = None, 0

    def _fail(self, what: str, residual: float) -> NewtonError:
        return NewtonError(f"nonlinear step at t = {self.t:.6g} s: Newton did not converge ({what}; momentum "
                           f"residual {residual:.3g} N m s); use a smaller --dt (now {self.h:g} s)")

    def _factor(self, e: np.ndarray, ed: np.ndarray, w: float) -> None:
        """Newton's matrix on the elastic rows, φ condensed (its row is solved exactly)."""
        h = self.h
        d = _dense_terms(self.model, e, ed, w)
        J = (2 / h) * d["M"] + self.C
        J[1:, 1:] += (h / 2) * (d["K_t"] - w * w * self._spin_stiffness)
        S = J[1:, 1:] - np.outer(J[1:, 0], J[0, 1:]) / J[0, 0]
        self._lu = la.lu_factor(S, check_finite=False)
        self._getrs = la.get_lapack_funcs("getrs", (self._lu[0],))
        self._age = 0
        self.factorisations += 1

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
            Frame angle [rad] and rate [rad/s].
        e, ed : ndarray, shape (n_steps, n_e)
            Elastic coordinates and rates.
        p : ndarray, shape (n_steps,)
            Angular momentum about the hub [N m s].
        recorded : ndarray, shape (n_steps, 3)
            The largest squared elastic slope ``max v'²`` at the points, the arm's inertia about the hub
            [kg m²] and the tip's foreshortening ``u_L`` [m] (NaN for the linear model); all None without
            ``record``.

        Raises
        ------
        NewtonError
            Newton did not converge, the iterate left the model's range, or the state stopped being finite.
        """
        tau = np.asarray(tau, dtype=float)
        n, n_dof = tau.size, self.q.size
        if record:
            states = np.empty((n, 2 * n_dof + 1))  # q, q̇, p_φ: the z array's head
            recorded = np.full((n, 3), np.nan)
        if not np.all(np.isfinite(tau)):
            k = int(np.argmax(~np.isfinite(tau)))
            raise RequestError(f"torque at t = {self.t + k * self.h:.6g} s is {float(tau[k])}: expected a finite torque [N m]")
        step, z, q = (self._step_linear if self.linear else self._step), self.z, self.q
        for k in range(n):
            step(float(tau[k]))
            if not math.isfinite(q.sum()):
                raise self._fail("the state is not finite", math.inf)
            self.t += self.h
            if record:
                states[k] = z[:2 * n_dof + 1]
                if not self.linear:
                    recorded[k] = self.recorded
        if not record:
            return None
        return (states[:, 0], states[:, n_dof], states[:, 1:n_dof], states[:, n_dof + 1:2 * n_dof],
                states[:, 2 * n_dof], recorded)

    def _linear_step(self, tau: float) -> np.ndarray:
        """The linear FE model's trapezoidal step from the present state: ``q_{n+1} − q_n``."""
        # solved for the increment: its round-off is relative to the step, not to the (large) angle
        if self._advance is None:
            return self._solve_linear(tau)
        return self._advance @ self.z[:2 * self.q.size] + tau * self._advance_torque

    def _step_linear(self, tau: float) -> None:
        dq = self._linear_step(tau)
        self.qd[:] = (2 / self.h) * dq - self.qd
        self.q[:] += dq
        self.p[:] = self.model.fe.M @ self.qd
        self.iterations += 1

    def _step(self, tau: float) -> None:
        self._tau[0] = tau
        x, info, z1 = self._x, self._info, self._z1
        e_linear = self.q[1:] + self._linear_step(tau)[1:]
        np.add(e_linear, self._departure, out=x)
        previous = math.inf
        self._age += 1
        if self._age > _REFACTOR_AGE:
            self._lu = None
        n = self.q.size
        for it in range(self.max_iterations):
            self._evaluate()
            size = info[0]
            # CasADi's max skips NaN (a NaN iterate would show slope 0 and, compiled, max |R| = −inf)
            if not (info[2] < _SLOPE2_REFUSED and math.isfinite(size)):
                raise self._out_of_range()
            if size <= self.rtol * info[1] or size == 0.0:
                break
            if self._lu is None or size > _REFACTOR * previous:
                self._factor(x, z1[n + 1:2 * n], z1[n])
            previous = size
            x -= self._getrs(*self._lu, self._R)[0]  # lu_solve without its per-call checks
        else:
            raise self._fail(f"{self.max_iterations} iterations", previous)
        if not math.isfinite(z1.sum()):  # a partly NaN iterate: its NaN rows are skipped by the max above
            raise self._out_of_range()
        self.iterations += it + 1
        np.subtract(x, e_linear, out=self._departure)
        self.z[:] = z1

    @property
    def recorded(self) -> np.ndarray:
        """``[max v'², inertia about the hub, u_L]`` of the present state, shape (3,) (a view; NaN if linear)."""
        return self._info[2:]

    def _out_of_range(self) -> NewtonError:
        return NewtonError(f"nonlinear run left the model's range at t = {self.t:.6g} s: elastic slope beyond "
                           f"{SLOPE_REFUSED:g} rad from the frame (the coordinates need |v'| < 1): the motion is too "
                           f"violent or the step diverged; use a smaller --dt (now {self.h:g} s) or less torque")


def _energies(model: NonlinearModel, q: np.ndarray, qd: np.ndarray, u_held, shaft, linear: bool):
    fe = model.fe
    if linear:
        kinetic = 0.5 * np.sum(qd * (fe.M @ qd), axis=0)
        strain = 0.5 * np.sum(q * (fe.K @ q), axis=0)
    else:
        kinetic, strain = np.empty(q.shape[1]), np.empty(q.shape[1])
        for k in range(q.shape[1]):
            kin = _Kinematics(model, q[1:, k], qd[1:, k])
            p_e, _ = kin.finish(qd[0, k])
            kinetic[k] = 0.5 * ((kin.inertia * qd[0, k] + kin.offset) * qd[0, k] + p_e @ qd[1:, k])
            strain[k] = kin.strain_energy()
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
    rtol: float = 1e-8,
    backend: str = "auto",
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
        Initial coordinates and rates (default rest), in the coordinates of ``model``'s frame (a
        tangent-frame file's are mapped to the referee's chord frame by the FE models' exact linear
        relation, i.e. as small deflections; a :class:`NonlinearModel` takes chord coordinates).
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
    rtol : float
        Newton's relative tolerance (:class:`NonlinearStepper`).
    backend : {"auto", "compiled", "vm"}
        How each Newton iterate's residual is evaluated (:class:`NonlinearStepper`).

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
    q0, qd0 = _chord_initial_conditions(model, nl, q0, qd0)
    outputs = list(outputs)
    unknown = [n for n in outputs if n not in NONLINEAR_OUTPUTS]
    if unknown:
        raise RequestError(f"output {unknown[0]!r}: expected one of {', '.join(NONLINEAR_OUTPUTS)}")
    t = time_grid(t_end, dt)
    h = float(t[1] - t[0])
    u = sample_torque(torque, t, rule="interval")
    start = time.perf_counter()
    stepper = NonlinearStepper(nl, h, linear=linear, q0=q0, qd0=qd0, rtol=rtol, backend=backend,
                               note=(lambda line: print(f"nonlinear: {line}", file=sys.stderr, flush=True))
                               if progress else None)
    stepper_q0, stepper_qd0 = stepper.q.copy(), stepper.qd.copy()
    tick = Progress(progress, u.size - 1, "nonlinear" if not linear else "linear")
    chunk = max(1, (u.size - 1) // 10)
    # copies: the stepper updates its state in place
    pieces = [(stepper.q[:1].copy(), stepper.qd[:1].copy(), stepper.q[None, 1:].copy(), stepper.qd[None, 1:].copy(),
               stepper.p[:1].copy(), stepper.recorded[None].copy())]
    for s in range(0, u.size - 1, chunk):
        pieces.append(stepper.run(u[s:min(s + chunk, u.size - 1)]))
        tick(min(s + chunk, u.size - 1))
    phi, omega = np.concatenate([p[0] for p in pieces]), np.concatenate([p[1] for p in pieces])
    p_carried = np.concatenate([p[4] for p in pieces])
    e = np.concatenate([p[2] for p in pieces]).T
    ed = np.concatenate([p[3] for p in pieces]).T
    slope2, inertia, tip_shortening = np.concatenate([p[5] for p in pieces]).T
    wall = time.perf_counter() - start
    fe = nl.fe
    if linear:
        q = np.vstack([phi, e])
        y_all = dict(zip(OUTPUTS, fe.output_matrix() @ q))
        c, s_ = np.cos(phi), np.sin(phi)
        y_all |= {"tip_x": fe.arm.length * c, "tip_y": fe.arm.length * s_}  # chord frame: v(L) = 0
        slope = float(np.max(np.abs(e[nl.slopes]))) if nl.slopes.size else 0.0
        if slope > SLOPE_REFUSED:  # the linear model has no range, but a diverged run is reported as one
            k = int(np.argmax(np.max(np.abs(e[nl.slopes]), axis=0) > SLOPE_REFUSED))
            raise NewtonError(f"linear run left the range of small slopes at t = {t[k]:.6g} s: elastic slope "
                              f"{slope:.3g} (expected below {SLOPE_REFUSED:g}): the motion is too violent or "
                              f"diverged; use a smaller --dt (now {h:g} s) or less torque")
        momentum = np.asarray(fe.M[[0]] @ np.vstack([omega, ed])).ravel()
        hub_rate = omega + ed[nl.root]
        inertia = np.full(phi.size, fe.M[0, 0])
    else:
        y_all = nonlinear_outputs(nl, phi, e, tip_shortening)
        slope = float(np.arcsin(np.sqrt(slope2.max())))  # at every point, from each step's residual
        momentum = p_carried  # the φ row's p_φ (tests recompute it from q, q̇ with _Kinematics)
        hub_rate = omega + ed[nl.root] / np.sqrt(1 - e[nl.root] ** 2)  # d/dt (φ + asin v'(0))
    impulse = np.concatenate([[0.0], np.cumsum(h * fe.B[0] * u[:-1])]) + momentum[0]
    verdict = linear_y = None
    if linearity and not linear:
        lin = simulate_nonlinear(nl, u, t[-1], h, q0=q0, qd0=qd0, linear=True, linearity=False)
        linear_y = MappingProxyType(dict(lin.y))
        verdict = MappingProxyType(linearity_verdict(y_all, lin.y, float(np.max(np.abs(p_carried / inertia))), slope))
    energies = None
    if energy:
        energies = MappingProxyType(_energies(nl, np.vstack([phi, e]), np.vstack([omega, ed]), u,
                                              y_all["hub_angle"], linear))
    return NonlinearResult(
        t=t,
        u=u,
        y=MappingProxyType({n: y_all[n] for n in outputs}),
        rigid_angle=zoh_free_mode(u / fe.hub_axis_inertia, h, float(fe.outputs["hub_angle"] @ stepper_q0),
                                   float(fe.outputs["hub_angle"] @ stepper_qd0))[0],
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
        backend=stepper.backend,
        linearity=verdict,
        linear=linear_y,
    )


def _chord_initial_conditions(model, nl: NonlinearModel, q0, qd0):
    """``q0, qd0`` given in ``model``'s own frame, in the referee's chord coordinates."""
    if q0 is None and qd0 is None or isinstance(model, NonlinearModel):
        return q0, qd0
    own = model if isinstance(model, FEModel) else None
    if (own.frame if own is not None else model.frame) == "chord":
        return q0, qd0
    own = own if own is not None else assemble(model)
    q0, qd0 = initial_conditions(own.n_dof, q0, qd0)
    R = np.linalg.lstsq(nl.fe.T.toarray(), own.T.toarray(), rcond=None)[0]  # q_chord = R q_own (same W)
    return R @ q0, R @ qd0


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

    #: Sample by sample only (:class:`flexctrl.closed_loop.SampledPlant`).
    supports_blocks = False

    @property
    def extra_outputs(self) -> dict[str, np.ndarray]:
        """The inertial tip ``tip_x``, ``tip_y`` after each step, with the start [m] (after :meth:`run_held`)."""
        return getattr(self, "tip", {})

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
        return self.stepper.q.copy(), self.stepper.qd.copy()  # the stepper updates its state in place

    def output(self) -> np.ndarray:
        """Every row now (accelerations under the torque held before now)."""
        q, qd = self._state()
        y = self.G[0] @ q + self.G[1] @ qd
        if self.needs_acceleration:
            M, f = equations_of_motion(self.nl, q, qd, self.u)
            y += self.G[2] @ np.linalg.solve(M, f)
        exact = nonlinear_outputs(self.nl, q[:1], q[1:, None], self.stepper.recorded[2:].copy())  # u_L recorded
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
            raise RequestError("energy: the closed-loop energy balance is for the linear model; the nonlinear "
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
        e = np.concatenate([p[2] for p in pieces]).T
        y = np.empty((len(self.names), phi.size))
        exact = nonlinear_outputs(self.nl, phi, e, np.concatenate([p[5][:, 2] for p in pieces]))
        y[:n_out] = [exact[n] for n in self.names[:n_out]]
        y[rows] = np.repeat(held, n_steps, axis=1)
        L = self.nl.fe.arm.length
        #: the inertial tip after each step, with the start: columns the linear loop does not have
        self.tip = {name: np.concatenate([[start], exact[name]]) for name, start in (("tip_x", L), ("tip_y", 0.0))}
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
        raise RequestError(f"spin = {spin!r}: expected a finite hub rate >= 0 [rad/s]")
    arm = model.arm if isinstance(model, FEModel) else model
    fe = assemble(dataclasses.replace(arm, frame="tangent"))
    K = fe.K[1:, 1:] - spin**2 * _spin_stiffness(fe)
    lam = la.eigh(K.toarray(), fe.M[1:, 1:].toarray(), eigvals_only=True)
    if lam[0] <= 0:
        raise RequestError(f"spin = {spin!r}: the arm has no stable in-plane equilibrium at this rate "
                         f"(lowest eigenvalue {lam[0]:.3g} 1/s²)")
    return np.sqrt(lam[: n_modes or lam.size])
