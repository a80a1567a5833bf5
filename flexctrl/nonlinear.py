"""Geometrically nonlinear referee: the same arm at fast, large motion.

The full FE model is the arm linearised about rest.  At fast, large motion
(spin rates that stiffen the arm, deflections that foreshorten it, Coriolis
forces) that linearisation stops being true; the referee runs the same mesh
and input with exact planar kinematics and whole energies, and says how far
the linear model's run of the same input is off.

The pieces, each a module of its own:

- :mod:`flexctrl.nl_model`: the formulation (floating chord frame, exact
  inextensible kinematics, whole kinetic and strain energies), the model
  sampled at its Gauss points, the outputs at any angle, the continuous
  equations and the linearisation about a steady spin;
- :mod:`flexctrl.nl_residual`: one trapezoidal step's momentum residual as a
  compiled CasADi function;
- :mod:`flexctrl.nl_stepper`: the trapezoidal momentum scheme and its Newton
  loop;
- :mod:`flexctrl.linearity`: the verdict comparing a linear and a nonlinear run;
- :mod:`flexctrl.nl_closed_loop`: the arm as the plant of a sampled-data loop.

Damping
-------
The referee's damping is one constant matrix on the frame's coordinates, the
force ``−C q̇`` with ``q̇ = [φ̇, ė]``: the rates of the deflection measured in
the moving frame, never the spin as such.  Rayleigh damping (``[damping]
rayleigh``) is ``α M + β K`` of the arm at rest.  Modal damping (``[damping]
modal_ratio``, or a spec's ``verify_damping`` where the file has none) is
defined on the linear modes; the referee takes the one constant matrix whose
linearisation about rest damps each of them at its ratio,
``C = (M Φ) diag(2 ζ_k ω_k) (M Φ)ᵀ`` on the complete M-orthonormal basis
(:func:`flexctrl.fe.modal_damping_matrix`, rigid mode ω = 0 undamped), so the
small-motion limit is the linear FE model with the same damping (tested: the
departure falls as the square of the torque, and a free mode decays at
``ζ ω``).  Its φ row and column are exactly zero, so a spin is not braked and
the angular momentum about the hub stays ``∫ τ dt``, as undamped.  At large
motion it is a model, as all structural damping is: it damps the elastic
rates relative to the turning frame (internal friction of the deflection,
not air drag), with the modal shapes of the arm at rest, so where spin
stiffens the arm or the deflection foreshortens it the modes it damps at
exactly ``ζ_k`` are the rest modes, not the spinning ones.  Zero ratios are
no damping (the undamped run to the bit).  The matrix is dense in the
elastic block; the compiled residual multiplies by it as straight-line code
(:mod:`flexctrl.nl_residual`), measured in :mod:`flexctrl.nl_stepper`.

Here: an open-loop run under a hub torque (:func:`simulate_nonlinear`, with its
checks: angular momentum, energy balance, the linearity verdict) and the study
of where the linear model stops (:func:`linearity_study`).  Every public name
of the pieces is importable from here too.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

from .errors import RequestError
from .fe import OUTPUTS, FEModel, assemble
from .linearity import LINEARITY_LIMIT, linearity_line, linearity_verdict
from .model import Arm
from .nl_closed_loop import ClosedLoopPlant
from .nl_model import (
    NONLINEAR_OUTPUTS,
    SLOPE_LIMIT,
    SLOPE_REFUSED,
    Kinematics,
    NonlinearModel,
    equations_of_motion,
    nonlinear_model,
    nonlinear_outputs,
    spinning_frequencies,
)
from .nl_stepper import NewtonError, NonlinearStepper
from .simulation import Progress, SimulationResult, initial_conditions, time_grid, zoh_free_mode
from .torque import TorqueProfile, sample_torque

__all__ = [
    "ClosedLoopPlant",
    "LINEARITY_LIMIT",
    "NONLINEAR_OUTPUTS",
    "SLOPE_LIMIT",
    "SLOPE_REFUSED",
    "NewtonError",
    "NonlinearModel",
    "NonlinearResult",
    "NonlinearStepper",
    "equations_of_motion",
    "linearity_line",
    "linearity_study",
    "linearity_verdict",
    "nonlinear_model",
    "nonlinear_outputs",
    "simulate_nonlinear",
    "spinning_frequencies",
]


@dataclass(frozen=True, eq=False)
class NonlinearResult(SimulationResult):
    """A nonlinear run: :class:`flexctrl.SimulationResult` plus its checks.

    ``y`` holds :data:`NONLINEAR_OUTPUTS`; ``u`` the torque held over each step
    (interval means).  ``method`` is ``"nonlinear"`` (``"linear"`` for the
    same scheme on the linear model), ``scheme`` ``"trapezoidal"``.

    Attributes
    ----------
    momentum : ndarray, shape (n_t,)
        Angular momentum about the hub, ``p_φ = ∂T/∂φ̇`` [N m s], as each step's φ row carried it (equal to
        its value recomputed from the states to round-off; the tests do that).
    impulse : ndarray, shape (n_t,)
        ``∫₀ᵗ τ dt`` of the held torque [N m s].
    hub_rate : ndarray, shape (n_t,)
        Shaft rate [rad/s].
    newton_iterations : int
        Total Newton iterations.
    backend : str
        How the residual was evaluated (:attr:`NonlinearStepper.backend`).
    linearity : mapping or None
        :func:`linearity_verdict` against the linear model under the same input and scheme
        (``peak_rate_rad_s``: the largest rotation rate of the arm as a whole, angular momentum
        over the arm's current inertia about the hub; smooth, unlike the shaft rate).
    linear : mapping of str to ndarray or None
        That linear run's outputs.
    """

    momentum: np.ndarray
    impulse: np.ndarray
    hub_rate: np.ndarray
    newton_iterations: int
    backend: str
    linearity: Mapping | None
    linear: Mapping[str, np.ndarray] | None

    def summary(self) -> dict:
        """The linear run's summary keys plus ``tip_x_final``, ``tip_y_final``, ``newton_iterations``,
        ``nonlinear_backend`` and ``linearity``."""
        out = super().summary()
        out["tip_x_final"] = float(self.y["tip_x"][-1])
        out["tip_y_final"] = float(self.y["tip_y"][-1])
        out["newton_iterations"] = self.newton_iterations
        out["nonlinear_backend"] = self.backend
        if self.linearity is not None:
            out["linearity"] = dict(self.linearity)
        return out


def _energies(model: NonlinearModel, q: np.ndarray, qd: np.ndarray, u_held, shaft, linear: bool):
    fe = model.fe
    if linear:
        kinetic = 0.5 * np.sum(qd * (fe.M @ qd), axis=0)
        strain = 0.5 * np.sum(q * (fe.K @ q), axis=0)
    else:
        kinetic, strain = np.empty(q.shape[1]), np.empty(q.shape[1])
        for k in range(q.shape[1]):
            kin = Kinematics(model, q[1:, k], qd[1:, k])
            p_e, _ = kin.finish(qd[0, k])
            kinetic[k] = 0.5 * ((kin.inertia * qd[0, k] + kin.offset) * qd[0, k] + p_e @ qd[1:, k])
            strain[k] = kin.strain_energy()
    work = np.concatenate([[0.0], np.cumsum(u_held[:-1] * np.diff(shaft))])
    return {"kinetic": kinetic, "strain": strain, "work": work,
            "dissipated": work - (kinetic + strain) + (kinetic[0] + strain[0])}


def simulate_nonlinear(
    model: NonlinearModel | FEModel | Arm,
    torque: TorqueProfile | Callable[[float], float] | np.ndarray,
    t_end: float,
    dt: float,
    *,
    q0: np.ndarray | None = None,
    qd0: np.ndarray | None = None,
    linear: bool = False,
    linearity: bool = True,
    outputs: Sequence[str] = NONLINEAR_OUTPUTS,
    states: bool = False,
    energy: bool = False,
    progress: bool = False,
    rtol: float = 1e-8,
    backend: str = "auto",
) -> NonlinearResult:
    """Simulate the geometrically nonlinear arm under a hub torque.

    Parameters
    ----------
    model : NonlinearModel, FEModel or Arm
    torque : TorqueProfile, callable or array_like, shape (n_t,)
        Hub torque [N m], held over each step at its interval mean (a callable
        at the interval midpoint; an array: the held values, the last unused).
    t_end, dt : float
        Final time and largest step [s] (uniform grid as :func:`flexctrl.simulate`).
    q0, qd0 : array_like, shape (n_dof,), optional
        Initial coordinates and rates (default rest), in the coordinates of ``model``'s frame (a
        tangent-frame file's are mapped to the referee's chord frame by the FE models' exact linear
        relation, i.e. as small deflections; a :class:`NonlinearModel` takes chord coordinates).
    linear : bool
        Run the linear FE model with the same scheme instead.
    linearity : bool
        Also run the linear model under the same input and scheme and give the verdict.
    outputs : sequence of str
        Names from :data:`NONLINEAR_OUTPUTS`.
    states : bool
        Also return ``q, qd`` (``qdd`` is None).
    energy : bool
        Also return kinetic and strain energy, the torque's work and the balance ``dissipated``.
    progress : bool
        Progress to stderr.
    rtol : float
        Newton's relative tolerance (:class:`NonlinearStepper`).
    backend : {"auto", "compiled", "vm"}
        How each Newton iterate's residual is evaluated (:class:`NonlinearStepper`).

    Returns
    -------
    NonlinearResult

    Raises
    ------
    NewtonError
        The implicit step did not converge (names the time; use a smaller dt).
    ValueError
        Bad times, torque, outputs or initial conditions.
    """
    nl = model if isinstance(model, NonlinearModel) else nonlinear_model(model)
    q0, qd0 = _chord_initial_conditions(model, nl, q0, qd0)
    outputs = list(outputs)
    unknown = [n for n in outputs if n not in NONLINEAR_OUTPUTS]
    if unknown:
        raise RequestError(f"output {unknown[0]!r}: expected one of {', '.join(NONLINEAR_OUTPUTS)}")
    t = time_grid(t_end, dt)
    h = float(t[1] - t[0])
    u = sample_torque(torque, t, rule="interval")
    start = time.perf_counter()
    stepper = NonlinearStepper(nl, h, linear=linear, q0=q0, qd0=qd0, rtol=rtol, backend=backend,
                               note=(lambda line: print(f"nonlinear: {line}", file=sys.stderr, flush=True))
                               if progress else None)
    stepper_q0, stepper_qd0 = stepper.q.copy(), stepper.qd.copy()
    run = _step_through(stepper, u, progress)
    wall = time.perf_counter() - start
    fe = nl.fe
    checks = _linear_checks(nl, run, t) if linear else _nonlinear_checks(nl, run)
    y_all = checks.y
    impulse = np.concatenate([[0.0], np.cumsum(h * fe.B[0] * u[:-1])]) + checks.momentum[0]
    verdict = linear_y = None
    if linearity and not linear:
        lin = simulate_nonlinear(nl, u, t[-1], h, q0=q0, qd0=qd0, linear=True, linearity=False)
        linear_y = MappingProxyType(dict(lin.y))
        verdict = MappingProxyType(linearity_verdict(y_all, lin.y, float(np.max(np.abs(run.p / checks.inertia))),
                                                     checks.slope))
    energies = None
    if energy:
        energies = MappingProxyType(_energies(nl, np.vstack([run.phi, run.e]), np.vstack([run.omega, run.ed]), u,
                                              y_all["hub_angle"], linear))
    return NonlinearResult(
        t=t,
        u=u,
        y=MappingProxyType({n: y_all[n] for n in outputs}),
        rigid_angle=zoh_free_mode(u / fe.hub_axis_inertia, h, float(fe.outputs["hub_angle"] @ stepper_q0),
                                   float(fe.outputs["hub_angle"] @ stepper_qd0))[0],
        q=np.vstack([run.phi, run.e]) if states else None,
        qd=np.vstack([run.omega, run.ed]) if states else None,
        qdd=None,
        energy=energies,
        dt=h,
        method="linear" if linear else "nonlinear",
        scheme="trapezoidal",
        wall_time_s=wall,
        momentum=checks.momentum,
        impulse=impulse,
        hub_rate=checks.hub_rate,
        newton_iterations=stepper.iterations,
        backend=stepper.backend,
        linearity=verdict,
        linear=linear_y,
    )


@dataclass(frozen=True, eq=False)
class _Histories:
    """A run's states with the start, time last: ``phi, omega, p`` (n_t,), ``e, ed`` (n_e, n_t) and the
    stepper's recorded ``slope2, inertia, tip_shortening`` (n_t,) (NaN for the linear model)."""

    phi: np.ndarray
    omega: np.ndarray
    p: np.ndarray
    e: np.ndarray
    ed: np.ndarray
    slope2: np.ndarray
    inertia: np.ndarray
    tip_shortening: np.ndarray


def _step_through(stepper: NonlinearStepper, u: np.ndarray, progress: bool) -> _Histories:
    """Every held torque of ``u`` but the last, in ten chunks (progress between them)."""
    tick = Progress(progress, u.size - 1, "nonlinear" if not stepper.linear else "linear")
    chunk = max(1, (u.size - 1) // 10)
    # copies: the stepper updates its state in place
    pieces = [(stepper.q[:1].copy(), stepper.qd[:1].copy(), stepper.q[None, 1:].copy(), stepper.qd[None, 1:].copy(),
               stepper.p[:1].copy(), stepper.recorded[None].copy())]
    for s in range(0, u.size - 1, chunk):
        pieces.append(stepper.run(u[s:min(s + chunk, u.size - 1)]))
        tick(min(s + chunk, u.size - 1))
    slope2, inertia, tip_shortening = np.concatenate([p[5] for p in pieces]).T
    return _Histories(phi=np.concatenate([p[0] for p in pieces]), omega=np.concatenate([p[1] for p in pieces]),
                      p=np.concatenate([p[4] for p in pieces]), e=np.concatenate([p[2] for p in pieces]).T,
                      ed=np.concatenate([p[3] for p in pieces]).T, slope2=slope2, inertia=inertia,
                      tip_shortening=tip_shortening)


@dataclass(frozen=True, eq=False)
class _Checks:
    """What a run reports beside its states: outputs ``y``, the largest elastic slope [rad], the angular
    momentum and shaft rate histories, and the inertia about the hub (for the rotation rate)."""

    y: dict
    slope: float
    momentum: np.ndarray
    hub_rate: np.ndarray
    inertia: np.ndarray


def _linear_checks(nl: NonlinearModel, run: _Histories, t: np.ndarray) -> _Checks:
    """The linear model's outputs and momentum; a run whose slopes left every model's range is refused."""
    fe = nl.fe
    phi, e = run.phi, run.e
    q = np.vstack([phi, e])
    y_all = dict(zip(OUTPUTS, fe.output_matrix() @ q))
    c, s_ = np.cos(phi), np.sin(phi)
    y_all |= {"tip_x": fe.arm.length * c, "tip_y": fe.arm.length * s_}  # chord frame: v(L) = 0
    slope = float(np.max(np.abs(e[nl.slopes]))) if nl.slopes.size else 0.0
    if slope > SLOPE_REFUSED:  # the linear model has no range, but a diverged run is reported as one
        k = int(np.argmax(np.max(np.abs(e[nl.slopes]), axis=0) > SLOPE_REFUSED))
        h = float(t[1] - t[0])
        raise NewtonError(f"linear run left the range of small slopes at t = {t[k]:.6g} s: elastic slope "
                          f"{slope:.3g} (expected below {SLOPE_REFUSED:g}): the motion is too violent or "
                          f"diverged; use a smaller --dt (now {h:g} s) or less torque")
    momentum = np.asarray(fe.M[[0]] @ np.vstack([run.omega, run.ed])).ravel()
    return _Checks(y=y_all, slope=slope, momentum=momentum, hub_rate=run.omega + run.ed[nl.root],
                   inertia=np.full(phi.size, fe.M[0, 0]))


def _nonlinear_checks(nl: NonlinearModel, run: _Histories) -> _Checks:
    """The exact outputs, the largest elastic rotation ``asin |v'|`` and the shaft rate ``d/dt (φ + asin v'(0))``."""
    e = run.e
    return _Checks(
        y=nonlinear_outputs(nl, run.phi, e, run.tip_shortening),
        slope=float(np.arcsin(np.sqrt(run.slope2.max()))),  # at every point, from each step's residual
        momentum=run.p,  # the φ row's p_φ (tests recompute it from q, q̇ with Kinematics)
        hub_rate=run.omega + run.ed[nl.root] / np.sqrt(1 - e[nl.root] ** 2),
        inertia=run.inertia,
    )


def _chord_initial_conditions(model, nl: NonlinearModel, q0, qd0):
    """``q0, qd0`` given in ``model``'s own frame, in the referee's chord coordinates."""
    if q0 is None and qd0 is None or isinstance(model, NonlinearModel):
        return q0, qd0
    own = model if isinstance(model, FEModel) else None
    if (own.frame if own is not None else model.frame) == "chord":
        return q0, qd0
    own = own if own is not None else assemble(model)
    q0, qd0 = initial_conditions(own.n_dof, q0, qd0)
    R = np.linalg.lstsq(nl.fe.T.toarray(), own.T.toarray(), rcond=None)[0]  # q_chord = R q_own (same W)
    return R @ q0, R @ qd0


def linearity_study(model: NonlinearModel | FEModel | Arm, torques: Sequence[float], *, duration: float = 1.0,
                    t_end: float = 2.0, dt: float = 2e-4) -> dict:
    """Where the linear model stops being true: spin-ups of growing torque, linear against nonlinear.

    Parameters
    ----------
    model : NonlinearModel, FEModel or Arm
    torques : sequence of float
        Torques [N m], each held for ``duration`` from rest, ascending.
    duration, t_end, dt : float
        Torque duration, run length and step [s].

    Returns
    -------
    dict
        ``torque_nm`` and, per torque, the :func:`linearity_verdict` entries as lists
        (``tip_deflection_rel``, ``hub_angle_rel``, ``peak_rate_rad_s``, ``valid``,
        ``elastic_slope_max_rad``), plus ``limit`` and ``first_invalid_torque_nm`` /
        ``first_invalid_rate_rad_s`` (``None`` if every run stayed valid), ``wall_time_s``.
    """
    nl = model if isinstance(model, NonlinearModel) else nonlinear_model(model)
    start = time.perf_counter()
    verdicts = [simulate_nonlinear(nl, TorqueProfile("pulse", amplitude=float(tau), duration=duration), t_end, dt,
                                   outputs=["hub_angle"]).linearity for tau in torques]
    out = {"torque_nm": [float(tau) for tau in torques], "limit": LINEARITY_LIMIT}
    for key in ("tip_deflection_rel", "hub_angle_rel", "peak_rate_rad_s", "valid", "elastic_slope_max_rad"):
        out[key] = [v[key] for v in verdicts]
    invalid = [k for k, v in enumerate(verdicts) if not v["valid"]]
    out["first_invalid_torque_nm"] = out["torque_nm"][invalid[0]] if invalid else None
    out["first_invalid_rate_rad_s"] = out["peak_rate_rad_s"][invalid[0]] if invalid else None
    out["wall_time_s"] = time.perf_counter() - start
    return out
