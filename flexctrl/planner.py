"""Rest-to-rest trajectory planning with CasADi (Opti + IPOPT) on the modal plant.

The plan moves the hub to a target angle and leaves every kept mode at rest.
The transcription is multiple shooting with each mode's *exact* flow under a
torque held over each interval (zero-order hold), written symbolically in the
interval length ``h`` — so the minimum-time problem (free ``h = T / N``) is as
exact as the fixed-time one, and the torque sequence a user gets ends at rest
when simulated, not only in the optimiser's own discretisation.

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

from ._validate import expect_type
from .fe import FEModel
from .modal import ModalResult, modal_analysis
from .newmark import zoh_flow
from .plant import _output_row
from .torque import TorqueProfile

__all__ = ["Plan", "bangbang_plan", "input_shaped_plan", "plan_move", "shaper_impulses"]


@dataclass(frozen=True, eq=False)
class Plan:
    """A planned torque sequence and its predicted motion.

    Attributes
    ----------
    t : ndarray, shape (N + 1,)
        Interval boundaries [s]; the torque is held on each interval.
    torque : ndarray, shape (N,)
        Torque on each interval [N m].
    states : ndarray, shape (2 (n_modes + 1), N + 1)
        Planned modal states of the nominal plant, ``[rigid_angle, eta_k…,
        rigid_rate, eta_k_rate…]`` (the :func:`flexctrl.plant` ordering).
    outputs : mapping of str to ndarray, shape (N + 1,)
        Planned ``hub_angle``, ``tip_position``, ``tip_deflection``.
    status : str
        ``"optimal"``, ``"infeasible"`` or IPOPT's own word.
    solver_status : str
        IPOPT's return status, verbatim.
    iterations : int
    solve_time_s : float
        Wall time of the IPOPT solve [s].
    final_time_s : float
    objective : float
    message : str
        Why a plan is infeasible, in words.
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
            "intervals": int(self.torque.size),
        }

    def table(self) -> dict[str, np.ndarray]:
        """Columns of ``plan.csv``: node times, the torque held from each node (0 after), outputs."""
        return {"t": self.t, "torque": np.append(self.torque, 0.0), **self.outputs}

    def profile(self) -> TorqueProfile:
        """The torque as a held-steps :class:`flexctrl.TorqueProfile` for simulation."""
        return TorqueProfile("steps", times=tuple(self.t), values=tuple(self.torque))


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
            raise ValueError("plan: overdamped flexible modes are not supported")
        Phi = modes.shapes[:, :k].copy()
        Phi[:, 0] *= math.sqrt(fe.hub_axis_inertia)
        self.b = Phi.T @ fe.B
        self.b[0] /= fe.hub_axis_inertia
        self.rows = {name: _output_row(fe, name)[0] @ Phi for name in ("hub_angle", "tip_position", "tip_deflection", "root_moment")}


def _status_word(ipopt_status: str) -> str:
    if ipopt_status in ("Solve_Succeeded", "Solved_To_Acceptable_Level"):
        return "optimal"
    if ipopt_status in ("Infeasible_Problem_Detected", "Restoration_Failed", "Local_Infeasibility"):
        return "infeasible"
    return ipopt_status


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
        ``"energy"``, ``"vibration"``, ``"time"``, or weights of each.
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

    Returns
    -------
    Plan
        Its ``status`` says whether to trust it.

    Raises
    ------
    ValueError
        Bad bounds, times or objective.
    """
    expect_type("plan_move(fe)", fe, FEModel)
    if not np.isfinite(angle):
        raise ValueError(f"angle = {angle!r}: expected a finite target angle [rad]")
    if not np.isfinite(torque_max) or torque_max <= 0:
        raise ValueError(f"torque_max = {torque_max!r}: expected a torque bound > 0 [N m]")
    for name, v in (("torque_rate_max", torque_rate_max), ("tip_deflection_max", tip_deflection_max),
                    ("root_moment_max", root_moment_max)):
        if v is not None and (not np.isfinite(v) or v <= 0):
            raise ValueError(f"{name} = {v!r}: expected a bound > 0")
    if final_time is not None and (not np.isfinite(final_time) or final_time <= 0):
        raise ValueError(f"final_time = {final_time!r}: expected a duration > 0 [s]")
    if isinstance(intervals, bool) or not isinstance(intervals, (int, np.integer)) or intervals < 2:
        raise ValueError(f"intervals = {intervals!r}: expected an integer >= 2")
    if isinstance(n_modes, bool) or not isinstance(n_modes, (int, np.integer)) or not 0 <= n_modes <= fe.n_dof - 1:
        raise ValueError(f"n_modes = {n_modes!r}: expected an integer from 0 to {fe.n_dof - 1}")
    weights = {objective: 1.0} if isinstance(objective, str) else dict(objective)
    for key, w in weights.items():
        if key not in ("energy", "vibration", "time"):
            raise ValueError(f"objective {key!r}: expected 'energy', 'vibration' or 'time'")
        if not np.isfinite(w) or w < 0:
            raise ValueError(f"objective weight {key} = {w!r}: expected >= 0")
    if final_time is None and weights.get("time", 0) == 0:
        raise ValueError("final_time = None (free) needs a 'time' term in the objective")
    if final_time is not None and weights.get("time", 0):
        weights.pop("time")

    N = int(intervals)
    nominal = _Variant(fe, n_modes, modes)
    all_variants = [nominal] + [_Variant(v, n_modes, None) for v in variants]
    rigid_T = 2 * math.sqrt(abs(angle) * fe.hub_axis_inertia / torque_max)

    opti = ca.Opti()
    U = opti.variable(1, N)
    if final_time is None:
        T = opti.variable()
        opti.subject_to(T >= rigid_T * 0.999)  # no move beats the rigid bang-bang time
        opti.set_initial(T, 1.3 * rigid_T)
    else:
        T = final_time
    h = T / N
    u_scale = torque_max
    opti.subject_to(opti.bounded(-1, U / u_scale, 1))
    if torque_rate_max is not None:
        du = ca.horzcat(U[0], U[1:] - U[:-1], -U[-1])
        opti.subject_to(opti.bounded(-torque_rate_max * h, du, torque_rate_max * h))

    cost = 0
    X_nominal = None
    for j, var in enumerate(all_variants):
        n = var.omega.size
        E11, E12, E21, E22, G1, G2 = _zoh_blocks(var.omega, var.c, h, ca)
        E11, E12, E21, E22, G1, G2 = (ca.vertcat(*e) for e in (E11, E12, E21, E22, G1, G2))
        # states scaled so every mode's amplitude is O(1): d ~ b u / omega^2, v ~ b u / omega
        scale_d = np.where(var.omega > 0, np.abs(var.b) * u_scale / np.maximum(var.omega, 1e-12) ** 2, abs(angle) + 1e-3)
        scale_d = np.maximum(scale_d, 1e-12)
        scale_v = np.where(var.omega > 0, scale_d * var.omega, abs(angle) / max(rigid_T, 1e-9) + 1e-6)
        Dn = opti.variable(n, N + 1)
        Vn = opti.variable(n, N + 1)
        D = ca.diag(scale_d) @ Dn
        V = ca.diag(scale_v) @ Vn
        Bd = ca.repmat(U, n, 1)
        opti.subject_to(D[:, 1:] == ca.repmat(E11, 1, N) * D[:, :-1] + ca.repmat(E12, 1, N) * V[:, :-1]
                        + ca.repmat(G1 * var.b, 1, N) * Bd)
        opti.subject_to(V[:, 1:] == ca.repmat(E21, 1, N) * D[:, :-1] + ca.repmat(E22, 1, N) * V[:, :-1]
                        + ca.repmat(G2 * var.b, 1, N) * Bd)
        opti.subject_to(Dn[:, 0] == 0)
        opti.subject_to(Vn[:, 0] == 0)
        if j == 0:
            X_nominal = (D, V)
            opti.subject_to(D[0, N] == angle)
            opti.subject_to(Vn[0, N] == 0)
            if weights.get("vibration", 0) == 0:
                opti.subject_to(Dn[1:, N] == 0)
                opti.subject_to(Vn[1:, N] == 0)
            guess = np.clip(np.linspace(0, 1, N + 1), 0, 1)
            opti.set_initial(Dn[0, :], angle * (3 * guess**2 - 2 * guess**3) / scale_d[0])
            bounds = [(name, b) for name, b in (("tip_deflection", tip_deflection_max),
                                                 ("root_moment", root_moment_max)) if b is not None]
            if bounds:
                # at the nodes and at quarter points inside each interval (exact flows of a part
                # interval): a bound checked at the nodes alone is broken between them
                inner = []
                for frac in (0.25, 0.5, 0.75):
                    e11, e12, _, _, g1, _ = (ca.vertcat(*e) for e in _zoh_blocks(var.omega, var.c, frac * h, ca))
                    inner.append(ca.repmat(e11, 1, N) * D[:, :-1] + ca.repmat(e12, 1, N) * V[:, :-1]
                                 + ca.repmat(g1 * var.b, 1, N) * Bd)
                for name, bound in bounds:
                    row = ca.DM(var.rows[name]).T
                    for X in (D, *inner):
                        opti.subject_to(opti.bounded(-bound, ca.mtimes(row, X), bound))
        if weights.get("vibration", 0):
            flex_energy = ca.sumsqr(Vn[1:, N] * scale_v[1:] / np.max(scale_v[1:], initial=1.0)) + ca.sumsqr(
                (D[1:, N] * var.omega[1:]) / np.max(scale_v[1:], initial=1.0))
            cost += weights["vibration"] * flex_energy
    if weights.get("energy", 0):
        cost += weights["energy"] * ca.sumsqr(U / u_scale) * h
    if weights.get("time", 0):
        cost += weights["time"] * T
    opti.minimize(cost)
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes", "max_iter": max_iter, "tol": 1e-10})

    start = time.perf_counter()
    try:
        sol = opti.solve_limited()
    except RuntimeError:  # IPOPT gave up (e.g. infeasible): keep its status, never its numbers as a plan
        sol = opti.debug
    solve_time = time.perf_counter() - start
    stats = opti.stats()
    ipopt_status = str(stats.get("return_status", "unknown"))
    status = _status_word(ipopt_status)
    value = sol.value
    u = np.atleast_1d(np.asarray(value(U), dtype=float)).ravel()
    T_val = float(value(T)) if final_time is None else float(final_time)
    D_val = np.atleast_2d(np.asarray(value(X_nominal[0]), dtype=float))
    V_val = np.atleast_2d(np.asarray(value(X_nominal[1]), dtype=float))
    message = ""
    if status == "optimal":
        violation = float(stats.get("iterations", {}).get("inf_pr", [0.0])[-1]) if isinstance(stats.get("iterations"), dict) else 0.0
        if np.abs(u).max() > torque_max * (1 + 1e-6) or abs(D_val[0, -1] - angle) > 1e-6 * max(abs(angle), 1e-3) \
                or violation > 1e-6:
            status, message = "infeasible", "IPOPT converged to a point that violates the constraints"
    if status != "optimal" and final_time is not None and rigid_T > final_time:
        message = (f"a {abs(angle):g} rad move in {final_time:g} s needs at least "
                   f"{4 * abs(angle) * fe.hub_axis_inertia / final_time**2:.3g} N m even for a rigid arm "
                   f"(torque_max = {torque_max:g} N m)")
    if status == "optimal":  # IPOPT relaxes bounds by ~1e-8: hand back a torque that honours them exactly
        u = np.clip(u, -torque_max, torque_max)
    t = np.linspace(0.0, T_val, N + 1)
    states = np.vstack([D_val, V_val])
    outputs = {name: nominal.rows[name] @ D_val for name in ("hub_angle", "tip_position", "tip_deflection")}
    return Plan(
        t=t,
        torque=u,
        states=states,
        outputs=outputs,
        status=status,
        solver_status=ipopt_status,
        iterations=int(stats.get("iter_count", -1)),
        solve_time_s=solve_time,
        final_time_s=T_val,
        objective=float(value(cost)) if not isinstance(cost, (int, float)) else float(cost),
        message=message,
    )


def bangbang_plan(fe: FEModel, angle: float, *, torque_max: float | None = None,
                  final_time: float | None = None) -> TorqueProfile:
    """Rigid-model bang-bang: ``±τ`` for half the time each, ``T = 2 √(θ I_O / τ)``.

    Give either ``torque_max`` (minimum time) or ``final_time`` (the torque
    that makes it, ``τ = 4 θ I_O / T²``).

    Returns
    -------
    TorqueProfile
    """
    I_O = fe.hub_axis_inertia
    if (torque_max is None) == (final_time is None):
        raise ValueError("bangbang_plan: expected exactly one of torque_max and final_time")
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
        raise ValueError(f"kind = {kind!r}: expected 'zv' or 'zvd'")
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
        raise ValueError(f"profile {profile.profile!r}: expected a piecewise-constant one (bangbang, pulse, steps)")
    times, amps = shaper_impulses(omega, zeta, kind)
    breaks = np.unique(np.concatenate([np.asarray(edges) + ti for ti in times]))
    mid = (breaks[:-1] + breaks[1:]) / 2
    base = TorqueProfile("steps", times=tuple(edges), values=tuple(levels))
    values = sum(a * base(mid - ti) for ti, a in zip(times, amps))
    return TorqueProfile("steps", times=tuple(breaks), values=tuple(values))
