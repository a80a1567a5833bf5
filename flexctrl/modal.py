"""Modal analysis of the FE arm, with the rigid mode kept exact.

``K`` has a zero φ row and column, so ``K Φ = ω² M Φ`` has an exact zero
eigenvalue (the rigid rotation).  Instead of the paper's "small K₁₁" trick,
the rigid mode is split off exactly: for ``ω ≠ 0`` the φ equation
``M_φφ φ̈ + M_φeᵀ v̈ = 0`` gives ``φ = −M_φeᵀ v / M_φφ``, and the elastic
coordinates solve

    K_ee v = ω² (M_ee − M_φe M_φeᵀ / M_φφ) v,

whose stiffness is positive definite (pin-pin in the chord frame, clamped in
the tangent frame).  Dense LAPACK ``eigh`` of the inverse problem
(``M_red v = ω⁻² K_ee v``, whose largest eigenvalues — the low modes — are
the ones round-off leaves accurate) for small meshes, sparse
shift-invert Lanczos (``eigsh`` at σ = 0 on a sparse LU of ``K_ee``, the
rank-one mass update applied as an operator) for large ones.  The rigid mode
is ``e_φ / √M_φφ`` with ``ω = 0`` exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ._validate import expect_type
from .fe import FEModel
from .errors import RequestError

__all__ = ["DENSE_LIMIT", "ModalResult", "modal_analysis"]

#: Largest number of elastic DOFs solved densely by default.
DENSE_LIMIT = 800


@dataclass(frozen=True, eq=False)
class ModalResult:
    """Natural frequencies and mass-normalised modes of an FE arm.

    Attributes
    ----------
    fe : FEModel
        The model analysed.
    omega : ndarray, shape (n_rigid + n_modes,)
        Natural frequencies [rad/s], ascending; ``omega[:n_rigid] == 0`` exactly.
    shapes : ndarray, shape (n_dof, n_rigid + n_modes)
        Mode shapes ``Φ`` with ``Φᵀ M Φ = I``.
    modal_damping : ndarray, shape (n_rigid + n_modes,)
        Diagonal of ``Φᵀ C Φ`` [1/s] (``2 ζ ω`` for modal damping).
    n_rigid : int
        Number of rigid modes: 1, or 0 with the paper's K₁₁ regularisation.
    complete : bool
        True when every mode of the FE model is present.
    """

    fe: FEModel
    omega: np.ndarray
    shapes: np.ndarray
    modal_damping: np.ndarray
    n_rigid: int
    complete: bool

    @property
    def n_modes(self) -> int:
        """Number of flexible modes."""
        return self.omega.size - self.n_rigid

    @property
    def frequencies_hz(self) -> np.ndarray:
        """Natural frequencies [Hz], shape (n_rigid + n_modes,)."""
        return self.omega / (2 * np.pi)

    @property
    def flexible_omega(self) -> np.ndarray:
        """Flexible-mode frequencies [rad/s], shape (n_modes,)."""
        return self.omega[self.n_rigid :]

    @property
    def damping_ratio(self) -> np.ndarray:
        """Damping ratios ``c / (2 ω)`` of the flexible modes [-], shape (n_modes,)."""
        return self.modal_damping[self.n_rigid :] / (2 * self.flexible_omega)


def _modal_damping(fe: FEModel, omega: np.ndarray, n_rigid: int) -> np.ndarray:
    damping = fe.arm.damping
    c = np.zeros_like(omega)
    if damping.modal_ratio:
        ratios = np.asarray(damping.modal_ratio)
        flex = np.arange(omega.size - n_rigid)
        zeta = ratios[np.minimum(flex, ratios.size - 1)]
        c[n_rigid:] = 2 * zeta * omega[n_rigid:]
    elif damping.rayleigh is not None:
        alpha, beta = damping.rayleigh
        c[:] = alpha + beta * omega**2
    return c


def modal_analysis(
    fe: FEModel,
    n_modes: int | None = None,
    *,
    method: str = "auto",
    paper_k11: float | None = None,
) -> ModalResult:
    """Natural frequencies and mass-normalised mode shapes.

    Parameters
    ----------
    fe : FEModel
        Assembled model.
    n_modes : int, optional
        Number of flexible modes, ``1 <= n_modes <= n_dof - 1``.  Default: all
        of them for a dense solve, 10 for a sparse one.
    method : {"auto", "dense", "sparse"}
        ``auto``: dense for up to 200 elastic DOFs, for all modes up to
        :data:`DENSE_LIMIT`, or for more than half the modes; sparse otherwise.
    paper_k11 : float, optional
        Reproduce the paper instead: add this small stiffness [N m/rad] to
        ``K[0, 0]`` and solve the full problem densely.  There is then no exact
        rigid mode (``n_rigid = 0``); the lowest frequency is ``√(k₁₁/…)``,
        an artefact.  Only for comparison with the paper.

    Returns
    -------
    ModalResult

    Raises
    ------
    ValueError
        If ``n_modes`` or ``method`` is out of range, or ``paper_k11 <= 0``.
    """
    expect_type("modal_analysis(fe)", fe, FEModel)
    n_el_dof = fe.n_dof - 1
    if n_modes is not None and (
        isinstance(n_modes, bool) or not isinstance(n_modes, (int, np.integer)) or not 1 <= n_modes <= n_el_dof
    ):
        raise RequestError(
            f"n_modes = {n_modes!r}: expected an integer from 1 to {n_el_dof} "
            f"(the flexible DOFs of this {fe.n_elements}-element model)"
        )
    if method not in ("auto", "dense", "sparse"):
        raise RequestError(f"method = {method!r}: expected 'auto', 'dense' or 'sparse'")
    if paper_k11 is not None:
        if not np.isfinite(paper_k11) or paper_k11 <= 0:
            raise RequestError(f"paper_k11 = {paper_k11!r}: expected a small positive stiffness [N m/rad]")
        return _paper_k11(fe, n_modes, paper_k11)

    M = fe.M.tocsr()
    m0 = float(M[0, 0])
    c = M[[0], 1:].toarray().ravel()
    M_ee = M[1:, 1:]
    K_ee = fe.K.tocsr()[1:, 1:]
    # a few modes of a large model: Lanczos; all of them, or a small model: LAPACK
    dense = method == "dense" or (method == "auto" and (n_el_dof <= 200 or (n_modes is None and n_el_dof <= DENSE_LIMIT)
                                                         or (n_modes is not None and n_modes > n_el_dof // 2)))
    if dense:
        k = n_el_dof if n_modes is None else n_modes
        M_red = M_ee.toarray() - np.outer(c, c) / m0
        # the inverse problem M_red v = mu K_ee v, mu = 1/omega^2: the low modes are its
        # largest eigenvalues, which round-off leaves accurate even where cond(K) ~ N^4
        subset = None if k == n_el_dof else [n_el_dof - k, n_el_dof - 1]
        mu, v = la.eigh(M_red, K_ee.toarray(), subset_by_index=subset)
        # eigh returns v^T K_ee v = I, so v^T M_red v = mu: mass-normalise by sqrt(mu)
        w2, v = 1 / mu[::-1], v[:, ::-1] / np.sqrt(mu[::-1])
    else:
        k = 10 if n_modes is None else n_modes
        k = min(k, n_el_dof)
        if k >= n_el_dof - 1:
            raise RequestError(
                f"n_modes = {k}: a sparse solve needs fewer modes than {n_el_dof - 1}; use method='dense'"
            )
        # symmetric diagonal scaling: slopes and deflections differ by the element length, and
        # the scaled problem loses less to round-off on fine meshes (cond(K) ~ N^4)
        d = 1 / np.sqrt(K_ee.diagonal())
        D = sp.diags_array(d)
        K_s = (D @ K_ee @ D).tocsc()
        M_s = (D @ M_ee @ D).tocsr()
        c_s = c * d
        lu = spla.splu(sp.csc_matrix(K_s))
        shape = (n_el_dof, n_el_dof)
        M_op = spla.LinearOperator(shape, matvec=lambda x: M_s @ x - c_s * (c_s @ x) / m0, dtype=float)
        K_inv = spla.LinearOperator(shape, matvec=lu.solve, dtype=float)
        w2, v = spla.eigsh(K_s, k=k, M=M_op, sigma=0.0, OPinv=K_inv, which="LM")
        order = np.argsort(w2)
        w2, v = w2[order], d[:, None] * v[:, order]
        # Lanczos returns M-orthonormal vectors only to its tolerance: normalise exactly
        v = v / np.sqrt(np.einsum("ij,ij->j", v, M_ee @ v - np.outer(c, c @ v) / m0))
    omega = np.concatenate([[0.0], np.sqrt(w2)])
    shapes = np.zeros((fe.n_dof, k + 1))
    shapes[0, 0] = 1 / np.sqrt(m0)
    shapes[1:, 1:] = v
    shapes[0, 1:] = -(c @ v) / m0
    shapes[:, 1:] *= _signs(shapes[:, 1:], fe.B)
    return ModalResult(
        fe=fe,
        omega=omega,
        shapes=shapes,
        modal_damping=_modal_damping(fe, omega, 1),
        n_rigid=1,
        complete=k == n_el_dof,
    )


def _signs(shapes: np.ndarray, B: np.ndarray) -> np.ndarray:
    """A sign per mode so that ``eta_k`` means the same whichever solver (or perturbed model) found it.

    The torque's modal participation ``φ_kᵀ B`` is made positive (for a mode the torque cannot
    reach, its largest entry): a modal-state controller designed on one set of modes then reads the
    same coordinates on another (dense against Lanczos, nominal against a payload error).
    """
    b = shapes.T @ B
    scale = np.abs(shapes).max(axis=0, initial=0.0) * np.abs(B).max(initial=0.0)
    largest = shapes[np.argmax(np.abs(shapes), axis=0), np.arange(shapes.shape[1])]
    key = np.where(np.abs(b) > 1e-12 * scale, b, largest)
    return np.where(key < 0, -1.0, 1.0)


def _paper_k11(fe: FEModel, n_modes: int | None, k11: float) -> ModalResult:
    K = fe.K.toarray()
    K[0, 0] = k11
    k = fe.n_dof if n_modes is None else n_modes + 1
    w2, shapes = la.eigh(K, fe.M.toarray(), subset_by_index=[0, k - 1])
    omega = np.sqrt(np.abs(w2))
    return ModalResult(
        fe=fe,
        omega=omega,
        shapes=shapes,
        modal_damping=_modal_damping(fe, omega, 0),
        n_rigid=0,
        complete=k == fe.n_dof,
    )
