"""Robustness sweeps: one design checked against many perturbed arms, on Dask.

A controller (or a plan) is designed **once on the nominal model** and
verified against the full FE model of every perturbed arm: the truth varies,
the design does not (``redesign=True`` designs per sample instead, to compare
with gain scheduling).  Each sample's row holds the full-order loop's
stability verdict and the measured move (residual tip vibration, settling,
torque, energy); the summary counts the samples that are not unstable among those that ran
(a failed row is never counted stable; :func:`summarize`), with the Wilson
95 % interval of that fraction, the failed rows apart, and names the worst sample.

This module is the workflow: :func:`make_setup` designs on the nominal model,
:func:`evaluate_sample` checks one perturbed arm, :func:`run_sweep` sends
batches of samples to a Dask cluster and appends every finished row to
``sweep.csv`` at once (resuming from that file: only missing rows are
computed), :func:`summarize` gives the statistics.  A worker that dies has its
batch retried elsewhere by the scheduler; a sample that fails (bad perturbed
value, a design that cannot be made, a diverged simulation) is a row with
``status = "failed"`` and the reason.  Its parts live beside it:

- :mod:`flexctrl.sweep_grammar`: what can vary (:data:`SWEEP_KEYS`), the
  ``--vary`` grammar, the grid and Monte Carlo samples, a sample applied to the arm;
- :mod:`flexctrl.sweep_log`: the resumable row log ``sweep.csv`` and its row format;
- :mod:`flexctrl.sweep_cluster`: the local cluster, the scheduler address and the connection.

Their public names are importable from here too.
"""

from __future__ import annotations

import copyreg
import dataclasses
import io
import math
import os
import pickle
import sys
import time
import uuid
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

import control
import numpy as np

from ._validate import whole_number
from .metrics import move_metrics
from .workflows import anti_windup_vector, scheduled_designs, verification_model, verify_move
from .design import design_controller
from .errors import RequestError
from .fe import FEModel, assemble
from .limits import check_steps
from .modal import ModalResult, modal_analysis
from .model import Arm, ControlSpec, schedule_index
from .nonlinear import simulate_nonlinear
from .planner import plan_move
from .simulation import simulate
from .stability import closed_loop_verdict
from .sweep_cluster import check_scheduler, check_workers, local_cluster, pin_blas, sweep_client
from .sweep_grammar import (MAX_SAMPLES, SWEEP_KEYS, SweepKey, Vary, check_varies, grid_samples, monte_carlo_samples,
                            parse_vary, perturb)
from .sweep_log import METRICS, RowLog, read_rows, sweep_columns, sweep_row_problem
from .torque import TorqueProfile

__all__ = [
    "MAX_SAMPLES",
    "METRICS",
    "Progress",
    "SWEEP_KEYS",
    "RowLog",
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

#: Longest ``reason`` a failed row keeps [characters] (an exception's message can echo whole arrays).
MAX_REASON = 2000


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
    design_arm : Arm or None
        With ``redesign``: the nominal arm as the model file gives it (undamped where it declares no
        ``[damping]``), whose perturbed copies each sample's design is made on, as ``flexctrl control`` designs
        on the file's arm and judges on ``arm`` (``None`` when that is ``arm`` itself).
    anti_windup : tuple of float or None
        Its back-calculation vector, when the spec asks for anti-windup on integral action
        (:func:`flexctrl.workflows.anti_windup_vector`), as ``flexctrl control`` runs it.
    scheduled : tuple of (_Controller, tuple of float or None)
        With the spec's ``schedule``: the design and anti-windup vector of each schedule payload, each made on
        the nominal arm with that tip mass; a sample runs the one of its own payload (a robot knows what it
        grabbed, not its arm's modulus).  Empty without a schedule or with ``redesign``.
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
    design_arm: Arm | None = None
    anti_windup: tuple[float, ...] | None = None
    scheduled: tuple[tuple[_Controller, tuple[float, ...] | None], ...] = ()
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
    # as for flexctrl control: designed on the spec's verification mesh, judged on the arm the spec declares
    # (its verify_damping where the model file has none), the perturbed arms varying that one
    designed_on = verification_model(arm, spec)
    declared = spec.declared_arm(arm)
    design_arm = None if declared == designed_on.arm else designed_on.arm  # equal, not the same object
    arm = declared
    spec = dataclasses.replace(spec, design=design, verify_elements=None)
    controller = anti_windup = None
    scheduled: tuple = ()
    if not redesign and spec.schedule is None:
        controller, anti_windup = _shipped(design_controller(designed_on, spec,
                                                             modal_analysis(designed_on, method="dense")))
    elif not redesign:
        scheduled = tuple(_shipped(d) for d in scheduled_designs(designed_on.arm, spec))
        controller, anti_windup = scheduled[schedule_index(spec.schedule, designed_on.arm.tip_mass)]
    return SweepSetup(design, arm, spec=spec, controller=controller, design_arm=design_arm if redesign else None,
                      anti_windup=anti_windup, scheduled=scheduled, redesign=redesign, nonlinear=nonlinear)


def _shipped(design) -> tuple[_Controller, tuple[float, ...] | None]:
    """A design as a sweep ships it to its workers: the controller's matrices and its anti-windup vector."""
    vector = anti_windup_vector(design)
    return _Controller.of(design.controller), None if vector is None else tuple(vector.tolist())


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
        if setup.design_arm is None:
            design = design_controller(fe, spec, modes)
        else:  # designed on the file's arm so perturbed, judged on the declared one
            design_fe = assemble(perturb(setup.design_arm, spec, values)[0])
            design = design_controller(design_fe, spec, modal_analysis(design_fe, method="dense"))
        controller, anti_windup = design.controller, anti_windup_vector(design)
    else:
        shipped, vector = (setup.scheduled[schedule_index(spec.schedule, arm.tip_mass)] if setup.scheduled
                           else (setup.controller, setup.anti_windup))
        controller = shipped.build(spec.sample_time)
        anti_windup = None if vector is None else np.array(vector)
    verdict = closed_loop_verdict(fe, controller, modes=modes, delay=spec.delay)
    row["stability"], row["max_abs_z"] = verdict.stability, verdict.max_abs_z
    closed, metrics = verify_move(fe, controller, spec, modes, nonlinear=setup.nonlinear, anti_windup=anti_windup)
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
        row["reason"] = f"{type(exc).__name__}: {exc}".replace("\n", " ")[:MAX_REASON]
    return row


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


def _run_batch(payload: bytes, batch: Sequence[tuple[int, Mapping[str, float]]],
               client_pid: int) -> tuple[list[dict], float, float]:
    """A Dask task: evaluate a batch of samples; returns the rows, the wall and the CPU time of the work [s]."""
    pin_blas(client_pid)
    start, cpu = time.perf_counter(), time.process_time()
    setup = pickle.loads(payload)
    rows = [evaluate_sample(setup, i, values) for i, values in batch]
    return rows, time.perf_counter() - start, time.process_time() - cpu


class _Progress:
    """Samples done, rate and ETA on stderr: one updating line on a terminal, else every ~10 %.

    ``what`` and ``unit`` name the run and its items in the line (``sweep: 3/10 samples …``).
    """

    def __init__(self, total: int, done: int, enabled: bool, what: str = "sweep", unit: str = "samples") -> None:
        self.what, self.unit = what, unit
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
        line = (f"{self.what}: {self.done}/{self.total} {self.unit} ({100 * self.done // self.total} %), "
                f"{rate:.3g} {self.unit}/s, ETA {'?' if not math.isfinite(eta) else f'{eta:.0f} s'}")
        print(("\r" + line.ljust(78)) if self.tty else line, end="" if self.tty else "\n", file=sys.stderr,
              flush=True)

    def close(self) -> None:
        if self.enabled and self.tty:
            print(file=sys.stderr, flush=True)


#: The progress line of a run on the cluster, public for the other runs shown as a sweep is (the certificate's arms).
Progress = _Progress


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


def _check_request(samples, out, kind: str, scheduler, workers, batch_size) -> tuple[tuple[str, ...], str | None]:
    """Everything :func:`run_sweep` is given, checked before a file or a process is touched."""
    if not samples:
        raise RequestError("samples = []: expected at least one sample")
    _check_samples(samples)
    if kind not in ("grid", "monte_carlo"):
        raise RequestError(f"kind = {kind!r:.40}: expected 'grid' or 'monte_carlo'")
    if scheduler is not None:
        if workers is not None:
            raise RequestError("--workers: caps the local cluster only; expected no --workers with --scheduler")
        scheduler = check_scheduler(scheduler)
    elif workers is not None:
        check_workers(workers)
    if batch_size is not None:
        whole_number("--batch-size", batch_size, 1, what="a whole number of samples per task >= 1")
    _check_out(Path(out))
    return tuple(samples[0]), scheduler


def _check_samples(samples: Sequence[Mapping[str, float]]) -> None:
    """Every sample names the same known keys, with finite numbers."""
    if len(samples) > MAX_SAMPLES:
        raise RequestError(f"samples: {len(samples)}: expected at most {MAX_SAMPLES} (split the sweep)")
    keys = tuple(samples[0])
    unknown = [k for k in keys if k not in SWEEP_KEYS]
    if not keys or unknown:
        raise RequestError(f"samples[0]: keys {keys!r:.80}: expected one or more of {', '.join(SWEEP_KEYS)}")
    for i, sample in enumerate(samples):
        if tuple(sample) != keys:
            raise RequestError(f"samples[{i}]: keys {tuple(sample)!r:.80}: expected {keys} (as samples[0])")
        for k, v in sample.items():
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)) \
                    or not math.isfinite(v):
                raise RequestError(f"samples[{i}][{k!r}] = {v!r:.40}: expected a finite number")


def _check_out(out: Path) -> None:
    """An output folder that can take ``sweep.csv``: an existing folder, or one that can be created."""
    if out.exists() and not out.is_dir():
        raise RequestError(f"--out {out}: exists and is not a folder")
    existing = next((p for p in [out, *out.absolute().parents] if p.exists()), None)
    if existing is not None and not (existing.is_dir() and os.access(existing, os.W_OK | os.X_OK)):
        raise RequestError(f"--out {out}: cannot write there ({existing} is not a writable folder)")


@dataclass
class _Timing:
    compute: float = 0.0
    compute_cpu: float = 0.0
    engine_wall: float = 0.0
    workers: int = 0
    address: str = "local"


def _compute(setup: SweepSetup, samples, todo: list[int], log: RowLog, scheduler: str | None, workers: int | None,
             batch_size: int | None, bar: _Progress, on_rows: Callable[[int], None] | None) -> _Timing:
    """Send the missing samples to the cluster in batches; append each batch's rows to the log as it finishes."""
    timing = _Timing(address=scheduler or "local")
    payload = _dumps(setup)
    # no more local workers than samples to compute: the rest would only start and wait
    local = min(workers if workers is not None else (os.cpu_count() or 1), len(todo))
    with sweep_client(scheduler, local) as (client, timing.workers, timing.address):
        from distributed import as_completed

        client.run(pin_blas, os.getpid())  # imports flexctrl on every worker before the clock starts
        token = uuid.uuid4().hex[:12]
        engine_start = time.perf_counter()
        bar.restart()
        futures = [client.submit(_run_batch, payload, [(i, samples[i]) for i in batch], os.getpid(), pure=False,
                                 key=f"flexctrl-sweep-{token}-{b}", retries=2)
                   for b, batch in enumerate(_batches(todo, timing.workers, batch_size))]
        for future in as_completed(futures):
            try:
                rows, seconds, cpu_seconds = future.result()
            except Exception as exc:
                raise RuntimeError(f"sweep: a batch failed on every retry ({type(exc).__name__}: {exc}); "
                                   f"{len(log.rows)} rows are in {log.path}: re-run with --resume") from exc
            timing.compute += seconds
            timing.compute_cpu += cpu_seconds
            log.append(rows)
            bar.update(len(rows))
            future.release()
            if on_rows is not None:
                on_rows(len(log.rows))
        timing.engine_wall = time.perf_counter() - engine_start
    return timing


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

    Everything is checked before a file is touched or a process started; the
    log is created (or, with ``resume``, rewritten) only when the first new
    row arrives, so a run that fails before it (a scheduler that does not
    answer, a cluster that cannot start) leaves ``out`` as it was.

    Parameters
    ----------
    setup : SweepSetup
        From :func:`make_setup`.
    samples : sequence of mapping
        ``{key: value}`` per sample id (:func:`grid_samples`, :func:`monte_carlo_samples`):
        the same keys of :data:`SWEEP_KEYS` in every sample, finite numbers.
    out : str or Path
        Output folder.
    kind : {"grid", "monte_carlo"}
        How the samples were made (for the summary and the figure).
    scheduler : str, optional
        Address of an existing Dask scheduler (``tcp://HOST:PORT``, ``tls://HOST:PORT``,
        see :func:`flexctrl.sweep_cluster.check_scheduler`); default: a local
        cluster of single-threaded worker processes, started and closed here.
    workers : int, optional
        Local workers, 1 … 4 per core (default: the number of cores; never
        more than the samples to compute).
    resume : bool
        Keep the valid rows of an existing ``sweep.csv`` and compute only the
        missing ones (a row that is not valid, :func:`flexctrl.sweep_log.sweep_row_problem`,
        is recomputed, with a warning).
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
    RequestError
        No samples or malformed ones, a scheduler address of another form or
        one that does not answer, too many workers, an ``out`` that cannot
        take the file, or a ``sweep.csv`` from another sweep with ``resume``.
    RuntimeError
        A batch that failed on every retry (the rows so far stay in ``sweep.csv``).
    """
    start = time.perf_counter()
    keys, scheduler = _check_request(samples, out, kind, scheduler, workers, batch_size)
    log = RowLog(Path(out) / "sweep.csv", sweep_columns(keys), samples, resume, check=sweep_row_problem)
    if log.dropped:
        line, reason = log.dropped[0]
        warnings.warn(f"{log.path}: {len(log.dropped)} resumed rows not kept, computed again "
                      f"(row {line}: {reason:.160})", stacklevel=2)
    todo = [i for i in range(len(samples)) if i not in log.rows]
    bar = _Progress(len(samples), len(samples) - len(todo), progress)
    timing, complete = _Timing(address=scheduler or "local"), False
    try:
        if todo:
            timing = _compute(setup, samples, todo, log, scheduler, workers, batch_size, bar, on_rows)
        complete = True
    finally:
        bar.close()
        log.close(sort=complete)
    missing = sorted(set(range(len(samples))) - set(log.rows))
    if missing:
        raise RuntimeError(f"sweep: samples {missing[:5]} have no row in {log.path}: re-run with --resume")
    return SweepResult(rows=tuple(log.rows[i] for i in range(len(samples))), keys=keys, design=setup.design,
                       kind=kind, csv_path=log.path, wall_time_s=time.perf_counter() - start, workers=timing.workers,
                       scheduler=timing.address, computed=len(todo), compute_s=timing.compute,
                       compute_cpu_s=timing.compute_cpu, engine_wall_s=timing.engine_wall,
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
    """Stable fraction (Wilson 95 % interval) over the samples that ran, and the worst sample.

    A sample counts as stable unless its full-order loop is ``"unstable"``
    (``"marginal"`` is not unstable).  The fraction is over the rows that ran
    (``n_judged``): a failed row is never counted stable, even when its verdict
    came before the failure (the move it was judged by did not run), but a
    failed row whose loop was found ``"unstable"`` counts as unstable (the
    verdict stands, and an unstable loop's move diverging is the usual way it
    fails: leaving it out would flatter the fraction).  Samples without a
    verdict (failed before it, or plans) are left out.  The worst sample is the
    one with the largest ``max_abs_z`` (plans: the largest residual tip RMS);
    where ``control.sample_time`` varies, the largest ``ln(max_abs_z) / T``,
    the slowest decay in time (``|z| = e^{σT}``: at one rate a longer sample
    has the smaller ``|z|``).

    Returns
    -------
    dict
        ``n_samples``, ``n_failed``, ``n_judged`` (the fraction's denominator), ``n_stable``,
        ``stable_fraction``, ``stable_fraction_ci95``, ``first_failure`` (the reason of the failed row of
        the lowest sample id), ``n_unsettled`` (moves that ran and were still outside their settling band
        at the end of the run), ``worst`` (``{sample, values, metrics}``); ``None`` where not defined.
    """
    judged = [r for r in rows if r.get("stability") and (r["status"] != "failed" or r["stability"] == "unstable")]
    n_stable = sum(r["stability"] != "unstable" for r in judged)
    ci = wilson_interval(n_stable, len(judged))
    score = "residual_tip_rms_m" if design == "plan" else "max_abs_z"
    candidates = [r for r in rows if r.get(score) is not None and math.isfinite(r[score])]
    if score == "max_abs_z" and "control.sample_time" in keys:
        # ln 0 = -inf: a dead-beat loop is the fastest decay there is
        worst = max(candidates, key=lambda r: math.log(r[score]) / r["control.sample_time"] if r[score] > 0
                    else -math.inf, default=None)
    else:
        worst = max(candidates, key=lambda r: r[score], default=None)
    failed = sorted((r for r in rows if r["status"] == "failed"), key=lambda r: r["sample"])
    return {
        "n_samples": len(rows),
        "n_failed": len(failed),
        "n_judged": len(judged),
        "n_stable": n_stable if judged else None,
        "stable_fraction": n_stable / len(judged) if judged else None,
        "stable_fraction_ci95": list(ci) if ci is not None else None,
        "first_failure": failed[0]["reason"] if failed else None,
        # a stable loop need not finish its move: "stable" says nothing of where the arm is at the end
        "n_unsettled": sum(r["status"] == "ok" and r.get("settling_time_s") == math.inf for r in rows),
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
