"""Controller design on the reduced plant: LQR, Kalman and Luenberger observers, LQG.

Everything works on a plant from :func:`flexctrl.plant` (continuous, or
discrete with ``dt``) and returns plain numbers or a :class:`control.StateSpace`:

- :func:`lqr_weights` builds ``Q, R`` from weights a user can think in: tip
  position, hub angle, tip deflection, modal (vibration) energy, torque.
- :func:`lqr` solves the CARE (or DARE for a discrete plant) with scipy and
  checks the residual; optional integral action on the hub angle.
- :func:`kalman` (steady state, process and sensor noise covariances) and
  :func:`luenberger` (pole placement) give observer gains for a sensor set;
  discrete observers are in predictor form.
- :func:`lqg` combines them into an LTI compensator with inputs
  ``[*sensors, "target"]`` and output ``torque``, so poles, margins and loop
  transfer functions work directly in python-control.

Set-point: the rigid rotation is a free integrator, so "at rest at angle θ"
is the equilibrium ``x_ref = θ e_rigid`` with zero torque; the regulator acts
on ``x − x_ref``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import control
import numpy as np
import scipy.linalg as la
import scipy.signal

from ._validate import expect_type
from .fe import FEModel
from .modal import ModalResult, modal_analysis
from .model import ControlSpec
from .plant import PLANT_OUTPUTS, PLANT_UNITS, plant
from .errors import RequestError

__all__ = [
    "SENSOR_SETS",
    "estimate_name",
    "Observer",
    "Regulator",
    "kalman",
    "lqg",
    "lqr",
    "lqr_weights",
    "luenberger",
    "Design",
    "design_controller",
    "roll_off_filter",
    "truncated_band_variance",
    "with_input_filter",
    "sensor_names",
    "state_feedback",
]

def estimate_name(state: str) -> str:
    """The name of the observer state that estimates a plant state (``xhat_`` + its name)."""
    return f"xhat_{state}"


#: Named sensor sets.
SENSOR_SETS = {
    "encoder": ("hub_angle",),
    "encoder+strain": ("hub_angle", "root_moment"),
    "encoder+accelerometer": ("hub_angle", "tip_acceleration"),
}


def sensor_names(sensors: str | Sequence[str]) -> tuple[str, ...]:
    """Resolve a sensor-set name or a list of plant outputs.

    Parameters
    ----------
    sensors : str or sequence of str
        A key of :data:`SENSOR_SETS`, or output names from :data:`flexctrl.PLANT_OUTPUTS`.

    Returns
    -------
    tuple of str
    """
    if isinstance(sensors, str):
        if sensors in SENSOR_SETS:
            return SENSOR_SETS[sensors]
        sensors = [sensors]
    names = tuple(sensors)
    if not names:
        raise RequestError("sensors = []: expected at least one sensor")
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise RequestError(f"sensors: {twice[0]!r} given twice: expected each sensor once")
    for n in names:
        if n not in PLANT_OUTPUTS:
            raise RequestError(
                f"sensor {n!r}: expected one of the sets {', '.join(SENSOR_SETS)} "
                f"or outputs {', '.join(PLANT_OUTPUTS)}"
            )
    return names


@dataclass(frozen=True, eq=False)
class Regulator:
    """A state-feedback gain ``u = −K (x − x_ref)``.

    Attributes
    ----------
    plant : control.StateSpace
        Design plant (``n`` states); with integral action its first extra
        state is ``∫(hub_angle − target) dt``.
    K : ndarray, shape (1, n_x)
        Gain [N m per state unit].
    S : ndarray, shape (n_x, n_x)
        Riccati solution.
    Q, R : ndarray
        Weights used.
    poles : ndarray
        Closed-loop poles of the design plant.
    integral : bool
        Whether integral action is included.
    """

    plant: control.StateSpace
    K: np.ndarray
    S: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    poles: np.ndarray
    integral: bool


@dataclass(frozen=True, eq=False)
class Observer:
    """An observer ``x̂' = A x̂ + B u + L (y − C x̂ − D u)`` (predictor form if discrete).

    Attributes
    ----------
    plant : control.StateSpace
        The plant restricted to the sensor outputs.
    sensors : tuple of str
        Measured outputs.
    L : ndarray, shape (n, n_y)
        Observer gain.
    poles : ndarray
        Eigenvalues of ``A − L C``.
    kind : str
        ``"kalman"`` or ``"luenberger"``.
    P : ndarray or None
        Steady-state error covariance (Kalman).
    """

    plant: control.StateSpace
    sensors: tuple[str, ...]
    L: np.ndarray
    poles: np.ndarray
    kind: str
    P: np.ndarray | None = None


def _check_weight(name: str, M: np.ndarray, n: int, *, definite: bool) -> np.ndarray:
    M = np.atleast_2d(np.asarray(M, dtype=float))
    if M.shape != (n, n):
        raise RequestError(f"{name} has shape {M.shape}: expected ({n}, {n})")
    if not np.all(np.isfinite(M)) or not np.allclose(M, M.T, rtol=1e-10, atol=1e-14 * np.abs(M).max(initial=1)):
        raise RequestError(f"{name}: expected a finite symmetric matrix")
    e = np.linalg.eigvalsh((M + M.T) / 2)
    tol = 1e-12 * max(np.abs(e).max(initial=0.0), 1e-300)
    if definite and e.min() <= tol:
        raise RequestError(f"{name}: expected positive definite (smallest eigenvalue {e.min():.3g})")
    if not definite and e.min() < -tol:
        raise RequestError(f"{name}: expected positive semi-definite (smallest eigenvalue {e.min():.3g})")
    return (M + M.T) / 2


def lqr_weights(
    fe: FEModel,
    n_modes: int,
    *,
    tip_position: float = 0.0,
    hub_angle: float = 0.0,
    tip_deflection: float = 0.0,
    modal_energy: float = 0.0,
    rigid_rate: float = 0.0,
    torque: float = 1.0,
    modes: ModalResult | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """LQR weights for the modal plant from physical weights.

    ``J = ∫ w_tip y_tip² + w_hub θ² + w_def δ² + w_E Σ(η̇² + ω² η²) + w_ω φ̇² + w_τ τ² dt``
    (outputs about the target, so the cost is on the error).

    Parameters
    ----------
    fe : FEModel
    n_modes : int
        Flexible modes of the design plant.
    tip_position : float
        Weight on tip-position error [1/m²].
    hub_angle : float
        Weight on hub-angle error [1/rad²].
    tip_deflection : float
        Weight on tip deflection [1/m²].
    modal_energy : float
        Weight on twice the flexible modes' energy per unit mass [1/J].
    rigid_rate : float
        Weight on the rigid angular rate [s²/rad²].
    torque : float
        Weight on torque [1/(N m)²], > 0.
    modes : ModalResult, optional
        Modes to reuse (must be those of the design plant).

    Returns
    -------
    Q : ndarray, shape (2 (n_modes + 1), 2 (n_modes + 1))
    R : ndarray, shape (1, 1)
    """
    expect_type("lqr_weights(fe)", fe, FEModel)
    for name, w in (("tip_position", tip_position), ("hub_angle", hub_angle), ("tip_deflection", tip_deflection),
                    ("modal_energy", modal_energy), ("rigid_rate", rigid_rate)):
        if not np.isfinite(w) or w < 0:
            raise RequestError(f"weight {name} = {w!r}: expected a finite number >= 0")
    if not np.isfinite(torque) or torque <= 0:
        raise RequestError(f"weight torque = {torque!r}: expected a finite number > 0")
    P = plant(fe, n_modes, ["tip_position", "hub_angle", "tip_deflection"], modes=modes)
    n = P.nstates
    C = np.asarray(P.C)
    Q = tip_position * np.outer(C[0], C[0]) + hub_angle * np.outer(C[1], C[1]) + tip_deflection * np.outer(C[2], C[2])
    k = n // 2
    w2 = -np.diag(np.asarray(P.A)[k:, :k])  # ω² of each mode (0 for the rigid one)
    Q[np.arange(1, k), np.arange(1, k)] += modal_energy * w2[1:]
    Q[np.arange(k + 1, n), np.arange(k + 1, n)] += modal_energy
    Q[k, k] += rigid_rate
    return Q, np.array([[float(torque)]])


def _augment_integral(P: control.StateSpace) -> control.StateSpace:
    """Add the state ``∫ (hub_angle − target)``: its rate is the hub-angle output."""
    i = P.output_labels.index("hub_angle")
    A, B, C = np.asarray(P.A), np.asarray(P.B), np.asarray(P.C)
    n = A.shape[0]
    if P.isdtime(strict=True):
        Aa = np.block([[A, np.zeros((n, 1))], [P.dt * C[[i]], np.ones((1, 1))]])
        Ba = np.vstack([B, P.dt * np.asarray(P.D)[[i]]])
    else:
        Aa = np.block([[A, np.zeros((n, 1))], [C[[i]], np.zeros((1, 1))]])
        Ba = np.vstack([B, np.asarray(P.D)[[i]]])
    Ca = np.hstack([C, np.zeros((C.shape[0], 1))])
    return control.ss(Aa, Ba, Ca, P.D, *([P.dt] if P.isdtime(strict=True) else []),
                      inputs=P.input_labels, outputs=P.output_labels,
                      states=[*P.state_labels, "hub_angle_integral"], name=P.name)


def lqr(
    P: control.StateSpace,
    Q: np.ndarray,
    R: np.ndarray,
    *,
    integral: float | None = None,
) -> Regulator:
    """Linear-quadratic regulator for a continuous or discrete plant.

    Parameters
    ----------
    P : control.StateSpace
        Design plant (one input, the torque); needs output ``hub_angle``
        when ``integral`` is given.
    Q : array_like, shape (n, n)
        State weight, symmetric positive semi-definite.
    R : array_like, shape (1, 1)
        Torque weight, positive definite.
    integral : float, optional
        Weight on ``∫(hub_angle − target)²`` to add integral action.

    Returns
    -------
    Regulator

    Raises
    ------
    ValueError
        Wrong shapes, indefinite weights, or a marginal mode that ``Q`` does
        not see (the Riccati equation then has no stabilising solution).
    """
    n = P.nstates
    Q = _check_weight("Q", Q, n, definite=False)
    R = _check_weight("R", R, P.ninputs, definite=True)
    if integral is not None:
        if "hub_angle" not in P.output_labels:
            raise RequestError("integral: the design plant needs the output 'hub_angle'")
        if not np.isfinite(integral) or integral <= 0:
            raise RequestError(f"integral = {integral!r}: expected a weight > 0")
        P = _augment_integral(P)
        Q = la.block_diag(Q, [[float(integral)]])
        n += 1
    A, B = np.asarray(P.A), np.asarray(P.B)
    discrete = P.isdtime(strict=True)
    e, V = np.linalg.eigh(Q)
    # what the cost sees is the range of Q (its weights' sizes do not matter: a modal-energy weight of
    # ω² ~ 1e9 beside a rigid-angle weight of 100 hid the latter from a test on Q^½)
    weighted = V[:, e > Q.shape[0] * np.finfo(float).eps * max(float(e.max()), 0.0)].T
    hidden = _unseen_modes(A, weighted if weighted.size else np.zeros((1, n)), discrete)
    if hidden:
        raise RequestError(
            f"Q: the weights do not see the marginal mode(s) {', '.join(f'{h:.4g}' for h in hidden[:3])}: "
            "no stabilising LQR exists; weight the hub angle or tip position (the rigid rotation)"
        )
    if discrete:
        S = la.solve_discrete_are(A, B, Q, R)
        K = la.solve(R + B.T @ S @ B, B.T @ S @ A)
    else:
        S = la.solve_continuous_are(A, B, Q, R)
        K = la.solve(R, B.T @ S)
    return Regulator(plant=P, K=K, S=S, Q=Q, R=R, poles=np.linalg.eigvals(A - B @ K), integral=integral is not None)


def _sensor_plant(P: control.StateSpace, sensors: Sequence[str]) -> control.StateSpace:
    missing = [s for s in sensors if s not in P.output_labels]
    if missing:
        raise RequestError(f"sensor {missing[0]!r}: the design plant has outputs {', '.join(P.output_labels)}")
    idx = [P.output_labels.index(s) for s in sensors]
    return control.ss(P.A, P.B, np.asarray(P.C)[idx], np.asarray(P.D)[idx], *([P.dt] if P.isdtime(strict=True) else []),
                      inputs=P.input_labels, outputs=list(sensors), states=P.state_labels, name=P.name)


def kalman(
    P: control.StateSpace,
    sensors: str | Sequence[str],
    process_noise: float | np.ndarray,
    sensor_noise: float | Sequence[float] | np.ndarray,
    *,
    noise_input: np.ndarray | None = None,
) -> Observer:
    """Steady-state Kalman filter gain (predictor form for a discrete plant).

    The process noise enters with the torque (an unknown disturbance torque),
    or through ``noise_input``.

    Parameters
    ----------
    P : control.StateSpace
        Design plant with the sensor outputs.
    sensors : str or sequence of str
        Sensor set (see :func:`sensor_names`).
    process_noise : float or array_like, shape (1, 1)
        Disturbance-torque intensity [(N m)² s] (variance per sample if discrete), > 0.
    sensor_noise : float or array_like, shape (n_y,) or (n_y, n_y)
        Sensor noise intensities (variances if discrete), > 0.
    noise_input : array_like, shape (n_states, 1), optional
        Where the disturbance torque enters (default: the plant's input ``B``;
        with an input filter in the plant, the plant part only, so the
        filter's states, which the controller knows, are not estimated).

    Returns
    -------
    Observer
    """
    sensors = sensor_names(sensors)
    Ps = _sensor_plant(P, sensors)
    A, B, C = np.asarray(Ps.A), np.asarray(Ps.B), np.asarray(Ps.C)
    W = _check_weight("process_noise", np.atleast_2d(process_noise), 1, definite=True)
    Vn = np.asarray(sensor_noise, dtype=float)
    Vn = np.diag(np.broadcast_to(Vn, (len(sensors),))) if Vn.ndim <= 1 else Vn
    Vn = _check_weight("sensor_noise", Vn, len(sensors), definite=True)
    discrete = Ps.isdtime(strict=True)
    _require_detectable(A, C, sensors, discrete)
    G = B if noise_input is None else np.asarray(noise_input, dtype=float).reshape(B.shape)
    if discrete:
        Pe = la.solve_discrete_are(A.T, C.T, G @ W @ G.T, Vn)
        L = A @ Pe @ C.T @ la.inv(C @ Pe @ C.T + Vn)
    else:
        Pe = la.solve_continuous_are(A.T, C.T, G @ W @ G.T, Vn)
        L = Pe @ C.T @ la.inv(Vn)
    return Observer(plant=Ps, sensors=sensors, L=L, poles=np.linalg.eigvals(A - L @ C), kind="kalman", P=Pe)


def _unseen_modes(A: np.ndarray, C: np.ndarray, discrete: bool) -> list[complex]:
    """Marginal eigenvalues (Re >= 0, |z| >= 1) of ``A`` whose modes the rows of ``C`` do not see
    (sensors, or the range of an LQR cost's ``Q``).

    Detectability depends on neither the sensors' units nor the states' scaling, so the test does not
    either: the states are balanced (``scipy.linalg.matrix_balance``), each sensor row is scaled to unit
    length, and an eigenvalue is unseen when ``C`` annihilates the null space of ``A − λI`` (the PBH
    test on its eigenvectors; the null space also covers the rigid mode's Jordan block).  On raw SI rows
    a tip accelerometer (1.5e6) hid the hub encoder, and the undamped fine mesh's modes sat at 1e-10 of
    a stacked PBH matrix's largest singular value.
    """
    Ab, (scale, _) = la.matrix_balance(A, permute=False, separate=True)
    Cb = C * scale  # x = diag(scale) x_b
    norms = np.linalg.norm(Cb, axis=1, keepdims=True)
    Cb = Cb / np.where(norms > 0, norms, 1.0)
    n = A.shape[0]
    unseen = []
    for lam in np.linalg.eigvals(Ab):
        marginal = abs(lam) >= 1 - 1e-9 if discrete else lam.real >= -1e-9
        if not marginal:
            continue
        _, sv, Vh = la.svd(Ab - lam * np.eye(n))
        null = Vh[sv <= 1e-9 * max(sv[0], 1.0)].conj().T
        if np.linalg.norm(Cb @ (null if null.size else Vh[-1:].conj().T), 2) <= 1e-9:
            unseen.append(complex(lam))
    return unseen


def _require_detectable(A, C, sensors, discrete) -> None:
    hidden = _unseen_modes(A, C, discrete)
    if hidden:
        hint = "; add the hub encoder" if "hub_angle" not in sensors else ""
        raise RequestError(
            f"sensors {list(sensors)}: undetectable, they cannot see the marginal mode(s) "
            f"{', '.join(f'{h:.4g}' for h in hidden[:3])} (e.g. the rigid rotation){hint}"
        )


def luenberger(P: control.StateSpace, sensors: str | Sequence[str], poles: Sequence[complex]) -> Observer:
    """Observer gain by pole placement (scipy's ``place_poles`` on the dual).

    Parameters
    ----------
    P : control.StateSpace
        Design plant with the sensor outputs.
    sensors : str or sequence of str
        Sensor set.
    poles : sequence of complex, length n_states
        Desired observer poles (s-plane, or z-plane for a discrete plant),
        conjugate pairs complete.

    Returns
    -------
    Observer
    """
    sensors = sensor_names(sensors)
    Ps = _sensor_plant(P, sensors)
    A, C = np.asarray(Ps.A), np.asarray(Ps.C)
    poles = np.asarray(poles, dtype=complex)
    if poles.shape != (A.shape[0],):
        raise RequestError(f"poles: expected {A.shape[0]} observer poles, got {poles.size}")
    _require_detectable(A, C, sensors, Ps.isdtime(strict=True))
    res = scipy.signal.place_poles(A.T, C.T, poles)
    L = res.gain_matrix.T
    return Observer(plant=Ps, sensors=sensors, L=L, poles=np.linalg.eigvals(A - L @ C), kind="luenberger")


def lqg(regulator: Regulator, observer: Observer, name: str = "lqg") -> control.StateSpace:
    """The LQG (or any observer-based) compensator as one LTI system.

    ``u = −K (x̂ − x_ref)`` with ``x_ref = target · e_rigid``; the observer
    runs on the regulator's plant (without the integral state, which the
    compensator integrates itself).

    Parameters
    ----------
    regulator : Regulator
    observer : Observer
        Designed on the same plant (same states).
    name : str

    Returns
    -------
    control.StateSpace
        Inputs ``[*sensors, "target"]`` [sensor units, rad], output ``torque``
        [N m]; states ``xhat_*`` (and ``hub_angle_integral``).
    """
    Po = observer.plant
    A, B, C, D = (np.asarray(m) for m in (Po.A, Po.B, Po.C, Po.D))
    n = A.shape[0]
    K = regulator.K
    Kx, Ki = K[:, :n], K[:, n:]
    if regulator.plant.nstates - (1 if regulator.integral else 0) != n:
        raise RequestError("regulator and observer: expected designs on the same plant (same states)")
    L = observer.L
    rigid = Po.state_labels.index("rigid_angle")
    e_r = np.zeros((n, 1))
    e_r[rigid] = 1.0
    discrete = Po.isdtime(strict=True)
    ny = C.shape[0]
    # x̂ dynamics driven by u = -Kx x̂ - Ki xi + Kx e_r target
    Ac = A - B @ Kx - L @ C + L @ D @ Kx
    Bc_y = L
    Bc_r = (B - L @ D) @ Kx @ e_r
    Cc = -Kx
    Dc_y = np.zeros((1, ny))
    Dc_r = Kx @ e_r
    states = [estimate_name(s) for s in Po.state_labels]
    if regulator.integral:
        hub = list(observer.sensors).index("hub_angle") if "hub_angle" in observer.sensors else None
        if hub is None:
            raise RequestError("integral action needs the hub encoder among the sensors")
        h = Po.dt if discrete else 1.0
        Ac = np.block([[Ac, -(B - L @ D) @ Ki], [np.zeros((1, n)), np.eye(1) if discrete else np.zeros((1, 1))]])
        row = np.zeros((1, ny))
        row[0, hub] = h
        Bc_y = np.vstack([Bc_y, row])
        Bc_r = np.vstack([Bc_r, [[-h]]])
        Cc = np.hstack([Cc, -Ki])
        states.append("hub_angle_integral")
    return control.ss(Ac, np.hstack([Bc_y, Bc_r]), Cc, np.hstack([Dc_y, Dc_r]),
                      *([Po.dt] if discrete else []), inputs=[*observer.sensors, "target"],
                      outputs=["torque"], states=states, name=name)


def state_feedback(regulator: Regulator, name: str = "lqr") -> control.StateSpace:
    """The regulator as a controller that reads the plant's states by name.

    In closed loop with the full FE model the states are the full model's
    rigid angle and the kept modal coordinates (see
    :func:`flexctrl.simulate_closed_loop`).

    Parameters
    ----------
    regulator : Regulator
    name : str

    Returns
    -------
    control.StateSpace
        Inputs ``[*states, "target"]`` (plus ``hub_angle`` with integral
        action), output ``torque``; static unless it integrates.
    """
    P = regulator.plant
    n = P.nstates - (1 if regulator.integral else 0)
    states = list(P.state_labels[:n])
    K = regulator.K
    Kx, Ki = K[:, :n], K[:, n:]
    e_r = np.zeros((n, 1))
    e_r[states.index("rigid_angle")] = 1.0
    discrete = P.isdtime(strict=True)
    dt_args = [P.dt] if discrete else []
    if not regulator.integral:
        D = np.hstack([-Kx, Kx @ e_r])
        return control.ss(np.zeros((0, 0)), np.zeros((0, n + 1)), np.zeros((1, 0)), D, *dt_args,
                          inputs=[*states, "target"], outputs=["torque"], name=name)
    h = P.dt if discrete else 1.0
    A = np.eye(1) if discrete else np.zeros((1, 1))
    B = np.hstack([np.zeros((1, n)), [[h, -h]]])
    D = np.hstack([-Kx, [[0.0]], Kx @ e_r])
    return control.ss(A, B, -Ki, D, *dt_args, inputs=[*states, "hub_angle", "target"], outputs=["torque"],
                      states=["hub_angle_integral"], name=name)


def roll_off_filter(frequency: float, order: int, dt: float) -> control.StateSpace:
    """A digital Butterworth low-pass with unit DC gain, for the controller's output.

    Tustin discretisation prewarped at the corner, so ``|F(e^{jωT})|`` is the
    analogue Butterworth's ``1 / √(1 + (ω_w/ω_c)^{2n})`` at the warped
    frequency ``ω_w = (2/T) tan(ωT/2)``: above the corner the gain falls at
    ``order`` × 20 dB per decade of ``ω_w``.

    Parameters
    ----------
    frequency : float
        Corner ω_c [rad/s], below the Nyquist frequency π/dt.
    order : int
        Filter order, 1 … 8.
    dt : float
        Sample time [s].

    Returns
    -------
    control.StateSpace
        Input ``torque_command``, output ``torque``, states ``roll_off_1`` … ``roll_off_n``.
    """
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or not 1 <= order <= 8:
        raise RequestError(f"roll_off order = {order!r}: expected an integer from 1 to 8")
    if not np.isfinite(frequency) or not 0 < frequency < np.pi / dt:
        raise RequestError(f"roll_off frequency = {frequency!r}: expected 0 < ω_c < π/sample_time = {np.pi / dt:.6g} rad/s")
    b, a = scipy.signal.butter(int(order), frequency, analog=True)
    z, p_, k = scipy.signal.tf2zpk(b, a)
    A, B, C, D = scipy.signal.zpk2ss(*_prewarped_bilinear(z, p_, k, frequency, dt))
    return control.ss(A, B, C, D, dt, inputs=["torque_command"], outputs=["torque"],
                      states=[f"roll_off_{i}" for i in range(1, int(order) + 1)], name="roll_off")


def _prewarped_bilinear(z, p, k, frequency: float, dt: float):
    """Tustin map with the corner ``frequency`` matched exactly."""
    warp = frequency / np.tan(frequency * dt / 2)  # replaces 2/T, so s = warp (z - 1)/(z + 1)
    return scipy.signal.bilinear_zpk(z, p, k, fs=warp / 2)


def with_input_filter(P: control.StateSpace, F: control.StateSpace) -> control.StateSpace:
    """The discrete plant driven through a filter: ``P ∘ F``, states ``[plant…, filter…]``.

    Parameters
    ----------
    P : control.StateSpace
        Discrete plant, input ``torque``.
    F : control.StateSpace
        Discrete filter (same ``dt``), one input, one output.

    Returns
    -------
    control.StateSpace
        Input ``torque_command`` (the filter's), the plant's outputs.
    """
    Ap, Bp, Cp, Dp = (np.asarray(m, dtype=float) for m in (P.A, P.B, P.C, P.D))
    Af, Bf, Cf, Df = (np.asarray(m, dtype=float) for m in (F.A, F.B, F.C, F.D))
    n, m = Ap.shape[0], Af.shape[0]
    A = np.block([[Ap, Bp @ Cf], [np.zeros((m, n)), Af]])
    B = np.vstack([Bp @ Df, Bf])
    C = np.hstack([Cp, Dp @ Cf])
    return control.ss(A, B, C, Dp @ Df, P.dt, inputs=["torque_command"], outputs=P.output_labels,
                      states=[*P.state_labels, *F.state_labels], name=P.name)


def truncated_band_variance(fe: FEModel, sensors: Sequence[str], kept: int, dt: float, damping: float,
                            modes: ModalResult | None = None) -> np.ndarray:
    """Sensor variance the truncated modes add under a unit white disturbance torque.

    Each mode the design leaves out, sampled with zero-order hold and given
    the damping ratio ``damping``, is driven by a torque that is white with
    unit variance per sample; its steady-state output covariance (a 2 × 2
    discrete Lyapunov equation) is summed over the modes.  Times the Kalman
    process noise this is the truncated band treated as sensor noise.

    Parameters
    ----------
    fe : FEModel
    sensors : sequence of str
        Plant outputs measured.
    kept : int
        Flexible modes in the observer's plant; modes ``kept + 1 …`` are the band.
    dt : float
        Sample time [s].
    damping : float
        Modal damping ratio assumed for the band, > 0.
    modes : ModalResult, optional
        Complete modal basis of ``fe``.

    Returns
    -------
    ndarray, shape (n_sensors,)
        Variance per unit disturbance variance [sensor units² / (N m)²].
    """
    if not np.isfinite(damping) or damping <= 0:
        raise RequestError(f"truncated-band damping = {damping!r}: expected a damping ratio > 0")
    if modes is None or not modes.complete:
        modes = modal_analysis(fe, method="dense")
    band = dataclasses.replace(modes, modal_damping=np.where(modes.omega > 0, 2 * damping * modes.omega, 0.0))
    full = plant(fe, fe.n_dof - 1, list(sensors), modes=band, dt=dt)
    A, B, C = np.asarray(full.A), np.asarray(full.B), np.asarray(full.C)
    n = A.shape[0] // 2
    var = np.zeros(len(sensors))
    for k in range(kept + 1, n):
        i = [k, n + k]
        # X = Σ_j A^j b bᵀ A^jᵀ summed in the eigenbasis: a geometric series per entry, no ill-conditioned solve
        lam, V = np.linalg.eig(A[np.ix_(i, i)])
        g = np.linalg.solve(V, B[i, 0])
        X = (V * g) @ (1 / (1 - np.outer(lam, lam.conj()))) @ (V * g).conj().T
        var += np.einsum("si,ij,sj->s", C[:, i], X.real, C[:, i])
    return var


def _padded_regulator(reg: Regulator, P: control.StateSpace) -> Regulator:
    """The regulator on a larger plant: zero gain on the states it was not designed with."""
    n_reg = reg.plant.nstates - (1 if reg.integral else 0)
    labels = reg.plant.state_labels[:n_reg]
    K = np.zeros((1, P.nstates + (1 if reg.integral else 0)))
    for j, name in enumerate(labels):
        K[0, P.state_labels.index(name)] = reg.K[0, j]
    K[0, P.nstates:] = reg.K[0, n_reg:]
    big = _augment_integral(P) if reg.integral else P
    poles = np.linalg.eigvals(np.asarray(big.A) - np.asarray(big.B) @ K)
    return dataclasses.replace(reg, plant=big, K=K, poles=poles)


def _filter_output(controller: control.StateSpace, F: control.StateSpace) -> control.StateSpace:
    """Make an LQG designed on ``P ∘ F`` output the filtered torque (its filter states are exact)."""
    Af, Cf, Df = (np.asarray(m, dtype=float) for m in (F.A, F.C, F.D))
    m = Af.shape[0]
    Ac, Bc, Cc, Dc = (np.asarray(x, dtype=float) for x in (controller.A, controller.B, controller.C, controller.D))
    labels = list(controller.state_labels)
    H = np.zeros((1, Ac.shape[0]))
    first = labels.index(estimate_name(F.state_labels[0]))
    H[0, first:first + m] = Cf[0]
    return control.ss(Ac, Bc, H + Df @ Cc, Df @ Dc, controller.dt, inputs=controller.input_labels,
                      outputs=["torque"], states=labels, name=controller.name)


@dataclass(frozen=True, eq=False)
class Design:
    """A controller designed from a :class:`flexctrl.ControlSpec`.

    Attributes
    ----------
    spec : ControlSpec
    controller : control.StateSpace
        Discrete controller (``dt`` = sample time), output ``torque``.
    plant : control.StateSpace
        The discrete design plant, rigid + ``n_modes`` (input the torque at
        the arm; a roll-off filter and residual modes live in
        ``observer.plant`` and in the controller).
    regulator : Regulator
    observer : Observer or None
        ``None`` for state feedback.
    sensors : tuple of str
        Measured outputs (LQG) or the plant states (LQR).
    law : control.StateSpace or None
        For a controller that is not one linear system (an MPC, a
        :class:`flexctrl.closed_loop.SampledController`), its linear law where no
        bound is active: what the full-order verdict, ζ* and the margins judge.
        None: the controller is that law (:attr:`linear_law`).
    """

    spec: ControlSpec
    controller: control.StateSpace
    plant: control.StateSpace
    regulator: Regulator
    observer: Observer | None
    sensors: tuple[str, ...]
    law: control.StateSpace | None = None

    @property
    def linear_law(self) -> control.StateSpace:
        """The discrete linear controller the verdict, ζ* and the margins are computed on."""
        return self.controller if self.law is None else self.law

    def estimates(self, controller_states: np.ndarray) -> np.ndarray:
        """The observer's estimate of the design plant's states from the controller's states.

        Parameters
        ----------
        controller_states : ndarray, shape (n_xc, n_s)
            The controller state at each sample (:attr:`flexctrl.ClosedLoopResult.controller_states`).

        Returns
        -------
        ndarray, shape (n_x, n_s)
            In :attr:`plant`'s state order (the observer may also track residual modes and a roll-off filter).
        """
        if self.observer is None:
            raise RequestError(f"{self.spec.name}: state feedback has no observer, so no estimates")
        labels = list(self.linear_law.state_labels)
        return controller_states[[labels.index(estimate_name(s)) for s in self.plant.state_labels]]


def check_one_value_per_unit(spec: ControlSpec, sensors: Sequence[str], key: str, values: Sequence[float],
                             what: str) -> None:
    """Refuse one ``key`` value for sensors in different units (a rad² variance is not an (N m)² one).

    Parameters
    ----------
    spec : ControlSpec
    sensors : sequence of str
        The measured outputs, in order.
    key : str
        The spec key the values came from (``sensor_noise``, ``noise_std``).
    values : sequence of float
        One value for all, or one per sensor.
    what : str
        What one value per sensor is, for the message.

    Raises
    ------
    RequestError
        One value and sensors of more than one unit.
    """
    units = [PLANT_UNITS.get(s, "?") for s in sensors]
    if len(values) == 1 and len(set(units)) > 1:
        listed = ", ".join(f"{s} [{u}]" for s, u in zip(sensors, units))
        raise RequestError(f"[control.{spec.name}] {key} = {values[0]:g}: one value for sensors of different units "
                           f"({listed}): expected a list, one {what}")


def design_controller(fe: FEModel, spec: ControlSpec, modes: ModalResult | None = None) -> Design:
    """Design the discrete LQR or LQG a :class:`flexctrl.ControlSpec` asks for.

    Parameters
    ----------
    fe : FEModel
    spec : ControlSpec
    modes : ModalResult, optional
        Modes of ``fe`` to reuse.

    Returns
    -------
    Design
    """
    expect_type("design_controller(fe)", fe, FEModel)
    expect_type("design_controller(spec)", spec, ControlSpec)
    n_modes = spec.n_modes if spec.n_modes is not None else min(8, fe.n_dof - 1)
    n_observed = n_modes + spec.residual_modes
    if n_observed > fe.n_dof - 1:
        what = f"n_modes + residual_modes = {n_observed}" if spec.residual_modes else f"n_modes = {n_modes}"
        raise RequestError(f"[control.{spec.name}] {what}: expected at most {fe.n_dof - 1} "
                         f"(the flexible modes of this {fe.n_elements}-element model)")
    sensors = sensor_names(spec.sensors[0] if len(spec.sensors) == 1 else spec.sensors)
    outputs = list(dict.fromkeys(["hub_angle", "tip_position", *sensors]))
    P_design = P = plant(fe, n_modes, outputs, modes=modes, dt=spec.sample_time)
    Q, R = lqr_weights(fe, n_modes, modes=modes, **spec.weights)
    if spec.design == "lqr":
        reg = lqr(P, Q, R, integral=spec.integral)
        return Design(spec, state_feedback(reg, name=spec.name), P, reg, None, tuple(P.state_labels))
    F = None
    if spec.roll_off is not None:
        F = roll_off_filter(spec.roll_off["frequency"], spec.roll_off["order"], spec.sample_time)
        P = with_input_filter(P, F)
        Q = la.block_diag(Q, np.zeros((F.nstates, F.nstates)))
    reg = lqr(P, Q, R, integral=spec.integral)
    Po, Po_unfiltered = P, P_design
    if spec.residual_modes:
        # residual-mode filter: the observer also tracks the next modes, the regulator leaves them alone
        Po = Po_unfiltered = plant(fe, n_observed, outputs, modes=modes, dt=spec.sample_time)
        Po = with_input_filter(Po, F) if F is not None else Po
        reg = _padded_regulator(reg, Po)
    check_one_value_per_unit(spec, sensors, "sensor_noise", spec.sensor_noise, "variance per sensor [unit^2]")
    noise = np.broadcast_to(np.asarray(spec.sensor_noise, dtype=float), (len(sensors),))
    if spec.truncation_noise is not None:
        noise = noise + spec.process_noise * truncated_band_variance(
            fe, sensors, n_observed, spec.sample_time, spec.truncation_noise, modes=modes)
    n_filter = 0 if F is None else F.nstates
    # the disturbance torque enters the arm's states, not the filter's (the input matrix before filtering)
    plant_part = np.vstack([np.asarray(Po_unfiltered.B), np.zeros((n_filter, 1))])
    obs = kalman(Po, sensors, spec.process_noise, noise, noise_input=plant_part)
    controller = lqg(reg, obs, name=spec.name)
    if F is not None:
        controller = _filter_output(controller, F)
    return Design(spec, controller, P_design, reg, obs, sensors)
