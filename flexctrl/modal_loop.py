"""Closed-loop eigenvalues of a low-order digital controller around the complete modal plant, by its structure.

The full-order loop of :func:`flexctrl.full_order_loop` is a dense matrix of
``2 n + n_c (+ delay)`` states, but it is made of ``n`` decoupled 2×2 blocks
(each FE mode under an exact zero-order hold), a scalar torque and a
controller of order ``n_c ≈ 14–30``.  Its characteristic polynomial factors::

    det(zI − A_cl) = Π_k p_k(z) · χ_S(z) · (1 − T(z) G_R(z))

where the *core* ``S`` (the rigid mode, the modes the controller reads as
states, the lowest modes and any strongly coupled one) is closed densely with
the controller, ``χ_S`` is its characteristic polynomial, ``T(z)`` is the
torque the core loop answers to an extra measurement (``1 × n_y``), and
``G_R(z) = Σ_{k∉S} n_k(z) / p_k(z)`` sums the other modes' transfer
functions (``p_k(z) = (z − λ_k)(z − μ_k)`` their open-loop poles,
``n_k(z) = C_k adj(zI − A_k) B_k`` a polynomial of degree 1).  So

- each remaining mode ``j`` keeps a pole pair that solves the scalar equation
  ``(z − λ_j)(z − μ_j) = r_j(z) = T(z) n_j(z) / (1 − T(z) G_{R∖j}(z))``,
  found by fixed-point iteration from ``λ_j`` on the root of that quadratic
  nearest it: ``z − λ_j = 2 r / (d + √(d² + 4 r))``, ``d = λ_j − μ_j``.
  The shift ``δ = z − λ_j`` is computed as a difference, so ``|z| − 1``
  comes out as ``expm1(Re(s_j) T + log|1 + δ/λ_j|)`` with
  ``λ_j = e^{s_j T}`` from the continuous pole: an undamped mode the loop
  does not touch is on the circle exactly, and a shift of 1e-12 is resolved;
- each core pole is an eigenvalue of the core matrix with the other modes fed
  back at that pole, ``A_S + E G_R(z) U / (1 − D_T G_R(z))``, found by the
  same fixed point (one small dense eigen-solve per pole and step).

Accepted only when every fixed point converged and every root stayed far
from every other pole (a mode's root within 5 % of its distance to the
nearest, a core pole's within 25 %); otherwise the
offending modes join the core and the solve is repeated, and a core that
grows beyond :data:`CORE_LIMIT` states returns ``None`` (the caller then
uses the dense eigen-solve).  Cost: one ``(roots × modes)`` complex sum per
step (two steps) instead of an ``O(n³)`` nonsymmetric eigen-solve.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg as la

from .loop import close_loop, controller_parts, read_rows
from .fe import FEModel
from .modal import ModalResult
from .plant import PLANT_OUTPUTS, state_names, modal_io, zoh_blocks

__all__ = ["CORE_LIMIT", "LoopSpectrum", "ModalLoop", "loop_spectrum", "modal_loop"]

#: Largest core (states) solved densely before giving up on the structure.
CORE_LIMIT = 400

#: A mode joins the core when its first-order shift exceeds this fraction of its distance to other poles.
_COUPLED = 0.05

#: A converged core root is taken when it stayed within this fraction of its distance to the other poles
#: (its equation is exact, so this only guards against converging to a neighbour's root).
_APART = 0.25

#: Relative size below which a control or observation path counts as absent (round-off of exact zeros; the
#: dense verdict in :mod:`flexctrl.stability` uses the same).
PATH_TOL = 1e-9

_EPS = np.finfo(float).eps
_CHUNK = 256  # roots per block of the (roots × modes) sums: ~4 MB temporaries at 1024 elements


@dataclass(frozen=True, eq=False)
class ModalLoop:
    """The full-order loop in pieces: one 2×2 block per FE mode, the read rows and the controller.

    Attributes
    ----------
    omega, damping : ndarray, shape (n,)
        Natural frequency [rad/s] and modal damping ``2 ζ ω`` [1/s] of every mode (rigid first).
    A : ndarray, shape (n, 2, 2)
        Each mode's exact ZOH step on ``[η_k, η̇_k]`` (the plant's states ``k`` and ``n + k``).
    B : ndarray, shape (n, 2)
        Its torque input.
    C : ndarray, shape (n_y, n, 2)
        What the controller reads of each mode.
    Dy : ndarray, shape (n_y, 1)
        Torque feedthrough of the readings.
    Ac, Bc, Cc, Dc : ndarray
        The controller on those readings (``target`` dropped).
    delay : int
        Measurement delay [samples].
    dt : float
        Sample time [s].
    forced_core : ndarray of int
        Modes always solved densely: free (rigid) modes and the modes the controller reads as states.
    """

    omega: np.ndarray
    damping: np.ndarray
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    Dy: np.ndarray
    Ac: np.ndarray
    Bc: np.ndarray
    Cc: np.ndarray
    Dc: np.ndarray
    delay: int
    dt: float
    forced_core: np.ndarray

    @property
    def n_states(self) -> int:
        """States of the whole loop: plant, controller, delay line."""
        return 2 * self.omega.size + self.Ac.shape[0] + self.delay * self.C.shape[0]


@dataclass(frozen=True, eq=False)
class LoopSpectrum:
    """Closed-loop eigenvalues with what a verdict needs of each.

    Attributes
    ----------
    poles : ndarray of complex, shape (n,)
    gap : ndarray, shape (n,)
        ``|z| − 1``, accurate as a difference for the modes outside the core.
    tolerance : ndarray, shape (n,)
        Round-off bound of each ``|z|`` (see :func:`loop_spectrum`).
    mode : ndarray of int, shape (n,)
        The FE mode carrying most of each eigenvector's modal energy.
    uncoupled : ndarray of bool, shape (n,)
        No control or no observation path to the eigenvalue (as :func:`flexctrl.stability`'s dense test).
    core : ndarray of bool, shape (n_modes,)
        The modes solved densely.
    """

    poles: np.ndarray
    gap: np.ndarray
    tolerance: np.ndarray
    mode: np.ndarray
    uncoupled: np.ndarray
    core: np.ndarray


def modal_loop(fe: FEModel, controller, modes: ModalResult, delay: int = 0) -> ModalLoop:
    """The pieces of :func:`flexctrl.full_order_loop` for the same ``fe``, discrete ``controller`` and ``modes``.

    Parameters
    ----------
    fe : FEModel
    controller : control.StateSpace
        Discrete controller (see :func:`flexctrl.closed_loop_verdict`).
    modes : ModalResult
        Complete modal basis of ``fe`` (its damping is the loop's).
    delay : int
        Measurement delay [samples].

    Returns
    -------
    ModalLoop
    """
    names, Ac, Bc, Cc, Dc = controller_parts(controller)
    outputs = [n for n in names if n in PLANT_OUTPUTS] or ["hub_angle"]
    n = modes.omega.size
    b, C, D = modal_io(fe, modes, outputs)
    states = state_names(n - 1)
    Cy, Dy = read_rows(names, C, D, outputs, states)
    dt = float(controller.dt)
    A, B = zoh_blocks(modes.omega, modes.modal_damping, b, dt)
    read_states = {states.index(m) % n for m in names if m in states}
    # a rigid mode, and critically damped ones (a double pole: no pair of distinct roots to start from)
    critical = np.abs(modes.modal_damping - 2 * modes.omega) <= 1e-8 * 2 * modes.omega
    free = set(np.flatnonzero((modes.omega == 0) | critical).tolist())
    forced = np.array(sorted(read_states | free | {0}), dtype=int)
    Cm = np.stack([Cy[:, :n], Cy[:, n:]], axis=2)
    return ModalLoop(omega=np.asarray(modes.omega, dtype=float), damping=np.asarray(modes.modal_damping, dtype=float),
                     A=A, B=B, C=Cm, Dy=Dy, Ac=Ac, Bc=Bc, Cc=Cc, Dc=Dc, delay=int(delay), dt=dt, forced_core=forced)


def _open_loop_poles(omega: np.ndarray, c: np.ndarray, dt: float):
    """Both poles of each mode's ZOH step, ``λ = e^{sT}``, from the continuous ones (``Re(s) T`` kept apart)."""
    sigma = c / 2
    under = sigma < omega
    wd = np.sqrt(np.where(under, omega**2 - sigma**2, 0.0))
    root = np.sqrt(np.where(under, 0.0, sigma**2 - omega**2))
    # overdamped: s1 = -(σ + √(σ² − ω²)), s2 = ω² / s1 (no cancellation)
    s1 = np.where(under, -sigma, -(sigma + root))
    s2 = np.where(under, -sigma, np.divide(omega**2, s1, out=np.zeros_like(s1), where=s1 != 0))
    lam = np.exp(s1 * dt) * np.where(under, np.exp(1j * wd * dt), 1.0)
    mu = np.exp(s2 * dt) * np.where(under, np.exp(-1j * wd * dt), 1.0)
    return lam, mu, s1 * dt, s2 * dt


def _numerators(loop: ModalLoop) -> tuple[np.ndarray, np.ndarray]:
    """``n_k(z) = α_k z + β_k``: ``C_k adj(zI − A_k) B_k`` with ``adj(zI − A) = z I + A − tr(A) I``."""
    A, B = loop.A, loop.B
    tr = A[:, 0, 0] + A[:, 1, 1]
    AB = np.einsum("kij,kj->ki", A, B) - tr[:, None] * B
    alpha = np.einsum("ykj,kj->yk", loop.C, B)
    beta = np.einsum("ykj,kj->yk", loop.C, AB)
    return alpha, beta


class _Core:
    """The core modes closed densely with the controller, and its response ``T(z)`` to an extra measurement."""

    def __init__(self, loop: ModalLoop, core: np.ndarray):
        m = core.size
        A = np.zeros((2 * m, 2 * m))
        i = np.arange(m)
        for r in range(2):
            for c in range(2):
                A[i + r * m, i + c * m] = loop.A[core, r, c]
        B = np.concatenate([loop.B[core, 0], loop.B[core, 1]])[:, None]
        Cy = np.concatenate([loop.C[:, core, 0], loop.C[:, core, 1]], axis=1)
        self.modes = core
        self.m = m
        self.Acl, self.U, self.E, self.DT = close_loop(A, B, Cy, loop.Dy, loop.Ac, loop.Bc, loop.Cc, loop.Dc, loop.delay)
        self.Ab, scale = la.matrix_balance(self.Acl, permute=False, scale=True)
        self.scale = np.diag(scale).copy()
        lam, W, V = la.eig(self.Ab, left=True, right=True)
        self.poles = lam
        self.V, self.W = V, W        # unit right and left eigenvectors of the balanced core
        self.UV = (self.U * self.scale) @ V
        try:
            self.VE = la.solve(V, self.E / self.scale[:, None])
            self.modal = np.linalg.cond(V) < 1e8
        except la.LinAlgError:
            self.modal = False

    def T(self, z: np.ndarray) -> np.ndarray:
        """``T(z)``, shape (len(z), n_y)."""
        if self.modal:
            return ((self.UV[None, :] / (z[:, None] - self.poles[None, :])) @ self.VE) + self.DT[None, :]
        eye = np.eye(self.Acl.shape[0])
        X = np.linalg.solve(z[:, None, None] * eye - self.Acl[None], np.broadcast_to(self.E, (z.size, *self.E.shape)))
        return np.einsum("j,zjy->zy", self.U, X) + self.DT[None, :]


def _mode_sums(z: np.ndarray, owner: np.ndarray, lam, mu, alpha, beta) -> np.ndarray:
    """``Σ_k n_k(z_i) / p_k(z_i)`` over the given modes except ``owner[i]`` (index into them, or −1): (len(z), n_y)."""
    out = np.empty((z.size, alpha.shape[0]), dtype=complex)
    for s in range(0, z.size, _CHUNK):
        zz = z[s:s + _CHUNK, None]
        den = (zz - lam[None, :]) * (zz - mu[None, :])
        own = owner[s:s + _CHUNK]
        rows = np.flatnonzero(own >= 0)
        den[rows, own[rows]] = 0.0  # a root's own mode is not in its sum
        # nor a pole it sits on (coincident poles: such a root fails the room check, and its mode joins the core)
        P = np.divide(1.0, den, out=np.zeros_like(den), where=den != 0)
        out[s:s + _CHUNK] = P @ beta.T + (zz * P) @ alpha.T
    return out


def _near_root(r: np.ndarray, d: np.ndarray) -> np.ndarray:
    """The root ``δ`` of ``δ (δ + d) = r`` nearest 0 (stable: no cancellation when ``r ≪ d²``)."""
    root = np.sqrt(d * d + 4 * r)
    root = np.where(np.real(np.conj(d) * root) < 0, -root, root)
    den = d + root
    return np.divide(2 * r, den, out=np.zeros_like(den), where=den != 0)


def loop_spectrum(loop: ModalLoop, *, core: np.ndarray | None = None, max_rounds: int = 4) -> LoopSpectrum | None:
    """All closed-loop eigenvalues of the loop from its structure (see the module docstring).

    The round-off bound of each ``|z_k|`` is the dense verdict's first-order
    bound ``10 · n · eps · ‖Â‖₁ · κ_k`` for the same loop matrix, with the
    loop balanced mode by mode (each 2×2 block scaled so that it is a damped
    rotation, the core by LAPACK): ``‖Â‖₁`` is the largest of the balanced
    core's and the blocks' 1-norms, ``κ_k`` the condition number of the
    eigenvalue in its own block (the coupled 2×2 of a mode, the balanced core
    matrix of a core pole).  It bounds what a perturbation of the balanced
    loop matrix's entries by ``eps`` could do, so it belongs to the loop, not
    to the solver: the structured shifts are accurate far below it, but a
    shift under it is not evidence, exactly as in the dense verdict.  Any
    diagonal balancing gives a valid bound; the blockwise one makes an
    undamped block a rotation (``κ = 1``), where LAPACK's balancing of the
    whole matrix can leave a weakly coupled high mode's ``κ`` ~10³ larger
    (measured: a 2.2e6 rad/s mode of a hub angle + tip rate LQG on 128
    elements, ``|z| − 1 = 1.479e-10`` by both solves, within the dense bound
    3.9e-9, outside this one, 6.8e-12).  On the bundled designs both bounds
    classify every eigenvalue alike (tests/test_modal_loop.py).

    Parameters
    ----------
    loop : ModalLoop
    core : ndarray of bool, shape (n,), optional
        Modes to start the core with (``LoopSpectrum.core`` of a similar loop, e.g. less damped).
    max_rounds : int
        Times the core may grow before giving up.

    Returns
    -------
    LoopSpectrum or None
        ``None`` when the structure does not apply (a mode's coupling is not
        small and the core would exceed :data:`CORE_LIMIT` states, or a fixed
        point did not converge): use the dense eigen-solve.
    """
    n = loop.omega.size
    n_y = loop.C.shape[0]
    lam, mu, slam, smu = _open_loop_poles(loop.omega, loop.damping, loop.dt)
    alpha, beta = _numerators(loop)
    # start: forced modes and as many of the lowest modes as the controller has pole pairs
    in_core = np.zeros(n, dtype=bool)
    in_core[loop.forced_core] = True
    in_core[: min(n, 1 + math.ceil(loop.Ac.shape[0] / 2))] = True
    if core is not None:
        in_core |= core
    for _ in range(max_rounds):
        if 2 * in_core.sum() + loop.Ac.shape[0] + loop.delay * n_y > CORE_LIMIT:
            return None
        # coincident poles (e.g. heavily overdamped modes' fast poles, all e^{sT} = 0) divide by zero: such
        # roots fail the checks below and their modes join the core
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            result = _solve(loop, in_core, lam, mu, slam, smu, alpha, beta)
        if isinstance(result, LoopSpectrum):
            return result
        if result is None or not result.any():
            return None
        in_core |= result
    return None


def _solve(loop: ModalLoop, in_core: np.ndarray, lam, mu, slam, smu, alpha, beta):
    """One attempt with the given core: a LoopSpectrum, or the modes that must join the core (bool), or None."""
    n = loop.omega.size
    core = _Core(loop, np.flatnonzero(in_core))
    rest = np.flatnonzero(~in_core)
    lr, mr, ar, br = lam[rest], mu[rest], alpha[:, rest], beta[:, rest]
    # one root per conjugate pair (the loop is real), both for a real pair (overdamped)
    real_pair = np.abs(lr.imag) == 0
    rest_idx = np.concatenate([np.arange(rest.size), np.flatnonzero(real_pair)])
    start = np.concatenate([lr, mr[real_pair]])
    other = np.concatenate([mr, lr[real_pair]])
    d = start - other
    # distance of each start to every other open-loop pole and to the core's poles: the room its root has
    room = np.abs(d)
    allp = np.concatenate([lr, mr])
    if rest.size > 1:
        from scipy.spatial import cKDTree

        # nearest open-loop poles by a k-d tree (the own pair excluded): O(n log n), not (roots × modes)
        dist, idx = cKDTree(np.stack([allp.real, allp.imag], axis=1)).query(
            np.stack([start.real, start.imag], axis=1), k=min(3, allp.size))
        own = (idx == rest_idx[:, None]) | (idx == rest_idx[:, None] + rest.size)
        room = np.minimum(room, np.where(own, np.inf, dist).min(axis=1))
    if core.poles.size:
        room = np.minimum(room, np.abs(start[:, None] - core.poles[None, :]).min(axis=1))
    nj = lambda z, idx: ar[:, idx].T * z[:, None] + br[:, idx].T  # noqa: E731  (roots, n_y)

    def fixed_point(S, z0, steps):
        z = z0.copy()
        for _ in range(steps):
            Tz = core.T(z)
            r = np.einsum("iy,iy->i", Tz, nj(z, rest_idx)) / (1.0 - np.einsum("iy,iy->i", Tz, S))
            z_new = start + _near_root(r, d)
            dz = np.abs(z_new - z)
            z = z_new
            if np.all(dz <= 4 * _EPS * np.maximum(np.abs(z - start), _EPS)):
                break
        return z, dz, Tz, r

    # first order at the open-loop poles: modes whose shift is not small join the core
    S = _mode_sums(start, rest_idx, lr, mr, ar, br)
    z, _, _, _ = fixed_point(S, start, 1)
    strong = ~(np.abs(z - start) <= _COUPLED * room)  # NaN (a pole shared with another mode) too
    if strong.any():
        grow = np.zeros(n, dtype=bool)
        grow[rest[rest_idx[strong]]] = True
        return grow
    z, _, _, _ = fixed_point(S, start, 50)
    # the other modes' sum again at the roots that moved: where |δ| < 1e-7 × room the sum's terms
    # change by less than that fraction, and the root by less than 1e-7 |δ|; then at the roots that still
    # move (a few outer steps: the sum varies on the scale of the room, the root by a fraction of it)
    redo = np.flatnonzero(np.abs(z - start) > 1e-7 * room)
    for _ in range(8):
        if not redo.size:
            break
        S[redo] = _mode_sums(z[redo], rest_idx[redo], lr, mr, ar, br)
        z2, dz, Tz, r = fixed_point(S, z, 50)
        moved = np.abs(z2 - z)
        z = z2
        redo = np.flatnonzero(~(moved <= 1e-6 * np.abs(z - start) + 16 * _EPS))
    z2, dz, Tz, r = fixed_point(S, z, 1)
    moved = np.abs(z2 - z)
    delta = z2 - start
    ok = (moved <= 1e-6 * np.abs(delta) + 16 * _EPS) & (np.abs(delta) <= _COUPLED * room) & ~np.isin(
        np.arange(z.size), redo)
    if not ok.all():
        grow = np.zeros(n, dtype=bool)
        grow[rest[rest_idx[~ok]]] = True
        return grow
    z = z2

    # core poles with the other modes fed back at each (fixed point on a small eigen-solve per pole)
    core_z, core_right, core_left, core_kappa = _core_roots(core, lr, mr, ar, br)
    if core_z is None:
        return None
    if rest.size and core_z.size:
        if not np.abs(core_z[:, None] - allp[None, :]).min() >= 1e-8:
            return None

    return _spectrum(loop, core, in_core, rest, rest_idx, real_pair, start, z, S, Tz, slam, smu,
                     (core_z, core_right, core_left, core_kappa))


def _spectrum(loop: ModalLoop, core: "_Core", in_core: np.ndarray, rest: np.ndarray, rest_idx: np.ndarray,
              real_pair: np.ndarray, start: np.ndarray, z: np.ndarray, S: np.ndarray, Tz: np.ndarray, slam, smu,
              core_roots: tuple) -> "LoopSpectrum | None":
    """The evidence for the verdict from the converged roots of :func:`_solve`: every pole with its distance to
    the unit circle, its round-off tolerance, its mode and whether the loop reaches it (None if not finite)."""
    core_z, core_right, core_left, core_kappa = core_roots
    n_tot = loop.n_states
    # balanced blocks: position scaled by ω_k, so an undamped block is a rotation of 1-norm |cos| + |sin|
    wr = np.where(loop.omega[rest] > 0, loop.omega[rest], 1.0)
    Ar = loop.A[rest]
    block_norm = np.max(np.abs(Ar[:, 0, 0]) + np.abs(Ar[:, 1, 0]) / wr, initial=0.0)
    block_norm = max(block_norm, np.max(np.abs(Ar[:, 0, 1]) * wr + np.abs(Ar[:, 1, 1]), initial=0.0))
    norm = max(np.linalg.norm(core.Ab, 1) if core.Ab.size else 0.0, block_norm)
    scale = 10 * n_tot * _EPS * norm
    U_norm = math.hypot(np.linalg.norm(core.U), _read_norm(loop, rest))
    B_norm = np.linalg.norm(loop.B)

    # truncated roots: the mode's own 2x2 with the loop it sees, T~ = T / (1 - T S)
    Tt = Tz / (1.0 - np.einsum("iy,iy->i", Tz, S))[:, None]
    k = rest[rest_idx]
    Cm = loop.C[:, k, :]                                   # (n_y, roots, 2)
    row = np.einsum("iy,yij->ij", Tt, Cm)                   # T~ C_k: (roots, 2)
    Aeff = loop.A[k] + loop.B[k][:, :, None] * row[:, None, :]
    M = z[:, None, None] * np.eye(2) - Aeff
    right = _null_right(M)
    left = _null_left(M)
    u = np.einsum("ij,ij->i", row, right)
    silent = np.abs(u) <= PATH_TOL * U_norm * np.linalg.norm(right, axis=1)
    reach = np.abs(np.einsum("ij,ij->i", left.conj(), loop.B[k]))
    unreachable = reach <= PATH_TOL * B_norm * np.linalg.norm(left, axis=1)
    w = np.where(loop.omega[k] > 0, loop.omega[k], 1.0)
    rb = right * np.stack([w, np.ones_like(w)], axis=1)     # balanced coordinates
    lb = left / np.stack([w, np.ones_like(w)], axis=1)
    kappa = (np.linalg.norm(rb, axis=1) * np.linalg.norm(lb, axis=1)
             / np.maximum(np.abs(np.einsum("ij,ij->i", lb.conj(), rb)), 1e-300))
    q = (z - start) / start
    log_mod = np.concatenate([slam[rest].real, smu[rest][real_pair].real])
    gap = np.expm1(log_mod + 0.5 * np.log1p(2 * q.real + np.abs(q) ** 2))
    trunc_uncoupled = silent | unreachable

    # mirror the complex roots (conjugate pairs)
    cplx = ~real_pair
    n_c = rest.size
    t_poles = np.concatenate([z[:n_c], np.conj(z[:n_c][cplx]), z[n_c:]])
    t_gap = np.concatenate([gap[:n_c], gap[:n_c][cplx], gap[n_c:]])
    t_kappa = np.concatenate([kappa[:n_c], kappa[:n_c][cplx], kappa[n_c:]])
    t_mode = np.concatenate([k[:n_c], k[:n_c][cplx], k[n_c:]])
    t_unc = np.concatenate([trunc_uncoupled[:n_c], trunc_uncoupled[:n_c][cplx], trunc_uncoupled[n_c:]])

    # core poles: mode of the eigenvector's energy (core part and the other modes' response), coupling test
    c_mode, c_unc = _core_evidence(loop, core, core_z, core_right, core_left, rest, U_norm, B_norm)
    poles = np.concatenate([core_z, t_poles])
    gaps = np.concatenate([np.abs(core_z) - 1.0, t_gap])
    if not (np.all(np.isfinite(poles)) and np.all(np.isfinite(gaps))):
        return None
    return LoopSpectrum(
        poles=poles,
        gap=gaps,
        tolerance=scale * np.concatenate([core_kappa, t_kappa]),
        mode=np.concatenate([c_mode, t_mode]).astype(int),
        uncoupled=np.concatenate([c_unc, t_unc]).astype(bool),
        core=in_core.copy(),
    )


def _read_norm(loop: ModalLoop, rest: np.ndarray) -> float:
    """‖U‖ over the plant states outside the core (only a direct feedthrough reads them in ``U``)."""
    if loop.delay or not np.any(loop.Dc):
        return 0.0
    gain = 1.0 / (1.0 - float(loop.Dc @ loop.Dy)) if np.any(loop.Dy) else 1.0
    return float(np.linalg.norm(gain * np.einsum("y,ykj->kj", loop.Dc[0], loop.C[:, rest, :])))


def _null_right(M: np.ndarray) -> np.ndarray:
    """Unit null vector of each (nearly) singular 2×2, from its larger row."""
    r0 = np.stack([M[:, 0, 1], -M[:, 0, 0]], axis=1)
    r1 = np.stack([M[:, 1, 1], -M[:, 1, 0]], axis=1)
    v = np.where((np.linalg.norm(r0, axis=1) >= np.linalg.norm(r1, axis=1))[:, None], r0, r1)
    return v / np.linalg.norm(v, axis=1)[:, None]


def _null_left(M: np.ndarray) -> np.ndarray:
    """Unit ``y`` with ``yᴴ M = 0`` for each (nearly) singular 2×2."""
    return _null_right(np.conj(np.transpose(M, (0, 2, 1))))


def _core_roots(core: _Core, lr, mr, ar, br, steps: int = 60):
    """Each core pole with the remaining modes fed back at it: eigenvalues, right/left vectors, condition numbers.

    A pole well apart from the other core poles solves the scalar equation
    ``(z − p_c)(1 − T_{∖c}(z) G(z)) = R_c G(z)`` (``R_c`` the residue of ``T``
    at ``p_c``) by fixed point, all poles at once; the others are eigenvalues
    of the core matrix with ``G(z)`` fed back at them (one small eigen-solve
    per pole and step), assigned to the poles by a minimum-distance matching.
    """
    m = core.poles.size
    if m == 0:
        return np.zeros(0, complex), np.zeros((0, 0)), np.zeros((0, 0)), np.zeros(0)
    none = -np.ones(m, dtype=int)
    p = core.poles
    n_y = core.E.shape[1]

    def G_at(z):
        return _mode_sums(z, none, lr, mr, ar, br) if lr.size else np.zeros((z.size, n_y), complex)

    V, W = core.V, core.W
    kappa = 1.0 / np.maximum(np.abs(np.einsum("ij,ij->j", W.conj(), V)), 1e-300)
    right, left = V.copy(), W.copy()
    sep = np.abs(p[:, None] - p[None, :]) + np.diag(np.full(m, np.inf))
    room = sep.min(axis=1)
    if lr.size:
        room = np.minimum(room, np.abs(p[:, None] - np.concatenate([lr, mr])[None, :]).min(axis=1))
    z = p.copy()
    scalar = np.zeros(m, dtype=bool)
    if core.modal:
        R = core.UV[:, None] * core.VE                      # residues of T: (m, n_y)
        first = None
        for _ in range(steps):
            G = G_at(z)
            inv = 1.0 / (z[:, None] - p[None, :] + np.diag(np.ones(m)))
            np.fill_diagonal(inv, 0.0)
            T_rest = inv @ R + core.DT[None, :]
            z_new = p + np.einsum("iy,iy->i", R, G) / (1.0 - np.einsum("iy,iy->i", T_rest, G))
            if first is None:
                first = np.abs(z_new - p)
            dz = np.abs(z_new - z)
            z = z_new
            if np.all(dz <= 1e-14):
                break
        scalar = (dz <= 1e-13) & (np.abs(z - p) <= _APART * room)
        if not scalar.all():
            _clusters(core, G_at, R, p, first, ~scalar, z, right, left, kappa, scalar, lr, mr, steps)
    todo = np.flatnonzero(~scalar)
    if todo.size:
        zt, rt, lt, kt = _core_roots_dense(core, G_at, z, todo, steps)
        if zt is None:
            return None, None, None, None
        z[todo], right[:, todo], left[:, todo], kappa[todo] = zt, rt, lt, kt
    # back to the core's own coordinates
    return z, core.scale[:, None] * right, left / core.scale[:, None], kappa


def _clusters(core: _Core, G_at, R, p, first, todo, z, right, left, kappa, done, lr, mr, steps):
    """Close core poles solved together: eigenvalues of their own k×k modal block with the rest folded in.

    In the core's eigenvector basis the fed-back core matrix is ``Λ + ẽ ũ`` (rank one), so the
    poles of a cluster ``C`` are the eigenvalues of ``Λ_C + ẽ_C ũ_C / h(z)``, ``h = 1 − Σ_{i∉C} R_i ĝ / (z − p_i)``.
    Fills ``z``, ``right``, ``left``, ``kappa`` and marks ``done`` where it converged.
    """
    from scipy.optimize import linear_sum_assignment

    m = p.size
    reach = 20 * np.maximum(first, 1e-12)
    near = (np.abs(p[:, None] - p[None, :]) < np.maximum(reach[:, None], reach[None, :])) & (todo[:, None] | todo[None, :])
    label = -np.ones(m, dtype=int)
    for c in np.flatnonzero(todo):  # connected components of "near"
        if label[c] >= 0:
            continue
        stack, label[c] = [c], c
        while stack:
            a = stack.pop()
            for b in np.flatnonzero(near[a] & (label < 0)):
                label[b] = c
                stack.append(b)
    Vinv = la.inv(core.V)
    other = np.concatenate([lr, mr])
    for c in np.unique(label[label >= 0]):
        C = np.flatnonzero(label == c)
        if C.size > 8:
            continue
        out = np.setdiff1d(np.arange(m), C)
        zc = p[C].copy()
        for _ in range(steps):
            G = G_at(zc)
            z_new = zc.copy()
            mats = []
            for j in range(C.size):
                g = G[j] / (1.0 - core.DT @ G[j])
                h = 1.0 - np.sum((R[out] @ g) / (zc[j] - p[out]))
                M = np.diag(p[C]) + np.outer(core.VE[C] @ g, core.UV[C]) / h
                e = la.eigvals(M)
                rows, cols = linear_sum_assignment(np.abs(e[:, None] - zc[None, :]))
                z_new[j] = e[rows[cols == j][0]]
                mats.append(M)
            dz = np.abs(z_new - zc).max()
            zc = z_new
            if dz <= 1e-14:
                break
        gap_out = min(np.abs(p[C][:, None] - p[out][None, :]).min(initial=np.inf),
                      np.abs(p[C][:, None] - other[None, :]).min(initial=np.inf))
        if not (dz <= 1e-13 and np.abs(zc - p[C]).max() <= _APART * gap_out):  # NaN fails too
            continue
        for j, M in enumerate(mats):
            e, yl, xr = la.eig(M, left=True, right=True)
            i = int(np.argmin(np.abs(e - zc[j])))
            r_full = core.V[:, C] @ xr[:, i]
            l_full = Vinv[C, :].conj().T @ yl[:, i]
            r_full /= np.linalg.norm(r_full)
            l_full /= np.linalg.norm(l_full)
            right[:, C[j]], left[:, C[j]] = r_full, l_full
            kappa[C[j]] = 1.0 / max(abs(np.vdot(l_full, r_full)), 1e-300)
        z[C] = zc
        done[C] = True


def _core_roots_dense(core: _Core, G_at, z0: np.ndarray, todo: np.ndarray, steps: int):
    """The poles ``todo`` of :func:`_core_roots` as eigenvalues of the core matrix with ``G(z)`` fed back."""
    from scipy.optimize import linear_sum_assignment

    Eb, Ub = core.E / core.scale[:, None], core.U * core.scale
    z = z0.copy()
    mats = {}
    last = np.inf
    for _ in range(steps):
        G = G_at(z[todo])
        z_new = z.copy()
        for g, c in zip(G, todo):
            g = g / (1.0 - core.DT @ g)
            A = core.Ab + np.outer(Eb @ g, Ub)
            e = la.eigvals(A)
            rows, cols = linear_sum_assignment(np.abs(e[:, None] - z[None, :]))
            z_new[c] = e[rows[cols == c][0]]
            mats[c] = A
        dz = np.abs(z_new - z).max(initial=0.0)
        z = z_new
        if dz <= 1e-12 or (dz <= 1e-10 and dz > 0.5 * last):  # converged, or stagnant at round-off
            break
        last = dz
    if not dz <= 1e-10:  # clustered core poles stagnate at the eigen-solver's round-off (~1e-12); more is divergence
        return None, None, None, None
    m = core.poles.size
    right = np.empty((m, todo.size), complex)
    left = np.empty((m, todo.size), complex)
    kappa = np.empty(todo.size)
    for j, c in enumerate(todo):
        e, yl, xr = la.eig(mats[c], left=True, right=True)
        i = int(np.argmin(np.abs(e - z[c])))
        right[:, j], left[:, j] = xr[:, i], yl[:, i]
        kappa[j] = 1.0 / max(abs(np.vdot(yl[:, i], xr[:, i])), 1e-300)
    return z[todo], right, left, kappa


def _core_evidence(loop: ModalLoop, core: _Core, z, right, left, rest, U_norm, B_norm):
    """The FE mode of each core eigenvector (modal energy ω²|η|² + |η̇|²) and the dense path's coupling test."""
    m = core.m
    mode = np.empty(z.size, dtype=int)
    unc = np.empty(z.size, dtype=bool)
    w_core = loop.omega[core.modes]
    Ar, Br = loop.A[rest], loop.B[rest]
    w_rest = loop.omega[rest]
    for c in range(z.size):
        x = right[:, c]
        e_core = w_core**2 * np.abs(x[:m]) ** 2 + np.abs(x[m:2 * m]) ** 2
        u = core.U @ x
        norm_x = np.linalg.norm(x)
        best, e_best = core.modes[int(np.argmax(e_core))], e_core.max(initial=0.0)
        if rest.size:
            # the other modes' share: x_k = (zI − A_k)⁻¹ B_k τ
            zz = z[c]
            det = (zz - Ar[:, 0, 0]) * (zz - Ar[:, 1, 1]) - Ar[:, 0, 1] * Ar[:, 1, 0]
            p = ((zz - Ar[:, 1, 1]) * Br[:, 0] + Ar[:, 0, 1] * Br[:, 1]) / det * u
            v = (Ar[:, 1, 0] * Br[:, 0] + (zz - Ar[:, 0, 0]) * Br[:, 1]) / det * u
            e_rest = w_rest**2 * np.abs(p) ** 2 + np.abs(v) ** 2
            norm_x = math.sqrt(norm_x**2 + float(np.sum(np.abs(p) ** 2 + np.abs(v) ** 2)))
            j = int(np.argmax(e_rest))
            if e_rest[j] > e_best:
                best = rest[j]
        mode[c] = best
        silent = abs(u) <= PATH_TOL * U_norm * norm_x
        yp, yr = left[:2 * m, c], left[2 * m:, c]
        Bc = np.concatenate([loop.B[core.modes, 0], loop.B[core.modes, 1]])
        unreachable = (abs(np.vdot(yp, Bc)) <= PATH_TOL * B_norm * np.linalg.norm(yp)
                       and np.linalg.norm(yr) <= PATH_TOL * np.linalg.norm(left[:, c]))
        unc[c] = silent or unreachable
    return mode, unc
