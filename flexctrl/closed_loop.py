"""The sampled-data closed loop: a discrete controller driving the full FE model through a zero-order hold.

:func:`simulate_closed_loop` runs a discrete controller (any
:class:`control.StateSpace` with ``dt`` = the sample time, output ``torque``,
or a :class:`SampledController` such as an MPC) against a :class:`SampledPlant`
— the *full* FE model integrated by Newmark at a finer step, or the nonlinear
arm: the
controller reads its inputs by name at its own rate — FE outputs
(``hub_angle``, ``root_moment``, ``tip_acceleration``, …) or modal states of
the full model (``rigid_angle``, ``eta_k``, ``*_rate``) for state feedback —
with optional seeded sensor noise and measurement delay, and its command is
saturated and held (zero-order hold).  Each switch restarts the scheme from
the acceleration just after it, so the held torque is integrated as the
constant it is.  A ``target`` input, if the controller has one, gets the
target angle.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import Protocol, runtime_checkable

import control
import numpy as np
import scipy.linalg as la

from ._validate import expect_type, finite_array, positive_number, whole_number
from .errors import RequestError
from .fe import OUTPUTS, FEModel
from .limits import check_steps
from .modal import ModalResult, modal_analysis
from .newmark import ModalPropagator
from .nonlinear import ClosedLoopPlant
from .plant import modal_state, output_row
from .simulation import zoh_free_mode

__all__ = ["ClosedLoopResult", "PlantSwitch", "SampledController", "SampledPlant", "SwitchState",
           "simulate_closed_loop", "simulate_switched_loop"]


@runtime_checkable
class SampledController(Protocol):
    """A discrete controller that is not one linear system (an MPC solving a QP per sample), as the loop steps it.

    A :class:`control.StateSpace` is the other kind the loop runs.  ``input_labels`` name what it reads
    (plant outputs or modal states, as for a linear controller) and may include ``"target"``; the loop
    passes the measured ones, in that order without ``target``, and the target angle.
    """

    #: Sample time [s].
    dt: float
    #: What it reads, by name.
    input_labels: Sequence[str]

    def reset(self) -> None:
        """Back to rest before a run (the loop calls it once)."""

    def step(self, readings: np.ndarray, target: float) -> float:
        """One sample: the measured inputs (n_in,) and the target [rad] → the torque it commands [N m]."""


class SampledPlant(Protocol):
    """What the sampled-data loop drives: a plant under a torque held between controller samples.

    :class:`flexctrl.ModalPropagator` (the linear FE model, every mode, exact
    or Newmark steps) and :class:`flexctrl.nonlinear.ClosedLoopPlant` (the
    geometrically nonlinear arm) implement it.  The plant's readable rows are
    the rows of the weight matrix ``W`` it was built with (outputs to record,
    then the controller's measured inputs).
    """

    #: The plant offers :meth:`ModalPropagator.block_tables` and :meth:`ModalPropagator.held_state`, so the
    #: loop may advance a block of samples in a few matrix products (a linear plant only).
    supports_blocks: bool

    def output(self) -> np.ndarray:
        """Every row of ``W`` at the current state, shape (n_rows,)."""

    def run_held(self, n_samples: int, n_steps: int, rows: np.ndarray,
                 decide: Callable[[int, np.ndarray], float], keep_states: bool = False) -> tuple:
        """``n_samples`` times: read ``rows``, ``u = decide(sample, reading)``, hold ``u`` for ``n_steps`` steps.

        Returns ``(histories, free histories, applied torques (n_samples,), …)``: what :meth:`held_outputs`
        turns into the rows after every step; with ``keep_states`` also the states for the energy balance.
        """

    def held_outputs(self, z_hist, free_hist, applied_hist: np.ndarray, n_steps: int) -> np.ndarray:
        """The rows after every step of a :meth:`run_held`, shape (n_rows, n_samples n_steps)."""

    @property
    def extra_outputs(self) -> Mapping[str, np.ndarray]:
        """Histories beyond ``W``'s rows after a :meth:`run_held`, shape (n_t,) each (the nonlinear tip's x, y)."""

    @property
    def elastic_slope_max(self) -> float | None:
        """Largest elastic slope over the run [rad], where the plant's validity depends on it (None: no limit)."""


@dataclass(frozen=True, eq=False)
class ClosedLoopResult:
    """Histories of a closed-loop run (time is the last axis).

    Attributes
    ----------
    t : ndarray, shape (n_t,)
        Integration grid [s].
    u : ndarray, shape (n_t,)
        Applied (saturated) torque, held from each sample [N m].
    u_command : ndarray, shape (n_t,)
        The controller's unsaturated command [N m].
    y : mapping of str to ndarray, shape (n_t,)
        The FE model's outputs (:data:`flexctrl.OUTPUTS`).
    rigid_angle : ndarray, shape (n_t,)
        A rigid arm (``I_O φ̈ = τ``) under the same applied torque [rad].
    energy : mapping of str to ndarray, shape (n_s,), or None
        With ``energy=True``: ``kinetic``, ``strain``, ``work`` (by the torque
        on the shaft angle) and ``dissipated`` [J] at the controller samples.
    t_sample : ndarray, shape (n_s,)
        Controller sample times [s].
    measurements : ndarray, shape (n_in, n_s)
        What the controller read (noisy, delayed), inputs in ``input_names`` order.
    controller_states : ndarray, shape (n_xc, n_s)
        Controller state at each sample (observer estimates for an LQG).
    input_names : tuple of str
        The controller's measured inputs.
    target : float
        Target hub angle [rad].
    sample_time, dt : float
        Controller period and integration step [s].
    wall_time_s : float
        Wall-clock time of the loop [s].
    elastic_slope_max : float or None
        Largest elastic slope of the run [rad], measured on the nonlinear arm (None on the linear model).
    """

    t: np.ndarray
    u: np.ndarray
    u_command: np.ndarray
    y: Mapping[str, np.ndarray]
    rigid_angle: np.ndarray
    energy: Mapping[str, np.ndarray] | None
    t_sample: np.ndarray
    measurements: np.ndarray
    controller_states: np.ndarray
    input_names: tuple[str, ...]
    target: float
    sample_time: float
    dt: float
    wall_time_s: float
    elastic_slope_max: float | None = None

    def table(self) -> dict[str, np.ndarray]:
        """Columns of ``response.csv``: the open-loop columns plus ``torque_command``."""
        return {"t": self.t, "torque": self.u, **self.y, "rigid_angle": self.rigid_angle,
                "torque_command": self.u_command}


def _modal_state_row(name: str, fe: FEModel, modes: ModalResult) -> tuple[np.ndarray, int] | None:
    """Weights on the full model's modes that read a modal state of the plant (:func:`flexctrl.plant.modal_state`)."""
    state = modal_state(name)
    if state is None or state[0] >= modes.omega.size:
        return None
    mode, order = state
    w = np.zeros(modes.omega.size)
    w[mode] = 1 / np.sqrt(fe.hub_axis_inertia) if mode == 0 else 1.0
    return w, order


def _input_weights(names: Sequence[str], fe: FEModel, modes: ModalResult) -> np.ndarray:
    W = np.zeros((len(names), 3, modes.omega.size))
    for i, name in enumerate(names):
        state = _modal_state_row(name, fe, modes)
        if state is not None:
            W[i, state[1]] = state[0]
            continue
        try:
            row, order = output_row(fe, name)
        except KeyError:
            raise RequestError(
                f"controller input {name!r}: expected an FE output, a modal state (rigid_angle, eta_k, *_rate) "
                "or 'target'"
            ) from None
        W[i, order] = row @ modes.shapes  # the recurrence state is (d, v, a): order picks the column
    return W


def simulate_closed_loop(
    fe: FEModel,
    controller: control.StateSpace,
    t_end: float,
    dt: float,
    *,
    target: float = 0.0,
    torque_max: float | None = None,
    sensor_noise: float | Sequence[float] | None = None,
    delay: int = 0,
    seed: int = 0,
    feedforward: np.ndarray | None = None,
    reference: np.ndarray | None = None,
    modes: ModalResult | None = None,
    scheme: str = "newmark",
    energy: bool = False,
    progress: bool = False,
    nonlinear: bool = False,
    outputs: Sequence[str] = OUTPUTS,
    anti_windup: np.ndarray | None = None,
) -> ClosedLoopResult:
    """Run a discrete controller in closed loop with the full FE model.

    Parameters
    ----------
    fe : FEModel
        The full model (its complete modal basis is used).
    controller : control.StateSpace or SampledController
        Discrete (``dt`` = sample time, a multiple of ``dt`` here), one output
        ``torque`` [N m]; inputs by name (see the module docstring).  A
        :class:`SampledController` (an MPC) is stepped sample by sample; it
        handles its own limits (no ``anti_windup``) and logs no states.
    t_end : float
        Final time [s].
    dt : float
        Integration step [s], dividing the sample time.
    target : float
        Target hub angle [rad], fed to a ``target`` input.
    torque_max : float, optional
        Actuator saturation [N m], > 0.
    sensor_noise : float or sequence of float, optional
        Standard deviation of white noise on each measured input (units of that input).
    delay : int
        Measurement delay in controller samples, >= 0.
    seed : int
        Seed of the noise generator (runs are reproducible).
    feedforward : array_like, shape (n_s,), optional
        Torque added to the command at each sample [N m].
    reference : array_like, shape (n_in, n_s), optional
        Subtracted from the measured inputs before the controller sees them
        (a planned state trajectory, for tracking).
    modes : ModalResult, optional
        The complete modal basis of ``fe`` to reuse.
    scheme : {"newmark", "exact"}
        Integrator of the full model.
    energy : bool
        Also return the energy balance at the controller samples.
    progress : bool
        Print progress to stderr.
    nonlinear : bool
        The plant is the geometrically nonlinear arm (:class:`flexctrl.nonlinear.ClosedLoopPlant`,
        trapezoidal steps of ``dt``) instead of the linear FE model; no ``energy``.
    outputs : sequence of str
        Names from :data:`flexctrl.OUTPUTS` to record in ``y`` (each costs a
        matrix product over every step and mode).
    anti_windup : array_like, shape (n_xc,), optional
        Back-calculation: after each sample the controller state moves by
        ``anti_windup · (applied − command)`` (:func:`flexctrl.control_law.back_calculation`),
        so an integrator does not wind up while the torque is saturated.

    Returns
    -------
    ClosedLoopResult

    Raises
    ------
    ValueError
        A continuous controller, a sample time that ``dt`` does not divide,
        bad limits, noise, delay, or an unknown controller input.
    """
    expect_type("simulate_closed_loop(fe)", fe, FEModel)
    expect_type("simulate_closed_loop(controller)", controller, (control.StateSpace, SampledController))
    run = _LoopRun.check(controller, t_end, dt, target=target, torque_max=torque_max, sensor_noise=sensor_noise,
                         delay=delay, seed=seed, feedforward=feedforward, reference=reference, anti_windup=anti_windup)
    if modes is None or not modes.complete:
        modes = modal_analysis(fe, method="dense")
    wanted = list(outputs)
    # the sample-by-sample paths (energy, nonlinear) record every output; the block path only the wanted ones
    recorded = list(OUTPUTS) if (energy or nonlinear) else wanted
    W = np.concatenate([np.zeros((len(recorded), 3, modes.omega.size)), _input_weights(run.measured, fe, modes)])
    W[: len(recorded), 0] = fe.output_matrix(recorded) @ modes.shapes
    prop: SampledPlant
    if nonlinear:
        prop = ClosedLoopPlant(fe, modes, [*OUTPUTS, *run.measured], W, dt)
    else:
        prop = ModalPropagator(modes.omega, modes.modal_damping, modes.shapes.T @ fe.B, W, dt, scheme=scheme)
    log = _SampleLog.empty(len(run.measured), run.n_xc, run.n_s)
    start = time.perf_counter()
    y, applied_hist, ran = _run_loop(prop, W.shape[0], len(recorded), run, log, modes.omega.size, energy, progress)
    n_t = run.n_s * run.n_sub + 1
    u, u_cmd = (np.append(np.repeat(h, run.n_sub), h[-1]) for h in (applied_hist, log.commands))
    energies = None
    if energy:
        shaft = y[list(OUTPUTS).index("hub_angle"), ::run.n_sub][:run.n_s]
        energies = _energy_balance(prop, ran, shaft, applied_hist)
    return ClosedLoopResult(
        t=np.arange(n_t) * dt, u=u, u_command=u_cmd,
        y=MappingProxyType({k: v for k, v in zip(recorded, y[:len(recorded)]) if k in wanted}
                           | dict(prop.extra_outputs)),
        rigid_angle=zoh_free_mode(u / fe.hub_axis_inertia, dt)[0],
        energy=energies, t_sample=np.arange(run.n_s) * run.Ts, measurements=log.meas,
        controller_states=log.xcs, input_names=tuple(run.measured), target=run.target, sample_time=run.Ts,
        dt=float(dt), wall_time_s=time.perf_counter() - start, elastic_slope_max=prop.elastic_slope_max,
    )


@dataclass(frozen=True, eq=False)
class PlantSwitch:
    """The plant and its controller changed at one controller sample of a run: a payload grabbed mid-move.

    At the switch the FE displacements are kept and the generalised momentum is conserved,
    ``M_after q̇⁺ = M_before q̇⁻ + p`` with ``p`` the payload's own momentum before it was grabbed: the
    grab is an impulsive attachment, whose contact impulse is internal to arm and payload, while the
    held torque and the elastic forces are finite and give no impulse over the instant.

    - ``capture="rest"``: the payload was at rest (picked off a table), ``p = 0``: an inelastic capture
      that slows the arm (its angular momentum about the hub is conserved) and excites its modes.
    - ``capture="moving"``: it moved with the point it is attached to (handed over at matched speed),
      ``p = (M_after − M_before) q̇⁻``, so ``q̇⁺ = q̇⁻``.

    Attributes
    ----------
    time : float
        When [s]: a whole number of controller samples, ``0 < time < t_end``.
    fe : FEModel
        The plant from then on (same frame and DOFs; a payload changes ``M`` only).
    controller : control.StateSpace
        The controller from then on: same ``dt``, inputs and number of states as the one before.
    handover : ndarray, shape (n_xc, n_xc), or None
        Its state at the switch is ``handover @`` the state the one before reached (None: the identity).
    capture : {"rest", "moving"}
    modes : ModalResult or None
        The complete modal basis of ``fe`` to reuse.
    """

    time: float
    fe: FEModel
    controller: control.StateSpace
    handover: np.ndarray | None = None
    capture: str = "rest"
    modes: ModalResult | None = None


@dataclass(frozen=True, eq=False)
class SwitchState:
    """The FE state at a :class:`PlantSwitch`.

    Attributes
    ----------
    sample : int
        The controller sample the new plant and controller start at.
    q : ndarray, shape (n_dof,)
        Displacements at the switch (kept).
    qd_before, qd_after : ndarray, shape (n_dof,)
        Velocities just before and just after.
    """

    sample: int
    q: np.ndarray
    qd_before: np.ndarray
    qd_after: np.ndarray


def _loop_weights(recorded: Sequence[str], measured: Sequence[str], fe: FEModel, modes: ModalResult) -> np.ndarray:
    """The plant's rows: the recorded outputs, then the controller's measured inputs, on ``modes``."""
    W = np.concatenate([np.zeros((len(recorded), 3, modes.omega.size)), _input_weights(measured, fe, modes)])
    W[: len(recorded), 0] = fe.output_matrix(list(recorded)) @ modes.shapes
    return W


def _checked_switch(switch: PlantSwitch, fe: FEModel, controller: control.StateSpace, run: "_LoopRun") -> int:
    """The sample a switch happens at, the switch refused by name where the run cannot make it."""
    expect_type("simulate_switched_loop(switch)", switch, PlantSwitch)
    expect_type("PlantSwitch.fe", switch.fe, FEModel)
    expect_type("PlantSwitch.controller", switch.controller, control.StateSpace)
    after = switch.controller
    if switch.fe.dof_names != fe.dof_names or switch.fe.frame != fe.frame:
        raise RequestError("PlantSwitch.fe: expected the same frame and degrees of freedom as the plant before")
    if (not after.isdtime(strict=True) or abs(after.dt - run.Ts) > 1e-12 * run.Ts
            or list(after.input_labels) != run.names or after.nstates != run.n_xc or after.noutputs != 1):
        raise RequestError("PlantSwitch.controller: expected a discrete controller with the same sample time, "
                           f"inputs ({', '.join(run.names)}), {run.n_xc} states and one output as the one before")
    if switch.capture not in ("rest", "moving"):
        raise RequestError(f"PlantSwitch.capture = {switch.capture!r}: expected 'rest' or 'moving'")
    t = positive_number("PlantSwitch.time", switch.time, "a time > 0 [s]")
    sample = round(t / run.Ts)
    if abs(sample * run.Ts - t) > 1e-9 * run.Ts or not 0 < sample < run.n_s:
        raise RequestError(f"PlantSwitch.time = {t!r}: expected a whole number of sample times "
                           f"({run.Ts!r} s) between 0 and t_end")
    return sample


def simulate_switched_loop(
    fe: FEModel,
    controller: control.StateSpace,
    t_end: float,
    dt: float,
    switch: PlantSwitch,
    *,
    target: float = 0.0,
    torque_max: float | None = None,
    sensor_noise: float | Sequence[float] | None = None,
    delay: int = 0,
    seed: int = 0,
    modes: ModalResult | None = None,
    scheme: str = "newmark",
    outputs: Sequence[str] = OUTPUTS,
) -> tuple[ClosedLoopResult, SwitchState]:
    """:func:`simulate_closed_loop` with the plant and the controller changed at one sample (:class:`PlantSwitch`).

    The run before the switch is the one :func:`simulate_closed_loop` makes sample by sample; at the
    switch the full FE state is mapped through the physical coordinates (displacements kept,
    generalised momentum conserved, see :class:`PlantSwitch`) onto the new plant's complete modal
    basis, the controller's state through ``switch.handover``, and the run goes on from there.  The
    measurement delay line and the noise draws run through the switch.

    Parameters
    ----------
    fe, controller, t_end, dt, target, torque_max, sensor_noise, delay, seed, modes, scheme, outputs
        As for :func:`simulate_closed_loop` (the plant and the controller before the switch; a linear
        controller only, without anti-windup).
    switch : PlantSwitch

    Returns
    -------
    result : ClosedLoopResult
        The whole run (``rigid_angle``: a rigid arm that captures the payload the same way).
    state : SwitchState
    """
    expect_type("simulate_switched_loop(fe)", fe, FEModel)
    expect_type("simulate_switched_loop(controller)", controller, control.StateSpace)
    run = _LoopRun.check(controller, t_end, dt, target=target, torque_max=torque_max, sensor_noise=sensor_noise,
                         delay=delay, seed=seed, feedforward=None, reference=None, anti_windup=None)
    n1 = _checked_switch(switch, fe, controller, run)
    handover = np.eye(run.n_xc) if switch.handover is None else finite_array(
        "PlantSwitch.handover", switch.handover, shape=(run.n_xc, run.n_xc))
    bases = [m if m is not None and m.complete else modal_analysis(f, method="dense")
             for f, m in ((fe, modes), (switch.fe, switch.modes))]
    recorded = list(outputs)
    n_out = len(recorded)
    log = _SampleLog.empty(len(run.measured), run.n_xc, run.n_s)
    decide = _sample_decision(run, log, False, switch=(n1, _step_matrix(switch.controller), handover))
    start = time.perf_counter()
    W = [_loop_weights(recorded, run.measured, f, m) for f, m in ((fe, bases[0]), (switch.fe, bases[1]))]
    rows = np.arange(n_out, W[0].shape[0])
    before = ModalPropagator(bases[0].omega, bases[0].modal_damping, bases[0].shapes.T @ fe.B, W[0], dt,
                             scheme=scheme)
    y0 = before.output()[:n_out]
    z_hist, free_hist, u1 = before.run_held(n1, run.n_sub, rows, decide)
    y1 = before.held_outputs(z_hist, free_hist, u1, run.n_sub)[:n_out]
    state, d0, v0 = _captured(before, bases, fe, switch, n1)
    after = ModalPropagator(bases[1].omega, bases[1].modal_damping, bases[1].shapes.T @ switch.fe.B, W[1], dt,
                            d0=d0, v0=v0, u0=before.u, scheme=scheme)
    z_hist, free_hist, u2 = after.run_held(run.n_s - n1, run.n_sub, rows, lambda s, r: decide(s + n1, r))
    y2 = after.held_outputs(z_hist, free_hist, u2, run.n_sub)[:n_out]
    y = np.concatenate([y0[:, None], y1, y2], axis=1)
    applied = np.concatenate([u1, u2])
    u, u_cmd = (np.append(np.repeat(h, run.n_sub), h[-1]) for h in (applied, log.commands))
    split = n1 * run.n_sub
    inertia = (fe.hub_axis_inertia, switch.fe.hub_axis_inertia)
    rigid1, rate1, _ = zoh_free_mode(u[: split + 1] / inertia[0], dt)
    # the rigid arm's capture: its angular momentum is kept (at rest) or its rate (moving with the tip)
    rate0 = rate1[-1] * (inertia[0] / inertia[1] if switch.capture == "rest" else 1.0)
    rigid2 = zoh_free_mode(u[split:] / inertia[1], dt, rigid1[-1], rate0)[0]
    return ClosedLoopResult(
        t=np.arange(y.shape[1]) * dt, u=u, u_command=u_cmd, y=MappingProxyType(dict(zip(recorded, y))),
        rigid_angle=np.concatenate([rigid1[:-1], rigid2]), energy=None, t_sample=np.arange(run.n_s) * run.Ts,
        measurements=log.meas, controller_states=log.xcs, input_names=tuple(run.measured), target=run.target,
        sample_time=run.Ts, dt=float(dt), wall_time_s=time.perf_counter() - start,
    ), state


def _captured(before: ModalPropagator, bases: Sequence[ModalResult], fe: FEModel, switch: PlantSwitch,
              sample: int) -> tuple[SwitchState, np.ndarray, np.ndarray]:
    """The FE state at the switch, and the new plant's modal displacements and velocities to start from."""
    d, v = before.modal_state()
    q, qd = bases[0].shapes @ d, bases[0].shapes @ v
    M_after = switch.fe.M
    momentum = (fe.M if switch.capture == "rest" else M_after) @ qd
    # the complete, M-orthonormal basis after: η = Φᵀ M q exactly, and η̇⁺ = Φᵀ (M q̇⁺) = Φᵀ momentum
    d0, v0 = bases[1].shapes.T @ (M_after @ q), bases[1].shapes.T @ momentum
    return SwitchState(sample, q, qd, bases[1].shapes @ v0), d0, v0


@dataclass(frozen=True, eq=False)
class _LoopRun:
    """A checked closed-loop request: the controller's law and signals, the timing, and what enters per sample."""

    law: np.ndarray | None
    n_xc: int
    names: list
    measured: list
    Ts: float
    n_sub: int
    n_s: int
    delay: int
    target: float
    torque_max: float | None
    ff: np.ndarray
    ref: np.ndarray
    tracking: bool
    draws: np.ndarray
    anti_windup: np.ndarray | None
    #: A controller that is not a linear system (:class:`SampledController`), stepped sample by sample.
    stepped: "SampledController | None" = None

    @classmethod
    def check(cls, controller, t_end: float, dt: float, *, target, torque_max, sensor_noise,
              delay, seed, feedforward, reference, anti_windup) -> "_LoopRun":
        Ts, n_sub, delay = _check_timing(controller, t_end, dt, delay)
        if torque_max is not None:
            torque_max = positive_number("torque_max", torque_max, "a torque > 0 [N m]")
        target = float(finite_array("target", target, shape=()))
        check_steps(t_end, dt, rows=2 * len(OUTPUTS) + 8, dt_name="dt", t_end_name="t_end")
        names = list(controller.input_labels)
        measured = [n for n in names if n != "target"]
        noise = _noise_levels(sensor_noise, measured)
        linear = isinstance(controller, control.StateSpace)
        if anti_windup is not None:
            if not linear:
                raise RequestError("anti_windup: for a linear controller (a control.StateSpace); a "
                                   "SampledController handles its own limits")
            anti_windup = finite_array("anti_windup", anti_windup, shape=(controller.nstates,))
        n_s = max(1, math.ceil(t_end / Ts - 1e-9))
        ff, ref = _schedules(feedforward, reference, n_s, measured)
        # all the noise up front: the same draws whatever the loop does, so runs are reproducible
        draws = np.random.default_rng(seed).standard_normal((n_s, len(measured))).T * noise[:, None]
        if not linear:
            return cls(None, 0, names, measured, Ts, n_sub, n_s, delay, target, torque_max, ff, ref,
                       reference is not None, draws, None, controller)
        return cls(_step_matrix(controller), controller.nstates, names, measured, Ts, n_sub, n_s, delay, target,
                   torque_max, ff, ref, reference is not None, draws, anti_windup)

    @property
    def target_idx(self) -> int | None:
        return self.names.index("target") if "target" in self.names else None

    @property
    def sens_idx(self) -> list[int]:
        return [self.names.index(n) for n in self.measured]


def _run_loop(prop: SampledPlant, n_rows: int, n_out: int, run: _LoopRun, log: "_SampleLog", n_modes: int,
              energy: bool, progress: bool) -> tuple[np.ndarray, np.ndarray, tuple | None]:
    """The rows at every step (n_rows, n_t), the torque held over each sample (n_s,), and the plant's run."""
    y = np.empty((n_rows, run.n_s * run.n_sub + 1))
    y[:, 0] = prop.output()
    block = _block_length(run.n_s, run.n_sub, n_rows, n_modes)
    # anti-windup feeds the saturation back into the controller state, and a stepped controller is not linear:
    # neither is the blocks' linear algebra
    by_sample = energy or not prop.supports_blocks or not block or run.anti_windup is not None or run.law is None
    if by_sample:
        decide = (_stepped_decision if run.stepped is not None else _sample_decision)(run, log, progress)
        ran = prop.run_held(run.n_s, run.n_sub, np.arange(n_out, n_rows), decide, keep_states=energy)
        z_hist, free_hist, applied_hist = ran[:3]
        y[:, 1:] = prop.held_outputs(z_hist, free_hist, applied_hist, run.n_sub)
        return y, applied_hist, ran
    n_xc = run.n_xc
    ctrl = tuple(np.atleast_2d(run.law[a, b]) for a, b in (
        (slice(0, n_xc), slice(0, n_xc)), (slice(0, n_xc), slice(n_xc, None)),
        (slice(n_xc, None), slice(0, n_xc)), (slice(n_xc, None), slice(n_xc, None))))
    exogenous = np.zeros((run.n_s, len(run.names)))
    if run.target_idx is not None:
        exogenous[:, run.target_idx] = run.target
    exogenous[:, run.sens_idx] = -run.ref.T
    applied_hist, y_fine = _run_blocks(prop, block, run.n_s, run.n_sub, n_out, ctrl, run.sens_idx, exogenous,
                                       run.draws, run.ff, run.delay, run.torque_max, log, progress)
    y[:n_out, 1:] = y_fine  # the measured-input rows are only read by the loop
    return y, applied_hist, None


def _check_timing(controller, t_end: float, dt: float, delay: int) -> tuple[float, int, int]:
    """The sample time, integration steps per sample and delay of a closed-loop run, refused by name when unusable."""
    if isinstance(controller, control.StateSpace):
        if not controller.isdtime(strict=True):
            raise RequestError("controller: expected a discrete-time system (dt = the sample time); "
                               "discretise it with control.c2d or design on plant(..., dt=...)")
        if controller.noutputs != 1:
            raise RequestError(f"controller has {controller.noutputs} outputs: expected one, the torque")
    Ts = positive_number("controller dt", controller.dt, "a sample time > 0 [s]")
    for name, v in (("t_end", t_end), ("dt", dt)):
        positive_number(name, v, "a time > 0 [s]")
    n_sub = round(Ts / dt)
    if n_sub < 1 or abs(n_sub * dt - Ts) > 1e-9 * Ts:
        raise RequestError(f"sample_time = {Ts!r}: expected a whole multiple of dt = {dt!r}")
    delay = whole_number("delay", delay, 0, what="a whole number of samples >= 0")
    return Ts, n_sub, delay


def _noise_levels(sensor_noise, measured: Sequence[str]) -> np.ndarray:
    """One noise standard deviation per measured input, from one for all or one each."""
    noise = np.zeros(len(measured)) if sensor_noise is None else np.atleast_1d(
        finite_array("sensor_noise", sensor_noise))
    if noise.ndim != 1 or noise.size not in (1, len(measured)):
        raise RequestError(f"sensor_noise has {noise.size} values for {len(measured)} measured controller inputs "
                           f"({', '.join(measured)}): expected one, or one per input")
    noise = np.broadcast_to(noise, (len(measured),)).copy()
    if np.any(noise < 0):
        raise RequestError(f"sensor_noise = {sensor_noise!r}: expected standard deviations >= 0")
    return noise


def _schedules(feedforward, reference, n_s: int, measured: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """The feedforward torque (n_s,) and the reference subtracted from the readings (n_in, n_s), zeros if none."""
    ff = np.zeros(n_s) if feedforward is None else finite_array("feedforward", feedforward)
    if ff.shape != (n_s,):
        raise RequestError(f"feedforward has shape {ff.shape}: expected ({n_s},), one torque per sample")
    ref = np.zeros((len(measured), n_s)) if reference is None else finite_array("reference", reference)
    if ref.shape != (len(measured), n_s):
        raise RequestError(f"reference has shape {ref.shape}: expected ({len(measured)}, {n_s}), one row per "
                           f"measured input and one column per sample")
    return ff, ref


def _step_matrix(controller: control.StateSpace) -> np.ndarray:
    """``[[Ac, Bc], [Cc, Dc]]``: one matrix-vector product per sample gives ``[xc_next; u]`` from ``[xc; inputs]``."""
    n_xc, n_in = controller.nstates, controller.ninputs
    law = np.block([[np.asarray(controller.A, dtype=float).reshape(n_xc, n_xc),
                     np.asarray(controller.B, dtype=float).reshape(n_xc, n_in)],
                    [np.asarray(controller.C, dtype=float).reshape(1, n_xc),
                     np.asarray(controller.D, dtype=float).reshape(1, n_in)]])
    return finite_array("controller [[A, B], [C, D]]", law)


@dataclass(frozen=True, eq=False)
class _SampleLog:
    """Per-sample records of the loop, filled as it runs: readings before and after the delay, controller
    states, commands (before saturation)."""

    raw: np.ndarray
    meas: np.ndarray
    xcs: np.ndarray
    commands: np.ndarray

    @classmethod
    def empty(cls, n_m: int, n_xc: int, n_s: int) -> "_SampleLog":
        return cls(np.empty((n_m, n_s)), np.zeros((n_m, n_s)), np.empty((n_xc, n_s)), np.empty(n_s))


def _saturated(command: float, torque_max: float | None) -> float:
    return command if torque_max is None else min(max(command, -torque_max), torque_max)


def _progress_line(s: int, n_s: int) -> None:
    if (s + 1) % max(1, n_s // 10) == 0:
        print(f"closed loop: {100 * (s + 1) // n_s:3d} %", file=sys.stderr, flush=True)


def _sample_decision(run: _LoopRun, log: _SampleLog, progress: bool,
                     switch: tuple[int, np.ndarray, np.ndarray] | None = None) -> Callable[[int, np.ndarray], float]:
    """The linear controller as a ``decide(sample, reading) -> applied torque`` callback for
    :meth:`SampledPlant.run_held`: one product ``[xc⁺; u] = law [xc; inputs]`` per sample.

    ``switch = (sample, law after, handover)``: from that sample on the law is the other one, its state
    ``handover @ xc`` (:func:`simulate_switched_loop`)."""
    law, n_xc, delay, draws, ff = run.law, run.n_xc, run.delay, run.draws, run.ff
    ref, sens_idx, torque_max, anti_windup = (run.ref if run.tracking else None), run.sens_idx, run.torque_max, \
        run.anti_windup
    state_and_input = np.zeros(law.shape[1])
    inp = state_and_input[n_xc:]
    if run.target_idx is not None:
        inp[run.target_idx] = run.target
    noisy = bool(np.any(draws))
    raw, meas, xcs, commands = log.raw, log.meas, log.xcs, log.commands

    def decide(s: int, reading: np.ndarray) -> float:
        nonlocal law
        if switch is not None and s == switch[0]:
            law = switch[1]
            state_and_input[:n_xc] = switch[2] @ state_and_input[:n_xc]
        raw[:, s] = reading + draws[:, s] if noisy else reading
        if s >= delay:
            meas[:, s] = raw[:, s - delay]
        inp[sens_idx] = meas[:, s] - ref[:, s] if ref is not None else meas[:, s]
        xcs[:, s] = state_and_input[:n_xc]
        nxt = law @ state_and_input
        command = float(nxt[-1]) + ff[s]
        state_and_input[:n_xc] = nxt[:n_xc]
        commands[s] = command
        if progress:
            _progress_line(s, run.n_s)
        applied = _saturated(command, torque_max)
        if anti_windup is not None and applied != command:
            state_and_input[:n_xc] += anti_windup * (applied - command)
        return applied

    return decide


def _stepped_decision(run: _LoopRun, log: _SampleLog, progress: bool) -> Callable[[int, np.ndarray], float]:
    """A :class:`SampledController` as the ``decide`` callback: readings (noisy, delayed, minus the reference) in
    its measured-input order, the target, its command plus the feedforward, saturated."""
    controller = run.stepped
    controller.reset()
    raw, meas, commands = log.raw, log.meas, log.commands

    def decide(s: int, reading: np.ndarray) -> float:
        raw[:, s] = reading + run.draws[:, s]
        if s >= run.delay:
            meas[:, s] = raw[:, s - run.delay]
        command = float(controller.step(meas[:, s] - run.ref[:, s], run.target)) + run.ff[s]
        commands[s] = command
        if progress:
            _progress_line(s, run.n_s)
        return _saturated(command, run.torque_max)

    return decide


def _energy_balance(prop: ModalPropagator, ran: tuple, shaft: np.ndarray, applied: np.ndarray) -> Mapping:
    """Kinetic and strain energy at the samples, the held torque's work on the shaft angle, and the rest: dissipated."""
    kinetic, strain = prop.energies(ran[3], ran[4])
    # a held torque does work u_s (theta_{s+1} - theta_s) over each sample
    work = np.concatenate([[0.0], np.cumsum(applied[:-1] * np.diff(shaft))])
    return MappingProxyType({"kinetic": kinetic, "strain": strain, "work": work,
                             "dissipated": work - (kinetic + strain) + (kinetic[0] + strain[0])})


#: Controller samples per block of the block-wise closed loop (:func:`_run_blocks`), and the largest
#: table of output maps it may build (complex entries: outputs x steps per block x modes, 24 MB).
_BLOCK = 64
_TABLE_ENTRIES = 1.5e6


def _flush(x: np.ndarray) -> np.ndarray:
    """Zero the entries below 1e-200 in modulus: high powers of fast-decaying poles would otherwise be
    subnormal numbers, which make every product they enter ~100x slower (and are nothing next to 1)."""
    x = np.array(x)
    x[np.abs(x) < 1e-200] = 0.0
    return x


def _block_length(n_s: int, n_sub: int, n_rows: int, n_modes: int) -> int:
    """Samples per block (0: step sample by sample, when the steps per sample leave blocks too short to pay)."""
    fits = int((_TABLE_ENTRIES / (n_rows * n_modes) - 1) // n_sub)
    block = min(_BLOCK, n_s, fits)
    return block if block >= min(16, n_s) else 0


def _toeplitz_blocks(seq: np.ndarray, n: int) -> np.ndarray:
    """``T[j, i] = seq[j − i]`` for ``i <= j < n`` (zero above the diagonal), blocks of ``seq[k]`` (shape (n, ...))."""
    idx = np.arange(n)[:, None] - np.arange(n)[None, :]
    T = seq[np.clip(idx, 0, None)]
    T[idx < 0] = 0.0
    return T


def _run_blocks(prop: SampledPlant, B: int, n_s: int, n_sub: int, n_out: int, ctrl: tuple, sens_idx: list[int],
                exogenous: np.ndarray, draws: np.ndarray, ff: np.ndarray, delay: int, torque_max: float | None,
                log: _SampleLog, progress: bool):
    """The sampled loop of :func:`simulate_closed_loop`, ``B`` samples at a time.

    Within a block everything but the saturation is linear: the command of
    sample ``j`` is a known part (the block's start state, the noise, the
    reference, the target, the feedforward) plus ``Σ_{i<j} t_{j−i} u_i``, the
    plant-and-controller response to the block's earlier torques (``t_k``
    Markov parameters of plant → delay → controller, from
    :meth:`ModalPropagator.block_tables`).  So each sample costs one clip and
    one vector update, and the block's readings, controller states, the next
    block's start and, after the loop, the outputs at every step are matrix
    products.  The same arithmetic as :meth:`ModalPropagator.run_held` with the
    controller, regrouped (tested equal to 1e-10).

    Fills ``log`` (per sample); returns the applied torques (n_s,) and the
    outputs at every step after the start, (n_out, n_s n_sub).
    """
    tab = prop.block_tables(n_sub, B)
    tab["z_out"] = _flush(tab["z_out"])
    ops = _BlockOperators.build(tab, ctrl, B, n_out, n_sub, sens_idx, delay)
    n_blocks = -(-n_s // B)
    starts, U = _advance_blocks(prop, tab, ops, B, n_s, n_blocks, sens_idx, exogenous, draws, ff, delay, torque_max, log,
                                progress)
    return U.T.ravel()[:n_s], _block_outputs(tab, starts, U, n_out, B, n_sub, n_blocks, n_s)


@dataclass(frozen=True, eq=False)
class _BlockOperators:
    """The loop's linear maps over one block of ``B`` samples (:func:`_run_blocks`).

    ``R*``: the measured rows at each sample from the block's start state (``Rz`` on ``[Re z; Im z]``, ``Rd``,
    ``Rv``, ``Rprev`` on the free mode and the torque held before) and from its torques (``RT``, ``Rpulse``);
    ``A_pow``: controller state powers; ``Oc``, ``KT``: the command from the start state and from the block's
    inputs; ``XT``: controller states from the inputs; ``t_cmd``: plant → delay → controller Markov parameters;
    ``loop_matrix``: ``I − T`` of the unsaturated block.
    """

    Rz: np.ndarray
    Rd: np.ndarray
    Rv: np.ndarray
    Rprev: np.ndarray
    RT: np.ndarray
    A_pow: np.ndarray
    Oc: np.ndarray
    KT: np.ndarray
    XT: np.ndarray
    t_cmd: np.ndarray
    loop_matrix: np.ndarray
    n_in: int
    n_xc: int
    n_m: int

    @classmethod
    def build(cls, tab: dict, ctrl: tuple, B: int, n_out: int, n_sub: int, sens_idx: list[int],
              delay: int) -> "_BlockOperators":
        Ac, Bc, Cc, Dc = ctrl
        n_xc, n_in = Bc.shape
        n_m = len(sens_idx)
        reads = np.arange(B) * n_sub  # the step just before each sample's switch
        rows = np.arange(n_out, n_out + n_m)
        Rz = tab["z_out"][rows][:, reads].transpose(1, 0, 2).reshape(B * n_m, -1)
        Rz = np.concatenate([Rz.real, -Rz.imag], axis=1)  # Re(R z) = [Re R, −Im R] [Re z; Im z]
        Rd, Rv, Rprev, Rpulse = (tab[k][rows][:, reads].T for k in ("d_out", "v_out", "prev_out", "pulse_out"))
        # controller Markov parameters K_0 = D, K_k = C A^(k-1) B, and its free response C A^j, A^j
        A_pow = np.empty((B + 1, n_xc, n_xc))
        A_pow[0] = np.eye(n_xc)
        for k in range(B):
            A_pow[k + 1] = Ac @ A_pow[k]
        K = np.concatenate([Dc[None], np.einsum("ij,kjl,lm->kim", Cc, A_pow[: B - 1], Bc)])  # (B, 1, n_in)
        Oc = np.einsum("ij,kjl->kl", Cc, A_pow[:B])  # (B, n_xc)
        KT = _toeplitz_blocks(K[:, 0, :], B).reshape(B, B * n_in)  # command from the block's inputs
        # xc_j = A^j xc_0 + Σ_{i<j} A^(j-1-i) B inp_i, j = 0 … B
        AB = np.concatenate([np.zeros((1, n_xc, n_in)), np.einsum("kij,jl->kil", A_pow[:B], Bc)])  # (B+1, n_xc, n_in)
        idx = np.arange(B + 1)[:, None] - np.arange(B)[None, :]
        XT = AB[np.clip(idx, 0, None)]  # (B+1, B, n_xc, n_in)
        XT[idx <= 0] = 0.0
        XT = XT.transpose(0, 2, 1, 3).reshape((B + 1) * n_xc, B * n_in)
        # command response to u at lag k: plant pulse -> readings -> delay -> controller (sensor inputs)
        R_del = np.zeros((B, n_m))
        R_del[delay:] = Rpulse[: max(0, B - delay)]
        Ks = K[:, 0, sens_idx]  # (B, n_m)
        t_cmd = np.array([np.sum(Ks[: k + 1] * R_del[k::-1]) for k in range(B)])
        # without saturation a block's torques solve (I − T) u = cmd, T strictly lower triangular Toeplitz
        loop_matrix = np.eye(B) - _toeplitz_blocks(t_cmd, B)
        RT = _toeplitz_blocks(Rpulse, B).transpose(0, 2, 1).reshape(B * n_m, B)  # readings from the block's torques
        return cls(Rz, Rd, Rv, Rprev, RT, A_pow, Oc, KT, XT, t_cmd, loop_matrix, n_in, n_xc, n_m)


def _advance_blocks(prop: SampledPlant, tab: dict, ops: _BlockOperators, B: int, n_s: int, n_blocks: int,
                    sens_idx: list[int], exogenous: np.ndarray, draws: np.ndarray, ff: np.ndarray, delay: int, torque_max: float | None,
                    log: _SampleLog, progress: bool) -> tuple[np.ndarray, np.ndarray]:
    """Run the blocks: each one's commands (clipped sample by sample only where the saturation acts), readings
    and controller states; returns each block's start ``[Re z; Im z; d; v; u_prev]`` and torques, (B, n_blocks)."""
    raw, meas, xcs, commands = log.raw, log.meas, log.xcs, log.commands
    n_in, n_xc, n_m = ops.n_in, ops.n_xc, ops.n_m
    t_cmd, A_pow = ops.t_cmd, ops.A_pow
    P, alpha, beta, b_free, T = (tab[k] for k in ("P", "alpha", "beta", "b_free", "T"))
    n_live = P.size
    padded = n_blocks * B
    # what does not depend on the loop, for all blocks at once: the exogenous inputs' share of the
    # commands and of the controller states
    exo = np.zeros((padded, n_in))
    exo[:n_s] = exogenous
    exo_blocks = exo.reshape(n_blocks, B * n_in).T
    ff_pad = np.zeros(padded)
    ff_pad[:n_s] = ff
    cmd_exo = ops.KT @ exo_blocks + ff_pad.reshape(n_blocks, B).T  # (B, n_blocks)
    xc_exo = ops.XT @ exo_blocks  # ((B+1) n_xc, n_blocks)
    sens_cols = (np.arange(B)[:, None] * n_in + np.asarray(sens_idx)[None, :]).ravel()
    KT_s, XT_s = ops.KT[:, sens_cols], ops.XT[:, sens_cols]
    w_full = _flush(P[:, None] ** (B - 1 - np.arange(B))[None, :])
    P_B = _flush(w_full[:, 0] * P)
    lag_full = B - np.arange(B) - 0.5
    z, d, v, u_prev = prop.held_state()
    z = z[:n_live].copy()
    xc = np.zeros(n_xc)
    starts = np.zeros((2 * n_live + 3, n_blocks))  # [Re z; Im z; d; v; u_prev] at each block start
    U = np.zeros((B, n_blocks))
    lo, hi = (-np.inf, np.inf) if torque_max is None else (-torque_max, torque_max)
    report = max(1, n_blocks // 10)
    for b in range(n_blocks):
        s0 = b * B
        L = min(B, n_s - s0)
        starts[:, b] = np.concatenate([z.real, z.imag, [d, v, u_prev]])
        free = ((ops.Rz[: L * n_m] @ starts[: 2 * n_live, b]).reshape(L, n_m) + d * ops.Rd[:L] + v * ops.Rv[:L]
                + u_prev * ops.Rprev[:L])
        # raw readings: final before this block, the torque-free part within it (completed below)
        raw[:, s0:s0 + L] = free.T + draws[:, s0:s0 + L]
        src = np.arange(s0, s0 + L) - delay  # the sample each measurement was taken at
        taken = src >= 0
        sensed = np.zeros((L, n_m))
        sensed[taken] = raw[:, src[taken]].T
        cmd = ops.Oc[:L] @ xc + cmd_exo[:L, b] + KT_s[:L, : L * n_m] @ sensed.ravel()
        u = U[:, b]
        u[:L] = la.solve_triangular(ops.loop_matrix[:L, :L], cmd, lower=True, unit_diagonal=True, check_finite=False)
        if u[:L].min() < lo or u[:L].max() > hi:  # the saturation acts in this block: sample by sample
            for j in range(L):
                c = float(cmd[j])
                u[j] = c = lo if c < lo else hi if c > hi else c
                cmd[j + 1:L] += c * t_cmd[1:L - j]
        else:
            cmd = u[:L].copy()  # unsaturated: each command is the torque applied
        commands[s0:s0 + L] = cmd
        raw[:, s0:s0 + L] += (ops.RT[: L * n_m, :L] @ u[:L]).reshape(L, n_m).T
        meas[:, s0:s0 + L] = 0.0
        meas[:, s0:s0 + L][:, taken] = raw[:, src[taken]]
        x_all = (A_pow[: L + 1] @ xc).ravel() + xc_exo[: (L + 1) * n_xc, b] \
            + XT_s[: (L + 1) * n_xc, : L * n_m] @ meas[:, s0:s0 + L].T.ravel()
        x_all = x_all.reshape(L + 1, n_xc)
        xcs[:, s0:s0 + L] = x_all[:L].T
        xc = x_all[L]
        # next block's start: z_L = P^L z + Σ P^(L-1-i) (α u_i − β u_(i-1)), the rigid mode in closed form
        w = w_full if L == B else P[:, None] ** (L - 1 - np.arange(L))[None, :]
        lag = lag_full if L == B else L - np.arange(L) - 0.5
        shifted = np.concatenate([[u_prev], u[: L - 1]])
        z = (P_B if L == B else w[:, 0] * P) * z + alpha * (w @ u[:L]) - beta * (w @ shifted)
        d, v = d + v * L * T + b_free * T * T * (lag @ u[:L]), v + b_free * T * u[:L].sum()
        u_prev = float(u[L - 1])
        if progress and (b + 1) % report == 0:
            print(f"closed loop: {100 * (b + 1) // n_blocks:3d} %", file=sys.stderr, flush=True)
    return starts, U


def _block_outputs(tab: dict, starts: np.ndarray, U: np.ndarray, n_out: int, B: int, n_sub: int, n_blocks: int,
                   n_s: int) -> np.ndarray:
    """The recorded outputs at every step of every block, from the blocks' starts and torques, (n_out, n_s n_sub)."""
    n_live = tab["P"].size
    steps = slice(1, None)
    Fz = tab["z_out"][:n_out, steps]  # (n_out, B n_sub, n_live)
    Fz = np.concatenate([Fz.real, -Fz.imag], axis=2).reshape(n_out * B * n_sub, 2 * n_live)
    Y = Fz @ starts[: 2 * n_live]
    for k, row in (("d_out", 2 * n_live), ("v_out", 2 * n_live + 1), ("prev_out", 2 * n_live + 2)):
        Y += tab[k][:n_out, steps].reshape(-1, 1) * starts[row][None, :]
    m = np.arange(1, B * n_sub + 1)[:, None] - n_sub * np.arange(B)[None, :]  # step index after each switch
    pulse = tab["pulse_out"][:n_out][:, np.clip(m, 0, None)]
    pulse[:, m < 0] = 0.0
    Y += pulse.reshape(n_out * B * n_sub, B) @ U
    return Y.reshape(n_out, B * n_sub, n_blocks).transpose(0, 2, 1).reshape(n_out, -1)[:, : n_s * n_sub]
