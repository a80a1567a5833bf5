"""The arm at any angle and any deflection: exact planar kinematics in a floating chord frame.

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

Outputs at any angle (:func:`nonlinear_outputs`): ``hub_angle = ψ`` (φ is
continuous, so unwrapped), ``chord_angle = φ + atan2(v_L, L + u_L)``,
``tip_position = L × chord_angle``, ``tip_deflection`` (signed distance of the
tip from the line through the hub along the shaft), ``root_moment = EI κ(0)``
and the inertial tip position ``tip_x, tip_y`` (rest ``(L, 0)``).

Here: the model sampled at its Gauss points (:class:`NonlinearModel`), its
kinematics and energies at one state (:class:`Kinematics`, the numpy reference
of the stepper's CasADi residual in :mod:`flexctrl.nl_residual`), the mass
matrix and tangent stiffness dense (:func:`dense_terms`) and element by element
for Newton's matrix (:func:`newton_terms`: 5 ms against 87 ms on 256 elements,
~0.2 ms against 0.46 ms on 32, equal to round-off), the
continuous equations (:func:`equations_of_motion`), the outputs, and the
linearisation about a steady spin (:func:`spinning_frequencies`).  Time
stepping is :mod:`flexctrl.nl_stepper`; the runs, :mod:`flexctrl.nonlinear`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp

from .elements import element_geometric_stiffness, hermite_shape, hermite_shape_d, hermite_shape_dd
from ._validate import whole_number
from .errors import RequestError
from .fe import OUTPUTS, FEModel, assemble, assemble_w, mesh_coordinates, modal_damping_matrix, scatter_elements
from .model import Arm

__all__ = [
    "NONLINEAR_OUTPUTS",
    "SLOPE2_REFUSED",
    "SLOPE_LIMIT",
    "SLOPE_REFUSED",
    "SPIN_STRAIN_LIMIT",
    "Kinematics",
    "NonlinearModel",
    "dense_terms",
    "equations_of_motion",
    "newton_terms",
    "nonlinear_model",
    "nonlinear_outputs",
    "spinning_frequencies",
]

#: Outputs of a nonlinear run: the linear model's plus the inertial tip position.
NONLINEAR_OUTPUTS = (*OUTPUTS, "tip_x", "tip_y")
#: Largest elastic rotation [rad] (asin v', relative to the frame) at which the referee is called valid:
#: beyond it the coordinates near their limit (v' → 1 at 90°) and Newton needs ever smaller steps.
SLOPE_LIMIT = 1.0
#: Beyond this elastic rotation [rad] a run is refused as outside the model (or diverged).
SLOPE_REFUSED = 1.4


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

    @functools.cached_property  # every refactoring of Newton's matrix (newton_terms); made once, with the model
    def _assembly(self) -> _ElementAssembly:
        return _element_assembly(self)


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
    if fe.C is None:  # modal damping: its constant matrix at rest (modal_damping_matrix says why)
        fe = dataclasses.replace(fe, C=modal_damping_matrix(fe))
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


#: ``sin² SLOPE_REFUSED``: the largest ``v'²`` a state may have.
SLOPE2_REFUSED = math.sin(SLOPE_REFUSED) ** 2
#: Up to this many points ``∫₀ˢ`` is one dense product (fewer array operations per step than a running sum).
_DENSE_INTEGRAL_POINTS = 800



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
    return bool(np.all(vp * vp < SLOPE2_REFUSED))


class Kinematics:
    """The arm's exact kinematics at one elastic state (``e, ė``): everything but the frame rate.

    ``p_φ = inertia · φ̇ + offset`` (linear in the rate), and :meth:`finish` gives the elastic
    momenta and forces for a rate.  The numpy reference of the stepper's CasADi residual
    (:func:`flexctrl.nl_residual.residual_function`, tested equal to it), used for initial states and energies.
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
        if not self.slope2 < SLOPE2_REFUSED:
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


def dense_terms(m: NonlinearModel, e: np.ndarray, ed: np.ndarray, w: float) -> dict:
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


@dataclass(frozen=True)
class _ElementAssembly:
    """What :func:`newton_terms` reads per element, made once per model (index arrays and constant parts)."""

    shapes: np.ndarray  # (n_el, 3 n_q, 4): v, v', v'' at the element's points from its four nodal values
    dofs: np.ndarray  # (n_el, 4): index in e, n_e where the frame fixes the value (a dummy row and column)
    blocks: np.ndarray  # (n_el 16,): flat index of each element block entry in the (n_e + 1)² matrix
    rows: np.ndarray  # (n_el 4,): flat index of each element's nodal values in an (n_el, n_e + 1) array
    inboard: np.ndarray  # (n_el, n_el): 1 where the column's element is inboard of the row's
    lateral: np.ndarray  # (n_e, n_e): ∫ ρA Nᵀ N, the lateral motion's mass (constant)
    beyond: np.ndarray  # (n_el,): mass outboard of each element, the tip mass included [kg]
    mass: np.ndarray  # (n_el, n_q): ρA w [kg]
    bending: np.ndarray  # (n_el, n_q): EI w [N m]
    s: np.ndarray  # (n_el, n_q): arc length [m]


def _element_assembly(m: NonlinearModel) -> _ElementAssembly:
    n_el, n_q = m.element_length.size, m.weights.size
    n_e = m.n_dof - 1
    dofs = np.where(m.element_dofs < 0, n_e, m.element_dofs)
    N = m.dense_rows[0]
    mass = m.mass.reshape(n_el, n_q)
    per_element = mass.sum(axis=1)
    return _ElementAssembly(
        shapes=np.ascontiguousarray(m.element_shapes.transpose(1, 0, 2, 3).reshape(n_el, 3 * n_q, 4)), dofs=dofs,
        blocks=(dofs[:, :, None] * (n_e + 1) + dofs[:, None, :]).ravel(),
        rows=(np.arange(n_el)[:, None] * (n_e + 1) + dofs).ravel(), inboard=np.tril(np.ones((n_el, n_el)), -1),
        lateral=(N.T * m.mass) @ N, beyond=per_element.sum() - np.cumsum(per_element) + m.fe.arm.tip_mass,
        mass=mass, bending=m.bending.reshape(n_el, n_q), s=m.s.reshape(n_el, n_q))


def newton_terms(m: NonlinearModel, e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``M(q)`` and the elastic tangent stiffness ``K_t(e)`` of :func:`dense_terms`, assembled element by element.

    The same quantities (tested equal to :func:`dense_terms`' dense products to round-off), for Newton's
    matrix: each element's blocks are 4×4 products over its own points, scattered by index sums, and the
    foreshortening's coupling of every point to the slopes inboard of it, ``Gᵀ ρA G`` with ``G = ∂u/∂e``,
    is semiseparable: below an element, ``∂u/∂e`` of its nodal values is their whole-element integral
    ``g``, so two elements ``k < l`` couple by ``g_k (A_l + μ_l g_l)`` (``A_l = ∫_l ρA G``, ``μ_l`` the
    mass outboard of ``l``, the tip mass's included): one product of a running sum, not of the dense ``G``.

    Parameters
    ----------
    m : NonlinearModel
    e : ndarray, shape (n_e,)
        Elastic coordinates.

    Returns
    -------
    M : ndarray, shape (n_dof, n_dof)
        Mass matrix ``∂²T/∂q̇²`` [kg m², kg m, kg].
    K_t : ndarray, shape (n_e, n_e)
        ``∂²V/∂e²``.
    """
    a = m._assembly
    arm, n_e, n_q = m.fe.arm, m.n_dof - 1, m.weights.size
    le, mass, dofs, n_el = m.element_length, a.mass, a.dofs, a.mass.shape[0]
    values = (a.shapes @ np.append(e, 0.0)[dofs][:, :, None])[:, :, 0]
    v, vp, vpp = values[:, :n_q], values[:, n_q:2 * n_q], values[:, 2 * n_q:]
    N, Nd, Ndd = a.shapes[:, :n_q], a.shapes[:, n_q:2 * n_q], a.shapes[:, 2 * n_q:]
    c = np.sqrt(1 - vp * vp)
    f = c - 1
    whole = le * (f @ m.weights)
    X = a.s + (np.cumsum(whole) - whole)[:, None] + le[:, None] * (f @ m.partial.T)
    XL = m.length + whole.sum()
    slope_nd = (-vp / c)[:, :, None] * Nd  # ∂√(1 − v'²)/∂e at the points, per nodal value
    G = le[:, None, None] * (m.partial @ slope_nd)  # ∂u/∂e at the element's own points
    g = le[:, None] * (m.weights @ slope_nd)  # ... and below it
    mv = mass * v
    tail = mv.sum(axis=1)
    # the φ row: ∫ ρA (X N − v G) per element, and what lies outboard (−Σ ρA v) times g
    row = (np.concatenate([mass * X, -mv], axis=1)[:, None, :] @ np.concatenate([N, G], axis=1))[:, 0, :]
    row -= (tail.sum() - np.cumsum(tail))[:, None] * g
    h = (mass[:, None, :] @ G)[:, 0, :] + a.beyond[:, None] * g
    left = np.concatenate([G * mass[:, :, None], g[:, None, :] * a.beyond[:, None, None]], axis=1)
    blocks = left.transpose(0, 2, 1) @ np.concatenate([G, g[:, None, :]], axis=1)
    coupled = np.zeros((2, n_el * (n_e + 1)))
    coupled[0, a.rows], coupled[1, a.rows] = g.ravel(), h.ravel()
    coupled = coupled.reshape(2, n_el, n_e + 1)
    upper = ((a.inboard @ coupled[0]).T @ coupled[1])[:n_e, :n_e]  # Σ_{k<l} g_k h_lᵀ
    size = (n_e + 1) ** 2
    M = np.empty((n_e + 1, n_e + 1))
    M[1:, 1:] = np.bincount(a.blocks, blocks.ravel(), size).reshape(n_e + 1, n_e + 1)[:n_e, :n_e]
    M[1:, 1:] += upper
    M[1:, 1:] += upper.T
    M[1:, 1:] += a.lateral
    M[0, 1:] = np.bincount(dofs.ravel(), row.ravel(), n_e + 1)[:n_e]
    M[1:, 0] = M[0, 1:]
    M[0, 0] = float(np.vdot(mass, v * v + X * X)) + arm.tip_mass * XL * XL + arm.hub_inertia + arm.tip_inertia
    for inertia, i in ((arm.hub_inertia, m.root), (arm.tip_inertia, m.tip)):
        if inertia:
            ci = math.sqrt(1 - e[i] ** 2)
            M[0, 1 + i] += inertia / ci
            M[1 + i, 0] += inertia / ci
            M[1 + i, 1 + i] += inertia / ci**2
    inv_c = 1 / c
    bend_kappa = a.bending * vpp * inv_c
    curvature = Ndd * inv_c[:, :, None] + (vpp * vp * inv_c**3)[:, :, None] * Nd  # ∂κ/∂e
    cross = (bend_kappa * vp * inv_c**3)[:, :, None]
    spin = (bend_kappa * vpp * (inv_c**3 + 3 * vp**2 * inv_c**5))[:, :, None]
    # EI (κ_e κ_eᵀ + κ κ_ee): the second derivative of κ as four point-wise products
    left = np.concatenate([curvature * a.bending[:, :, None], Ndd * cross, Nd * cross, Nd * spin], axis=1)
    K = left.transpose(0, 2, 1) @ np.concatenate([curvature, Nd, Ndd, Nd], axis=1)
    K_t = np.bincount(a.blocks, K.ravel(), size).reshape(n_e + 1, n_e + 1)[:n_e, :n_e]
    return M, K_t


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
    d = dense_terms(model, q[1:], qd[1:], qd[0])
    f = -d["inertia_force"]
    f[0] += tau
    f[1 + model.root] += tau / d["root_cos"]
    f[1:] -= d["bending"]
    if fe.C is not None:
        f = f - fe.C @ qd
    return d["M"], f


#: Largest centrifugal axial strain at which :func:`spinning_frequencies` linearises the inextensible arm:
#: the neglected stretch changes the tension (and the stiffening) by about the strain, and past 1 % no
#: structural metal is still elastic (yield strains of steels and aluminium alloys are 0.1-0.5 %).
SPIN_STRAIN_LIMIT = 0.01


def spinning_frequencies(model: FEModel | Arm, spin: float, n_modes: int | None = None) -> np.ndarray:
    """In-plane natural frequencies of the arm with its hub driven at a constant rate.

    The hub is clamped to a shaft turning at ``spin`` (the tangent frame,
    ``φ = Ω t``); about the straight arm the elastic equations are
    ``M_ee ë + (K + Ω² K_G − Ω² M_v) e = 0``: centrifugal stiffening (the
    tension ``Ω² (∫ₓᴸ ρA s ds + m_tip L)``, the payload's pull included) and the
    in-plane softening.  The Coriolis force acts only on axial motion, which
    the inextensible beam does not have (it is of second order), so it does not
    enter.  ``spin = 0`` gives the clamped-free frequencies.

    Parameters
    ----------
    model : FEModel or Arm
    spin : float
        Hub rate Ω [rad/s], finite and >= 0, with a centrifugal axial strain (tension over ``E A``) of at
        most :data:`SPIN_STRAIN_LIMIT` anywhere on the arm.
    n_modes : int, optional
        How many frequencies (default all), at most the mesh's elastic coordinates (``2 n_el``).

    Returns
    -------
    omega : ndarray, shape (n_modes,)
        Frequencies in the rotating frame [rad/s], ascending.

    Raises
    ------
    RequestError
        ``spin`` not a finite rate >= 0, one whose square overflows or that stretches the arm past
        :data:`SPIN_STRAIN_LIMIT`, an arm that buckles at this rate, or ``n_modes`` not a whole number
        in ``[1, 2 n_el]``.
    """
    if isinstance(spin, bool) or not isinstance(spin, (int, float, np.floating)) or not math.isfinite(spin) or spin < 0:
        raise RequestError(f"spin = {spin!r}: expected a finite hub rate >= 0 [rad/s]")
    if not math.isfinite(float(spin) * float(spin)):  # a Python float's ** would raise OverflowError instead
        raise RequestError(f"spin = {spin!r}: expected a hub rate whose square is finite [rad/s]")
    arm = model.arm if isinstance(model, FEModel) else model
    strain, where = _centrifugal_strain(arm, float(spin))
    if strain > SPIN_STRAIN_LIMIT:
        raise RequestError(f"spin = {spin!r}: the centrifugal pull stretches the arm by {strain:.3g} at x = "
                           f"{where:.4g} m (expected at most {SPIN_STRAIN_LIMIT:g}: the model is inextensible "
                           f"and elastic)")
    fe = assemble(dataclasses.replace(arm, frame="tangent"))
    n_e = fe.n_dof - 1
    if n_modes is not None:
        n_modes = whole_number("n_modes", n_modes, 1, n_e,
                               what=f"a whole number of modes in [1, {n_e}] (the elastic coordinates of this "
                                    f"{arm.elements}-element mesh)")
    K = fe.K[1:, 1:] - spin**2 * _spin_stiffness(fe)
    lam = la.eigh(K.toarray(), fe.M[1:, 1:].toarray(), eigvals_only=True)
    if lam[0] <= 0:
        raise RequestError(f"spin = {spin!r}: the arm has no stable in-plane equilibrium at this rate "
                         f"(lowest eigenvalue {lam[0]:.3g} 1/s²)")
    return np.sqrt(lam[: n_modes or lam.size])


def _centrifugal_strain(arm: Arm, spin: float) -> tuple[float, float]:
    """Largest axial strain ``P / (E A)`` of the arm spinning at ``spin`` [rad/s], and where [m]: at each
    segment's inboard end, with ``P(x) = Ω² (∫ₓᴸ ρA s ds + m_tip L)``."""
    pull = arm.tip_mass * arm.length  # ∫ₓᴸ ρA s ds + m_tip L, per unit Ω², from the tip inwards
    outer = arm.length
    worst, where = 0.0, 0.0
    for seg in reversed(arm.segments):
        inner = outer - seg.length
        pull += seg.rhoA * (outer**2 - inner**2) / 2
        strain = spin * spin * pull / (seg.youngs_modulus * seg.area)
        if strain > worst:
            worst, where = strain, inner
        outer = inner
    return worst, where
