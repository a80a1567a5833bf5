"""Newton in the nonlinear referee at large motion (issue 20 item 4): fast, and the same answer.

The independent reference is the same trapezoidal scheme solved to round-off: Newton to rtol = 1e-12 with
a fresh Newton matrix at every iteration (``_REFACTOR = 0``: any iteration that does not reach the
tolerance refactors).  The fast path (modified Newton, rtol = 1e-8) must give its states to the
accumulated Newton tolerance: each step's momentum residual is below rtol of the momenta in play, and over
``n`` steps such per-step errors add at most linearly (the trapezoidal rule is non-dissipative), so the
states agree to ``n · rtol`` of their size.
"""

import dataclasses

import numpy as np
import pytest
from numpy.testing import assert_allclose

import flexctrl.nl_stepper as nl_stepper
from flexctrl import TorqueProfile, bundled_model, load_arm, sample_torque
from flexctrl.nl_model import dense_terms, newton_terms
from flexctrl.nonlinear import NonlinearStepper, nonlinear_model
from flexctrl.simulation import time_grid

DT, DURATION = 1e-4, 0.4  # ±20 N m for 0.2 s each: 4000 steps, the elastic slopes reach 0.75


@pytest.fixture(scope="module")
def bang_bang():
    arm = dataclasses.replace(load_arm(bundled_model(), elements=8))
    nl = nonlinear_model(arm)
    u = sample_torque(TorqueProfile("bangbang", amplitude=20.0, duration=DURATION), time_grid(DURATION, DT),
                      rule="interval")[:-1]
    return nl, u


def _run(nl, u, refactor, rtol):
    old = nl_stepper._REFACTOR
    nl_stepper._REFACTOR = refactor
    try:
        stepper = NonlinearStepper(nl, DT, rtol=rtol)
        phi, omega, e, ed, p, _ = stepper.run(u)
    finally:
        nl_stepper._REFACTOR = old
    return stepper, np.column_stack([phi, e]), np.column_stack([omega, ed])


@pytest.mark.parametrize("inverse", [True, False], ids=["explicit-inverse", "lu-solve"])
def test_fast_newton_gives_the_fully_converged_states_at_large_motion(bang_bang, inverse, monkeypatch):
    """Both ways of applying Newton's matrix (its explicit inverse on small meshes, getrs on its LU beyond
    ``_EXPLICIT_INVERSE_DOF``) against the reference solved to round-off."""
    nl, u = bang_bang
    reference, q_ref, qd_ref = _run(nl, u, 0.0, 1e-12)
    monkeypatch.setattr(nl_stepper, "_EXPLICIT_INVERSE_DOF", nl.n_dof if inverse else 0)
    fast, q, qd = _run(nl, u, nl_stepper._REFACTOR, 1e-8)
    assert isinstance(fast._matrix, tuple) is not inverse  # the path asked for was taken
    assert reference.factorisations >= u.size  # the reference really refactored at every step
    assert np.abs(q_ref[:, 1:]).max() > 0.5  # large motion: slopes far from the linear range
    bound = u.size * 1e-8  # n steps times Newton's relative tolerance (module docstring)
    assert_allclose(q, q_ref, rtol=0, atol=bound * np.abs(q_ref).max())
    assert_allclose(qd, qd_ref, rtol=0, atol=bound * np.abs(qd_ref).max())


@pytest.mark.parametrize("inverse", [True, False], ids=["explicit-inverse", "lu-solve"])
def test_large_motion_refactors_on_a_minority_of_steps(bang_bang, inverse, monkeypatch):
    """A refactoring (``newton_terms``, dense LU and inverse) costs 10-20 iterations, and a fresh matrix
    contracts little better than a stale one at large motion (measured: 0.03-0.1 a step later), so refactoring on most
    steps is waste.  Measured here: 1008 refactorings in 4000 steps and 6.2 iterations a step with the
    0.3 rule; the old 0.1 rule refactored 2716 times (68 % of steps) for 4.9 iterations."""
    nl, u = bang_bang
    monkeypatch.setattr(nl_stepper, "_EXPLICIT_INVERSE_DOF", nl.n_dof if inverse else 0)
    stepper, _, _ = _run(nl, u, nl_stepper._REFACTOR, 1e-8)
    assert stepper.factorisations <= 0.4 * u.size
    assert stepper.iterations / u.size <= 8.0  # Newton still converges in a handful of iterations


def _arms():
    from flexctrl import Arm, Segment
    segments = (Segment(0.8, 7e10, 2e-10, 2700.0, 1.5e-4), Segment(0.7, 2e11, 1e-10, 8000.0, 1e-4))
    stepped = Arm("stepped", segments, hub_inertia=0.02, tip_mass=0.1, tip_inertia=1e-4, elements=6, frame="chord")
    paper = load_arm(bundled_model(), elements=32)
    return [stepped, dataclasses.replace(stepped, frame="tangent"), paper, dataclasses.replace(paper, elements=1),
            dataclasses.replace(paper, elements=3, mass_quadrature=9)]


@pytest.mark.parametrize("arm", _arms(), ids=["stepped", "stepped-tangent", "paper32", "one-element", "9-point"])
def test_newton_matrix_by_elements_is_the_dense_formulation(arm):
    """``newton_terms`` (per-element blocks, the foreshortening's coupling as a semiseparable running sum)
    against ``dense_terms`` (the dense ``G = ∂u/∂e`` at every point and full products ``Jᵀ ρA J``, written
    independently from the same energies), at a large-motion state (elastic slopes 0.8, hub and tip
    inertia, tip mass): equal to round-off (1e-13 of the largest entry)."""
    nl = nonlinear_model(arm)
    rng = np.random.default_rng(1)
    e = rng.uniform(-1, 1, nl.n_dof - 1)
    e *= 0.8 / np.abs(nl.dense_rows[1] @ e).max()
    dense = dense_terms(nl, e, rng.standard_normal(e.size), 2.0)
    M, K_t = newton_terms(nl, e)
    assert_allclose(M, dense["M"], rtol=0, atol=1e-13 * np.abs(dense["M"]).max())
    assert_allclose(K_t, dense["K_t"], rtol=0, atol=1e-13 * np.abs(dense["K_t"]).max())
    assert np.abs(dense["M"][1:, 1:] - nonlinear_model(arm).fe.M[1:, 1:].toarray()).max() > 1e-3 * np.abs(M).max()
