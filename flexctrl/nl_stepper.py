"""Time stepping of the nonlinear arm: the trapezoidal rule on its momentum form, solved by Newton.

Damping
-------
``C`` is the arm's one constant damping matrix on ``q̇ = [φ̇, ė]`` (the FE
coordinates of the moving frame): Rayleigh's ``α M + β K``, or for modal
damping the matrix of the arm at rest that damps each linear mode at its
ratio, φ row and column zero (:func:`flexctrl.fe.modal_damping_matrix`; why,
and what it means at large motion: :mod:`flexctrl.nonlinear`).  It enters the
momentum form's forces ``F`` and Newton's matrix as a constant.  Modal
damping's is dense in the elastic block, so the compiled residual multiplies
by it in a loop rather than as straight-line code (0.5 s to compile on 32
elements, 0.9 s on 64, against 12.6 s and 38 s unrolled): measured on the
paper's arm, 32 elements, a 0.3 s 5 N m spin-up at dt = 1e-4, 0.249 s against
0.215 s undamped (CPU medians of 7 paired rounds, 10 169 and 10 939 iterations).

Integrator
----------
The trapezoidal rule (Newmark average acceleration, β = 1/4, γ = 1/2) on the
momentum form: with ``p = ∂T/∂q̇`` and ``F = ∂T/∂q − ∂V/∂q − C q̇``,
``p_{n+1} − p_n = h/2 (F_n + F_{n+1}) + h/2 (Q_n + Q_{n+1}) τ̄_n`` with the
torque held at its interval mean ``τ̄_n`` (``Q = ∂ψ/∂q``) and ``q_{n+1} − q_n
= h/2 (q̇_n + q̇_{n+1})``.  φ is cyclic and ``Q_φ = 1``, so the φ row is
``p_φ,n+1 − p_φ,n = h τ̄_n`` exactly (undamped); since ``p_φ`` is linear in
``φ̇`` it is solved for ``φ̇_{n+1}`` exactly at every Newton iterate, and the
angular momentum about the hub equals ``∫ τ dt`` at every step to round-off.
For linear systems the rule conserves energy exactly; here energy balances
the torque's work to ``O(h²)``.  Newton runs on the elastic rows (φ
eliminated) with the Jacobian ``(2/h) M(q) + C + (h/2) K_t(q) − (h/2) φ̇² D``
condensed on φ (modified Newton: refactored when an iteration contracts by
less than a factor 0.3, and every 100 steps; see ``_REFACTOR`` for why not more often), started from the linear model's
step plus the nonlinear run's last departure from it (the top modes a torque
step rings are near-linear; the departure changes little in a step, but not
smoothly: extrapolating it linearly or quadratically was measured worse, 3.38
and 3.53 iterations per step against 3.26).  The matrix is assembled element by element
(:func:`flexctrl.nl_model.newton_terms`: the foreshortening's dense coupling is semiseparable) and
kept as its explicit inverse up to 128 coordinates (each refactoring serves ~90 iterations, and a BLAS
product is a third of a ``getrs`` call; ``_EXPLICIT_INVERSE_DOF`` says why not beyond).  Each iterate is one call of the
step's residual, a CasADi function built from the same formulas as
:class:`flexctrl.nl_model.Kinematics` (:mod:`flexctrl.nl_residual`), compiled to machine code
where a C compiler is found (:mod:`flexctrl._compiled`; 0.3 s once per mesh).
Measured on the paper's arm, 32 elements, dt = 1e-4, 5 N m: 3.3 iterations
per step (199 refactorings in 20 000 steps), 60–80 µs per step compiled, 0.22 ms on CasADi's
virtual machine (0.45 ms as numpy array operations: their per-call overhead, not arithmetic, was the
cost).  Under a ±20 N m bang-bang (coordinates to 0.82, 11 rad/s) 8.4 iterations and 1 762
refactorings (``_REFACTOR`` says why not more): the stepping 0.78x that of 7cda012 (before the
per-element matrix, its explicit inverse and -O2; CPU time, the two in lock step on a loaded 2-core box,
rounds 0.77–0.82; the states the same to 1.2e-12 rad and 6.6e-12), ``simulate_nonlinear`` 2.66–2.99 s
and Exudyn's ANCF cable 1.6–2.0x slower on the same run (``bench/bench_nonlinear.py --run bangbang20``).
Where the 8.4 iterations come from (measured at t = 0.7 s): Newton's matrix moves ~5 % a step (the
top modes chatter at slopes near 0.8), so even the exact Jacobian, one step old, contracts by only
0.12 an iteration (fresh: 4e-4, 3.0 iterations a step if refactored at every step); this matrix also
leaves out the velocity terms ``∂(M q̇)/∂q`` and the gyroscopic ``∂F/∂q̇``, mostly a rank-two skew
part along the foreshortening (fresh: 0.1 an iteration).  On fine meshes the Newton matrix weighs more
(``M(q)`` is full: the foreshortening couples every point to all the slopes inboard of it): on 256
elements it was most of the 3 ms a step took as dense products (87 ms a refactoring); per element it is
5 ms, and the first 0.2 s of the 5 N m spin-up steps in 0.44x the time (0.94 ms a step, CPU time in lock
step with 7cda012, 20 refactorings in 2 000 steps).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable

import numpy as np
import scipy.linalg as la
import scipy.sparse.linalg as spla

from .errors import RequestError
from .nl_model import SLOPE2_REFUSED, SLOPE_REFUSED, Kinematics, NonlinearModel, newton_terms
from .nl_residual import residual_data, residual_function
from .simulation import initial_conditions

__all__ = ["ModelRangeError", "NewtonError", "NonlinearStepper"]

#: Newton refactors its matrix when an iteration shrinks the residual by less than this factor.  Measured on
#: the paper's arm (32 elements, dt = 1e-4) under a ±20 N m bang-bang: a refactoring (then ``dense_terms`` in
#: numpy, 0.42 ms) cost ~30 iterations (12 µs each, compiled), and even a fresh matrix, or the residual's
#: exact Jacobian by differences, contracts only by ~0.03–0.1 an iteration a step later (the coordinates reach
#: 0.8 there and the matrix moves with them), so a threshold of 0.1 refactored on 13 512 of 20 000 steps
#: (9.5 s, 6.1 iterations a step); 0.3 refactors 1 762 times for 8.4 iterations a step (2.7x faster; 0.2:
#: 4 090 and 7.2, 0.45: 736 and 10.2, both slower).  The 5 N m spin-up is the same at either (199).  With
#: the refactoring assembled per element (``newton_terms``) and the inverse explicit, 0.3 is still the best
#: (CPU time, lock-step paired: 0.25 (2 599, 7.8) +0.5 to +4 %, 0.2 +13 %, 0.35 (1 279, 8.9) −1 to +2 %).
_REFACTOR = 0.3
#: ... and at the start of a step once its matrix is this many steps old.
_REFACTOR_AGE = 100
#: Up to this many elastic coordinates Newton keeps its matrix's inverse (a product with it costs 0.7 µs on
#: 64 coordinates, getrs 1.9 µs, and getri 26 µs once per refactoring: paid back in ~20 iterations, and a
#: refactoring serves ~90 at large motion); beyond, getri outgrows what it saves (on 512: 15.9 ms against
#: 14 µs an iteration, ~1 100 iterations to pay back, where a spin-up's refactoring serves ~330).
_EXPLICIT_INVERSE_DOF = 128
#: Up to this many coordinates the linear step is dense (LAPACK getrs beats SuperLU's per-call cost).
_DENSE_LINEAR_DOF = 400


class NewtonError(ValueError):
    """The implicit step did not converge (too large a step for the motion)."""


class ModelRangeError(NewtonError, RequestError):
    """The motion asked for leaves the referee's range (elastic slopes the coordinates cannot carry).

    The request, not flexctrl, is outside what the model can answer (a refusal, exit 2), unlike a
    Newton step that does not converge within the range (an internal failure, exit 3).
    """


class NonlinearStepper:
    """The trapezoidal momentum scheme, stepped with held torques (state: the arm's motion).

    Each Newton iterate is one call of the step's residual, a CasADi function
    (:func:`residual_function`): machine code where a C compiler is found
    (built once per mesh and cached, :mod:`flexctrl._compiled`), else CasADi's
    virtual machine.  Both are the arithmetic of :class:`Kinematics` to round-off.

    Parameters
    ----------
    model : NonlinearModel
    dt : float
        Step [s].
    linear : bool
        The linear FE model (``M, C, K, B`` at rest) under the same scheme instead.
    q0, qd0 : array_like, shape (n_dof,), optional
        Initial coordinates and rates (default rest).
    max_iterations : int
        Newton iterations per step before :class:`NewtonError`.
    rtol : float
        Newton's tolerance on the elastic momentum residual, relative to the momenta in play (the φ row
        is solved exactly whatever it is).
    backend : {"auto", "compiled", "vm"}
        How the residual is evaluated: compiled if possible (``"auto"``), compiled or an error
        (``"compiled"``), or always CasADi's virtual machine (``"vm"``).
    note : callable, optional
        Called with one line before a compilation (0.3 s, once per mesh and machine).

    Attributes
    ----------
    q, qd, p, F : ndarray, shape (n_dof,)
        Coordinates, rates, momenta ``∂T/∂q̇`` and forces ``∂T/∂q − ∂V/∂q − C q̇`` now (views of one array,
        updated in place).
    backend : str
        ``"compiled"``, ``"casadi-vm (<why>)"`` or ``"linear"``.
    recorded : ndarray, shape (3,)
        What the residual computed beside the present state: ``max v'²``, the inertia about the hub
        [kg m²] and the tip's foreshortening ``u_L`` [m].
    """

    def __init__(self, model: NonlinearModel, dt: float, *, linear: bool = False,
                 q0: np.ndarray | None = None, qd0: np.ndarray | None = None, max_iterations: int = 25,
                 rtol: float = 1e-8, backend: str = "auto", note: Callable[[str], None] | None = None) -> None:
        fe = model.fe
        if not (math.isfinite(dt) and dt > 0):
            raise RequestError(f"dt = {dt!r}: expected a finite time > 0 [s]")
        if isinstance(rtol, bool) or not (isinstance(rtol, numbers.Real) and 0 < rtol < 1):
            raise RequestError(f"rtol = {rtol!r}: expected a relative tolerance in (0, 1)")
        if backend not in ("auto", "compiled", "vm"):
            raise RequestError(f"backend = {backend!r}: expected 'auto', 'compiled' or 'vm'")
        self.model, self.h, self.linear, self.max_iterations = model, float(dt), linear, max_iterations
        self._backend_asked, self._advise = backend, True  # a NewtonError says which smaller step works
        self.rtol = float(rtol)
        n = fe.n_dof
        q0, qd0 = initial_conditions(n, q0, qd0)
        self.z = np.zeros(4 * n)
        self.q, self.qd, self.p, self.F = (self.z[k * n:(k + 1) * n] for k in range(4))
        self.q[:], self.qd[:] = q0, qd0
        self.t = 0.0
        self.iterations = 0
        self.factorisations = 0
        h = self.h
        # the linear step (the linear run, and the nonlinear predictor); dense where that is cheaper per call
        A = ((2 / h) * fe.M + fe.C + (h / 2) * fe.K).tocsc()
        if n <= _DENSE_LINEAR_DOF:
            # q_{n+1} − q_n = A⁻¹ (2 M q̇_n − h K q_n + h B τ): one product with [q, q̇] and the torque's column
            lu = la.lu_factor(A.toarray())
            self._advance = la.lu_solve(lu, np.hstack([-h * fe.K.toarray(), 2 * fe.M.toarray()]))
            self._advance_torque = la.lu_solve(lu, h * np.asarray(fe.B, dtype=float))
        else:
            self._advance, solve = None, spla.splu(A).solve
            self._solve_linear = lambda tau: solve(2 * (fe.M @ self.qd) - h * (fe.K @ self.q) + (h * tau) * fe.B)
        if linear:
            self.p[:] = fe.M @ self.qd
            self.backend = "linear"
            self._info = np.full(5, np.nan)  # nothing recorded beyond the state
            return
        try:
            kin = Kinematics(model, self.q[1:], self.qd[1:])
        except FloatingPointError:
            raise RequestError(f"q0: elastic slope beyond sin({SLOPE_REFUSED:g} rad): outside the model's range") from None
        p_e, force = kin.finish(self.qd[0])
        self.p[:] = np.concatenate([[kin.inertia * self.qd[0] + kin.offset], p_e])
        self.F[:] = -(fe.C @ self.qd)
        self.F[1:] += force
        function, self.backend = residual_function(model, backend, note)
        # the residual reads and writes these arrays in place (no per-call conversion)
        self._x, self._tau = np.empty(n - 1), np.zeros(1)
        self._data = residual_data(model, h)
        self._R, self._z1, self._info = np.empty(n - 1), np.empty(4 * n), np.empty(5)
        self._info[2:] = kin.slope2, kin.inertia, kin.uL  # what a step records, for the initial state
        self._buffer, self._evaluate = function.buffer()
        for k, a in enumerate((self._x, self.z, self._tau, *self._data)):
            self._buffer.set_arg(k, memoryview(a))
        for k, a in enumerate((self._R, self._z1, self._info)):
            self._buffer.set_res(k, memoryview(a))
        # predictor: the linear model's step from the present state plus the nonlinear model's last
        # departure from it (the top modes the step rings are near-linear; the departure changes little)
        self._departure = np.zeros(n - 1)
        self.C = fe.C.toarray()
        self._spin_stiffness = model.spin_stiffness.toarray()  # densified once, not at every refactoring
        self._matrix, self._age, self._dx = None, 0, np.empty(n - 1)
        self._getrf, self._getri, self._getrs = la.get_lapack_funcs(("getrf", "getri", "getrs"), (self.C,))

    def _fail(self, what: str, residual: float, advice: str = "") -> NewtonError:
        advice = f"; {advice}" if advice else ""
        return NewtonError(f"nonlinear step at t = {self.t:.6g} s: Newton did not converge ({what}; momentum "
                           f"residual {residual:.3g} N m s); use a smaller --dt (now {self.h:g} s){advice}")

    def _factor(self, e: np.ndarray, ed: np.ndarray, w: float) -> None:
        """Newton's matrix on the elastic rows, φ condensed (its row is solved exactly)."""
        h = self.h
        M, K_t = newton_terms(self.model, e)
        M *= 2 / h
        M += self.C
        S = M[1:, 1:]
        K_t -= (w * w) * self._spin_stiffness
        K_t *= h / 2
        S += K_t
        S -= np.outer(M[1:, 0], M[0, 1:] / M[0, 0])
        # LAPACK factors Sᵀ (Fortran order): then solved transposed, or inverted, the inverse's transpose being
        # S⁻¹ in C order (_EXPLICIT_INVERSE_DOF says which); a singular matrix gives a non-finite step, which
        # the next iterate refuses as out of range
        lu, piv, info = self._getrf(S.T)
        if S.shape[0] <= _EXPLICIT_INVERSE_DOF:
            inverse, info_inverse = self._getri(lu, piv, overwrite_lu=True)
            if info or info_inverse:
                inverse.fill(math.nan)
            self._matrix = inverse.T
        else:
            self._matrix = lu, piv
        self._age = 0
        self.factorisations += 1

    def run(self, tau: np.ndarray, record: bool = True) -> tuple[np.ndarray, ...] | None:
        """Advance one step per held torque.

        Parameters
        ----------
        tau : array_like, shape (n_steps,)
            Torque held over each step [N m].
        record : bool
            Return the states after each step.

        Returns
        -------
        phi, omega : ndarray, shape (n_steps,)
            Frame angle [rad] and rate [rad/s].
        e, ed : ndarray, shape (n_steps, n_e)
            Elastic coordinates and rates.
        p : ndarray, shape (n_steps,)
            Angular momentum about the hub [N m s].
        recorded : ndarray, shape (n_steps, 3)
            The largest squared elastic slope ``max v'²`` at the points, the arm's inertia about the hub
            [kg m²] and the tip's foreshortening ``u_L`` [m] (NaN for the linear model); all None without
            ``record``.

        Raises
        ------
        NewtonError
            Newton did not converge, the iterate left the model's range, or the state stopped being finite.
        """
        tau = np.asarray(tau, dtype=float)
        n, n_dof = tau.size, self.q.size
        if record:
            states = np.empty((n, 2 * n_dof + 1))  # q, q̇, p_φ: the z array's head
            recorded = np.full((n, 3), np.nan)
        if not np.all(np.isfinite(tau)):
            k = int(np.argmax(~np.isfinite(tau)))
            raise RequestError(f"torque at t = {self.t + k * self.h:.6g} s is {float(tau[k])}: expected a finite torque [N m]")
        linear, z, q, info = self.linear, self.z, self.q, self._info
        step = self._step_linear if linear else self._step
        for k, torque in enumerate(tau.tolist()):
            step(torque)
            if linear and not math.isfinite(q.sum()):  # a nonlinear step checks its state before taking it
                raise self._fail("the state is not finite", math.inf)
            self.t += self.h
            if record:
                states[k] = z[:2 * n_dof + 1]
                if not linear:
                    recorded[k] = info[2:]
        if not record:
            return None
        return (states[:, 0], states[:, n_dof], states[:, 1:n_dof], states[:, n_dof + 1:2 * n_dof],
                states[:, 2 * n_dof], recorded)

    def _linear_step(self, tau: float) -> np.ndarray:
        """The linear FE model's trapezoidal step from the present state: ``q_{n+1} − q_n``."""
        # solved for the increment: its round-off is relative to the step, not to the (large) angle
        if self._advance is None:
            return self._solve_linear(tau)
        return self._advance @ self.z[:2 * self.q.size] + tau * self._advance_torque

    def _step_linear(self, tau: float) -> None:
        dq = self._linear_step(tau)
        self.qd[:] = (2 / self.h) * dq - self.qd
        self.q[:] += dq
        self.p[:] = self.model.fe.M @ self.qd
        self.iterations += 1

    def _step(self, tau: float) -> None:
        self._tau[0] = tau
        x, info, z1, R = self._x, self._info, self._z1, self._R
        e_linear = self.q[1:] + self._linear_step(tau)[1:]
        np.add(e_linear, self._departure, out=x)
        previous = math.inf
        self._age += 1
        if self._age > _REFACTOR_AGE:
            self._matrix = None
        n, evaluate, tolerance, refactor, dx = self.q.size, self._evaluate, self.rtol, _REFACTOR, self._dx
        explicit, getrs = n - 1 <= _EXPLICIT_INVERSE_DOF, self._getrs
        isfinite, dot = math.isfinite, np.dot
        for it in range(self.max_iterations):
            evaluate()
            size, scale, slope2 = info[:3].tolist()
            # CasADi's max skips NaN (a NaN iterate would show slope 0 and, compiled, max |R| = −inf)
            if not (slope2 < SLOPE2_REFUSED and isfinite(size)):
                raise self._out_of_range()
            if size <= tolerance * scale or size == 0.0:
                break
            if self._matrix is None or size > refactor * previous:
                self._factor(x, z1[n + 1:2 * n], z1[n])
            previous = size
            if explicit:
                x -= dot(self._matrix, R, out=dx)
            else:
                lu, piv = self._matrix
                x -= getrs(lu, piv, R, trans=1)[0]
        else:
            raise self._fail(f"{self.max_iterations} iterations", previous,
                             self._smaller_step(tau) if self._advise else "")
        if not isfinite(z1.sum()):  # a partly NaN iterate: its NaN rows are skipped by the max above
            raise self._out_of_range()
        self.iterations += it + 1
        np.subtract(x, e_linear, out=self._departure)
        self.z[:] = z1

    def _smaller_step(self, tau: float, halvings: int = 4) -> str:
        """Which smaller step (``dt/2`` to ``dt/2**halvings``) finishes the step Newton did not, from the same
        state under the same torque: advice for the error (the state is left as it was)."""
        for k in range(1, halvings + 1):
            probe = NonlinearStepper(self.model, self.h / 2**k, q0=self.q, qd0=self.qd,
                                     max_iterations=self.max_iterations, rtol=self.rtol, backend=self._backend_asked)
            probe.z[:], probe.t, probe._advise = self.z, self.t, False
            try:
                probe.run(np.full(2**k, tau), record=False)
            except NewtonError:
                continue
            return f"this step converges at dt = {probe.h:g} s: try --dt {probe.h:g} or smaller"
        return f"it does not converge at dt = {self.h / 2**halvings:g} s either"

    @property
    def recorded(self) -> np.ndarray:
        """``[max v'², inertia about the hub, u_L]`` of the present state, shape (3,) (a view; NaN if linear)."""
        return self._info[2:]

    def _out_of_range(self) -> NewtonError:
        return ModelRangeError(f"nonlinear run left the model's range at t = {self.t:.6g} s: elastic slope beyond "
                           f"{SLOPE_REFUSED:g} rad from the frame (the coordinates need |v'| < 1): the motion is too "
                           f"violent or the step diverged; use a smaller --dt (now {self.h:g} s) or less torque")
