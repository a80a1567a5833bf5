"""Hermite cubic Euler–Bernoulli beam element: shape functions and matrices.

Pure functions of scalars (scikit-fem's style).  Element DOFs are ordered
``[w_i, w'_i, w_j, w'_j]`` (displacement, slope at the left node, then the
right node).  The shape functions are the paper's Eq. (8) with its ``H4``
typo fixed (``3ξ² − 2ξ³``, not ``3ξ − 2ξ³``), where ``ξ = x / L_e``.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "hermite_shape",
    "hermite_shape_d",
    "hermite_shape_dd",
    "element_mass",
    "element_stiffness",
    "element_geometric_stiffness",
]


def hermite_shape(xi: np.ndarray | float, length: float) -> np.ndarray:
    """Hermite cubic shape functions.

    Parameters
    ----------
    xi : array_like, shape (n,)
        Local coordinate ``x / L_e`` in ``[0, 1]``.
    length : float
        Element length ``L_e`` [m].

    Returns
    -------
    N : ndarray, shape (n, 4)
        ``w(ξ) = N @ [w_i, w'_i, w_j, w'_j]``.
    """
    xi = np.atleast_1d(np.asarray(xi, dtype=float))
    return np.stack(
        [
            1 - 3 * xi**2 + 2 * xi**3,
            length * (xi - 2 * xi**2 + xi**3),
            3 * xi**2 - 2 * xi**3,
            length * (-(xi**2) + xi**3),
        ],
        axis=-1,
    )


def hermite_shape_dd(xi: np.ndarray | float, length: float) -> np.ndarray:
    """Second x-derivatives of the shape functions [1/m², 1/m].

    Parameters
    ----------
    xi : array_like, shape (n,)
        Local coordinate in ``[0, 1]``.
    length : float
        Element length ``L_e`` [m].

    Returns
    -------
    N_xx : ndarray, shape (n, 4)
        Curvature ``w''(ξ) = N_xx @ [w_i, w'_i, w_j, w'_j]``.
    """
    xi = np.atleast_1d(np.asarray(xi, dtype=float))
    return np.stack(
        [
            (-6 + 12 * xi) / length**2,
            (-4 + 6 * xi) / length,
            (6 - 12 * xi) / length**2,
            (-2 + 6 * xi) / length,
        ],
        axis=-1,
    )


def element_mass(length: float, rho_a: float, n_gauss: int = 4) -> np.ndarray:
    """Consistent element mass by Gauss quadrature, ``∫ ρA Nᵀ N dx``.

    Parameters
    ----------
    length : float
        Element length ``L_e`` [m].
    rho_a : float
        Mass per unit length ``ρA`` [kg/m].
    n_gauss : int
        Gauss–Legendre points; 4 (the paper's choice) integrates the degree-6
        integrand exactly.

    Returns
    -------
    m_e : ndarray, shape (4, 4)
        Element mass matrix [kg, kg m, kg m²].
    """
    points, weights = np.polynomial.legendre.leggauss(n_gauss)
    xi, w = (points + 1) / 2, weights / 2
    N = hermite_shape(xi, length)
    return rho_a * length * (N.T * w) @ N


def element_stiffness(length: float, ei: float) -> np.ndarray:
    """Element bending stiffness ``∫ EI N''ᵀ N'' dx``, integrated exactly.

    Parameters
    ----------
    length : float
        Element length ``L_e`` [m].
    ei : float
        Bending stiffness ``EI`` [N m²].

    Returns
    -------
    k_e : ndarray, shape (4, 4)
        Element stiffness matrix [N/m, N, N m].
    """
    L = length
    return (ei / L**3) * np.array(
        [
            [12.0, 6 * L, -12.0, 6 * L],
            [6 * L, 4 * L**2, -6 * L, 2 * L**2],
            [-12.0, -6 * L, 12.0, -6 * L],
            [6 * L, 2 * L**2, -6 * L, 4 * L**2],
        ]
    )


def hermite_shape_d(xi: np.ndarray | float, length: float) -> np.ndarray:
    """First x-derivatives of the shape functions [1/m, 1].

    Parameters
    ----------
    xi : array_like, shape (n,)
        Local coordinate in ``[0, 1]``.
    length : float
        Element length ``L_e`` [m].

    Returns
    -------
    N_x : ndarray, shape (n, 4)
        Slope ``w'(ξ) = N_x @ [w_i, w'_i, w_j, w'_j]``.
    """
    xi = np.atleast_1d(np.asarray(xi, dtype=float))
    return np.stack(
        [
            (-6 * xi + 6 * xi**2) / length,
            1 - 4 * xi + 3 * xi**2,
            (6 * xi - 6 * xi**2) / length,
            -2 * xi + 3 * xi**2,
        ],
        axis=-1,
    )


def element_geometric_stiffness(length: float, tension: tuple[float, float, float] = (1.0, 0.0, 0.0)) -> np.ndarray:
    """Geometric (axial-force) stiffness ``∫ P(x) N'ᵀ N' dx``, integrated exactly.

    ``½ wᵀ k_g w = ½ ∫ P w'² dx`` is the work of an axial tension ``P`` through
    the foreshortening of a deflected element.

    Parameters
    ----------
    length : float
        Element length ``L_e`` [m].
    tension : (float, float, float)
        ``P(ξ) = t₀ + t₁ ξ + t₂ ξ²`` [N] in the local coordinate ``ξ = x / L_e``
        (quadratic covers a centrifugal load ``ρA Ω² x``); default unit tension.

    Returns
    -------
    k_g : ndarray, shape (4, 4)
        Element geometric stiffness [N/m, N, N m].
    """
    points, weights = np.polynomial.legendre.leggauss(4)  # degree 2 + 2 + 2 = 6 integrand: exact
    xi, w = (points + 1) / 2, weights / 2
    t0, t1, t2 = tension
    N_x = hermite_shape_d(xi, length)
    return length * (N_x.T * (w * (t0 + t1 * xi + t2 * xi**2))) @ N_x
