"""One implicit step of the nonlinear arm as a compiled function: its momentum balance residual.

The trapezoidal momentum scheme (:mod:`flexctrl.nl_stepper`) asks, each
Newton iterate, how far a trial elastic state ``e_{n+1}`` is from balancing
momentum over the step: ``p_{n+1} − p_n = h/2 (F_n + F_{n+1}) + h/2 (Q_n +
Q_{n+1}) τ̄`` on the elastic rows, with the frame rate solved exactly from the
φ row (φ is cyclic, its momentum changes by the torque's impulse).  The
momenta ``p = ∂T/∂q̇`` and forces ``F = ∂T/∂q − ∂V/∂q − C q̇`` are those of
:mod:`flexctrl.nl_model`'s exact energies, written once more here as a CasADi
graph over the elements (two passes along the arm: hub to tip for the
foreshortening's running integral, tip to hub for its adjoint), compiled to
machine code where a C compiler is found (:mod:`flexctrl._compiled`).  It is
tested equal, to round-off, to the numpy reference :class:`flexctrl.nl_model.Kinematics`.
"""

from __future__ import annotations

import hashlib

import casadi as ca
import numpy as np
import scipy.sparse as sp

from ._compiled import compile_function
from .errors import RequestError
from .nl_model import NonlinearModel

__all__ = ["residual_data", "residual_function"]


def _damping_pattern(m: NonlinearModel) -> sp.csc_array:
    C = sp.csc_array(m.fe.C)
    C.eliminate_zeros()
    C.sort_indices()  # CasADi's column-compressed order
    return C


def residual_data(m: NonlinearModel, h: float) -> tuple[np.ndarray, np.ndarray]:
    """The numbers :func:`residual_function` reads: the arm's, and each element's (one column each).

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


#: A damping matrix with more nonzeros than this per row is multiplied in a loop, not as straight-line code
#: (Rayleigh's has ~9 on the paper's mesh, modal damping's all n).
_STRAIGHT_LINE_NNZ_PER_ROW = 16

_RESIDUALS: dict = {}  # one function per structure, for the process


def residual_function(m: NonlinearModel, backend: str = "auto", note=None) -> tuple:
    """The trapezoidal step's elastic residual as one CasADi function, compiled where possible.

    Arguments ``(x, z0, tau, arm, elements)``: the iterate ``e_{n+1}`` (n_e), the previous state
    ``z0 = [q, q̇, p, F]`` (4 n_dof), the held torque and :func:`residual_data`.  Results ``(R, z1, info)``:
    the elastic rows' residual (n_e), the state the iterate implies (φ row solved exactly), and
    ``[max |R|, scale, max v'², inertia, u_L]`` with ``scale = 2 max |p_e + h/2 F_e| + h |τ|`` (Newton's
    tolerance is ``rtol · scale``), the arm's inertia about the hub and the tip's foreshortening (recorded
    with the state).  The same arithmetic as :class:`Kinematics` (its check).  Only the mesh's structure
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
    adjoint (what lies beyond the element).  The formulas are :class:`Kinematics`'s.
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

    # C q̇ on C's pattern (nonzeros an argument): straight-line code where C is sparse (Rayleigh: banded but for
    # M's φ border), a loop over the pattern where it is dense (modal damping: as straight-line code its n² products
    # took 12.6 s to compile on 48 elements and 38 s on 64)
    dense = C.nnz > _STRAIGHT_LINE_NNZ_PER_ROW * n
    S = MX if dense else SX
    nonzeros, rate, rates = S.sym("c", C.nnz), S.sym("w"), S.sym("ed", n_e)
    C_s = S(ca.Sparsity(n, n, C.indptr.tolist(), C.indices.tolist()), nonzeros)
    damping = ca.Function("damping", [nonzeros, rate, rates],
                          [ca.densify(C_s[0, 0]), ca.densify(ca.mtimes(C_s, ca.vertcat(rate, rates)))])
    frame_column = ca.Function("damping_phi", [nonzeros], [ca.densify(C_s[:, 0])])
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
    if dense:  # C q̇ is linear in q̇: the product once, the frame rate's column added (a loop over C costs)
        Cqd = Ced + w * frame_column(arm[5:])
    else:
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
