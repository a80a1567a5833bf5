"""Newmark-β / HHT-α time stepping for ``M q̈ + C q̇ + K q = f(t)``.

Two exact implementations of the same scheme:

- :class:`Newmark` steps physical coordinates.  Incremental form (solve
  ``K_eff Δq = r`` rather than ``K_eff q_{n+1} = …``) so round-off does not
  grow with the rigid rotation on fine meshes; ``K_eff`` is factorised once
  (sparse LU, or elementwise for diagonal matrices) — never inverted.
- :func:`modal_amplification` gives, for decoupled modes (classical damping),
  the scheme's per-mode recurrence ``x_{n+1} = A x_n + l₁ f_{n+1} + l₀ f_n``
  with ``x = (d, v, a)``.  Newmark is linear, so on the full set of modes it
  reproduces the physical stepper to round-off; :class:`ModalPropagator`
  steps it in complex-diagonal form, cheap enough for closed loops.

HHT-α (Hilber–Hughes–Taylor) with ``α ∈ [−1/3, 0]`` sets ``β = (1 − α)²/4``,
``γ = 1/2 − α`` and damps the highest mesh modes while leaving the first ones
nearly untouched; ``α = 0`` is the average-acceleration rule, which conserves
the discrete energy exactly.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from .errors import RequestError

__all__ = ["MAX_EIGVEC_COND", "ZERO_POLE", "Newmark", "ModalPropagator", "defective_modes", "memoryless",
           "modal_amplification", "newmark_parameters", "zoh_amplification", "zoh_flow"]

#: Poles of the (stable, ``|λ| <= 1``) per-mode recurrences at or below this modulus carry no memory and
#: are taken as exactly zero.  Each mode's acceleration is an instantaneous function of its state and load,
#: which makes one pole zero; eig returns it as round-off (``|λ|`` 3e-20 … 5e-16 at 256 elements), and
#: keeping those poles doubles the convolution's main product and fills it with subnormals.
ZERO_POLE = 1e-12

#: Modes whose recurrence has a worse eigenvector condition number are not diagonalised (repeated or nearly
#: repeated poles: critical damping, or an overdamped mode whose fast pole underflows onto the zero pole);
#: diagonalising them would lose ``cond · eps`` of accuracy.
MAX_EIGVEC_COND = 1e6


def memoryless(lam: np.ndarray) -> np.ndarray:
    """Which poles are zero to working precision (see :data:`ZERO_POLE`), shape of ``lam``."""
    return np.abs(lam) <= ZERO_POLE


def newmark_parameters(
    beta: float | None = None, gamma: float | None = None, alpha: float = 0.0
) -> tuple[float, float, float]:
    """Check and complete the scheme's parameters.

    Parameters
    ----------
    beta, gamma : float, optional
        Newmark parameters; default from ``alpha`` (``1/4, 1/2`` for ``alpha = 0``).
    alpha : float
        HHT-α parameter in ``[-1/3, 0]``.

    Returns
    -------
    beta, gamma, alpha : float

    Raises
    ------
    ValueError
        ``alpha`` outside ``[-1/3, 0]``, or ``beta, gamma`` outside the
        unconditionally stable range ``2 beta >= gamma >= 1/2``.
    """
    if not np.isfinite(alpha) or not -1 / 3 - 1e-12 <= alpha <= 0:
        raise RequestError(f"alpha = {alpha!r}: expected HHT-alpha in [-1/3, 0]")
    beta = (1 - alpha) ** 2 / 4 if beta is None else float(beta)
    gamma = 0.5 - alpha if gamma is None else float(gamma)
    if not (np.isfinite(beta) and np.isfinite(gamma)) or gamma < 0.5 or 2 * beta < gamma - 1e-12:
        raise RequestError(
            f"beta = {beta!r}, gamma = {gamma!r}: expected the unconditionally stable range "
            "2 beta >= gamma >= 1/2 (average acceleration: beta = 1/4, gamma = 1/2)"
        )
    return beta, gamma, float(alpha)


class _SparseSolver:
    """Sparse LU of a symmetric FE matrix, with dense rows (the rigid φ) ordered last.

    The arm's matrices are banded in node order except for the φ row and
    column; eliminating φ last in natural order keeps the factor banded
    (fill ~ 9 n instead of ~ n²/4 with a general ordering at 10⁴ elements).
    """

    def __init__(self, A: sp.csr_array) -> None:
        A = sp.csr_array(A)
        counts = np.diff(A.indptr)
        dense = counts > max(50, 10 * np.median(counts))
        self.perm = np.concatenate([np.flatnonzero(~dense), np.flatnonzero(dense)])
        Ap = sp.csc_matrix(A[self.perm][:, self.perm])
        self.lu = spla.splu(Ap, permc_spec="NATURAL", diag_pivot_thresh=0.0, options={"SymmetricMode": True})

    def solve(self, b: np.ndarray) -> np.ndarray:
        x = np.empty(b.shape)
        x[self.perm] = self.lu.solve(b[self.perm])
        return x


def _as_operator(A: object, n: int, name: str) -> sp.csr_array | np.ndarray:
    """Sparse matrix, or a 1-D array meaning a diagonal."""
    if A is None:
        return np.zeros(n)
    if sp.issparse(A):
        A = sp.csr_array(A)
    else:
        A = np.asarray(A, dtype=float)
        if A.ndim == 2:
            A = sp.csr_array(A)
    if A.shape not in ((n,), (n, n)):
        raise RequestError(f"{name} has shape {A.shape}: expected ({n},) or ({n}, {n})")
    return A


class Newmark:
    """Newmark-β / HHT-α stepper in physical coordinates.

    It knows no control: it advances ``(q, q̇, q̈)`` one step given the load at
    the new time, so a load known only step by step (a closed loop) works as
    well as a precomputed history.

    Parameters
    ----------
    M, K : sparse matrix or ndarray, shape (n, n) or (n,)
        Mass and stiffness; a 1-D array is a diagonal (modal coordinates).
    C : sparse matrix, ndarray or None, shape (n, n) or (n,)
        Damping; ``None`` for none.
    dt : float
        Time step [s], > 0.
    beta, gamma, alpha : float, optional
        See :func:`newmark_parameters`.
    q0, qd0 : array_like, shape (n,), optional
        Initial displacement and velocity (default zero).
    f0 : array_like, shape (n,), optional
        Load at ``t = 0`` (default zero); ``q̈(0)`` is made consistent with it.

    Attributes
    ----------
    t : float
        Current time [s].
    q, qd, qdd : ndarray, shape (n,)
        Current displacement, velocity, acceleration.
    """

    def __init__(self, M, C, K, dt: float, *, beta: float | None = None, gamma: float | None = None,
                 alpha: float = 0.0, q0=None, qd0=None, f0=None) -> None:
        if not np.isfinite(dt) or dt <= 0:
            raise RequestError(f"dt = {dt!r}: expected a time step > 0 [s]")
        self.beta, self.gamma, self.alpha = newmark_parameters(beta, gamma, alpha)
        n = M.shape[0]
        self.M = _as_operator(M, n, "M")
        self.K = _as_operator(K, n, "K")
        self.C = _as_operator(C, n, "C")
        self.dt = float(dt)
        self.t = 0.0
        self.q = np.zeros(n) if q0 is None else np.array(q0, dtype=float)
        self.qd = np.zeros(n) if qd0 is None else np.array(qd0, dtype=float)
        self.f = np.zeros(n) if f0 is None else np.array(f0, dtype=float)
        for name, v in (("q0", self.q), ("qd0", self.qd), ("f0", self.f)):
            if v.shape != (n,) or not np.all(np.isfinite(v)):
                raise RequestError(f"{name}: expected {n} finite values, got shape {v.shape}")
        self._diagonal = all(x.ndim == 1 for x in (self.M, self.C, self.K))
        residual = self.f - self._mul(self.C, self.qd) - self._mul(self.K, self.q)
        if self._diagonal:
            self.qdd = residual / self.M
        else:
            self.qdd = _SparseSolver(self._full(self.M, n)).solve(residual)
        b, g, a, h = self.beta, self.gamma, self.alpha, self.dt
        self._c_mv = 1 / (b * h)
        self._c_ma = 1 / (2 * b) - 1
        self._c_cv = (1 + a) * g / b
        self._c_ca = -(1 + a) * h * (1 - g / (2 * b))
        if self._diagonal:
            self._keff = self.M / (b * h * h) + (1 + a) * g / (b * h) * self.C + (1 + a) * self.K
        else:
            keff = (self._full(self.M, n) / (b * h * h) + (1 + a) * g / (b * h) * self._full(self.C, n)
                    + (1 + a) * self._full(self.K, n))
            self._lu = _SparseSolver(keff)

    @staticmethod
    def _full(A, n: int) -> sp.csr_array:
        return sp.diags_array(A) if A.ndim == 1 else A

    @staticmethod
    def _mul(A, x: np.ndarray) -> np.ndarray:
        return A * x if A.ndim == 1 else A @ x

    def step(self, f_next: np.ndarray) -> None:
        """Advance one step.

        Parameters
        ----------
        f_next : array_like, shape (n,)
            Load at the new time ``t + dt``.
        """
        b, g, a, h = self.beta, self.gamma, self.alpha, self.dt
        q, qd, qdd = self.q, self.qd, self.qdd
        f_alpha = (1 + a) * f_next - a * self.f if a else f_next
        rhs = (f_alpha - self._mul(self.K, q) - self._mul(self.C, qd)
               + self._mul(self.M, self._c_mv * qd + self._c_ma * qdd)
               + self._mul(self.C, self._c_cv * qd + self._c_ca * qdd))
        dq = rhs / self._keff if self._diagonal else self._lu.solve(rhs)
        qdd_new = dq / (b * h * h) - self._c_mv * qd - self._c_ma * qdd
        self.qd = qd + h * ((1 - g) * qdd + g * qdd_new)
        self.q = q + dq
        self.qdd = qdd_new
        self.f = np.asarray(f_next, dtype=float)
        self.t += h


def modal_amplification(
    omega: np.ndarray, c: np.ndarray, dt: float, beta: float, gamma: float, alpha: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The scheme's exact recurrence for unit-mass decoupled modes.

    Parameters
    ----------
    omega : ndarray, shape (n,)
        Natural frequencies [rad/s].
    c : ndarray, shape (n,)
        Modal damping ``2 ζ ω`` [1/s].
    dt : float
        Time step [s].
    beta, gamma, alpha : float
        Scheme parameters (see :func:`newmark_parameters`).

    Returns
    -------
    A : ndarray, shape (n, 3, 3)
        Amplification of ``x = (d, v, a)``.
    l1, l0 : ndarray, shape (n, 3)
        Load vectors: ``x_{n+1} = A x_n + l1 f_{n+1} + l0 f_n``.
    """
    b, g, a, h = beta, gamma, alpha, dt
    k = np.asarray(omega, dtype=float) ** 2
    c = np.asarray(c, dtype=float)
    keff = 1 / (b * h * h) + (1 + a) * g / (b * h) * c + (1 + a) * k
    # Δd = gd d + gv v + ga a + g1 f1 + g0 f0   (the stepper's right-hand side / keff)
    gd = -k / keff
    gv = (-c + 1 / (b * h) + (1 + a) * c * g / b) / keff
    ga = (1 / (2 * b) - 1 - (1 + a) * c * h * (1 - g / (2 * b))) / keff
    g1 = (1 + a) / keff
    g0 = -a / keff
    n = k.size
    A = np.zeros((n, 3, 3))
    l1 = np.zeros((n, 3))
    l0 = np.zeros((n, 3))
    # d1 = d + Δd
    A[:, 0] = np.stack([1 + gd, gv, ga], axis=1)
    l1[:, 0], l0[:, 0] = g1, g0
    # a1 = Δd/(b h²) − v/(b h) − (1/(2b) − 1) a
    s = 1 / (b * h * h)
    A[:, 2] = np.stack([s * gd, s * gv - 1 / (b * h), s * ga - (1 / (2 * b) - 1)], axis=1)
    l1[:, 2], l0[:, 2] = s * g1, s * g0
    # v1 = v + h (1 − g) a + h g a1
    A[:, 1] = h * g * A[:, 2]
    A[:, 1, 1] += 1
    A[:, 1, 2] += h * (1 - g)
    l1[:, 1], l0[:, 1] = h * g * l1[:, 2], h * g * l0[:, 2]
    return A, l1, l0


def zoh_flow(omega, c, h, lib=np):
    """Exact flow over ``h`` of underdamped unit-mass modes, and of a unit load held over it.

    ``[d, v](h) = E [d, v](0) + G f`` for ``d'' + c d' + ω² d = f``, ``0 < c < 2ω``.
    Written with ``lib``'s ``exp, cos, sin`` so ``h`` may be symbolic (CasADi).

    Parameters
    ----------
    omega, c : array_like or float
        Frequencies [rad/s] and modal damping ``2 ζ ω`` [1/s] (numbers, not symbols).
    h : float, ndarray or symbol
        Interval [s].
    lib : module
        ``numpy`` or ``casadi``.

    Returns
    -------
    E11, E12, E21, E22, G1, G2
        Entries of ``E`` and ``G``, shaped like ``omega``.
    """
    sigma = np.asarray(c, dtype=float) / 2
    w2 = np.asarray(omega, dtype=float) ** 2
    wd = np.sqrt(w2 - sigma**2)
    if np.ndim(omega) == 0:
        sigma, w2, wd = float(sigma), float(w2), float(wd)
    decay = lib.exp(-sigma * h)
    cos, sin = lib.cos(wd * h), lib.sin(wd * h)
    E11 = decay * (cos + sigma / wd * sin)
    return E11, decay * sin / wd, -decay * w2 / wd * sin, decay * (cos - sigma / wd * sin), (1 - E11) / w2, decay * sin / wd


def zoh_amplification(omega: np.ndarray, c: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact recurrence of unit-mass modes under a zero-order-hold load.

    The load is constant on each step (``f_n`` on ``[t_n, t_{n+1})``), and the
    step is the mode's exact flow, ``e^{A h}``: no period error at any ``ω dt``.
    Same ``(d, v, a)`` convention as :func:`modal_amplification`, with the
    acceleration taken just after each node, ``a_n = f_n − c v_n − ω² d_n``.

    Parameters
    ----------
    omega : ndarray, shape (n,)
        Natural frequencies [rad/s]; modes with ``omega = c = 0`` are not
        diagonalisable and must be handled apart.
    c : ndarray, shape (n,)
        Modal damping ``2 ζ ω`` [1/s].
    dt : float
        Time step [s].

    Returns
    -------
    A : ndarray, shape (n, 3, 3)
    l1, l0 : ndarray, shape (n, 3)
        ``x_{n+1} = A x_n + l1 f_{n+1} + l0 f_n``.
    """
    w = np.asarray(omega, dtype=float)
    c = np.asarray(c, dtype=float)
    n = w.size
    E = np.empty((n, 2, 2))
    G = np.empty((n, 2))
    under = (c < 2 * w) & (w > 0)
    if under.any():
        E11, E12, E21, E22, G1, G2 = zoh_flow(w[under], c[under], dt)
        E[under] = np.stack([np.stack([E11, E12], axis=1), np.stack([E21, E22], axis=1)], axis=1)
        G[under] = np.stack([G1, G2], axis=1)
    if (~under).any():
        from scipy.linalg import expm

        aug = np.zeros((int((~under).sum()), 3, 3))
        aug[:, 0, 1] = 1.0
        aug[:, 1, 0] = -w[~under] ** 2
        aug[:, 1, 1] = -c[~under]
        aug[:, 1, 2] = 1.0
        flow = expm(aug * dt)
        E[~under] = flow[:, :2, :2]
        G[~under] = flow[:, :2, 2]
    A = np.zeros((n, 3, 3))
    A[:, :2, :2] = E
    A[:, 2, :2] = -(w**2)[:, None] * E[:, 0, :] - c[:, None] * E[:, 1, :]
    l0 = np.zeros((n, 3))
    l0[:, :2] = G
    l0[:, 2] = -(w**2) * G[:, 0] - c * G[:, 1]
    l1 = np.zeros((n, 3))
    l1[:, 2] = 1.0
    return A, l1, l0


def _scaled_eig(A: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Eigenvalues (complex), eigenvectors, state scaling and eigenvector condition number per mode."""
    # (d, v, a) differ by powers of ω; eigenvectors of the scaled state (d, v/s, a/s²)
    # are well conditioned up to ω dt >> 1
    s = np.sqrt(np.abs(A[:, 2, 0])) + 1.0
    D = np.stack([np.ones_like(s), 1 / s, 1 / s**2], axis=1)
    lam, V = np.linalg.eig(D[:, :, None] * A / D[:, None, :])
    # all-real spectra come back real: an overdamped Newmark pole may be negative, and its log complex
    lam, V = lam.astype(complex), V.astype(complex)
    cond = np.linalg.cond(V) if A.shape[0] else np.zeros(0)
    return lam, V, D, cond


def defective_modes(A: np.ndarray) -> np.ndarray:
    """Modes whose recurrence is too close to defective to diagonalise (see :data:`MAX_EIGVEC_COND`).

    Parameters
    ----------
    A : ndarray, shape (n, 3, 3)
        Per-mode recurrences (:func:`modal_amplification`, :func:`zoh_amplification`).

    Returns
    -------
    ndarray of bool, shape (n,)
    """
    cond = _scaled_eig(A)[3]
    return ~(cond <= MAX_EIGVEC_COND)  # a NaN condition number counts as defective


def diagonal_poles(A: np.ndarray, l1: np.ndarray, l0: np.ndarray, x0: np.ndarray) -> dict[str, np.ndarray]:
    """Complex-diagonal form of per-mode recurrences, one pole of each conjugate pair.

    Parameters
    ----------
    A : ndarray, shape (n, 3, 3)
    l1, l0, x0 : ndarray, shape (n, 3)

    Returns
    -------
    dict
        ``mode`` (n_p,) index of the mode of each pole; ``lam`` (n_p,) the pole;
        ``left`` (n_p, 3) rows of ``V`` weighted by 1 (real pole) or 2 (the
        kept pole of a pair), so that ``x = Re(Σ left_p z_p)``; ``p1, p0, z0``
        (n_p,) the load and initial-state coefficients.

    Raises
    ------
    ValueError
        If a recurrence is defective (repeated pole): such modes must be
        stepped directly.
    """
    lam, V, D, cond = _scaled_eig(A)
    if np.any(cond > 1e10):
        raise RequestError("defective modal recurrence (repeated pole): critical damping, or an overdamped "
                         "mode whose fast pole underflows at this step")
    Vinv = np.linalg.inv(V) * D[:, None, :]
    V = V / D[:, :, None]
    p1 = np.einsum("nij,nj->ni", Vinv, l1)
    p0 = np.einsum("nij,nj->ni", Vinv, l0)
    z0 = np.einsum("nij,nj->ni", Vinv, x0)
    keep = lam.imag >= 0
    weight = np.where(lam.imag > 0, 2.0, 1.0)
    mode = np.broadcast_to(np.arange(A.shape[0])[:, None], lam.shape)
    left = np.transpose(V, (0, 2, 1)) * weight[..., None]
    return {
        "mode": mode[keep],
        "lam": lam[keep],
        "left": left[keep],
        "p1": p1[keep],
        "p0": p0[keep],
        "z0": z0[keep],
    }


class ModalPropagator:
    """Exact Newmark/HHT-α on decoupled modes, stepped in complex-diagonal form.

    Each flexible mode's recurrence is diagonalised once; a step is then a few
    vector operations regardless of mesh size, and the outputs are one small
    complex matrix–vector product.  Modes with neither stiffness nor damping
    (the rigid rotation) are stepped with their real recurrence.

    Parameters
    ----------
    omega, c : ndarray, shape (n_modes,)
        Frequencies [rad/s] and modal damping ``2 ζ ω`` [1/s].
    b : ndarray, shape (n_modes,)
        Modal load of a unit input, ``Φᵀ B``.
    outputs : ndarray, shape (n_out, 3, n_modes)
        Output weights of modal displacement, velocity and acceleration.
    dt, beta, gamma, alpha : float
        Scheme (see :func:`newmark_parameters`).
    d0, v0 : ndarray, shape (n_modes,), optional
        Initial modal displacement and velocity (default zero); the initial
        acceleration is made consistent with them and ``u0``.
    u0 : float
        Input at ``t = 0``.
    scheme : {"newmark", "exact"}
        The Newmark/HHT-α recurrence, or each mode's exact flow under a load
        held over the step (:func:`zoh_amplification`).
    """

    def __init__(self, omega, c, b, outputs, dt, beta=0.25, gamma=0.5, alpha=0.0, d0=None, v0=None,
                 u0: float = 0.0, scheme: str = "newmark") -> None:
        omega = np.asarray(omega, dtype=float)
        c = np.asarray(c, dtype=float)
        b = np.asarray(b, dtype=float)
        n = omega.size
        d0 = np.zeros(n) if d0 is None else np.asarray(d0, dtype=float)
        v0 = np.zeros(n) if v0 is None else np.asarray(v0, dtype=float)
        x0 = np.stack([d0, v0, b * u0 - c * v0 - omega**2 * d0], axis=1)
        if scheme not in ("newmark", "exact"):
            raise RequestError(f"scheme = {scheme!r}: expected 'newmark' or 'exact'")
        self.dt, self.beta, self.gamma, self.alpha, self.scheme = dt, beta, gamma, alpha, scheme
        free = (omega == 0) & (c == 0)
        flex = ~free
        W = np.asarray(outputs, dtype=float)
        if scheme == "newmark":
            A, l1, l0 = modal_amplification(omega[flex], c[flex], dt, beta, gamma, alpha)
        else:
            A, l1, l0 = zoh_amplification(omega[flex], c[flex], dt)
        l1b, l0b = l1 * b[flex, None], l0 * b[flex, None]
        poles = diagonal_poles(A, l1b, l0b, x0[flex])
        jump = np.zeros((int(flex.sum()), 3))
        jump[:, 2] = b[flex]
        self._jump = diagonal_poles(A, l1b, l0b, jump)["z0"]
        self._lam = poles["lam"]
        self._p1 = poles["p1"]
        self._p0 = poles["p0"] if np.any(l0) else None
        self.z = poles["z0"].astype(complex)
        self._G = np.einsum("ocp,pc->op", W[:, :, flex][:, :, poles["mode"]], poles["left"])
        self._tables: dict[int, tuple] = {}
        self._held_weights: dict[int, np.ndarray] = {}
        # poles at exactly zero (the acceleration's instantaneous part) carry no memory: put the
        # others first so the held-input update works on a contiguous slice
        order = np.argsort(memoryless(self._lam), kind="stable")
        self._lam, self._p1, self.z, self._jump = (x[order] for x in (self._lam, self._p1, self.z, self._jump))
        self._p0 = None if self._p0 is None else self._p0[order]
        self._G = np.ascontiguousarray(self._G[:, order])
        self._n_live = int(np.count_nonzero(~memoryless(self._lam)))
        self._forcing = self._p1 if self._p0 is None else self._p1 + self._p0
        self._G_live = self._G[:, : self._n_live]
        self._forcing_zero = self._forcing[self._n_live :].copy()
        # for energies: which mode each pole belongs to, and its (d, v, a) direction
        self._pole_mode = poles["mode"][order]
        self._pole_left = poles["left"][order]
        self._omega_flex = omega[flex]
        if free.sum() > 1:
            raise RequestError(f"{int(free.sum())} modes with no stiffness and no damping: expected at most one (the rigid rotation)")
        self._free = int(np.flatnonzero(free)[0]) if free.any() else None
        if self._free is not None:
            i = self._free
            self._b_free = float(b[i])
            self._w_free = W[:, :, i]  # (n_out, 3)
            self.x_free = [float(x) for x in x0[i]]  # d, v, a
        self.u = float(u0)

    #: The sampled loop may advance it a block of samples at a time (:meth:`block_tables`, :meth:`held_state`);
    #: see :class:`flexctrl.closed_loop.SampledPlant`.
    supports_blocks = True

    @property
    def extra_outputs(self) -> dict[str, np.ndarray]:
        """No histories beyond the weight rows (:class:`flexctrl.closed_loop.SampledPlant`)."""
        return {}

    @property
    def elastic_slope_max(self) -> None:
        """Not measured: the linear model has no slope limit (:class:`flexctrl.closed_loop.SampledPlant`)."""
        return None

    def held_state(self) -> tuple[np.ndarray, float, float, float]:
        """Where a block of held samples starts: the complex modal state ``z``, the free (rigid) mode's
        displacement and rate (0 without one) and the torque held now."""
        d, v = (self.x_free[0], self.x_free[1]) if self._free is not None else (0.0, 0.0)
        return self.z, d, v, self.u

    def output(self) -> np.ndarray:
        """Current outputs, shape (n_out,)."""
        y = (self._G @ self.z).real
        if self._free is not None:
            y += self._w_free @ self.x_free
        return y

    def advance(self, u: float, n_steps: int, outputs: bool = True) -> np.ndarray | None:
        """Advance ``n_steps`` with the input held at ``u``; return the outputs at each new step.

        A held input is a constant forcing of each diagonal recurrence, so all
        the steps of one controller sample are one vectorised update:
        ``z_{m+j} = λ^j z_m + (Σ_{i<j} λ^i) c`` (tables cached per ``n_steps``).
        Call :meth:`set_input` first if the input just switched.

        Parameters
        ----------
        u : float
            Held input.
        n_steps : int
            Steps to take, >= 1.
        outputs : bool
            Compute the outputs; without them only the state moves (a loop can
            get them afterwards, all at once, from :meth:`held_outputs`).

        Returns
        -------
        y : ndarray, shape (n_out, n_steps), or None
        """
        u = float(u)
        if u != self.u:
            raise RequestError(f"advance(u = {u!r}): the held input is {self.u!r}; call set_input first")
        tables = self._tables.get(n_steps)
        if tables is None:
            tables = self._tables[n_steps] = self._advance_tables(n_steps)
        powers, forced_out, last_power, last_forced, free_out = tables
        n = self._n_live
        z = self.z[:n]
        y = None
        if outputs:
            y = ((self._G_live * z) @ powers).real
            y += u * forced_out
            if self._free is not None:
                y += free_out @ np.array(self.x_free)
        z *= last_power  # in place: z is a view of the live part of self.z
        z += u * last_forced
        self.z[n:] = u * self._forcing_zero
        if self._free is not None:
            d, v, acc = self.x_free
            T = n_steps * self.dt
            self.x_free = [d + v * T + acc * T * T / 2, v + acc * T, acc]
        return y

    def held_outputs(self, z_start: np.ndarray, free_start: np.ndarray | None, u: np.ndarray,
                     n_steps: int) -> np.ndarray:
        """Outputs of many held-input intervals at once, from the states they started from.

        Parameters
        ----------
        z_start : ndarray of complex, shape (n_live, n_s)
            State of the poles with memory at the start of each interval (as :meth:`run_held` keeps it).
        free_start : ndarray, shape (3, n_s), or None
            The rigid mode's ``(d, v, a)`` at the start of each interval.
        u : ndarray, shape (n_s,)
            The input held over each interval.
        n_steps : int
            Steps per interval.

        Returns
        -------
        y : ndarray, shape (n_out, n_s * n_steps)
            Outputs at every step after each interval's start, in time order.
        """
        tables = self._tables.get(n_steps)
        if tables is None:
            tables = self._tables[n_steps] = self._advance_tables(n_steps)
        powers, forced_out, _, _, free_out = tables
        n_s = u.size
        n_out = self._G.shape[0]
        # Re(Σ_p G_op λ_p^j z_ps) as one real product: [Re(G λ^j), -Im(G λ^j)] @ [Re z; Im z]
        weights = self._held_weights.get(n_steps)
        if weights is None:
            GP = self._G_live[:, None, :] * powers.T[None, :, :]  # (out, j, pole)
            weights = np.concatenate([GP.real, -GP.imag], axis=2).reshape(n_out * n_steps, -1)
            self._held_weights[n_steps] = weights
        y = (weights @ np.concatenate([z_start.real, z_start.imag])).reshape(n_out, n_steps, n_s)
        y = np.ascontiguousarray(y.transpose(0, 2, 1))
        y += u[None, :, None] * forced_out[:, None, :]
        if self._free is not None and free_start is not None:
            y += np.einsum("ojk,ks->osj", free_out, free_start)
        return y.reshape(y.shape[0], n_s * n_steps)

    def modal_state(self) -> tuple[np.ndarray, np.ndarray]:
        """The current modal displacements and velocities, each shape (n_modes,), in the ``omega`` order.

        What a new propagator takes as ``d0, v0`` to continue from here (on another plant, mapped through
        the physical coordinates: a payload grabbed mid-run, :func:`flexctrl.closed_loop.simulate_switched_loop`).
        """
        n_modes = self._omega_flex.size + (self._free is not None)
        flex = np.flatnonzero(np.arange(n_modes) != (self._free if self._free is not None else -1))
        d, v = np.zeros(n_modes), np.zeros(n_modes)
        dv = np.zeros((2, self._omega_flex.size))
        np.add.at(dv.T, self._pole_mode, (self._pole_left[:, :2] * self.z[:, None]).real)
        d[flex], v[flex] = dv
        if self._free is not None:
            d[self._free], v[self._free] = self.x_free[0], self.x_free[1]
        return d, v

    def energies(self, z: np.ndarray, free: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """Kinetic and strain energy of states (unit modal masses) [J].

        Parameters
        ----------
        z : ndarray of complex, shape (n_poles, n_s)
            Full pole states (as ``z_before`` of :meth:`run_held`).
        free : ndarray, shape (3, n_s), or None
            The rigid mode's ``(d, v, a)``.

        Returns
        -------
        kinetic, strain : ndarray, shape (n_s,)
        """
        n_flex = self._omega_flex.size
        d = np.zeros((n_flex, z.shape[1]))
        v = np.zeros_like(d)
        np.add.at(d, self._pole_mode, (self._pole_left[:, 0, None] * z).real)
        np.add.at(v, self._pole_mode, (self._pole_left[:, 1, None] * z).real)
        kinetic = 0.5 * np.sum(v**2, axis=0)
        if free is not None:
            kinetic = kinetic + 0.5 * free[1] ** 2
        return kinetic, 0.5 * np.sum((self._omega_flex**2)[:, None] * d**2, axis=0)

    def run_held(self, n_samples: int, n_steps: int, rows: np.ndarray, decide, keep_states: bool = False) -> tuple:
        """A sampled-data loop: read outputs, let ``decide`` pick the input, hold it ``n_steps``.

        The same arithmetic as :meth:`output`, :meth:`set_input` and
        :meth:`advance` in turn, fused into one loop; only the state at each
        sample is kept, for :meth:`held_outputs`.

        Parameters
        ----------
        n_samples : int
            Number of samples (held intervals).
        n_steps : int
            Integration steps per sample.
        rows : ndarray of int
            Outputs read at each sample (before the input switches).
        decide : callable
            ``decide(s, reading) -> u``: the input held over interval ``s``.
        keep_states : bool
            Also return every pole's state before each switch (for :meth:`energies`).

        Returns
        -------
        z_hist : ndarray of complex, shape (n_live, n_samples)
        free_hist : ndarray, shape (3, n_samples), or None
        u_hist : ndarray, shape (n_samples,)
            What :meth:`held_outputs` needs (``z_hist`` is the state just after each switch).
        z_before, free_before : ndarray or None
            With ``keep_states``: all poles and the rigid mode just before each switch.
        """
        tables = self._tables.get(n_steps)
        if tables is None:
            tables = self._tables[n_steps] = self._advance_tables(n_steps)
        _, _, last_power, last_forced, _ = tables
        n = self._n_live
        rows = np.asarray(rows)
        G_live = np.ascontiguousarray(self._G[rows, :n])
        zero_per_u = (self._G[rows, n:] @ self._forcing_zero).real
        zero_now = (self._G[rows, n:] @ self.z[n:]).real
        jump = self._jump[:n]
        z = self.z[:n].copy()
        z_hist = np.empty((n, n_samples), dtype=complex)
        free = self._free is not None
        free_hist = np.empty((3, n_samples)) if free else None
        if free:
            w = self._w_free[rows]
            w_d, w_v, w_a = (np.ascontiguousarray(w[:, c]) for c in range(3))
            d, v, a = self.x_free
            b_free = self._b_free
        T = n_steps * self.dt
        u_prev = self.u
        u_hist = np.empty(n_samples)
        z_before = np.empty((self._lam.size, n_samples), dtype=complex) if keep_states else None
        free_before = np.empty((3, n_samples)) if keep_states and free else None
        zero_state = self.z[n:].copy()
        for s in range(n_samples):
            if keep_states:
                z_before[:n, s] = z
                z_before[n:, s] = zero_state
                if free:
                    free_before[:, s] = (d, v, a)
            reading = (G_live @ z).real + zero_now
            if free:
                reading += w_d * d + w_v * v + w_a * a
            u = float(decide(s, reading))
            du = u - u_prev
            if du:
                z += jump * du
                if free:
                    a += b_free * du
            z_hist[:, s] = z
            if free:
                free_hist[:, s] = (d, v, a)
                d, v = d + v * T + a * T * T / 2, v + a * T
            z *= last_power
            z += u * last_forced
            zero_now = u * zero_per_u
            if keep_states:
                zero_state = u * self._forcing_zero
            u_hist[s] = u
            u_prev = u
        self.z[:n] = z
        self.z[n:] = u_prev * self._forcing_zero
        self.u = u_prev
        if free:
            self.x_free = [d, v, a]
        if keep_states:
            return z_hist, free_hist, u_hist, z_before, free_before
        return z_hist, free_hist, u_hist

    def block_tables(self, n_steps: int, n_block: int) -> dict:
        """The held-input loop over ``n_block`` samples as linear maps, for loops run a block at a time.

        Over a block of samples the outputs are linear in the block's start
        state and inputs: at the ``m``-th integration step (``m = 0`` the start,
        before the first switch; ``m = j n_steps`` just before the switch of
        sample ``j``)

        ``y_m = Re(G λ^m z₀) + d₀ y_d[m] + v₀ y_v[m] + u_prev y_prev[m] + Σ_{i} u_i y_pulse[m − i n_steps]``

        with the tables measured by running :meth:`run_held` and
        :meth:`held_outputs` themselves on unit states and inputs (so the
        arithmetic is theirs, zero poles and the rigid mode included), and the
        next block's start ``z_B = P^B z₀ + Σ P^(B-1-i) (α u_i − β u_(i-1))``,
        ``P = λ^n_steps``, with the rigid mode's ``d, v`` in closed form.

        Parameters
        ----------
        n_steps : int
            Integration steps per sample.
        n_block : int
            Samples per block.

        Returns
        -------
        dict
            ``z_out`` (n_out, m, n_live) complex for ``m = 0 … n_block n_steps``; ``d_out``,
            ``v_out``, ``prev_out``, ``pulse_out`` (n_out, m); ``P``, ``alpha``, ``beta``
            (n_live,) complex; ``b_free``, ``T`` (float; 0 without a rigid mode).
        """
        n = self._n_live
        m = np.arange(n_block * n_steps + 1)
        lam = self._lam[:n]
        # λ^m = (λ^n_steps)^(m // n_steps) λ^(m % n_steps), by running products (complex ** is 10x dearer)
        within = np.cumprod(np.vstack([np.ones(n, dtype=complex), np.broadcast_to(lam, (n_steps - 1, n))]), axis=0)
        across = np.cumprod(np.vstack([np.ones(n, dtype=complex),
                                       np.broadcast_to(within[-1] * lam, (n_block, n))]), axis=0)
        z_out = self._G_live[:, None, :] * (across[m // n_steps] * within[m % n_steps])[None, :, :]
        saved = (self.z.copy(), None if self._free is None else list(self.x_free), self.u)
        free = self._free is not None

        def probe(d0: float, v0: float, u_prev: float, u: np.ndarray) -> np.ndarray:
            self.z = np.zeros_like(saved[0])
            self.z[n:] = u_prev * self._forcing_zero
            self.u = u_prev
            if free:
                self.x_free = [d0, v0, self._b_free * u_prev]
            y0 = self.output()
            z_hist, free_hist, u_hist = self.run_held(u.size, n_steps, np.arange(0), lambda s, r: u[s])
            return np.column_stack([y0, self.held_outputs(z_hist, free_hist, u_hist, n_steps)])

        try:
            zero_u = np.zeros(n_block)
            pulse = np.zeros(n_block)
            pulse[0] = 1.0
            tables = {
                "z_out": z_out,
                "d_out": probe(1.0, 0.0, 0.0, zero_u) if free else np.zeros((self._G.shape[0], m.size)),
                "v_out": probe(0.0, 1.0, 0.0, zero_u) if free else np.zeros((self._G.shape[0], m.size)),
                "prev_out": probe(0.0, 0.0, 1.0, zero_u),
                "pulse_out": probe(0.0, 0.0, 0.0, pulse),
            }
        finally:
            self.z, self.u = saved[0], saved[2]
            if free:
                self.x_free = saved[1]
        P = lam**n_steps
        tables["P"] = P
        tables["alpha"] = P * self._jump[:n] + self._advance_tables(n_steps)[3]
        tables["beta"] = P * self._jump[:n]
        tables["b_free"] = self._b_free if free else 0.0
        tables["T"] = n_steps * self.dt
        return tables

    def _advance_tables(self, n_steps: int):
        """What a held-input update needs, per unit state or input, for ``n_steps`` steps."""
        n = self._n_live
        lam = self._lam[:n]
        j = np.arange(1, n_steps + 1)
        powers = lam[:, None] ** j[None, :]
        sums = np.cumsum(np.concatenate([np.ones((n, 1)), powers[:, :-1]], axis=1), axis=1)
        forced = sums * self._forcing[:n, None]
        # outputs of the held input alone: the live poles' forced response plus the memoryless ones
        forced_out = (self._G_live @ forced).real + (self._G[:, n:] @ self._forcing[n:]).real[:, None]
        tj = self.dt * j
        # constant acceleration over the held steps: both schemes integrate it exactly
        basis = np.zeros((3, n_steps, 3))
        basis[0, :, 0], basis[0, :, 1], basis[0, :, 2] = 1.0, tj, tj**2 / 2
        basis[1, :, 1], basis[1, :, 2] = 1.0, tj
        basis[2, :, 2] = 1.0
        free_out = np.einsum("or,rjk->ojk", self._w_free, basis) if self._free is not None else None
        return powers, forced_out, powers[:, -1].copy(), forced[:, -1].copy(), free_out

    def set_input(self, u_now: float) -> None:
        """Let the input jump at the current time (a zero-order-hold switch).

        Displacements and velocities are continuous; the acceleration jumps by
        ``b Δu`` and the scheme restarts from it, so a torque held from here on
        is integrated as the constant it is.
        """
        du = float(u_now) - self.u
        if du:
            self.z += self._jump * du
            if self._free is not None:
                self.x_free[2] += self._b_free * du
            self.u = float(u_now)

    def step(self, u_next: float) -> np.ndarray:
        """Advance one step with input ``u_next`` at the new time; return the outputs."""
        u_next = float(u_next)
        z = self._lam * self.z
        z += self._p1 * u_next
        if self._p0 is not None:
            z += self._p0 * self.u
        self.z = z
        if self._free is not None:
            d, v, acc = self.x_free
            h = self.dt
            if self.scheme == "exact":
                self.x_free = [d + h * v + h * h / 2 * acc, v + h * acc, self._b_free * u_next]
            else:
                b, g, a = self.beta, self.gamma, self.alpha
                acc_new = self._b_free * ((1 + a) * u_next - a * self.u)
                self.x_free = [
                    d + h * v + h * h * ((0.5 - b) * acc + b * acc_new),
                    v + h * ((1 - g) * acc + g * acc_new),
                    acc_new,
                ]
        self.u = u_next
        return self.output()
