"""Modal analysis against closed-form Euler–Bernoulli theory (tests/reference.py)."""

import dataclasses

import numpy as np
import pytest
from numpy.testing import assert_allclose

import flexctrl as fc
import reference
from conftest import MODELS

L, EI, RHOA = 1.5, 2e11 * 1e-10, 8000 * 1e-4  # the paper's arm


def arm(**changes):
    return dataclasses.replace(fc.load_arm(fc.bundled_model()), **changes)


def omega(n_el, n=5, **changes):
    return fc.modal_analysis(fc.assemble(arm(elements=n_el, **changes)), n).flexible_omega


def test_converges_to_hinged_free_theory_at_rate_h4():
    # closed form: beta L roots of tan = tanh (hinged-free); Hermite cubic eigenvalues converge
    # like h^(2(p+1-m)) = h^4 (Strang & Fix, An Analysis of the Finite Element Method, Sec. 6.3)
    exact = reference.frequencies_bvp(L, EI, RHOA, n=3)
    errors = np.array([omega(n, 3) / exact - 1 for n in (8, 16, 32)])
    assert np.all(errors > 0)  # consistent mass: Rayleigh-Ritz upper bounds
    rates = np.log2(errors[:-1] / errors[1:])
    assert_allclose(rates, 4.0, atol=0.25)


def test_fine_mesh_matches_hinged_free_theory():
    assert_allclose(omega(128), reference.frequencies_bvp(L, EI, RHOA, n=5), rtol=1e-6)


def test_fine_mesh_matches_the_full_boundary_value_problem():
    # hub inertia, tip mass and tip inertia (boundary conditions derived in tests/reference.py)
    loads = dict(hub_inertia=0.05, tip_mass=0.1, tip_inertia=2e-3)
    exact = reference.frequencies_bvp(L, EI, RHOA, n=5, **loads)
    assert_allclose(omega(128, **loads), exact, rtol=1e-6)


def test_literature_arm_matches_its_boundary_value_problem():
    a = fc.load_arm(MODELS / "gu_petkov_konstantinov.toml", elements=128)
    s = a.segments[0]
    exact = reference.frequencies_bvp(a.length, s.EI, s.rhoA, hub_inertia=0.1, tip_mass=0.25, n=4)
    assert_allclose(fc.modal_analysis(fc.assemble(a), 4).flexible_omega, exact, rtol=1e-6)


def test_very_large_hub_inertia_gives_the_clamped_free_beam():
    # tangent frame: J_h enters only M[0, 0], so the limit J_h -> inf has no cancellation
    exact = reference.frequencies_bvp(L, EI, RHOA, n=4, hub="clamped")
    assert_allclose(omega(128, n=4, hub_inertia=1e8, frame="tangent"), exact, rtol=1e-6)


@pytest.mark.parametrize("n_el", [4, 32])
def test_chord_and_tangent_frames_agree(n_el):
    a = fc.modal_analysis(fc.assemble(arm(elements=n_el, frame="chord")))
    b = fc.modal_analysis(fc.assemble(arm(elements=n_el, frame="tangent")))
    assert_allclose(a.omega[1:11], b.omega[1:11], rtol=1e-9)


def test_modes_are_mass_normalised_and_the_rigid_mode_is_exact():
    fe = fc.assemble(arm(elements=12, tip_mass=0.1, hub_inertia=0.02))
    m = fc.modal_analysis(fe)
    Phi = m.shapes
    assert m.omega[0] == 0.0 and m.n_rigid == 1 and m.complete
    assert np.all(fe.K @ Phi[:, 0] == 0)
    assert_allclose(Phi.T @ fe.M @ Phi, np.eye(fe.n_dof), atol=1e-11)
    assert_allclose(Phi.T @ fe.K @ Phi, np.diag(m.omega**2), rtol=1e-9, atol=1e-6)


def test_sparse_and_dense_solvers_agree():
    fe = fc.assemble(arm(elements=200))
    dense = fc.modal_analysis(fe, 10, method="dense")
    sparse = fc.modal_analysis(fe, 10, method="sparse")
    assert_allclose(sparse.omega, dense.omega, rtol=3e-8)
    # same shapes up to sign
    signs = np.sign(np.sum(sparse.shapes * dense.shapes, axis=0))
    assert_allclose(sparse.shapes * signs, dense.shapes, atol=1e-6 * np.abs(dense.shapes).max())


def test_mode_signs_do_not_depend_on_the_solver_or_on_a_payload():
    # eta_k must be the same coordinate wherever it is computed (a modal-state controller designed on one
    # basis reads another): the torque's participation phi_k^T B is positive for every mode, so the dense
    # and the Lanczos shapes agree without any sign fix, and a 5 % heavier tip keeps each mode's orientation
    fe = fc.assemble(arm(elements=200))
    dense = fc.modal_analysis(fe, 10, method="dense")
    sparse = fc.modal_analysis(fe, 10, method="sparse")
    assert np.all(dense.shapes[:, 1:].T @ fe.B > 0) and np.all(sparse.shapes[:, 1:].T @ fe.B > 0)
    assert_allclose(sparse.shapes, dense.shapes, atol=1e-6 * np.abs(dense.shapes).max())
    heavy = fc.modal_analysis(fc.payload_error(fe, 0.005), 10, method="dense")
    M = fe.M.toarray()
    overlap = np.einsum("ik,ij,jk->k", dense.shapes, M, heavy.shapes)
    assert np.all(overlap[1:] > 0.9)


def test_papers_small_k11_trick_is_only_an_option():
    # seed paper: "the first element of K is given a very small magnitude"; it shifts the rigid
    # mode to a spurious frequency sqrt(k11 / I_O_eff) and leaves the flexible ones untouched
    fe = fc.assemble(arm())
    exact = fc.modal_analysis(fe)
    paper = fc.modal_analysis(fe, paper_k11=1e-6)
    assert paper.n_rigid == 0 and 0 < paper.omega[0] < 1e-2
    assert_allclose(paper.omega[1:], exact.omega[1:], rtol=1e-8)


def test_damping_ratios_from_the_model_file():
    a = fc.load_arm(MODELS / "stepped_arm.toml")
    m = fc.modal_analysis(fc.assemble(a), 4)
    assert_allclose(m.damping_ratio, [0.01, 0.02, 0.02, 0.02])
    r = fc.modal_analysis(fc.assemble(dataclasses.replace(a, damping=fc.Damping(rayleigh=(0.1, 1e-4)))), 3)
    assert_allclose(m.flexible_omega[:3], r.flexible_omega, rtol=1e-9)
    assert_allclose(r.modal_damping, 0.1 + 1e-4 * r.omega**2, rtol=1e-12)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(n_modes=0), r"n_modes = 0: expected an integer from 1 to 8"),
        (dict(n_modes=9), r"n_modes = 9: expected an integer from 1 to 8"),
        (dict(n_modes=True), r"n_modes = True"),
        (dict(method="qr"), r"method = 'qr': expected 'auto', 'dense' or 'sparse'"),
        (dict(paper_k11=-1.0), r"paper_k11 = -1\.0: expected a small positive stiffness"),
        (dict(n_modes=7, method="sparse"), r"a sparse solve needs fewer modes"),
    ],
)
def test_bad_arguments(kwargs, message):
    with pytest.raises(ValueError, match=message):
        fc.modal_analysis(fc.assemble(arm()), **kwargs)
