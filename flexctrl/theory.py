"""Closed-form Euler–Bernoulli frequencies of a uniform hub-driven arm.

The reference the FE model is compared with in reports: a uniform beam of
length ``L`` pinned on the hub axis and clamped to a hub of inertia ``J_h``,
with a tip mass ``m`` and tip inertia ``J_t``.  Hamilton's principle gives
``EI W'''' = ρA ω² W`` with

    W(0) = 0,                     EI W''(0) + J_h ω² W'(0) = 0,
    EI W'''(L) + m ω² W(L) = 0,   EI W''(L) − J_t ω² W'(L) = 0,

(``J_h = 0``: hinged-free, roots of ``tan βL = tanh βL``; ``J_h → ∞``:
clamped-free).  The determinant is written in the bounded basis
``cos βx, sin βx, e^{−βx}, e^{−β(L−x)}`` so it stays well conditioned for
high modes.
"""

from __future__ import annotations

import numpy as np

__all__ = ["arm_frequencies", "uniform_arm_frequencies"]


def _basis(bl: np.ndarray, xi: float) -> np.ndarray:
    """Rows k = 0..3: k-th derivative / β^k of the four basis functions at x = ξ L, shape (..., 4, 4)."""
    c, s = np.cos(bl * xi), np.sin(bl * xi)
    e0, e1 = np.exp(-bl * xi), np.exp(-bl * (1 - xi))
    return np.stack([
        np.stack([c, s, e0, e1], axis=-1),
        np.stack([-s, c, -e0, e1], axis=-1),
        np.stack([-c, -s, e0, e1], axis=-1),
        np.stack([s, -c, -e0, e1], axis=-1),
    ], axis=-2)


def _determinant(bl: np.ndarray, mu_h: float, mu_m: float, mu_t: float, clamped: bool) -> np.ndarray:
    """The frequency determinant at each ``β L`` of ``bl``."""
    bl = np.asarray(bl, dtype=float)
    D0, DL = _basis(bl, 0.0), _basis(bl, 1.0)
    b1, b3 = bl[..., None], bl[..., None] ** 3
    if clamped:
        hub = D0[..., 1, :]
    else:
        hub = (D0[..., 2, :] + mu_h * b3 * D0[..., 1, :]) / (1 + mu_h * b3)
    rows = [
        D0[..., 0, :],
        hub,
        (DL[..., 3, :] + mu_m * b1 * DL[..., 0, :]) / (1 + mu_m * b1),
        (DL[..., 2, :] - mu_t * b3 * DL[..., 1, :]) / (1 + mu_t * b3),
    ]
    return np.linalg.det(np.stack(rows, axis=-2))


def uniform_arm_frequencies(
    length: float,
    EI: float,
    rhoA: float,
    *,
    hub_inertia: float = 0.0,
    tip_mass: float = 0.0,
    tip_inertia: float = 0.0,
    n: int = 5,
    clamped: bool = False,
) -> np.ndarray:
    """First ``n`` nonzero natural frequencies of the uniform arm [rad/s].

    Parameters
    ----------
    length : float
        Beam length ``L`` [m].
    EI : float
        Bending stiffness [N m²].
    rhoA : float
        Mass per length [kg/m].
    hub_inertia, tip_mass, tip_inertia : float
        ``J_h`` [kg m²], ``m`` [kg], ``J_t`` [kg m²].
    n : int
        Number of frequencies.
    clamped : bool
        Clamp the hub (``W'(0) = 0``): the ``J_h → ∞`` limit.

    Returns
    -------
    omega : ndarray, shape (n,)
        Ascending natural frequencies [rad/s], the rigid mode excluded.
    """
    mu_h = hub_inertia / (rhoA * length**3)
    mu_m = tip_mass / (rhoA * length)
    mu_t = tip_inertia / (rhoA * length**3)
    grid = np.arange(1e-2, (n + 2) * np.pi + 1.0, 1e-2)
    values = _determinant(grid, mu_h, mu_m, mu_t, clamped)
    brackets = np.flatnonzero(np.sign(values[:-1]) * np.sign(values[1:]) < 0)[:n]
    # bisection on every bracket at once: 60 halvings take the 1e-2 brackets below round-off
    lo, hi = grid[brackets], grid[brackets + 1]
    f_lo = values[brackets]
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        f_mid = _determinant(mid, mu_h, mu_m, mu_t, clamped)
        left = np.sign(f_mid) == np.sign(f_lo)
        lo, f_lo = np.where(left, mid, lo), np.where(left, f_mid, f_lo)
        hi = np.where(left, hi, mid)
    bl = 0.5 * (lo + hi)
    return bl**2 / length**2 * np.sqrt(EI / rhoA)


def arm_frequencies(arm, n: int) -> np.ndarray | None:
    """Closed-form frequencies of a :class:`flexctrl.Arm` [rad/s], or ``None`` if it is not uniform.

    Parameters
    ----------
    arm : Arm
        Any arm; only a single-segment one has this closed form.
    n : int
        Number of flexible frequencies.

    Returns
    -------
    omega : ndarray, shape (n,), or None
    """
    if len(arm.segments) != 1:
        return None
    s = arm.segments[0]
    return uniform_arm_frequencies(arm.length, s.EI, s.rhoA, hub_inertia=arm.hub_inertia, tip_mass=arm.tip_mass,
                                   tip_inertia=arm.tip_inertia, n=n)
