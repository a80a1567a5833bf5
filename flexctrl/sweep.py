"""Robustness sweeps: one design checked against many perturbed arms, on Dask.

A controller (or a plan) is designed **once on the nominal model** and
verified against the full FE model of every perturbed arm: the truth varies,
the design does not (``redesign=True`` designs per sample instead, to compare
with gain scheduling).  The samples are a grid (:func:`grid_samples`) or
Monte Carlo draws (:func:`monte_carlo_samples`), all made up front from the
specs and the seed, so a result never depends on how the work was scheduled.

:func:`run_sweep` sends batches of samples to a Dask cluster (a local one it
starts and closes, or an existing one by address), appends every finished row
to ``sweep.csv`` at once, and resumes from that file: only missing rows are
computed.  A worker that dies has its batch retried elsewhere by the
scheduler; a sample that fails (bad perturbed value, a design that cannot be
made, a diverged simulation) is a row with ``status = "failed"`` and the reason.

A varied quantity is named by its model-file table and key (:data:`SWEEP_KEYS`):
``arm.tip_mass``, ``arm.youngs_modulus``, ``damping.modal_ratio``,
``mesh.elements``, … or a controller-side one, ``control.sample_time`` (the
controller designed for the nominal period runs at the perturbed one),
``control.torque_max``, ``control.delay`` [samples], ``control.noise_std``.
"""

from __future__ import annotations

import copyreg
import csv
import dataclasses
import io
import itertools
import logging
import math
import os
import pickle
import sys
import time
import uuid
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

import control
import numpy as np

from ._io import atomic_write
from .metrics import move_metrics
from .workflows import verification_model, verify_move
from .design import design_controller
from .fe import FEModel, assemble
from .limits import check_steps
from .modal import ModalResult, modal_analysis
from .model import Arm, ControlSpec, Damping, ModelFileError
from .nonlinear import simulate_nonlinear
from .planner import plan_move
from .simulation import simulate
from .stability import closed_loop_verdict
from .torque import TorqueProfile
from .errors import RequestError

__all__ = [
    "MAX_SAMPLES",
    "METRICS",
    "SWEEP_KEYS",
    "SweepKey",
    "SweepResult",
    "SweepSetup",
    "Vary",
    "check_varies",
    "evaluate_sample",
    "grid_samples",
    "local_cluster",
    "make_setup",
    "monte_carlo_samples",
    "parse_vary",
    "payload_stiffness_sweep",
    "perturb",
    "read_rows",
    "run_sweep",
    "summarize",
    "wilson_interval",
]


@dataclass(frozen=True)
class SweepKey:
    """A quantity a sweep can vary.

    Attributes
    ----------
    name : str
        ``table.key`` as in the model file (``control.*``: the controller side).
    unit : str
        SI unit, for labels.
    integer : bool
        Whole numbers only (grids of whole numbers; no Monte Carlo).
    """

    name: str
    unit: str
    integer: bool = False

    @property
    def controller_side(self) -> bool:
        """A quantity of the control loop, not of the arm."""
        return self.name.startswith("control.")


#: Every key a sweep can vary, by name.
SWEEP_KEYS: Mapping[str, SweepKey] = MappingProxyType({k.name: k for k in (
    SweepKey("arm.length", "m"),
    SweepKey("arm.youngs_modulus", "Pa"),
    SweepKey("arm.second_moment", "m^4"),
    SweepKey("arm.density", "kg/m^3"),
    SweepKey("arm.area", "m^2"),
    SweepKey("arm.hub_inertia", "kg m^2"),
    SweepKey("arm.tip_mass", "kg"),
    SweepKey("arm.tip_inertia", "kg m^2"),
    SweepKey("mesh.elements", "", integer=True),
    SweepKey("mesh.mass_quadrature", "", integer=True),
    SweepKey("damping.modal_ratio", ""),
    SweepKey("control.sample_time", "s"),
    SweepKey("control.torque_max", "N m"),
    SweepKey("control.delay", "samples", integer=True),
    SweepKey("control.noise_std", "sensor units"),
)})

#: Per-sample metrics, the columns of ``sweep.csv`` after the varied values.
METRICS = (
    "stability",
    "max_abs_z",
    "residual_tip_rms_m",
    "residual_tip_peak_m",
    "settling_time_s",
    "peak_torque_nm",
    "final_hub_angle_error_rad",
    "peak_tip_deflection_m",
    "energy_j",
)
_TEXT_COLUMNS = {"status", "reason", "stability"}

# [arm] keys every segment takes, and those of a uniform arm's only segment
_SEGMENT_FIELDS = {"youngs_modulus", "density"}
_UNIFORM_FIELDS = {"length", "second_moment", "area"}

_FORMS = "KEY=LO:HI:N, KEY=LO:HI:N:log, KEY=normal:MEAN:STD or KEY=uniform:LO:HI"

#: Most samples one sweep takes (a row each; ~0.1 core-second each on a 32-element arm).
MAX_SAMPLES = 10**6


def _check_count(n: int, what: str) -> None:
    if n > MAX_SAMPLES:
        raise RequestError(f"sweep: {what} = {n:.3g} samples: expected at most {MAX_SAMPLES} (split the sweep)")


@dataclass(frozen=True)
class Vary:
    """How one key varies: a grid or a distribution.

    Attributes
    ----------
    key : str
        A name in :data:`SWEEP_KEYS`.
    kind : {"linear", "log", "normal", "uniform"}
    a, b : float
        ``LO, HI`` (grids, uniform) or ``MEAN, STD`` (normal).
    n : int or None
        Grid points (grids only).
    """

    key: str
    kind: str
    a: float
    b: float
    n: int | None = None

    @property
    def is_grid(self) -> bool:
        """A grid (else a distribution for Monte Carlo)."""
        return self.kind in ("linear", "log")

    def points(self) -> np.ndarray:
        """The grid's values, shape (n,)."""
        if self.kind == "log":
            values = np.geomspace(self.a, self.b, self.n)
        else:
            values = np.linspace(self.a, self.b, self.n)
        return np.rint(values) if SWEEP_KEYS[self.key].integer else values


def _spec_number(text: str, spec: str, what: str) -> float:
    try:
        value = float(what)
    except ValueError:
        raise RequestError(f"--vary {spec!r}: {text} = {what!r}: expected a number") from None
    if not math.isfinite(value):
        raise RequestError(f"--vary {spec!r}: {text} = {what!r}: expected a finite number")
    return value


def parse_vary(spec: str) -> Vary:
    """Parse one ``--vary`` spec.

    Parameters
    ----------
    spec : str
        ``KEY=LO:HI:N`` (N points, linear), ``KEY=LO:HI:N:log``,
        ``KEY=normal:MEAN:STD`` or ``KEY=uniform:LO:HI``.

    Returns
    -------
    Vary

    Raises
    ------
    ValueError
        Unknown key, non-numeric field, ``LO > HI``, ``N < 1``, ``STD < 0``,
        a log grid through 0, or a non-integral grid of a whole-number key.
    """
    key, sep, rest = spec.partition("=")
    key = key.strip()
    if not sep or not key:
        raise RequestError(f"--vary {spec!r}: expected {_FORMS}")
    if key not in SWEEP_KEYS:
        raise RequestError(f"--vary {spec!r}: unknown key {key!r}: expected one of {', '.join(SWEEP_KEYS)}")
    fields = [f.strip() for f in rest.split(":")]
    if fields[0] in ("normal", "uniform"):
        if len(fields) != 3:
            raise RequestError(f"--vary {spec!r}: expected {key}={fields[0]}:"
                             f"{'MEAN:STD' if fields[0] == 'normal' else 'LO:HI'}")
        names = ("MEAN", "STD") if fields[0] == "normal" else ("LO", "HI")
        a, b = (_spec_number(n, spec, f) for n, f in zip(names, fields[1:]))
        if fields[0] == "normal" and b < 0:
            raise RequestError(f"--vary {spec!r}: STD = {b:g}: expected a standard deviation >= 0")
        if fields[0] == "uniform" and a > b:
            raise RequestError(f"--vary {spec!r}: LO = {a:g} > HI = {b:g}: expected LO <= HI")
        if SWEEP_KEYS[key].integer:
            raise RequestError(f"--vary {spec!r}: {key} takes whole numbers: expected a grid {key}=LO:HI:N")
        return Vary(key, fields[0], a, b)
    if len(fields) not in (3, 4) or (len(fields) == 4 and fields[3] != "log"):
        raise RequestError(f"--vary {spec!r}: expected {_FORMS}")
    lo, hi = (_spec_number(n, spec, f) for n, f in zip(("LO", "HI"), fields[:2]))
    try:
        n = int(fields[2])
    except ValueError:
        raise RequestError(f"--vary {spec!r}: N = {fields[2]!r}: expected a whole number of points >= 1") from None
    if n < 1:
        raise RequestError(f"--vary {spec!r}: N = {n}: expected a whole number of points >= 1")
    if lo > hi:
        raise RequestError(f"--vary {spec!r}: LO = {lo:g} > HI = {hi:g}: expected LO <= HI")
    kind = "log" if len(fields) == 4 else "linear"
    if kind == "log" and lo <= 0:
        raise RequestError(f"--vary {spec!r}: LO = {lo:g}: a log grid expects LO > 0")
    vary = Vary(key, kind, lo, hi, n)
    if SWEEP_KEYS[key].integer:
        raw = np.geomspace(lo, hi, n) if kind == "log" else np.linspace(lo, hi, n)
        if np.any(np.abs(raw - np.rint(raw)) > 1e-9 * np.maximum(1.0, np.abs(raw))):
            raise RequestError(f"--vary {spec!r}: {key} takes whole numbers: expected LO, HI and N that give "
                             f"whole-number points (got {', '.join(f'{v:g}' for v in raw)})")
    return vary


def grid_samples(varies: Sequence[Vary]) -> list[dict[str, float]]:
    """Every combination of the grids' points, the first key varying slowest.

    Parameters
    ----------
    varies : sequence of Vary
        Grids, distinct keys.

    Returns
    -------
    list of dict
        One ``{key: value}`` per sample, in sample-id order.
    """
    _check_count(math.prod(v.n for v in varies), "grid " + " x ".join(str(v.n) for v in varies))
    axes = [v.points().tolist() for v in varies]
    return [dict(zip((v.key for v in varies), combo)) for combo in itertools.product(*axes)]


def monte_carlo_samples(varies: Sequence[Vary], n: int, seed: int) -> list[dict[str, float]]:
    """``n`` independent draws, made up front from ``seed`` (key by key, in order).

    Parameters
    ----------
    varies : sequence of Vary
        Distributions, distinct keys.
    n : int
        Samples, >= 1.
    seed : int
        Seed of :func:`numpy.random.default_rng`.

    Returns
    -------
    list of dict
        One ``{key: value}`` per sample, in sample-id order.
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise RequestError(f"samples = {n!r}: expected a whole number >= 1")
    _check_count(n, "--samples")
    rng = np.random.default_rng(seed)
    columns = {}
    for v in varies:
        columns[v.key] = rng.normal(v.a, v.b, n) if v.kind == "normal" else rng.uniform(v.a, v.b, n)
    return [{k: float(col[i]) for k, col in columns.items()} for i in range(n)]


def perturb(arm: Arm, spec: ControlSpec | None, values: Mapping[str, float]) -> tuple[Arm, ControlSpec | None]:
    """The arm and control spec with some keys set, validated as the model loader validates them.

    Parameters
    ----------
    arm : Arm
        Nominal arm.
    spec : ControlSpec or None
        Nominal control spec (``None`` for a plan: then no ``control.*`` key).
    values : mapping of str to float
        ``{key: value}``, keys from :data:`SWEEP_KEYS`.  ``arm.youngs_modulus``
        and ``arm.density`` set every segment; ``arm.length``,
        ``arm.second_moment``, ``arm.area`` need a uniform arm;
        ``damping.modal_ratio`` replaces the model's damping by that ratio on
        every mode; ``control.sample_time`` also shortens the integration step,
        if need be, to divide the new period.

    Returns
    -------
    arm : Arm
    spec : ControlSpec or None

    Raises
    ------
    ModelFileError
        A value the model file would refuse, or a key that does not apply.
    """
    arm_changes: dict = {}
    segment_changes: dict = {}
    spec_changes: dict = {}
    for key, value in values.items():
        table, name = key.split(".")
        if SWEEP_KEYS[key].integer:
            if value != round(value):
                raise ModelFileError(f"{key} = {value!r}: expected a whole number")
            value = int(round(value))
        if table == "arm" and name in _SEGMENT_FIELDS | _UNIFORM_FIELDS:
            if name in _UNIFORM_FIELDS and len(arm.segments) > 1:
                raise ModelFileError(f"{key}: this arm has {len(arm.segments)} [[segment]] tables: "
                                     "expected a uniform arm (vary arm.youngs_modulus or arm.density instead)")
            segment_changes[name] = value
        elif table in ("arm", "mesh"):
            arm_changes[name] = value
        elif table == "damping":
            arm_changes["damping"] = Damping(modal_ratio=(value,))
        elif spec is None:
            raise ModelFileError(f"{key}: a controller quantity: expected arm.*, mesh.* or damping.* for a plan")
        elif name == "noise_std":
            spec_changes[name] = (value,)
        else:
            spec_changes[name] = value
    if segment_changes:
        arm_changes["segments"] = tuple(dataclasses.replace(s, **segment_changes) for s in arm.segments)
    if arm_changes:
        arm = dataclasses.replace(arm, **arm_changes)
    if spec_changes:
        Ts = spec_changes.get("sample_time")
        if Ts is not None and Ts > 0:
            n_sub = round(Ts / spec.dt)
            if n_sub < 1 or abs(n_sub * spec.dt - Ts) > 1e-9 * Ts:
                spec_changes["dt"] = Ts / math.ceil(Ts / spec.dt - 1e-9)
        spec = dataclasses.replace(spec, **spec_changes)
    return arm, spec


def check_varies(arm: Arm, spec: ControlSpec | None, varies: Sequence[Vary]) -> None:
    """Refuse specs that could not run, before anything starts.

    Every grid point, a uniform distribution's bounds and a normal's mean are
    applied alone to the nominal model (Monte Carlo draws beyond them are
    checked per sample and fail as rows).

    Raises
    ------
    ValueError
        Repeated key, a value the model loader refuses, a key that does not apply.
    """
    seen = set()
    for v in varies:
        if v.key in seen:
            raise RequestError(f"--vary {v.key}: given twice: expected each key once")
        seen.add(v.key)
        probe = v.points().tolist() if v.is_grid else ([v.a] if v.kind == "normal" else [v.a, v.b])
        for value in dict.fromkeys(probe):
            try:
                perturb(arm, spec, {v.key: value})
            except ModelFileError as exc:
                raise RequestError(f"--vary {v.key}: {exc}") from None


# -- one sample ------------------------------------------------------------------

@dataclass(frozen=True)
class _Controller:
    """A discrete controller as plain arrays and labels (a control.StateSpace does not pickle)."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    dt: float
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    states: tuple[str, ...]
    name: str

    @classmethod
    def of(cls, sys_: control.StateSpace) -> _Controller:
        return cls(*(np.asarray(m, dtype=float) for m in (sys_.A, sys_.B, sys_.C, sys_.D)), float(sys_.dt),
                   tuple(sys_.input_labels), tuple(sys_.output_labels), tuple(sys_.state_labels), sys_.name)

    def build(self, dt: float | None = None) -> control.StateSpace:
        """The controller, run at period ``dt`` (default: the one it was designed for)."""
        return control.ss(self.A, self.B, self.C, self.D, self.dt if dt is None else dt, inputs=list(self.inputs),
                          outputs=list(self.outputs), states=list(self.states), name=self.name)


@dataclass(frozen=True)
class SweepSetup:
    """The nominal side of a sweep: what every sample is checked with.

    Attributes
    ----------
    design : {"lqr", "lqg", "plan"}
    arm : Arm
        Nominal arm.
    spec : ControlSpec or None
        Nominal control spec (LQR/LQG).
    controller : _Controller or None
        The controller designed on the nominal model (``None`` with ``redesign``).
    angle : float
        Plan: target hub angle [rad].
    plan_options : mapping
        Plan: keyword arguments of :func:`flexctrl.plan_move`.
    torque : TorqueProfile or None
        Plan: the nominal plan's torque (``None`` with ``redesign``).
    move_time : float
        Plan: the nominal move's duration [s].
    replay_t_end, replay_dt : float
        Plan: replay length and Newmark step [s].
    redesign : bool
        Design (plan) on each perturbed model instead.
    nonlinear : bool
        Run each move on the geometrically nonlinear arm (:mod:`flexctrl.nonlinear`);
        the stability verdict stays that of the loop linearised at rest.
    """

    design: str
    arm: Arm
    spec: ControlSpec | None = None
    controller: _Controller | None = None
    angle: float = 0.0
    plan_options: Mapping = dataclasses.field(default_factory=dict)
    torque: TorqueProfile | None = None
    move_time: float = 0.0
    replay_t_end: float = 0.0
    replay_dt: float = 1e-5
    redesign: bool = False
    nonlinear: bool = False


def _plan(fe: FEModel, modes: ModalResult, angle: float, options: Mapping):
    plan = plan_move(fe, angle, modes=modes, **options)
    if plan.status != "optimal":
        raise RequestError(f"plan: {plan.status} ({plan.solver_status}){': ' + plan.message if plan.message else ''}")
    return plan


def make_setup(arm: Arm, design: str, *, spec: ControlSpec | None = None, angle: float = 0.0,
               plan_options: Mapping | None = None, replay_t_end: float | None = None,
               redesign: bool = False, nonlinear: bool = False) -> SweepSetup:
    """Design (or plan) once on the nominal model.

    Parameters
    ----------
    arm : Arm
        Nominal arm (for LQR/LQG on the spec's ``verify_elements`` mesh, if it names one).
    design : {"lqr", "lqg", "plan"}
    spec : ControlSpec, optional
        LQR/LQG: the design and its move.
    angle : float
        Plan: target hub angle [rad].
    plan_options : mapping, optional
        Plan: keyword arguments of :func:`flexctrl.plan_move` (``final_time``, ``torque_max``, …).
    replay_t_end : float, optional
        Plan: replay length [s] (default: the nominal move + 2 s).
    redesign : bool
        Leave the design to each sample.
    nonlinear : bool
        Moves on the geometrically nonlinear arm (plans replayed at 1e-4 s, as ``flexctrl plan --nonlinear``).

    Returns
    -------
    SweepSetup

    Raises
    ------
    ValueError
        A design that cannot be made, or a plan that is not optimal, on the nominal model.
    """
    if design not in ("lqr", "lqg", "plan"):
        raise RequestError(f"design = {design!r}: expected 'lqr', 'lqg' or 'plan'")
    if design == "plan":
        options = dict(plan_options or {})
        fe = assemble(arm)
        plan = _plan(fe, modal_analysis(fe, method="dense"), angle, options)
        T = plan.final_time_s
        # nonlinear replays at 1e-4 s: 10x fewer implicit steps (as flexctrl plan --nonlinear)
        replay_dt = 1e-4 if nonlinear else 1e-5
        replay_t_end = replay_t_end if replay_t_end is not None else T + 2.0
        check_steps(replay_t_end, replay_dt, rows=4, dt_name="replay dt", t_end_name="replay t_end")
        return SweepSetup("plan", arm, angle=float(angle), plan_options=options,
                          torque=None if redesign else plan.profile(), move_time=T, replay_t_end=replay_t_end,
                          replay_dt=replay_dt, redesign=redesign, nonlinear=nonlinear)
    if spec is None:
        raise RequestError(f"design = {design!r}: expected a ControlSpec")
    # the nominal model is the spec's verification mesh, as for flexctrl control
    arm = verification_model(arm, spec).arm
    spec = dataclasses.replace(spec, design=design, verify_elements=None)
    controller = None
    if not redesign:
        fe = assemble(arm)
        controller = _Controller.of(design_controller(fe, spec, modal_analysis(fe, method="dense")).controller)
    return SweepSetup(design, arm, spec=spec, controller=controller, redesign=redesign, nonlinear=nonlinear)


def _row_metrics(metrics: Mapping[str, float], target: float) -> dict:
    out = {k: metrics[k] for k in ("residual_tip_rms_m", "residual_tip_peak_m", "settling_time_s", "peak_torque_nm",
                                   "peak_tip_deflection_m", "energy_j")}
    out["final_hub_angle_error_rad"] = metrics["final_hub_angle_rad"] - target
    return out


def _require_finite(y: Mapping[str, np.ndarray], metrics: Mapping[str, float], context: str) -> None:
    """A response that overflowed is a divergence, not a result (an unsettled move may have inf settling time)."""
    bad = [k for k, v in y.items() if not np.all(np.isfinite(v))]
    bad += [k for k, v in metrics.items() if k != "settling_time_s" and not math.isfinite(v)]
    if bad:
        raise FloatingPointError(f"diverged: non-finite {', '.join(bad)}{context}")


def _evaluate(setup: SweepSetup, values: Mapping[str, float], row: dict) -> None:
    """Fill ``row`` with the metrics, the verdict first (it stays in the row if the simulation then fails)."""
    arm, spec = perturb(setup.arm, setup.spec, values)
    fe = assemble(arm)
    if setup.design == "plan":
        # a nonlinear replay of a fixed plan needs no modes of the perturbed arm
        modes = modal_analysis(fe, method="dense") if setup.redesign or not setup.nonlinear else None
        torque = setup.torque if not setup.redesign else _plan(fe, modes, setup.angle, setup.plan_options).profile()
        T = setup.move_time if not setup.redesign else torque.duration
        outputs = ["tip_position", "hub_angle", "tip_deflection"]
        if setup.nonlinear:
            r = simulate_nonlinear(fe, torque, setup.replay_t_end, setup.replay_dt, outputs=outputs, linearity=False)
        else:
            r = simulate(fe, torque, setup.replay_t_end, setup.replay_dt, modes=modes, outputs=outputs)
        metrics = move_metrics(r.t, r.y, r.u, setup.angle, arm.length, T)
        _require_finite(r.y, metrics, "")
        row.update(_row_metrics(metrics, setup.angle))
        return
    modes = modal_analysis(fe, method="dense")
    if setup.redesign:
        controller = design_controller(fe, spec, modes).controller
    else:
        controller = setup.controller.build(spec.sample_time)
    verdict = closed_loop_verdict(fe, controller, modes=modes, delay=spec.delay)
    row["stability"], row["max_abs_z"] = verdict.stability, verdict.max_abs_z
    closed, metrics = verify_move(fe, controller, spec, modes, nonlinear=setup.nonlinear)
    _require_finite(closed.y, metrics, f" (full-order max |z| = {row['max_abs_z']:.6g})")
    row.update(_row_metrics(metrics, spec.target))


def evaluate_sample(setup: SweepSetup, sample: int, values: Mapping[str, float]) -> dict:
    """One row of ``sweep.csv``: the design checked on one perturbed full model.

    Parameters
    ----------
    setup : SweepSetup
    sample : int
        Sample id.
    values : mapping of str to float
        The varied values.

    Returns
    -------
    dict
        ``sample``, ``status`` (``"ok"`` or ``"failed"``), ``reason``, the
        values, and :data:`METRICS` (``None`` where not measured; a failed
        sample keeps its verdict if it got that far):
        ``stability`` of the full-order loop and its ``max_abs_z``, residual
        tip RMS and peak after the move [m], settling time [s], peak torque
        [N m], final hub-angle error [rad], peak tip deflection [m], energy [J].
    """
    row = {"sample": int(sample), "status": "ok", "reason": "", **{k: float(v) for k, v in values.items()},
           **dict.fromkeys(METRICS)}
    try:
        with np.errstate(all="ignore"):
            _evaluate(setup, values, row)
    except Exception as exc:  # every failure is a row, never a lost sample
        row["status"] = "failed"
        row["reason"] = f"{type(exc).__name__}: {exc}".replace("\n", " ")
    return row


# -- the file ----------------------------------------------------------------------

def _columns(keys: Sequence[str]) -> list[str]:
    return ["sample", "status", "reason", *keys, *METRICS]


def _cell(value) -> str:
    if value is None:
        return ""
    return repr(float(value)) if isinstance(value, (float, np.floating)) else str(value)


def _parse(row: Mapping[str, str]) -> dict:
    out = {}
    for k, v in row.items():
        if k == "sample":
            out[k] = int(v)
        elif k in _TEXT_COLUMNS:
            out[k] = v or (None if k == "stability" else "")
        else:
            out[k] = float(v) if v != "" else None
    return out


def read_rows(path: str | Path) -> tuple[list[str], list[dict]]:
    """Read ``sweep.csv``: its columns, and its complete rows (a cut-off last line is dropped).

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    columns : list of str
    rows : list of dict
        Typed values (``None`` for empty cells), in file order.
    """
    text = Path(path).read_text()
    lines = text.splitlines(keepends=True)
    if lines and not lines[-1].endswith("\n"):
        lines = lines[:-1]  # a row cut off by a crash
    reader = csv.reader(lines)
    columns = next(reader, None)
    if columns is None:
        return [], []
    rows = []
    for cells in reader:
        if len(cells) != len(columns):
            continue
        try:
            rows.append(_parse(dict(zip(columns, cells))))
        except ValueError:
            continue
    return columns, rows


class _RowLog:
    """``sweep.csv`` open for appending: one flushed line per finished sample."""

    def __init__(self, path: Path, columns: list[str], samples: Sequence[Mapping[str, float]], resume: bool) -> None:
        self.path = path
        self.columns = columns
        self.rows: dict[int, dict] = {}
        path.parent.mkdir(parents=True, exist_ok=True)
        if resume and path.is_file():
            found, rows = read_rows(path)
            if found and found != columns:
                raise RequestError(f"{path}: columns {', '.join(found)}: expected {', '.join(columns)} "
                                 "(written by another sweep; remove it or drop --resume)")
            for row in rows:
                i = row["sample"]
                if not 0 <= i < len(samples):
                    raise RequestError(f"{path}: sample {i}: expected ids 0..{len(samples) - 1} "
                                     "(written by another sweep; remove it or drop --resume)")
                for key, value in samples[i].items():
                    if row[key] != float(value):
                        raise RequestError(f"{path}: sample {i}: {key} = {row[key]!r}, this sweep has {value!r} "
                                         "(written by another sweep; remove it or drop --resume)")
                self.rows.setdefault(i, row)
            # rewrite what was complete, dropping a line cut off by the crash, then append
            self._rewrite()
            self.file = path.open("a", newline="")
        else:
            self.file = path.open("w", newline="")
            self.file.write(",".join(columns) + "\n")
            self.file.flush()
        self.writer = csv.writer(self.file, lineterminator="\n")

    def _rewrite(self) -> None:
        def write(tmp: str) -> None:
            with open(tmp, "w", newline="") as f:
                w = csv.writer(f, lineterminator="\n")
                w.writerow(self.columns)
                for i in sorted(self.rows):
                    w.writerow([_cell(self.rows[i][c]) for c in self.columns])
        atomic_write(self.path, write)

    def append(self, rows: Sequence[dict]) -> None:
        for row in rows:
            if row["sample"] in self.rows:
                continue  # a retried batch: the first result stands
            self.rows[row["sample"]] = row
            self.writer.writerow([_cell(row[c]) for c in self.columns])
        self.file.flush()
        os.fsync(self.file.fileno())

    def close(self, sort: bool) -> None:
        self.file.close()
        if sort:
            self._rewrite()


# -- the engine ----------------------------------------------------------------------

def _mapping_proxy(d: dict) -> MappingProxyType:
    return MappingProxyType(d)


def _dumps(obj) -> bytes:
    """Pickle the frozen parameter dataclasses (their read-only mappings as plain dicts)."""
    buf = io.BytesIO()
    pickler = pickle.Pickler(buf, protocol=pickle.HIGHEST_PROTOCOL)
    pickler.dispatch_table = {**copyreg.dispatch_table, MappingProxyType: lambda m: (_mapping_proxy, (dict(m),))}
    pickler.dump(obj)
    return buf.getvalue()


_BLAS_PINNED = False


def _pin_blas(client_pid: int) -> None:
    """One BLAS thread in this worker process (the nanny's environment already asks for it; threadpoolctl enforces it).

    Not in the caller's own process (a threaded in-process cluster): its BLAS is its business.
    """
    global _BLAS_PINNED
    if _BLAS_PINNED or os.getpid() == client_pid:
        return
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # optional: OMP/OPENBLAS/MKL_NUM_THREADS=1 are set before the worker starts
        pass
    else:
        threadpool_limits(limits=1)
    _BLAS_PINNED = True


def _run_batch(payload: bytes, batch: Sequence[tuple[int, Mapping[str, float]]],
               client_pid: int) -> tuple[list[dict], float, float]:
    """A Dask task: evaluate a batch of samples; returns the rows, the wall and the CPU time of the work [s]."""
    _pin_blas(client_pid)
    start, cpu = time.perf_counter(), time.process_time()
    setup = pickle.loads(payload)
    rows = [evaluate_sample(setup, i, values) for i, values in batch]
    return rows, time.perf_counter() - start, time.process_time() - cpu


class _Progress:
    """Samples done, rate and ETA on stderr: one updating line on a terminal, else every ~10 %."""

    def __init__(self, total: int, done: int, enabled: bool) -> None:
        self.total, self.done, self.start_done = total, done, done
        self.enabled = enabled and total > 0
        self.tty = sys.stderr.isatty()
        self.start = time.perf_counter()
        self.last = 0.0
        self.next_line = done + max(1, total // 10)

    def restart(self) -> None:
        """Measure the rate from now (after the cluster has started)."""
        self.start = time.perf_counter()

    def update(self, n: int) -> None:
        self.done += n
        if not self.enabled:
            return
        now = time.perf_counter()
        if self.tty and now - self.last < 0.2 and self.done < self.total:
            return
        if not self.tty and self.done < self.next_line and self.done < self.total:
            return
        self.last = now
        self.next_line = self.done + max(1, self.total // 10)
        rate = (self.done - self.start_done) / max(now - self.start, 1e-9)
        eta = (self.total - self.done) / rate if rate > 0 else math.inf
        line = (f"sweep: {self.done}/{self.total} samples ({100 * self.done // self.total} %), "
                f"{rate:.3g} samples/s, ETA {'?' if not math.isfinite(eta) else f'{eta:.0f} s'}")
        print(("\r" + line.ljust(78)) if self.tty else line, end="" if self.tty else "\n", file=sys.stderr,
              flush=True)

    def close(self) -> None:
        if self.enabled and self.tty:
            print(file=sys.stderr, flush=True)


def local_cluster(workers: int, processes: bool = True):
    """A ``distributed.LocalCluster`` on 127.0.0.1: ``workers`` single-threaded worker processes, no dashboard.

    Parameters
    ----------
    workers : int
        Worker processes, >= 1 (each with one thread and, through its nanny,
        ``OMP/OPENBLAS/MKL_NUM_THREADS=1`` set before numpy loads).
    processes : bool
        ``False``: worker threads in this process instead (no start-up cost; for small sweeps).

    Returns
    -------
    distributed.LocalCluster
        Close it (or use it as a context manager).
    """
    import dask
    from distributed import LocalCluster

    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise RequestError(f"workers = {workers!r}: expected a whole number >= 1")
    # Dask's nannies start workers with MALLOC_TRIM_THRESHOLD_=65536, which makes glibc hand every freed
    # array back to the OS: each sample's many mid-sized numpy temporaries then cost 20 % more (measured:
    # 45.8 against 37.8 ms per 32-element sample in one process). A sweep's memory is small and steady.
    with dask.config.set({"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}):
        # the scheduler's HTTP endpoint would otherwise try port 8787 (and warn when another cluster has it)
        return LocalCluster(n_workers=workers, threads_per_worker=1, processes=processes, host="127.0.0.1",
                            protocol="tcp://", dashboard_address=None,
                            scheduler_kwargs={"dashboard_address": "127.0.0.1:0"}, silence_logs=logging.ERROR)


@contextmanager
def _client(scheduler: str | None, workers: int | None) -> Iterator[tuple[object, int, str]]:
    """A Dask client on ``scheduler``, or on a local cluster of single-threaded worker processes."""
    from distributed import Client

    if scheduler is not None:
        if workers is not None:
            raise RequestError("--workers: caps the local cluster only; expected no --workers with --scheduler")
        try:
            client = Client(scheduler)  # waits distributed.comm.timeouts.connect (30 s by default)
        except OSError as exc:
            raise RequestError(f"--scheduler {scheduler!r}: cannot connect: {exc}") from None
        try:
            client.wait_for_workers(1, timeout=60)
            yield client, len(client.scheduler_info()["workers"]), scheduler
        finally:
            client.close()
        return
    n = workers if workers is not None else (os.cpu_count() or 1)
    cluster = local_cluster(n)
    try:
        client = Client(cluster)
        try:
            yield client, n, "local"
        finally:
            client.close()
    finally:
        cluster.close()


@dataclass(frozen=True, eq=False)
class SweepResult:
    """A finished sweep.

    Attributes
    ----------
    rows : tuple of dict
        One per sample, by sample id (see :func:`evaluate_sample`).
    keys : tuple of str
        The varied keys.
    design : str
    kind : {"grid", "monte_carlo"}
    csv_path : Path
    wall_time_s : float
        Whole run, cluster start included [s].
    workers : int
    scheduler : str
        ``"local"`` or the address.
    computed : int
        Samples computed in this run (the others were resumed).
    compute_s : float
        Sum of the batches' compute times on the workers (wall clock) [s].
    compute_cpu_s : float
        The same in CPU time of the worker processes [s] (below ``compute_s`` when cores are shared).
    engine_wall_s : float
        From the first batch sent to the last row written [s].
    referee : {"linear", "nonlinear"}
        The model the moves ran on.
    """

    rows: tuple[dict, ...]
    keys: tuple[str, ...]
    design: str
    kind: str
    csv_path: Path
    wall_time_s: float
    workers: int
    scheduler: str
    computed: int
    compute_s: float
    compute_cpu_s: float
    engine_wall_s: float
    referee: str = "linear"

    @property
    def engine_overhead(self) -> float | None:
        """Worker time not spent computing, relative to the compute: ``(wall · workers − compute) / compute``."""
        if self.computed == 0 or self.compute_s <= 0:
            return None
        return (self.engine_wall_s * self.workers - self.compute_s) / self.compute_s

    def summary(self) -> dict:
        """The ``flexctrl sweep --json`` object (strict JSON: ``None``, never NaN)."""
        return {**summarize(self.rows, self.keys, self.design), "wall_time_s": self.wall_time_s,
                "workers": self.workers, "scheduler": self.scheduler, "referee": self.referee, "computed": self.computed,
                "compute_s": self.compute_s, "compute_cpu_s": self.compute_cpu_s, "engine_overhead": _finite(self.engine_overhead)}


def _batches(todo: Sequence[int], workers: int, batch_size: int | None) -> list[list[int]]:
    if batch_size is None:
        # ~8 batches per worker balance the tail; at <= 10 samples a batch rows still arrive steadily
        batch_size = min(10, max(1, math.ceil(len(todo) / (8 * workers))))
    return [list(todo[i:i + batch_size]) for i in range(0, len(todo), batch_size)]


def run_sweep(
    setup: SweepSetup,
    samples: Sequence[Mapping[str, float]],
    out: str | Path,
    *,
    kind: str = "grid",
    scheduler: str | None = None,
    workers: int | None = None,
    resume: bool = False,
    batch_size: int | None = None,
    progress: bool = True,
    on_rows: Callable[[int], None] | None = None,
) -> SweepResult:
    """Evaluate every sample on a Dask cluster, appending rows to ``out/sweep.csv`` as they finish.

    Parameters
    ----------
    setup : SweepSetup
        From :func:`make_setup`.
    samples : sequence of mapping
        ``{key: value}`` per sample id (:func:`grid_samples`, :func:`monte_carlo_samples`).
    out : str or Path
        Output folder.
    kind : {"grid", "monte_carlo"}
        How the samples were made (for the summary and the figure).
    scheduler : str, optional
        Address of an existing Dask scheduler (``tcp://HOST:PORT``); default:
        a local cluster, one single-threaded worker process per core, started
        and closed here.
    workers : int, optional
        Local workers (default: the number of cores).
    resume : bool
        Keep the complete rows of an existing ``sweep.csv`` and compute only the missing ones.
    batch_size : int, optional
        Samples per task (default: about 8 tasks per worker, at most 10 samples each).
    progress : bool
        Progress bar on stderr.
    on_rows : callable, optional
        Called with the number of rows written so far after each batch.

    Returns
    -------
    SweepResult
        Rows sorted by sample id; ``sweep.csv`` is rewritten so, atomically, at the end.

    Raises
    ------
    ValueError
        No samples, an unreachable scheduler, or a ``sweep.csv`` from another sweep with ``resume``.
    RuntimeError
        A batch that failed on every retry (the rows so far stay in ``sweep.csv``).
    """
    start = time.perf_counter()
    if not samples:
        raise RequestError("samples = []: expected at least one sample")
    keys = tuple(samples[0])
    log = _RowLog(Path(out) / "sweep.csv", _columns(keys), samples, resume)
    todo = [i for i in range(len(samples)) if i not in log.rows]
    compute = compute_cpu = engine_wall = 0.0
    n_workers, address = 0, scheduler or "local"
    bar = _Progress(len(samples), len(samples) - len(todo), progress)
    complete = False
    try:
        if todo:
            payload = _dumps(setup)
            with _client(scheduler, workers) as (client, n_workers, address):
                from distributed import as_completed

                client.run(_pin_blas, os.getpid())  # imports flexctrl on every worker before the clock starts
                token = uuid.uuid4().hex[:12]
                engine_start = time.perf_counter()
                bar.restart()
                futures = [client.submit(_run_batch, payload, [(i, samples[i]) for i in batch], os.getpid(), pure=False,
                                         key=f"flexctrl-sweep-{token}-{b}", retries=2)
                           for b, batch in enumerate(_batches(todo, n_workers, batch_size))]
                for future in as_completed(futures):
                    try:
                        rows, seconds, cpu_seconds = future.result()
                    except Exception as exc:
                        raise RuntimeError(f"sweep: a batch failed on every retry ({type(exc).__name__}: {exc}); "
                                           f"{len(log.rows)} rows are in {log.path}: re-run with --resume") from exc
                    compute += seconds
                    compute_cpu += cpu_seconds
                    log.append(rows)
                    bar.update(len(rows))
                    future.release()
                    if on_rows is not None:
                        on_rows(len(log.rows))
                engine_wall = time.perf_counter() - engine_start
        complete = True
    finally:
        bar.close()
        log.close(sort=complete)
    missing = sorted(set(range(len(samples))) - set(log.rows))
    if missing:
        raise RuntimeError(f"sweep: samples {missing[:5]} have no row in {log.path}: re-run with --resume")
    return SweepResult(rows=tuple(log.rows[i] for i in range(len(samples))), keys=keys, design=setup.design,
                       kind=kind, csv_path=log.path, wall_time_s=time.perf_counter() - start, workers=n_workers,
                       scheduler=address, computed=len(todo), compute_s=compute, compute_cpu_s=compute_cpu,
                       engine_wall_s=engine_wall,
                       referee="nonlinear" if setup.nonlinear else "linear")


# -- the summary ---------------------------------------------------------------------

def wilson_interval(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float] | None:
    """Wilson score interval of a binomial proportion ``k / n`` (default 95 %).

    Parameters
    ----------
    k, n : int
        Successes and trials, ``0 <= k <= n``.
    z : float
        Normal quantile (1.96 for 95 %).

    Returns
    -------
    (low, high) or None
        ``None`` when ``n = 0``.
    """
    if n == 0:
        return None
    p = k / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return max(0.0, centre - half), min(1.0, centre + half)


def _finite(x):
    return float(x) if x is not None and math.isfinite(x) else None


def summarize(rows: Sequence[Mapping], keys: Sequence[str], design: str) -> dict:
    """Stable fraction (Wilson 95 % interval) and the worst sample.

    A sample counts as stable unless its full-order loop is ``"unstable"``
    (``"marginal"`` is not unstable); samples without a verdict (failed before
    it, or plans) are left out of the fraction.  The worst sample is the one
    with the largest ``max_abs_z`` (plans: the largest residual tip RMS).

    Returns
    -------
    dict
        ``n_samples``, ``n_failed``, ``n_stable``, ``stable_fraction``,
        ``stable_fraction_ci95``, ``worst`` (``{sample, values, metrics}``);
        ``None`` where not defined.
    """
    judged = [r for r in rows if r.get("stability")]
    n_stable = sum(r["stability"] != "unstable" for r in judged)
    ci = wilson_interval(n_stable, len(judged))
    score = "residual_tip_rms_m" if design == "plan" else "max_abs_z"
    candidates = [r for r in rows if r.get(score) is not None and math.isfinite(r[score])]
    worst = max(candidates, key=lambda r: r[score]) if candidates else None
    return {
        "n_samples": len(rows),
        "n_failed": sum(r["status"] == "failed" for r in rows),
        "n_stable": n_stable if judged else None,
        "stable_fraction": n_stable / len(judged) if judged else None,
        "stable_fraction_ci95": list(ci) if ci is not None else None,
        "worst": None if worst is None else {
            "sample": worst["sample"],
            "values": {k: worst[k] for k in keys},
            "metrics": {m: (worst[m] if m == "stability" else _finite(worst[m])) for m in METRICS},
        },
    }


def payload_stiffness_sweep(arm: Arm, spec: ControlSpec, out: str | Path, *, payloads: int = 5, stiffnesses: int = 3,
                            progress: bool = False) -> SweepResult:
    """The demo's sweep: a controller designed once, on payloads up to the beam's mass × Young's modulus ±10 %.

    It runs on a one-thread Dask worker inside this process: for 15 samples, starting worker
    processes (each importing flexctrl) would cost more than the sweep.

    Parameters
    ----------
    arm : Arm
        Nominal arm (uniform Young's modulus: ``arm.youngs_modulus`` sets every segment).
    spec : ControlSpec
        The design (LQR/LQG) and its move.
    out : str or Path
        Folder for ``sweep.csv`` and ``sweep.png``.
    payloads, stiffnesses : int
        Grid points of ``arm.tip_mass`` (0 … the beam's mass) and ``arm.youngs_modulus`` (0.9 … 1.1 × nominal).
    progress : bool

    Returns
    -------
    SweepResult
    """
    from .plots import plot_sweep

    E = arm.segments[0].youngs_modulus
    varies = [Vary("arm.tip_mass", "linear", 0.0, arm.mass, payloads),
              Vary("arm.youngs_modulus", "linear", 0.9 * E, 1.1 * E, stiffnesses)]
    check_varies(arm, spec, varies)
    with local_cluster(1, processes=False) as cluster:
        result = run_sweep(make_setup(arm, spec.design, spec=spec), grid_samples(varies), out,
                           scheduler=cluster.scheduler_address, progress=progress)
    plot_sweep(result, Path(out) / "sweep.png")
    return result
