"""The python-control plant: zeros and poles against beam theory, static correction, interfaces."""

import dataclasses

import control
import numpy as np
import pytest
from numpy.testing import assert_allclose

import flexctrl as fc
import reference
from flexctrl.analysis import fe_frequency_response, frequency_grid, reduction_report

L, EI, RHOA = 1.5, 20.0, 0.8


def paper_fe(**changes):
    return fc.assemble(dataclasses.replace(fc.load_arm(fc.bundled_model()), **changes))


def sorted_zeros(sys):
    z = sys.zeros()
    return z[np.lexsort((z.imag, z.real, np.round(np.abs(z), 8)))]


@pytest.mark.parametrize("tip_mass", [0.0, 0.1])
def test_hub_zeros_are_the_clamped_free_frequencies_and_ignore_hub_inertia(tip_mass):
    # collocated output: a zero of torque -> hub angle is a motion with the hub held still, i.e. a
    # natural frequency of the clamped-free beam with the same tip load (tests/reference.py BVP)
    exact = reference.frequencies_bvp(L, EI, RHOA, tip_mass=tip_mass, n=3, hub="clamped")
    for hub_inertia in (0.0, 0.1):
        fe = paper_fe(elements=64, tip_mass=tip_mass, hub_inertia=hub_inertia)
        z = fc.transmission_zeros(fe, "hub_angle")
        assert_allclose(z.real, 0.0, atol=1e-6 * np.abs(z).max())
        assert_allclose(np.abs(z[::2][:3]), exact, rtol=1e-6)


def test_hub_output_zeros_interlace_with_the_poles():
    P = fc.plant(paper_fe(elements=32), 6, ["hub_angle"])
    w_p = np.unique(np.round(np.abs(P.poles().imag), 8))[1:]  # drop the rigid pair
    w_z = np.unique(np.round(np.abs(P.zeros().imag), 8))
    assert_allclose(P.zeros().real, 0.0, atol=1e-8)
    assert w_z.size == w_p.size
    assert np.all(w_z < w_p) and np.all(w_p[:-1] < w_z[1:])  # z1 < p1 < z2 < p2 < ...


def test_tip_zeros_are_real_pairs_from_the_beam_bvp():
    # non-minimum phase: torque -> tip position has zeros s = +-z, tan a = -tanh a (bare tip)
    exact = reference.tip_position_zeros(L, EI, RHOA, n=3)
    fe = paper_fe(elements=64)
    z = fc.transmission_zeros(fe, "tip_position")[:6]  # the mesh adds complex quartets far above
    assert_allclose(z.imag, 0.0, atol=1e-9 * np.abs(z).max())
    assert_allclose(np.sort(z.real[z.real > 0]), exact, rtol=1e-5)
    assert_allclose(np.sort(-z.real[z.real < 0]), exact, rtol=1e-5)
    # the full modal plant, through python-control's own zero finder
    P = fc.plant(paper_fe(elements=24), 47, ["tip_position"])
    z = P.zeros()
    assert z.real.max() > 0
    assert_allclose(np.sort(z.real[(z.real > 0) & (np.abs(z.imag) < 1e-6)])[:2], exact[:2], rtol=2e-4)


def test_plant_poles_are_the_modal_frequencies():
    fe = paper_fe(elements=16)
    m = fc.modal_analysis(fe, 5)
    P = fc.plant(fe, 5, ["hub_angle", "tip_position"], modes=m)
    w = np.sort(np.abs(P.poles()))
    assert_allclose(w[:2], 0.0, atol=1e-12)
    assert_allclose(w[2::2], m.flexible_omega, rtol=1e-12)
    assert P.ninputs == 1 and P.input_labels == ["torque"]
    assert P.output_labels == ["hub_angle", "tip_position"]
    assert P.state_labels[:2] == ["rigid_angle", "eta_1"] and P.state_labels[6] == "rigid_rate"


def test_rigid_mode_is_the_double_integrator_of_the_hub_inertia():
    fe = paper_fe(hub_inertia=0.1)
    P = fc.plant(fe, 2, ["chord_angle"])
    i, j = P.state_labels.index("rigid_rate"), P.state_labels.index("rigid_angle")
    assert_allclose(P.B[i, 0], 1 / (0.9 + 0.1), rtol=1e-14)  # phi'' = tau / I_O
    assert P.A[j, i] == 1.0 and P.A[i, j] == 0.0


def test_reduced_response_converges_to_the_full_model():
    fe = paper_fe(elements=32)
    report = reduction_report(fe, [2, 4, 8], outputs=["tip_position", "hub_angle"])
    for output in ("tip_position", "hub_angle"):
        errors = [report["orders"][n][output]["h2_relative_error"] for n in (2, 4, 8)]
        assert errors[0] > errors[1] > errors[2]
    assert report["orders"][8]["tip_position"]["h2_relative_error"] < 1e-3


def test_full_modal_plant_equals_the_fe_frequency_response():
    # independent: sparse solves of (K - w^2 M) on the FE matrices, no modes
    fe = paper_fe(elements=8)
    w = np.array([3.0, 50.0, 170.0, 900.0])
    P = fc.plant(fe, fe.n_dof - 1, ["tip_position", "root_moment"])
    H = control.frequency_response(P, w).complex
    for i, name in enumerate(["tip_position", "root_moment"]):
        assert_allclose(H[i, 0], fe_frequency_response(fe, name, w), rtol=1e-9)


@pytest.mark.parametrize("elements", [4, 16, 64])
def test_static_correction_makes_dc_gains_exact(elements):
    # quasi-static: uniform acceleration alpha = tau / I_O loads the beam by -rhoA alpha x, a tip
    # force -m alpha L and a tip moment -J_t alpha; cantilever formulas (Roark, Table 8.1):
    # tip deflection 11 q0 L^4 / 120 EI (q0 = rhoA alpha L) + P L^3 / 3 EI + M L^2 / 2 EI.
    # Hermite nodal values are exact for these loads, so the FE static value is the closed form.
    m, Jt, Jh = 0.1, 1e-3, 0.1
    fe = paper_fe(elements=elements, tip_mass=m, tip_inertia=Jt, hub_inertia=Jh)
    I_O = fe.hub_axis_inertia
    tip_dc = -(11 * RHOA * L**5 / 120 + m * L**4 / 3 + Jt * L**2 / 2) / (EI * I_O)
    corrected = fc.plant(fe, 2, ["tip_deflection", "root_moment"], static_correction=True)
    plain = fc.plant(fe, 2, ["tip_deflection", "root_moment"])
    dc, dc_plain = corrected(1e-6j).real.ravel(), plain(1e-6j).real.ravel()
    assert_allclose(dc[0], tip_dc, rtol=1e-9)
    assert abs(dc_plain[0] / tip_dc - 1) > 1e-4  # without the correction two modes miss it
    # the root moment carries what accelerates the beam and payload: -(1 - J_h / I_O) per N m
    # (the element curvature at the root converges like h^3 to it)
    assert_allclose(dc[1], fe.outputs["root_moment"] @ fc.static_flexibility(fe), rtol=1e-9)
    assert abs(dc[1] + (1 - Jh / I_O)) < 5 * (1.5 / elements) ** 3


def test_root_moment_static_gain_converges_at_rate_h3():
    Jh = 0.1
    errors = []
    for n in (8, 16, 32):
        fe = paper_fe(elements=n, hub_inertia=Jh)
        errors.append(fe.outputs["root_moment"] @ fc.static_flexibility(fe) + (1 - Jh / fe.hub_axis_inertia))
    assert_allclose(np.log2(np.array(errors[:-1]) / np.array(errors[1:])), 3.0, atol=0.1)


def test_chord_and_tangent_frames_give_identical_plants():
    w = frequency_grid(1.0, 2000.0, n_base=50, n_resonance=0)
    H = [control.frequency_response(fc.plant(paper_fe(elements=16, frame=f), 6, list(fc.OUTPUTS)), w).complex
         for f in ("chord", "tangent")]
    assert_allclose(H[0], H[1], rtol=1e-8, atol=1e-12)


def test_discrete_plant_is_the_exact_zoh_of_the_continuous_one():
    fe = paper_fe(elements=8, damping=fc.Damping(modal_ratio=(0.02,)))
    P = fc.plant(fe, 3, ["hub_angle", "tip_position"])
    Pd = fc.plant(fe, 3, ["hub_angle", "tip_position"], dt=1e-3)
    ref = control.c2d(P, 1e-3, method="zoh")  # python-control's expm-based ZOH, fine on 8 states
    assert Pd.dt == 1e-3
    assert_allclose(Pd.A, ref.A, rtol=1e-10, atol=1e-12)
    assert_allclose(Pd.B, ref.B, rtol=1e-10, atol=1e-15)
    assert_allclose(np.sort_complex(Pd.poles()), np.sort_complex(np.exp(P.poles() * 1e-3)), atol=1e-12)


def test_balanced_truncation_keeps_the_rigid_mode_and_obeys_the_error_bound():
    # Enns / Glover: ||G - G_r||_inf <= 2 sum of the discarded Hankel singular values (flexible part)
    fe = paper_fe(elements=12, damping=fc.Damping(modal_ratio=(0.02,)))
    full = fc.plant(fe, fe.n_dof - 1, ["tip_position"])
    red = fc.plant(fe, 3, ["tip_position"], reduction="balanced")
    assert red.nstates == 8
    assert_allclose(np.sort(np.abs(red.poles()))[:2], 0.0, atol=1e-12)
    from flexctrl.plant import _balanced, _modal_matrices

    n = fe.n_dof
    A, B, C, D = _modal_matrices(fe, fc.modal_analysis(fe), ["tip_position"], False)
    flex = [i for i in range(2 * n) if i not in (0, n)]
    *_, hsv = _balanced(A[np.ix_(flex, flex)], B[flex], C[:, flex], D, 6)
    bound = 2 * hsv[6:].sum()
    w = frequency_grid(0.5, 1e4, resonances=fc.modal_analysis(fe).flexible_omega, damping=0.02)
    diff = np.abs(control.frequency_response(full - red, w).complex).ravel()
    assert diff.max() <= bound * (1 + 1e-6)


def test_balanced_truncation_needs_damping():
    with pytest.raises(ValueError, match=r"reduction = 'balanced': the flexible modes are undamped"):
        fc.plant(paper_fe(), 2, reduction="balanced")


def test_tip_acceleration_is_the_second_derivative_of_tip_position():
    fe = paper_fe(elements=8)
    w = np.array([5.0, 60.0, 300.0])
    P = fc.plant(fe, 5, ["tip_position", "tip_position_rate", "tip_acceleration"])
    H = control.frequency_response(P, w).complex[:, 0]
    assert_allclose(H[1], 1j * w * H[0], rtol=1e-12)
    assert_allclose(H[2], -(w**2) * H[0], rtol=1e-9)


def test_full_fe_state_space_has_the_modal_poles():
    fe = paper_fe(elements=4)
    F = fc.full_plant(fe)
    w = np.sort(np.abs(F.poles()))
    assert_allclose(w[2::2], fc.modal_analysis(fe).flexible_omega, rtol=1e-8)
    assert F.state_labels[:2] == ["phi", "theta_0"] and F.nstates == 18


def test_works_with_python_control_by_signal_name():
    fe = paper_fe(elements=8, damping=fc.Damping(modal_ratio=(0.02,)))
    P = fc.plant(fe, 4, ["hub_angle", "hub_angle_rate", "tip_position"])
    # PD on the hub encoder plus a torque reference, connected by signal names alone
    K = control.ss(np.zeros((0, 0)), np.zeros((0, 3)), np.zeros((1, 0)), [[-2.0, -0.5, 1.0]],
                   inputs=["hub_angle", "hub_angle_rate", "torque_ref"], outputs=["torque"], name="pd")
    loop = control.interconnect([P, K], inputs=["torque_ref"], outputs=["tip_position"], name="loop")
    assert np.all(loop.poles().real < 0)
    gain = control.ss(np.zeros((0, 0)), np.zeros((0, 2)), np.zeros((1, 0)), [[2.0, 0.5]])
    cl = control.feedback(P[["hub_angle", "hub_angle_rate"], "torque"], gain)
    assert_allclose(np.sort_complex(cl.poles()), np.sort_complex(loop.poles()), rtol=1e-8)
    t = np.linspace(0, 1, 201)
    r = control.forced_response(P, t, 0.1 * (t < 0.5))
    assert r.outputs.shape == (3, t.size) and "tip_position" in r.output_labels
    cplt = control.bode_plot(P[["tip_position"], "torque"], omega=np.geomspace(1, 1e3, 50))
    assert cplt.lines.size > 0
    import matplotlib.pyplot as plt

    plt.close("all")


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(outputs=["tip_speed"]), r"output 'tip_speed': expected one of hub_angle"),
        (dict(n_modes=0), r"n_modes = 0: expected an integer from 1 to 8"),
        (dict(n_modes=9), r"n_modes = 9: expected an integer from 1 to 8"),
        (dict(dt=0.0), r"dt = 0\.0: expected a sample time > 0"),
        (dict(dt=-1e-3), r"dt = -0\.001"),
        (dict(reduction="pod"), r"reduction = 'pod': expected 'modal' or 'balanced'"),
        (dict(outputs=[]), r"outputs = \[\]: expected at least one output name"),
    ],
)
def test_bad_input(kwargs, message):
    with pytest.raises(ValueError, match=message):
        fc.plant(paper_fe(), **kwargs)


def test_negative_damping_is_refused():
    with pytest.raises(fc.ModelFileError, match=r"\[damping\] modal_ratio = -0\.01: expected a finite number >= 0"):
        fc.plant(dataclasses.replace(fc.load_arm(fc.bundled_model()), damping=fc.Damping(modal_ratio=(-0.01,))))


@pytest.mark.parametrize("output, static_correction", [("hub_angle", False), ("tip_position", True)])
def test_pole_zero_pairs_without_control_match_python_control(output, static_correction):
    """plant_matrices + our QZ zeros (no python-control import) against python-control's own poles and zeros."""
    from flexctrl.analysis import pole_zero_pairs

    fe = fc.assemble(fc.load_arm(fc.bundled_model(), elements=8))
    sys = fc.plant(fe, 5, [output], static_correction=static_correction)
    ours = pole_zero_pairs(fc.plant_matrices(fe, 5, [output], static_correction=static_correction))
    for kind, values in (("poles", sys.poles()), ("zeros", sys.zeros())):
        values = np.asarray(values)
        values = values[np.lexsort((values.imag, values.real, np.abs(values)))]
        scale = max(1.0, np.abs(values).max())
        assert_allclose(np.array(ours[kind]), np.c_[values.real, values.imag], atol=1e-9 * scale)
