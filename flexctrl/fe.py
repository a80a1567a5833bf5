"""Finite-element assembly of the coupled rigid–elastic arm (the paper's Eq. 15).

The beam's inertial transverse displacement is ``w(x, t) = φ(t) x + v(x, t)``:
a rigid rotation ``φ`` of the moving frame plus elastic deflection ``v``
relative to it.  Both are interpolated with Hermite cubics, so ``w`` lives in
the Hermite space with nodal values ``W = [w_0, w'_0, w_1, w'_1, ...]`` and the
pin condition ``w_0 = 0``.  Everything is assembled once in ``W`` (banded,
sparse) and mapped to the frame's coordinates ``q = [φ, v...]`` by ``W = T q``:

- ``chord`` (the paper's pin-pin elastic coordinates): ``v = 0`` at hub and
  tip, so ``φ = w(L)/L``; the hub shaft angle is ``φ + θ₀``.
- ``tangent``: ``v = v' = 0`` at the hub, so ``φ`` is the shaft angle.

Because ``x`` itself is a Hermite function, both frames span the same space
and give the same physics to round-off.  With ``M = Tᵀ M_w T`` the φ row of
``M`` is ``[I_O, M_cᵀ]`` with ``M_c = ∫ ρA x H dx`` (the paper's Eq. 10), and
since rigid rotation has no curvature the φ row and column of ``K`` are zero
exactly.  The motor torque does work on the shaft angle ``w'(0)``, so
``B = Tᵀ e_{w'_0}``: in the chord frame it enters both the φ and θ₀ equations.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp

from .elements import element_mass, element_stiffness, hermite_shape, hermite_shape_dd
from ._validate import expect_type
from .limits import check_elements
from .model import Arm
from .errors import RequestError
from .signals import OUTPUT_UNITS, OUTPUTS

__all__ = ["OUTPUTS", "OUTPUT_UNITS", "FEModel", "assemble", "deflection_curve", "modal_damping_matrix",
           "scatter_elements"]


@dataclass(frozen=True, eq=False)
class FEModel:
    """The assembled FE model ``M q̈ + C q̇ + K q = B τ``.

    Attributes
    ----------
    arm : Arm
        The parameters it was built from.
    frame : str
        ``"chord"`` or ``"tangent"``.
    dof_names : tuple of str, length n_dof
        ``"phi"`` first, then ``"v_i"`` [m] and ``"theta_i"`` [rad] by node.
    M, K : scipy.sparse.csr_array, shape (n_dof, n_dof)
        Mass [kg, kg m, kg m²] and stiffness matrices; ``K[0, :] = K[:, 0] = 0``.
    C : scipy.sparse.csr_array or None, shape (n_dof, n_dof)
        Rayleigh damping matrix; ``None`` for modal damping (defined on modes,
        see :func:`flexctrl.modal_analysis`); all zeros when undamped.
    B : ndarray, shape (n_dof,)
        Generalised force of a unit hub torque.
    outputs : mapping of str to ndarray, shape (n_dof,)
        Output rows ``y = c @ q`` for each name in :data:`OUTPUTS`.
    x_nodes : ndarray, shape (n_el + 1,)
        Node positions from the hub [m].
    T : scipy.sparse.csr_array, shape (2 (n_el + 1), n_dof)
        Frame map to Hermite nodal values of ``w``: ``W = T @ q``.
    """

    arm: Arm
    frame: str
    dof_names: tuple[str, ...]
    M: sp.csr_array
    K: sp.csr_array
    C: sp.csr_array | None
    B: np.ndarray
    outputs: Mapping[str, np.ndarray]
    x_nodes: np.ndarray
    T: sp.csr_array

    @property
    def n_dof(self) -> int:
        """Number of generalised coordinates (rigid angle + elastic DOFs)."""
        return len(self.dof_names)

    @property
    def n_elements(self) -> int:
        """Number of beam elements."""
        return self.x_nodes.size - 1

    @property
    def hub_axis_inertia(self) -> float:
        """``M[0, 0]``: rigid-body inertia about the hub axis, I_O [kg m²]."""
        return float(self.M[0, 0])

    def output_matrix(self, names: tuple[str, ...] | list[str] = OUTPUTS) -> np.ndarray:
        """Stack output rows.

        Parameters
        ----------
        names : sequence of str
            Output names from :data:`OUTPUTS`.

        Returns
        -------
        C_y : ndarray, shape (len(names), n_dof)
        """
        unknown = [n for n in names if n not in self.outputs]
        if unknown:
            raise RequestError(f"output {unknown[0]!r}: expected one of {', '.join(self.outputs)}")
        return np.array([self.outputs[n] for n in names])


def mesh_coordinates(arm: Arm) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Node positions and each element's length, ρA, EI."""
    lengths, rho_a, ei = [], [], []
    for segment, n in zip(arm.segments, arm.elements_per_segment()):
        lengths += [segment.length / n] * n
        rho_a += [segment.rhoA] * n
        ei += [segment.EI] * n
    lengths_a = np.array(lengths)
    x = np.concatenate([[0.0], np.cumsum(lengths_a)])
    x[-1] = arm.length
    return x, lengths_a, np.array(rho_a), np.array(ei)


def scatter_elements(element_matrices: np.ndarray) -> sp.csr_array:
    """Assemble element matrices on the Hermite nodal values W of w.

    Parameters
    ----------
    element_matrices : ndarray, shape (n_el, 4, 4)
        One matrix per element, DOFs ``[w_i, w'_i, w_j, w'_j]``.

    Returns
    -------
    scipy.sparse.csr_array, shape (2 (n_el + 1), 2 (n_el + 1))
    """
    n_el = element_matrices.shape[0]
    dofs = 2 * np.arange(n_el)[:, None] + np.arange(4)[None, :]
    rows = np.repeat(dofs, 4, axis=1).ravel()
    cols = np.tile(dofs, (1, 4)).ravel()
    n_w = 2 * (n_el + 1)
    return sp.coo_array((element_matrices.ravel(), (rows, cols)), shape=(n_w, n_w)).tocsr()


def assemble_w(arm: Arm) -> tuple[sp.csr_array, sp.csr_array, np.ndarray, np.ndarray, np.ndarray]:
    """Mass and stiffness on the Hermite nodal values W of w (no constraints)."""
    x, le, rho_a, ei = mesh_coordinates(arm)
    n_el = le.size
    m_e = np.empty((n_el, 4, 4))
    k_e = np.empty((n_el, 4, 4))
    # elements of one segment share their matrices; compute each distinct one once
    keys = np.stack([le, rho_a, ei], axis=1)
    unique, inverse = np.unique(keys, axis=0, return_inverse=True)
    for j, (length, rho, stiff) in enumerate(unique):
        sel = inverse.ravel() == j
        m_e[sel] = element_mass(length, rho, arm.mass_quadrature)
        k_e[sel] = element_stiffness(length, stiff)
    n_w = 2 * (n_el + 1)
    M_w, K_w = scatter_elements(m_e), scatter_elements(k_e)
    lumped = np.zeros(n_w)
    lumped[1] = arm.hub_inertia
    lumped[-2] = arm.tip_mass
    lumped[-1] = arm.tip_inertia
    M_w = (M_w + sp.diags_array(lumped)).tocsr()
    return M_w, K_w, x, le, ei


def assemble(arm: Arm) -> FEModel:
    """Assemble the coupled FE model of an arm.

    Parameters
    ----------
    arm : Arm
        Parameters and mesh (``arm.elements``, ``arm.frame``,
        ``arm.mass_quadrature``).

    Returns
    -------
    FEModel
        Sparse ``M, K`` (and Rayleigh ``C``), torque vector ``B`` and output rows.

    Raises
    ------
    TypeError
        ``arm`` is not an :class:`Arm`.
    ValueError
        Parameters whose products overflow or vanish (``M`` or ``K`` not finite).

    Warns
    -----
    RuntimeWarning
        Above :data:`flexctrl.limits.ROUNDOFF_ELEMENTS` elements, where round-off dominates.
    """
    expect_type("assemble(arm)", arm, Arm)
    check_elements(arm.elements, name=f"{arm.source + ': ' if arm.source else ''}[mesh] elements")
    M_w, K_w, x, le, ei = assemble_w(arm)
    n_el = le.size
    n_w = 2 * (n_el + 1)
    rigid = np.empty(n_w)
    rigid[0::2] = x
    rigid[1::2] = 1.0

    if arm.frame == "chord":
        free = np.setdiff1d(np.arange(n_w), [0, n_w - 2])
    else:
        free = np.arange(2, n_w)
    names = ["phi"] + [("v_" if i % 2 == 0 else "theta_") + str(i // 2) for i in free]

    S = sp.csr_array((np.ones(free.size), (free, np.arange(free.size))), shape=(n_w, free.size))
    T = sp.hstack([sp.csr_array(rigid[:, None]), S]).tocsr()

    # mass: border [I_O, M_c^T] from the rigid shape, elastic block from S
    Mr = M_w @ rigid
    M_ee = (S.T @ M_w @ S).tocoo()
    n_dof = free.size + 1
    M_border = np.concatenate([[rigid @ Mr], Mr[free]])
    border_idx = np.arange(n_dof)
    M = sp.coo_array(
        (
            np.concatenate([M_border, M_border[1:], M_ee.data]),
            (
                np.concatenate([np.zeros(n_dof, int), border_idx[1:], M_ee.row + 1]),
                np.concatenate([border_idx, np.zeros(n_dof - 1, int), M_ee.col + 1]),
            ),
        ),
        shape=(n_dof, n_dof),
    ).tocsr()
    # stiffness: rigid rotation has no curvature, so the φ row/column is exactly zero
    K_ee = (S.T @ K_w @ S).tocoo()
    K = sp.coo_array((K_ee.data, (K_ee.row + 1, K_ee.col + 1)), shape=(n_dof, n_dof)).tocsr()

    B = T.T @ _unit(n_w, 1)
    L = arm.length
    root_curvature = np.zeros(n_w)
    root_curvature[:4] = ei[0] * hermite_shape_dd(0.0, le[0])[0]
    rows_w = {
        "hub_angle": _unit(n_w, 1),
        "chord_angle": _unit(n_w, n_w - 2) / L,
        "tip_position": _unit(n_w, n_w - 2),
        "tip_deflection": _unit(n_w, n_w - 2) - L * _unit(n_w, 1),
        "root_moment": root_curvature,
    }
    outputs = {k: T.T @ row for k, row in rows_w.items()}
    # a rigid rotation has no curvature: exactly zero, not round-off that 1/omega^2 would amplify
    outputs["root_moment"][0] = 0.0
    outputs = MappingProxyType(outputs)

    damping = arm.damping
    if damping.modal_ratio:
        C = None
    elif damping.rayleigh is not None:
        alpha, beta = damping.rayleigh
        C = (alpha * M + beta * K).tocsr()
    else:
        C = sp.csr_array((n_dof, n_dof))
    return FEModel(
        arm=arm,
        frame=arm.frame,
        dof_names=tuple(names),
        M=M,
        K=K,
        C=C,
        B=np.asarray(B, dtype=float),
        outputs=outputs,
        x_nodes=x,
        T=T,
    )


def modal_damping_matrix(fe: FEModel) -> sp.csr_array:
    """The constant damping matrix of ``[damping] modal_ratio``: ``C = (M Φ) diag(2 ζ_k ω_k) (M Φ)ᵀ``.

    On the complete M-orthonormal basis of the arm at rest (``Φᵀ M Φ = I``),
    ``Φᵀ C Φ = diag(2 ζ_k ω_k)``: each mode is damped at its own ratio (the
    last ratio for all higher modes, as :func:`flexctrl.modal_analysis`) and
    the rigid rotation (ω = 0) not at all, so ``M q̈ + C q̇ + K q = B τ`` is the
    modally damped linear model exactly.  The rigid mode is ``e_φ`` exactly
    (``K``'s φ row and column are zero), so the elastic modes are those of
    ``K_ee`` on the φ-condensed mass ``S = M_ee − M_eφ M_φe / M_φφ``, ``M Φ_e =
    [0; S B]`` and ``C``'s φ row and column are exactly zero.  Zero ratios give
    the empty (undamped) matrix.

    Parameters
    ----------
    fe : FEModel
        Its ``arm.damping.modal_ratio`` is read (other damping: ``fe.C`` is returned).

    Returns
    -------
    scipy.sparse.csr_array, shape (n_dof, n_dof)
        [N m s/rad, N s/m ...]; dense in the elastic block unless undamped.
    """
    ratios = np.asarray(fe.arm.damping.modal_ratio, dtype=float)
    if ratios.size == 0:
        return fe.C
    n = fe.n_dof
    if not np.any(ratios):
        return sp.csr_array((n, n))
    M, K = fe.M.toarray(), fe.K.toarray()
    S = M[1:, 1:] - np.outer(M[1:, 0], M[0, 1:]) / M[0, 0]
    lam, B = la.eigh(K[1:, 1:], S)
    zeta = ratios[np.minimum(np.arange(lam.size), ratios.size - 1)]
    SB = S @ B
    C = np.zeros((n, n))
    C_ee = (SB * (2 * zeta * np.sqrt(np.maximum(lam, 0.0)))) @ SB.T
    C[1:, 1:] = 0.5 * (C_ee + C_ee.T)  # symmetric to the bit (the product is only to round-off)
    return sp.csr_array(C)


def deflection_curve(fe: FEModel, q: np.ndarray, points_per_element: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Inertial transverse displacement ``w(x)`` along the beam, Hermite-interpolated.

    Parameters
    ----------
    fe : FEModel
        The model ``q`` belongs to.
    q : array_like, shape (n_dof,) or (n_dof, k)
        Generalised coordinates (columns: several shapes at once).
    points_per_element : int
        Evaluation points per element (ends included once).

    Returns
    -------
    x : ndarray, shape (n_points,)
        Positions from the hub [m].
    w : ndarray, shape (n_points,) or (n_points, k)
        Displacement [m per unit of q].
    """
    q = np.asarray(q, dtype=float)
    W = fe.T @ q
    xi = np.linspace(0.0, 1.0, points_per_element, endpoint=False)
    xs, ws = [], []
    for e in range(fe.n_elements):
        le = fe.x_nodes[e + 1] - fe.x_nodes[e]
        xs.append(fe.x_nodes[e] + xi * le)
        ws.append(hermite_shape(xi, le) @ W[2 * e : 2 * e + 4])
    xs.append(fe.x_nodes[-1:])
    ws.append(W[-2:-1])
    return np.concatenate(xs), np.concatenate(ws)


def _unit(n: int, i: int) -> np.ndarray:
    e = np.zeros(n)
    e[i] = 1.0
    return e
