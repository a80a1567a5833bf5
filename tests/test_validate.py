"""Clear errors at the Python API boundary: wrong types named, NaN/inf refused by name, lengths named."""

import math

import numpy as np
import pytest

import flexctrl as fc
from flexctrl._validate import expect_type, finite_array


@pytest.fixture(scope="module")
def fe():
    return fc.assemble(fc.load_arm(fc.bundled_model()))


@pytest.fixture(scope="module")
def lqr_design(fe):
    return fc.design_controller(fe, fc.ControlSpec(design="lqr"))


def test_expect_type_message():
    with pytest.raises(TypeError, match=r"^f\(x\): expected an Arm or a str, got float$"):
        expect_type("f(x)", 1.0, (fc.Arm, str))


@pytest.mark.parametrize("call, message", [
    (lambda fe, d: fc.assemble("arm"), r"^assemble\(arm\): expected an Arm, got str$"),
    (lambda fe, d: fc.modal_analysis(fe.arm), r"^modal_analysis\(fe\): expected an FEModel, got Arm$"),
    (lambda fe, d: fc.plant("arm.toml", 4), r"^plant\(model\): expected an Arm or an FEModel, got str$"),
    (lambda fe, d: fc.simulate(fe.arm, lambda t: 0.0, 1.0, 1e-3), r"^simulate\(fe\): expected an FEModel, got Arm$"),
    (lambda fe, d: fc.simulate(fe, "bangbang", 1.0, 1e-3), r"^torque: expected a TorqueProfile, a callable tau\(t\) "
                                                           r"or an array of samples, got str$"),
    (lambda fe, d: fc.simulate(fe, lambda t: None, 1.0, 1e-3), r"^torque\(0\) returned None: expected a number \[N m\]$"),
    (lambda fe, d: fc.design_controller(fe, "lqr"), r"^design_controller\(spec\): expected a ControlSpec, got str$"),
    (lambda fe, d: fc.lqr_weights(None, 4), r"^lqr_weights\(fe\): expected an FEModel, got NoneType$"),
    (lambda fe, d: fc.full_order_poles(fe, d.regulator), r"^full_order_poles\(controller\): expected a StateSpace, "
                                                         r"got Regulator$"),
    (lambda fe, d: fc.simulate_closed_loop(fe, "lqr", 1.0, 1e-4),
     r"^simulate_closed_loop\(controller\): expected a StateSpace or a SampledController, got str$"),
    (lambda fe, d: fc.compare_move(fe, {"design": "lqr"}), r"^compare_move\(spec\): expected a ControlSpec, got dict$"),
    (lambda fe, d: fc.plan_move(fe.arm, 0.5, final_time=2.5), r"^plan_move\(fe\): expected an FEModel, got Arm$"),
    (lambda fe, d: fc.replay_runs(fe, None, 0.5), r"^replay_runs\(plan\): expected a Plan, got NoneType$"),
])
def test_public_functions_name_a_wrong_type(fe, lqr_design, call, message):
    with pytest.raises((TypeError, ValueError), match=message):
        call(fe, lqr_design)


@pytest.mark.parametrize("value, message", [
    ([1.0, np.nan], r"^x contains nan at index 1: expected finite numbers$"),
    ([[0.0, 1.0], [np.inf, 2.0]], r"^x contains inf at index \(1, 0\): expected finite numbers$"),
    ("abc", r"^x = 'abc': expected numbers$"),
    (float("-inf"), r"^x contains -inf: expected finite numbers$"),
])
def test_finite_array_names_the_argument_and_the_entry(value, message):
    with pytest.raises(ValueError, match=message):
        finite_array("x", value)


@pytest.mark.parametrize("kwargs, message", [
    ({"target": math.nan}, r"^target contains nan: expected finite numbers$"),
    ({"feedforward": np.full(1000, np.nan)}, r"^feedforward contains nan at index 0"),
    ({"reference": "x"}, r"^reference = 'x': expected numbers$"),
    ({"sensor_noise": [np.inf]}, r"^sensor_noise contains inf at index 0"),
    ({"sensor_noise": [1e-3] * 3}, r"^sensor_noise has 3 values for 18 measured controller inputs \(rigid_angle, "),
])
def test_closed_loop_refuses_nan_and_mismatched_lengths_by_name(fe, lqr_design, kwargs, message):
    with pytest.raises(ValueError, match=message):
        fc.simulate_closed_loop(fe, lqr_design.controller, 1.0, 1e-4, **kwargs)


def test_reference_shape_names_both_sizes(fe, lqr_design):
    with pytest.raises(ValueError, match=r"^reference has shape \(2, 5\): expected \(18, 1000\), one row per measured "
                                         r"input and one column per sample$"):
        fc.simulate_closed_loop(fe, lqr_design.controller, 1.0, 1e-4, reference=np.zeros((2, 5)))


def test_noise_std_against_sensors_names_both_lengths(fe):
    spec = fc.ControlSpec(design="lqg", sensors=("encoder",), noise_std=(1e-4, 1e-4, 1e-4), t_end=2.0)
    with pytest.raises(ValueError, match=r"^\[control\.default\] noise_std has 3 values for 1 sensors \(hub_angle\): "
                                         r"expected one, or one per sensor$"):
        fc.compare_move(fe, spec)


def test_initial_conditions_with_nan_are_refused(fe):
    q0 = np.zeros(fe.n_dof)
    q0[3] = np.nan
    with pytest.raises(ValueError, match=r"^q0 has shape \(9,\): expected 9 finite values"):
        fc.simulate(fe, lambda t: 0.0, 1.0, 1e-3, q0=q0)


@pytest.mark.parametrize("value", [True, 1.0, 1.5, "2", None, np.float64(3.0)])
def test_whole_number_refuses_what_is_not_a_whole_number(value):
    from flexctrl._validate import whole_number

    with pytest.raises(fc.RequestError, match=r"^delay = .*: expected a whole number >= 0$"):
        whole_number("delay", value)


@pytest.mark.parametrize("value, minimum, maximum", [(-1, 0, None), (0, 1, None), (9, 1, 8)])
def test_whole_number_range(value, minimum, maximum):
    from flexctrl._validate import whole_number

    with pytest.raises(fc.RequestError, match=rf"^order = {value}: expected a whole number >= {minimum}"):
        whole_number("order", value, minimum, maximum)
    assert whole_number("order", np.int32(minimum), minimum, maximum) == minimum
    assert type(whole_number("order", np.int64(minimum), minimum)) is int


@pytest.mark.parametrize("value", [True, "1", None, float("nan"), float("inf"), -1.0, 0.0, np.float32("nan")])
def test_positive_number_refuses(value):
    from flexctrl._validate import positive_number

    with pytest.raises(fc.RequestError, match=r"^dt = .*: expected a time > 0 \[s\]$"):
        positive_number("dt", value, "a time > 0 [s]")


def test_positive_number_accepts_numpy_and_zero_when_asked():
    from flexctrl._validate import positive_number

    assert positive_number("dt", np.float32(0.5)) == 0.5 and positive_number("x", 0, allow_zero=True) == 0.0


def test_huge_integers_are_refused_in_one_short_line():
    from flexctrl._validate import positive_number, whole_number

    with pytest.raises(fc.RequestError, match=r"^dt = an integer of 401 digits: expected a time > 0 \[s\]$"):
        positive_number("dt", 10**400, "a time > 0 [s]")
    with pytest.raises(fc.RequestError) as info:
        whole_number("n", 10**400, 1, 100)
    assert len(str(info.value)) < 120


def test_a_controller_with_nan_is_refused_by_name(fe, lqr_design):
    # issue 24: numpy's or Python's message before; now the controller's matrix is named
    import control

    K = lqr_design.controller  # state feedback: no states, the law is its D
    D = np.array(K.D, dtype=float)
    D[0, 0] = np.nan
    bad = control.ss(K.A, K.B, K.C, D, K.dt, inputs=K.input_labels, outputs=K.output_labels)
    with pytest.raises(fc.RequestError, match=r"^controller \[\[A, B\], \[C, D\]\] contains nan at index \(0, 0\)"):
        fc.simulate_closed_loop(fe, bad, 0.1, 1e-4)
    with pytest.raises(fc.RequestError, match=r"^controller D contains nan at index \(0, 0\)"):
        fc.closed_loop_verdict(fe, bad)


@pytest.mark.parametrize("zeta_max", [0.0, 1.5, float("nan"), "0.5"])
def test_damping_margin_upper_bound_is_named(fe, lqr_design, zeta_max):
    with pytest.raises(fc.RequestError, match=r"^zeta_max = .*: expected a damping ratio > 0 and <= 1$"):
        fc.damping_margin(fe, lqr_design.controller, zeta_max=zeta_max)


def test_a_sensor_given_twice_is_named():
    # issue 24: python-control's "Incompatible dimensions of B matrix" before
    with pytest.raises(fc.RequestError, match=r"^sensors: 'hub_angle' given twice: expected each sensor once$"):
        fc.sensor_names(["hub_angle", "hub_angle"])
