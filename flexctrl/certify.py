"""A robustness certificate: one fixed controller judged on the full FE model of every arm in a box.

A payload at the tip lowers every flexible frequency of the arm (the tip
moves in each mode, so its mass adds to every modal mass), a stiffer or
softer link raises or lowers them as ``√E``.  A controller designed on one
arm carries an observer, a roll-off and gains tuned to that arm's modes; on
another arm its model is wrong, and with the small structural damping of a
real link (ζ ≈ 1e-3) a wrong model of a lightly damped mode is the usual way
a sampled loop goes unstable.  So a design is proven over a declared box of
parameters, not at one point:

* the **grid**: the full-order verdict (:func:`flexctrl.closed_loop_verdict`,
  every FE mode of the ``verify_elements`` mesh) of the *fixed* controller on
  every arm of a grid over the box, each arm with the declared modal damping;
* the **outward search**: from each edge of the box, along each parameter
  (with every other parameter on its grid values), steps of one grid
  spacing outward until the loop is lost, then bisection on the verdict to
  a fraction of the step: where stability is lost beyond the box
  (``holds_to``), or ``None`` if it holds as far as the search goes;
* the **baseline**: on every grid arm the move of the spec (verify_move)
  with the fixed controller against a controller designed for exactly that
  arm with the same spec (the per-arm redesign), and against the rigid
  bang-bang of the same move;
* the **evidence** at the worst arm (largest closed-loop ``|z|``): its
  verdict with the declared damping and ζ* (:func:`flexctrl.damping_margin`)
  of the same arm undamped.

A parameter is named as ``flexctrl sweep --vary`` names it (``arm.tip_mass``,
``arm.youngs_modulus``, … :data:`flexctrl.SWEEP_KEYS`, the arm's side only),
and applied by :func:`flexctrl.sweep.perturb`, which refuses what the model
file would.

The arms are judged in the calling process (``workers=0``, the default) or on
Dask as ``flexctrl sweep`` runs (``workers=N`` a local cluster of
single-threaded processes, ``scheduler=ADDR`` an existing one,
:mod:`flexctrl.sweep_cluster`): the grid in batches, each side of the outward
search one task.  The certificate is the same wherever it ran.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import os
import pickle
import time
import uuid
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from types import MappingProxyType

import control
import numpy as np

from ._validate import positive_number, whole_number
from .analysis import frequency_grid
from .workflows import anti_windup_vector, verification_model, verify_move
from .design import Design, design_controller, sensor_names
from .loop import loop_analysis
from .errors import RequestError
from .limits import rigid_move_time
from .metrics import move_metrics
from .fe import FEModel, assemble
from .modal import modal_analysis
from .model import Arm, ControlSpec, Damping, schedule_index
from .plant import plant
from .simulation import simulate
from .stability import closed_loop_verdict, damping_margin
from .sweep import SWEEP_KEYS, Progress, perturb
from .sweep_cluster import check_scheduler, check_workers, pin_blas, sweep_client
from .torque import TorqueProfile

__all__ = ["DEFAULT_WORKERS", "ArmCheck", "Certificate", "arm_margins", "certify", "certify_scheduled", "check_arm",
           "check_engine", "check_ranges", "checked_grid", "grid_values", "holds_along", "judged_arm",
           "worst_damping_margin"]


@dataclass(frozen=True)
class ArmCheck:
    """One grid arm of a certificate.

    Attributes
    ----------
    values : mapping of str to float
        The parameter values of this arm (SI units of :data:`flexctrl.SWEEP_KEYS`).
    stability : {"stable", "marginal", "unstable"}
        Full-order verdict of the fixed controller on this arm with the declared damping.
    max_abs_z : float
        Its spectral radius (z-plane).
    residual_tip_rms_m : float
        Residual tip vibration of the spec's move with the fixed controller [m] (last quarter of the run).
    peak_torque_nm : float
        Largest ``|τ|`` of that move [N m].
    redesign_stability : str or None
        Verdict of the per-arm redesign on this arm (``None`` if not run).
    redesign_residual_tip_rms_m : float
        The same move with the per-arm redesign [m] (``nan`` if not run).
    bangbang_residual_tip_rms_m : float
        The rigid bang-bang move (``±torque_max``) open loop [m] (``nan`` if not run).
    gain_margin, phase_margin_deg : float
        Margins at the plant input of the fixed controller on this arm's reduced plant
        (:func:`flexctrl.loop_analysis`; ``nan`` if not run).
    """

    values: Mapping[str, float]
    stability: str
    max_abs_z: float
    residual_tip_rms_m: float
    peak_torque_nm: float
    redesign_stability: str | None = None
    redesign_residual_tip_rms_m: float = math.nan
    bangbang_residual_tip_rms_m: float = math.nan
    gain_margin: float = math.nan
    phase_margin_deg: float = math.nan

    @property
    def vibration_vs_redesign(self) -> float:
        """Residual vibration of the fixed controller over the per-arm redesign's [-]."""
        return _ratio(self.residual_tip_rms_m, self.redesign_residual_tip_rms_m)

    @property
    def bangbang_vs_vibration(self) -> float:
        """How many times the rigid bang-bang's residual vibration is above the fixed controller's [-]."""
        return _ratio(self.bangbang_residual_tip_rms_m, self.residual_tip_rms_m)

    def row(self) -> dict:
        """A flat row (CSV): the values, then every attribute and ratio."""
        out = dict(self.values)
        for f in dataclasses.fields(self):
            if f.name != "values":
                out[f.name] = getattr(self, f.name)
        out["vibration_vs_redesign"] = self.vibration_vs_redesign
        out["bangbang_vs_vibration"] = self.bangbang_vs_vibration
        return out


def _ratio(a: float, b: float) -> float:
    if not (math.isfinite(a) and math.isfinite(b)):
        return math.nan
    return a / b if b > 0 else (math.inf if a > 0 else 1.0)


def _nanmin(values) -> float:
    finite = [v for v in values if not math.isnan(v)]
    return min(finite) if finite else math.nan


def _json(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


@dataclass(frozen=True)
class Certificate:
    """A fixed controller's verdicts over a box of arms, and where it stops holding.

    Attributes
    ----------
    ranges : mapping of str to (float, float)
        The box, ``{key: (lo, hi)}``.
    damping : float or None
        Modal damping ratio of every judged arm (``None``: each arm's own damping).
    elements : int
        Elements of the full FE model of every judged arm.
    arms : tuple of ArmCheck
        The grid, last key fastest.
    worst : ArmCheck
        The arm with the largest closed-loop ``|z|``.
    worst_damping_margin : float
        ζ* of the worst arm undamped [-] (``nan`` if not computed).
    holds_to : mapping of str to (float or None, float or None)
        Per key, the value below and above the box where stability is lost
        (within ``search_tol``), the box edge itself if the edge is not stable,
        or ``None`` if stability holds as far as the search went.
    search_step, search_tol : mapping of str to float
        Step of the outward search and width of its final bracket, per key.
    search_reach : float
        How far the search went beyond each edge, in box widths.
    wall_time_s : float
    workers : int
        Dask workers the arms were judged on (0: the calling process).
    schedule : tuple of float or None
        A gain schedule's payloads [kg], each arm having run the design of its own payload's
        (:func:`certify_scheduled`); None: one fixed design.
    searched_to : mapping of str to (float, float), or None
        Per key, the farthest value below and above the box the search could judge: ``search_reach`` box
        widths out, or the last physical arm on the way (the box edge itself when there is none beyond it, as
        below a tip mass of 0).  What "holds" (``holds_to`` None) holds to.
    """

    ranges: Mapping[str, tuple[float, float]]
    damping: float | None
    elements: int
    arms: tuple[ArmCheck, ...]
    worst: ArmCheck
    worst_damping_margin: float
    holds_to: Mapping[str, tuple[float | None, float | None]]
    search_step: Mapping[str, float]
    search_tol: Mapping[str, float]
    search_reach: float
    wall_time_s: float
    workers: int = 0
    schedule: tuple[float, ...] | None = None
    searched_to: Mapping[str, tuple[float, float]] | None = None

    @property
    def n_arms(self) -> int:
        """Grid arms judged."""
        return len(self.arms)

    @property
    def stable_fraction(self) -> float:
        """Fraction of the grid arms whose verdict is ``"stable"``."""
        return sum(a.stability == "stable" for a in self.arms) / len(self.arms)

    @property
    def vibration_vs_redesign_max(self) -> float:
        """Largest per-arm ratio of residual vibration, fixed controller over per-arm redesign (``nan``: not run)."""
        r = [a.vibration_vs_redesign for a in self.arms if math.isfinite(a.vibration_vs_redesign)]
        return max(r) if r else math.nan

    @property
    def bangbang_vs_vibration_min(self) -> float:
        """Smallest per-arm factor by which the fixed controller is below the rigid bang-bang."""
        r = [a.bangbang_vs_vibration for a in self.arms if not math.isnan(a.bangbang_vs_vibration)]
        return min(r) if r else math.nan

    @property
    def gain_margin_min(self) -> float:
        """Smallest gain margin over the grid arms [-]."""
        return _nanmin(a.gain_margin for a in self.arms)

    @property
    def phase_margin_min(self) -> float:
        """Smallest phase margin over the grid arms [deg]."""
        return _nanmin(a.phase_margin_deg for a in self.arms)

    @property
    def peak_torque_max(self) -> float:
        """Largest ``|τ|`` over the grid moves [N m]."""
        return max(a.peak_torque_nm for a in self.arms)

    def summary(self) -> dict:
        """JSON-ready (non-finite as ``None``): the ``certificate`` object of the issue, and more."""
        worst = self.worst
        return {
            "n_arms": self.n_arms,
            "stable_fraction": self.stable_fraction,
            "ranges": {k: list(v) for k, v in self.ranges.items()},
            "damping": self.damping,
            "elements": self.elements,
            "worst": {"values": dict(worst.values), "stability": worst.stability, "max_abs_z": worst.max_abs_z,
                      "damping_margin": _json(self.worst_damping_margin)},
            "holds_to": {k: list(v) for k, v in self.holds_to.items()},
            "searched_to": None if self.searched_to is None else {k: list(v) for k, v in self.searched_to.items()},
            "search_step": dict(self.search_step),
            "vibration_vs_redesign_max": _json(self.vibration_vs_redesign_max),
            "bangbang_vs_vibration_min": _json(self.bangbang_vs_vibration_min),
            "gain_margin_min": _json(self.gain_margin_min),
            "phase_margin_min_deg": _json(self.phase_margin_min),
            "peak_torque_max_nm": self.peak_torque_max,
            "wall_time_s": self.wall_time_s,
            "workers": self.workers,
            "schedule": None if self.schedule is None else list(self.schedule),
        }

    def rows(self) -> list[dict]:
        """One flat dict per grid arm (``certificate.csv``)."""
        return [a.row() for a in self.arms]


# -- the box -----------------------------------------------------------------------

def check_ranges(arm: Arm, ranges: Mapping[str, Sequence[float]]) -> dict[str, tuple[float, float]]:
    """Validated ranges: known arm-side keys, finite ``lo <= hi``, both edges a physical arm.

    Parameters
    ----------
    arm : Arm
    ranges : mapping of str to (float, float)
        ``{key: (lo, hi)}``, keys from :data:`flexctrl.SWEEP_KEYS` (``arm.*``).

    Returns
    -------
    dict of str to (float, float)

    Raises
    ------
    RequestError
        One line naming the key and value: unknown or non-arm key, not a pair of
        numbers, an inverted range, an edge the model file would refuse.
    """
    if not isinstance(ranges, Mapping) or not ranges:
        raise RequestError(f"ranges = {ranges!r:.60}: expected a mapping {{KEY: (LO, HI)}} with at least one key")
    out: dict[str, tuple[float, float]] = {}
    for key, pair in ranges.items():
        if key not in SWEEP_KEYS or not key.startswith("arm."):
            arm_keys = ", ".join(k for k in SWEEP_KEYS if k.startswith("arm."))
            raise RequestError(f"ranges: unknown key {key!r}: expected one of {arm_keys}")
        try:
            lo, hi = (float(v) for v in pair)
            if isinstance(pair, str) or any(isinstance(v, bool) for v in pair):
                raise TypeError
        except (TypeError, ValueError):
            raise RequestError(f"ranges: {key} = {pair!r:.60}: expected a pair of numbers (LO, HI)") from None
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise RequestError(f"ranges: {key} = ({lo!r}, {hi!r}): expected finite numbers")
        if lo > hi:
            raise RequestError(f"ranges: {key} = ({lo:g}, {hi:g}): expected LO <= HI")
        for edge in (lo, hi):
            try:
                perturb(arm, None, {key: edge})
            except RequestError as exc:
                raise RequestError(f"ranges: {key} = ({lo:g}, {hi:g}): {exc}") from None
        out[key] = (lo, hi)
    return out


def grid_values(ranges: Mapping[str, tuple[float, float]], grid: Sequence[int]) -> dict[str, np.ndarray]:
    """Evenly spaced values of each key, ``grid[i]`` of the ``i``-th (one point: the range's middle)."""
    return {k: (np.linspace(lo, hi, n) if n > 1 else np.array([(lo + hi) / 2]))
            for (k, (lo, hi)), n in zip(ranges.items(), grid)}


def judged_arm(arm: Arm, values: Mapping[str, float], damping: float | None) -> Arm:
    """The arm with ``values`` set and, unless ``damping`` is None, modal damping ``damping`` on every mode."""
    changed, _ = perturb(arm, None, values)
    if damping is not None:
        changed = dataclasses.replace(changed, damping=Damping(modal_ratio=(damping,)))
    return changed


# -- one arm -----------------------------------------------------------------------

def _bangbang_residual(fe: FEModel, modes, spec: ControlSpec) -> float:
    """Residual tip vibration of the rigid bang-bang move (±torque_max, duration 2 √(θ I / τ_max)), open loop."""
    if spec.target == 0:
        return 0.0
    T = rigid_move_time(spec.target, fe.hub_axis_inertia, spec.torque_max)
    bang = TorqueProfile("bangbang", amplitude=math.copysign(spec.torque_max, spec.target), duration=T)
    r = simulate(fe, bang, spec.t_end, spec.dt, modes=modes, outputs=["tip_position", "tip_deflection", "hub_angle"])
    # measured as compare_move measures its open loop: the last quarter of the run
    return move_metrics(r.t, r.y, r.u, spec.target, fe.arm.length, 0.75 * spec.t_end)["residual_tip_rms_m"]


def arm_margins(design: Design, fe: FEModel, modes=None, damping: float = 1e-3) -> tuple[float, float]:
    """Gain and phase margin [-, deg] of a fixed design on another arm's reduced plant (its modes and sensors).

    The loop is broken at the plant input (:func:`flexctrl.loop_analysis` with the design's controller
    and this arm's rigid + ``n_modes`` plant), on 400 log-spaced frequencies to Nyquist plus 20 around each
    plant pole, refined to ``damping`` (measured on the paper's arm, 32 elements, 0-1.2 kg: within
    0.1 % in GM and 0.5 % in PM of loop_analysis's default 2240-point grid, 4x faster).
    """
    spec = design.spec
    n_modes = design.plant.nstates // 2 - 1
    outputs = list(dict.fromkeys(["hub_angle", "tip_position", *design.plant.output_labels]))
    P = plant(fe, n_modes, outputs, modes=modes, dt=spec.sample_time)
    poles = np.abs(np.log(P.poles().astype(complex)) / P.dt)
    omega = frequency_grid(1e-2, 0.999 * np.pi / P.dt, resonances=poles[poles > 1e-2],
                           damping=max(damping, 1e-4), n_base=400, n_resonance=20)
    la_ = loop_analysis(dataclasses.replace(design, plant=P), omega)
    return la_.gain_margin, la_.phase_margin


def _check_arm(design: Design, arm: Arm, values: Mapping[str, float], damping: float | None, *,
               redesign: bool, bangbang: bool, margins: bool) -> ArmCheck:
    spec = design.spec
    judged = judged_arm(arm, values, damping)
    fe = assemble(judged)
    modes = modal_analysis(fe, method="dense")
    K = design.controller
    v = closed_loop_verdict(fe, K, modes=modes, delay=spec.delay)
    with np.errstate(all="ignore"):  # the move as flexctrl control runs it, with the spec's anti-windup
        _, metrics = verify_move(fe, K, spec, modes, anti_windup=anti_windup_vector(design))
    extra: dict = {}
    if redesign:
        # the per-arm redesign: the same spec designed on exactly this arm (with the arm's own damping,
        # as the fixed design was made on the nominal arm's), judged on the same damped arm
        fe_design = assemble(perturb(arm, None, values)[0])
        arm_design = design_controller(fe_design, spec, modal_analysis(fe_design, method="dense"))
        K_arm = arm_design.controller
        with np.errstate(all="ignore"):
            _, m_arm = verify_move(fe, K_arm, spec, modes, anti_windup=anti_windup_vector(arm_design))
        extra["redesign_stability"] = closed_loop_verdict(fe, K_arm, modes=modes, delay=spec.delay).stability
        extra["redesign_residual_tip_rms_m"] = m_arm["residual_tip_rms_m"]
    if bangbang:
        extra["bangbang_residual_tip_rms_m"] = _bangbang_residual(fe, modes, spec)
    if margins:
        extra["gain_margin"], extra["phase_margin_deg"] = arm_margins(design, fe, modes, 1e-3 if damping is None else damping)
    return ArmCheck(MappingProxyType({k: float(x) for k, x in values.items()}), v.stability, v.max_abs_z, metrics["residual_tip_rms_m"],
                    metrics["peak_torque_nm"], **extra)


def check_arm(design: Design, arm: Arm, values: Mapping[str, float], damping: float | None, *,
              redesign: bool = True, bangbang: bool = True, margins: bool = True) -> ArmCheck:
    """One arm of a certificate, for a design chosen per arm (a schedule's, :func:`flexctrl.robust.certify_schedule`).

    Parameters
    ----------
    design : Design
        The design that runs on this arm.
    arm : Arm
        The nominal arm, on the verification mesh.
    values : mapping of str to float
        This arm's parameter values (``arm.*`` keys).
    damping : float or None
        Its modal damping ratio (``None``: the arm's own).
    redesign, bangbang, margins : bool
        As for :func:`certify`.

    Returns
    -------
    ArmCheck
    """
    return _check_arm(design, arm, values, damping, redesign=redesign, bangbang=bangbang, margins=margins)


def checked_grid(box: Mapping[str, tuple[float, float]], grid: Sequence[int] | None,
                 damping: float | None) -> tuple[tuple[int, ...], float | None]:
    """A certificate's grid (default 13 along the first key, 5 along the others) and damping, checked.

    Parameters
    ----------
    box : mapping of str to (float, float)
        The checked ranges (:func:`check_ranges`).
    grid : sequence of int or None
        Points per key, 1 … 1000.
    damping : float or None
        Modal damping ratio of every judged arm, >= 0 (``None``: each arm's own).

    Returns
    -------
    grid : tuple of int
    damping : float or None
    """
    if grid is None:
        grid = (13,) + (5,) * (len(box) - 1)
    if isinstance(grid, (int, np.integer)) or len(grid) != len(box):
        raise RequestError(f"grid = {grid!r}: expected one whole number per key ({len(box)})")
    grid = tuple(whole_number(f"grid[{i}]", n, 1, 1000) for i, n in enumerate(grid))
    if damping is not None:
        damping = positive_number("damping", damping, "a modal damping ratio >= 0", allow_zero=True)
    return grid, damping


def worst_damping_margin(nominal: Arm, worst: ArmCheck, design: Design, zeta_rtol: float) -> float:
    """ζ* of a certificate's worst arm: the undamped idealisation of that arm (the model file's damping dropped),
    under the design that runs on it.

    Parameters
    ----------
    nominal : Arm
        The nominal arm, on the verification mesh.
    worst : ArmCheck
    design : Design
    zeta_rtol : float
        Relative precision of ζ*.

    Returns
    -------
    float
    """
    fe_worst = assemble(dataclasses.replace(perturb(nominal, None, worst.values)[0], damping=Damping()))
    return damping_margin(fe_worst, design.controller, delay=design.spec.delay, rtol=zeta_rtol)


def _key(values: Mapping[str, float]) -> tuple:
    return tuple(sorted((k, float(v)) for k, v in values.items()))


# -- the outward search --------------------------------------------------------------

def holds_along(stable: Callable[[float], bool | None], edge: float, direction: float, step: float,
                n_steps: int, tol: float) -> float | None:
    """Where stability is lost going outward from a box edge: steps, then bisection.

    Parameters
    ----------
    stable : callable
        ``stable(x)``: True if the loop holds at parameter value ``x``, False if
        not, None if ``x`` is not a physical arm (the search stops there).
    edge : float
        The box edge the search starts from.
    direction : {-1.0, +1.0}
    step : float
        Step outward, > 0.
    n_steps : int
        Steps tried before giving up.
    tol : float
        Width of the final bracket, > 0.

    Returns
    -------
    float or None
        The unstable end of the final bracket (within ``tol`` of where stability
        is lost, assuming it is lost once between the last stable step and the next),
        ``edge`` if the edge itself is not stable, or None if every step holds.
    """
    if not stable(edge):
        return float(edge)
    last = edge
    for k in range(1, n_steps + 1):
        x = edge + direction * k * step
        s = stable(x)
        if s is None:
            return None
        if not s:
            good, bad = last, x
            while abs(bad - good) > tol:
                mid = 0.5 * (good + bad)
                if stable(mid):
                    good = mid
                else:
                    bad = mid
            return float(bad)
        last = x
    return None


def _search_plan(ranges, points, reach: float, tol_fraction: float) -> dict[str, tuple[float, int, float]]:
    """Per key: the outward search's step, its number of steps and its final bracket."""
    plan = {}
    for key, (lo, hi) in ranges.items():
        n = len(points[key])
        width = hi - lo
        step = width / (n - 1) if n > 1 and width > 0 else max(abs(lo), 1.0) * 0.05
        n_steps = max(1, math.ceil(reach * max(width, step) / step - 1e-9))
        plan[key] = (step, n_steps, tol_fraction * step)
    return plan


def _design_of(designs: Sequence[Design], payloads: Sequence[float] | None, arm: Arm,
               values: Mapping[str, float]) -> Design:
    """The design that runs on the arm of ``values``: the one design, or a schedule's of the arm's payload."""
    if payloads is None:
        return designs[0]
    return designs[schedule_index(payloads, values.get("arm.tip_mass", arm.tip_mass))]


def _search_side(designs: Sequence[Design], payloads: Sequence[float] | None, arm: Arm, points, damping,
                 verdicts: dict, key: str, side: int, edge: float, step: float, n_steps: int,
                 tol: float) -> float | None:
    """One side of one key's outward search (``side`` -1 or +1); ``verdicts`` caches by :func:`_key` and grows.

    The sides never judge the same arm (one goes below the box, the other above it, the other keys on their
    grid values), so they can run in any order, or at once, given the grid's verdicts.
    """
    others = [k for k in points if k != key]

    def stable(x: float) -> bool | None:
        for combo in itertools.product(*(points[k] for k in others)):
            values = {key: x, **dict(zip(others, combo))}
            cached = verdicts.get(_key(values))
            if cached is None:
                try:
                    fe = assemble(judged_arm(arm, values, damping))
                except RequestError:
                    return None  # not a physical arm: the search ends here
                design = _design_of(designs, payloads, arm, values)
                v = closed_loop_verdict(fe, design.controller, delay=design.spec.delay)
                cached = verdicts[_key(values)] = v.stability == "stable"
            if not cached:
                return False
        return True

    return holds_along(stable, edge, float(side), step, n_steps, tol)


# -- where the arms are judged: this process or a Dask cluster ---------------------------------

def _payload(designs: Sequence[Design], nominal: Arm, damping: float | None, flags: Mapping[str, bool]) -> bytes:
    """What a task needs, pickled once in the client (cloudpickle: a control.StateSpace holds a local lambda,
    the parameter dataclasses read-only mappings, which plain pickle refuses)."""
    import cloudpickle

    return cloudpickle.dumps((tuple(designs), nominal, damping, dict(flags)))


def _arms_task(payload: bytes, batch: Sequence[tuple[int, int, Mapping[str, float]]],
               client_pid: int) -> list[tuple[int, dict]]:
    """A task: the arms ``(index, design index, values)`` of one batch, as plain dicts (ArmCheck's fields)."""
    pin_blas(client_pid)
    designs, nominal, damping, flags = pickle.loads(payload)
    out = []
    for i, d, values in batch:
        check = _check_arm(designs[d], nominal, values, damping, **flags)
        out.append((i, {**{f.name: getattr(check, f.name) for f in dataclasses.fields(check)},
                        "values": dict(check.values)}))
    return out


def _search_task(payload: bytes, payloads, points, verdicts: dict, key: str, side: int, edge: float, step: float,
                 n_steps: int, tol: float, client_pid: int) -> float | None:
    """A task: one side of one key's outward search (``verdicts``: those known, by :func:`_key`)."""
    pin_blas(client_pid)
    designs, nominal, damping, _ = pickle.loads(payload)
    return _search_side(designs, payloads, nominal, points, damping, dict(verdicts), key, side, edge, step, n_steps,
                        tol)


@dataclass
class _Runner:
    """Where a certificate's tasks run: this process (``client`` None) or a Dask client of ``workers``."""

    client: object = None
    workers: int = 0

    def submit(self, fn: Callable, tasks: Sequence[tuple]) -> list:
        """``fn(*task)`` of every task on the cluster, earlier tasks first (Dask runs them in submission order)."""
        token = uuid.uuid4().hex[:12]
        return [self.client.submit(fn, *task, pure=False, key=f"flexctrl-certify-{token}-{i}", retries=2)
                for i, task in enumerate(tasks)]

    def gather(self, futures: Sequence, bar=None, count: Callable = lambda r: 1) -> list:
        """The futures' results, in their order, as they finish (``bar`` updated by ``count(result)``)."""
        from distributed import as_completed

        order = {f.key: i for i, f in enumerate(futures)}
        results: list = [None] * len(futures)
        for future in as_completed(futures):
            i = order[future.key]
            results[i] = future.result()  # a task's own exception, as it would be raised in this process
            future.release()
            if bar is not None:
                bar.update(count(results[i]))
        return results


#: Local worker processes a certificate uses when not told (0: it runs in the calling process). Measured on the
#: shared 2-core box (bench/bench_certify.py, 65 arms + search, 32 elements, paired): serial 16.0 s, 1 worker
#: 24.9 s, 2 workers 20.7 s at load 2.6; serial 20.9 s, 2 workers 45.3 s at load 6-7 (docs/robust-notes.md).
DEFAULT_WORKERS = 0


def _engine(workers, scheduler, progress) -> tuple[int, str | None, bool]:
    """Where to judge the arms, checked (:func:`check_engine`), and whether to show progress."""
    return (*check_engine(workers, scheduler), bool(progress))


def check_engine(workers, scheduler) -> tuple[int, str | None]:
    """``workers`` and ``scheduler`` of :func:`certify`, checked by sweep's rules before anything starts.

    Parameters
    ----------
    workers : int or None
        0: this process; 1 … :func:`flexctrl.sweep_cluster.max_workers`: a local cluster of that many
        single-threaded worker processes; ``None``: :data:`DEFAULT_WORKERS`.
    scheduler : str or None
        A Dask scheduler's address (:func:`flexctrl.sweep_cluster.check_scheduler`); then no ``workers``.

    Returns
    -------
    workers : int
    scheduler : str or None
    """
    if scheduler is not None:
        if workers is not None:
            raise RequestError("workers: caps the local cluster only; expected no workers with a scheduler")
        return 0, check_scheduler(scheduler)
    if workers is None:
        return DEFAULT_WORKERS, None
    if isinstance(workers, (int, np.integer)) and not isinstance(workers, bool) and workers == 0:
        return 0, None
    return check_workers(workers, "workers"), None


@contextmanager
def _runner(workers: int, scheduler: str | None, n_tasks: int) -> Iterator[_Runner]:
    if scheduler is None and workers == 0:
        yield _Runner()
        return
    # no more local workers than tasks: the rest would only start and wait
    with sweep_client(scheduler, max(1, min(workers, n_tasks))) as (client, n, _):
        client.run(pin_blas, os.getpid())  # imports flexctrl on every worker before the first task
        yield _Runner(client, n)


def _batches(n: int, workers: int) -> list[range]:
    # ~4 batches per worker: the progress line moves and the last batch is a short tail (an arm costs ~0.2-0.4 s,
    # as much as a few sweep samples, so batches are smaller than sweep's ~8 per worker of up to 10 samples)
    size = max(1, math.ceil(n / (4 * workers)))
    return [range(i, min(i + size, n)) for i in range(0, n, size)]


def _arm_tasks(jobs, workers: int, nominal: Arm, damping, flags) -> list[tuple]:
    """The batches of :func:`_arms_task`, each with the designs its arms run (once each: a schedule has many)."""
    tasks = []
    for batch in _batches(len(jobs), workers):
        designs: list[Design] = []
        slot: dict[int, int] = {}
        rows = []
        for i in batch:
            design, values = jobs[i]
            if id(design) not in slot:
                slot[id(design)] = len(designs)
                designs.append(design)
            rows.append((i, slot[id(design)], dict(values)))
        tasks.append((_payload(designs, nominal, damping, flags), rows, os.getpid()))
    return tasks


def _judge_arms(runner: _Runner, nominal: Arm, jobs: Sequence[tuple[Design, Mapping[str, float]]],
                damping: float | None, flags: Mapping[str, bool], progress: bool) -> tuple[ArmCheck, ...]:
    bar = Progress(len(jobs), 0, progress, what="certify", unit="arms")
    try:
        if runner.client is None:
            arms = []
            for design, values in jobs:
                arms.append(_check_arm(design, nominal, values, damping, **flags))
                bar.update(1)
            return tuple(arms)
        tasks = _arm_tasks(jobs, runner.workers, nominal, damping, flags)
        results = runner.gather(runner.submit(_arms_task, tasks), bar, count=len)
    finally:
        bar.close()
    fields = {i: row for batch in results for i, row in batch}
    return tuple(ArmCheck(**{**fields[i], "values": MappingProxyType(fields[i]["values"])}) for i in range(len(jobs)))


def _start_search(runner: _Runner, designs: Sequence[Design], payloads: Sequence[float] | None, nominal: Arm, box,
                  points, damping, reach: float, search_tol: float) -> Callable[[dict], tuple[dict, dict, dict]]:
    """Start both sides of every key's outward search; the function returned finishes it, given the grid's verdicts.

    In this process the sides run when it is called, one after the other with the grid's verdicts as their cache
    (the sides share none of their arms). On a cluster they are sent now, ahead of the grid's arms, each side a
    task that judges its own edge (the same computation the grid makes of those arms, duplicated: 36 verdicts of
    the 65 x 185 of the default certificate) so that the long searches run beside the grid instead of after it.
    """
    plan = _search_plan(box, points, reach, search_tol)
    sides = [(key, side, box[key][0 if side < 0 else 1]) for key in box for side in (-1, 1)]
    steps, tols = {k: p[0] for k, p in plan.items()}, {k: p[2] for k, p in plan.items()}

    def holds(found: Sequence) -> tuple[dict, dict, dict]:
        return {key: (found[2 * k], found[2 * k + 1]) for k, key in enumerate(box)}, steps, tols

    if runner.client is None:
        return lambda verdicts: holds([_search_side(designs, payloads, nominal, points, damping, verdicts, key, side,
                                                    edge, *plan[key]) for key, side, edge in sides])
    payload = _payload(list(designs), nominal, damping, {})
    futures = runner.submit(_search_task, [(payload, payloads, points, {}, key, side, edge, *plan[key], os.getpid())
                                           for key, side, edge in sides])
    return lambda verdicts: holds(runner.gather(futures))


# -- the certificate --------------------------------------------------------------

def _as_design(arm: Arm, spec_or_controller, spec: ControlSpec | None) -> tuple[Design, Arm]:
    """The fixed design and the nominal arm on its verification mesh."""
    if isinstance(spec_or_controller, Design):
        spec = spec if spec is not None else spec_or_controller.spec
        arm = verification_model(arm, spec).arm
        return dataclasses.replace(spec_or_controller, spec=spec), arm
    if isinstance(spec_or_controller, ControlSpec):
        spec = spec_or_controller if spec is None else spec
        fe = verification_model(arm, spec)
        return design_controller(fe, spec_or_controller, modal_analysis(fe, method="dense")), fe.arm
    if isinstance(spec_or_controller, control.StateSpace):
        if spec is None:
            raise RequestError("certify(spec=None): a controller needs the ControlSpec of its move and redesign")
        fe = verification_model(arm, spec)
        n_modes = spec.n_modes if spec.n_modes is not None else min(8, fe.n_dof - 1)
        sensors = sensor_names(spec.sensors[0] if len(spec.sensors) == 1 else spec.sensors)
        outputs = list(dict.fromkeys(["hub_angle", "tip_position", *sensors]))
        P = plant(fe, n_modes, outputs, dt=spec.sample_time)
        return Design(spec, spec_or_controller, P, None, None, sensors), fe.arm
    raise TypeError(f"certify(spec_or_controller): expected a ControlSpec, a Design or a control.StateSpace, "
                    f"got {type(spec_or_controller).__name__}")


def certify(arm: Arm, spec_or_controller, ranges: Mapping[str, Sequence[float]], *,
            grid: Sequence[int] | None = None, damping: float | None = 1e-3, spec: ControlSpec | None = None,
            reach: float = 1.0, search_tol: float = 1 / 16, redesign: bool = True, bangbang: bool = True,
            margins: bool = True, zeta_rtol: float = 0.01, workers: int | None = None, scheduler: str | None = None,
            progress: bool | None = None) -> Certificate:
    """Certify one fixed design on the full FE model of every arm of a grid over ``ranges``.

    Parameters
    ----------
    arm : Arm
        Nominal arm; every judged arm is on the spec's ``verify_elements`` mesh.
    spec_or_controller : ControlSpec, Design or control.StateSpace
        A spec (designed once on the nominal arm as given, as ``flexctrl control`` does), a
        :class:`flexctrl.Design`, or a discrete controller (then ``spec`` is required).
    ranges : mapping of str to (float, float)
        The box, ``{key: (lo, hi)}`` with ``arm.*`` keys of :data:`flexctrl.SWEEP_KEYS` (SI units).
    grid : sequence of int, optional
        Points per key (default 13 for the first key, 5 for the others), each >= 1.
    damping : float or None
        Modal damping ratio [-] of every judged arm, on every mode (the arm the user declares);
        ``None``: each arm's own damping from the model.
    spec : ControlSpec, optional
        The move, the mesh and the per-arm redesign's spec (default: the design's).
    reach : float
        How far the outward search goes beyond each edge, in box widths (>= one step).
    search_tol : float
        Final bracket of the outward search, as a fraction of its step (0 < search_tol <= 1).
    redesign, bangbang, margins : bool
        Per arm: the per-arm redesign's move, the rigid bang-bang's, the margins.
    zeta_rtol : float
        Relative precision of the worst arm's ζ*.
    workers : int, optional
        Where the arms are judged: 0 in this process, one after the other; N >= 1 on a local Dask cluster
        of N single-threaded worker processes (at most 4 per core), as ``flexctrl sweep --workers N``.
        Default :data:`DEFAULT_WORKERS`, 0: on the shared 2-core box the cluster did not pay (the default
        certificate, 32 elements, paired: 16.0 s serial against 24.9 s on 1 worker and 20.7 s on 2 at load 2.6,
        20.9 against 45.3 s on 2 at load 6-7, the cluster's start of 5-9 s included; docs/robust-notes.md).
        On a cluster the outward search's sides are tasks sent ahead of the grid's arms.
    scheduler : str, optional
        Address of an existing Dask scheduler (``tcp://HOST:PORT``, ``tls://HOST:PORT``,
        :func:`flexctrl.sweep_cluster.check_scheduler`) to judge the arms on instead (then no ``workers``).
    progress : bool, optional
        Arms done, rate and ETA on stderr, as a sweep's (default: no).

    Returns
    -------
    Certificate
        The same arms in the same order, verdicts and numbers (to round-off) wherever it ran.
    """
    t0 = time.perf_counter()
    workers, scheduler, progress = _engine(workers, scheduler, progress)
    design, nominal = _as_design(arm, spec_or_controller, spec)
    return _certificate((design,), None, nominal, ranges, grid, damping, reach, search_tol, zeta_rtol,
                        {"redesign": redesign, "bangbang": bangbang, "margins": margins},
                        (workers, scheduler, progress), t0)


def certify_scheduled(arm: Arm, spec: ControlSpec, payloads: Sequence[float], designs: Sequence[Design],
                      ranges: Mapping[str, Sequence[float]], *, grid: Sequence[int] | None = None,
                      damping: float | None = 1e-3, reach: float = 1.0, search_tol: float = 1 / 16,
                      redesign: bool = True, bangbang: bool = True, margins: bool = True, zeta_rtol: float = 0.01,
                      workers: int | None = None, scheduler: str | None = None,
                      progress: bool | None = None) -> Certificate:
    """:func:`certify` of a gain schedule: every arm, of the grid and of the outward search, runs the design of
    the schedule point nearest its payload (:func:`flexctrl.model.schedule_index`; the nominal payload where
    ``ranges`` leaves the tip mass out).  Beyond the schedule's last payload its last design runs, so
    ``holds_to["arm.tip_mass"]`` says how far that one holds.

    Parameters
    ----------
    arm : Arm
    spec : ControlSpec
        The move, the mesh and the per-arm redesign's spec.
    payloads : sequence of float
        The schedule's tip masses [kg], ascending.
    designs : sequence of Design
        One per payload.
    ranges, grid, damping, reach, search_tol, redesign, bangbang, margins, zeta_rtol, workers, scheduler, progress
        As for :func:`certify`.

    Returns
    -------
    Certificate
    """
    t0 = time.perf_counter()
    workers, scheduler, progress = _engine(workers, scheduler, progress)
    if len(payloads) != len(designs) or not designs:
        raise RequestError(f"certify_scheduled: {len(payloads)} payloads and {len(designs)} designs: expected one "
                           "design per payload")
    nominal = verification_model(arm, spec).arm
    designs = tuple(dataclasses.replace(d, spec=spec) for d in designs)  # one object each: shipped once
    return _certificate(designs, tuple(payloads), nominal, ranges, grid, damping, reach, search_tol, zeta_rtol,
                        {"redesign": redesign, "bangbang": bangbang, "margins": margins},
                        (workers, scheduler, progress), t0)


def _certificate(designs: tuple[Design, ...], payloads: tuple[float, ...] | None, nominal: Arm, ranges, grid,
                 damping, reach: float, search_tol: float, zeta_rtol: float, flags: Mapping[str, bool],
                 engine: tuple, t0: float) -> Certificate:
    """The grid's arms and the outward search of a design (or a schedule's designs), where ``engine`` says."""
    box = check_ranges(nominal, ranges)
    grid, damping = checked_grid(box, grid, damping)
    positive_number("reach", reach)
    if not (0 < search_tol <= 1):
        raise RequestError(f"search_tol = {search_tol!r}: expected a fraction of the step in (0, 1]")
    points = grid_values(box, grid)
    jobs = []
    for combo in itertools.product(*points.values()):
        values = dict(zip(box, combo))
        jobs.append((_design_of(designs, payloads, nominal, values), values))
    workers, scheduler, progress = engine
    with _runner(workers, scheduler, len(jobs)) as runner:
        finish_search = _start_search(runner, designs, payloads, nominal, box, points, damping, reach, search_tol)
        arms = _judge_arms(runner, nominal, jobs, damping, flags, progress)
        holds, steps, tols = finish_search({_key(a.values): a.stability == "stable" for a in arms})
    worst = max(arms, key=lambda a: a.max_abs_z)
    zeta = worst_damping_margin(nominal, worst, _design_of(designs, payloads, nominal, worst.values), zeta_rtol)
    plan = _search_plan(box, points, reach, search_tol)
    searched = {key: tuple(_searched_to(nominal, key, edge, side, *plan[key][:2]) for side, edge in ((-1, lo), (1, hi)))
                for key, (lo, hi) in box.items()}
    return Certificate(MappingProxyType(box), damping, nominal.elements, arms, worst, zeta,
                       MappingProxyType(holds), MappingProxyType(steps), MappingProxyType(tols), float(reach),
                       time.perf_counter() - t0, runner.workers, payloads, MappingProxyType(searched))


def _searched_to(arm: Arm, key: str, edge: float, side: int, step: float, n_steps: int) -> float:
    """The farthest of the outward search's steps from ``edge`` that is a physical arm (its search stops at the
    first that is not, :func:`holds_along`); ``edge`` if the first step is not."""
    last = edge
    for k in range(1, n_steps + 1):
        x = edge + side * k * step
        try:
            perturb(arm, None, {key: x})
        except RequestError:
            break
        last = x
    return float(last)
