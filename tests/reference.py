"""Independent closed-form references for the hub-driven flexible arm.

This module is used by the test-suite as an *oracle*.  It deliberately does not
import :mod:`flexctrl`; it relies only on numpy and scipy, and on formulas
derived here from first principles.

The system
----------
A uniform Euler-Bernoulli beam of length ``L`` [m], bending stiffness ``EI``
[N m^2] and mass per length ``rhoA`` [kg/m] rotates in a horizontal plane.  It
is pinned at the hub, ``w(0, t) = 0``, and clamped to a hub of rotary inertia
``J_h`` [kg m^2], so the hub angle is ``theta(t) = w'(0, t)``.  A payload of
mass ``m`` [kg] and rotary inertia ``J_t`` [kg m^2] sits at the tip ``x = L``.
``w(x, t)`` is the inertial transverse displacement (it includes the rigid
rotation) and a motor torque ``tau`` [N m] acts on the hub.

Hamilton's principle with

    T = 1/2 int rhoA w_t^2 dx + 1/2 J_h w_t'(0)^2 + 1/2 m w_t(L)^2
        + 1/2 J_t w_t'(L)^2,
    V = 1/2 int EI w''^2 dx,          delta W = tau delta w'(0),

gives, after integrating ``int EI w'' delta w'' dx`` by parts twice,

    rhoA w_tt + EI w'''' = 0                      on 0 < x < L
    w(0) = 0                                      (geometric)
    J_h w_tt'(0) = tau + EI w''(0)                (coefficient of delta w'(0))
    m w_tt(L)    = EI w'''(L)                     (coefficient of delta w(L))
    J_t w_tt'(L) = -EI w''(L)                     (coefficient of delta w'(L))

With ``tau = 0`` and ``w = W(x) exp(i omega t)``:

    W(0) = 0,                 EI W''(0) + J_h omega^2 W'(0) = 0,
    EI W'''(L) + m omega^2 W(L) = 0,   EI W''(L) - J_t omega^2 W'(L) = 0.

Numerics
--------
Every determinant is written in the dimensionless coordinate ``xi = x / L`` with
derivatives normalised by the wavenumber (``D_k f = f^(k) / lambda^k``) and with
bounded basis functions (``cos``, ``sin``, ``exp(-lambda xi)``,
``exp(-lambda (1 - xi))`` and their damped-oscillation analogues).  The
determinants are therefore entire functions of the eigenvalue parameter without
poles, of order one, and stay well conditioned far beyond ``beta L = 40``.
Roots are bracketed by sign changes on a fine grid and polished with
:func:`scipy.optimize.brentq`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import brentq

__all__ = [
    "frequencies_bvp",
    "tip_position_zeros",
    "tip_position_imaginary_zeros",
    "exact_lti_response",
]

#: Grid spacing (in beta*L or mu*L) used to bracket roots.
_SCAN_STEP = 2.5e-3
#: Smallest beta*L (or mu*L) scanned; excludes the trivial root at 0.
_SCAN_MIN = 1.0e-3
#: A polished root is accepted only if |f(root)| is this small relative to the
#: bracketing grid values (guards against sign changes through a pole).
_RESIDUAL_RATIO = 1.0e-6


# ---------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------
def _check_beam(L: float, EI: float, rhoA: float, **nonneg: float) -> None:
    for name, value in (("L", L), ("EI", EI), ("rhoA", rhoA)):
        if not (np.isfinite(value) and value > 0.0):
            raise ValueError(f"{name} must be positive and finite, got {value!r}")
    for name, value in nonneg.items():
        if not (np.isfinite(value) and value >= 0.0):
            raise ValueError(f"{name} must be >= 0 and finite, got {value!r}")


def _find_roots(
    func: Callable[[NDArray[np.float64]], NDArray[np.float64]],
    n: int,
    x_min: float = _SCAN_MIN,
    step: float = _SCAN_STEP,
    x_max: float = np.inf,
    chunk: int = 4096,
) -> NDArray[np.float64]:
    """First ``n`` sign-change roots of a vectorised real function on ``x > x_min``.

    Scans ``x_min + step * k`` in chunks, stops after ``n`` roots or at
    ``x_max``.  Two roots closer than ``step`` (or a root of even
    multiplicity) would be missed; for the beam determinants consecutive roots
    are about ``pi`` apart.
    """
    roots: list[float] = []
    k0 = 0
    while len(roots) < n:
        x = x_min + step * np.arange(k0, k0 + chunk + 1, dtype=float)
        if x[0] >= x_max:
            break
        x = x[x <= x_max] if np.isfinite(x_max) else x
        if x.size < 2:
            break
        f = np.asarray(func(x), dtype=float)
        sg = np.sign(f)
        for i in range(x.size - 1):
            if sg[i] == 0.0:  # exact hit; the last grid point belongs to the next chunk
                roots.append(float(x[i]))
                continue
            if sg[i] * sg[i + 1] < 0.0:
                r = brentq(
                    lambda v: float(func(np.array([v]))[0]),
                    x[i],
                    x[i + 1],
                    xtol=1e-15,
                    rtol=4 * np.finfo(float).eps,
                    maxiter=200,
                )
                fr = abs(float(func(np.array([r]))[0]))
                if fr <= _RESIDUAL_RATIO * max(abs(f[i]), abs(f[i + 1])):
                    roots.append(float(r))
            if len(roots) >= n:
                break
        k0 += chunk
    return np.array(sorted(roots)[:n], dtype=float)


def _osc_basis(lam: NDArray[np.float64], xi: float, k: int) -> NDArray[np.float64]:
    """Normalised k-th derivatives of the bounded basis of W'''' = lambda^4 W.

    Basis (in ``xi``): ``cos(lam xi)``, ``sin(lam xi)``, ``exp(-lam xi)``,
    ``exp(-lam (1 - xi))``; returns shape ``lam.shape + (4,)`` of
    ``f^(k)(xi) / lam^k``.
    """
    ph = lam * xi + 0.5 * k * np.pi
    return np.stack(
        [
            np.cos(ph),
            np.sin(ph),
            (-1.0) ** k * np.exp(-lam * xi),
            np.exp(-lam * (1.0 - xi)),
        ],
        axis=-1,
    )


def _freq_det(
    lam: NDArray[np.float64],
    eta_h: float,
    mu_t: float,
    eta_t: float,
    first: str,
) -> NDArray[np.float64]:
    """Scaled 4x4 frequency determinant at ``lam = beta L``.

    Rows: ``W(0) = 0``; a second condition chosen by ``first``; the tip force
    and moment conditions.  ``eta_h = J_h/(rhoA L^3)``, ``mu_t = m/(rhoA L)``,
    ``eta_t = J_t/(rhoA L^3)``.

    ``first``: ``"free"`` -> ``D2 W(0) + eta_h lam^3 D1 W(0) = 0`` (hub moment);
    ``"clamped"`` -> ``D1 W(0) = 0``; ``"tip_pinned"`` -> ``W(1) = 0``.
    Each row is divided by a positive smooth factor so entries stay O(1).
    """
    lam = np.asarray(lam, dtype=float)
    l3 = lam**3
    r1 = _osc_basis(lam, 0.0, 0)
    if first == "free":
        r2 = (_osc_basis(lam, 0.0, 2) + (eta_h * l3)[..., None] * _osc_basis(lam, 0.0, 1)) / (
            1.0 + eta_h * l3
        )[..., None]
    elif first == "clamped":
        r2 = _osc_basis(lam, 0.0, 1)
    elif first == "tip_pinned":
        r2 = _osc_basis(lam, 1.0, 0)
    else:  # pragma: no cover - internal
        raise ValueError(first)
    r3 = (_osc_basis(lam, 1.0, 3) + (mu_t * lam)[..., None] * _osc_basis(lam, 1.0, 0)) / (
        1.0 + mu_t * lam
    )[..., None]
    r4 = (_osc_basis(lam, 1.0, 2) - (eta_t * l3)[..., None] * _osc_basis(lam, 1.0, 1)) / (
        1.0 + eta_t * l3
    )[..., None]
    return np.linalg.det(np.stack([r1, r2, r3, r4], axis=-2))


def _lam_to_omega(lam: NDArray[np.float64], L: float, EI: float, rhoA: float) -> NDArray[np.float64]:
    return (lam / L) ** 2 * np.sqrt(EI / rhoA)


# ---------------------------------------------------------------------------
# 1. natural frequencies
# ---------------------------------------------------------------------------
def frequencies_bvp(
    L: float,
    EI: float,
    rhoA: float,
    hub_inertia: float = 0.0,
    tip_mass: float = 0.0,
    tip_inertia: float = 0.0,
    n: int = 5,
    hub: str = "free",
) -> NDArray[np.float64]:
    """First ``n`` nonzero natural frequencies of the hub-beam-payload system.

    Solves ``EI W'''' = rhoA omega^2 W`` on ``[0, L]``, i.e.
    ``W = a cosh(beta x) + b sinh(beta x) + c cos(beta x) + d sin(beta x)``
    with ``beta^4 = rhoA omega^2 / EI``, subject to (Hamilton's principle,
    free vibration, see the module docstring)::

        W(0) = 0
        EI W''(0) + J_h omega^2 W'(0) = 0        (hub="free")
        W'(0) = 0                                (hub="clamped")
        EI W'''(L) + m omega^2 W(L) = 0
        EI W''(L) - J_t omega^2 W'(L) = 0

    ``hub="clamped"`` is the limit ``J_h -> infinity``; its frequencies are
    also the transmission zeros ``s = +- i omega`` of torque -> hub angle.

    Parameters
    ----------
    L : float
        Beam length [m].
    EI : float
        Bending stiffness [N m^2].
    rhoA : float
        Mass per unit length [kg/m].
    hub_inertia : float, optional
        Hub rotary inertia ``J_h`` [kg m^2] (not including the beam).  Ignored
        for ``hub="clamped"``.
    tip_mass : float, optional
        Payload mass ``m`` [kg].
    tip_inertia : float, optional
        Payload rotary inertia ``J_t`` about the tip [kg m^2].
    n : int, optional
        Number of frequencies wanted.
    hub : {"free", "clamped"}, optional
        Hub boundary condition, see above.

    Returns
    -------
    ndarray, shape (n,)
        Natural frequencies ``omega`` [rad/s], ascending.  The rigid-body
        root ``omega = 0`` of ``hub="free"`` is excluded.  ``beta_n L`` is
        ``L * (rhoA omega^2 / EI)**0.25``.

    Notes
    -----
    The determinant is built in ``xi = x/L`` with the bounded basis
    ``cos, sin, exp(-lambda xi), exp(-lambda (1-xi))`` (``lambda = beta L``),
    derivatives normalised by ``lambda^k`` and rows divided by smooth positive
    factors; it has no poles and is O(1) for all ``lambda``.  Roots are
    bracketed on a grid of spacing 2.5e-3 in ``lambda`` starting at 1e-3
    and polished with :func:`scipy.optimize.brentq`.
    """
    _check_beam(L, EI, rhoA, hub_inertia=hub_inertia, tip_mass=tip_mass, tip_inertia=tip_inertia)
    if hub not in ("free", "clamped"):
        raise ValueError(f"hub must be 'free' or 'clamped', got {hub!r}")
    if int(n) != n or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    n = int(n)
    eta_h = hub_inertia / (rhoA * L**3)
    mu_t = tip_mass / (rhoA * L)
    eta_t = tip_inertia / (rhoA * L**3)
    lam = _find_roots(
        lambda x: _freq_det(x, eta_h, mu_t, eta_t, hub),
        n,
        x_max=(n + 4) * np.pi + 10.0,
    )
    if lam.size < n:  # pragma: no cover - would indicate a scanning bug
        raise RuntimeError(f"found only {lam.size} of {n} roots")
    return _lam_to_omega(lam, L, EI, rhoA)


# ---------------------------------------------------------------------------
# 2. tip-position transmission zeros
# ---------------------------------------------------------------------------
def _tip_zero_det(a: NDArray[np.float64], mu_t: float, eta_t: float) -> NDArray[np.float64]:
    """Scaled determinant for real zeros ``s``; ``a = mu L``, ``mu^4 = rhoA s^2/(4 EI)``.

    Solutions of ``W'''' = -4 a^4 W`` (in ``xi``) are spanned by the real and
    imaginary parts of ``exp(a(-1+i) xi)`` and ``exp(a(1+i)(xi-1))``; the
    normalised derivative ``D_k = d^k/d xi^k / a^k`` multiplies them by
    ``(-1+i)^k`` and ``(1+i)^k``.
    """
    a = np.asarray(a, dtype=float)[..., None]
    p1, p2 = -1.0 + 1.0j, 1.0 + 1.0j

    def row(xi: float, k: int) -> NDArray[np.float64]:
        e1 = p1**k * np.exp(a * p1 * xi)
        e2 = p2**k * np.exp(a * p2 * (xi - 1.0))
        return np.concatenate([e1.real, e1.imag, e2.real, e2.imag], axis=-1)

    a1 = a[..., 0]
    r1 = row(0.0, 0)  # W(0) = 0
    r2 = row(1.0, 0)  # W(L) = 0   (the output)
    # EI W'''(L) - m s^2 W(L) = 0  ->  D3 - 4 (m/(rhoA L)) a D0
    r3 = (row(1.0, 3) - (4.0 * mu_t * a1)[..., None] * row(1.0, 0)) / (1.0 + 4.0 * mu_t * a1)[..., None]
    # EI W''(L) + J_t s^2 W'(L) = 0  ->  D2 + 4 (J_t/(rhoA L^3)) a^3 D1
    r4 = (row(1.0, 2) + (4.0 * eta_t * a1**3)[..., None] * row(1.0, 1)) / (
        1.0 + 4.0 * eta_t * a1**3
    )[..., None]
    return np.linalg.det(np.stack([r1, r2, r3, r4], axis=-2))


def tip_position_zeros(
    L: float,
    EI: float,
    rhoA: float,
    tip_mass: float = 0.0,
    tip_inertia: float = 0.0,
    n: int = 3,
) -> NDArray[np.float64]:
    """Real transmission zeros ``s = +-z`` of torque -> tip position ``w(L)``.

    A zero is a complex frequency ``s`` at which a motion ``exp(s t) W(x)``
    exists with ``w(L, t) = 0`` while the torque is unconstrained; the hub
    moment equation only determines ``tau`` and is dropped.  The BVP is::

        EI W'''' + rhoA s^2 W = 0,
        W(0) = 0,  W(L) = 0,
        EI W'''(L) - m s^2 W(L) = 0   ->  W'''(L) = 0,
        EI W''(L) + J_t s^2 W'(L) = 0.

    For real ``s`` write ``mu^4 = rhoA s^2 / (4 EI)`` and ``a = mu L``, so

        z = 2 a^2 sqrt(EI / rhoA) / L^2      (equivalently a = L (rhoA z^2 / (4 EI))^(1/4)).

    Measuring ``xi`` from the tip, the solution that satisfies the three tip
    conditions is ``W = u2(mu xi) + 4 eta_t a^3 u3(mu xi)`` with
    ``u2 = cosh sin + sinh cos``, ``u3 = sinh sin``, ``eta_t = J_t/(rhoA L^3)``;
    the hub condition ``W = 0`` at ``xi = L`` gives the characteristic equation

        cosh(a) sin(a) + sinh(a) cos(a) + 4 eta_t a^3 sinh(a) sin(a) = 0,

    i.e. ``tan(a) = -tanh(a)`` for a bare tip (``a = 2.365020, 5.497804,
    8.639380, ...``).  If one prefers ``beta^4 = rhoA z^2 / EI`` (the form of
    the frequency equation), then ``beta L = sqrt(2) a``.

    Parameters
    ----------
    L : float
        Beam length [m].
    EI : float
        Bending stiffness [N m^2].
    rhoA : float
        Mass per unit length [kg/m].
    tip_mass : float, optional
        Payload mass ``m`` [kg].  It has **no effect**: at a zero the tip does
        not move, so the payload exerts no force (the condition reduces to
        ``W'''(L) = 0`` by a row operation with ``W(L) = 0``).  Accepted for
        symmetry with :func:`frequencies_bvp`.
    tip_inertia : float, optional
        Payload rotary inertia ``J_t`` [kg m^2].
    n : int, optional
        Number of zeros wanted.

    Returns
    -------
    ndarray, shape (n,)
        ``z`` [1/s], ascending; the transfer function has zeros at ``+z`` (right
        half plane, non-minimum phase) and ``-z``.

    Notes
    -----
    Only real zeros are returned.  For a bare tip there are no zeros on the
    imaginary axis (the condition there is ``sinh(beta L) + sin(beta L) = 0``,
    impossible for ``beta L > 0``).  For ``J_t > 0`` there is at least one
    imaginary pair; see :func:`tip_position_imaginary_zeros`.
    """
    _check_beam(L, EI, rhoA, tip_mass=tip_mass, tip_inertia=tip_inertia)
    if int(n) != n or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    n = int(n)
    mu_t = tip_mass / (rhoA * L)
    eta_t = tip_inertia / (rhoA * L**3)
    a = _find_roots(lambda x: _tip_zero_det(x, mu_t, eta_t), n, x_max=(n + 4) * np.pi + 10.0)
    if a.size < n:  # pragma: no cover
        raise RuntimeError(f"found only {a.size} of {n} zeros")
    return 2.0 * (a / L) ** 2 * np.sqrt(EI / rhoA)


def tip_position_imaginary_zeros(
    L: float,
    EI: float,
    rhoA: float,
    tip_mass: float = 0.0,
    tip_inertia: float = 0.0,
    n: int = 3,
    beta_l_max: float = 40.0,
) -> NDArray[np.float64]:
    """Imaginary-axis transmission zeros ``s = +-i omega`` of torque -> ``w(L)``.

    Same BVP as :func:`tip_position_zeros` with ``s^2 = -omega^2``:
    ``EI W'''' = rhoA omega^2 W``, ``W(0) = W(L) = 0``,
    ``EI W'''(L) + m omega^2 W(L) = 0``, ``EI W''(L) - J_t omega^2 W'(L) = 0``.
    With ``lambda = beta L``, ``beta^4 = rhoA omega^2 / EI`` the characteristic
    equation is

        sinh(lambda) + sin(lambda) = eta_t lambda^3 (cosh(lambda) - cos(lambda)),

    ``eta_t = J_t / (rhoA L^3)``.  A bare tip has no root; ``J_t > 0`` gives
    (at least) one, near ``lambda ~ eta_t^(-1/3)`` for small ``eta_t``.

    Parameters
    ----------
    L : float
        Beam length [m].
    EI : float
        Bending stiffness [N m^2].
    rhoA : float
        Mass per unit length [kg/m].
    tip_mass : float, optional
        Payload mass [kg] (no effect, see :func:`tip_position_zeros`).
    tip_inertia : float, optional
        Payload rotary inertia [kg m^2].
    n : int, optional
        Maximum number of zeros returned.
    beta_l_max : float, optional
        Search limit in ``beta L`` [-].

    Returns
    -------
    ndarray, shape (k,), k <= n
        ``omega`` [rad/s] of the zeros found with ``beta L <= beta_l_max``
        (possibly empty), ascending.
    """
    _check_beam(L, EI, rhoA, tip_mass=tip_mass, tip_inertia=tip_inertia)
    mu_t = tip_mass / (rhoA * L)
    eta_t = tip_inertia / (rhoA * L**3)
    lam = _find_roots(lambda x: _freq_det(x, 0.0, mu_t, eta_t, "tip_pinned"), int(n), x_max=beta_l_max)
    return _lam_to_omega(lam, L, EI, rhoA)


# ---------------------------------------------------------------------------
# 4. exact response to a piecewise-constant input
# ---------------------------------------------------------------------------
def exact_lti_response(
    M: ArrayLike,
    K: ArrayLike,
    B: ArrayLike,
    t: ArrayLike,
    switch_times: Sequence[float] | ArrayLike,
    levels: Sequence[float] | ArrayLike,
    outputs: ArrayLike,
) -> NDArray[np.float64]:
    """Exact response of ``M q'' + K q = B u(t)`` to a piecewise-constant input.

    The state starts at rest, ``q(0) = q'(0) = 0``.  The scalar input is

        u(t) = levels[i]   for switch_times[i] <= t < switch_times[i+1],
        u(t) = levels[-1]  for t >= switch_times[-1].

    The first-order system ``x' = A x + b u`` with ``x = [q, q']``,
    ``A = [[0, I], [-M^-1 K, 0]]``, ``b = [0, M^-1 B]`` is advanced exactly
    between consecutive events (the union of sample and switch times) with
    the Van Loan block exponential ``expm([[A, b], [0, 0]] h) = [[Phi, Gamma],
    [0, 1]]``, ``x <- Phi x + Gamma u``.  No eigen-decomposition is used, so
    this is independent of modal methods (``K`` may be singular).

    Parameters
    ----------
    M : array_like, shape (n, n)
        Symmetric positive definite mass matrix [kg, kg m^2, ...].
    K : array_like, shape (n, n)
        Symmetric positive semi-definite stiffness matrix [N/m, N m/rad, ...].
    B : array_like, shape (n,)
        Input distribution vector (generalised force per unit input).
    t : array_like, shape (n_t,)
        Sample times [s], ``>= 0``, any order (duplicates allowed).
    switch_times : array_like, shape (n_s,)
        Strictly increasing switch times [s]; ``switch_times[0]`` must be 0.
    levels : array_like, shape (n_s,)
        Input value held from each switch time to the next (the last one is
        held forever) [input units, e.g. N m].
    outputs : array_like, shape (n_out, n) or (n,)
        Output matrix ``C``; the response is ``y = C q``.

    Returns
    -------
    ndarray, shape (n_out, n_t)
        ``C q(t)`` at the sample times, in the order given.
    """
    M = np.atleast_2d(np.asarray(M, dtype=float))
    K = np.atleast_2d(np.asarray(K, dtype=float))
    B = np.asarray(B, dtype=float).reshape(-1)
    C = np.atleast_2d(np.asarray(outputs, dtype=float))
    t = np.asarray(t, dtype=float).reshape(-1)
    ts = np.asarray(switch_times, dtype=float).reshape(-1)
    lv = np.asarray(levels, dtype=float).reshape(-1)
    n = M.shape[0]
    if M.shape != (n, n) or K.shape != (n, n) or B.shape != (n,) or C.shape[1] != n:
        raise ValueError("inconsistent shapes of M, K, B, outputs")
    if ts.size == 0 or ts.size != lv.size:
        raise ValueError("switch_times and levels must be non-empty and of equal length")
    if ts[0] != 0.0 or np.any(np.diff(ts) <= 0.0):
        raise ValueError("switch_times must start at 0 and be strictly increasing")
    if t.size and (not np.all(np.isfinite(t)) or t.min() < 0.0):
        raise ValueError("sample times must be finite and >= 0")

    chol = scipy.linalg.cho_factor(M)  # raises if M is not positive definite
    F = np.zeros((2 * n + 1, 2 * n + 1))
    F[:n, n : 2 * n] = np.eye(n)
    F[n : 2 * n, :n] = -scipy.linalg.cho_solve(chol, K)
    F[n : 2 * n, 2 * n] = scipy.linalg.cho_solve(chol, B)

    cache: dict[float, NDArray[np.float64]] = {}

    def step(x: NDArray[np.float64], h: float, u: float) -> NDArray[np.float64]:
        if h == 0.0:
            return x
        E = cache.get(h)
        if E is None:
            E = scipy.linalg.expm(F * h)[: 2 * n, :]
            cache[h] = E
        return E @ np.append(x, u)

    # events: (time, kind) with switches processed before samples at equal times
    order = np.argsort(t, kind="stable")
    q_out = np.empty((n, t.size))
    x = np.zeros(2 * n)
    t_now = 0.0
    i_sw = 1  # next switch index
    u = lv[0]
    for j in order:
        tj = t[j]
        while i_sw < ts.size and ts[i_sw] <= tj:
            x = step(x, ts[i_sw] - t_now, u)
            t_now = ts[i_sw]
            u = lv[i_sw]
            i_sw += 1
        x = step(x, tj - t_now, u)
        t_now = tj
        q_out[:, j] = x[:n]
    return C @ q_out


def damped_oscillator_step(omega: float, zeta: float, t: ArrayLike) -> NDArray[np.float64]:
    """Unit-step response of ``x'' + 2 ζ ω x' + ω² x = 1`` from rest, in closed form.

    Underdamped ``ζ < 1``, critically damped ``ζ = 1``: ``(1 − e^{−ωt}(1 + ωt)) / ω²``,
    overdamped ``ζ > 1`` with real poles ``s₁,₂ = −ω (ζ ∓ √(ζ² − 1))``:
    ``(1 − (s₂ e^{s₁ t} − s₁ e^{s₂ t}) / (s₂ − s₁)) / ω²`` (e.g. Meirovitch, *Fundamentals of
    Vibrations*, §2.4).  ``t < 0`` gives 0.

    Parameters
    ----------
    omega : float
        Natural frequency [rad/s], > 0.
    zeta : float
        Damping ratio, >= 0.
    t : array_like
        Times [s].

    Returns
    -------
    x : ndarray, shape of ``t``
    """
    t = np.asarray(t, dtype=float)
    tp = np.maximum(t, 0.0)
    if zeta == 1.0:
        x = 1 - np.exp(-omega * tp) * (1 + omega * tp)
    elif zeta > 1.0:
        root = np.sqrt(zeta**2 - 1)
        s1, s2 = -omega * (zeta - root), -omega * (zeta + root)
        x = 1 - (s2 * np.exp(s1 * tp) - s1 * np.exp(s2 * tp)) / (s2 - s1)
    else:
        wd = omega * np.sqrt(1 - zeta**2)
        x = 1 - np.exp(-zeta * omega * tp) * (np.cos(wd * tp) + zeta * omega / wd * np.sin(wd * tp))
    return np.where(t >= 0, x / omega**2, 0.0)
