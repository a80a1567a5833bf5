"""The nonlinear arm inside a sampled-data loop: a plant read, decided on and driven once per sample.

A digital controller reads its sensors at each sample, computes a torque and
holds it until the next sample.  Here the arm under that held torque is the
geometrically exact one (:mod:`flexctrl.nl_model`, stepped by
:mod:`flexctrl.nl_stepper`), so a controller designed on the linear modes can
be judged where the linearisation no longer holds; the sampled-plant interface
is that of the modal propagator the linear loop uses.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from types import MappingProxyType

import numpy as np

from .errors import RequestError
from .fe import OUTPUTS, FEModel
from .nl_model import equations_of_motion, nonlinear_model, nonlinear_outputs
from .nl_stepper import NonlinearStepper

__all__ = ["ClosedLoopPlant"]


class ClosedLoopPlant:
    """The nonlinear arm as the plant of a sampled-data loop (state: its motion).

    The sampled-plant interface :func:`flexctrl.simulate_closed_loop` drives
    (``supports_blocks``, ``output``, ``run_held``, ``held_outputs``,
    ``extra_outputs``, ``elastic_slope_max``, as :class:`flexctrl.ModalPropagator`):
    at each sample the rows are read, ``decide`` picks the torque and it is
    held for ``n_steps`` steps.  Rows named like an FE output read the exact
    nonlinear output; any other row (modal states, rates, the tip acceleration)
    reads its linear weights ``W`` on the modes of ``fe``, applied to the
    nonlinear state projected on those modes (rates and accelerations of the
    outputs are thus linear in the state: exact for the hub angle and, in the
    chord frame, for the tip position; second-order accurate otherwise).

    Parameters
    ----------
    fe : FEModel
        The model the controller was designed on (its frame and modes).
    modes : ModalResult
        Complete modal basis of ``fe`` (mass-normalised).
    names : sequence of str
        Row names: :data:`flexctrl.OUTPUTS` first, then the measured inputs.
    W : ndarray, shape (n_rows, 3, n_modes)
        Weights of each row on the modal displacement, rate and acceleration.
    dt : float
        Integration step [s].

    Attributes
    ----------
    supports_blocks : bool
        False: no block-wise fast path (the loop runs sample by sample).
    """

    #: No block-wise fast path: every sample is stepped through Newton.
    supports_blocks: bool = False

    def __init__(self, fe: FEModel, modes, names: Sequence[str], W: np.ndarray, dt: float) -> None:
        self.nl = nonlinear_model(fe)
        self.stepper = NonlinearStepper(self.nl, dt)
        self.names = list(names)
        # nonlinear coordinates (chord frame) -> the design model's coordinates -> its modes
        R = np.linalg.lstsq(fe.T.toarray(), self.nl.fe.T.toarray(), rcond=None)[0]
        to_modes = modes.shapes.T @ fe.M.toarray() @ R
        self.G = [W[:, order] @ to_modes for order in range(3)]
        self.exact = np.array([n in OUTPUTS for n in self.names])
        self.needs_acceleration = bool(np.any(W[~self.exact, 2]))
        self.u = 0.0
        self._extra: Mapping[str, np.ndarray] = MappingProxyType({})
        self._slope2_max = float(self.stepper.recorded[0])  # max v'² of the state so far (the initial one)

    def _state(self) -> tuple[np.ndarray, np.ndarray]:
        return self.stepper.q.copy(), self.stepper.qd.copy()  # the stepper updates its state in place

    def output(self) -> np.ndarray:
        """Every row now (accelerations under the torque held before now)."""
        q, qd = self._state()
        y = self.G[0] @ q + self.G[1] @ qd
        if self.needs_acceleration:
            M, f = equations_of_motion(self.nl, q, qd, self.u)
            y += self.G[2] @ np.linalg.solve(M, f)
        exact = nonlinear_outputs(self.nl, q[:1], q[1:, None], self.stepper.recorded[2:].copy())  # u_L recorded
        y[self.exact] = [exact[n][0] for n in np.array(self.names)[self.exact]]
        return y

    def run_held(self, n_samples: int, n_steps: int, rows: np.ndarray, decide, keep_states: bool = False) -> tuple:
        """Read, decide, hold: ``n_samples`` intervals of ``n_steps`` steps.

        Returns
        -------
        y : ndarray, shape (n_rows, n_samples n_steps)
            Every row after each step (measured rows held from their last reading).
        None
        u_hist : ndarray, shape (n_samples,)
            The torque held over each interval.
        """
        if keep_states:
            raise RequestError("energy: the closed-loop energy balance is for the linear model; the nonlinear "
                             "open-loop run (simulate_nonlinear(..., energy=True)) has its own")
        rows = np.asarray(rows)
        n_out = int(self.exact[: len(OUTPUTS)].sum())
        u_hist = np.empty(n_samples)
        held = np.empty((rows.size, n_samples))
        pieces = []
        for s in range(n_samples):
            reading = self.output()[rows]
            held[:, s] = reading
            self.u = u_hist[s] = float(decide(s, reading))
            pieces.append(self.stepper.run(np.full(n_steps, self.u)))
        phi = np.concatenate([p[0] for p in pieces])
        e = np.concatenate([p[2] for p in pieces]).T
        y = np.empty((len(self.names), phi.size))
        exact = nonlinear_outputs(self.nl, phi, e, np.concatenate([p[5][:, 2] for p in pieces]))
        y[:n_out] = [exact[n] for n in self.names[:n_out]]
        y[rows] = np.repeat(held, n_steps, axis=1)
        L = self.nl.fe.arm.length
        # the inertial tip after each step, with the start: columns the linear loop does not have
        self._extra = MappingProxyType({name: np.concatenate([[start], exact[name]])
                                        for name, start in (("tip_x", L), ("tip_y", 0.0))})
        # every step's max v'² at the points and end sections, as the open-loop run's verdict reads it
        for p in pieces:
            self._slope2_max = max(self._slope2_max, float(p[5][:, 0].max(initial=0.0)))
        return y, None, u_hist

    def held_outputs(self, z_hist: np.ndarray, free_hist, applied_hist, n_steps: int) -> np.ndarray:
        """The rows :meth:`run_held` already computed (its first result, ``z_hist``), shape (n_rows, n_t − 1)."""
        return z_hist

    @property
    def extra_outputs(self) -> Mapping[str, np.ndarray]:
        """Histories beyond ``W``'s rows, each shape (n_t,) with the start: the inertial tip ``tip_x``,
        ``tip_y`` [m] (empty before :meth:`run_held`)."""
        return self._extra

    @property
    def elastic_slope_max(self) -> float:
        """Largest elastic rotation ``asin |v'|`` [rad] over the run so far, at the Gauss points and the end
        sections, from the stepper's recorded ``max v'²`` (as :attr:`flexctrl.NonlinearResult.linearity`
        measures it)."""
        return float(math.asin(math.sqrt(self._slope2_max)))
