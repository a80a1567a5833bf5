"""FE assembly of the coupled arm: the paper's printed numbers, frames, outputs."""

import dataclasses

import numpy as np
import pytest
import scipy.sparse.linalg as spla
from numpy.testing import assert_allclose

import flexctrl as fc
from conftest import MODELS


def paper_fe(**changes):
    arm = fc.load_arm(fc.bundled_model())
    return fc.assemble(dataclasses.replace(arm, **changes))


def test_coupling_mass_vector_is_the_papers():
    # seed paper, "global coupling mass matrix M_c" for the 4-element example, order
    # theta_0, v_1, theta_1, v_2, theta_2, v_3, theta_3, theta_4.  Printed to 4 decimals; the
    # last entry is printed truncated (-0.0126 for -0.012656...), the others rounded.
    printed = np.array([0.0014, 0.1125, 0.0028, 0.2250, 0.0028, 0.3375, 0.0028, -0.0126])
    fe = paper_fe()
    assert fe.dof_names == ("phi", "theta_0", "v_1", "theta_1", "v_2", "theta_2", "v_3", "theta_3", "theta_4")
    Mc = fe.M.toarray()[0, 1:]
    assert_allclose(np.round(Mc[:-1], 4), printed[:-1], rtol=0, atol=1e-12)
    assert_allclose(np.trunc(Mc[-1] * 1e4) / 1e4, printed[-1], rtol=0, atol=1e-12)


def test_rigid_inertia_and_zero_stiffness_border():
    fe = paper_fe()
    assert_allclose(fe.hub_axis_inertia, 0.8 * 1.5**3 / 3, rtol=1e-14)  # I_O = rhoA L^3 / 3
    K = fe.K.toarray()
    assert np.all(K[0] == 0) and np.all(K[:, 0] == 0)  # exact: rigid rotation has no curvature
    assert np.all(np.linalg.eigvalsh(K[1:, 1:]) > 0)  # pin-pin elastic block is positive definite


@pytest.mark.parametrize("frame, expected", [("chord", [1, 1]), ("tangent", [1, 0])])
def test_torque_works_on_the_shaft_angle(frame, expected):
    # the shaft angle is phi + theta_0 in the chord frame and phi in the tangent frame
    fe = paper_fe(frame=frame)
    assert_allclose(fe.B[:2], expected)
    assert_allclose(fe.B, fe.outputs["hub_angle"])
    assert np.all(fe.B[2:] == 0)


def test_frames_span_the_same_space():
    # same nodal w for matched coordinates: W = T_chord q_c = T_tangent q_t
    fc_, ft = paper_fe(frame="chord"), paper_fe(frame="tangent")
    q_c = np.random.default_rng(1).normal(size=fc_.n_dof)
    W = fc_.T @ q_c
    q_t, *_ = np.linalg.lstsq(ft.T.toarray(), W, rcond=None)
    assert_allclose(ft.T @ q_t, W, atol=1e-13)
    for name in fc.OUTPUTS:
        assert_allclose(ft.outputs[name] @ q_t, fc_.outputs[name] @ q_c, rtol=1e-12, atol=1e-12)
    # kinetic and strain energy are frame invariant
    assert_allclose(q_t @ ft.M @ q_t, q_c @ fc_.M @ q_c, rtol=1e-12)
    assert_allclose(q_t @ ft.K @ q_t, q_c @ fc_.K @ q_c, rtol=1e-11)


def test_outputs_of_a_rigid_rotation():
    fe = paper_fe(elements=8)
    q = np.zeros(fe.n_dof)
    q[0] = 0.2
    y = {k: v @ q for k, v in fe.outputs.items()}
    assert_allclose([y["hub_angle"], y["chord_angle"], y["tip_position"]], [0.2, 0.2, 0.3], rtol=1e-14)
    assert_allclose([y["tip_deflection"], y["root_moment"]], 0.0, atol=1e-12)


@pytest.mark.parametrize("elements", [1, 3, 10])
def test_root_moment_of_a_clamped_cantilever_with_tip_load(elements):
    # statics: a cantilever with tip force P has root moment P L (Hermite cubics are exact for
    # nodal point loads).  Tangent frame, phi = 0: the elastic block is the clamped beam.
    fe = paper_fe(frame="tangent", elements=elements)
    P = 0.7
    f = np.zeros(fe.n_dof - 1)
    f[fe.dof_names.index(f"v_{elements}") - 1] = P
    v = spla.spsolve(fe.K.tocsc()[1:, 1:], f)
    q = np.concatenate([[0.0], v])
    assert_allclose(fe.outputs["root_moment"] @ q, P * 1.5, rtol=1e-10)
    assert_allclose(fe.outputs["tip_position"] @ q, P * 1.5**3 / (3 * 20.0), rtol=1e-10)  # P L^3 / 3EI


def test_stepped_arm_with_equal_segments_is_the_uniform_arm(write_model):
    text = (MODELS / "bazezew_pinpin.toml").read_text()
    segments = "\n".join(
        "[[segment]]\nlength = 0.5\nsecond_moment = 1.0e-10\narea = 1.0e-4\n" for _ in range(3)
    )
    stepped = write_model(text.replace("second_moment = 1.0e-10 # m^4\n", "").replace("area = 1.0e-4           # m^2\n", "")
                          .replace("[mesh]", segments + "\n[mesh]").replace("elements = 4", "elements = 6"))
    a, b = fc.assemble(fc.load_arm(stepped)), paper_fe(elements=6)
    assert_allclose(a.M.toarray(), b.M.toarray(), rtol=1e-14, atol=1e-16)
    assert_allclose(a.K.toarray(), b.K.toarray(), rtol=1e-14, atol=1e-9)


def test_literature_arm_clamped_frequencies_are_the_books():
    # Gu, Petkov, Konstantinov, Robust Control Design with MATLAB, 2nd ed. (2013), Sec. 17.1:
    # clamped link with the average payload: 12.1, 99.2, 302.5 rad/s (printed to 0.1 rad/s).
    # A hub inertia of 1e7 kg m^2 clamps the hub to ~1e-9 relative.
    arm = fc.load_arm(MODELS / "gu_petkov_konstantinov.toml", elements=48)
    omega = fc.modal_analysis(fc.assemble(dataclasses.replace(arm, hub_inertia=1e7)), 3).flexible_omega
    assert_allclose(np.round(omega, 1), [12.1, 99.2, 302.5], rtol=0, atol=1e-9)


def test_large_meshes_stay_sparse():
    # above 1000 elements round-off dominates the first frequencies (README, Numerics): assemble warns
    with pytest.warns(RuntimeWarning, match=r"elements = 10000: above 1000 elements round-off"):
        fe = paper_fe(elements=10_000)
    assert fe.n_dof == 20_001
    assert fe.M.nnz < 12 * fe.n_dof and fe.K.nnz < 8 * fe.n_dof


def test_deflection_curve_of_the_rigid_mode_is_a_line():
    fe = paper_fe(elements=5)
    q = np.zeros(fe.n_dof)
    q[0] = 1.0
    x, w = fc.deflection_curve(fe, q)
    assert_allclose(w, x, atol=1e-14)
    assert x[0] == 0 and x[-1] == 1.5


def test_unknown_output_name():
    with pytest.raises(ValueError, match=r"output 'tip_angle': expected one of hub_angle"):
        paper_fe().output_matrix(["tip_angle"])
