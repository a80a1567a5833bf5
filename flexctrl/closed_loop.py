"""Sampled-data closed loop on the full FE model, and move metrics.

:func:`simulate_closed_loop` runs a discrete controller (any
:class:`control.StateSpace` with ``dt`` = the sample time, output ``torque``)
against the *full* FE model integrated by Newmark at a finer step: the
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

import dataclasses
import math
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType

import control
import numpy as np
import scipy.linalg as la

from ._validate import expect_type, finite_array
from .design import Design, design_controller, lqr, lqr_weights, state_feedback
from .fe import OUTPUTS, FEModel, assemble
from .limits import check_move_time, check_steps
from .modal import ModalResult, modal_analysis
from .model import Arm, ControlSpec
from .newmark import ModalPropagator
from .nonlinear import ClosedLoopPlant, linearity_verdict, simulate_nonlinear
from .plant import output_row, plant
from .planner import Plan, bangbang_plan, input_shaped_plan
from .simulation import SimulationResult, zoh_free_mode, simulate
from .stability import ROBUST_DAMPING, Verdict, closed_loop_verdict, damping_margin
from .torque import TorqueProfile
from .errors import RequestError

__all__ = [
    "ClosedLoopResult",
    "MoveComparison",
    "compare_move",
    "verification_model",
    "move_metrics",
    "payload_error",
    "replay_moves",
    "replay_runs",
    "simulate_closed_loop",
    "verify_move",
]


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

    def table(self) -> dict[str, np.ndarray]:
        """Columns of ``response.csv``: the open-loop columns plus ``torque_command``."""
        return {"t": self.t, "torque": self.u, **self.y, "rigid_angle": self.rigid_angle,
                "torque_command": self.u_command}


def _modal_state_row(name: str, fe: FEModel, modes: ModalResult) -> tuple[np.ndarray, int] | None:
    """Weights on the full model's modes that read a modal state of the plant."""
    order = 0
    base = name
    if name.endswith("_rate"):
        order, base = 1, name[: -len("_rate")]
    w = np.zeros(modes.omega.size)
    if base == "rigid_angle" or base == "rigid":
        w[0] = 1 / np.sqrt(fe.hub_axis_inertia)
    elif base.startswith("eta_") and base[4:].isdigit() and 1 <= int(base[4:]) < modes.omega.size:
        w[int(base[4:])] = 1.0
    else:
        return None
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
) -> ClosedLoopResult:
    """Run a discrete controller in closed loop with the full FE model.

    Parameters
    ----------
    fe : FEModel
        The full model (its complete modal basis is used).
    controller : control.StateSpace
        Discrete (``dt`` = sample time, a multiple of ``dt`` here), one output
        ``torque`` [N m]; inputs by name (see the module docstring).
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
    expect_type("simulate_closed_loop(controller)", controller, control.StateSpace)
    if not controller.isdtime(strict=True):
        raise RequestError("controller: expected a discrete-time system (dt = the sample time); "
                         "discretise it with control.c2d or design on plant(..., dt=...)")
    Ts = float(controller.dt)
    if controller.noutputs != 1:
        raise RequestError(f"controller has {controller.noutputs} outputs: expected one, the torque")
    for name, v in (("t_end", t_end), ("dt", dt)):
        if not np.isfinite(v) or v <= 0:
            raise RequestError(f"{name} = {v!r}: expected a time > 0 [s]")
    n_sub = round(Ts / dt)
    if n_sub < 1 or abs(n_sub * dt - Ts) > 1e-9 * Ts:
        raise RequestError(f"sample_time = {Ts!r}: expected a whole multiple of dt = {dt!r}")
    if torque_max is not None and (not np.isfinite(torque_max) or torque_max <= 0):
        raise RequestError(f"torque_max = {torque_max!r}: expected a torque > 0 [N m]")
    if isinstance(delay, bool) or not isinstance(delay, (int, np.integer)) or delay < 0:
        raise RequestError(f"delay = {delay!r}: expected a whole number of samples >= 0")
    target = float(finite_array("target", target, shape=()))
    check_steps(t_end, dt, rows=2 * len(OUTPUTS) + 8, dt_name="dt", t_end_name="t_end")
    names = list(controller.input_labels)
    measured = [n for n in names if n != "target"]
    noise = np.zeros(len(measured)) if sensor_noise is None else np.atleast_1d(
        finite_array("sensor_noise", sensor_noise))
    if noise.ndim != 1 or noise.size not in (1, len(measured)):
        raise RequestError(f"sensor_noise has {noise.size} values for {len(measured)} measured controller inputs "
                         f"({', '.join(measured)}): expected one, or one per input")
    noise = np.broadcast_to(noise, (len(measured),)).copy()
    if np.any(noise < 0):
        raise RequestError(f"sensor_noise = {sensor_noise!r}: expected standard deviations >= 0")

    if modes is None or not modes.complete:
        modes = modal_analysis(fe, method="dense")
    wanted = list(outputs)
    # the sample-by-sample paths (energy, nonlinear) record every output; the block path only the wanted ones
    recorded = list(OUTPUTS) if (energy or nonlinear) else wanted
    W = np.concatenate([np.zeros((len(recorded), 3, modes.omega.size)), _input_weights(measured, fe, modes)])
    W[: len(recorded), 0] = fe.output_matrix(recorded) @ modes.shapes
    if nonlinear:
        prop = ClosedLoopPlant(fe, modes, [*OUTPUTS, *measured], W, dt)
    else:
        prop = ModalPropagator(modes.omega, modes.modal_damping, modes.shapes.T @ fe.B, W, dt, scheme=scheme)

    n_s = max(1, math.ceil(t_end / Ts - 1e-9))
    n_t = n_s * n_sub + 1
    t = np.arange(n_t) * dt
    y = np.empty((W.shape[0], n_t))
    u = np.zeros(n_t)
    u_cmd = np.zeros(n_t)
    n_xc = controller.nstates
    # one matrix-vector product per sample: [xc_next; u] = [[Ac, Bc], [Cc, Dc]] [xc; inputs]
    n_in = len(names)
    step_matrix = np.block([[np.asarray(controller.A, dtype=float).reshape(n_xc, n_xc),
                             np.asarray(controller.B, dtype=float).reshape(n_xc, n_in)],
                            [np.asarray(controller.C, dtype=float).reshape(1, n_xc),
                             np.asarray(controller.D, dtype=float).reshape(1, n_in)]])
    state_and_input = np.zeros(n_xc + len(names))
    target_idx = names.index("target") if "target" in names else None
    sens_idx = [names.index(n) for n in measured]
    ff = np.zeros(n_s) if feedforward is None else finite_array("feedforward", feedforward)
    if ff.shape != (n_s,):
        raise RequestError(f"feedforward has shape {ff.shape}: expected ({n_s},), one torque per sample")
    ref = np.zeros((len(measured), n_s)) if reference is None else finite_array("reference", reference)
    if ref.shape != (len(measured), n_s):
        raise RequestError(f"reference has shape {ref.shape}: expected ({len(measured)}, {n_s}), one row per "
                         f"measured input and one column per sample")
    # all the noise up front: the same draws whatever the loop does, so runs are reproducible
    draws = np.random.default_rng(seed).standard_normal((n_s, len(measured))).T * noise[:, None]
    raw = np.empty((len(measured), n_s))
    meas = np.zeros((len(measured), n_s))
    xcs = np.empty((n_xc, n_s))
    inp = state_and_input[n_xc:]
    if target_idx is not None:
        inp[target_idx] = target
    n_out = len(recorded)
    y[:, 0] = prop.output()
    commands = np.empty(n_s)
    start = time.perf_counter()
    step_report = max(1, n_s // 10)

    noisy, tracking = bool(np.any(noise)), reference is not None

    def decide(s: int, reading: np.ndarray) -> float:
        raw[:, s] = reading + draws[:, s] if noisy else reading
        if s >= delay:
            meas[:, s] = raw[:, s - delay]
        inp[sens_idx] = meas[:, s] - ref[:, s] if tracking else meas[:, s]
        xcs[:, s] = state_and_input[:n_xc]
        nxt = step_matrix @ state_and_input
        command = float(nxt[-1]) + ff[s]
        state_and_input[:n_xc] = nxt[:n_xc]
        commands[s] = command
        if progress and (s + 1) % step_report == 0:
            print(f"closed loop: {100 * (s + 1) // n_s:3d} %", file=sys.stderr, flush=True)
        return command if torque_max is None else min(max(command, -torque_max), torque_max)

    block = _block_length(n_s, n_sub, W.shape[0], modes.omega.size)
    if energy or not isinstance(prop, ModalPropagator) or not block:  # sample by sample
        ran = prop.run_held(n_s, n_sub, np.arange(n_out, W.shape[0]), decide, keep_states=energy)
        z_hist, free_hist, applied_hist = ran[:3]
        y[:, 1:] = prop.held_outputs(z_hist, free_hist, applied_hist, n_sub)
    else:  # a block of samples at a time: one vector operation per sample
        ctrl = tuple(np.atleast_2d(step_matrix[a, b]) for a, b in (
            (slice(0, n_xc), slice(0, n_xc)), (slice(0, n_xc), slice(n_xc, None)),
            (slice(n_xc, None), slice(0, n_xc)), (slice(n_xc, None), slice(n_xc, None))))
        exogenous = np.zeros((n_s, n_in))
        if target_idx is not None:
            exogenous[:, target_idx] = target
        exogenous[:, sens_idx] = -ref.T
        applied_hist, y_fine = _run_blocks(prop, block, n_s, n_sub, n_out, ctrl, sens_idx, exogenous, draws, ff,
                                           delay, torque_max, raw, meas, xcs, commands, progress)
        y[:n_out, 1:] = y_fine  # the measured-input rows are only read by the loop
    u[:-1] = np.repeat(applied_hist, n_sub)
    u_cmd[:-1] = np.repeat(commands, n_sub)
    u[-1], u_cmd[-1] = u[-2], u_cmd[-2]
    energies = None
    if energy:
        kinetic, strain = prop.energies(ran[3], ran[4])
        shaft = y[list(OUTPUTS).index("hub_angle"), ::n_sub][:n_s]
        # a held torque does work u_s (theta_{s+1} - theta_s) over each sample
        work = np.concatenate([[0.0], np.cumsum(applied_hist[:-1] * np.diff(shaft))])
        energies = MappingProxyType({"kinetic": kinetic, "strain": strain, "work": work,
                                     "dissipated": work - (kinetic + strain) + (kinetic[0] + strain[0])})
    return ClosedLoopResult(
        t=t,
        u=u,
        u_command=u_cmd,
        y=MappingProxyType({k: v for k, v in zip(recorded, y[:n_out]) if k in wanted} | (prop.tip if nonlinear else {})),
        rigid_angle=zoh_free_mode(u / fe.hub_axis_inertia, dt)[0],
        energy=energies,
        t_sample=np.arange(n_s) * Ts,
        measurements=meas,
        controller_states=xcs,
        input_names=tuple(measured),
        target=float(target),
        sample_time=Ts,
        dt=float(dt),
        wall_time_s=time.perf_counter() - start,
    )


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


def _run_blocks(prop: ModalPropagator, B: int, n_s: int, n_sub: int, n_out: int, ctrl: tuple, sens_idx: list[int],
                exogenous: np.ndarray, draws: np.ndarray, ff: np.ndarray, delay: int, torque_max: float | None,
                raw: np.ndarray, meas: np.ndarray, xcs: np.ndarray, commands: np.ndarray, progress: bool):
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

    Fills ``raw, meas, xcs, commands`` (per sample); returns the applied
    torques (n_s,) and the outputs at every step after the start,
    (n_out, n_s n_sub).
    """
    Ac, Bc, Cc, Dc = ctrl
    n_xc, n_in = Bc.shape
    n_m = len(sens_idx)
    tab = prop.block_tables(n_sub, B)
    tab["z_out"] = _flush(tab["z_out"])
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
    P, alpha, beta, b_free, T = (tab[k] for k in ("P", "alpha", "beta", "b_free", "T"))
    n_live = P.size
    n_blocks = -(-n_s // B)
    padded = n_blocks * B
    # what does not depend on the loop, for all blocks at once: the exogenous inputs' share of the
    # commands and of the controller states
    exo = np.zeros((padded, n_in))
    exo[:n_s] = exogenous
    exo_blocks = exo.reshape(n_blocks, B * n_in).T
    ff_pad = np.zeros(padded)
    ff_pad[:n_s] = ff
    cmd_exo = KT @ exo_blocks + ff_pad.reshape(n_blocks, B).T  # (B, n_blocks)
    xc_exo = XT @ exo_blocks  # ((B+1) n_xc, n_blocks)
    sens_cols = (np.arange(B)[:, None] * n_in + np.asarray(sens_idx)[None, :]).ravel()
    KT_s, XT_s = KT[:, sens_cols], XT[:, sens_cols]
    w_full = _flush(P[:, None] ** (B - 1 - np.arange(B))[None, :])
    P_B = _flush(w_full[:, 0] * P)
    lag_full = B - np.arange(B) - 0.5
    z = prop.z[:n_live].copy()
    d, v = (prop.x_free[0], prop.x_free[1]) if prop._free is not None else (0.0, 0.0)
    u_prev = prop.u
    xc = np.zeros(n_xc)
    starts = np.zeros((2 * n_live + 3, n_blocks))  # [Re z; Im z; d; v; u_prev] at each block start
    U = np.zeros((B, n_blocks))
    lo, hi = (-np.inf, np.inf) if torque_max is None else (-torque_max, torque_max)
    report = max(1, n_blocks // 10)
    for b in range(n_blocks):
        s0 = b * B
        L = min(B, n_s - s0)
        starts[:, b] = np.concatenate([z.real, z.imag, [d, v, u_prev]])
        free = (Rz[: L * n_m] @ starts[: 2 * n_live, b]).reshape(L, n_m) + d * Rd[:L] + v * Rv[:L] + u_prev * Rprev[:L]
        # raw readings: final before this block, the torque-free part within it (completed below)
        raw[:, s0:s0 + L] = free.T + draws[:, s0:s0 + L]
        src = np.arange(s0, s0 + L) - delay  # the sample each measurement was taken at
        taken = src >= 0
        sensed = np.zeros((L, n_m))
        sensed[taken] = raw[:, src[taken]].T
        cmd = Oc[:L] @ xc + cmd_exo[:L, b] + KT_s[:L, : L * n_m] @ sensed.ravel()
        u = U[:, b]
        u[:L] = la.solve_triangular(loop_matrix[:L, :L], cmd, lower=True, unit_diagonal=True, check_finite=False)
        if u[:L].min() < lo or u[:L].max() > hi:  # the saturation acts in this block: sample by sample
            for j in range(L):
                c = float(cmd[j])
                u[j] = c = lo if c < lo else hi if c > hi else c
                cmd[j + 1:L] += c * t_cmd[1:L - j]
        else:
            cmd = u[:L].copy()  # unsaturated: each command is the torque applied
        commands[s0:s0 + L] = cmd
        raw[:, s0:s0 + L] += (RT[: L * n_m, :L] @ u[:L]).reshape(L, n_m).T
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
    # the outputs at every step, all blocks at once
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
    Y = Y.reshape(n_out, B * n_sub, n_blocks).transpose(0, 2, 1).reshape(n_out, -1)[:, : n_s * n_sub]
    return U.T.ravel()[:n_s], Y


def move_metrics(
    t: np.ndarray,
    y: Mapping[str, np.ndarray],
    u: np.ndarray,
    target: float,
    length: float,
    move_end: float,
    band: float = 0.02,
) -> dict[str, float]:
    """Metrics of a rest-to-rest move to ``target``.

    Parameters
    ----------
    t : ndarray, shape (n_t,)
        Time [s].
    y : mapping
        ``tip_position``, ``tip_deflection``, ``hub_angle`` histories.
    u : ndarray, shape (n_t,)
        Applied torque [N m].
    target : float
        Target hub angle [rad]; the tip should end at ``length · target``.
    length : float
        Arm length [m].
    move_end : float
        End of the nominal move [s]: residual vibration is measured after it.
    band : float
        Settling band, as a fraction of the tip's travel.

    Returns
    -------
    dict
        ``settling_time_s`` (last time the tip is outside the band; ``inf``
        if it never settles), ``peak_tip_deflection_m``, ``residual_tip_rms_m``
        and ``residual_tip_peak_m`` (tip error after ``move_end``),
        ``peak_torque_nm``, ``final_hub_angle_rad``, ``energy_j``
        (``∫ |τ θ̇_shaft| dt``).
    """
    tip_goal = length * target
    err = y["tip_position"] - tip_goal
    tol = band * max(abs(tip_goal), 1e-12)
    outside = np.flatnonzero(np.abs(err) > tol)
    if outside.size == 0:
        settling = 0.0
    elif outside[-1] == t.size - 1:
        settling = math.inf
    else:
        settling = float(t[outside[-1] + 1])
    after = t >= move_end
    residual = err[after] if after.any() else err[-1:]
    hub = y["hub_angle"]
    return {
        "settling_time_s": settling,
        "peak_tip_deflection_m": float(np.max(np.abs(y["tip_deflection"]))),
        "residual_tip_rms_m": float(np.sqrt(np.mean(residual**2))),
        "residual_tip_peak_m": float(np.max(np.abs(residual))),
        "peak_torque_nm": float(np.max(np.abs(u))),
        "final_hub_angle_rad": float(hub[-1]),
        "energy_j": float(np.sum(np.abs(u[:-1] * np.diff(hub)))),
    }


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
        ``{"open_loop": {...}, "closed_loop": {...}}`` from :func:`move_metrics`,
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
            **{run: {k: _json_number(v) for k, v in m.items()} for run, m in self.metrics.items()},
            "closed_loop_stable": self.closed_loop_stable,
            **self.verdict.summary(),
            "damping_margin": _json_number(self.damping_margin),
            "spillover_robust": self.spillover_robust,
            "elements": self.elements,
            "design": spec.design,
            "n_modes": self.design.plant.nstates // 2 - 1,
            "sensors": list(self.design.sensors) if spec.design == "lqg" else [],
            "sample_time_s": spec.sample_time,
            "target_rad": spec.target,
            "bangbang_time_s": self.bangbang_time,
            # no open-loop vibration (a stay-put move): nothing to reduce, no ratio
            "vibration_reduction": (ol["residual_tip_rms_m"] / max(cl["residual_tip_rms_m"], 1e-300)
                                    if ol["residual_tip_rms_m"] > 0 else None),
            "wall_time_s": self.closed_loop.wall_time_s,
        }
        if margins is not None:
            out |= {"gain_margin": _json_number(margins.gain_margin),
                    "phase_margin_deg": _json_number(margins.phase_margin),
                    "peak_sensitivity": margins.peak_sensitivity}
        if self.linearity is not None:
            out["linearity"] = dict(self.linearity["closed_loop"])
            out["open_loop_linearity"] = dict(self.linearity["open_loop"])
        return out


def _json_number(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _residual_window(spec: ControlSpec) -> float:
    """Residual vibration is measured over the last quarter of the run."""
    return 0.75 * spec.t_end


def verify_move(fe: FEModel, controller: control.StateSpace, spec: ControlSpec, modes: ModalResult | None = None,
                progress: bool = False, nonlinear: bool = False) -> tuple[ClosedLoopResult, dict[str, float]]:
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

    Returns
    -------
    closed_loop : ClosedLoopResult
    metrics : dict
        :func:`move_metrics`, residual vibration over the last quarter of the run.
    """
    noise = np.asarray(spec.noise_std, dtype=float)
    measured = [n for n in controller.input_labels if n != "target"]
    if noise.size not in (1, len(measured)):
        raise RequestError(f"[control.{spec.name}] noise_std has {noise.size} values for {len(measured)} sensors "
                         f"({', '.join(measured)}): expected one, or one per sensor")
    closed = simulate_closed_loop(fe, controller, spec.t_end, spec.dt, target=spec.target,
                                  torque_max=spec.torque_max, sensor_noise=noise, delay=spec.delay, seed=spec.seed,
                                  modes=modes, progress=progress, nonlinear=nonlinear)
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
    if spec.verify_elements is None or spec.verify_elements == arm.elements:
        return assemble(arm)
    return assemble(dataclasses.replace(arm, elements=spec.verify_elements))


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
    design = design_controller(fe, spec, modes)
    closed, closed_metrics = verify_move(fe, design.controller, spec, modes, progress=progress, nonlinear=nonlinear)
    # staying put (target 0): the open-loop comparison is no torque at all
    bang = (TorqueProfile("bangbang", amplitude=math.copysign(spec.torque_max, spec.target), duration=T) if T > 0
            else TorqueProfile("pulse", amplitude=0.0, duration=spec.t_end))
    linearity = None
    if nonlinear:
        open_ = simulate_nonlinear(fe, bang, spec.t_end, spec.dt, progress=progress)
        chord_rate = np.gradient(closed.y["chord_angle"], closed.dt)
        linear_loop, _ = verify_move(fe, design.controller, spec, modes)
        linearity = MappingProxyType({
            "closed_loop": linearity_verdict(closed.y, linear_loop.y, float(np.abs(chord_rate).max())),
            "open_loop": open_.linearity})
    else:
        open_ = simulate(fe, bang, spec.t_end, spec.dt, modes=modes)
    metrics = {
        "open_loop": move_metrics(open_.t, open_.y, open_.u, spec.target, fe.arm.length, _residual_window(spec)),
        "closed_loop": closed_metrics,
    }
    verdict = closed_loop_verdict(fe, design.controller, modes=modes, delay=spec.delay)
    zeta = damping_margin(fe, design.controller, modes=modes, delay=spec.delay, rtol=zeta_rtol, verdict=verdict)
    estimates = {}
    if design.observer is not None:
        P = design.plant
        # the observer's states by name: it may also track residual modes and a roll-off filter
        labels = list(design.controller.state_labels)
        idx = [labels.index(f"xhat_{s}") for s in P.state_labels]
        n_sub = round(closed.sample_time / closed.dt)
        for name in ("hub_angle", "tip_position"):
            held = np.asarray(P.C)[P.output_labels.index(name)] @ closed.controller_states[idx]
            estimates[name] = np.append(np.repeat(held, n_sub), held[-1])
    return MoveComparison(design, closed, open_, T, metrics, MappingProxyType(estimates), verdict, zeta,
                          fe.n_elements, linearity)


def _residual(t, y, goal_tip, move_end):
    after = t >= move_end - 1e-12
    err = y["tip_position"][after] - goal_tip
    return {
        "residual_tip_rms_m": float(np.sqrt(np.mean(err**2))),
        "residual_tip_peak_m": float(np.max(np.abs(err))),
        "final_hub_angle_rad": float(y["hub_angle"][-1]),
    }


def payload_error(fe: FEModel, extra_mass: float = 0.05) -> FEModel:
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
    dict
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
    out = {name: {**_residual(r.t, r.y, goal, end), "move_time_s": end, **_linearity(r)}
           for name, (r, end) in runs.items()}

    target = perturbed if perturbed is not None else fe
    target_modes = modal_analysis(target, method="dense")
    r = _replay(target, plan.profile(), t_end, dt, target_modes, nonlinear)
    out["plan_model_error"] = {**_residual(r.t, r.y, goal, T), "move_time_s": T, **_linearity(r)}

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
        out["plan_lqr"] = {**dict.fromkeys(_RESIDUAL_KEYS), **tracked}
        return out
    cl = simulate_closed_loop(target, controller, n_s * sample_time, sample_time / n_sub, modes=target_modes,
                              feedforward=u_ff, reference=x_ref[order], nonlinear=nonlinear)
    residual = _residual(cl.t, cl.y, goal, T)
    if not _bounded(cl.y["tip_position"], fe.arm.length):
        out["plan_lqr"] = {**dict.fromkeys(_RESIDUAL_KEYS), **tracked, "diverged": True}
    else:
        out["plan_lqr"] = {**residual, **tracked}
    return out


def _linearity(run: SimulationResult) -> dict:
    """``{"linearity": verdict}`` of a nonlinear replay, nothing for a linear one."""
    verdict = getattr(run, "linearity", None)
    return {} if verdict is None else {"linearity": dict(verdict)}


#: The keys of a replay's residual (``None`` when there is no trustworthy number).
_RESIDUAL_KEYS = ("residual_tip_rms_m", "residual_tip_peak_m", "final_hub_angle_rad")


def _bounded(tip: np.ndarray, length: float) -> bool:
    """A replay that stayed finite and within a hundred arm lengths (a rotating arm's tip cannot go further)."""
    return bool(np.all(np.isfinite(tip)) and np.abs(tip).max(initial=0.0) <= 100 * length)
