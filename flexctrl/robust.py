"""Controllers that hold when the arm's payload and stiffness change: a multi-model search and gain scheduling.

A payload ``m`` at the tip of the link adds ``m φ_k(L)²`` to the modal mass
of every flexible mode, so all frequencies fall (the first from 34 to 24
rad/s on the paper's arm with 1.2 kg), and Young's modulus moves them as
``√E``.  An LQG from the hub encoder predicts the arm's motion with its
observer; with the wrong frequencies its estimate of a lightly damped mode
turns phase-wrong and the sampled loop feeds that mode energy.  The hub
encoder is collocated with the torque, so a loop that looks like a
passive hub controller to the flexible modes (a fast observer that relies
on the measurement more than on its model: high process noise, loop
transfer recovery's direction) holds over a wide range, while a quiet
observer (the nominal design's) trusts a model that is no longer the arm.

:func:`robust_lqg` finds such a design by measurement: every candidate
spec (a small factorial over the Kalman and roll-off knobs and the design
payload) is designed once and judged by the full-order verdict on a set of
training arms over the box, each with the declared modal damping; the
winner is the candidate with every training arm stable and the smallest
worst closed-loop ``|z|`` (the slowest decay over the box, which is also
what leaves residual vibration).  Judge the winner on a finer grid with
:func:`flexctrl.certify.certify`.

:func:`scheduled_controller` is gain scheduling on a known payload (a robot
knows what it grabbed): designs on a payload grid, and at a payload between
grid points the design of the nearest grid point (switching at midpoints;
why not interpolation: see its docstring).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

from ._validate import positive_number, whole_number
from .certify import (Certificate, arm_margins, certify, certify_scheduled, check_engine, check_ranges, grid_values,
                      judged_arm)
from .closed_loop import ClosedLoopResult, PlantSwitch, SwitchState, simulate_switched_loop
from .workflows import scheduled_designs, verification_model
from .design import Design, design_controller
from .errors import RequestError
from .fe import FEModel, assemble
from .modal import ModalResult, modal_analysis
from .model import Arm, ControlSpec, schedule_index
from .plant import modal_state
from .stability import Verdict, closed_loop_verdict
from .sweep import perturb

__all__ = ["DEFAULT_OPTIONS", "Candidate", "PayloadStep", "RobustSearch", "Schedule", "certify_design", "certify_schedule",
           "observer_handover",
           "payload_step", "robust_lqg", "scheduled_controller", "training_arms"]

#: Spec fields a candidate may set (and ``design_payload``: the tip mass the candidate is designed on).
_SEARCHABLE = {"process_noise", "sensor_noise", "n_modes", "roll_off", "truncation_noise", "residual_modes",
               "weights", "design_payload"}

#: The default search (18 candidates): Kalman process noise (per the spec's sensor noise), the roll-off, and the
#: LQR's modal-energy weight, designed on the nominal arm.  Chosen from wider searches on the paper's arm
#: (docs/robust-notes.md): designing on a heavier arm, fewer modes or other tip weights ranked lower.
DEFAULT_OPTIONS = MappingProxyType({
    "process_noise": (0.3, 1.0, 3.0),
    "roll_off": ({"frequency": 50.0, "order": 2}, {"frequency": 60.0, "order": 2}, {"frequency": 50.0, "order": 3}),
    "weights": ({"tip_position": 100.0, "modal_energy": 10.0, "torque": 1.0},
                {"tip_position": 100.0, "modal_energy": 30.0, "torque": 1.0}),
})


@dataclass(frozen=True, eq=False)
class Candidate:
    """One spec of a robust search and its score on the training arms.

    Attributes
    ----------
    spec : ControlSpec
    design_payload : float
        Tip mass of the arm it was designed on [kg].
    design : Design or None
        The design (``None`` if it could not be made).
    n_stable, n_arms : int
        Training arms whose full-order verdict is ``"stable"``, and how many were judged.
    worst_abs_z : float
        Largest closed-loop ``|z|`` over the training arms (``inf`` if not designed).
    gain_margin_min, phase_margin_min : float
        Smallest gain margin [-] and phase margin [deg] over the training arms
        (:func:`flexctrl.certify.arm_margins`; ``nan`` if not asked for).
    n_short : int
        Training arms below the asked-for margins (0 if none were asked for).
    reason : str
        Why the design could not be made ("" otherwise).
    margin_targets : (float, float) or None
        The GM [-] and PM [deg] the score measures the shortfall from.
    """

    spec: ControlSpec
    design_payload: float
    design: Design | None
    n_stable: int
    n_arms: int
    worst_abs_z: float
    gain_margin_min: float = math.nan
    phase_margin_min: float = math.nan
    n_short: int = 0
    reason: str = ""

    margin_targets: tuple[float, float] | None = None
    #: The nominal arm's tip mass [kg]: a candidate designed on another payload says so in :meth:`options`.
    nominal_payload: float = 0.0

    @property
    def margin_shortfall(self) -> float:
        """The worst relative shortfall of the margins, ``max(0, 1 − GM_min/GM*, 1 − PM_min/PM*)`` [-] (0: none asked)."""
        if self.margin_targets is None:
            return 0.0
        if math.isnan(self.gain_margin_min) or math.isnan(self.phase_margin_min):
            return math.inf
        gm, pm = self.margin_targets
        return max(0.0, 1.0 - self.gain_margin_min / gm, 1.0 - self.phase_margin_min / pm)

    @property
    def score(self) -> tuple[int, float, float]:
        """Lower is better: unstable training arms, then the worst margin shortfall, then the worst ``|z|``."""
        return (self.n_arms - self.n_stable, self.margin_shortfall, self.worst_abs_z)

    def options(self, base: ControlSpec) -> dict:
        """The spec fields that differ from ``base`` (and ``design_payload`` when it is not the nominal arm's)."""
        out = {f.name: getattr(self.spec, f.name) for f in dataclasses.fields(ControlSpec)
               if getattr(self.spec, f.name) != getattr(base, f.name)}
        if self.design_payload != self.nominal_payload:
            out["design_payload"] = self.design_payload
        return out


@dataclass(frozen=True, eq=False)
class RobustSearch:
    """The outcome of :func:`robust_lqg`.

    Attributes
    ----------
    best : Candidate
    candidates : tuple of Candidate
        Every candidate, in the order tried.
    training : tuple of mapping
        The training arms' parameter values.
    damping : float or None
        Modal damping ratio of the training arms.
    wall_time_s : float
    """

    best: Candidate
    candidates: tuple[Candidate, ...]
    training: tuple[Mapping[str, float], ...]
    damping: float | None
    wall_time_s: float


def training_arms(ranges: Mapping[str, tuple[float, float]], n: int = 3) -> list[dict[str, float]]:
    """The training set: ``n`` evenly spaced values per key (the box's corners and edges for ``n >= 2``)."""
    points = grid_values(ranges, (n,) * len(ranges))
    return [dict(zip(points, combo)) for combo in itertools.product(*points.values())]


def _candidate_specs(spec: ControlSpec, options: Mapping[str, Sequence],
                     nominal_payload: float) -> list[tuple[ControlSpec, float]]:
    unknown = sorted(set(options) - _SEARCHABLE)
    if unknown:
        raise RequestError(f"options: unknown key {unknown[0]!r}: expected one of {', '.join(sorted(_SEARCHABLE))}")
    names = list(options)
    for k in names:
        if isinstance(options[k], (str, Mapping)) or not isinstance(options[k], Sequence) or not options[k]:
            raise RequestError(f"options: {k} = {options[k]!r:.60}: expected a non-empty list of values")
    out = []
    for combo in itertools.product(*(options[k] for k in names)):
        fields = dict(zip(names, combo))
        payload = float(fields.pop("design_payload", nominal_payload))  # default: the arm as the model gives it
        if "sensor_noise" in fields and not isinstance(fields["sensor_noise"], (tuple, list)):
            fields["sensor_noise"] = (fields["sensor_noise"],)
        out.append((dataclasses.replace(spec, **fields), payload))
    return out


def robust_lqg(arm: Arm, spec: ControlSpec, ranges: Mapping[str, Sequence[float]], *,
               damping: float | None = 1e-3, training: int = 3,
               options: Mapping[str, Sequence] | None = None,
               margins: tuple[float, float] | None = (2.0, 30.0)) -> RobustSearch:
    """A multi-model LQG: the candidate spec that holds on every training arm with the smallest worst ``|z|``.

    Parameters
    ----------
    arm : Arm
        Nominal arm (designs and verdicts on ``spec.verify_elements`` elements).
    spec : ControlSpec
        The base LQG spec (sensors, weights, move); candidates change only the fields in ``options``.
    ranges : mapping of str to (float, float)
        The box (``arm.*`` keys of :data:`flexctrl.SWEEP_KEYS`), as for :func:`flexctrl.certify.certify`.
    damping : float or None
        Modal damping ratio of every training arm (``None``: the arm's own).
    training : int
        Values per key of the training grid (>= 1; 3: corners, edge midpoints and centre).
    options : mapping of str to sequence, optional
        Values to try per spec field (``process_noise``, ``sensor_noise``, ``n_modes``,
        ``roll_off``, ``truncation_noise``, ``residual_modes``, ``weights``) and
        ``design_payload`` [kg], the tip mass of the arm designed on; the full
        factorial is tried.  Default :data:`DEFAULT_OPTIONS`.
    margins : (float, float) or None
        Gain margin [-] and phase margin [deg] asked for on every training arm (broken at the
        plant input, each arm's reduced plant): the worst relative shortfall from them ranks
        candidates after stability and before ``|z|``;
        ``None``: not computed.

    Returns
    -------
    RobustSearch
    """
    t0 = time.perf_counter()
    if spec.design != "lqg":
        raise RequestError(f"[control.{spec.name}] design = {spec.design!r}: expected 'lqg' for robust_lqg")
    nominal = verification_model(arm, spec).arm
    box = check_ranges(nominal, ranges)
    training = whole_number("training", training, 1, 9)
    if damping is not None:
        damping = positive_number("damping", damping, "a modal damping ratio >= 0", allow_zero=True)
    specs = _candidate_specs(spec, DEFAULT_OPTIONS if options is None else options, arm.tip_mass)
    arms = training_arms(box, training)
    judged = []
    for values in arms:
        fe = assemble(judged_arm(nominal, values, damping))
        judged.append((fe, modal_analysis(fe, method="dense")))
    design_models: dict[float, tuple] = {}
    candidates = []
    for cand, payload in specs:
        if payload not in design_models:
            fe = assemble(perturb(nominal, None, {"arm.tip_mass": payload})[0])
            design_models[payload] = (fe, modal_analysis(fe, method="dense"))
        fe, modes = design_models[payload]
        try:
            design = design_controller(fe, cand, modes)
        except (RequestError, np.linalg.LinAlgError, ValueError) as exc:
            candidates.append(Candidate(cand, payload, None, 0, len(arms), math.inf, n_short=len(arms),
                                        reason=f"{type(exc).__name__}: {exc}", nominal_payload=arm.tip_mass))
            continue
        zs = [closed_loop_verdict(f, design.controller, modes=m, delay=cand.delay) for f, m in judged]
        extra: dict = {}
        if margins is not None:
            gm_pm = [arm_margins(design, f, m, 1e-3 if damping is None else damping) for f, m in judged]
            extra = {"gain_margin_min": min(g for g, _ in gm_pm), "phase_margin_min": min(p for _, p in gm_pm),
                     "n_short": sum(g < margins[0] or p < margins[1] for g, p in gm_pm),
                     "margin_targets": (float(margins[0]), float(margins[1]))}
        candidates.append(Candidate(cand, payload, design, sum(v.stable for v in zs), len(arms),
                                    max(v.max_abs_z for v in zs), nominal_payload=arm.tip_mass, **extra))
    best = min(candidates, key=lambda c: c.score)
    return RobustSearch(best, tuple(candidates), tuple(MappingProxyType(a) for a in arms), damping,
                        time.perf_counter() - t0)


# -- gain scheduling on a known payload ------------------------------------------------

@dataclass(frozen=True, eq=False)
class Schedule:
    """Designs on a payload grid, switched at the midpoints between grid points.

    Why switch, not interpolate: an LQG's states are its observer's estimate of the modal
    coordinates of the arm it was designed on (each arm's mode shapes, mass-normalised on its own
    mass matrix, with its own signs), plus roll-off states.  Entries of two such controllers live in
    different bases, so a blend of them is not the observer of any arm in between; even in a common
    basis the Riccati gains are not linear in the payload, and nothing makes the blended loop stable
    between the grid points.  A switched schedule is a finite set of fixed LTI designs, so the
    full-order verdict applies to each on its own cell (:func:`flexctrl.certify.certify` with the
    cell as the range), which is a claim one can check; the grid is then refined where a cell fails.

    Attributes
    ----------
    payloads : tuple of float
        Grid of tip masses [kg], ascending.
    designs : tuple of Design
        One per grid payload, each designed on its arm with the same spec.
    """

    payloads: tuple[float, ...]
    designs: tuple[Design, ...]

    @property
    def switch_points(self) -> tuple[float, ...]:
        """Midpoints between neighbouring grid payloads [kg] (where the design changes)."""
        p = self.payloads
        return tuple(0.5 * (a + b) for a, b in zip(p[:-1], p[1:]))

    def index(self, payload: float) -> int:
        """The grid point whose design runs at ``payload``: the nearest (the heavier one at a midpoint)."""
        positive_number("payload", payload, "a tip mass >= 0 [kg]", allow_zero=True)
        return schedule_index(self.payloads, payload)

    def design_at(self, payload: float) -> Design:
        """The design that runs with ``payload`` [kg] at the tip."""
        return self.designs[self.index(payload)]


def scheduled_controller(arm: Arm, spec: ControlSpec, payloads: Sequence[float] | None = None) -> Schedule:
    """Gain scheduling on a known payload: the spec designed on each arm of a payload grid.

    Parameters
    ----------
    arm : Arm
        Nominal arm (designs on ``spec.verify_elements`` elements).
    spec : ControlSpec
    payloads : sequence of float, optional
        Tip masses of the grid [kg], >= 0; sorted and deduplicated.  Default: the spec's ``schedule``.

    Returns
    -------
    Schedule
    """
    nominal = verification_model(arm, spec).arm
    if payloads is None:
        if spec.schedule is None:
            raise RequestError(f"scheduled_controller: [control.{spec.name}] has no schedule: expected payloads or a "
                               "spec with schedule = [tip masses]")
        payloads = spec.schedule
    try:
        grid = sorted({positive_number(f"payloads[{i}]", p, "a tip mass >= 0 [kg]", allow_zero=True)
                       for i, p in enumerate(payloads)})
    except TypeError:
        raise RequestError(f"payloads = {payloads!r:.60}: expected a sequence of tip masses [kg]") from None
    if not grid:
        raise RequestError("payloads = []: expected at least one tip mass [kg]")
    return Schedule(tuple(grid), scheduled_designs(nominal, spec, grid))


def certify_schedule(arm: Arm, spec: ControlSpec, schedule: Schedule, ranges: Mapping[str, Sequence[float]], *,
                     grid: Sequence[int] | None = None, damping: float | None = 1e-3, reach: float = 1.0,
                     search_tol: float = 1 / 16, redesign: bool = True, bangbang: bool = True, margins: bool = True,
                     zeta_rtol: float = 0.01, workers: int | None = None, scheduler: str | None = None,
                     progress: bool = False) -> Certificate:
    """A schedule's certificate: at every arm the design the schedule runs at that arm's payload.

    The same per-arm checks and outward search as :func:`flexctrl.certify.certify` (verdict, the move, the
    per-arm redesign, the rigid bang-bang, margins; :func:`flexctrl.certify.certify_scheduled`), so a
    schedule and a fixed design compare on the same numbers.  The schedule knows the payload, not the other
    keys (a modulus is not measured): its designs are the nominal arm's in everything but the payload.
    Beyond its heaviest payload the heaviest design runs: ``holds_to["arm.tip_mass"]`` says how far it holds.

    Parameters
    ----------
    arm : Arm
    spec : ControlSpec
        The spec the schedule was designed with (the move, the mesh, the redesign's spec).
    schedule : Schedule
    ranges : mapping of str to (float, float)
        The box (without ``arm.tip_mass``, every arm carries the nominal payload).
    grid, damping, reach, search_tol, redesign, bangbang, margins, zeta_rtol, workers, scheduler, progress
        As for :func:`flexctrl.certify.certify`.

    Returns
    -------
    Certificate
    """
    return certify_scheduled(arm, spec, schedule.payloads, schedule.designs, ranges, grid=grid, damping=damping,
                             reach=reach, search_tol=search_tol, redesign=redesign, bangbang=bangbang,
                             margins=margins, zeta_rtol=zeta_rtol, workers=workers, scheduler=scheduler,
                             progress=progress)


def certify_design(arm: Arm, design: Design | ControlSpec, ranges: Mapping[str, Sequence[float]], *,
                   damping: float | None = 1e-3, grid: Sequence[int] | None = None, workers: int | None = None,
                   scheduler: str | None = None, progress: bool = False) -> Certificate:
    """The certificate ``control --certify`` and the demo give a design: its spec's schedule's, if it has one.

    With a ``schedule`` in the spec, every arm runs the design of its own payload
    (:func:`certify_schedule`); otherwise the one fixed design
    (:func:`flexctrl.certify.certify`, with the outward search).

    Parameters
    ----------
    arm : Arm
        Nominal arm.
    design : Design or ControlSpec
        The design made on the nominal arm, or its spec (then designed as ``flexctrl control`` does).
    ranges : mapping of str to (float, float)
    damping : float or None
        Modal damping ratio of every judged arm (``None``: each arm's own).
    grid : sequence of int, optional
        Points per key (default 13 for the first, 5 for the others).
    workers, scheduler, progress
        Where the arms are judged and whether to show it, as for :func:`flexctrl.certify.certify`.

    Returns
    -------
    Certificate
    """
    spec = design if isinstance(design, ControlSpec) else design.spec
    engine = {"workers": workers, "scheduler": scheduler, "progress": progress}
    if spec.schedule is None:
        return certify(arm, design, ranges, grid=grid, damping=damping, spec=spec, **engine)
    check_engine(workers, scheduler)  # before the schedule's designs are made
    return certify_schedule(arm, spec, scheduled_controller(arm, spec), ranges, grid=grid, damping=damping, **engine)


# -- a payload grabbed mid-run ---------------------------------------------------------

def _design_arm(nominal: Arm, payload: float) -> tuple[FEModel, ModalResult]:
    """The arm a schedule's design at ``payload`` was made on (as :func:`flexctrl.workflows.scheduled_designs`)."""
    fe = assemble(dataclasses.replace(nominal, tip_mass=payload))
    return fe, modal_analysis(fe, method="dense")


def observer_handover(before: Design, after: Design, bases: Sequence[tuple[FEModel, ModalResult]],
                      velocity: np.ndarray | None = None) -> np.ndarray:
    """The map of one LQG's state onto another's through the arm's physical coordinates: a bumpless handover.

    An LQG's states estimate the modal coordinates of the arm it was designed on (rigid angle
    ``η₀/√I_O``, then ``η_k`` and the rates) plus states that are not the arm's (a roll-off filter, an
    integral).  The estimate of the FE displacements ``q̂ = Φ x̂`` and velocities is carried over
    (velocities through ``velocity``, the grab's ``q̇⁻ → q̇⁺``) and projected on the other design's
    complete, mass-orthonormal basis (``η = Φᵀ M q``); the other states are copied by name.  The new
    controller thus starts from the estimate the old one had, of the arm it is now on.

    Parameters
    ----------
    before, after : Design
        LQGs with the same controller state names.
    bases : ((FEModel, ModalResult), (FEModel, ModalResult))
        The arms ``before`` and ``after`` were designed on, with their complete modal bases.
    velocity : ndarray, shape (n_dof, n_dof), optional
        ``q̇⁺ = velocity @ q̇⁻`` at the switch (default: the identity).

    Returns
    -------
    ndarray, shape (n_xc, n_xc)
        ``x_after = H @ x_before``.
    """
    labels = [list(d.linear_law.state_labels) for d in (before, after)]
    if before.observer is None or after.observer is None or sorted(labels[0]) != sorted(labels[1]):
        raise RequestError("observer_handover: expected two LQGs with the same controller states")
    (fe0, m0), (fe1, m1) = bases
    n_dof = fe0.n_dof
    V = np.eye(n_dof) if velocity is None else np.asarray(velocity, dtype=float)
    scale = [np.where(np.arange(m.omega.size) == 0, np.sqrt(fe.hub_axis_inertia), 1.0) for fe, m in bases]
    physical = np.zeros((2, n_dof, len(labels[0])))  # q̂ and q̂̇ from the state before
    for j, name in enumerate(labels[0]):
        state = modal_state(name[len("xhat_"):]) if name.startswith("xhat_") else None
        if state is not None:
            physical[state[1], :, j] = m0.shapes[:, state[0]] * scale[0][state[0]]
    physical[1] = V @ physical[1]
    H = np.zeros((len(labels[1]), len(labels[0])))
    M1 = fe1.M.toarray()
    for i, name in enumerate(labels[1]):
        state = modal_state(name[len("xhat_"):]) if name.startswith("xhat_") else None
        if state is None:
            H[i, labels[0].index(name)] = 1.0
        else:
            mode, order = state
            H[i] = m1.shapes[:, mode] @ M1 @ physical[order] / scale[1][mode]
    return H


@dataclass(frozen=True, eq=False)
class PayloadStep:
    """A move that grabs a payload mid-run, the schedule told (:func:`payload_step`).

    Attributes
    ----------
    result : ClosedLoopResult
        The whole run on the full FE model (the tip mass steps at ``t_grab``).
    switch : SwitchState
        The FE state at the grab.
    payload, t_grab : float
        The payload grabbed [kg] and when [s].
    before, after : Design
        The schedule's designs that run before and after.
    verdict : Verdict
        Full-order verdict of ``after`` on the loaded arm (with the declared damping).
    torque_jump : float
        ``|τ|`` step between the sample before the grab and the grab's sample [N m].
    torque_peak : float
        Largest ``|τ|`` of the run [N m].
    decay : float
        Peak ``|tip deflection|`` over the last quarter of the time after the grab, over its peak over the
        first quarter [-] (< 1: the vibration the grab excites dies out).
    """

    result: ClosedLoopResult
    switch: SwitchState
    payload: float
    t_grab: float
    before: Design
    after: Design
    verdict: Verdict
    torque_jump: float
    torque_peak: float
    decay: float


def payload_step(arm: Arm, spec: ControlSpec, schedule: Schedule, payload: float, t_grab: float, *,
                 damping: float | None = 1e-3, capture: str = "rest", handover: bool = True) -> PayloadStep:
    """The spec's move that starts with the arm's own payload and grabs ``payload`` at ``t_grab``, scheduled.

    The full FE model (``spec.verify_elements``, modal damping ``damping``) runs the schedule's design
    for the arm's payload; at ``t_grab`` its tip mass becomes ``payload``
    (:class:`flexctrl.closed_loop.PlantSwitch`: displacements kept, generalised momentum conserved,
    the payload at rest before, ``capture="rest"``, or moving with the tip, ``"moving"``) and the
    schedule switches to its design for ``payload``, the state handed over by
    :func:`observer_handover` (the estimate mapped the same way; ``handover=False``: copied as it is, the
    naive switch).

    Parameters
    ----------
    arm : Arm
    spec : ControlSpec
        The scheduled LQG's spec (target, run, torque limit, noise, delay).
    schedule : Schedule
        Designs from :func:`scheduled_controller` on ``arm`` with ``spec``.
    payload : float
        Tip mass after the grab [kg], >= 0.
    t_grab : float
        When [s], a whole number of sample times inside the run.
    damping : float or None
        Modal damping ratio of the simulated arm (``None``: the arm's own).
    capture : {"rest", "moving"}
    handover : bool

    Returns
    -------
    PayloadStep
    """
    payload = positive_number("payload", payload, "a tip mass >= 0 [kg]", allow_zero=True)
    nominal = verification_model(arm, spec).arm
    start = nominal.tip_mass
    fes = [assemble(judged_arm(nominal, {"arm.tip_mass": p}, damping)) for p in (start, payload)]
    modes = [modal_analysis(fe, method="dense") for fe in fes]
    i0, i1 = schedule.index(start), schedule.index(payload)
    before, after = schedule.designs[i0], schedule.designs[i1]
    M0, M1 = (fe.M.toarray() for fe in fes)
    velocity = np.linalg.solve(M1, M0) if capture == "rest" else np.eye(M0.shape[0])
    H = None
    if handover:
        H = observer_handover(before, after, [_design_arm(nominal, schedule.payloads[i]) for i in (i0, i1)],
                              velocity)
    noise = np.asarray(spec.noise_std, dtype=float)
    result, state = simulate_switched_loop(
        fes[0], before.controller, spec.t_end, spec.dt,
        PlantSwitch(t_grab, fes[1], after.controller, H, capture, modes[1]),
        target=spec.target, torque_max=spec.torque_max, sensor_noise=noise, delay=spec.delay, seed=spec.seed,
        modes=modes[0])
    verdict = closed_loop_verdict(fes[1], after.controller, modes=modes[1], delay=spec.delay)
    k = state.sample * round(spec.sample_time / spec.dt)
    u = result.u
    tip = np.abs(result.y["tip_deflection"][k:])
    quarter = max(1, tip.size // 4)
    first, last = float(tip[:quarter].max()), float(tip[-quarter:].max())
    decay = last / first if first > 0 else (0.0 if last == 0 else math.inf)  # a grab that excites nothing
    return PayloadStep(result, state, payload, float(t_grab), before, after, verdict,
                       float(abs(u[k] - u[k - 1])), float(np.max(np.abs(u))), decay)

