"""Open-loop Newmark simulation of the full FE arm under a hub torque.

:func:`simulate` integrates ``M q̈ + C q̇ + K q = B τ(t)`` on the *full* FE
model with the Newmark/HHT-α scheme of :mod:`flexctrl.newmark`.  Damping is
classical, so the scheme decouples exactly in the complete modal basis:

- ``method="modal"``: the scheme's own per-mode recurrences, summed.  A load
  history known in advance is applied by convolution with the recurrences'
  exact impulse responses (time-blocked matrix products and one FFT), which is
  the same discrete solution as stepping, without a Python loop.  Its cost is
  the dense eigen-solve, ~N³, plus ~N per step.
- ``method="physical"``: the :class:`flexctrl.newmark.Newmark` stepper on the
  sparse physical matrices, ~N per step in a Python loop, for fine meshes
  and short runs.

``method="auto"`` picks the cheaper of the two for the size and the number of
steps (:func:`auto_method`, a cost model measured on both), so there is no jump
in run time at any mesh size; modal damping, ``scheme="exact"`` and a given
complete modal basis always take the modal path.

The torque is sampled as cell means (:func:`flexctrl.torque.sample_torque`), so
a bang-bang switch keeps its impulse.  The rigid-arm reference of the paper's
Fig. 5, ``I_O φ̈ = τ``, is integrated alongside with the same scheme.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np
import scipy.sparse as sp

from ._validate import expect_type, positive_number
from .fe import OUTPUTS, FEModel
from .limits import check_steps
from .modal import ModalResult, modal_analysis
from .newmark import (Newmark, defective_modes, diagonal_poles, memoryless, modal_amplification, newmark_parameters,
                      zoh_amplification)
from .torque import TorqueProfile, sample_torque
from .errors import RequestError

__all__ = ["SimulationResult", "auto_method", "initial_undershoot", "simulate", "time_grid"]

# Cost model of the two methods [s], n = DOFs, n_t = steps, fitted to single-thread OpenBLAS runs
# (2 s at 1e-4 and 0.5 s at 1e-4, 100-800 elements, this 2-core box): the dense eigen-solve
# 0.30 s at 801 DOFs and 2.1 s at 1601 (~N³), the modal convolution ~2.4e-8 s per DOF-step, the
# physical stepper 0.22 ms per step at 801 DOFs and 0.37 ms at 1601.
_EIGEN_S_PER_DOF3 = 5.5e-10
_CONVOLUTION_S_PER_DOF_STEP = 2.4e-8
_STEPPER_S_PER_STEP = 7.0e-5
_STEPPER_S_PER_DOF_STEP = 1.9e-7


def auto_method(fe: FEModel, n_steps: int, *, modes: ModalResult | None = None, scheme: str = "newmark") -> str:
    """The method :func:`simulate` uses with ``method="auto"``: ``"modal"`` or ``"physical"``.

    Modal when it is the only exact choice (modal damping has no physical
    ``C``; ``scheme="exact"`` is modal) or when a complete basis is given;
    otherwise whichever the cost model predicts faster: the dense eigen-solve
    (~N³) and convolution (~N n_t) against the stepper (~N n_t with a larger
    constant and a fixed cost per step).

    Parameters
    ----------
    fe : FEModel
    n_steps : int
        Time steps of the run.
    modes : ModalResult, optional
    scheme : str

    Returns
    -------
    str
    """
    if (modes is not None and modes.complete) or fe.C is None or scheme == "exact":
        return "modal"
    n = fe.n_dof
    modal = _EIGEN_S_PER_DOF3 * n**3 + _CONVOLUTION_S_PER_DOF_STEP * n * n_steps
    physical = (_STEPPER_S_PER_STEP + _STEPPER_S_PER_DOF_STEP * n) * n_steps
    return "modal" if modal <= physical else "physical"


@dataclass(frozen=True, eq=False)
class SimulationResult:
    """Time histories of one simulation (time is the last axis).

    Attributes
    ----------
    t : ndarray, shape (n_t,)
        Time [s].
    u : ndarray, shape (n_t,)
        Hub torque samples used by the scheme [N m].
    y : mapping of str to ndarray, shape (n_t,)
        Outputs of the FE model by name (units in :data:`flexctrl.OUTPUT_UNITS`).
    rigid_angle : ndarray, shape (n_t,)
        Rigid-arm reference ``I_O φ̈ = τ`` [rad] (the paper's Fig. 5).
    q, qd, qdd : ndarray, shape (n_dof, n_t), or None
        Generalised coordinates and their rates, when ``states=True``.
    energy : mapping of str to ndarray, shape (n_t,), or None
        ``kinetic``, ``strain``, ``work`` (done by the torque) and
        ``dissipated`` [J], when ``energy=True``.
    dt : float
        Step used [s].
    method : str
        ``"modal"`` or ``"physical"``.
    scheme : str
        ``"newmark"`` or ``"exact"``.
    wall_time_s : float
        Wall-clock time of the integration [s].
    """

    t: np.ndarray
    u: np.ndarray
    y: Mapping[str, np.ndarray]
    rigid_angle: np.ndarray
    q: np.ndarray | None
    qd: np.ndarray | None
    qdd: np.ndarray | None
    energy: Mapping[str, np.ndarray] | None
    dt: float
    method: str
    scheme: str
    wall_time_s: float

    @property
    def steps(self) -> int:
        """Number of time steps."""
        return self.t.size - 1

    def outputs(self, names: Sequence[str] | None = None) -> np.ndarray:
        """Stack outputs, shape (n_y, n_t)."""
        names = list(self.y) if names is None else list(names)
        return np.array([self.y[n] for n in names])

    def table(self) -> dict[str, np.ndarray]:
        """Columns of ``response.csv``: ``t, torque``, the outputs, ``rigid_angle``."""
        return {"t": self.t, "torque": self.u, **self.y, "rigid_angle": self.rigid_angle}

    def summary(self) -> dict[str, float]:
        """Scalar results (the ``flexctrl simulate --json`` keys); needs ``tip_position`` and ``hub_angle``."""
        tip = self.y["tip_position"]
        return {
            "t_end": float(self.t[-1]),
            "dt": self.dt,
            "steps": self.steps,
            "method": self.method,
            "tip_position_final": float(tip[-1]),
            "tip_position_min": float(tip.min()),
            "tip_position_max": float(tip.max()),
            "tip_initial_undershoot": initial_undershoot(tip),
            "hub_angle_final": float(self.y["hub_angle"][-1]),
            "rigid_angle_final": float(self.rigid_angle[-1]),
            "wall_time_s": self.wall_time_s,
        }


def initial_undershoot(y: np.ndarray) -> float:
    """Most negative value of ``y`` before it first turns positive (0 if it never dips)."""
    negative = np.flatnonzero(y < 0)
    if negative.size == 0:
        return 0.0
    start = negative[0]
    back = np.flatnonzero(y[start:] >= 0)
    stop = start + (back[0] if back.size else y.size - start)
    return float(y[start:stop].min())


def initial_conditions(n: int, q0, qd0) -> tuple[np.ndarray, np.ndarray]:
    """``q0, qd0`` as arrays of ``n`` finite values (rest when None), or a clear refusal."""
    q0 = np.zeros(n) if q0 is None else np.asarray(q0, dtype=float)
    qd0 = np.zeros(n) if qd0 is None else np.asarray(qd0, dtype=float)
    for name, v in (("q0", q0), ("qd0", qd0)):
        if v.shape != (n,) or not np.all(np.isfinite(v)):
            raise RequestError(f"{name} has shape {v.shape}: expected {n} finite values (n_dof)")
    return q0, qd0


def time_grid(t_end: float, dt: float) -> np.ndarray:
    """Uniform grid from 0 to ``t_end`` with step at most ``dt``.

    Parameters
    ----------
    t_end : float
        Final time [s], > 0.
    dt : float
        Largest step [s], ``0 < dt <= t_end``.

    Returns
    -------
    t : ndarray, shape (ceil(t_end / dt) + 1,)
    """
    for name, value in (("t_end", t_end), ("dt", dt)):
        positive_number(name, value, "a finite time > 0 [s]")
    if dt > t_end:
        raise RequestError(f"dt = {dt!r}: expected dt <= t_end = {t_end!r} [s]")
    n = max(1, math.ceil(t_end / dt - 1e-9))
    return np.linspace(0.0, float(t_end), n + 1)


def _free_mode(f: np.ndarray, h: float, beta: float, gamma: float, alpha: float,
               d0: float = 0.0, v0: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The scheme on ``ẍ = f`` (no stiffness, no damping), vectorised."""
    a = np.empty_like(f)
    a[0] = f[0]
    a[1:] = (1 + alpha) * f[1:] - alpha * f[:-1]
    v = np.empty_like(f)
    v[0] = v0
    v[1:] = v0 + h * np.cumsum((1 - gamma) * a[:-1] + gamma * a[1:])
    d = np.empty_like(f)
    d[0] = d0
    d[1:] = d0 + np.cumsum(h * v[:-1] + h * h * ((0.5 - beta) * a[:-1] + beta * a[1:]))
    return d, v, a


def zoh_free_mode(f: np.ndarray, h: float, d0: float = 0.0, v0: float = 0.0
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact ``ẍ = f`` with ``f`` held over each step."""
    v = np.concatenate([[v0], v0 + h * np.cumsum(f[:-1])])
    d = np.concatenate([[d0], d0 + np.cumsum(h * v[:-1] + h * h / 2 * f[:-1])])
    return d, v, f.copy()


def _exp_sums(coef: np.ndarray, lam: np.ndarray, n_t: int, block: int = 256) -> np.ndarray:
    """``Re Σ_p coef[r, p] lam[p]**j`` for ``j < n_t``, shape (n_r, n_t).

    Time is split into blocks, ``lam**(b m + j) = lam**(b m) lam**j``, so the
    whole table is one complex matrix product.
    """
    zero = memoryless(lam)
    out = np.zeros((coef.shape[0], n_t))
    out[:, 0] = coef[:, zero].sum(axis=1).real  # a zero pole only acts at j = 0
    coef, lam = coef[:, ~zero], lam[~zero]
    if lam.size == 0:
        return out
    m = min(block, n_t)
    n_b = -(-n_t // m)
    log_lam = np.log(lam)
    powers = np.exp(log_lam[:, None] * np.arange(m)[None, :])
    starts = np.exp(log_lam[None, :] * (np.arange(n_b) * m)[:, None])
    S = (coef[:, None, :] * starts[None, :, :]).reshape(-1, lam.size)
    # Re(S P) as one real product
    real = np.concatenate([S.real, -S.imag], axis=1) @ np.concatenate([powers.real, powers.imag])
    out += real.reshape(coef.shape[0], n_b * m)[:, :n_t]
    return out


def _power_sums(W: np.ndarray, A: np.ndarray, vecs: np.ndarray, n_t: int, block: int = 256) -> np.ndarray:
    """``Σ_i W[:, :, i] A_i^j vecs[k, i]`` for ``j < n_t``, shape (n_k, n_r, n_t), by real matrix powers.

    For recurrences that cannot be diagonalised (repeated poles).  Time is
    blocked as in :func:`_exp_sums`, ``A^(b m + j) = A^(b m) A^j``, so the table
    is one real matrix product.

    W : (n_r, 3, n) output weights; A : (n, 3, 3); vecs : (n_k, n, 3).
    """
    n = A.shape[0]
    m = min(block, n_t)
    n_b = -(-n_t // m)
    right = np.empty((vecs.shape[0], m, n, 3))  # A^j v
    cur = vecs
    for j in range(m):
        right[:, j] = cur
        cur = np.einsum("nab,knb->kna", A, cur)
    A_m = np.linalg.matrix_power(A, m)
    left = np.empty((W.shape[0], n_b, n, 3))  # W A^(b m)
    cur = np.transpose(W, (0, 2, 1))
    for b in range(n_b):
        left[:, b] = cur
        cur = np.einsum("rna,nab->rnb", cur, A_m)
    out = left.reshape(-1, n * 3) @ right.reshape(vecs.shape[0] * m, n * 3).T  # (n_r n_b, n_k m)
    out = out.reshape(W.shape[0], n_b, vecs.shape[0], m).transpose(2, 0, 1, 3)
    return out.reshape(vecs.shape[0], W.shape[0], n_b * m)[:, :, :n_t]


def _causal_convolution(kernels: np.ndarray, u: np.ndarray, max_jumps: int = 64) -> np.ndarray:
    """``y[:, n] = Σ_{j<=n} kernels[:, j] u[n - j]``, shape (n_r, n_t).

    A piecewise-constant input (few jumps) is a sum of delayed steps, whose
    responses are running sums of the kernel: exact and cheaper than an FFT.
    """
    n_t = u.size
    jumps = np.diff(u, prepend=0.0)
    where = np.flatnonzero(jumps)
    if where.size > max_jumps:
        from scipy.signal import fftconvolve  # scipy.signal costs ~0.5 s of start-up: only here

        return fftconvolve(kernels, u[None, :], axes=1)[:, :n_t]
    steps = np.cumsum(kernels, axis=1)
    y = np.zeros_like(kernels)
    for k in where:
        y[:, k:] += jumps[k] * steps[:, : n_t - k]
    return y


def _modal_convolution(omega, c, b, W, u, recurrence, free_mode, x0):
    """Outputs ``Σ_modes W x`` of per-mode recurrences, without stepping.

    W : (n_out, 3, n_modes) weights of modal (d, v, a); x0 : (n_modes, 3);
    recurrence(omega, c) -> (A, l1, l0) for the flexible modes;
    free_mode(f, d0, v0) -> (d, v, a) for modes with neither stiffness nor damping.
    """
    n_t = u.size
    free = (omega == 0) & (c == 0)
    y = np.zeros((W.shape[0], n_t))
    for i in np.flatnonzero(free):
        d, v, a = free_mode(b[i] * u, x0[i, 0], x0[i, 1])
        y += W[:, 0, i, None] * d + W[:, 1, i, None] * v + W[:, 2, i, None] * a
    flex = ~free
    if not flex.any():
        return y
    A, l1, l0 = recurrence(omega[flex], c[flex])
    # a load that only sets the acceleration, in a scheme where the acceleration never feeds back,
    # reaches no displacement or velocity output (the exact ZOH flow)
    p1_silent = not np.any(A[:, :, 2]) and not np.any(l1[:, :2]) and not np.any(W[:, 2])
    kinds = [("p1", not p1_silent), ("p0", bool(np.any(l0))), ("z0", bool(np.any(x0[flex])))]
    kinds = [k for k, used in kinds if used]
    vecs = {"p1": l1 * b[flex, None], "p0": l0 * b[flex, None], "z0": x0[flex]}
    W_flex = W[:, :, flex]
    # repeated poles (critical damping, fast overdamped poles underflowing onto the zero pole) are
    # summed by real matrix powers; the others in complex-diagonal form
    direct = defective_modes(A)
    diag = ~direct
    poles = diagonal_poles(A[diag], vecs["p1"][diag], vecs["p0"][diag], vecs["z0"][diag])
    G = np.einsum("ocp,pc->op", W_flex[:, :, diag][:, :, poles["mode"]], poles["left"])
    coef = np.concatenate([G * poles[k] for k in kinds])
    table = _exp_sums(coef, poles["lam"], n_t).reshape(len(kinds), W.shape[0], n_t)
    if direct.any():
        table += _power_sums(W_flex[:, :, direct], A[direct], np.stack([vecs[k][direct] for k in kinds]), n_t)
    kernels = dict(zip(kinds, table))
    u_after = u.copy()
    u_after[0] = 0.0  # f_0 enters only through the initial state
    if "p1" in kernels:
        y += _causal_convolution(kernels["p1"], u_after)
    if "p0" in kernels:
        y[:, 1:] += _causal_convolution(kernels["p0"], u)[:, : n_t - 1]
    if "z0" in kernels:
        y += kernels["z0"]
    return y


class Progress:
    """Prints percentage complete to stderr for long loops."""

    def __init__(self, enabled: bool, total: int, label: str) -> None:
        self.enabled, self.total, self.label, self.next = enabled, total, label, 0.1

    def __call__(self, k: int) -> None:
        if self.enabled and k >= self.next * self.total:
            print(f"{self.label}: {100 * k // self.total:3d} %", file=sys.stderr, flush=True)
            self.next += 0.1


def simulate(
    fe: FEModel,
    torque: TorqueProfile | Callable[[float], float] | np.ndarray,
    t_end: float,
    dt: float,
    *,
    modes: ModalResult | None = None,
    q0: np.ndarray | None = None,
    qd0: np.ndarray | None = None,
    beta: float | None = None,
    gamma: float | None = None,
    alpha: float = 0.0,
    scheme: str = "newmark",
    method: str = "auto",
    outputs: Sequence[str] = OUTPUTS,
    states: bool = False,
    energy: bool = False,
    progress: bool = False,
) -> SimulationResult:
    """Newmark simulation of the full FE model under a hub torque.

    Parameters
    ----------
    fe : FEModel
        The full FE model.
    torque : TorqueProfile, callable or array_like, shape (n_t,)
        Hub torque [N m]: a profile (sampled exactly as cell means), a function
        of time (sampled point-wise), or the samples on the grid.
    t_end : float
        Final time [s], > 0.
    dt : float
        Largest step [s], ``0 < dt <= t_end``; the grid is uniform with
        ``ceil(t_end / dt)`` steps.
    modes : ModalResult, optional
        A complete modal basis of ``fe`` to reuse (``method="modal"``).
    q0, qd0 : array_like, shape (n_dof,), optional
        Initial coordinates and rates (default zero, as the paper); ``q̈(0)``
        is consistent with them.
    beta, gamma, alpha : float, optional
        Newmark / HHT-α parameters (default average acceleration).
    scheme : {"newmark", "exact"}
        ``newmark``: the paper's integrator.  ``exact``: each mode's exact
        flow under a torque held over each step (interval means, so switches
        on the grid are exact); no period error at any ``ω dt``, modal method
        only, no ``states`` or ``energy``.
    method : {"auto", "modal", "physical"}
        See the module docstring; ``auto`` is :func:`auto_method`.
    outputs : sequence of str
        Names from :data:`flexctrl.OUTPUTS` to record.
    states : bool
        Also return ``q, qd, qdd`` (n_dof, n_t).
    energy : bool
        Also return kinetic and strain energy, work and dissipation.
    progress : bool
        Print progress of stepping loops to stderr.

    Returns
    -------
    SimulationResult

    Raises
    ------
    ValueError
        Bad times, scheme parameters, initial conditions, output names, a
        non-finite torque, or a grid above :data:`flexctrl.limits.MAX_STEPS`.
    TypeError
        ``fe`` is not an :class:`FEModel`, or the torque is not a number.
    """
    expect_type("simulate(fe)", fe, FEModel)
    beta, gamma, alpha = newmark_parameters(beta, gamma, alpha)
    if scheme not in ("newmark", "exact"):
        raise RequestError(f"scheme = {scheme!r}: expected 'newmark' or 'exact'")
    outputs = [outputs] if isinstance(outputs, str) else list(outputs)
    check_steps(t_end, dt, rows=len(outputs) + 3 + (3 * fe.n_dof if states or energy else 0))
    t = time_grid(t_end, dt)
    h = float(t[1] - t[0])
    u = sample_torque(torque, t, rule="node" if scheme == "newmark" else "interval")
    C_y = fe.output_matrix(outputs)
    method = _chosen_method(fe, method, t.size - 1, modes, scheme, states or energy)
    q0, qd0 = initial_conditions(fe.n_dof, q0, qd0)
    recurrence, free_mode = _scheme_maps(scheme, h, beta, gamma, alpha)

    start = time.perf_counter()
    if method == "modal":
        if modes is None:
            modes = modal_analysis(fe, method="dense")
        if not modes.complete or modes.n_rigid != 1:
            raise RequestError("modes: expected the complete modal basis with the exact rigid mode")
        run = _run_modal(fe, modes, u, h, beta, gamma, alpha, q0, qd0, C_y, states, energy, progress,
                         recurrence, free_mode)
    else:
        run = _run_physical(fe, u, h, beta, gamma, alpha, q0, qd0, C_y, states, energy, progress)
    y, q, qd, qdd, energies = run
    wall = time.perf_counter() - start

    hub = fe.outputs["hub_angle"]
    rigid, _, _ = free_mode(u / fe.hub_axis_inertia, hub @ q0, hub @ qd0)
    return SimulationResult(
        t=t,
        u=u,
        y=MappingProxyType(dict(zip(outputs, y))),
        rigid_angle=rigid,
        q=q,
        qd=qd,
        qdd=qdd,
        energy=None if energies is None else MappingProxyType(energies),
        dt=h,
        method=method,
        scheme=scheme,
        wall_time_s=wall,
    )


def _chosen_method(fe: FEModel, method: str, n_steps: int, modes: ModalResult | None, scheme: str,
                   stepped: bool) -> str:
    """``method`` checked, ``auto`` resolved (:func:`auto_method`); ``stepped``: states or energy asked for."""
    if method not in ("auto", "modal", "physical"):
        raise RequestError(f"method = {method!r}: expected 'auto', 'modal' or 'physical'")
    if method == "auto":
        method = auto_method(fe, n_steps, modes=modes, scheme=scheme)
    if scheme == "exact" and (method == "physical" or stepped):
        raise RequestError("scheme = 'exact': expected method='modal' without states or energy "
                           "(those come from the Newmark stepper)")
    return method


def _scheme_maps(scheme: str, h: float, beta: float, gamma: float, alpha: float):
    """The scheme's per-mode one-step recurrence ``(w, c) -> ...`` and free-mode response ``(f, d0, v0) -> ...``."""
    if scheme == "newmark":
        recurrence = lambda w, c: modal_amplification(w, c, h, beta, gamma, alpha)  # noqa: E731
        free_mode = lambda f, d0=0.0, v0=0.0: _free_mode(f, h, beta, gamma, alpha, d0, v0)  # noqa: E731
    else:
        recurrence = lambda w, c: zoh_amplification(w, c, h)  # noqa: E731
        free_mode = lambda f, d0=0.0, v0=0.0: zoh_free_mode(f, h, d0, v0)  # noqa: E731
    return recurrence, free_mode


def _work(u: np.ndarray, shaft_angle: np.ndarray) -> np.ndarray:
    """Discrete work of the torque on the shaft angle (trapezoidal, as the scheme)."""
    return np.concatenate([[0.0], np.cumsum(0.5 * (u[1:] + u[:-1]) * np.diff(shaft_angle))])


def _energies(kinetic, strain, u, shaft):
    work = _work(u, shaft)
    return {
        "kinetic": kinetic,
        "strain": strain,
        "work": work,
        "dissipated": work - (kinetic + strain) + (kinetic[0] + strain[0]),
    }


def _run_modal(fe, modes, u, h, beta, gamma, alpha, q0, qd0, C_y, states, energy, progress,
               recurrence, free_mode):
    Phi = modes.shapes
    omega, c = modes.omega, modes.modal_damping
    b = Phi.T @ fe.B
    MPhi = fe.M @ Phi
    d0, v0 = MPhi.T @ q0, MPhi.T @ qd0
    x0 = np.stack([d0, v0, b * u[0] - c * v0 - omega**2 * d0], axis=1)
    if not (states or energy):
        W = np.zeros((C_y.shape[0], 3, omega.size))
        W[:, 0, :] = C_y @ Phi
        y = _modal_convolution(omega, c, b, W, u, recurrence, free_mode, x0)
        return y, None, None, None, None
    stepper = Newmark(np.ones(omega.size), c, omega**2, h, beta=beta, gamma=gamma, alpha=alpha,
                      q0=d0, qd0=v0, f0=b * u[0])
    eta = np.empty((omega.size, u.size))
    eta_d = np.empty_like(eta)
    eta_dd = np.empty_like(eta)
    eta[:, 0], eta_d[:, 0], eta_dd[:, 0] = stepper.q, stepper.qd, stepper.qdd
    tick = Progress(progress, u.size - 1, "simulate")
    for k in range(1, u.size):
        stepper.step(b * u[k])
        eta[:, k], eta_d[:, k], eta_dd[:, k] = stepper.q, stepper.qd, stepper.qdd
        tick(k)
    y = (C_y @ Phi) @ eta
    energies = None
    if energy:
        energies = _energies(0.5 * np.sum(eta_d**2, axis=0),
                             0.5 * np.sum((omega**2)[:, None] * eta**2, axis=0),
                             u, fe.B @ Phi @ eta)
    if states:
        return y, Phi @ eta, Phi @ eta_d, Phi @ eta_dd, energies
    return y, None, None, None, energies


def _run_physical(fe, u, h, beta, gamma, alpha, q0, qd0, C_y, states, energy, progress):
    if fe.C is None:
        raise RequestError(
            "method = 'physical' needs a damping matrix: modal damping ([damping] modal_ratio) "
            "is defined on modes; use method='modal', or rayleigh damping"
        )
    stepper = Newmark(fe.M, fe.C, fe.K, h, beta=beta, gamma=gamma, alpha=alpha,
                      q0=q0, qd0=qd0, f0=fe.B * u[0])
    n_t = u.size
    y = np.empty((C_y.shape[0], n_t))
    y[:, 0] = C_y @ stepper.q
    keep = states or energy
    Q = np.empty((fe.n_dof, n_t)) if keep else None
    Qd = np.empty_like(Q) if keep else None
    Qdd = np.empty_like(Q) if keep else None
    if keep:
        Q[:, 0], Qd[:, 0], Qdd[:, 0] = stepper.q, stepper.qd, stepper.qdd
    C_dense = np.ascontiguousarray(C_y)
    tick = Progress(progress, n_t - 1, "simulate")
    B = fe.B
    for k in range(1, n_t):
        stepper.step(B * u[k])
        y[:, k] = C_dense @ stepper.q
        if keep:
            Q[:, k], Qd[:, k], Qdd[:, k] = stepper.q, stepper.qd, stepper.qdd
        tick(k)
    energies = None
    if energy:
        M, K = sp.csr_array(fe.M), sp.csr_array(fe.K)
        energies = _energies(0.5 * np.einsum("it,it->t", Qd, M @ Qd),
                             0.5 * np.einsum("it,it->t", Q, K @ Q), u, B @ Q)
    if states:
        return y, Q, Qd, Qdd, energies
    return y, None, None, None, energies
