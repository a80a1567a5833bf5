"""Modal damping on the geometrically nonlinear arm: its small-motion limit is the modally damped linear model.

The nonlinear arm takes ``[damping] modal_ratio`` (or a spec's ``verify_damping``) as the constant matrix
``C = (M Φ) diag(2 ζ_k ω_k) (M Φ)ᵀ`` of the arm at rest (:func:`flexctrl.fe.modal_damping_matrix`).  The
oracles: the linear FE model with the same modal damping (:func:`flexctrl.simulate`, modal superposition,
which never forms ``C``), the free decay ``e^{-ζ ω t}`` of a mode, and the undamped run.
"""

import dataclasses
import json

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

import flexctrl as f
from flexctrl.cli import main
from flexctrl.fe import modal_damping_matrix
from flexctrl.model import Damping, load_arm
from flexctrl.nl_model import nonlinear_model
from flexctrl.nonlinear import simulate_nonlinear
from conftest import MODELS

PAPER = MODELS / "bazezew_pinpin.toml"
ZETA = (0.02, 0.05)  # first flexible mode 2 %, the higher ones 5 %: the per-mode ratios are read as the linear model


@pytest.fixture(scope="module")
def damped():
    """The paper's 4-element arm with modal damping, its FE model and its modes."""
    arm = dataclasses.replace(load_arm(PAPER), damping=Damping(modal_ratio=ZETA))
    fe = f.assemble(arm)
    return fe, f.modal_analysis(fe)


def test_damping_matrix_is_diagonal_on_the_modes(damped):
    # on modal_analysis's M-orthonormal modes (its own eigen-solve of the full problem, rigid mode included),
    # Phi^T C Phi = diag(2 zeta_k omega_k) with the rigid mode's 0: the definition of modal damping
    fe, modes = damped
    C = modal_damping_matrix(fe).toarray()
    assert modes.complete and modes.n_rigid == 1
    assert_allclose(modes.shapes.T @ C @ modes.shapes, np.diag(modes.modal_damping), rtol=0,
                    atol=1e-12 * modes.modal_damping.max())  # round-off of the two eigen-solves
    assert not C[0].any() and not C[:, 0].any()  # the rigid rotation is exactly undamped


def _relative_departure(fe, amplitude, dt=1e-3, t_end=1.5):
    """max |nonlinear − linear| / max |linear| of the tip deflection under a bang-bang of ``amplitude`` N m."""
    t = np.arange(0.0, t_end + dt / 2, dt)
    u = amplitude * np.where(t < 0.25, 1.0, np.where(t < 0.5, -1.0, 0.0))
    linear = f.simulate(fe, u, t_end, dt, outputs=("tip_deflection",))
    # Newmark (trapezoidal) loads the step with the mean of its end samples; the nonlinear scheme holds one
    # value over the step: the same mean, so both are the trapezoidal rule on the same load
    held = np.append(0.5 * (u[:-1] + u[1:]), 0.0)
    nonlinear = simulate_nonlinear(fe, held, t_end, dt, outputs=("tip_deflection",), linearity=False)
    y = linear.y["tip_deflection"]
    return np.max(np.abs(nonlinear.y["tip_deflection"] - y)) / np.max(np.abs(y))


def test_small_motion_limit_is_the_modally_damped_linear_model(damped):
    # The arm's motion is odd in the torque (mirror symmetry), so y_nl(a) = a y1 + a^3 y3 + ...: the relative
    # departure from the linear model falls as a^2 when the damping is the same on both sides, and doubling
    # the torque multiplies it by 4 (any mismatch in C would be linear in a: a ratio of 1, not 4).
    # Measured 4.6e-5 and 1.85e-4 (ratio 3.985); 3 % covers the a^4 term and Newton's 1e-8 tolerance.
    fe, _ = damped
    small, double = _relative_departure(fe, 0.1), _relative_departure(fe, 0.2)
    assert small < 1e-3  # the linear limit (the paper's 0.1 N m moves deflect the arm by v' ~ 0.01)
    assert_allclose(double / small, 4.0, rtol=0.03)


def test_free_decay_of_the_first_mode_is_zeta_omega(damped):
    # Released from 1 mm of the first flexible mode's shape (modal_analysis's, not the damping matrix's), the
    # tip's peaks decay as exp(-zeta_1 omega_1 t) and ring at omega_1 sqrt(1 - zeta_1^2) (a damped oscillator).
    # The trapezoidal rule's error is (h omega)^2 / 12 = 2.4e-5 here; measured 6.5e-5 (decay), 2.5e-5 (frequency).
    fe, modes = damped
    omega = modes.flexible_omega[0]
    shape = modes.shapes[:, modes.n_rigid]
    q0 = 1e-3 / abs(fe.outputs["tip_deflection"] @ shape) * shape
    dt, t_end = 5e-4, 10 * 2 * np.pi / omega
    n = int(round(t_end / dt)) + 1
    r = simulate_nonlinear(fe, np.zeros(n), (n - 1) * dt, dt, q0=q0, outputs=("tip_deflection",), linearity=False)
    y, t = r.y["tip_deflection"], r.t
    k = np.flatnonzero((y[1:-1] > y[:-2]) & (y[1:-1] >= y[2:])) + 1
    a, b, c = y[k - 1], y[k], y[k + 1]
    p = 0.5 * (a - c) / (a - 2 * b + c)  # the parabola through three samples: its vertex
    peaks, times = b - 0.25 * (a - c) * p, t[k] + p * dt
    assert peaks.size >= 9
    assert_allclose(-np.polyfit(times, np.log(peaks), 1)[0], ZETA[0] * omega, rtol=1e-3)
    assert_allclose(2 * np.pi / np.mean(np.diff(times)), omega * np.sqrt(1 - ZETA[0] ** 2), rtol=1e-3)


def test_zero_modal_ratio_is_undamped():
    # --verify-damping 0 declares modal_ratio = (0,): no damping, the undamped arm's run to the bit
    arm = load_arm(PAPER)
    undamped, zero = (f.assemble(dataclasses.replace(arm, damping=d)) for d in (Damping(), Damping(modal_ratio=(0.0,))))
    assert nonlinear_model(zero).fe.C.nnz == 0
    runs = [simulate_nonlinear(fe, lambda t: 0.1, 0.3, 1e-3, linearity=False, outputs=("tip_deflection", "hub_angle"))
            for fe in (undamped, zero)]
    for name in ("tip_deflection", "hub_angle"):
        assert_array_equal(runs[1].y[name], runs[0].y[name])


def test_control_lqg_nonlinear_on_the_paper_arm(capsys):
    # the bundled paper spec is judged on 0.1 % modal damping (verify_damping; the file has no [damping]):
    # --nonlinear was refused for it ("modal damping ... expected rayleigh damping or none")
    code = main(["control", str(PAPER), "--design", "lqg", "--nonlinear", "--t-end", "1.5", "--elements", "4",
                 "--json"])
    out, err = capsys.readouterr()
    assert code == 0, err
    summary = json.loads(out)
    assert summary["verify_damping"] == 1e-3 and summary["stability"] == "stable"
    # 0.75 rad/s on a 0.5 rad move: the linear model holds (measured 0.15 % and 0.51 % of peak tip deflection)
    assert summary["linearity"]["valid"] and summary["open_loop_linearity"]["valid"]
