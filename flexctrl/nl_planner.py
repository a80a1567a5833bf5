"""Rest-to-rest plans optimised on the geometrically exact arm (issue 20, item 1).

Why
---
The linear planner (:mod:`flexctrl.planner`) leaves the *linear* modal model
at rest.  At a fast slew that model is no longer the arm: on the paper's arm a
3 rad move in 1.2 s under 20 N m deflects the tip by ~0.4 m (elastic slopes of
0.26 rad), the arm's inertia about the hub falls as it bends (the foreshortening
pulls the mass inwards), the spin stiffens it and the Coriolis force couples the
deflection rate to the hub.  The linear plan replayed on the nonlinear referee
then rings on after the move (measured: 11.9 mm RMS at the tip).  Here the plan
is made on the nonlinear arm itself.

The planning model: rigid + k assumed modes of a coarser mesh, exact kinematics
------------------------------------------------------------------------------
The arm is meshed again with fewer elements (``elements``, default 8), and its
elastic coordinates are restricted to the span of that mesh's first ``k``
flexible mode shapes at rest, ``e = Ψ η`` (Ψ: their elastic parts, n_e × k,
each column scaled to a unit largest entry), while the frame angle ``φ`` stays
free.  Nothing else is approximated: the kinetic and strain energies are those
of :mod:`flexctrl.nl_model` (the whole ``T = ½ ∫ ρA |ṙ + φ̇ ẑ × r|²`` with the
exact foreshortening ``u = ∫ (√(1 − v'²) − 1)``, and ``V = ½ ∫ EI κ²`` with
``κ = v'' / √(1 − v'²)``), evaluated at that mesh's Gauss points.  The
equations of motion are Lagrange's, by automatic differentiation of those
energies in CasADi:

    M(ξ) ξ̈ = Q(ξ) τ − C_r ξ̇ + ∂T/∂ξ − ∂V/∂ξ − (∂p/∂ξ) ξ̇,      p = ∂T/∂ξ̇,  M = ∂p/∂ξ̇,

with ``ξ = [φ, η]``, ``Q = ∂ψ/∂ξ`` (the torque works on the shaft angle
``ψ = φ + asin v'(0)``) and ``C_r = Pᵀ C P``.  Because ``q = P ξ`` with a
constant ``P = diag(1, Ψ)``, these are exactly ``Pᵀ`` times that mesh's
equations (:func:`flexctrl.nl_model.equations_of_motion`) on the subspace (a
test compares the two: hand-derived numpy against differentiated energies).
Linearised about rest they have the mesh's k lowest frequencies.  A
reduction, not a different arm: it leaves out the response of the truncated
modes (which a smooth torque drives nearly quasi-statically) and the coarse
mesh's frequency error (8 elements against 32: 3.9e-5 on the first mode,
4.0e-4 on the second, 1.7e-3 on the third); its error is measured against the
full referee on the planned torque (:func:`reduction_error`).  Why coarser:
the cost of an evaluation is the Gauss points' (20 729 operations for k = 4
at 8 elements, 83 810 at 32), and IPOPT's Hessian multiplies it.

Transcription
-------------
Hermite–Simpson collocation (separated form: the midpoint states are
variables, so each evaluation of the equations has its own small Hessian
block).  The torque is piecewise linear between ``N + 1`` nodes and zero at
both ends, as the linear planner's default (``hold="linear"``), with ``|τ| ≤
τ_max`` at the nodes (so everywhere) and ``|Δτ| ≤ τ̇_max h``.  Rest-to-rest:
rest at ``t = 0`` and at ``t = T`` with ``φ = angle`` (hence the shaft and tip
at the goal, the arm straight).  Objective: the linear planner's energy term,
``∫ τ² dt + (s T)² ∫ τ̇² dt`` over ``τ_max²``.  IPOPT (exact Hessian) is
warm-started from the linear plan of the same move: its torque, and the
planning model's motion under it.  The planned states are checked against an
exact replay of the planned torque on the same model
(:func:`replay_planning_model`, an adaptive 8th-order integrator): the tests
do that at every node.

Measured on the paper's arm, 3 rad in 1.2 s under 20 N m, referee on 32
elements (``bench/bench_nl_planner.py``): the linear plan leaves 11.7 mm RMS
of tip vibration over the 2 s after the move; the nonlinear plan with 4
modes 0.34 mm at N = 120 and 0.20 mm at N = 200, where the planning model's
own exact replay leaves 0.33 and 0.17 mm (the transcription sets it); at
N = 300 the collocation's share falls to 0.053 mm and the modes set it:
0.139 mm with 4 modes, 0.054 mm with 6 (about 10 s a plan).
Tried and not kept: multiple shooting with RK4 substeps (0.13 mm, but 51 s a
plan: the Hessian through 16 nested evaluations per interval), Lawson's
exponential RK4 (the nonlinear remainder is not smooth enough: 1.8 mm at 4
substeps), 3-point Gauss–Legendre collocation (did not converge in 200
iterations from this warm start), IPOPT's limited-memory Hessian (44
iterations instead of 7, slower), and IPOPT's JIT compilation of the whole
problem (did not finish compiling in 10 minutes).

Minimum time (``final_time=None``): ``T`` is an unknown (``h = T/N`` in the
collocation and the rate bound), at least the rigid bound, with the objective
``T + 1e-3 ∫ (τ/τ_max)² dt`` (the linear planner's weights), warm-started from
the linear minimum-time plan.  Measured, 3 rad under 20 N m and 200 N m/s on
the paper's arm: 0.8563 s against the linear plan's 0.8580 s and the rigid
S-curve's 0.842 s; on the 32-element referee 1.3 mm RMS after the move
against the linear plan's 62 mm (60 IPOPT iterations).

At the same residual limit (:func:`flexctrl.workflows.residual_limited_times`: the shortest plans the
32-element referee leaves within 1 mm RMS over the second after the move, same torque and rate limits), the
nonlinear minimum-time plan with 6 modes, N = 120, is 0.8562 s (0.72 mm; 270 s, IPOPT 182 s of it, the box
busy); with 4 modes it leaves 1.34 mm, over the limit (the modes set it), and the shortest 4-mode fixed-time
plan found within it is 0.9688 s (0.98 mm; 106 s).  The linear plan (rigid + 8 modes) needs 2.398 s (0.98 mm;
bisected in (2.392, 2.398] s, its residual not monotone in T), the rigid S-curve 0.8416 s, bang-bang 0.7348 s.

Not here (issue 20): tracking (TV-LQR/LQG, :mod:`flexctrl.nl_tracking`) and output bounds.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
import scipy.integrate as si

from ._validate import expect_type, positive_number, whole_number
from .errors import RequestError
from .fe import FEModel
from .limits import check_move_time, rigid_move_time
from .modal import modal_analysis
from .nl_model import NonlinearModel, nonlinear_model, nonlinear_outputs
from .planner import AliasedIntervals, Plan, plan_move, rate_limited_move_time, status_word

__all__ = ["NonlinearPlan", "PlanningModel", "dynamics_on_basis", "plan_nonlinear", "planning_model",
           "reduction_error", "replay_planning_model"]

#: Default flexible modes of the planning model (measured on the 3 rad / 1.2 s / 20 N m slew, 300 intervals,
#: referee residual: 0.139 mm with 4 modes, 0.075 mm with 5, 0.054 mm with 6, where the collocation's own
#: residual, 0.053 mm, is reached).
DEFAULT_MODES = 6
#: Default elements of the planning mesh.
DEFAULT_ELEMENTS = 8


@dataclass(frozen=True, eq=False)
class PlanningModel:
    """The arm's exact kinematics on ``e = Ψ η``: rigid + k assumed modes (see the module docstring).

    Attributes
    ----------
    nl : NonlinearModel
        The full mesh's model (its Gauss points carry the energies).
    basis : ndarray, shape (n_e, k)
        Ψ: the elastic parts of the first k flexible modes, each scaled to a unit largest entry.
    omega : ndarray, shape (k,)
        Their linear frequencies at rest [rad/s].
    dynamics : casadi.Function
        ``(x, τ) -> ẋ`` with ``x = [φ, η, φ̇, η̇]`` (2 (k + 1)).
    terms : casadi.Function
        ``(ξ, ξ̇, τ) -> (M, f)``: the mass matrix and the right-hand side ``M ξ̈ = f``.
    inverse : casadi.Function
        ``(x, ξ̈, τ) -> M ξ̈ − f`` (what the collocation constrains).
    """

    nl: NonlinearModel
    basis: np.ndarray
    omega: np.ndarray
    dynamics: ca.Function
    terms: ca.Function
    inverse: ca.Function

    @property
    def n_modes(self) -> int:
        return self.basis.shape[1]

    @property
    def n_states(self) -> int:
        return 2 * (self.n_modes + 1)

    def outputs(self, x: np.ndarray) -> dict[str, np.ndarray]:
        """Exact outputs (:func:`flexctrl.nl_model.nonlinear_outputs`) of states ``x`` (n_states, n_t)."""
        k = self.n_modes
        return nonlinear_outputs(self.nl, x[0], self.basis @ x[1:k + 1])


def planning_model(fe: FEModel, n_modes: int = DEFAULT_MODES, elements: int | None = DEFAULT_ELEMENTS) -> PlanningModel:
    """The rigid + ``n_modes`` assumed-mode model of the arm with exact kinematics, on a mesh of ``elements``.

    Parameters
    ----------
    fe : FEModel
        The arm (any frame: the kinematics are the chord frame's, as the referee's).
    n_modes : int
        Flexible modes kept, 1 to the planning mesh's elastic coordinates.
    elements : int, optional
        Hermite elements of the planning mesh (its Gauss points carry the energies, its modes are the
        basis); ``None``: ``fe``'s own mesh.  Fewer elements make each evaluation cheaper (measured on
        the paper's arm: 20 729 operations at 8 elements, 83 810 at 32, k = 4) at the price of their
        frequencies' error (8 elements: 3.9e-5 on the first mode, 4.0e-4 on the second, 1.7e-3 on
        the third against 32 elements).

    Returns
    -------
    PlanningModel
    """
    expect_type("planning_model(fe)", fe, FEModel)
    arm = fe.arm
    if elements is not None:
        elements = whole_number("elements", elements, len(arm.segments),
                                what=f"a whole number of planning elements >= {len(arm.segments)} (one per segment)")
        arm = dataclasses.replace(arm, elements=int(elements))
    nl = nonlinear_model(arm if elements is not None else fe)
    n_e = nl.n_dof - 1
    k = whole_number("n_modes", n_modes, 1, n_e, what=f"a whole number of modes in [1, {n_e}] (planning mesh)")
    modes = modal_analysis(nl.fe, k)
    basis = np.array(modes.shapes[1:, 1:k + 1], dtype=float)
    basis /= np.abs(basis).max(axis=0)  # η then reads roughly as the largest nodal deflection or slope
    terms = _terms_function(nl, basis)
    xi, xid, tau = ca.SX.sym("xi", k + 1), ca.SX.sym("xid", k + 1), ca.SX.sym("tau")
    M, f = terms(xi, xid, tau)
    dynamics = ca.Function("nl_plan_dynamics", [ca.vertcat(xi, xid), tau], [ca.vertcat(xid, ca.solve(M, f))])
    return PlanningModel(nl=nl, basis=basis, omega=np.asarray(modes.omega[1:k + 1], dtype=float),
                         dynamics=dynamics, terms=terms, inverse=_inverse_function(nl, basis))


def dynamics_on_basis(pm: PlanningModel, tip_mass: float) -> ca.Function:
    """``(x, τ) -> ẋ`` of the planning model's arm with another tip mass, on the same mesh and basis Ψ.

    What a payload the plan did not know does to the planning model's coordinates (a tracking controller
    estimates it, :mod:`flexctrl.nl_tracking`); ``planning_model`` of the loaded arm would change Ψ too.

    Parameters
    ----------
    pm : PlanningModel
    tip_mass : float
        [kg], >= 0.

    Returns
    -------
    casadi.Function
    """
    if not math.isfinite(tip_mass) or tip_mass < 0:
        raise RequestError(f"tip_mass = {tip_mass!r}: expected a mass >= 0 [kg]")
    nl = nonlinear_model(dataclasses.replace(pm.nl.fe.arm, tip_mass=float(tip_mass)))
    k = pm.n_modes
    xi, xid, tau = ca.SX.sym("xi", k + 1), ca.SX.sym("xid", k + 1), ca.SX.sym("tau")
    M, f = _terms_function(nl, pm.basis)(xi, xid, tau)
    return ca.Function("nl_plan_dynamics_on_basis", [ca.vertcat(xi, xid), tau], [ca.vertcat(xid, ca.solve(M, f))])


def _foreshortening(nl: NonlinearModel, f):
    """``∫₀ˢ f ds`` at every Gauss point (element by element: the earlier ones whole, its own up to the point)
    and to the tip, for an SX column ``f`` of the points' values."""
    n_q = nl.weights.size
    partial, weights = ca.DM(nl.partial), ca.DM(nl.weights)
    before, inside = 0, []
    for j, le in enumerate(nl.element_length):
        f_j = f[j * n_q:(j + 1) * n_q]
        inside.append(before + le * ca.mtimes(partial, f_j))
        before = before + le * ca.dot(weights, f_j)
    return ca.vertcat(*inside), before


def _energies(nl: NonlinearModel, basis: np.ndarray, xi, xid):
    """Kinetic and strain energy and the shaft angle of the state ``ξ = [φ, η]``, ``ξ̇`` (SX)."""
    arm = nl.fe.arm
    N, Nd, Ndd = (ca.DM(rows @ basis) for rows in nl.dense_rows)
    eta, etad, w = xi[1:], xid[1:], xid[0]
    v, vp, vpp, vd = ca.mtimes(N, eta), ca.mtimes(Nd, eta), ca.mtimes(Ndd, eta), ca.mtimes(N, etad)
    c = ca.sqrt(1 - vp * vp)
    u, uL = _foreshortening(nl, c - 1)
    ud, udL = ca.jtimes(u, eta, etad), ca.jtimes(uL, eta, etad)
    X = ca.DM(nl.s) + u
    mass = ca.DM(nl.mass)
    Vx, Vy = ud - w * v, vd + w * X
    XL = nl.length + uL
    t0, td0 = ca.dot(ca.DM(basis[nl.root]), eta), ca.dot(ca.DM(basis[nl.root]), etad)
    tL, tdL = ca.dot(ca.DM(basis[nl.tip]), eta), ca.dot(ca.DM(basis[nl.tip]), etad)
    kinetic = (0.5 * ca.dot(mass, Vx * Vx + Vy * Vy) + 0.5 * arm.tip_mass * (udL * udL + w * w * XL * XL)
               + 0.5 * arm.hub_inertia * (w + td0 / ca.sqrt(1 - t0 * t0)) ** 2
               + 0.5 * arm.tip_inertia * (w + tdL / ca.sqrt(1 - tL * tL)) ** 2)
    kappa = vpp / c
    strain = 0.5 * ca.dot(ca.DM(nl.bending), kappa * kappa)
    return kinetic, strain, xi[0] + ca.asin(t0)


def _terms_function(nl: NonlinearModel, basis: np.ndarray) -> ca.Function:
    """``(ξ, ξ̇, τ) -> (M, f)`` of Lagrange's equations, differentiated from :func:`_energies`."""
    k = basis.shape[1]
    xi, xid, tau = ca.SX.sym("xi", k + 1), ca.SX.sym("xid", k + 1), ca.SX.sym("tau")
    kinetic, strain, shaft = _energies(nl, basis, xi, xid)
    p = ca.gradient(kinetic, xid)
    M = ca.jacobian(p, xid)
    P = np.zeros((nl.n_dof, k + 1))
    P[0, 0], P[1:, 1:] = 1.0, basis
    C = ca.DM(P.T @ nl.fe.C.toarray() @ P)
    f = (ca.gradient(shaft, xi) * tau - ca.mtimes(C, xid) + ca.gradient(kinetic, xi) - ca.gradient(strain, xi)
         - ca.jtimes(p, xi, xid))
    return ca.Function("nl_plan_terms", [xi, xid, tau], [ca.densify(M), ca.densify(f)])


def _inverse_function(nl: NonlinearModel, basis: np.ndarray) -> ca.Function:
    """``(x, ξ̈, τ) -> M ξ̈ − f``: Lagrange's equations as a residual (no ``M⁻¹``: cheap to differentiate)."""
    k = basis.shape[1]
    xi, xid, a, tau = ca.SX.sym("xi", k + 1), ca.SX.sym("xid", k + 1), ca.SX.sym("a", k + 1), ca.SX.sym("tau")
    kinetic, strain, shaft = _energies(nl, basis, xi, xid)
    p = ca.gradient(kinetic, xid)
    P = np.zeros((nl.n_dof, k + 1))
    P[0, 0], P[1:, 1:] = 1.0, basis
    C = ca.DM(P.T @ nl.fe.C.toarray() @ P)
    residual = (ca.jtimes(p, xid, a) + ca.jtimes(p, xi, xid) - ca.gradient(kinetic, xi) + ca.gradient(strain, xi)
                + ca.mtimes(C, xid) - ca.gradient(shaft, xi) * tau)
    return ca.Function("nl_plan_inverse", [ca.vertcat(xi, xid), a, tau], [ca.densify(residual)])


@dataclass(frozen=True, eq=False)
class NonlinearPlan(Plan):
    """A :class:`flexctrl.Plan` made on the nonlinear arm (``hold="linear"``).

    ``states`` are the planning model's ``[φ, η_1…η_k, φ̇, η̇_1…η̇_k]`` at the nodes and ``outputs`` its
    exact ``hub_angle``, ``tip_position``, ``tip_deflection`` there.

    Attributes
    ----------
    planning : mapping
        The planning model: ``elements``, ``n_modes``, ``intervals``, ``frequencies_rad_s`` (at rest).
    linear_plan : Plan or None
        The linear plan of the same move it was warm-started from.
    model : PlanningModel or None
    reduction_error : mapping or None
        :func:`reduction_error` once the plan has been replayed on the referee.
    """

    planning: Mapping = field(default_factory=dict)
    linear_plan: Plan | None = None
    model: PlanningModel | None = None
    reduction_error: Mapping | None = None

    def summary(self) -> dict:
        """:meth:`Plan.summary` plus ``model`` (``"nonlinear"``), ``planning`` and ``reduction_error``."""
        return {**super().summary(), "model": "nonlinear", "planning": dict(self.planning),
                "reduction_error": None if self.reduction_error is None else dict(self.reduction_error)}


def plan_nonlinear(
    fe: FEModel,
    angle: float,
    *,
    final_time: float | None,
    torque_max: float = 0.5,
    torque_rate_max: float | None = None,
    n_modes: int = DEFAULT_MODES,
    elements: int | None = None,
    intervals: int = 120,
    smoothing: float = 0.08,
    max_iter: int = 200,
    linear_plan: Plan | None = None,
    planning: PlanningModel | None = None,
) -> NonlinearPlan:
    """A rest-to-rest move of the hub to ``angle``, optimised on the nonlinear arm (fixed or minimum time).

    Parameters
    ----------
    fe : FEModel
        The arm (and the mesh of the linear warm start; the replays' referee is usually this mesh).
    angle : float
        Target hub angle [rad].
    final_time : float or None
        Move duration [s]; ``None``: the shortest (objective ``T + 1e-3 ∫ (τ/τ_max)² dt`` plus the smoothing
        term, ``T`` at least the rigid bound), warm-started from the linear minimum-time plan (rigid + 4 modes).
    torque_max : float
        ``|τ| <= torque_max`` [N m].
    torque_rate_max : float, optional
        ``|τ̇| <= torque_rate_max`` [N m/s] (the torque is piecewise linear: between the nodes, and from and
        to rest).
    n_modes, elements : int
        The planning model (:func:`planning_model`); ``elements`` defaults to ``fe``'s mesh or
        :data:`DEFAULT_ELEMENTS`, the coarser.
    intervals : int
        Collocation intervals ``N`` (the torque's nodes are their ends), >= 4.
    smoothing : float
        Torque-rate penalty time scale as a fraction of the move time (as :func:`flexctrl.plan_move`'s).
    max_iter : int
        IPOPT iteration limit.
    linear_plan : Plan, optional
        The warm start (default: :func:`flexctrl.plan_move` of the same move on ``fe``, rigid + 8 modes).
    planning : PlanningModel, optional
        A planning model to reuse (then ``n_modes`` and ``elements`` are read from it).

    Returns
    -------
    NonlinearPlan
        ``status`` ``"optimal"`` when IPOPT converged and the constraints hold.

    Raises
    ------
    RequestError
        A bad argument (named), or a move the rigid arm cannot make within the limits (the rigid bound
        quoted, before any solve).
    """
    expect_type("plan_nonlinear(fe)", fe, FEModel)
    angle = float(angle)
    if not math.isfinite(angle):
        raise RequestError(f"angle = {angle!r}: expected a finite target angle [rad]")
    if final_time is not None:
        final_time = positive_number("final_time", final_time, "a duration > 0 [s]")
    torque_max = positive_number("torque_max", torque_max, "a torque bound > 0 [N m]")
    if torque_rate_max is not None:
        torque_rate_max = positive_number("torque_rate_max", torque_rate_max, "a bound > 0 [N m/s]")
    N = whole_number("intervals", intervals, 4, what="a whole number of intervals >= 4")
    smoothing = positive_number("smoothing", smoothing, "a fraction of the move time >= 0", allow_zero=True)
    max_iter = whole_number("max_iter", max_iter, 1, what="an IPOPT iteration limit >= 1")
    rigid_T = _check_rigid_bound(fe, angle, final_time, torque_max, torque_rate_max)
    if elements is None:
        elements = min(DEFAULT_ELEMENTS, fe.arm.elements)
    pm = planning if planning is not None else planning_model(fe, n_modes, elements)
    _check_resolution(pm, final_time or rigid_T, N)
    if linear_plan is None:
        linear_plan = _linear_plan(fe, angle, final_time, torque_max, torque_rate_max, N, rigid_T)
    T_guess = final_time if final_time is not None else linear_plan.final_time_s
    _check_resolution(pm, T_guess, N)
    t = np.linspace(0.0, T_guess, N + 1)
    warm_torque = np.interp(t, linear_plan.t, linear_plan.profile()(linear_plan.t)) \
        if linear_plan.status == "optimal" else np.zeros(N + 1)
    warm_torque = np.clip(warm_torque, -torque_max, torque_max)
    warm_torque[[0, -1]] = 0.0
    warm_states = _replay(pm, t, warm_torque, 1e-7)
    start = time.perf_counter()
    solved = _solve(pm, angle, (final_time, T_guess, rigid_T), torque_max, torque_rate_max, smoothing, max_iter,
                    warm_torque, warm_states)
    solve_time = time.perf_counter() - start
    u, X, T, ipopt_status, iterations, objective, message = solved
    t = np.linspace(0.0, T, N + 1)
    status = status_word(ipopt_status)
    if status == "optimal" and (np.abs(u).max() > torque_max * (1 + 1e-6)
                                or abs(X[0, -1] - angle) > 1e-6 * max(1.0, abs(angle))):
        status, message = "infeasible", "IPOPT converged to a point that violates the constraints"
    if status == "optimal":  # IPOPT relaxes bounds by ~1e-8: hand back a torque that honours them exactly
        u = np.clip(u, -torque_max, torque_max)
    out = pm.outputs(X)
    return NonlinearPlan(
        t=t, torque=u, states=X,
        outputs={name: out[name] for name in ("hub_angle", "tip_position", "tip_deflection")},
        status=status, solver_status=ipopt_status, iterations=iterations, solve_time_s=solve_time,
        final_time_s=T, objective=objective, message=message, hold="linear",
        planning={"elements": pm.nl.fe.arm.elements, "n_modes": pm.n_modes, "intervals": N,
                  "frequencies_rad_s": [float(w) for w in pm.omega]},
        linear_plan=linear_plan, model=pm)


#: Largest first-mode phase an interval may span [rad]: Hermite–Simpson's error grows fast with it (measured
#: on the paper's arm: the planning model's own residual after the move is 1e-3 of the elastic tip motion at
#: ω₁ h = 0.34, 1e-2 at 1.1).
MAX_PHASE = 1.0


def _check_resolution(pm: PlanningModel, final_time: float, N: int) -> None:
    """Refuse intervals too long for the collocation to follow the first flexible mode."""
    phase = pm.omega[0] * final_time / N
    if phase > MAX_PHASE:
        needed = math.ceil(pm.omega[0] * final_time / MAX_PHASE)
        fine = math.ceil(pm.omega[0] * final_time / 0.34)
        raise RequestError(f"intervals = {N}: each spans {phase:.3g} rad of the first mode ({pm.omega[0]:.4g} rad/s) "
                           f"over final_time = {final_time:g} s; the collocation needs at most {MAX_PHASE:g}: use "
                           f"intervals >= {needed} (about {fine} for ~1e-3 of the elastic motion)")


def _check_rigid_bound(fe: FEModel, angle: float, final_time: float | None, torque_max: float,
                       torque_rate_max: float | None) -> float:
    """The rigid arm's shortest time within the limits [s]; a fixed time below it is refused before any solve
    (the angular momentum about the hub is ``∫ τ dt`` whatever the arm bends, so the rigid bound holds for the
    nonlinear arm too)."""
    inertia = fe.hub_axis_inertia
    if torque_rate_max is None:
        if final_time is None:
            return rigid_move_time(angle, inertia, torque_max)
        return check_move_time(angle, torque_max, inertia, final_time, target_name="angle", t_end_name="final_time")
    bound = rate_limited_move_time(angle, inertia, torque_max, torque_rate_max)
    if final_time is not None and bound > final_time:
        raise RequestError(
            f"angle {angle:g} rad with torque_max {torque_max:g} N m and torque_rate_max {torque_rate_max:g} N m/s "
            f"needs {bound:.4g} s even for a rigid arm (rate-limited bang-bang, I_O = {inertia:.4g} "
            f"kg m^2), longer than final_time = {final_time:g} s: infeasible")
    return bound


def _linear_plan(fe: FEModel, angle: float, final_time: float | None, torque_max: float,
                 torque_rate_max: float | None, N: int, rigid_T: float) -> Plan:
    """The warm start: the linear plan of the same move (rigid + 8 modes fixed-time; rigid + 4 minimum-time,
    and if that fails, the fixed-time plan at 1.3 times the rigid bound)."""
    n = fe.n_dof - 1
    if final_time is not None:
        return _fixed_time_linear_plan(fe, angle, final_time, torque_max, torque_rate_max, min(8, n), N)
    plan = plan_move(fe, angle, final_time=None, objective={"time": 1.0, "energy": 1e-3}, torque_max=torque_max,
                     torque_rate_max=torque_rate_max, n_modes=min(4, n), intervals=N)
    if plan.status == "optimal":
        return plan
    return _fixed_time_linear_plan(fe, angle, 1.3 * rigid_T, torque_max, torque_rate_max, min(8, n), N)


def _fixed_time_linear_plan(fe: FEModel, angle: float, T: float, torque_max: float, torque_rate_max: float | None,
                            n_modes: int, N: int) -> Plan:
    """The fixed-time linear warm start; on ``N`` intervals that alias a kept mode (which :func:`plan_move`
    refuses), on the nearest that do not (the warm start is interpolated onto the plan's grid anyway)."""
    try:
        return plan_move(fe, angle, final_time=T, torque_max=torque_max, torque_rate_max=torque_rate_max,
                         n_modes=n_modes, intervals=N)
    except AliasedIntervals as refused:
        if refused.intervals:
            return plan_move(fe, angle, final_time=T, torque_max=torque_max, torque_rate_max=torque_rate_max,
                             n_modes=n_modes, intervals=min(refused.intervals, key=lambda m: abs(m - N)))
        return plan_move(fe, angle, final_time=T, torque_max=torque_max, torque_rate_max=torque_rate_max,
                         n_modes=refused.n_modes, intervals=N)


def _solve(pm: PlanningModel, angle: float, times: tuple, torque_max: float, torque_rate_max: float | None,
           smoothing: float, max_iter: int, warm_torque: np.ndarray, warm_states: tuple[np.ndarray, np.ndarray]):
    """The Hermite–Simpson NLP, solved by IPOPT.

    Unknowns at the ``2N + 1`` collocation points (the nodes, then the midpoints): the state, the
    acceleration and the torque, each scaled by the warm start's extent.  The equations of motion are
    :attr:`PlanningModel.inverse` at each point, a function of that point's unknowns alone (so its
    derivatives are one small block a point, mapped); Hermite–Simpson's conditions and the torque's
    piecewise-linear shape are linear in the unknowns.

    ``times``: the fixed time (None: minimum time), the warm start's and the rigid bound [s].
    Returns ``(torque, states at the nodes, T, IPOPT status, iterations, objective, message)``.
    """
    N, n = warm_torque.size - 1, pm.n_states
    m, P = n // 2, 2 * N + 1
    final_time, T_guess, rigid_T = times
    warm_x = np.hstack(warm_states)
    warm_u = np.concatenate([warm_torque, (warm_torque[:-1] + warm_torque[1:]) / 2])
    warm_a = np.asarray(pm.dynamics.map(P)(warm_x, warm_u))[m:]
    x_scale = np.maximum(np.abs(warm_x).max(axis=1), 1e-3 * max(abs(angle), 1e-3))
    a_scale = np.maximum(np.abs(warm_a).max(axis=1), 1e-6)
    r_scale = np.maximum(np.abs(np.asarray(pm.inverse.map(P)(warm_x, 0 * warm_a, warm_u))).max(axis=1), 1e-9)
    xs, as_, us = ca.SX.sym("x", n), ca.SX.sym("a", m), ca.SX.sym("u")
    scaled = ca.Function("nl_plan_scaled", [xs, as_, us],
                         [pm.inverse(xs * x_scale, as_ * a_scale, us * torque_max) / r_scale])
    opti = ca.Opti()
    Xn, An, Un = opti.variable(n, P), opti.variable(m, P), opti.variable(1, P)
    if final_time is None:
        Tn = opti.variable()
        T = T_guess * Tn
        opti.subject_to(T >= 0.999 * rigid_T)
        opti.set_initial(Tn, 1.0)
    else:
        T = final_time
    h = T / N
    opti.subject_to(ca.vec(scaled.map(P)(Xn, An, Un)) == 0)
    X, A, U = ca.diag(x_scale) @ Xn, ca.diag(a_scale) @ An, Un * torque_max
    F = ca.vertcat(X[m:, :], A)
    node, mid = slice(0, N + 1), slice(N + 1, P)
    Xk, Fk = X[:, node], F[:, node]
    # Hermite–Simpson: the cubic through the ends' states and rates, at the midpoint; Simpson's rule over it
    inv = ca.diag(1 / x_scale)
    opti.subject_to(ca.vec(inv @ (X[:, mid] - (Xk[:, :-1] + Xk[:, 1:]) / 2 - (h / 8) * (Fk[:, :-1] - Fk[:, 1:]))) == 0)
    opti.subject_to(ca.vec(inv @ (Xk[:, 1:] - Xk[:, :-1] - (h / 6) * (Fk[:, :-1] + 4 * F[:, mid] + Fk[:, 1:]))) == 0)
    Uk = Un[node]
    opti.subject_to(Un[mid] == (Uk[:-1] + Uk[1:]) / 2)  # the torque is linear over each interval
    opti.subject_to(Uk[0] == 0)
    opti.subject_to(Uk[N] == 0)
    opti.subject_to(Xn[:, 0] == 0)
    goal = np.zeros(n)
    goal[0] = angle
    opti.subject_to(Xn[:, N] == goal / x_scale)
    opti.subject_to(opti.bounded(-1, Uk, 1))
    if torque_rate_max is not None:
        step = (Uk[1:] - Uk[:-1]) * (torque_max / torque_rate_max)
        opti.subject_to(step <= h)
        opti.subject_to(-step <= h)
    u0, u1 = Uk[:-1], Uk[1:]
    cost = ca.sum2(u0**2 + u0 * u1 + u1**2) * h / 3  # ∫ τ² dt of the piecewise-linear torque, over τ_max²
    if smoothing:
        cost += (smoothing * T) ** 2 * ca.sumsqr(Uk[1:] - Uk[:-1]) / h
    opti.minimize(cost if final_time is not None else T + 1e-3 * cost)
    opti.set_initial(Xn, warm_x / x_scale[:, None])
    opti.set_initial(An, warm_a / a_scale[:, None])
    opti.set_initial(Un, warm_u / torque_max)
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes", "max_iter": max_iter, "tol": 1e-9})
    try:
        sol = opti.solve_limited()
    except RuntimeError:  # IPOPT gave up: keep its status, never its numbers as a plan
        sol = opti.debug
    stats = opti.stats()
    u = np.asarray(sol.value(U), dtype=float).ravel()[:N + 1]
    states = np.asarray(sol.value(X), dtype=float)[:, :N + 1]
    T_value = float(final_time) if final_time is not None else float(sol.value(T))
    return (u, states, T_value, str(stats.get("return_status", "unknown")), int(stats.get("iter_count", -1)),
            float(sol.value(cost)), "")


def replay_planning_model(pm: PlanningModel, plan: Plan, rtol: float = 1e-10) -> np.ndarray:
    """The states at the plan's nodes when its torque drives the planning model from rest, integrated
    independently of the transcription (``scipy.integrate.solve_ivp``, DOP853, interval by interval so the
    torque's kinks are steps' ends).

    Returns
    -------
    ndarray, shape (n_states, N + 1)
    """
    return _replay(pm, plan.t, plan.torque, rtol)[0]


def _replay(pm: PlanningModel, t: np.ndarray, torque: np.ndarray, rtol: float) -> tuple[np.ndarray, np.ndarray]:
    """States at the nodes ``t`` and at the intervals' midpoints from rest under the piecewise-linear torque."""
    f = pm.dynamics
    X, Xm = np.zeros((pm.n_states, t.size)), np.zeros((pm.n_states, t.size - 1))
    for j in range(t.size - 1):
        ta, tb, ua, ub = t[j], t[j + 1], torque[j], torque[j + 1]

        def rhs(s, x, ta=ta, tb=tb, ua=ua, ub=ub):
            return np.asarray(f(x, ua + (ub - ua) * (s - ta) / (tb - ta))).ravel()

        run = si.solve_ivp(rhs, (ta, tb), X[:, j], method="DOP853", rtol=rtol, atol=rtol * 1e-3, dense_output=True)
        X[:, j + 1], Xm[:, j] = run.y[:, -1], run.sol((ta + tb) / 2)
    return X, Xm


def reduction_error(plan: NonlinearPlan, referee) -> dict[str, float]:
    """How far the planning model is from the full referee on the planned torque, over the move.

    Parameters
    ----------
    plan : NonlinearPlan
    referee : SimulationResult
        The referee's run of ``plan.profile()`` (``tip_position`` and ``hub_angle``).

    Returns
    -------
    dict
        ``tip_position_max_m`` and ``hub_angle_max_rad``: the largest differences at the plan's nodes between
        an exact replay of the torque on the planning model (:func:`replay_planning_model`) and the referee;
        ``elastic_tip_peak_m``: the referee's largest ``|tip_position − L hub_angle|`` over the move (the
        elastic motion's size, the scale of the first).
    """
    expect_type("reduction_error(plan)", plan, NonlinearPlan)
    out = plan.model.outputs(replay_planning_model(plan.model, plan, rtol=1e-8))
    L = plan.model.nl.length
    during = referee.t <= plan.final_time_s + 1e-12
    ref = {name: np.interp(plan.t, referee.t, referee.y[name]) for name in ("tip_position", "hub_angle")}
    return {
        "tip_position_max_m": float(np.abs(out["tip_position"] - ref["tip_position"]).max()),
        "hub_angle_max_rad": float(np.abs(out["hub_angle"] - ref["hub_angle"]).max()),
        "elastic_tip_peak_m": float(np.abs(referee.y["tip_position"] - L * referee.y["hub_angle"])[during].max()),
    }
