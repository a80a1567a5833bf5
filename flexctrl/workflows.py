"""Workflows: design → verify on the full model → compare, and plan → replay, as a user runs them.

Each workflow strings the engines together the one way the command line, the
report and a script all need: :func:`compare_move` designs a controller from
a ``[control.NAME]`` spec on the reduced plant, runs the move in closed loop
on the *full* FE model (or the nonlinear arm), gives the full-order verdict
and damping margin, and compares with the rigid bang-bang;
:func:`verify_move` is its verification half for a controller checked on a
model it was not made for; :func:`plan_and_replay` plans a rest-to-rest move
and replays it with the practitioner's baselines (:func:`replay_runs`,
:func:`replay_moves`); :func:`residual_limited_times` finds the shortest
nonlinear and linear plans the referee leaves within one residual limit.
:func:`default_spec` and :func:`verification_model` are the two choices
every caller makes the same way: which spec a design starts from, and which
mesh it is verified on.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType

import control
import numpy as np

from ._validate import expect_type, positive_number
from .closed_loop import ClosedLoopResult, simulate_closed_loop
from .control_law import back_calculation
from .design import Design, check_one_value_per_unit, design_controller, lqr, lqr_weights, state_feedback
from .errors import RequestError
from .fe import OUTPUTS, FEModel, assemble
from .limits import check_move_time, check_steps, rigid_move_time
from .metrics import RESIDUAL_KEYS, ReplayMetrics, bounded, json_number, move_metrics, residual_after
from .modal import ModalResult, modal_analysis
from .model import Arm, ControlSpec
from .mpc import mpc_design
from .nl_model import nonlinear_model
from .nonlinear import linearity_verdict, simulate_nonlinear
from .plant import plant
from .planner import Plan, bangbang_plan, input_shaped_plan, plan_move, rate_limited_move_time
from .simulation import SimulationResult, simulate
from .stability import ROBUST_DAMPING, Verdict, closed_loop_verdict, damping_margin
from .torque import TorqueProfile

__all__ = [
    "MoveComparison",
    "PlanRun",
    "ResidualLimitedTimes",
    "ExportRun",
    "compare_move",
    "export_design",
    "default_spec",
    "design_model",
    "payload_error",
    "plan_and_replay",
    "plan_nonlinear_and_replay",
    "replay_moves",
    "replay_runs",
    "scheduled_designs",
    "residual_limited_times",
    "verification_model",
    "anti_windup_vector",
    "verify_move",
]


def anti_windup_vector(design: Design) -> np.ndarray | None:
    """The back-calculation vector the spec asks for (``anti_windup``, a tracking rate [1/s]), on integral action.

    Parameters
    ----------
    design : Design

    Returns
    -------
    ndarray, shape (n_xc,), or None
        :func:`flexctrl.control_law.back_calculation` of the design's controller; ``None`` when the spec asks for
        no anti-windup or the design has no integral action.
    """
    rate = design.spec.anti_windup
    if rate is None or not design.regulator.integral:
        return None
    return back_calculation(design.controller, rate, integral_gain=-design.regulator.K[0, -1])


def default_spec(arm: Arm, design: str) -> ControlSpec:
    """The spec a design starts from: the model file's first ``[control.NAME]`` of that design, else the defaults.

    Parameters
    ----------
    arm : Arm
    design : {"lqr", "lqg"}

    Returns
    -------
    ControlSpec
    """
    expect_type("default_spec(arm)", arm, Arm)
    return arm.control(design)


@dataclass(frozen=True, eq=False)
class MoveComparison:
    """Open-loop bang-bang against a closed-loop move to the same target.

    Attributes
    ----------
    design : Design
    closed_loop : ClosedLoopResult
    open_loop : SimulationResult
        Rigid-model bang-bang with ``±torque_max``, on the full FE model.
    bangbang_time : float
        Its duration ``2 √(θ I_O / τ_max)`` [s].
    metrics : dict
        ``{"open_loop": MoveMetrics, "closed_loop": MoveMetrics}`` (:func:`flexctrl.move_metrics`),
        residual vibration over the last quarter of the run.
    estimates : mapping of str to ndarray, shape (n_t,)
        The LQG observer's ``hub_angle`` and ``tip_position`` estimates, held
        between samples (empty for state feedback).
    verdict : flexctrl.Verdict
        Three-way verdict of the full-order loop (:func:`flexctrl.closed_loop_verdict`).
    damping_margin : float
        ζ*, the uniform modal damping that makes the full-order loop stable
        (:func:`flexctrl.damping_margin`; 0 if it is not unstable, ``inf`` if no damping does).
    elements : int
        Elements of the full FE model the design was verified on.
    verify_damping : float or None
        The modal damping ratio of the arm the runs and the verdict were judged on, where the spec declared
        one (``ControlSpec.verify_damping``) and the model file has none; ``damping_margin`` is then still
        the model file's (undamped) arm's.
    linearity : mapping or None
        With ``compare_move(..., nonlinear=True)`` (the runs are then on the nonlinear arm):
        ``{"closed_loop": ..., "open_loop": ...}`` verdicts of :func:`flexctrl.linearity_verdict`
        against the same controller / torque on the linear model.
    """

    design: Design
    closed_loop: ClosedLoopResult
    open_loop: SimulationResult
    bangbang_time: float
    metrics: dict
    estimates: Mapping[str, np.ndarray]
    verdict: Verdict
    damping_margin: float
    elements: int
    linearity: Mapping | None = None
    verify_damping: float | None = None

    @property
    def full_order_poles(self) -> np.ndarray:
        """Closed-loop poles of the full FE model with the controller (z-plane)."""
        return self.verdict.poles

    @property
    def closed_loop_stable(self) -> bool:
        """The full-order verdict is ``"stable"`` (not marginal, not unstable)."""
        return self.verdict.stable

    @property
    def stability(self) -> str:
        """``"stable"``, ``"marginal"`` or ``"unstable"`` (full-order loop)."""
        return self.verdict.stability

    @property
    def unstable_modes(self) -> tuple[dict, ...]:
        """The worst full-order eigenvalues outside the circle, ``{"omega_rad_s", "abs_z"}``."""
        return self.verdict.unstable_modes

    @property
    def spillover_robust(self) -> bool:
        """ζ* at most :data:`flexctrl.stability.ROBUST_DAMPING` (1e-4)."""
        return self.damping_margin <= ROBUST_DAMPING

    def summary(self, margins=None) -> dict:
        """JSON-ready results (``inf`` as ``None``): the ``flexctrl control --json`` keys.

        Parameters
        ----------
        margins : flexctrl.LoopAnalysis, optional
            Adds ``gain_margin``, ``phase_margin_deg``, ``peak_sensitivity``.
        """
        spec = self.design.spec
        ol, cl = self.metrics["open_loop"], self.metrics["closed_loop"]
        out = {
            **{run: {k: json_number(v) for k, v in m.items()} for run, m in self.metrics.items()},
            "closed_loop_stable": self.closed_loop_stable,
            **self.verdict.summary(),
            "damping_margin": json_number(self.damping_margin),
            "verify_damping": self.verify_damping,
            "spillover_robust": self.spillover_robust,
            "elements": self.elements,
            "design": spec.design,
            "n_modes": self.design.plant.nstates // 2 - 1,
            "sensors": list(self.design.sensors) if spec.design in ("lqg", "mpc") else [],
            "sample_time_s": spec.sample_time,
            "target_rad": spec.target,
            "bangbang_time_s": self.bangbang_time,
            # no open-loop vibration (a stay-put move): nothing to reduce, no ratio
            "vibration_reduction": (ol["residual_tip_rms_m"] / max(cl["residual_tip_rms_m"], 1e-300)
                                    if ol["residual_tip_rms_m"] > 0 else None),
            "wall_time_s": self.closed_loop.wall_time_s,
        }
        if margins is not None:
            out |= {"gain_margin": json_number(margins.gain_margin),
                    "phase_margin_deg": json_number(margins.phase_margin),
                    "peak_sensitivity": margins.peak_sensitivity}
        if spec.design == "mpc":
            mpc = self.design.controller
            out["mpc"] = {"solve_time_ms": mpc.solve_time_summary(), "qp_solver": mpc.qp_solver,
                          "horizon": mpc.horizon, "fallback_samples": mpc.fallback_samples}
        if self.linearity is not None:
            out["linearity"] = dict(self.linearity["closed_loop"])
            out["open_loop_linearity"] = dict(self.linearity["open_loop"])
        return out


def _residual_window(spec: ControlSpec) -> float:
    """Residual vibration is measured over the last quarter of the run."""
    return 0.75 * spec.t_end


def verify_move(fe: FEModel, controller: control.StateSpace, spec: ControlSpec, modes: ModalResult | None = None,
                progress: bool = False, nonlinear: bool = False,
                anti_windup: np.ndarray | None = None) -> tuple[ClosedLoopResult, dict[str, float]]:
    """Run the move of ``spec`` with a given controller on the full model ``fe``, and measure it.

    The controller need not have been designed on ``fe``: this is the
    verification half of :func:`compare_move`, for a design checked against
    models it was not made for.

    Parameters
    ----------
    fe : FEModel
        The model the move is run on.
    controller : control.StateSpace
        Discrete controller (see :func:`simulate_closed_loop`).
    spec : ControlSpec
        Target, run length, integration step, torque limit, simulated sensor
        noise, delay and seed.
    modes : ModalResult, optional
        Complete modal basis of ``fe`` to reuse.
    progress : bool
    nonlinear : bool
        Run it on the geometrically nonlinear arm.
    anti_windup : ndarray, shape (n_xc,), optional
        Back-calculation vector of the controller (:func:`flexctrl.simulate_closed_loop`).

    Returns
    -------
    closed_loop : ClosedLoopResult
    metrics : dict
        :func:`move_metrics`, residual vibration over the last quarter of the run.
    """
    noise = np.asarray(spec.noise_std, dtype=float)
    measured = [n for n in controller.input_labels if n != "target"]
    if spec.design != "lqr":  # an LQR reads modal states, whose noise is a modelling device, not a sensor's
        check_one_value_per_unit(spec, measured, "noise_std", spec.noise_std, "standard deviation per sensor [unit]")
    if noise.size not in (1, len(measured)):
        raise RequestError(f"[control.{spec.name}] noise_std has {noise.size} values for {len(measured)} sensors "
                         f"({', '.join(measured)}): expected one, or one per sensor")
    closed = simulate_closed_loop(fe, controller, spec.t_end, spec.dt, target=spec.target,
                                  torque_max=spec.torque_max, sensor_noise=noise, delay=spec.delay, seed=spec.seed,
                                  modes=modes, progress=progress, nonlinear=nonlinear, anti_windup=anti_windup)
    return closed, move_metrics(closed.t, closed.y, closed.u, spec.target, fe.arm.length, _residual_window(spec))


def verification_model(arm: Arm, spec: ControlSpec) -> FEModel:
    """The full FE model a design is verified on: ``spec.verify_elements`` elements, else the arm's mesh.

    Parameters
    ----------
    arm : Arm
    spec : ControlSpec

    Returns
    -------
    FEModel
    """
    return assemble(spec.verification_arm(arm))


def compare_move(fe: FEModel, spec: ControlSpec, modes: ModalResult | None = None,
                 progress: bool = False, nonlinear: bool = False, zeta_rtol: float = 0.01) -> MoveComparison:
    """Design, verify on the full model, and compare with the open-loop move.

    Parameters
    ----------
    fe : FEModel
        The full model; replaced by the same arm on ``spec.verify_elements``
        elements when the spec names another verification mesh.
    spec : ControlSpec
    modes : ModalResult, optional
        Complete modal basis of ``fe`` to reuse.
    progress : bool
    nonlinear : bool
        Run the closed loop and the open-loop move on the geometrically nonlinear arm, and judge
        the linear model against it (``MoveComparison.linearity``).
    zeta_rtol : float
        Relative precision of the damping margin ζ*.

    Returns
    -------
    MoveComparison
    """
    expect_type("compare_move(fe)", fe, FEModel)
    expect_type("compare_move(spec)", spec, ControlSpec)
    check_steps(spec.t_end, spec.dt, rows=2 * len(OUTPUTS) + 8)
    T = check_move_time(spec.target, spec.torque_max, fe.hub_axis_inertia, spec.t_end)
    if spec.verify_elements is not None and spec.verify_elements != fe.n_elements:
        fe, modes = verification_model(fe.arm, spec), None
    if modes is None or not modes.complete:
        modes = modal_analysis(fe, method="dense")
    design = mpc_design(fe, spec, modes) if spec.design == "mpc" else design_controller(*design_model(fe, spec, modes))
    # judged on the arm the user declares; the damping margin stays the model file's arm's
    judged, judged_modes = _declared_model(fe, modes, spec)
    anti_windup = anti_windup_vector(design)
    closed, closed_metrics = verify_move(judged, design.controller, spec, judged_modes, progress=progress,
                                         nonlinear=nonlinear, anti_windup=anti_windup)
    open_, linearity = _open_loop_move(judged, judged_modes, design, spec, T, closed, anti_windup, nonlinear, progress)
    metrics = {
        "open_loop": move_metrics(open_.t, open_.y, open_.u, spec.target, fe.arm.length, _residual_window(spec)),
        "closed_loop": closed_metrics,
    }
    # a controller that is not linear (MPC) is judged by its law where no bound is active
    verdict = closed_loop_verdict(judged, design.linear_law, modes=judged_modes, delay=spec.delay)
    zeta = damping_margin(fe, design.linear_law, modes=modes, delay=spec.delay, rtol=zeta_rtol,
                          verdict=verdict if judged is fe else None)
    return MoveComparison(design, closed, open_, T, metrics, _estimates(design, closed), verdict, zeta,
                          fe.n_elements, linearity, judged.arm.damping.modal_ratio[0] if judged is not fe else None)


def design_model(fe: FEModel, spec: ControlSpec, modes: ModalResult) -> tuple[FEModel, ControlSpec, ModalResult]:
    """What ``spec`` is designed on for the arm of ``fe``: ``(fe, spec, modes)``, or with a ``schedule`` the
    model of the schedule's payload that runs at this arm's (:meth:`ControlSpec.scheduled_arm`) and its modes.

    Parameters
    ----------
    fe : FEModel
        Full model of the arm the design will run on.
    spec : ControlSpec
    modes : ModalResult
        Complete modal basis of ``fe``.

    Returns
    -------
    tuple of (FEModel, ControlSpec, ModalResult)
        The arguments of :func:`flexctrl.design_controller`.
    """
    arm = spec.scheduled_arm(fe.arm)
    if arm is fe.arm:
        return fe, spec, modes
    scheduled = assemble(arm)
    return scheduled, spec, modal_analysis(scheduled, method="dense")


def scheduled_designs(arm: Arm, spec: ControlSpec, payloads: Sequence[float] | None = None) -> tuple[Design, ...]:
    """The spec designed on ``arm`` with each tip mass of its ``schedule`` (or ``payloads``) [kg].

    Parameters
    ----------
    arm : Arm
        The arm as designed on (its mesh, its other values: a schedule knows the payload only).
    spec : ControlSpec
    payloads : sequence of float, optional
        Tip masses [kg]; default ``spec.schedule``.

    Returns
    -------
    tuple of Design
        One per payload, in their order.
    """
    designs = []
    for payload in spec.schedule if payloads is None else payloads:
        fe = assemble(dataclasses.replace(arm, tip_mass=payload))
        designs.append(design_controller(fe, spec, modal_analysis(fe, method="dense")))
    return tuple(designs)


def _declared_model(fe: FEModel, modes: ModalResult, spec: ControlSpec) -> tuple[FEModel, ModalResult]:
    """The full model of the arm the spec declares (``verify_damping``), or ``fe`` itself when it declares none."""
    arm = spec.declared_arm(fe.arm)
    if arm is fe.arm:
        return fe, modes
    judged = assemble(arm)
    return judged, modal_analysis(judged, method="dense")


def _open_loop_move(fe: FEModel, modes: ModalResult, design: Design, spec: ControlSpec, T: float,
                    closed: ClosedLoopResult, anti_windup, nonlinear: bool, progress: bool):
    """The rigid bang-bang of the same move on the same model, and the linearity verdicts of a nonlinear run."""
    # staying put (target 0): the open-loop comparison is no torque at all
    bang = (TorqueProfile("bangbang", amplitude=math.copysign(spec.torque_max, spec.target), duration=T) if T > 0
            else TorqueProfile("pulse", amplitude=0.0, duration=spec.t_end))
    if not nonlinear:
        return simulate(fe, bang, spec.t_end, spec.dt, modes=modes), None
    open_ = simulate_nonlinear(fe, bang, spec.t_end, spec.dt, progress=progress)
    chord_rate = np.gradient(closed.y["chord_angle"], closed.dt)
    linear_loop, _ = verify_move(fe, design.controller, spec, modes, anti_windup=anti_windup)
    return open_, MappingProxyType({
        "closed_loop": linearity_verdict(closed.y, linear_loop.y, float(np.abs(chord_rate).max()),
                                         closed.elastic_slope_max),
        "open_loop": open_.linearity})


def _estimates(design: Design, closed: ClosedLoopResult) -> Mapping[str, np.ndarray]:
    """The LQG observer's hub-angle and tip-position estimates, held between samples (none for state feedback)."""
    estimates = {}
    if design.observer is not None and design.law is None:  # a stepped controller's states are its own
        P = design.plant
        xhat = design.estimates(closed.controller_states)
        n_sub = round(closed.sample_time / closed.dt)
        for name in ("hub_angle", "tip_position"):
            held = np.asarray(P.C)[P.output_labels.index(name)] @ xhat
            estimates[name] = np.append(np.repeat(held, n_sub), held[-1])
    return MappingProxyType(estimates)


#: The unplanned tip payload [kg] the plan's model-error and tracking replays of :func:`plan_and_replay` carry.
PAYLOAD_ERROR_KG = 0.05


def payload_error(fe: FEModel, extra_mass: float = PAYLOAD_ERROR_KG) -> FEModel:
    """The model with an unplanned tip payload: the model error a tracking run is tested against.

    Parameters
    ----------
    fe : FEModel
    extra_mass : float
        Payload added at the tip [kg].

    Returns
    -------
    FEModel
    """
    return assemble(dataclasses.replace(fe.arm, tip_mass=fe.arm.tip_mass + extra_mass))


def replay_runs(
    fe: FEModel,
    plan: Plan,
    angle: float,
    *,
    t_end: float | None = None,
    dt: float = 1e-5,
    modes: ModalResult | None = None,
    nonlinear: bool = False,
) -> dict[str, tuple[SimulationResult, float]]:
    """Newmark replays on the full model of a plan and of the baselines of the same duration.

    The rigid bang-bang, and its ZV and ZVD shaped versions on the first
    flexible mode (longer by half and one damped period).

    Parameters
    ----------
    fe : FEModel
    plan : Plan
    angle : float
        Target angle [rad].
    t_end : float, optional
        Replay length [s] (default: the longest move + 2 s).
    dt : float
        Newmark step [s]; the default 1e-5 keeps the scheme's period error on
        the mesh's highest modes below the plans' own residual.
    modes : ModalResult, optional
        Complete modal basis of ``fe``.
    nonlinear : bool
        Replay on the geometrically nonlinear arm (each result then carries its ``linearity``).

    Returns
    -------
    dict
        ``{"plan", "bangbang", "zv", "zvd"}``: ``(result, move_end)`` with
        outputs ``tip_position`` and ``hub_angle``, and when the move ends [s].
    """
    expect_type("replay_runs(fe)", fe, FEModel)
    expect_type("replay_runs(plan)", plan, Plan)
    if modes is None or not modes.complete:
        modes = modal_analysis(fe, method="dense")
    T = plan.final_time_s
    w1 = modes.flexible_omega[0]
    zeta1 = float(modes.damping_ratio[0])
    bang = bangbang_plan(fe, angle, final_time=T)
    zv, zvd = (input_shaped_plan(bang, w1, zeta1, kind) for kind in ("zv", "zvd"))
    moves = {"plan": (plan.profile(), T), "bangbang": (bang, T), "zv": (zv, zv.duration), "zvd": (zvd, zvd.duration)}
    t_end = t_end if t_end is not None else max(end for _, end in moves.values()) + 2.0
    check_steps(t_end, dt, rows=4 * 5, dt_name="replay dt", t_end_name="replay t_end")
    return {name: (_replay(fe, profile, t_end, dt, modes, nonlinear), end) for name, (profile, end) in moves.items()}


def _replay(fe: FEModel, profile, t_end: float, dt: float, modes: ModalResult, nonlinear: bool) -> SimulationResult:
    """One open-loop replay: Newmark on the linear model, or the nonlinear arm (with its linearity verdict)."""
    if nonlinear:
        return simulate_nonlinear(fe, profile, t_end, dt, outputs=["tip_position", "hub_angle", "tip_x", "tip_y"])
    return simulate(fe, profile, t_end, dt, modes=modes, outputs=["tip_position", "hub_angle"])


def replay_moves(
    fe: FEModel,
    plan: Plan,
    angle: float,
    *,
    t_end: float | None = None,
    dt: float = 1e-5,
    runs: Mapping[str, tuple[SimulationResult, float]] | None = None,
    perturbed: FEModel | None = None,
    sample_time: float = 1e-3,
    lqr_weights_: Mapping[str, float] | None = None,
    n_modes: int = 4,
    modes: ModalResult | None = None,
    nonlinear: bool = False,
) -> dict:
    """Replay a plan and the practitioner's baselines on the full FE model.

    Moves of the same duration as the plan: the rigid bang-bang, and its ZV
    and ZVD shaped versions on the first flexible mode (longer by half and one
    damped period).  The plan is also tracked by a discrete LQR (plan torque as
    feedforward, planned modal states as reference) on ``perturbed``, a model
    the plan was not made for.

    Parameters
    ----------
    fe : FEModel
        Nominal full model.
    plan : Plan
    angle : float
        Target angle [rad].
    t_end : float, optional
        Replay length [s] (default: the longest move + 2 s).
    dt : float
        Newmark step [s] (see :func:`replay_runs`).
    runs : mapping, optional
        :func:`replay_runs` already made (then ``t_end`` and ``dt`` only set the tracking run).
    perturbed : FEModel, optional
        Model error for the tracking run (default: the nominal model).
    sample_time : float
        LQR sample time [s].
    lqr_weights_ : mapping, optional
        Weights for :func:`flexctrl.lqr_weights` (default tip 100, modal energy 10).
    n_modes : int
        Flexible modes of the tracking LQR's plant (as the plan's).
    modes : ModalResult, optional
        Complete modal basis of ``fe``.
    nonlinear : bool
        Replay on the geometrically nonlinear arm (runs, model error and tracking; each open-loop entry gets a ``linearity``).

    Returns
    -------
    dict of str to ReplayMetrics
        ``{"plan", "plan_lqr", "plan_model_error", "bangbang", "zv", "zvd"}``, each with
        ``residual_tip_rms_m``, ``residual_tip_peak_m`` (after its move ends),
        ``final_hub_angle_rad``, ``move_time_s``.  ``plan_lqr`` also has the
        tracking loop's ``stability`` and ``unstable_modes`` on the model it
        runs on (:func:`flexctrl.closed_loop_verdict`), and ``diverged``; when
        the loop is ``"unstable"`` it is not replayed, and when the replay
        diverged, its residual keys are ``None``.
    """
    if modes is None or not modes.complete:
        modes = modal_analysis(fe, method="dense")
    if runs is None:
        runs = replay_runs(fe, plan, angle, t_end=t_end, dt=dt, modes=modes, nonlinear=nonlinear)
    T = plan.final_time_s
    t_end = float(runs["plan"][0].t[-1])
    goal = fe.arm.length * angle
    out = {name: ReplayMetrics(**residual_after(r.t, r.y, goal, end), move_time_s=end, linearity=_linearity(r))
           for name, (r, end) in runs.items()}

    target = perturbed if perturbed is not None else fe
    target_modes = modal_analysis(target, method="dense")
    r = _replay(target, plan.profile(), t_end, dt, target_modes, nonlinear)
    out["plan_model_error"] = ReplayMetrics(**residual_after(r.t, r.y, goal, T), move_time_s=T,
                                            linearity=_linearity(r))

    # tracking LQR on the nominal reduced plant; references on its sample grid
    n_sub = 10
    Pd_fine = plant(fe, n_modes, ["hub_angle"], dt=sample_time / n_sub, modes=modes)
    Pd = plant(fe, n_modes, ["hub_angle"], dt=sample_time, modes=modes)
    weights = dict(lqr_weights_ or {"tip_position": 100.0, "modal_energy": 10.0})
    reg = lqr(Pd, *lqr_weights(fe, n_modes, modes=modes, **weights))
    controller = state_feedback(reg, name="tracking")
    n_s = max(1, math.ceil(t_end / sample_time - 1e-9))
    fine_edges = np.arange(n_s * n_sub + 1) * (sample_time / n_sub)
    profile = plan.profile()
    u_fine = profile.cell_means(fine_edges)
    x = np.zeros(Pd_fine.nstates)
    A, B = np.asarray(Pd_fine.A), np.asarray(Pd_fine.B)[:, 0]
    x_ref = np.empty((Pd.nstates, n_s))
    for k in range(n_s * n_sub):
        if k % n_sub == 0:
            x_ref[:, k // n_sub] = x
        x = A @ x + B * u_fine[k]
    u_ff = profile.cell_means(np.arange(n_s + 1) * sample_time)
    names = [n for n in controller.input_labels if n != "target"]
    order = [Pd.state_labels.index(n) for n in names]
    # the tracking loop is checked on the model it runs on before it is replayed: an unstable loop has no numbers
    verdict = closed_loop_verdict(target, controller, modes=target_modes)
    tracked = {"stability": verdict.stability, "unstable_modes": [dict(m) for m in verdict.unstable_modes],
               "diverged": False, "move_time_s": T}
    if verdict.stability == "unstable":
        out["plan_lqr"] = ReplayMetrics(**dict.fromkeys(RESIDUAL_KEYS), **tracked)
        return out
    cl = simulate_closed_loop(target, controller, n_s * sample_time, sample_time / n_sub, modes=target_modes,
                              feedforward=u_ff, reference=x_ref[order], nonlinear=nonlinear)
    residual = residual_after(cl.t, cl.y, goal, T)
    if not bounded(cl.y["tip_position"], fe.arm.length):
        out["plan_lqr"] = ReplayMetrics(**dict.fromkeys(RESIDUAL_KEYS), **{**tracked, "diverged": True})
    else:
        out["plan_lqr"] = ReplayMetrics(**residual, **tracked)
    return out


def _linearity(run: SimulationResult) -> dict | None:
    """The linearity verdict of a nonlinear replay, None for a linear one."""
    verdict = getattr(run, "linearity", None)
    return None if verdict is None else dict(verdict)


@dataclass(frozen=True, eq=False)
class PlanRun:
    """A planned move and its replays on the full model.

    Attributes
    ----------
    plan : flexctrl.Plan
    replay : dict or None
        :func:`replay_moves` of the plan (``None`` when the plan is not ``"optimal"``: no numbers to replay).
    runs : dict or None
        :func:`replay_runs`, the open-loop histories behind ``replay``.
    """

    plan: Plan
    replay: dict | None
    runs: dict | None

    @property
    def failed(self) -> bool:
        """No usable plan, or its tracking loop unstable or diverged on the model it runs on."""
        tracking = (self.replay or {}).get("plan_lqr", {})
        return (self.plan.status != "optimal" or tracking.get("stability") == "unstable"
                or tracking.get("diverged", False))


#: Replay steps [s]: 1e-5 keeps Newmark's period error on the mesh's top modes below the plans' residual;
#: the nonlinear replays take 1e-4 (10x fewer implicit steps; their verdict compares the same scheme).
REPLAY_DT = 1e-5
NONLINEAR_REPLAY_DT = 1e-4


def plan_and_replay(fe: FEModel, angle: float, *, n_modes: int, modes: ModalResult | None = None,
                    nonlinear: bool = False, judged: FEModel | None = None, **options) -> PlanRun:
    """Plan a rest-to-rest move (:func:`flexctrl.plan_move`), then replay it and the baselines on the full model.

    The replays (:func:`replay_runs`, :func:`replay_moves`) run only for an
    ``"optimal"`` plan; the tracking LQR of the plan runs on the model with an
    unplanned payload (:func:`payload_error`).

    Parameters
    ----------
    fe : FEModel
    angle : float
        Target hub angle [rad].
    n_modes : int
        Flexible modes of the plan and of its tracking LQR.
    modes : ModalResult, optional
        Complete modal basis of ``fe``.
    nonlinear : bool
        Replay on the geometrically nonlinear arm.
    judged : FEModel, optional
        The arm the replays are judged on (the declared one, e.g. with modal damping), if not ``fe``; the
        plan is made on ``fe``.
    **options
        The other keyword arguments of :func:`flexctrl.plan_move` (``final_time``, ``torque_max``, …).

    Returns
    -------
    PlanRun
    """
    if modes is None or not modes.complete:
        modes = modal_analysis(fe, method="dense")
    plan = plan_move(fe, angle, n_modes=n_modes, modes=modes, **options)
    if plan.status != "optimal":
        return PlanRun(plan, None, None)
    dt = NONLINEAR_REPLAY_DT if nonlinear else REPLAY_DT
    if judged is not None and judged is not fe:
        fe, modes = judged, modal_analysis(judged, method="dense")
    runs = replay_runs(fe, plan, angle, modes=modes, dt=dt, nonlinear=nonlinear)
    replay = replay_moves(fe, plan, angle, runs=runs, perturbed=payload_error(fe), n_modes=n_modes, modes=modes,
                          dt=dt, nonlinear=nonlinear)
    return PlanRun(plan, replay, runs)


def plan_nonlinear_and_replay(fe: FEModel, angle: float, *, final_time: float | None, t_end: float | None = None,
                              dt: float = NONLINEAR_REPLAY_DT, **options) -> PlanRun:
    """Plan a move on the nonlinear arm (``plan_move(..., model="nonlinear")``), then replay it on the referee.

    Every move is replayed on the geometrically nonlinear arm on ``fe``'s full mesh: the nonlinear plan, the
    linear plan of the same move (its warm start), and the rigid bang-bang of the same time with its ZV and
    ZVD shaped versions (:func:`replay_runs`; those end later, by half and one first-mode period).

    Parameters
    ----------
    fe : FEModel
        The arm and the referee's mesh.
    angle : float
        Target hub angle [rad].
    final_time : float or None
        Move time [s]; ``None``: the shortest (a minimum-time plan).
    t_end : float, optional
        Replay length [s] (default: the longest move + 2 s).
    dt : float
        The referee's step [s].
    **options
        The other keyword arguments of :func:`flexctrl.plan_move` (``torque_max``, ``n_modes``, ...).

    Returns
    -------
    PlanRun
        ``replay``: ``{"plan", "linear_plan", "bangbang", "zv", "zvd"}`` of :class:`ReplayMetrics`, each with
        its ``linearity`` verdict (``None`` when the plan is not ``"optimal"``), and ``plan_tvlqg``: the plan
        tracked by the TV-LQG from the encoder on the referee with a payload error and the encoder's noise
        (:func:`_tvlqg_replay`; ``diverged`` when the referee cannot follow); ``runs`` the histories (of the five);
        ``plan.reduction_error`` the planning model against the referee on the planned torque
        (:func:`flexctrl.nl_planner.reduction_error`).
    """
    if final_time is None:
        options.setdefault("objective", "time")
    plan = plan_move(fe, angle, final_time=final_time, model="nonlinear", **options)
    if plan.status != "optimal":
        return PlanRun(plan, None, None)
    modes = modal_analysis(fe, method="dense")
    runs = dict(replay_runs(fe, plan, angle, t_end=t_end, dt=dt, modes=modes, nonlinear=True))
    t_end = float(runs["plan"][0].t[-1])
    linear = plan.linear_plan
    runs["linear_plan"] = (_replay(fe, linear.profile(), t_end, dt, modes, True), linear.final_time_s)
    goal = fe.arm.length * angle
    replay = {name: ReplayMetrics(**residual_after(r.t, r.y, goal, end), move_time_s=end, linearity=_linearity(r))
              for name, (r, end) in runs.items()}
    order = ("plan", "linear_plan", "bangbang", "zv", "zvd")
    from .nl_planner import reduction_error  # the planner's own module, loaded by plan_move above

    plan = dataclasses.replace(plan, reduction_error=reduction_error(plan, runs["plan"][0]))
    replay = {name: replay[name] for name in order}
    replay["plan_tvlqg"] = _tvlqg_replay(fe, plan, angle, options.get("torque_max", 0.5), t_end, dt)
    return PlanRun(plan, replay, {name: runs[name] for name in order})


def _tvlqg_replay(fe: FEModel, plan, angle: float, torque_max: float, t_end: float, dt: float) -> ReplayMetrics:
    """The TV-LQG of :data:`flexctrl.nl_tracking.TRACKING_DESIGN` on the referee with a payload it does not know
    and the encoder's noise (:data:`~flexctrl.nl_tracking.PAYLOAD_ERROR_KG`, ``ENCODER_NOISE_STD``)."""
    from .nl_stepper import NewtonError
    from .nl_tracking import ENCODER_NOISE_STD, PAYLOAD_ERROR_KG, TRACKING_DESIGN, tvlqg_controller

    controller, _ = tvlqg_controller(plan, angle, torque_max=torque_max, **TRACKING_DESIGN)
    loaded = assemble(dataclasses.replace(fe.arm, tip_mass=fe.arm.tip_mass + PAYLOAD_ERROR_KG))
    end = plan.final_time_s
    try:
        r = simulate_closed_loop(loaded, controller, t_end, dt, target=angle, torque_max=torque_max,
                                 sensor_noise=ENCODER_NOISE_STD, seed=0, nonlinear=True)
    except NewtonError:  # the loop drove the referee where it cannot follow: a verdict, not a number
        return ReplayMetrics(None, None, None, move_time_s=end, diverged=True)
    return ReplayMetrics(**residual_after(r.t, r.y, fe.arm.length * angle, end), move_time_s=end, diverged=False)


# -- issue 20: the minimum-time comparison at equal residual on the referee ----------------------------------

@dataclass(frozen=True, eq=False)
class ResidualLimitedTimes:
    """The shortest rest-to-rest moves that leave the referee within a residual limit (:func:`residual_limited_times`).

    Attributes
    ----------
    residual_limit_m, window_s : float
        The limit on the tip's RMS error [m] over ``window_s`` [s] after the move, on the referee.
    nonlinear_time_s : float
        ``T_nl``: the nonlinear minimum-time plan's duration, or (when that plan's referee residual is over the
        limit) the shortest nonlinear fixed-time plan found within it [s]; ``inf``: none.
    nonlinear_residual_m : float
        Its referee residual [m].
    nonlinear_plan : NonlinearPlan or None
        The plan of ``T_nl`` (the minimum-time plan when it met the limit; ``None``: none did).
    nonlinear_scan : tuple of (T [s], residual [m], status)
        Every nonlinear plan replayed, in order (the minimum-time plan first).
    linear_time_s : float
        ``T_lin``: the shortest move time found whose linear plan meets the limit [s] (the bracket's upper
        end); ``inf``: none up to ``t_max``.
    linear_residual_m : float
        Its referee residual [m].
    linear_plan : Plan or None
        The linear plan of ``T_lin``.
    linear_bracket_s : (float, float)
        The last bracket: the linear plan at its lower end is over the limit (or not a plan; or the lower end is
        the rigid bound, no plan's), at its upper end (``T_lin``) within it; the bisection's ``tolerance`` bounds
        its width.
    linear_scan : tuple of (T [s], residual [m], status)
        Every linear plan replayed, in order (the grid, then the bisection).
    rigid_bangbang_s, rigid_scurve_s : float
        The rigid arm's shortest time ``2 √(θ I_O / τ_max)`` and with the rate bound (the S-curve) [s].
    step_s, tolerance_s : float
        The scan's grid step and the bisection's final bracket width [s].
    """

    residual_limit_m: float
    window_s: float
    nonlinear_time_s: float
    nonlinear_residual_m: float
    nonlinear_plan: Plan | None
    nonlinear_scan: tuple
    linear_time_s: float
    linear_residual_m: float
    linear_plan: Plan | None
    linear_bracket_s: tuple[float, float]
    linear_scan: tuple
    rigid_bangbang_s: float
    rigid_scurve_s: float
    step_s: float
    tolerance_s: float


def residual_limited_times(fe: FEModel, angle: float, *, torque_max: float, torque_rate_max: float | None = None,
                           residual_limit: float = 1e-3, window: float = 1.0, n_modes: int | None = None,
                           intervals: int = 120, linear_modes: int = 8, step: float = 0.1, tolerance: float = 0.01,
                           t_max: float | None = None, dt: float = NONLINEAR_REPLAY_DT) -> ResidualLimitedTimes:
    """Issue 20's minimum-time comparison: the shortest nonlinear and linear plans the referee finds at rest.

    Both plans are replayed on the geometrically nonlinear referee on ``fe``'s full mesh and judged by the
    same limit: the RMS of the tip's error over ``window`` after the move (:func:`flexctrl.metrics.residual_after`).

    - Nonlinear: the minimum-time plan (``plan_move(..., final_time=None, model="nonlinear")``); if its referee
      residual is over the limit, fixed-time nonlinear plans searched upward from its time as the linear ones.
    - Linear: the linear plan (``plan_move``, rigid + ``linear_modes`` modes, minimum energy, the same limits)
      at move times ``T_k = T_rigid + k step`` (``T_rigid`` the rigid S-curve bound) until the first that
      meets the limit, then bisection between it and the grid point before down to ``tolerance``.  The
      residual is not monotone in ``T`` (measured on 3 rad under 20 N m: 4.06 mm at 1.54 s, 4.46 mm at 1.64 s):
      a dip below the limit narrower than ``step`` before the first passing grid point can be missed, and the
      bisection finds a crossing within the bracket, not necessarily the first.  A linear plan that is not
      ``"optimal"`` counts as over the limit (its status is in ``linear_scan``).  Its intervals are at least
      ``intervals`` and enough for ``ω_top h <= π`` on its top mode, so no kept mode aliases: near
      ``ω h = 2π m`` the nodes see a mode only through a slow alias, scaled by the hat function's spectrum,
      and holding it at rest costs many times the torque (3 rad in 2.5 s at 120 intervals, the 5th mode at
      2.004 cycles an interval, 0.54 alias cycles over the move: 18.7 N m peak instead of 2.4, 52 mm on the
      referee; :func:`flexctrl.plan_move` refuses under one alias cycle, this search avoids aliasing altogether).

    Parameters
    ----------
    fe : FEModel
        The arm and the referee's mesh.
    angle : float
        Target hub angle [rad].
    torque_max : float
        ``|τ| <= torque_max`` [N m].
    torque_rate_max : float, optional
        ``|τ̇| <= torque_rate_max`` [N m/s].
    residual_limit : float
        The limit on the referee's tip RMS error after the move [m] (the issue's: 1e-3).
    window : float
        The window after the move it is measured over [s] (the issue's: 1).
    n_modes, intervals : int
        The nonlinear plan's assumed modes (default :data:`flexctrl.nl_planner.DEFAULT_MODES`) and collocation
        intervals.
    linear_modes : int
        Flexible modes of the linear plans.
    step, tolerance : float
        The grid step of the search and the bracket width the bisection stops at [s], ``0 < tolerance <= step``.
    t_max : float, optional
        The longest move time tried [s] (default: 4 times the rigid bound).
    dt : float
        The referee's step [s].

    Returns
    -------
    ResidualLimitedTimes
    """
    from .nl_planner import DEFAULT_MODES, plan_nonlinear  # kept out of the CLI's start-up, as plan_move does

    expect_type("residual_limited_times(fe)", fe, FEModel)
    angle = float(angle)
    if not math.isfinite(angle) or angle == 0:
        raise RequestError(f"angle = {angle!r}: expected a finite, nonzero target angle [rad]")
    torque_max = positive_number("torque_max", torque_max, "a torque bound > 0 [N m]")
    if torque_rate_max is not None:
        torque_rate_max = positive_number("torque_rate_max", torque_rate_max, "a bound > 0 [N m/s]")
    residual_limit = positive_number("residual_limit", residual_limit, "a tip RMS limit > 0 [m]")
    window = positive_number("window", window, "a window > 0 [s]")
    step = positive_number("step", step, "a grid step > 0 [s]")
    tolerance = positive_number("tolerance", tolerance, "a bracket width > 0 [s]")
    if tolerance > step:
        raise RequestError(f"tolerance = {tolerance:g}: expected a bracket width <= step = {step:g} [s]")
    inertia = fe.hub_axis_inertia
    bangbang = rigid_move_time(angle, inertia, torque_max)
    rigid = bangbang if torque_rate_max is None else rate_limited_move_time(angle, inertia, torque_max,
                                                                            torque_rate_max)
    t_max = 4 * rigid if t_max is None else positive_number("t_max", t_max, "a move time [s]")
    if t_max <= rigid + step:
        raise RequestError(f"t_max = {t_max:g}: expected more than the rigid bound {rigid:.4g} s + step {step:g} s")
    limits = {"torque_max": torque_max, "torque_rate_max": torque_rate_max}
    referee = _ResidualReferee(nonlinear_model(fe), fe.arm.length * angle, window, dt, residual_limit)
    n_modes = DEFAULT_MODES if n_modes is None else n_modes
    nl_plan = plan_nonlinear(fe, angle, final_time=None, n_modes=n_modes, intervals=intervals, **limits)
    nl_scan = [referee.judge(nl_plan)]
    nl_time, nl_residual = nl_plan.final_time_s, nl_scan[0][1]
    if not (nl_plan.status == "optimal" and nl_residual <= residual_limit):
        pm = nl_plan.model

        def nonlinear_at(T):
            return plan_nonlinear(fe, angle, final_time=T, intervals=intervals, planning=pm, **limits)

        start = nl_time if nl_plan.status == "optimal" else rigid
        (_, nl_time), nl_scan_more, nl_plan = _first_time_within(referee, nonlinear_at, start, step, tolerance, t_max)
        nl_scan += nl_scan_more
        nl_residual = next((r for T, r, _ in nl_scan if T == nl_time), math.inf)
    modes = modal_analysis(fe, linear_modes + 1)
    omega_top = float(modes.omega[linear_modes])

    def linear_at(T):
        N = max(intervals, math.ceil(omega_top * T / math.pi))
        return plan_move(fe, angle, final_time=T, n_modes=linear_modes, intervals=N, modes=modes, **limits)

    bracket, lin_scan, lin_plan = _first_time_within(referee, linear_at, rigid, step, tolerance, t_max)
    lin_residual = next((r for T, r, _ in lin_scan if T == bracket[1]), math.inf)
    return ResidualLimitedTimes(
        residual_limit_m=residual_limit, window_s=window, nonlinear_time_s=nl_time, nonlinear_residual_m=nl_residual,
        nonlinear_plan=nl_plan, nonlinear_scan=tuple(nl_scan), linear_time_s=bracket[1],
        linear_residual_m=lin_residual, linear_plan=lin_plan, linear_bracket_s=bracket, linear_scan=tuple(lin_scan),
        rigid_bangbang_s=bangbang, rigid_scurve_s=rigid, step_s=step, tolerance_s=tolerance)


@dataclass(frozen=True)
class _ResidualReferee:
    """One plan replayed on the referee and judged: ``(T, RMS tip error over the window after T, status)``."""

    nl: object
    goal_tip: float
    window: float
    dt: float
    limit: float

    def judge(self, plan: Plan) -> tuple[float, float, str]:
        from .nl_stepper import NewtonError

        T = float(plan.final_time_s)
        if plan.status != "optimal":
            return T, math.inf, plan.status
        try:
            r = simulate_nonlinear(self.nl, plan.profile(), T + self.window, self.dt,
                                   outputs=["tip_position", "hub_angle"], linearity=False)
        except NewtonError:  # the referee could not follow it: not at rest, whatever the number
            return T, math.inf, "diverged"
        return T, residual_after(r.t, r.y, self.goal_tip, T)["residual_tip_rms_m"], plan.status


def _first_time_within(referee: _ResidualReferee, plan_at, start: float, step: float, tolerance: float,
                       t_max: float):
    """Scan ``T = start + k step`` (k >= 1) up to ``t_max`` for the first plan within the limit, then bisect the
    bracket down to ``tolerance``.  Returns ``((T_over, T_within), scan, plan at T_within)``; ``T_within`` is
    ``inf`` (and the plan ``None``) when no grid point up to ``t_max`` is within the limit."""
    scan, low, k = [], start, 1
    while True:
        T = start + k * step
        if T > t_max * (1 + 1e-12):
            return (low, math.inf), scan, None
        plan = plan_at(T)
        scan.append(referee.judge(plan))
        if scan[-1][1] <= referee.limit:
            break
        low, k = T, k + 1
    high, best = T, plan
    while high - low > tolerance * (1 + 1e-9):
        mid = (low + high) / 2
        plan = plan_at(mid)
        scan.append(referee.judge(plan))
        if scan[-1][1] <= referee.limit:
            high, best = mid, plan
        else:
            low = mid
    return (low, high), scan, best


@dataclass(frozen=True, eq=False)
class ExportRun:
    """A design written as C for the real-time target (:func:`export_design`).

    Attributes
    ----------
    design : Design
    closed_loop : ClosedLoopResult
        The spec's move on the full model, whose readings are the test vectors.
    files : list of Path
        ``NAME.h``, ``NAME.c``, ``driver.c``, ``test_vectors.csv`` (an MPC: and ``QP.md``).
    note : str or None
        What was not exported and why (an MPC: its QP solver; a schedule: its other payloads' designs).
    """

    design: Design
    closed_loop: ClosedLoopResult
    files: list
    note: str | None = None  # what was not exported, and why (an MPC's QP solver, a schedule's other designs)


def export_design(arm: Arm, spec: ControlSpec, out: str, *, label: str = "out") -> ExportRun:
    """Design the spec's controller on its verification mesh and write it as C99 with its test vectors.

    The test vectors are the readings of the spec's move in closed loop on
    the full FE model (:func:`verify_move`, with the spec's saturation and
    anti-windup), and the torque the exported code must return for them.

    Parameters
    ----------
    arm : Arm
    spec : ControlSpec
        Its ``name`` names the C files and functions (a C identifier).
    out : str
        Folder, written whole or not at all.
    label : str
        How an error names ``out``.

    Returns
    -------
    ExportRun
    """
    from .export import MPC_OSQP_NOTE, MPC_SOLVER_NOTE, check_c_name, export_c, export_mpc_c  # only when exporting

    if spec.design == "mpc":
        # the QP's data, the Kalman filter and the step are exported; the QP solver only where it generates code
        check_c_name(spec.name, what=f"[control.{spec.name}]")
        fe = verification_model(arm, spec)
        modes = modal_analysis(fe, method="dense")
        design = mpc_design(fe, spec, modes)
        closed, _ = verify_move(fe, design.controller, spec, modes)
        files = export_mpc_c(design.controller, spec.name, out, test_run=closed, label=label)
        note = MPC_OSQP_NOTE if spec.qp_solver == "osqp" else MPC_SOLVER_NOTE
        return ExportRun(design, closed, files, note=note.replace("NAME", spec.name))
    check_c_name(spec.name, what=f"[control.{spec.name}]")
    fe = verification_model(arm, spec)
    modes = modal_analysis(fe, method="dense")
    design = design_controller(*design_model(fe, spec, modes))
    anti_windup = anti_windup_vector(design)
    closed, _ = verify_move(fe, design.controller, spec, modes, anti_windup=anti_windup)
    files = export_c(design.controller, spec.name, out, torque_max=spec.torque_max,
                     anti_windup_gain=spec.anti_windup,
                     integral_gain=-design.regulator.K[0, -1] if design.regulator.integral else None,
                     test_run=closed, label=label)
    note = None
    if spec.schedule is not None:  # one controller is one payload's: say which, and how to get the others
        payload = spec.scheduled_arm(fe.arm).tip_mass
        note = (f"[control.{spec.name}] is scheduled on {len(spec.schedule)} payloads: this is the design of "
                f"{payload:g} kg (the model's tip_mass {fe.arm.tip_mass:g} kg); export each other payload's with "
                "the model's tip_mass set to it, and switch between them at the midpoints")
    return ExportRun(design, closed, files, note=note)
