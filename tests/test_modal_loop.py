"""The structured full-order eigen-solve against the dense one (the oracle: one balanced eigen-solve of the
assembled loop matrix), on the bundled designs, 32-256 elements, undamped and damped, with delay."""

import dataclasses

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.optimize import linear_sum_assignment

import flexctrl as fc
import flexctrl.modal_loop as ml
import flexctrl.stability as stability
from flexctrl.loop import full_order_loop
from flexctrl.stability import closed_loop_verdict, damping_margin, with_modal_damping

#: The LQG of before issue 10 (rigid + 4 modes, no roll-off, Kalman torque noise 1e-2): strong spillover.
OLD_LQG = fc.ControlSpec(name="old", design="lqg", n_modes=4, process_noise=1e-2, sensor_noise=(1e-6,))


def _spec(arm, name):
    return OLD_LQG if name == "old" else dataclasses.replace(arm.controls[name], verify_elements=None)


@pytest.fixture(scope="module")
def arms():
    cache = {}

    def get(elements):
        if elements not in cache:
            arm = fc.load_arm(fc.bundled_model(), elements=elements)
            fe = fc.assemble(arm)
            cache[elements] = (arm, fe, fc.modal_analysis(fe, method="dense"))
        return cache[elements]

    return get


def assert_same_verdict(dense, structured):
    """Same verdict string, poles to 1e-9 after matching, same max |z|, the same modes listed.

    A pole of a defective cluster (a delay line of modal states is a Jordan chain at z = 0) is only known
    to its dense round-off bound (~1e-4 there, the poles differ by ~1e-8): for those, that bound.
    """
    assert structured.method == "structured" and dense.method == "dense"
    assert structured.stability == dense.stability
    assert structured.poles.size == dense.poles.size
    dist = np.abs(dense.poles[:, None] - structured.poles[None, :])
    rows, cols = linear_sum_assignment(dist)
    assert np.all(dist[rows, cols] <= 1e-9 + dense.tolerance[rows]), dist[rows, cols].max()
    assert np.all(dist[rows, cols][dense.tolerance[rows] < 1e-9] <= 1e-9)
    assert_allclose(structured.max_abs_z, dense.max_abs_z, rtol=0, atol=1e-9)
    for a, b in ((dense.unstable_modes, structured.unstable_modes), (dense.marginal_modes, structured.marginal_modes)):
        assert [m["omega_rad_s"] for m in b] == [m["omega_rad_s"] for m in a]
        assert_allclose([m["abs_z"] for m in b], [m["abs_z"] for m in a], rtol=0, atol=1e-9)


@pytest.mark.parametrize("elements, design, delay, zeta", [
    (32, "lqg", 0, 0.0),       # roll-off LQG: unstable by ~1e-5 (spillover a damping of 2e-6 removes)
    (32, "lqr", 0, 0.0),       # modal-state LQR: marginal, 58 untouched truncated modes
    (32, "old", 0, 0.0),       # no roll-off: unstable by 1.4e-3 at the first truncated mode
    (32, "lqg", 2, 0.0),       # two samples of measurement delay
    (32, "lqg", 0, 1e-3),      # damped: stable
    (32, "lqr", 1, 1e-3),
    (64, "lqg", 1, 0.0),
    (64, "lqr", 0, 0.0),
    (128, "lqg", 0, 0.0),
    (128, "old", 0, 0.0),
    (128, "lqr", 2, 0.0),      # modal-state feedback through 2 samples of delay: unstable
    (256, "lqg", 0, 0.0),
    (256, "lqr", 0, 0.0),      # ~500 marginal modes, each listed by both
    (256, "old", 0, 0.0),      # shifts up to 1.4e-3 among poles ~6e-3 apart: the sums need several steps
])
def test_structured_verdict_equals_the_dense_eigen_solve(arms, elements, design, delay, zeta):
    arm, fe, modes = arms(elements)
    K = fc.design_controller(fe, _spec(arm, design), modes).controller
    m = with_modal_damping(modes, zeta)
    dense = closed_loop_verdict(fe, K, modes=m, delay=delay, method="dense")
    structured = closed_loop_verdict(fe, K, modes=m, delay=delay, method="structured")
    assert_same_verdict(dense, structured)


def test_structured_shift_of_an_untouched_undamped_mode_is_exactly_zero(arms):
    # modal-state LQR of rigid + 6 modes reads nothing of the truncated modes, which stay at e^{±jωT}: their
    # |z| - 1 is computed as a difference from the continuous pole (Re s = 0), so it is 0, not round-off
    arm, fe, modes = arms(32)
    K = fc.design_controller(fe, _spec(arm, "lqr"), modes).controller
    spectrum = ml.loop_spectrum(ml.modal_loop(fe, K, modes))
    truncated = np.isin(spectrum.mode, np.arange(7, modes.omega.size))   # rigid + 6 kept
    assert truncated.sum() == 2 * (modes.omega.size - 7)
    assert np.all(spectrum.gap[truncated] == 0.0) and np.all(spectrum.uncoupled[truncated])
    expected = np.angle(np.exp(1j * modes.omega[7:] * K.dt))
    assert_allclose(np.sort(np.angle(spectrum.poles[truncated])), np.sort(np.concatenate([expected, -expected])),
                    rtol=0, atol=1e-12)


def test_structured_spectrum_has_every_eigenvalue_of_the_loop_matrix(arms):
    # the characteristic polynomial's degree: plant (2 per FE mode), controller, delay line
    arm, fe, modes = arms(32)
    K = fc.design_controller(fe, _spec(arm, "lqg"), modes).controller
    loop = ml.modal_loop(fe, K, modes, delay=3)
    spectrum = ml.loop_spectrum(loop)
    assert spectrum.poles.size == loop.n_states == full_order_loop(fe, K, modes=modes, delay=3).A.shape[0]


def test_auto_falls_back_to_the_dense_solve_where_the_structure_does_not_apply(arms, monkeypatch):
    arm, fe, modes = arms(32)
    K = fc.design_controller(fe, OLD_LQG, modes).controller
    monkeypatch.setattr(stability, "AUTO_DENSE_STATES", 0)  # auto tries the structure at any size
    monkeypatch.setattr(ml, "CORE_LIMIT", 10)   # no core fits: the structured path must give up, not guess
    assert ml.loop_spectrum(ml.modal_loop(fe, K, modes)) is None
    auto = closed_loop_verdict(fe, K, modes=modes)
    assert auto.method == "dense" and auto.stability == "unstable"
    with pytest.raises(ValueError, match="method = 'structured': a mode's coupling is not small enough"):
        closed_loop_verdict(fe, K, modes=modes, method="structured")


@pytest.mark.parametrize("design", ["lqg", "old"])
def test_structured_damping_margin_agrees_with_the_dense_bisection(arms, design):
    # both bisect to rtol = 1 %; the thresholds they bracket are the same loop's, so within 2 %
    arm, fe, modes = arms(32)
    K = fc.design_controller(fe, _spec(arm, design), modes).controller
    dense = damping_margin(fe, K, modes=modes, method="dense")
    structured = damping_margin(fe, K, modes=modes, method="structured")
    assert 0 < dense < 1e-2
    assert_allclose(structured, dense, rtol=0.02)
    # and the structured ζ* is a threshold of the dense verdict too: stable at it, unstable 5 % below
    assert closed_loop_verdict(fe, K, modes=with_modal_damping(modes, structured), method="dense").stable
    assert closed_loop_verdict(fe, K, modes=with_modal_damping(modes, 0.95 * structured),
                               method="dense").stability == "unstable"


@pytest.mark.parametrize("damping, design", [
    (fc.Damping(modal_ratio=(0.01, 2.0)), "lqg"),   # 63 overdamped modes: two real roots each, both solved
    (fc.Damping(modal_ratio=(0.01, 2.0)), "lqr"),
])
def test_overdamped_modes_solve_both_real_roots(damping, design):
    arm = dataclasses.replace(fc.load_arm(fc.bundled_model(), elements=32), damping=damping)
    fe = fc.assemble(arm)
    modes = fc.modal_analysis(fe, method="dense")
    assert np.sum(modes.modal_damping > 2 * modes.omega) == 63
    K = fc.design_controller(fe, _spec(arm, design), modes).controller
    assert_same_verdict(closed_loop_verdict(fe, K, modes=modes, method="dense"),
                        closed_loop_verdict(fe, K, modes=modes, method="structured"))


def test_coincident_fast_poles_fall_back_to_the_dense_solve(monkeypatch):
    # stiffness-proportional damping 1e-3 s: the fastest overdamped modes' fast poles e^{sT} underflow to
    # exactly 0, shared by many modes; the structured solve must not return NaN or guess: auto is the dense one
    arm = dataclasses.replace(fc.load_arm(fc.bundled_model(), elements=32), damping=fc.Damping(rayleigh=(0.0, 1e-3)))
    fe = fc.assemble(arm)
    modes = fc.modal_analysis(fe, method="dense")
    K = fc.design_controller(fe, _spec(arm, "lqr"), modes).controller
    monkeypatch.setattr(stability, "AUTO_DENSE_STATES", 0)
    assert ml.loop_spectrum(ml.modal_loop(fe, K, modes)) is None
    auto = closed_loop_verdict(fe, K, modes=modes)
    dense = closed_loop_verdict(fe, K, modes=modes, method="dense")
    assert auto.method == "dense" and auto.stability == dense.stability == "stable"
    assert np.isfinite(auto.max_abs_z)


@pytest.mark.parametrize("elements, method", [(32, "dense"), (128, "structured")])
def test_auto_takes_the_dense_solve_for_small_loops_only(arms, elements, method):
    # AUTO_DENSE_STATES = 160: 130 loop states at 32 elements, 514 at 128 (the measured crossover)
    arm, fe, modes = arms(elements)
    K = fc.design_controller(fe, _spec(arm, "lqr"), modes).controller
    assert closed_loop_verdict(fe, K, modes=modes).method == method
