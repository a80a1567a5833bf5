"""Three-way full-order verdicts and the damping margin ζ*, on the converged (32-element) undamped arm."""

import dataclasses
import re
import json

import control
import numpy as np
import pytest
from numpy.testing import assert_allclose

import flexctrl as fc
from flexctrl.cli import main
from flexctrl.workflows import compare_move
from flexctrl.stability import closed_loop_verdict, damping_margin, with_modal_damping

N_KEPT = 4


@pytest.fixture(scope="module")
def arm32():
    arm = fc.load_arm(fc.bundled_model(), elements=32)
    fe = fc.assemble(arm)
    return arm, fe, fc.modal_analysis(fe, method="dense")


@pytest.fixture(scope="module")
def lqr32(arm32):
    arm, fe, modes = arm32
    return fc.design_controller(fe, dataclasses.replace(arm.controls["lqr"], n_modes=N_KEPT), modes)


@pytest.fixture(scope="module")
def old_lqg32(arm32):
    """The LQG the bundled spec gave before issue 10: rigid + 4 modes, Kalman torque noise 1e-2, no roll-off."""
    arm, fe, modes = arm32
    spec = fc.ControlSpec(name="old", design="lqg", n_modes=N_KEPT, process_noise=1e-2, sensor_noise=(1e-6,))
    return fc.design_controller(fe, spec, modes)


@pytest.fixture(scope="module")
def old_lqg32_margin(arm32, old_lqg32):
    _, fe, modes = arm32
    return damping_margin(fe, old_lqg32.controller, modes=modes)


def test_modal_state_lqr_is_marginal_and_only_the_untouched_truncated_modes_sit_on_the_circle(arm32, lqr32):
    # state feedback of rigid + 4 modes reads nothing of modes 5..64, and the undamped FE modes under an
    # exact ZOH have eigenvalues exp(±j ω T) exactly (|z| = 1): theory says they stay put
    _, fe, modes = arm32
    v = closed_loop_verdict(fe, lqr32.controller, modes=modes, method="structured")
    assert v.method == "structured"  # tests/test_modal_loop.py holds it to the dense oracle too
    assert v.stability == "marginal" and not v.stable and v.unstable_modes == ()
    truncated = modes.flexible_omega[N_KEPT:]
    marginal = np.array([m["omega_rad_s"] for m in v.marginal_modes])
    assert_allclose(np.sort(marginal), truncated, rtol=1e-12)  # every one, and nothing else
    T = lqr32.controller.dt
    for w in truncated:
        nearest = np.abs(v.poles - np.exp(1j * w * T)).min()
        assert nearest < 1e-9
    assert v.max_abs_z - 1 < 1e-12
    # the kept modes and the rigid mode are inside by far more than round-off
    inside = np.abs(v.poles) < 1 - 1e-6
    assert inside.sum() == v.poles.size - 2 * truncated.size


def test_old_bundled_lqg_is_unstable_at_the_first_truncated_mode_and_damping_above_zeta_star_fixes_it(
        arm32, old_lqg32, old_lqg32_margin):
    _, fe, modes = arm32
    v = closed_loop_verdict(fe, old_lqg32.controller, modes=modes, method="structured")
    assert v.stability == "unstable" and not v.stable and v.method == "structured"
    assert_allclose(v.max_abs_z, 1.00144, atol=5e-6)  # issue 10's measurement (dense), at 604.5 rad/s
    assert_allclose(v.unstable_modes[0]["omega_rad_s"], 604.5, rtol=1e-4)
    # observation spillover: the first mode the design plant does not have is the worst
    assert_allclose(v.unstable_modes[0]["omega_rad_s"], modes.flexible_omega[N_KEPT], rtol=1e-12)
    # the worst pole's |z| from the structured solve against the dense eigen-solve of the assembled loop (an
    # independent route; both are within their round-off bounds, ~1e-13, of the exact loop)
    assert_allclose(v.unstable_modes[0]["abs_z"], np.abs(fc.full_order_poles(fe, old_lqg32.controller,
                                                                             modes=modes)).max(), rtol=1e-10)
    assert v.max_abs_z > 1
    for zeta in (old_lqg32_margin, 2 * old_lqg32_margin, 1e-2):
        damped = with_modal_damping(modes, zeta)
        assert closed_loop_verdict(fe, old_lqg32.controller, modes=damped).stability == "stable"


def test_zeta_star_bisection_agrees_with_a_direct_check_and_with_first_order_theory(arm32, old_lqg32, old_lqg32_margin):
    _, fe, modes = arm32
    K = old_lqg32.controller
    zeta = old_lqg32_margin
    below = closed_loop_verdict(fe, K, modes=with_modal_damping(modes, zeta * (1 - 0.02)))
    above = closed_loop_verdict(fe, K, modes=with_modal_damping(modes, zeta))
    assert below.stability == "unstable" and above.stability == "stable"
    # first order: modal damping ζ moves an undamped mode's z = e^{jωT} to |z| = e^{-ζωT}, so a mode pushed
    # out to |z_k| needs ζ ≈ ln|z_k| / (ω_k T) (the spillover itself barely changes with so little damping)
    undamped = closed_loop_verdict(fe, K, modes=modes)
    estimate = max(np.log(m["abs_z"]) / (m["omega_rad_s"] * K.dt) for m in undamped.unstable_modes)
    assert_allclose(zeta, estimate, rtol=0.1)


def test_a_loop_stable_without_damping_has_zero_margin(arm32):
    # an LQG on all 8 modes of the 4-element paper arm truncates nothing (separation principle: the loop's
    # poles are the regulator's and the Kalman filter's, all inside the circle): ζ* = 0 exactly
    fe = fc.assemble(fc.load_arm(fc.bundled_model()))
    modes = fc.modal_analysis(fe)
    d = fc.design_controller(fe, fc.ControlSpec(name="all", design="lqg", n_modes=8), modes)
    assert_allclose(np.sort_complex(closed_loop_verdict(fe, d.controller, modes=modes).poles),
                    np.sort_complex(np.concatenate([d.regulator.poles, d.observer.poles])), atol=1e-8)
    v = closed_loop_verdict(fe, d.controller, modes=modes)
    assert v.stable and v.stability == "stable" and v.max_abs_z < 1
    assert damping_margin(fe, d.controller, modes=modes) == 0.0


def test_verdict_is_a_frozen_dataclass_with_json_summary(arm32, old_lqg32):
    _, fe, modes = arm32
    v = closed_loop_verdict(fe, old_lqg32.controller, modes=modes)
    with pytest.raises(dataclasses.FrozenInstanceError):
        v.stability = "stable"
    s = json.loads(json.dumps(v.summary(), allow_nan=False))
    assert s["stability"] == "unstable" and set(s["unstable_modes"][0]) == {"omega_rad_s", "abs_z"}


def test_verdict_rejects_bad_input(arm32, old_lqg32):
    _, fe, modes = arm32
    continuous = control.ss([[0.0]], [[1.0]], [[1.0]], [[0.0]], inputs=["hub_angle"], outputs=["torque"])
    with pytest.raises(ValueError, match="controller: expected a discrete-time system"):
        closed_loop_verdict(fe, continuous, modes=modes)
    with pytest.raises(TypeError, match="controller: expected a control.StateSpace, got str"):
        closed_loop_verdict(fe, "lqg", modes=modes)
    with pytest.raises(ValueError, match=r"rtol = 0: expected a relative tolerance > 0"):
        damping_margin(fe, old_lqg32.controller, modes=modes, rtol=0)
    with pytest.raises(ValueError, match=r"zeta_max = -1: expected a damping ratio > 0"):
        damping_margin(fe, old_lqg32.controller, modes=modes, zeta_max=-1)
    with pytest.raises(ValueError, match=r"zeta = -0.1: expected a damping ratio >= 0"):
        with_modal_damping(modes, -0.1)
    with pytest.raises(ValueError, match=r"method = 'eig': expected one of 'auto', 'structured', 'dense'"):
        closed_loop_verdict(fe, old_lqg32.controller, modes=modes, method="eig")
    with pytest.raises(ValueError, match=r"method = 'fast': expected one of 'auto', 'structured', 'dense'"):
        damping_margin(fe, old_lqg32.controller, modes=modes, method="fast")


def test_cli_control_reports_marginal_with_exit_0(capsys):
    # on the undamped idealisation (--verify-damping 0): the LQR leaves the truncated modes on the circle
    code = main(["control", str(fc.bundled_model()), "--design", "lqr", "--elements", "32", "--n-modes", "4",
                 "--t-end", "1.5", "--verify-damping", "0", "--json"])
    data = json.loads(capsys.readouterr().out)
    assert code == 0
    assert data["stability"] == "marginal" and data["closed_loop_stable"] is False
    assert data["damping_margin"] == 0.0 and data["spillover_robust"] is True
    assert data["unstable_modes"] == [] and data["marginal_modes"] == 60


@pytest.fixture(scope="module")
def plan32(arm32):
    _, fe, modes = arm32
    return fc.plan_move(fe, 0.5, final_time=2.5, torque_max=0.5, n_modes=4, modes=modes)


def test_plan_lqr_tracking_is_marginal_undamped_and_stable_with_damping(arm32, plan32):
    # the tracking LQR reads the kept modal states: on the undamped arm the truncated modes are untouched
    # (marginal, replayed), with 0.1 % modal damping every mode is inside the circle (stable); the modes'
    # sign convention makes eta_k the same coordinate on both models
    arm, fe, modes = arm32
    undamped = fc.replay_moves(fe, plan32, 0.5, n_modes=4, modes=modes)["plan_lqr"]
    assert undamped["stability"] == "marginal" and not undamped["diverged"]
    damped_arm = dataclasses.replace(arm, damping=fc.Damping(modal_ratio=(1e-3,)))
    fe_d = fc.assemble(damped_arm)
    tracked = fc.replay_moves(fe_d, plan32, 0.5, n_modes=4)["plan_lqr"]
    assert tracked["stability"] == "stable" and tracked["unstable_modes"] == []
    assert abs(tracked["final_hub_angle_rad"] - 0.5) < 1e-4


def test_an_unstable_tracking_loop_is_reported_without_numbers_and_plan_exits_1(monkeypatch, capsys):
    # the branch itself: whatever the verdict says "unstable" is not replayed, JSON has nulls, exit 1
    import flexctrl.workflows as cl

    fake = fc.Verdict("unstable", 1.02, np.array([1.02 + 0j]), ({"omega_rad_s": 396.16, "abs_z": 1.02},))
    monkeypatch.setattr(cl, "closed_loop_verdict", lambda *a, **k: fake)
    monkeypatch.setattr(cl, "simulate_closed_loop", lambda *a, **k: pytest.fail("an unstable loop was replayed"))
    code = main(["plan", str(fc.bundled_model()), "--angle", "0.5", "--time", "2.5", "--n-modes", "4", "--json"])
    data = json.loads(capsys.readouterr().out)
    tracked = data["replay"]["plan_lqr"]
    assert code == 1 and tracked["stability"] == "unstable"
    assert tracked["residual_tip_rms_m"] is None and tracked["unstable_modes"] == [{"omega_rad_s": 396.16,
                                                                                    "abs_z": 1.02}]


@pytest.mark.parametrize("elements", [16, 32, 64, 128])
def test_bundled_lqg_is_spillover_robust_on_converged_meshes(elements):
    # issue 10's acceptance numbers for [control.lqg] of models/bazezew_pinpin.toml (rigid + 6 modes, roll-off
    # 100 rad/s order 2, Kalman torque noise 1e-3, 1e-4 rad encoder noise in the run) on the undamped arm
    arm = fc.load_arm(fc.bundled_model(), elements=elements)
    spec = dataclasses.replace(arm.controls["lqg"], verify_elements=None)
    fe = fc.assemble(arm)
    modes = fc.modal_analysis(fe, method="dense")
    c = compare_move(fe, spec, modes)
    assert c.elements == elements and spec.noise_std == (1e-4,)
    assert 0 < c.damping_margin <= 1e-4
    assert c.summary()["vibration_reduction"] >= (30 if elements == 16 else 100)
    m = fc.loop_analysis(c.design)
    assert m.gain_margin >= 2 and m.phase_margin >= 30
    damped = closed_loop_verdict(fe, c.design.controller, modes=with_modal_damping(modes, 1e-3))
    assert damped.stability == "stable"




def test_truncation_study_cells_are_the_moves_of_each_mesh_and_mode_count(capsys, tmp_path, monkeypatch):
    # each cell is compare_move of the spec on that mesh and mode count (an independent call), and the CLI
    # prints and plots the same grid
    import flexctrl.truncation as tr

    arm = fc.load_arm(fc.bundled_model())
    spec = arm.controls["lqg"]
    study = fc.truncation_study(arm, spec, elements=(8,), n_modes=(2, 6), rtol=0.01)
    fe = fc.assemble(dataclasses.replace(arm, elements=8))
    one = compare_move(fe, dataclasses.replace(spec, n_modes=2, verify_elements=None))
    assert_allclose(study.damping_margin[0, 0], one.damping_margin, rtol=1e-12)
    assert_allclose(study.reduction[0, 0], one.summary()["vibration_reduction"], rtol=1e-12)
    assert study.stability[0][0] == one.stability
    assert study.damping_margin[0, 1] < study.damping_margin[0, 0]  # more modes designed in, less spillover
    monkeypatch.setattr(tr, "STUDY_ELEMENTS", (8,))
    monkeypatch.setattr(tr, "STUDY_MODES", (2, 6))
    code = main(["control", str(fc.bundled_model()), "--design", "lqg", "--study", "--out", str(tmp_path), "--json"])
    data = json.loads(capsys.readouterr().out)
    assert code == 0 and data["elements"] == [8] and data["n_modes"] == [2, 6]
    assert_allclose(data["damping_margin"][0][0], study.damping_margin[0, 0], rtol=0.06)
    assert (tmp_path / "truncation_study.png").stat().st_size > 5000
    with pytest.raises(ValueError, match=r"elements = \(\): expected a non-empty list"):
        fc.truncation_study(arm, spec, elements=())


@pytest.mark.parametrize("argv, message", [
    (["--roll-off-order", "3"], "--roll-off-order: expected --roll-off RAD_S too"),
    (["--roll-off", "5000"], r"roll_off.frequency = 5000.0: expected below the Nyquist frequency"),
    (["--residual-modes", "-1"], r"argument --residual-modes: '-1': expected a whole number >= 0"),
])
def test_cli_spillover_options_refuse_bad_values(argv, message, capsys):
    spec = ["--spec", "lqr"] if argv[0] == "--roll-off-order" else []
    code = main(["control", str(fc.bundled_model()), "--design", "lqg", *spec, *argv])
    assert code == 2 and re.search(message, capsys.readouterr().err)
