"""Linear model-predictive control of the arm on its reduced discrete plant, within the drive's limits.

The drive gives at most ``τ_max`` and can change the torque at most ``τ̇_max``
per second; an LQR simply clipped there plans nothing around the limit.  At
each sample the MPC solves, for the error ``e = x − x_ref`` of the reduced
modal plant (``x_ref = target · e_rigid`` is an equilibrium with zero torque:
the rigid rotation is a free integrator) and the held torques
``u_0 … u_{N−1}``::

    min  Σ_k (e_kᵀ Q e_k + u_kᵀ R u_k) + e_Nᵀ S e_N + ρ s
    s.t. e_{k+1} = A e_k + B u_k,  |u_k| ≤ τ_max,  |u_k − u_{k−1}| ≤ τ̇_max T  (u_{−1}: the torque applied last),
         |δ_k| ≤ δ_max + s (k on the tip grid),  s ≥ 0                        (tip deflection, soft)

``S`` is the DARE's solution for ``(A, B, Q, R)``: where no bound is active
the first move is exactly the LQR's ``u_0 = −K e_0`` (the unconstrained
problem's value function *is* the infinite-horizon one).  The slack's
weight ρ is an *exact* penalty (an L∞ term, one slack for the largest
violation): above the sum of the deflection rows' multipliers the soft
problem has the hard one's solution whenever that exists.

**Move blocking** (MATLAB's MPC Toolbox "manipulated variable blocking": a
control-horizon vector ``[m1, m2, …]`` of block lengths): the torque is held
over blocks of ``m_j`` samples, ``u_k = v_j``, one unknown per block, while
the prediction and the cost stay on every sample of the horizon.  A long
horizon (e.g. 2000 samples, 2 s, the length of the move) then costs a few
dozen unknowns: short blocks first (the move applied now is exact), longer
ones later.  The torque changes only at a block's start, so the rate bound
there (``|v_j − v_{j−1}| ≤ τ̇_max T``) is the rate bound at every sample,
exactly.  The deflection bound is imposed on a grid of every ``tip_stride``
samples.  With blocking the unconstrained first move is no longer the LQR's:
:meth:`MPCController.linear_law` is the blocked QP's own, ``−K_free e_0``
(the first row of ``H⁻¹F``), and that is what the verdict judges.

The QP is condensed (the states eliminated: ``M + 1`` unknowns, a dense
Hessian fixed at design time, only the linear term and the bounds change per
sample).  Each sample first tries the unconstrained minimiser ``−H⁻¹F e_0``:
when it meets every bound it is the QP's solution (a convex QP) and no solver
runs; otherwise PIQP's dense interior point (or OSQP, warm-started from the
last solution shifted by one sample) solves it; the solver and the form were
chosen by ``bench/bench_mpc.py``.  When the solver does not return a solution the controller
falls back to the unconstrained LQR law clipped to the torque and rate
bounds (to the torque applied last when the state is not finite), and counts
the sample (:attr:`MPCController.fallback_samples`).
The state comes from a Kalman filter (predictor form, fed the torque that
was applied) or is measured.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence

import control
import numpy as np
import scipy.linalg as la
import scipy.sparse as sp

from ._validate import expect_type, positive_number, whole_number
from .design import Design, Observer, kalman, lqr, lqr_weights, sensor_names
from .errors import RequestError
from .fe import FEModel
from .modal import ModalResult, modal_analysis
from .model import ControlSpec
from .plant import plant

__all__ = ["MPCController", "block_lengths", "growing_move_blocks", "mpc_controller"]

#: The longest horizon accepted [samples]: the condensed Hessian is dense, N² entries.
MAX_HORIZON = 2000


class MPCController:
    """A linear MPC with a state estimate; call :meth:`step` once per sample.

    Build it with :func:`mpc_controller`.  Attributes set there: ``plant``
    (the discrete design plant), ``K`` (the LQR gain), ``S`` (terminal
    weight), ``horizon``, ``torque_max``, ``torque_rate_max``,
    ``tip_deflection_max``, ``slack_weight``, ``observer``, ``initial_torque``, ``qp_solver``; per run:
    ``solve_times`` (s, one per QP), ``fallback_samples``.
    """

    def __init__(self, P, Q, R, reg, horizon, torque_max, torque_rate_max, tip_deflection_max, slack_weight,
                 observer, settings, initial_torque=0.0, qp_solver="piqp", blocks=None, tip_points=None,
                 shortcut=True):
        self.plant, self.K, self.S, self.regulator = P, reg.K, reg.S, reg
        self.horizon, self.torque_max, self.torque_rate_max = horizon, torque_max, torque_rate_max
        self.tip_deflection_max, self.slack_weight, self.observer = tip_deflection_max, slack_weight, observer
        self.initial_torque, self.shortcut = initial_torque, shortcut
        self.blocks = tuple(blocks) if blocks is not None else (1,) * horizon
        A, B = np.asarray(P.A), np.asarray(P.B)
        n, N, M = A.shape[0], horizon, len(self.blocks)
        Phi, Gam = _prediction(A, B, self.blocks)
        self._Phi, self._Gam = Phi, Gam
        W = np.concatenate([np.broadcast_to(Q, (N - 1, n, n)), reg.S[None]])  # stage weights, terminal S
        # Σ_k R u_k²: a move held over a block of m samples is paid m times
        H = R[0, 0] * np.diag(np.asarray(self.blocks, dtype=float)) \
            + np.einsum("kia,kij,kjb->ab", Gam, W, Gam, optimize=True)
        self._F = np.einsum("kia,kij,kjb->ab", Gam, W, Phi, optimize=True)  # (M, n): linear term = F e0
        self._H = (H + H.T) / 2
        # the unconstrained minimiser z = −H⁻¹ F e0; its first move is the law where no bound is active
        self._K_free = la.cho_solve(la.cho_factor(self._H), self._F)
        soft = tip_deflection_max is not None
        self.tip_points = np.asarray(tip_points if tip_points is not None else np.arange(1, N + 1), dtype=int) \
            if soft else np.zeros(0, dtype=int)
        # one slack, the largest violation over the horizon: an exact (L∞) penalty at one unknown, not one per point
        self._n_s = ns = 1 if soft else 0
        rows = [sp.eye(M), sp.diags([np.ones(M), -np.ones(M - 1)], [0, -1])]  # torque, rate (at block starts)
        if soft:
            d = np.asarray(P.C)[P.output_labels.index("tip_deflection")]
            self._Td = np.einsum("j,kjb->kb", d, Gam[self.tip_points - 1])  # deflection from the moves
            self._Pd = np.einsum("j,kjl->kl", d, Phi[self.tip_points - 1])
            nt = self.tip_points.size
            rows = [sp.hstack([r, sp.csc_matrix((M, 1))]) for r in rows]
            rows += [sp.hstack([sp.csc_matrix(self._Td), -sp.csc_matrix(np.ones((nt, 1)))]),
                     sp.hstack([sp.csc_matrix(self._Td), sp.csc_matrix(np.ones((nt, 1)))]),
                     sp.hstack([sp.csc_matrix((1, M)), sp.eye(1)])]
        self._G = sp.vstack(rows, format="csc")
        self._G_dense = self._G.toarray()
        Hz = la.block_diag(self._H, np.zeros((ns, ns)))
        self._q_slack = np.full(ns, slack_weight / 2 if soft else 0.0)  # ½ zᵀ(2H)z: the cost over 2
        self.qp_solver = qp_solver
        self._setup_solver(Hz, settings)
        self.reset()

    def _setup_solver(self, Hz: np.ndarray, settings: Mapping) -> None:
        """OSQP or PIQP on the condensed QP, with its settings (an unknown PIQP setting is refused)."""
        lo, hi = self.bounds(np.zeros(self.plant.nstates), 0.0)
        q = np.concatenate([np.zeros(len(self.blocks)), self._q_slack])
        if self.qp_solver == "osqp":
            try:
                import osqp
            except ModuleNotFoundError:
                raise RequestError('qp_solver = "osqp": OSQP is not installed; expected pip install "flexctrl[mpc]" '
                                   '(or qp_solver = "piqp", the default)') from None

            # check_termination 10 (OSQP's default 25): most samples converge in < 25 iterations (bench/bench_mpc.py)
            options = {"verbose": False, "warm_starting": True, "polishing": False, "max_iter": 4000,
                       "eps_abs": 1e-6, "eps_rel": 1e-6, "check_termination": 10, "rho": 0.1, **settings}
            self._solver, self._rho = osqp.OSQP(), options["rho"]
            self._solver.setup(P=sp.csc_matrix(np.triu(Hz)), q=q, A=self._G, l=lo, u=hi, **options)
        else:
            import piqp

            self._solver = piqp.DenseSolver()
            for key, value in {"eps_abs": 1e-6, "eps_rel": 1e-6, "max_iter": 250, **settings}.items():
                if not hasattr(self._solver.settings, key):
                    raise RequestError(f"settings: {key!r} is not a PIQP setting (qp_solver = 'piqp')")
                setattr(self._solver.settings, key, value)
            # rows with no bound on either side (the rate rows without a rate limit) are left out: PIQP would zero
            # them itself, printing a note to stderr at every setup
            self._piqp_rows = np.isfinite(lo) | np.isfinite(hi)
            rows = self._piqp_rows
            self._solved, self._piqp_data = piqp.PIQP_SOLVED, (Hz, q, None, None, self._G_dense[rows], lo[rows], hi[rows])

    @property
    def dt(self) -> float:
        """Sample time [s] (:class:`flexctrl.closed_loop.SampledController`)."""
        return float(self.plant.dt)

    @property
    def input_labels(self) -> list[str]:
        """What :meth:`step` reads: the observer's sensors, or the plant's states without one; then ``target``."""
        read = self.observer.sensors if self.observer is not None else self.plant.state_labels
        return [*read, "target"]

    def solve_time_summary(self) -> dict:
        """``median``, ``p99``, ``max`` of the QP solve times of the last run [ms] (``None`` before any)."""
        t = 1e3 * np.asarray(self.solve_times, dtype=float)
        if not t.size:
            return {"median": None, "p99": None, "max": None}
        return {"median": float(np.median(t)), "p99": float(np.percentile(t, 99)), "max": float(t.max())}

    def reset(self) -> None:
        """Back to the start: zero estimate, last torque ``initial_torque``, empty timing record."""
        self.x_hat = np.zeros(self.plant.nstates)
        self.u_prev = self.initial_torque
        self._z = None
        # the solvers keep state between solves (OSQP its iterate and adapted ρ, PIQP its preconditioner, reused
        # on update): start afresh, so that every run replays exactly
        if self.qp_solver == "osqp":
            self._solver.update_settings(rho=self._rho)
            self._solver.warm_start(x=np.zeros(self._G.shape[1]), y=np.zeros(self._G.shape[0]))
        else:
            self._solver.setup(*self._piqp_data)
        self.solve_times: list[float] = []
        self.fallback_samples = 0
        self.last_kind = None  # what gave the last torque: "unconstrained", "qp" or "fallback"

    def bounds(self, e0: np.ndarray, u_prev: float) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds of the constraint rows ``G z`` at error ``e0`` and last torque ``u_prev``."""
        M, tm = len(self.blocks), self.torque_max
        dm = self.torque_rate_max * self.plant.dt if self.torque_rate_max is not None else np.inf
        lo = [np.full(M, -tm), np.full(M, -dm)]
        hi = [np.full(M, tm), np.full(M, dm)]
        lo[1][0] += u_prev
        hi[1][0] += u_prev
        if self._n_s:
            free = self._Pd @ e0
            dmax, nt = self.tip_deflection_max, self.tip_points.size
            lo += [np.full(nt, -np.inf), -dmax - free, np.zeros(1)]
            hi += [dmax - free, np.full(nt, np.inf), np.full(1, np.inf)]
        return np.concatenate(lo), np.concatenate(hi)

    def qp(self, e0: np.ndarray, u_prev: float) -> dict:
        """The QP at one state: ``min ½ zᵀ P z + qᵀ z, l ≤ G z ≤ u``, ``z = [v_0 … v_{M−1}, s…]`` (dense arrays).

        ``v_j`` is the torque held over block ``j`` (``blocks``; one sample each without blocking), ``s`` the
        slacks of the deflection bound at ``tip_points``.
        """
        lo, hi = self.bounds(e0, u_prev)
        Pz = 2 * la.block_diag(self._H, np.zeros((self._n_s, self._n_s)))
        return {"P": Pz, "q": np.concatenate([2 * self._F @ e0, 2 * self._q_slack]), "G": self._G.toarray(),
                "l": lo, "u": hi}

    def predicted_tip_deflection(self, e0: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The tip deflection the QP predicts on its grid for the moves ``z`` from ``e0``: samples (1-based), [m]."""
        if not self._n_s:
            d = np.asarray(self.plant.C)[self.plant.output_labels.index("tip_deflection")]
            k = np.arange(1, self.horizon + 1)
            return k, (np.einsum("j,kjb->kb", d, self._Gam) @ z[:len(self.blocks)]
                       + np.einsum("j,kjl->kl", d, self._Phi) @ e0)
        return self.tip_points.copy(), self._Td @ z[:len(self.blocks)] + self._Pd @ e0

    def shifted(self, z: np.ndarray) -> np.ndarray:
        """The last solution one sample on: each block's move read one sample later; the slacks as they were."""
        M = len(self.blocks)
        starts = np.concatenate([[0], np.cumsum(self.blocks)[:-1]])
        u = np.repeat(z[:M], self.blocks)
        return np.concatenate([np.append(u[1:], u[-1])[starts], z[M:]])

    def solve(self, e0: np.ndarray, u_prev: float) -> tuple[np.ndarray | None, str]:
        """Solve the QP at ``e0``; the moves and slacks ``z``, or None, and the status.

        With ``shortcut`` the unconstrained minimiser ``−H⁻¹F e0`` (slacks 0) is tried first: when it meets
        every bound it *is* the QP's solution (a convex QP; status ``"unconstrained"``), and no solver runs.
        """
        lo, hi = self.bounds(e0, u_prev)
        start = time.perf_counter()
        if self.shortcut:
            z = np.concatenate([-self._K_free @ e0, np.zeros(self._n_s)])
            Gz = self._G_dense @ z
            if np.all(np.isfinite(z)) and np.all(Gz >= lo) and np.all(Gz <= hi):
                self.solve_times.append(time.perf_counter() - start)
                self._z = z
                return z, "unconstrained"
        q = np.concatenate([self._F @ e0, self._q_slack])
        if self.qp_solver == "piqp":  # interior point: nothing to warm-start
            self._solver.update(c=q, h_l=lo[self._piqp_rows], h_u=hi[self._piqp_rows])
            status = self._solver.solve()
            self.solve_times.append(time.perf_counter() - start)
            x = self._solver.result.x
            status = "solved" if status == self._solved else str(status)
        else:
            self._solver.update(q=q, l=lo, u=hi)
            if self._z is not None:
                self._solver.warm_start(x=self.shifted(self._z))
            res = self._solver.solve(raise_error=False)  # a failed solve is a status here: step() falls back
            self.solve_times.append(time.perf_counter() - start)
            status, x = res.info.status, res.x
        if status not in ("solved", "solved inaccurate") or x is None or not np.all(np.isfinite(x)):
            return None, status
        self._z = np.array(x)
        return self._z, status

    def _clip(self, u: float) -> float:
        """``u`` within the rate bound from the torque applied last, then within the torque bound."""
        if self.torque_rate_max is not None:
            dm = self.torque_rate_max * self.plant.dt
            u = min(max(u, self.u_prev - dm), self.u_prev + dm)
        return min(max(u, -self.torque_max), self.torque_max)

    def _fallback(self, e0: np.ndarray) -> float:
        u = float(-(self.K @ e0)[0])
        if not np.isfinite(u):  # no usable state (a non-finite reading): hold the torque applied last
            return self.u_prev
        return self._clip(u)

    def step(self, y: np.ndarray, target: float) -> float:
        """One sample: the readings (sensor outputs, or the plant's states without an observer) → torque [N m]."""
        y = np.atleast_1d(np.asarray(y, dtype=float))
        P = self.plant
        e_r = np.zeros(P.nstates)
        e_r[P.state_labels.index("rigid_angle")] = 1.0
        # predictor form: x̂ is the estimate of x_k from the readings up to k − 1; y_k corrects the next one
        x = y if self.observer is None else self.x_hat
        e0 = x - target * e_r
        z, status = self.solve(e0, self.u_prev)
        if z is None:
            self.fallback_samples += 1
            u = self._fallback(e0)
        else:
            u = self._clip(float(z[0]))  # the solver meets the bounds to its tolerance; the drive must exactly
        self.last_kind = "fallback" if z is None else "unconstrained" if status == "unconstrained" else "qp"
        if self.observer is not None:
            A, B = np.asarray(P.A), np.asarray(P.B)
            Po = self.observer.plant
            innovation = y - np.asarray(Po.C) @ x - np.asarray(Po.D)[:, 0] * u
            self.x_hat = A @ x + B[:, 0] * u + self.observer.L @ innovation
        self.u_prev = u
        return u

    def affine_qp(self) -> dict:
        """The QP of every sample as fixed arrays, affine in the error ``e0`` (n,) and the last torque ``u_prev``.

        ``min ½ zᵀ P z + qᵀ z`` s.t. ``l ≤ G z ≤ u`` with ``q = q_e e0 + q_0``, ``l = l_0 + l_e e0 + l_u u_prev``,
        ``u = u_0 + u_e e0 + u_u u_prev`` (``±inf``: no bound); ``z_free`` (n_z, n): the unconstrained minimiser
        ``z = z_free e0`` (slack 0).  :meth:`qp` and :meth:`bounds` are these at one state (tested).
        """
        M, n, ns = len(self.blocks), self.plant.nstates, self._n_s
        lo, hi = self.bounds(np.zeros(n), 0.0)
        nc = lo.size
        l_e, u_e, l_u, u_u = np.zeros((nc, n)), np.zeros((nc, n)), np.zeros(nc), np.zeros(nc)
        l_u[M] = u_u[M] = 1.0  # the first rate row counts from the torque applied last
        if ns:
            nt = self.tip_points.size
            u_e[2 * M:2 * M + nt] = -self._Pd
            l_e[2 * M + nt:2 * M + 2 * nt] = -self._Pd
        return {"P": 2 * la.block_diag(self._H, np.zeros((ns, ns))), "G": self._G_dense.copy(),
                "q_e": np.vstack([2 * self._F, np.zeros((ns, n))]),
                "q_0": 2 * np.concatenate([np.zeros(M), self._q_slack]),
                "l_0": lo, "l_e": l_e, "l_u": l_u, "u_0": hi, "u_e": u_e, "u_u": u_u,
                "z_free": np.vstack([-self._K_free, np.zeros((ns, n))]), "K": self.K.copy(), "moves": M}

    def osqp_codegen(self, folder, prefix: str) -> None:
        """OSQP's own C code generation for this QP (``parameters="vectors"``: ``P`` and ``G`` fixed, ``q``, ``l``,
        ``u`` updated per sample), from the state :meth:`reset` leaves; OSQP only (PIQP generates no code)."""
        if self.qp_solver != "osqp":
            raise RequestError(f"qp_solver = {self.qp_solver!r}: no code generation (only 'osqp' has one)")
        self.reset()
        self._solver.codegen(str(folder), parameters="vectors", prefix=prefix, force_rewrite=True)

    @property
    def free_gain(self) -> np.ndarray:
        """``K_free`` (1, n): the first move of the unconstrained QP is ``−K_free e0``."""
        return self._K_free[:1].copy()

    def linear_law(self) -> control.StateSpace:
        """The MPC where no bound is active, as a discrete controller: ``u = −K_free(x̂ − x_ref)``.

        ``K_free`` is the first row of ``H⁻¹F``, the unconstrained QP's first move: without move blocking it is
        the LQR's ``K`` (the DARE terminal cost; tested), with blocking the blocked horizon's own gain.

        With the observer: inputs ``[*sensors, "target"]``, states ``xhat_*`` (the Kalman predictor fed this
        torque); without: inputs ``[*states, "target"]``, static.  Output ``torque``.
        """
        P = self.plant
        n = P.nstates
        e_r = np.zeros((n, 1))
        e_r[P.state_labels.index("rigid_angle")] = 1.0
        K = self.free_gain
        if self.observer is None:
            return control.ss(np.zeros((0, 0)), np.zeros((0, n + 1)), np.zeros((1, 0)), np.hstack([-K, K @ e_r]),
                              P.dt, inputs=[*P.state_labels, "target"], outputs=["torque"], name="mpc_linear")
        # u_k = −K(x̂_k − x_ref) with x̂_k the predictor's estimate; x̂⁺ = A x̂ + B u + L (y − C x̂ − D u)
        Po = self.observer.plant
        A, B, C, D, L = (np.asarray(m) for m in (P.A, P.B, Po.C, Po.D, self.observer.L))
        Ac = A - B @ K - L @ C + L @ D @ K
        Bc = np.hstack([L, (B - L @ D) @ K @ e_r])
        Dc = np.hstack([np.zeros((1, C.shape[0])), K @ e_r])
        return control.ss(Ac, Bc, -K, Dc, P.dt, inputs=[*self.observer.sensors, "target"], outputs=["torque"],
                          states=[f"xhat_{s}" for s in P.state_labels], name="mpc_linear")


def _prediction(A: np.ndarray, B: np.ndarray, blocks: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """``e_k = Φ_k e_0 + Γ_k v`` (k = 1 … N), the torque ``v_j`` held over block ``j``: Φ (N, n, n), Γ (N, n, M)."""
    n, N, M = A.shape[0], int(sum(blocks)), len(blocks)
    block_of = np.repeat(np.arange(M), blocks)  # the block that holds u_k
    Phi = np.empty((N, n, n))
    Gam = np.zeros((N, n, M))
    Ak = np.eye(n)
    for k in range(N):
        if k:
            Gam[k] = A @ Gam[k - 1]
        Gam[k, :, block_of[k]] += B[:, 0]
        Ak = A @ Ak
        Phi[k] = Ak
    return Phi, Gam


def growing_move_blocks(horizon: int, ones: int = 10, growth: float = 1.3, longest: int = 200) -> tuple[int, ...]:
    """A move-blocking vector for a long horizon: ``ones`` single samples, then blocks growing by ``growth`` up
    to ``longest`` samples, the last cut to end at ``horizon`` (fine moves now, coarse ones far ahead).

    Parameters
    ----------
    horizon : int
        Prediction horizon [samples].
    ones : int
        Leading blocks of one sample.
    growth : float
        Ratio of a block to the one before, > 1.
    longest : int
        Longest block [samples].

    Returns
    -------
    tuple of int
        Block lengths [samples] summing to ``horizon`` (the ``move_blocks`` of :func:`mpc_controller`).
    """
    blocks, length = [1] * ones, 1.0
    while sum(blocks) < horizon:
        length = min(length * growth, longest)
        blocks.append(round(length))
    blocks[-1] -= sum(blocks) - horizon
    return tuple(b for b in blocks if b > 0)


def block_lengths(horizon: int, blocks: Sequence[int] | None) -> tuple[int, ...] | None:
    """The block lengths of a horizon, as MATLAB's MPC Toolbox reads a control-horizon vector ``[m1, m2, …]``.

    The moves are held over blocks of ``m1, m2, …`` samples; when they sum to less than ``horizon`` a last block
    fills it.  More than ``horizon`` is refused (MATLAB truncates silently).  None: no blocking.
    """
    if blocks is None:
        return None
    if isinstance(blocks, (str, bytes)) or not isinstance(blocks, Sequence) or not len(blocks):
        raise RequestError(f"move_blocks = {blocks!r}: expected a list of whole numbers of samples >= 1")
    out = [whole_number("move_blocks", b, 1, MAX_HORIZON * 10, what="whole numbers of samples >= 1") for b in blocks]
    if sum(out) > horizon:
        raise RequestError(f"move_blocks = {list(blocks)!r}: they sum to {sum(out)} samples, expected at most "
                           f"horizon = {horizon}")
    if sum(out) < horizon:
        out.append(horizon - sum(out))
    return tuple(out)


def mpc_controller(fe: FEModel, n_modes: int, *, sample_time: float, horizon: int,
                   weights: Mapping[str, float], torque_max: float, torque_rate_max: float | None = None,
                   tip_deflection_max: float | None = None, slack_weight: float = 1e4,
                   observer: Observer | None = None, sensors: Sequence[str] = ("hub_angle",),
                   modes: ModalResult | None = None, settings: Mapping | None = None,
                   initial_torque: float = 0.0, qp_solver: str = "piqp", move_blocks: Sequence[int] | None = None,
                   tip_stride: int | None = None, shortcut: bool = True) -> MPCController:
    """Build a linear MPC on the reduced discrete plant (module docstring).

    Parameters
    ----------
    fe : FEModel
    n_modes : int
        Flexible modes of the prediction model (rigid + ``n_modes``: ``2 (n_modes + 1)`` states).
    sample_time : float
        [s].
    horizon : int
        ``N`` samples, 1 … 2000.
    weights : mapping
        Keyword arguments of :func:`flexctrl.lqr_weights` (``tip_position``, ``modal_energy``, ``torque`` …).
    torque_max : float
        Hard torque bound [N m], > 0.
    torque_rate_max : float, optional
        Hard torque-rate bound [N m/s], > 0.
    tip_deflection_max : float, optional
        Soft bound on the tip deflection [m], > 0.
    slack_weight : float
        Exact-penalty weight ρ on the deflection slack [1/m], > 0.
    observer : Observer, optional
        A Kalman filter (:func:`flexctrl.kalman`) on this plant (``plant(fe, n_modes, [..sensors], dt)``);
        None: :meth:`MPCController.step` reads the plant's states.
    sensors : sequence of str
        Outputs the plant carries for the observer.
    modes : ModalResult, optional
    settings : mapping, optional
        Settings of the QP solver (e.g. ``max_iter``, ``eps_abs``).
    qp_solver : {"piqp", "osqp"}
        PIQP's dense interior point (default) or OSQP's ADMM, warm-started, on the condensed QP.  Chosen by
        ``bench/bench_mpc.py`` (docs/export-notes.md): with the soft tip bound active OSQP fails on 21–57 % of
        the samples of a 0.5 rad move (each then a counted fallback), PIQP on under 0.5 %; without it OSQP is
        2–3× faster in median and both take well under 1 ms.
    initial_torque : float
        Torque applied before the first sample [N m] (the rate bound counts from it), ``|τ| ≤ torque_max``:
        the hard torque bound must hold where the controller starts.  Default 0, at rest.
    move_blocks : sequence of int, optional
        Move blocking (:func:`block_lengths`): the torque is held over blocks of these many samples, one unknown
        per block, while the cost and the prediction stay on every sample of the horizon; the rate bound is
        applied at each block's start, where the only change happens, so it holds exactly at every sample.
        None: one move per sample.
    tip_stride : int, optional
        The deflection bound is imposed every ``tip_stride`` samples of the horizon (and at its end), with one
        slack for them all (the largest violation).  Default ``ceil(horizon / 400)``: every sample up to a
        400-sample horizon.
    shortcut : bool
        Try the unconstrained minimiser first (:meth:`MPCController.solve`); exact, it only skips the solver.

    Returns
    -------
    MPCController
    """
    expect_type("mpc_controller(fe)", fe, FEModel)
    n_modes = whole_number("n_modes", n_modes, 0, fe.n_dof - 1)
    horizon = whole_number("horizon", horizon, 1, MAX_HORIZON, what=f"a whole number of samples from 1 to {MAX_HORIZON}")
    blocks = block_lengths(horizon, move_blocks)
    stride = -(-horizon // 400) if tip_stride is None else whole_number("tip_stride", tip_stride, 1, horizon)
    tip_points = np.unique(np.append(np.arange(stride, horizon + 1, stride), horizon))
    sample_time = positive_number("sample_time", sample_time, "a time > 0 [s]")
    torque_max = positive_number("torque_max", torque_max, "a torque > 0 [N m]")
    if torque_rate_max is not None:
        torque_rate_max = positive_number("torque_rate_max", torque_rate_max, "a torque rate > 0 [N m/s]")
    if tip_deflection_max is not None:
        tip_deflection_max = positive_number("tip_deflection_max", tip_deflection_max, "a deflection > 0 [m]")
    slack_weight = positive_number("slack_weight", slack_weight, "a penalty weight > 0 [1/m]")
    if qp_solver not in ("piqp", "osqp"):
        raise RequestError(f"qp_solver = {qp_solver!r}: expected 'piqp' or 'osqp'")
    if isinstance(initial_torque, bool) or not isinstance(initial_torque, (int, float, np.integer, np.floating)) \
            or not abs(initial_torque) <= torque_max:
        raise RequestError(f"initial_torque = {initial_torque!r}: expected a torque within the hard bound "
                           f"|τ| <= torque_max = {torque_max:g} N m (the torque applied before the first sample)")
    outputs = list(dict.fromkeys(["hub_angle", "tip_position", "tip_deflection", *sensors]))
    P = plant(fe, n_modes, outputs, modes=modes, dt=sample_time)
    if observer is not None and (list(observer.plant.state_labels) != list(P.state_labels)
                                 or abs(float(observer.plant.dt) - sample_time) > 1e-12 * sample_time):
        raise RequestError("observer: expected a Kalman filter designed on plant(fe, n_modes, sensors, dt=sample_time)")
    Q, R = lqr_weights(fe, n_modes, modes=modes, **dict(weights))
    reg = lqr(P, Q, R)
    return MPCController(P, Q, R, reg, horizon, torque_max, torque_rate_max, tip_deflection_max, slack_weight,
                         observer, dict(settings or {}), float(initial_torque), qp_solver, blocks, tip_points,
                         bool(shortcut))


def mpc_design(fe: FEModel, spec: ControlSpec, modes: ModalResult | None = None) -> Design:
    """The MPC a ``design = "mpc"`` spec asks for, with the spec's Kalman filter for its state.

    The prediction model is rigid + ``spec.n_modes`` (default up to 8) at the spec's sample time; the
    weights are the spec's LQR weights (the MPC's unconstrained law is that LQR), the bounds its
    ``torque_max``, ``torque_rate_max`` and the soft ``tip_deflection_max``; the observer is the Kalman
    filter from ``spec.sensors`` with its process and sensor noise.

    Returns
    -------
    Design
        ``controller`` the :class:`MPCController` (a :class:`flexctrl.closed_loop.SampledController`),
        ``law`` its unconstrained linear law (what the full-order verdict and ζ* judge).
    """
    expect_type("mpc_design(spec)", spec, ControlSpec)
    if modes is None or not modes.complete:
        modes = modal_analysis(fe, method="dense")
    n_modes = spec.n_modes if spec.n_modes is not None else min(8, fe.n_dof - 1)
    sensors = sensor_names(spec.sensors[0] if len(spec.sensors) == 1 else spec.sensors)
    outputs = list(dict.fromkeys(["hub_angle", "tip_position", "tip_deflection", *sensors]))
    P = plant(fe, n_modes, outputs, modes=modes, dt=spec.sample_time)
    noise = np.broadcast_to(np.asarray(spec.sensor_noise, dtype=float), (len(sensors),))
    observer = kalman(P, list(sensors), spec.process_noise, noise)
    controller = mpc_controller(fe, n_modes, sample_time=spec.sample_time, horizon=spec.horizon,
                                weights=spec.weights, torque_max=spec.torque_max,
                                torque_rate_max=spec.torque_rate_max, tip_deflection_max=spec.tip_deflection_max,
                                slack_weight=spec.slack_weight, observer=observer, sensors=sensors, modes=modes,
                                qp_solver=spec.qp_solver, move_blocks=spec.move_blocks)
    return Design(spec, controller, controller.plant, controller.regulator, observer, tuple(sensors),
                  law=controller.linear_law())
