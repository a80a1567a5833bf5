"""Rest-to-rest trajectory planning with CasADi (Opti + IPOPT) on the modal plant.

The plan moves the hub to a target angle and leaves every kept mode at rest.
The torque is piecewise linear between ``N + 1`` nodes and zero at both ends
(``hold="linear"``, the default: no torque step excites the truncated modes)
or held on each of ``N`` intervals (``hold="zero"``).  The transcription is
multiple shooting with each mode's *exact* flow under that torque, written
symbolically in the interval length ``h`` — so the minimum-time problem (free
``h = T / N``) is as exact as the fixed-time one, and the torque sequence a
user gets ends at rest when simulated, not only in the optimiser's own
discretisation.

The fixed-time minimum-energy plan with only torque bounds is a convex QP:
it is solved as one (:func:`_energy_qp`, a primal–dual active-set method on
the closed-form KKT system, banded Hessian) instead of by IPOPT, with IPOPT
as the fallback; every other problem goes to IPOPT.

A fixed-time request whose intervals alias a kept mode (bound to end at rest) to under one cycle over the
move is refused before any solve: on that grid the node torques barely reach the mode, and the exact rest
condition costs many times the torque of a smooth move (see :func:`_check_aliasing`).

Objectives: ``"energy"`` (∫τ² dt), ``"vibration"`` (final flexible energy of
every plant variant, with the nominal rest-to-rest as a hard constraint),
``"time"`` (free final time), or a weighted mix ``{"time": a, "energy": b,
"vibration": c}``.  Several plant variants (payload, stiffness) make the plan
robust: one torque sequence, each variant's modes driven by it.

Baselines of practice: :func:`bangbang_plan` (rigid-model bang-bang) and
:func:`input_shaped_plan` (ZV / ZVD shaping of it on the first mode).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import casadi as ca
import numpy as np
import scipy.linalg as la

from ._validate import expect_type, positive_number, whole_number
from .limits import MAX_INTERVALS, check_intervals, check_move_time, rigid_move_time
from .fe import FEModel
from .modal import ModalResult, modal_analysis
from .newmark import zoh_flow
from .plant import output_row
from .torque import TorqueProfile
from .errors import RequestError

__all__ = ["AliasedIntervals", "Plan", "bangbang_plan", "input_shaped_plan", "plan_move", "shaper_impulses",
           "status_word"]


@dataclass(frozen=True, eq=False)
class Plan:
    """A planned torque sequence and its predicted motion.

    Attributes
    ----------
    t : ndarray, shape (N + 1,)
        Interval boundaries (nodes) [s].
    torque : ndarray, shape (N + 1,) or (N,)
        ``hold="linear"``: the torque at each node, linear in between, zero at
        both ends [N m]; ``hold="zero"``: the torque held on each interval.
    states : ndarray, shape (2 (n_modes + 1), N + 1)
        Planned modal states of the nominal plant, ``[rigid_angle, eta_k…,
        rigid_rate, eta_k_rate…]`` (the :func:`flexctrl.plant` ordering).
    outputs : mapping of str to ndarray, shape (N + 1,)
        Planned ``hub_angle``, ``tip_position``, ``tip_deflection``.
    status : str
        ``"optimal"``, ``"infeasible"`` or IPOPT's own word.
    solver_status : str
        IPOPT's return status, verbatim, or the QP's (``"QP optimal"``).
    iterations : int
        IPOPT iterations, or active-set changes of the QP.
    solve_time_s : float
        Wall time of the solve [s].
    final_time_s : float
    objective : float
    message : str
        Why a plan is infeasible, in words.
    hold : str
        ``"linear"`` or ``"zero"`` (see ``torque``).
    """

    t: np.ndarray
    torque: np.ndarray
    states: np.ndarray
    outputs: Mapping[str, np.ndarray]
    status: str
    solver_status: str
    iterations: int
    solve_time_s: float
    final_time_s: float
    objective: float
    message: str = ""
    hold: str = "zero"

    def summary(self) -> dict:
        """Scalar results (the ``flexctrl plan --json`` keys, without the replays)."""
        return {
            "status": self.status,
            "solver_status": self.solver_status,
            "message": self.message,
            "final_time_s": self.final_time_s,
            "solve_time_s": self.solve_time_s,
            "iterations": self.iterations,
            "torque_peak_nm": float(np.max(np.abs(self.torque))) if self.torque.size else 0.0,
            "intervals": int(self.t.size - 1),
            "hold": self.hold,
        }

    def table(self) -> dict[str, np.ndarray]:
        """Columns of ``plan.csv``: node times, the torque at (linear) or held from (zero hold) each node, outputs."""
        torque = self.torque if self.hold == "linear" else np.append(self.torque, 0.0)
        return {"t": self.t, "torque": torque, **self.outputs}

    def profile(self) -> TorqueProfile:
        """The torque as a :class:`flexctrl.TorqueProfile` for simulation (``table`` or ``steps``)."""
        kind = "table" if self.hold == "linear" else "steps"
        return TorqueProfile(kind, times=tuple(self.t), values=tuple(self.torque))


def _zoh_blocks(omega, c, h, lib):
    """Per-mode exact ZOH flow for interval ``h`` (symbolic in ``h`` when lib is casadi)."""
    E11, E12, E21, E22, G1, G2 = [], [], [], [], [], []
    for w, ci in zip(omega, c):
        if w == 0 and ci == 0:
            E11.append(1 + 0 * h), E12.append(h), E21.append(0 * h), E22.append(1 + 0 * h)
            G1.append(h * h / 2), G2.append(h)
            continue
        for entries, value in zip((E11, E12, E21, E22, G1, G2), zoh_flow(w, ci, h, lib)):
            entries.append(value)
    return E11, E12, E21, E22, G1, G2


def _ramp_blocks(omega, c, h, G1, G2):
    """Per-mode response over ``h`` to a unit ramp ``s / h`` (first-order hold), symbolic in ``h`` like :func:`_zoh_blocks`.

    ``G1, G2`` are the held-torque responses of :func:`_zoh_blocks` for the same ``h``.

    For ``x' = A x + B u``: ``∫₀ʰ e^{A(h−s)} B s/h ds = A⁻¹ (Γ₀ / h − B)`` with ``Γ₀`` the
    held-torque response, i.e. ``((1 − (G₂ + c G₁)/h) / ω², G₁ / h)`` per unit ``b``;
    the rigid mode's is ``(h²/6, h/2)``.
    """
    R1, R2 = [], []
    for w, ci, g1, g2 in zip(omega, c, G1, G2):
        if w == 0 and ci == 0:
            R1.append(h * h / 6), R2.append(h / 2)
        else:
            R1.append((1 - (g2 + ci * g1) / h) / w**2), R2.append(g1 / h)
    return R1, R2


class _Variant:
    """Modal data of one plant variant (n_modes kept)."""

    def __init__(self, fe: FEModel, n_modes: int, modes: ModalResult | None) -> None:
        if modes is None or modes.omega.size < n_modes + 1:
            modes = modal_analysis(fe, n_modes)
        k = n_modes + 1
        self.fe = fe
        self.omega = modes.omega[:k]
        self.c = modes.modal_damping[:k]
        if np.any(self.c[1:] >= 2 * self.omega[1:]):
            raise RequestError("plan: overdamped flexible modes are not supported")
        Phi = modes.shapes[:, :k].copy()
        Phi[:, 0] *= math.sqrt(fe.hub_axis_inertia)
        self.b = Phi.T @ fe.B
        self.b[0] /= fe.hub_axis_inertia
        self.rows = {name: output_row(fe, name)[0] @ Phi for name in ("hub_angle", "tip_position", "tip_deflection", "root_moment")}


def status_word(ipopt_status: str) -> str:
    """A plan's status from IPOPT's: ``"optimal"``, ``"infeasible"``, or IPOPT's own word for anything else."""
    if ipopt_status in ("Solve_Succeeded", "Solved_To_Acceptable_Level"):
        return "optimal"
    if ipopt_status in ("Infeasible_Problem_Detected", "Restoration_Failed", "Local_Infeasibility"):
        return "infeasible"
    return ipopt_status


@dataclass(frozen=True)
class _Request:
    """A checked :func:`plan_move` request (the arguments it was given, validated)."""

    angle: float
    final_time: float | None
    weights: Mapping[str, float]
    torque_max: float
    torque_rate_max: float | None
    output_bounds: tuple[tuple[str, float], ...]
    n_modes: int
    intervals: int
    max_iter: int
    hold: str
    smoothing: float
    solver: str
    is_qp: bool

    @property
    def linear(self) -> bool:
        return self.hold == "linear"


def _finite_real(name: str, value, what: str) -> float:
    """``value`` as a finite float (any sign), refusing booleans, strings, arrays, NaN and inf by name."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)) \
            or not math.isfinite(value):
        raise RequestError(f"{name} = {value!r:.60}: expected {what}")
    return value


def _checked_request(fe: FEModel, angle, final_time, objective, torque_max, torque_rate_max, tip_deflection_max,
                     root_moment_max, n_modes, intervals, variants, max_iter, hold, smoothing, solver) -> _Request:
    """Every argument of :func:`plan_move` checked at the boundary (``RequestError`` naming the first bad one)."""
    expect_type("plan_move(fe)", fe, FEModel)
    _finite_real("angle", angle, "a finite target angle [rad]")
    positive_number("torque_max", torque_max, "a torque bound > 0 [N m]")
    for name, v in (("torque_rate_max", torque_rate_max), ("tip_deflection_max", tip_deflection_max),
                    ("root_moment_max", root_moment_max)):
        if v is not None:
            positive_number(name, v, "a bound > 0")
    if final_time is not None:
        positive_number("final_time", final_time, "a duration > 0 [s]")
    whole_number("intervals", intervals, 2, what="an integer >= 2")
    whole_number("n_modes", n_modes, 0, fe.n_dof - 1, what=f"an integer from 0 to {fe.n_dof - 1}")
    whole_number("max_iter", max_iter, 1, what="an IPOPT iteration limit >= 1")
    for i, v in enumerate(variants):
        expect_type(f"plan_move(variants[{i}])", v, FEModel)
    if not isinstance(objective, (str, Mapping)):
        raise RequestError(f"objective = {objective!r:.60}: expected 'energy', 'vibration', 'time' "
                           f"or a mapping of them to weights")
    weights = {objective: 1.0} if isinstance(objective, str) else dict(objective)
    for key, w in weights.items():
        if key not in ("energy", "vibration", "time"):
            raise RequestError(f"objective {key!r}: expected 'energy', 'vibration' or 'time'")
        positive_number(f"objective weight {key}", w, ">= 0", allow_zero=True)
    if final_time is None and weights.get("time", 0) == 0:
        raise RequestError("final_time = None (free) needs a 'time' term in the objective")
    if final_time is not None and weights.get("time", 0):
        weights.pop("time")
    positive_number("smoothing", smoothing, "a fraction of the move time >= 0", allow_zero=True)
    if hold not in ("linear", "zero"):
        raise RequestError(f"hold = {hold!r}: expected 'linear' or 'zero'")
    if solver not in ("auto", "qp", "ipopt"):
        raise RequestError(f"solver = {solver!r}: expected 'auto', 'qp' or 'ipopt'")
    is_qp = (final_time is not None and {k for k, w in weights.items() if w} == {"energy"}
             and torque_rate_max is None and tip_deflection_max is None and root_moment_max is None)
    if solver == "qp" and not is_qp:
        raise RequestError("solver = 'qp': expected a fixed-time, energy-only plan with torque bounds only "
                           "(no torque-rate or output bounds)")
    check_intervals(int(intervals), 2 * (n_modes + 1), free_time=final_time is None, hold=hold)
    bounds = tuple((name, b) for name, b in (("tip_deflection", tip_deflection_max),
                                             ("root_moment", root_moment_max)) if b is not None)
    return _Request(angle=angle, final_time=final_time, weights=weights, torque_max=torque_max,
                    torque_rate_max=torque_rate_max, output_bounds=bounds, n_modes=int(n_modes),
                    intervals=int(intervals), max_iter=int(max_iter), hold=hold, smoothing=smoothing,
                    solver=solver, is_qp=is_qp)


def plan_move(
    fe: FEModel,
    angle: float,
    *,
    final_time: float | None = None,
    objective: str | Mapping[str, float] = "energy",
    torque_max: float = 0.5,
    torque_rate_max: float | None = None,
    tip_deflection_max: float | None = None,
    root_moment_max: float | None = None,
    n_modes: int = 4,
    intervals: int = 200,
    variants: Sequence[FEModel] = (),
    modes: ModalResult | None = None,
    max_iter: int = 500,
    hold: str = "linear",
    smoothing: float = 0.08,
    solver: str = "auto",
    model: str = "linear",
) -> Plan:
    """Plan a rest-to-rest move of the hub to ``angle``.

    Parameters
    ----------
    fe : FEModel
        Nominal model.
    angle : float
        Target hub angle [rad].
    final_time : float, optional
        Move duration [s]; ``None`` for a free (minimum-time) duration.
    objective : str or mapping
        ``"energy"``, ``"vibration"``, ``"time"``, or weights of each.  The
        energy term is ``∫ τ² dt + (smoothing · T)² ∫ τ̇² dt`` [N² m² s]
        (normalised by ``torque_max²``).
    torque_max : float
        ``|τ| <= torque_max`` on every interval [N m], > 0.
    torque_rate_max : float, optional
        ``|Δτ / h| <= torque_rate_max`` between intervals (and from/to rest) [N m/s].
    tip_deflection_max, root_moment_max : float, optional
        Bounds [m], [N m], imposed at the interval boundaries and quarter points.
    n_modes : int
        Flexible modes kept in the plan.
    intervals : int
        Number of held-torque intervals ``N``.
    variants : sequence of FEModel
        Other plants the same torque must leave (nearly) at rest (robust plan).
    modes : ModalResult, optional
        Modes of ``fe`` to reuse.
    max_iter : int
        IPOPT iteration limit.
    hold : {"linear", "zero"}
        ``linear``: torque piecewise linear between the nodes, zero at both
        ends (smooth: the truncated modes see no torque step); ``zero``: held
        on each interval.
    smoothing : float
        Time scale of the torque-rate penalty in the energy term, as a
        fraction of the move time (>= 0; 0: pure ∫ τ² dt).  The default 0.08
        lets a rigid + 4 mode plan leave the 32-element arm ~2000x calmer
        than the rigid bang-bang; without it, 215x (the optimum's ramps at the
        ends and its kinks excite the truncated modes).
    solver : {"auto", "qp", "ipopt"}
        ``auto``: the QP for a fixed-time minimum-energy plan with torque
        bounds only, IPOPT otherwise (and if the QP fails); ``qp`` insists on
        the QP (``ValueError`` for other problems); ``ipopt`` always IPOPT.
    model : {"linear", "nonlinear"}
        ``linear``: the modal plant above.  ``nonlinear``: the geometrically exact arm
        (:func:`flexctrl.nl_planner.plan_nonlinear`: fixed time and minimum energy, or minimum time
        (``final_time=None`` with a ``time`` objective, whose weights it sets itself), torque and torque-rate
        bounds; ``n_modes`` are its assumed modes; ``variants``, output bounds and ``hold="zero"`` are refused).

    Returns
    -------
    Plan
        Its ``status`` says whether to trust it.

    Raises
    ------
    RequestError
        A bad argument (named), bounds, times or objective; a fixed time and ``intervals`` on which a kept
        mode, bound to end at rest, aliases to under one cycle over the move (``ω T / 2π`` within 1 of a
        nonzero multiple of ``intervals``), with interval counts that do not.
    """
    if model != "linear":
        return _nonlinear_plan(fe, angle, model, final_time=final_time, objective=objective, torque_max=torque_max,
                               torque_rate_max=torque_rate_max, bounds=(tip_deflection_max, root_moment_max),
                               n_modes=n_modes, intervals=intervals, variants=variants, max_iter=max_iter, hold=hold,
                               smoothing=smoothing)
    req = _checked_request(fe, angle, final_time, objective, torque_max, torque_rate_max, tip_deflection_max,
                           root_moment_max, n_modes, intervals, variants, max_iter, hold, smoothing, solver)
    nominal = _Variant(fe, req.n_modes, modes)
    rigid_T = 2 * math.sqrt(abs(angle) * fe.hub_axis_inertia / torque_max)
    _check_reachable(req, nominal, fe.hub_axis_inertia)
    _check_aliasing(req, nominal)
    all_variants = [nominal] + [_Variant(v, req.n_modes, None) for v in variants]
    if req.is_qp and solver != "ipopt" and rigid_T <= final_time:
        plan = _energy_qp(all_variants, angle, final_time, torque_max, req.intervals, hold, req.weights["energy"],
                          smoothing * final_time)
        if plan is not None or solver == "qp":
            return plan if plan is not None else _energy_qp_failed(final_time, req.intervals, hold)
    nlp = _build_nlp(req, all_variants, rigid_T)
    return _solve_nlp(nlp, req, nominal)


def _nonlinear_plan(fe: FEModel, angle, model, *, final_time, objective, torque_max, torque_rate_max, bounds,
                    n_modes, intervals, variants, max_iter, hold, smoothing) -> Plan:
    """``plan_move(..., model="nonlinear")``: what the nonlinear planner does not offer is refused by name."""
    if model != "nonlinear":
        raise RequestError(f"model = {model!r:.60}: expected 'linear' or 'nonlinear'")
    free = final_time is None and (objective == "time" or (isinstance(objective, Mapping) and "time" in objective))
    refused = [(final_time is None and not free, "final_time = None without a 'time' objective"),
               (final_time is not None and objective != "energy", f"objective = {objective!r:.60}"),
               (any(b is not None for b in bounds),
               "tip_deflection_max / root_moment_max"), (len(variants) > 0, "variants"), (hold != "linear", f"hold = {hold!r}")]
    for bad, what in refused:
        if bad:
            raise RequestError(f"{what}: not offered with model = 'nonlinear' (a fixed-time minimum-energy or a "
                               f"minimum-time plan with torque and torque-rate bounds)")
    from .nl_planner import plan_nonlinear  # below planner in the pipeline's reading order: it warm-starts from it

    return plan_nonlinear(fe, angle, final_time=final_time, torque_max=torque_max, torque_rate_max=torque_rate_max,
                          n_modes=n_modes, intervals=intervals, smoothing=smoothing, max_iter=max_iter)


def rate_limited_move_time(angle: float, inertia: float, torque_max: float, torque_rate_max: float) -> float:
    """Shortest rest-to-rest time of a rigid arm with ``|τ| <= τ_max`` and ``|τ̇| <= τ̇_max`` [s].

    The optimum is the symmetric S-curve (ramps at the rate bound, plateaus at the torque bound):
    with ramp time ``a = τ_max / τ̇_max``, ``T = a + √(a² + 4 |θ| I_O / τ_max)``; when the torque
    never reaches ``τ_max`` (``2 τ̇_max a³ = |θ| I_O`` gives ``a τ̇_max < τ_max``), a triangle,
    ``T = 4 (|θ| I_O / (2 τ̇_max))^(1/3)``.  Both reach ``2 √(|θ| I_O / τ_max)`` as ``τ̇_max → ∞``.
    """
    a = torque_max / torque_rate_max
    triangle = (abs(angle) * inertia / (2 * torque_rate_max)) ** (1 / 3)
    if triangle * torque_rate_max <= torque_max:
        return 4 * triangle
    return a + math.sqrt(a * a + 4 * abs(angle) * inertia / torque_max)


def _check_reachable(req: _Request, nominal: _Variant, inertia: float) -> None:
    """Refuse, before any solve, what the rigid mode alone already rules out or the intervals cannot resolve.

    A fixed time below the rigid bound: the rigid mode is a double integrator with ``I_O`` whatever the
    flexible modes do, so no torque within the limits reaches ``angle`` in time (the bound with the
    rate-limited ramps for a piecewise-linear torque; the bang-bang one for a held torque, whose steps
    the rate bound limits only per interval).  A free time whose rigid bound leaves intervals longer
    than half the first kept flexible period: the transcription cannot resolve that mode (measured
    on the paper's arm, rigid + 4 modes, 200 intervals: every such request, 50 rad to 1e6 rad, took
    7-620 s of IPOPT, two of five ending at the iteration limit; below it, 1-9 s).
    """
    angle, torque_max, N = req.angle, req.torque_max, req.intervals
    if req.final_time is not None:
        if req.torque_rate_max is None or not req.linear:
            check_move_time(angle, torque_max, inertia, req.final_time, target_name="angle",
                            t_end_name="final_time")
            return
        bound = rate_limited_move_time(angle, inertia, torque_max, req.torque_rate_max)
        if bound > req.final_time:
            raise RequestError(
                f"angle {angle:g} rad with torque_max {torque_max:g} N m and torque_rate_max "
                f"{req.torque_rate_max:g} N m/s needs {bound:.4g} s even for a rigid arm (rate-limited bang-bang, "
                f"I_O = {inertia:.4g} kg m^2), longer than final_time = {req.final_time:g} s: use a longer "
                f"final_time, a larger torque_max or torque_rate_max, or a smaller angle")
        return
    if nominal.omega.size < 2:
        return
    rigid_T = rigid_move_time(angle, inertia, torque_max)
    period = 2 * math.pi / nominal.omega[1]
    if rigid_T / N > period / 2:
        needed = math.ceil(2 * rigid_T / period)
        advice = f"intervals >= {needed}, " if needed <= MAX_INTERVALS else ""
        raise RequestError(
            f"angle = {angle:g} rad: a minimum-time move with torque_max {torque_max:g} N m takes at least "
            f"{rigid_T:.4g} s (rigid bang-bang), so intervals = {N} are at least {rigid_T / N:.3g} s long, more "
            f"than half the first flexible period ({period:.3g} s): the plan cannot resolve that mode; use "
            f"{advice}a smaller angle, a larger torque_max or n_modes = 0")


#: Fewest cycles over a fixed-time move that a kept mode's alias on the intervals may make (see
#: :func:`_check_aliasing`).
ALIAS_CYCLES_MIN = 1.0
#: The alias cycles an interval count the refusal suggests must reach (measured: 1.46 and above cost at most
#: 1.18 times the energy of the plan without aliasing).
ALIAS_CYCLES_SUGGESTED = 1.5


class AliasedIntervals(RequestError):
    """A fixed-time plan refused because its intervals alias a kept mode (:func:`plan_move`).

    Attributes
    ----------
    intervals : tuple of int
        The nearest interval counts below and above the refused one on which every kept mode's alias makes
        at least :data:`ALIAS_CYCLES_SUGGESTED` cycles over the move (either may be missing).
    n_modes : int
        The most flexible modes the refused intervals alias none of.
    """

    def __init__(self, message: str, *, intervals: tuple[int, ...], n_modes: int) -> None:
        super().__init__(message)
        self.intervals = intervals
        self.n_modes = n_modes


def _alias_cycles(omega: np.ndarray, final_time: float, intervals: int) -> np.ndarray:
    """Cycles over the move of each mode's alias on the node grid, ``|ω T / 2π − j N|`` with ``j`` the nearest
    whole number of cycles per interval; ``inf`` for a mode under half a cycle per interval (``j = 0``: no alias)."""
    m = np.asarray(omega, dtype=float) * final_time / (2 * math.pi)
    j = np.round(m / intervals)
    return np.where(j >= 1, np.abs(m - j * intervals), np.inf)


def _check_aliasing(req: _Request, nominal: _Variant) -> None:
    """Refuse a fixed-time plan whose intervals alias a kept mode onto a near-standstill.

    A kept mode at ``ω h = 2π (j + f)`` (``j >= 1``) is seen by the torque nodes only through its alias, a mode
    of ``|f| N`` cycles over the move, scaled by the hold's spectrum (``sinc²(ω h / 2)``, ``sinc`` for a held
    torque), which vanishes at ``ω h = 2π j``.  The hard rest condition divides that scale out, so the plan
    must bring to rest a mode that, on the grid, makes under a cycle during the move, together with the rigid
    move itself.  Measured on the paper's arm (32 elements, 3 rad in 2.5 s, 20 N m, rigid + 6 modes; the
    same for the QP and IPOPT, either hold, 1.5-4 s): alias cycles 0.46 / 0.54 / 0.92 -> 275 / 98 / 8.4 times
    the energy of the plan on a grid without aliasing (18.4 N m peak instead of 2.4; 650 mm tip deflection in
    the move; 51 mm left on the nonlinear referee instead of 0.71 mm, while the linear FE model ends at rest,
    0.014 mm); 1.08 -> 3.7 times; 1.46 and above -> at most 1.18 times, the referee as without aliasing.
    Plans with a vibration term in the objective (no hard rest of the flexible modes) are not affected.
    """
    if req.final_time is None or req.weights.get("vibration", 0) or nominal.omega.size < 2:
        return
    T, N = req.final_time, req.intervals
    omega = np.sqrt(np.maximum(nominal.omega[1:] ** 2 - nominal.c[1:] ** 2 / 4, 0.0))  # damped: the flow's
    cycles = _alias_cycles(omega, T, N)
    bad = np.flatnonzero(cycles < ALIAS_CYCLES_MIN)
    if bad.size == 0:
        return
    k = int(bad[np.argmin(cycles[bad])])
    fewest = 2 * (req.n_modes + 1) + (1 if req.linear else 0)  # check_intervals' fixed-time minimum

    def clean(n: int) -> bool:
        return fewest <= n <= MAX_INTERVALS and bool(np.all(_alias_cycles(omega, T, n) >= ALIAS_CYCLES_SUGGESTED))

    nearby = [n for n in (next((n for n in range(N - 1, fewest - 1, -1) if clean(n)), None),
                          next((n for n in range(N + 1, min(4 * N, MAX_INTERVALS) + 1) if clean(n)), None))
              if n is not None]
    resolving = math.ceil(omega[-1] * T / math.pi)
    options = ([f"intervals = {' or '.join(map(str, nearby))}"] if nearby else []) + (
        [f"intervals >= {resolving} (every kept mode under half a cycle per interval)"]
        if resolving <= MAX_INTERVALS else []) + [f"n_modes <= {int(bad[0])}"]
    raise AliasedIntervals(
        f"intervals = {N}: flexible mode {k + 1} ({omega[k]:.4g} rad/s) makes {omega[k] * T / N / (2 * math.pi):.4f} "
        f"cycles per interval of {T / N:.4g} s, so on these intervals it looks like a mode of {cycles[k]:.2f} "
        f"cycles over the {T:g} s move, fewer than {ALIAS_CYCLES_MIN:g}: leaving it at rest takes many times the "
        f"torque a smooth move needs; use {', '.join(options)}", intervals=tuple(nearby), n_modes=int(bad[0]))


@dataclass(frozen=True, eq=False)
class _NLP:
    """The CasADi Opti problem of a plan and the expressions its result is read from."""

    opti: ca.Opti
    U: ca.MX       # the torque at the nodes (linear) or on the intervals (zero hold) [N m]
    T: ca.MX | float
    cost: ca.MX | float
    D: ca.MX       # the nominal plant's modal displacements at the nodes, (n, N + 1)
    V: ca.MX       # and rates


def _torque_variables(opti: ca.Opti, req: _Request, rigid_T: float):
    """Decision variables of the torque and the duration, with the torque and torque-rate bounds.

    Returns ``(U, T, h, U_start, U_change)``: the torque at each interval's start and its change
    over the interval (``None`` for a held torque).
    """
    N = req.intervals
    if req.linear:  # node values, zero at both ends
        U_inner = opti.variable(1, N - 1)
        U = ca.horzcat(0, U_inner, 0)
    else:
        U_inner = U = opti.variable(1, N)
    if req.final_time is None:
        T = opti.variable()
        opti.subject_to(T >= rigid_T * 0.999)  # no move beats the rigid bang-bang time
        opti.set_initial(T, 1.3 * rigid_T)
    else:
        T = req.final_time
    h = T / N
    opti.subject_to(opti.bounded(-1, U_inner / req.torque_max, 1))
    if req.torque_rate_max is not None:
        du = U[1:] - U[:-1] if req.linear else ca.horzcat(U[0], U[1:] - U[:-1], -U[-1])
        opti.subject_to(opti.bounded(-req.torque_rate_max * h, du, req.torque_rate_max * h))
    # the torque at each interval's start, and its change over the interval (zero for a held torque)
    U_start, U_change = (U[:-1], U[1:] - U[:-1]) if req.linear else (U, None)
    return U, T, h, U_start, U_change


def _state_scales(var: _Variant, u_scale: float, angle: float, rigid_T: float):
    """States scaled so every mode's amplitude is O(1): d ~ b u / omega^2, v ~ b u / omega."""
    scale_d = np.where(var.omega > 0, np.abs(var.b) * u_scale / np.maximum(var.omega, 1e-12) ** 2, abs(angle) + 1e-3)
    scale_d = np.maximum(scale_d, 1e-12)
    scale_v = np.where(var.omega > 0, scale_d * var.omega, abs(angle) / max(rigid_T, 1e-9) + 1e-6)
    return scale_d, scale_v


def _variant_dynamics(opti: ca.Opti, var: _Variant, req: _Request, h, U_start, U_change, rigid_T: float):
    """One variant's modal states at the nodes, tied by its exact ZOH / first-order-hold flow, from rest.

    Returns ``(D, V, Dn, Vn, scale_d, scale_v, Bd, dB)``: physical and scaled states, their scales,
    and the interval-start torque and its change, repeated over the modes.
    """
    N, n = req.intervals, var.omega.size
    blocks = _zoh_blocks(var.omega, var.c, h, ca)
    E11, E12, E21, E22, G1, G2 = (ca.vertcat(*e) for e in blocks)
    R1, R2 = (ca.vertcat(*r) for r in _ramp_blocks(var.omega, var.c, h, *blocks[4:])) if req.linear \
        else (None, None)
    scale_d, scale_v = _state_scales(var, req.torque_max, req.angle, rigid_T)
    Dn = opti.variable(n, N + 1)
    Vn = opti.variable(n, N + 1)
    D = ca.diag(scale_d) @ Dn
    V = ca.diag(scale_v) @ Vn
    Bd = ca.repmat(U_start, n, 1)
    ramp_d = ramp_v = 0
    dB = None
    if req.linear:
        dB = ca.repmat(U_change, n, 1)
        ramp_d, ramp_v = ca.repmat(R1 * var.b, 1, N) * dB, ca.repmat(R2 * var.b, 1, N) * dB
    opti.subject_to(D[:, 1:] == ca.repmat(E11, 1, N) * D[:, :-1] + ca.repmat(E12, 1, N) * V[:, :-1]
                    + ca.repmat(G1 * var.b, 1, N) * Bd + ramp_d)
    opti.subject_to(V[:, 1:] == ca.repmat(E21, 1, N) * D[:, :-1] + ca.repmat(E22, 1, N) * V[:, :-1]
                    + ca.repmat(G2 * var.b, 1, N) * Bd + ramp_v)
    opti.subject_to(Dn[:, 0] == 0)
    opti.subject_to(Vn[:, 0] == 0)
    return D, V, Dn, Vn, scale_d, scale_v, Bd, dB


def _nominal_end_and_warm_start(opti: ca.Opti, req: _Request, Dn, Vn, D, scale_d) -> None:
    """The nominal plant at rest at ``angle`` after ``T`` (its flexible modes too, unless a vibration term
    weighs them), and the warm start: the rigid angle along a smooth step."""
    N = req.intervals
    opti.subject_to(D[0, N] == req.angle)
    opti.subject_to(Vn[0, N] == 0)
    if req.weights.get("vibration", 0) == 0:
        opti.subject_to(Dn[1:, N] == 0)
        opti.subject_to(Vn[1:, N] == 0)
    guess = np.clip(np.linspace(0, 1, N + 1), 0, 1)
    opti.set_initial(Dn[0, :], req.angle * (3 * guess**2 - 2 * guess**3) / scale_d[0])


def _output_bound_constraints(opti: ca.Opti, var: _Variant, req: _Request, h, D, V, Bd, dB) -> None:
    """Tip-deflection and root-moment bounds at the nodes and at quarter points inside each interval.

    The quarter points use the exact flows of a part interval: a bound checked at the nodes alone is
    broken between them.
    """
    N = req.intervals
    inner = []
    for frac in (0.25, 0.5, 0.75):
        part_blocks = _zoh_blocks(var.omega, var.c, frac * h, ca)
        e11, e12, _, _, g1, _ = (ca.vertcat(*e) for e in part_blocks)
        part = (ca.repmat(e11, 1, N) * D[:, :-1] + ca.repmat(e12, 1, N) * V[:, :-1]
                + ca.repmat(g1 * var.b, 1, N) * Bd)
        if req.linear:  # the ramp over the part interval reaches frac of the change
            r1 = ca.vertcat(*_ramp_blocks(var.omega, var.c, frac * h, *part_blocks[4:])[0])
            part += frac * ca.repmat(r1 * var.b, 1, N) * dB
        inner.append(part)
    for name, bound in req.output_bounds:
        row = ca.DM(var.rows[name]).T
        for X in (D, *inner):
            opti.subject_to(opti.bounded(-bound, ca.mtimes(row, X), bound))


def _add_energy_cost(cost, req: _Request, U, T, h):
    """``cost`` plus ``∫ τ² dt + (s T)² ∫ τ̇² dt``, normalised by ``torque_max²`` (the changes between
    nodes, and from and to rest, for the rate term), each term added in turn."""
    u_scale = req.torque_max
    if req.linear:  # ∫ τ² dt of the piecewise-linear torque
        u0, u1 = U[:-1] / u_scale, U[1:] / u_scale
        cost += req.weights["energy"] * ca.sum2(u0**2 + u0 * u1 + u1**2) * h / 3
    else:
        cost += req.weights["energy"] * ca.sumsqr(U / u_scale) * h
    if req.smoothing:  # (s T)² ∫ τ̇² dt: the changes between nodes (and from and to rest)
        jumps = (U[1:] - U[:-1]) if req.linear else ca.horzcat(U[0], U[1:] - U[:-1], -U[-1])
        cost += req.weights["energy"] * (req.smoothing * T) ** 2 * ca.sumsqr(jumps / u_scale) / h
    return cost


def _build_nlp(req: _Request, variants: list[_Variant], rigid_T: float) -> _NLP:
    """The multiple-shooting NLP: torque and duration, each variant's exact flows, bounds, objective."""
    opti = ca.Opti()
    U, T, h, U_start, U_change = _torque_variables(opti, req, rigid_T)
    N = req.intervals
    cost = 0
    X_nominal = None
    for j, var in enumerate(variants):
        D, V, Dn, Vn, scale_d, scale_v, Bd, dB = _variant_dynamics(opti, var, req, h, U_start, U_change, rigid_T)
        if j == 0:
            X_nominal = (D, V)
            _nominal_end_and_warm_start(opti, req, Dn, Vn, D, scale_d)
            if req.output_bounds:
                _output_bound_constraints(opti, var, req, h, D, V, Bd, dB)
        if req.weights.get("vibration", 0):
            flex_energy = ca.sumsqr(Vn[1:, N] * scale_v[1:] / np.max(scale_v[1:], initial=1.0)) + ca.sumsqr(
                (D[1:, N] * var.omega[1:]) / np.max(scale_v[1:], initial=1.0))
            cost += req.weights["vibration"] * flex_energy
    if req.weights.get("energy", 0):
        cost = _add_energy_cost(cost, req, U, T, h)
    if req.weights.get("time", 0):
        cost += req.weights["time"] * T
    opti.minimize(cost)
    opti.solver("ipopt", {"print_time": False},
                {"print_level": 0, "sb": "yes", "max_iter": req.max_iter, "tol": 1e-10})
    return _NLP(opti=opti, U=U, T=T, cost=cost, D=X_nominal[0], V=X_nominal[1])


def _solve_nlp(nlp: _NLP, req: _Request, nominal: _Variant) -> Plan:
    """Solve with IPOPT, map its status (a converged point that breaks a constraint is infeasible) and
    hand back the plan, its torque clipped to the bound IPOPT relaxes by ~1e-8."""
    opti, angle, final_time, torque_max = nlp.opti, req.angle, req.final_time, req.torque_max
    start = time.perf_counter()
    try:
        sol = opti.solve_limited()
    except RuntimeError:  # IPOPT gave up (e.g. infeasible): keep its status, never its numbers as a plan
        sol = opti.debug
    solve_time = time.perf_counter() - start
    stats = opti.stats()
    ipopt_status = str(stats.get("return_status", "unknown"))
    status = status_word(ipopt_status)
    value = sol.value
    u = np.atleast_1d(np.asarray(value(nlp.U), dtype=float)).ravel()
    T_val = float(value(nlp.T)) if final_time is None else float(final_time)
    D_val = np.atleast_2d(np.asarray(value(nlp.D), dtype=float))
    V_val = np.atleast_2d(np.asarray(value(nlp.V), dtype=float))
    message = ""
    if status == "optimal":
        violation = float(stats.get("iterations", {}).get("inf_pr", [0.0])[-1]) \
            if isinstance(stats.get("iterations"), dict) else 0.0
        if np.abs(u).max() > torque_max * (1 + 1e-6) or abs(D_val[0, -1] - angle) > 1e-6 * max(abs(angle), 1e-3) \
                or violation > 1e-6:
            status, message = "infeasible", "IPOPT converged to a point that violates the constraints"
    if status == "optimal":  # IPOPT relaxes bounds by ~1e-8: hand back a torque that honours them exactly
        clipped = np.clip(u, -torque_max, torque_max)
        if not np.array_equal(clipped, u):  # and the states that torque gives (measured: 8e-7 of a state's peak)
            u = clipped
            D_val, V_val = _node_states(u, req.hold, *_interval_maps(nominal, T_val / req.intervals, req.hold,
                                                                     req.intervals + 1))
    cost = nlp.cost
    return Plan(
        t=np.linspace(0.0, T_val, req.intervals + 1),
        torque=u,
        states=np.vstack([D_val, V_val]),
        outputs={name: nominal.rows[name] @ D_val for name in ("hub_angle", "tip_position", "tip_deflection")},
        status=status,
        solver_status=ipopt_status,
        iterations=int(stats.get("iter_count", -1)),
        solve_time_s=solve_time,
        final_time_s=T_val,
        objective=float(value(cost)) if not isinstance(cost, (int, float)) else float(cost),
        message=message,
        hold=req.hold,
    )


def _interval_maps(var: _Variant, h: float, hold: str, n_powers: int):
    """Numeric per-mode maps of the intervals: ``x_{k+1} = E x_k + P_a u_k + P_b u_{k+1}``, x = (d, v).

    Returns ``E^m`` for ``m < n_powers`` (n, 2, 2, n_powers) — the exact flow over ``m h`` —
    and ``P_a``, ``P_b`` (n, 2) (``P_b = 0`` for a held torque).
    """
    E11, E12, E21, E22, G1, G2 = (np.asarray(x, dtype=float) for x in _zoh_blocks(var.omega, var.c, h, np))
    held = np.stack([G1, G2], axis=-1) * var.b[:, None]
    m_h = h * np.arange(n_powers)
    powers = np.empty((var.omega.size, 2, 2, n_powers))
    free = (var.omega == 0) & (var.c == 0)
    powers[free] = np.array([[np.ones_like(m_h), m_h], [np.zeros_like(m_h), np.ones_like(m_h)]])
    if (~free).any():
        e11, e12, e21, e22, _, _ = zoh_flow(var.omega[~free, None], var.c[~free, None], m_h[None, :])
        powers[~free] = np.stack([np.stack([e11, e12], axis=1), np.stack([e21, e22], axis=1)], axis=1)
    if hold == "zero":
        return powers, held, np.zeros_like(held)
    ramp = np.stack([np.asarray(r, dtype=float) for r in _ramp_blocks(var.omega, var.c, h, G1, G2)],
                    axis=-1) * var.b[:, None]
    return powers, held - ramp, ramp


def _box_qp(Hd: np.ndarray, He: np.ndarray, A: np.ndarray, b: np.ndarray, max_iter: int = 60):
    """``min ½ xᵀ H x`` s.t. ``A x = b``, ``−1 <= x <= 1``, H tridiagonal SPD (diagonal ``Hd``, off-diagonal ``He``).

    Primal–dual active set (Hintermüller, Ito & Kunisch, SIAM J. Optim. 13, 2003): each step
    solves the equality-constrained QP on the free variables in closed form (banded Cholesky of
    ``H_FF``, an m × m Schur complement), then frees or fixes each variable by the sign of its
    bound multiplier.  It stops when the active set repeats: the KKT conditions then hold exactly.

    Returns
    -------
    (x, iterations) or None when it does not settle or the free set cannot meet ``A x = b``.
    """
    n = Hd.size
    upper = np.zeros(n, dtype=bool)
    lower = np.zeros(n, dtype=bool)

    def times_H(x):
        y = Hd * x
        y[:-1] += He * x[1:]
        y[1:] += He * x[:-1]
        return y

    for it in range(1, max_iter + 1):
        x = upper.astype(float) - lower
        free = np.flatnonzero(~(upper | lower))
        if free.size < A.shape[0]:
            return None
        coupled = np.diff(free) == 1  # a principal submatrix of a tridiagonal matrix stays tridiagonal
        band = np.vstack([np.concatenate([[0.0], np.where(coupled, He[free[:-1]], 0.0)]), Hd[free]])
        A_free = A[:, free]
        Hx = times_H(x)
        solved = la.solveh_banded(band, np.column_stack([A_free.T, Hx[free]]))
        S, g = solved[:, :-1], solved[:, -1]
        try:
            lam = -la.solve(A_free @ S, b - A @ x + A_free @ g, assume_a="pos")
        except (la.LinAlgError, ValueError):
            return None
        x[free] = -g - S @ lam
        mu = -(times_H(x) + A.T @ lam)  # bound multipliers: >= 0 on an active upper bound, <= 0 on a lower one
        mu[free] = 0.0
        new_upper, new_lower = mu + (x - 1) > 0, mu + (x + 1) < 0
        if np.array_equal(new_upper, upper) and np.array_equal(new_lower, lower):
            return x, it
        upper, lower = new_upper, new_lower
    return None


def _energy_qp(variants: list[_Variant], angle: float, T: float, torque_max: float, N: int, hold: str,
               weight: float, rate_time: float) -> Plan | None:
    """The fixed-time minimum-energy plan with torque bounds, as the convex QP it is (None if unsolved).

    Only the nominal plant constrains an energy-only plan (variants enter through a vibration term).
    Unknowns: the torque at the interior nodes (``linear``) or on each interval (``zero``), scaled
    by ``torque_max``; equality rows: the nominal plant at rest at ``angle`` after ``T``, each row
    scaled by its state's amplitude as in the NLP.
    """
    start = time.perf_counter()
    var = variants[0]
    h = T / N
    powers, Pa, Pb = _interval_maps(var, h, hold, N + 1)
    n = var.omega.size
    # the terminal state's column of interval k's torques: E^(N-1-k) P, shape (N, n, 2)
    reverse = powers[:, :, :, N - 1::-1]
    cols_a = np.einsum("nijk,nj->kni", reverse, Pa)
    cols_b = np.einsum("nijk,nj->kni", reverse, Pb)
    if hold == "linear":  # u_j (j = 1 … N-1) starts interval j and ends interval j - 1
        columns = cols_a[1:] + cols_b[:-1]
        Hd = np.full(N - 1, 4 * h / 3)  # ½ xᵀ H x = (h/3) Σ (x_k² + x_k x_{k+1} + x_{k+1}²)
        He = np.full(N - 2, h / 3)
    else:
        columns = cols_a
        Hd, He = np.full(N, 2 * h), np.zeros(N - 1)
    # rate_time² Σ (x_{k+1} − x_k)² / h, the ends at rest: ½ xᵀ (c L) x with L = tridiag(−1, 2, −1)
    c = 2 * rate_time**2 / h
    Hd, He = Hd + 2 * c, He - c
    scale_d = np.where(var.omega > 0, np.abs(var.b) * torque_max / np.maximum(var.omega, 1e-12) ** 2, abs(angle) + 1e-3)
    scale_d = np.maximum(scale_d, 1e-12)
    scale_v = np.where(var.omega > 0, scale_d * var.omega, abs(angle) / T + 1e-6)
    A = np.concatenate([columns[:, :, 0].T / scale_d[:, None], columns[:, :, 1].T / scale_v[:, None]]) * torque_max
    b = np.zeros(2 * n)
    b[0] = angle / scale_d[0]
    solved = _box_qp(Hd, He, A, b)
    if solved is None:
        return None
    x, iterations = solved
    if np.abs(A @ x - b).max() > 1e-9 * max(1.0, np.abs(b).max()):
        return None
    u_free = np.clip(x, -1.0, 1.0) * torque_max
    torque = np.concatenate([[0.0], u_free, [0.0]]) if hold == "linear" else u_free
    D, V = _node_states(torque, hold, powers, Pa, Pb)
    solve_time = time.perf_counter() - start
    return Plan(
        t=np.linspace(0.0, T, N + 1),
        torque=torque,
        states=np.vstack([D, V]),
        outputs={name: var.rows[name] @ D for name in ("hub_angle", "tip_position", "tip_deflection")},
        status="optimal",
        solver_status="QP optimal",
        iterations=iterations,
        solve_time_s=solve_time,
        final_time_s=float(T),
        objective=float(weight * 0.5 * x @ (Hd * x + np.concatenate([He * x[1:], [0.0]]) + np.concatenate([[0.0], He * x[:-1]]))),
        hold=hold,
    )


def _node_states(torque: np.ndarray, hold: str, powers: np.ndarray, Pa: np.ndarray, Pb: np.ndarray):
    """The modal states at the nodes from rest under ``torque``, by the exact interval maps of :func:`_interval_maps`.

    ``x_k = Σ_{i<k} E^(k-1-i) (P_a u_i + P_b u_{i+1})``: a causal convolution per mode (FFT).
    Returns ``D, V``, each (n, N + 1).
    """
    N = torque.size - 1 if hold == "linear" else torque.size
    n = powers.shape[0]
    u_start, u_end = (torque[:-1], torque[1:]) if hold == "linear" else (torque, np.zeros(N))
    forcing = Pa[:, :, None] * u_start + Pb[:, :, None] * u_end  # (n, 2, N)
    size = 2 * N + 2
    spectrum = np.einsum("nijw,njw->niw", np.fft.rfft(powers[:, :, :, :N], size), np.fft.rfft(forcing, size))
    states = np.zeros((n, 2, N + 1))
    states[:, :, 1:] = np.fft.irfft(spectrum, size)[:, :, :N]
    return states[:, 0], states[:, 1]


def _energy_qp_failed(T: float, N: int, hold: str) -> Plan:
    """What ``solver="qp"`` returns when the active-set method does not settle: no numbers."""
    n_u = N + 1 if hold == "linear" else N
    return Plan(t=np.linspace(0.0, T, N + 1), torque=np.full(n_u, np.nan), states=np.full((2, N + 1), np.nan),
                outputs={}, status="failed", solver_status="QP active set did not settle", iterations=-1,
                solve_time_s=0.0, final_time_s=float(T), objective=math.nan, hold=hold)


def bangbang_plan(fe: FEModel, angle: float, *, torque_max: float | None = None,
                  final_time: float | None = None) -> TorqueProfile:
    """Rigid-model bang-bang: ``±τ`` for half the time each, ``T = 2 √(θ I_O / τ)``.

    Give either ``torque_max`` (minimum time) or ``final_time`` (the torque
    that makes it, ``τ = 4 θ I_O / T²``).

    Returns
    -------
    TorqueProfile
    """
    expect_type("bangbang_plan(fe)", fe, FEModel)
    I_O = fe.hub_axis_inertia
    _finite_real("angle", angle, "a finite target angle [rad]")
    if (torque_max is None) == (final_time is None):
        raise RequestError("bangbang_plan: expected exactly one of torque_max and final_time")
    if torque_max is not None:
        positive_number("torque_max", torque_max, "a torque bound > 0 [N m]")
    else:
        positive_number("final_time", final_time, "a duration > 0 [s]")
    if final_time is None:
        final_time = 2 * math.sqrt(abs(angle) * I_O / torque_max)
    amplitude = 4 * angle * I_O / final_time**2
    return TorqueProfile("bangbang", amplitude=amplitude, duration=final_time)


def shaper_impulses(omega: float, zeta: float = 0.0, kind: str = "zv") -> tuple[np.ndarray, np.ndarray]:
    """ZV or ZVD input shaper for one mode (Singer & Seering, 1990).

    Parameters
    ----------
    omega : float
        Natural frequency [rad/s].
    zeta : float
        Damping ratio.
    kind : {"zv", "zvd"}

    Returns
    -------
    times : ndarray
        Impulse times [s] (0, half the damped period, …).
    amplitudes : ndarray
        Impulse amplitudes, summing to 1.
    """
    if kind not in ("zv", "zvd"):
        raise RequestError(f"kind = {kind!r}: expected 'zv' or 'zvd'")
    positive_number("omega", omega, "a natural frequency > 0 [rad/s]")
    if positive_number("zeta", zeta, "a damping ratio from 0 to below 1", allow_zero=True) >= 1:
        raise RequestError(f"zeta = {zeta!r}: expected a damping ratio from 0 to below 1")
    K = math.exp(-zeta * math.pi / math.sqrt(1 - zeta**2))
    half = math.pi / (omega * math.sqrt(1 - zeta**2))
    if kind == "zv":
        return np.array([0.0, half]), np.array([1.0, K]) / (1 + K)
    return np.array([0.0, half, 2 * half]), np.array([1.0, 2 * K, K * K]) / (1 + K) ** 2


def input_shaped_plan(profile: TorqueProfile, omega: float, zeta: float = 0.0, kind: str = "zv") -> TorqueProfile:
    """A piecewise-constant profile convolved with a ZV/ZVD shaper.

    Parameters
    ----------
    profile : TorqueProfile
        A ``bangbang``, ``pulse`` or ``steps`` profile.
    omega, zeta, kind
        See :func:`shaper_impulses`.

    Returns
    -------
    TorqueProfile
        ``steps`` profile; its duration grows by the shaper's length.
    """
    if profile.profile == "bangbang":
        edges, levels = [0.0, profile.duration / 2, profile.duration], [profile.amplitude, -profile.amplitude]
    elif profile.profile == "pulse":
        edges, levels = [0.0, profile.duration], [profile.amplitude]
    elif profile.profile == "steps":
        edges, levels = list(profile.times), list(profile.values)
    else:
        raise RequestError(f"profile {profile.profile!r}: expected a piecewise-constant one (bangbang, pulse, steps)")
    times, amps = shaper_impulses(omega, zeta, kind)
    breaks = np.unique(np.concatenate([np.asarray(edges) + ti for ti in times]))
    mid = (breaks[:-1] + breaks[1:]) / 2
    base = TorqueProfile("steps", times=tuple(edges), values=tuple(levels))
    values = sum(a * base(mid - ti) for ti, a in zip(times, amps))
    return TorqueProfile("steps", times=tuple(breaks), values=tuple(values))
