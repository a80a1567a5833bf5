"""Workflows (flexctrl.workflows): what the command line, the report and a script share."""

import dataclasses
import json
import re

import numpy as np
import pytest
from numpy.testing import assert_allclose

import flexctrl as fc
from flexctrl.cli import main
from flexctrl.nl_stepper import NonlinearStepper
from flexctrl.nonlinear import nonlinear_model
from test_nonlinear import elastic_rotation_max


def test_closed_loop_linearity_verdict_measures_the_elastic_slope_of_the_closed_run():
    # issue 23 item 5: the closed loop's verdict used to report elastic_slope_max_rad = 0.0 for every loop.
    # A fast 2 rad LQR move with 15 N m on the paper's 8-element arm bends it; the verdict's slope is the
    # largest elastic rotation of the closed nonlinear run, computed again here by replaying the torques the
    # loop held on a fresh stepper and writing the Hermite slopes out (test_nonlinear.elastic_rotation_max)
    arm = dataclasses.replace(fc.load_arm(fc.bundled_model()), elements=8)
    fe = fc.assemble(arm)
    spec = fc.ControlSpec(name="fast", design="lqr", n_modes=4, target=2.0, torque_max=15.0, t_end=1.0, dt=2e-4)
    move = fc.compare_move(fe, spec, nonlinear=True)
    closed = move.closed_loop
    n_sub = round(closed.sample_time / closed.dt)
    held = closed.u[:-1:n_sub]
    replay = NonlinearStepper(nonlinear_model(fe), closed.dt)
    e = np.concatenate([np.zeros((1, fe.n_dof - 1)), replay.run(np.repeat(held, n_sub))[2]]).T
    expected = elastic_rotation_max(nonlinear_model(fe), e)
    assert expected > 0.3  # the move bends the arm: measured 0.544 rad (the old verdict said 0.0)
    verdict = move.summary()["linearity"]
    assert_allclose(verdict["elastic_slope_max_rad"], expected, rtol=1e-10)
    assert verdict["referee_valid"] is (expected <= fc.nonlinear.SLOPE_LIMIT)


def test_default_spec_is_the_first_table_of_the_design_else_the_defaults():
    arm = fc.load_arm(fc.bundled_model())
    assert fc.default_spec(arm, "lqg") is arm.controls["lqg"]
    bare = dataclasses.replace(arm, controls={})
    assert fc.default_spec(bare, "lqr") == fc.ControlSpec(name="lqr", design="lqr")


def test_the_verdict_is_judged_on_the_declared_arm_and_zeta_star_on_the_undamped_one(capsys):
    # issue 19 item 1: the bundled LQG declares verify_damping = 1e-3. Its full-order verdict on that arm is
    # the verdict of the same controller on the model with Damping(modal_ratio=1e-3) (an independent call),
    # and its zeta* the undamped arm's damping margin; both printed, exit 0
    arm = fc.load_arm(fc.bundled_model())
    spec = arm.controls["lqg"]
    assert spec.verify_damping == 1e-3
    fe = fc.verification_model(arm, spec)
    modes = fc.modal_analysis(fe, method="dense")
    move = fc.compare_move(fe, spec, modes)
    damped = fc.assemble(dataclasses.replace(fe.arm, damping=fc.Damping(modal_ratio=(1e-3,))))
    verdict = fc.closed_loop_verdict(damped, move.design.controller, modes=fc.modal_analysis(damped, method="dense"))
    assert move.stability == verdict.stability == "stable"
    assert_allclose(move.verdict.max_abs_z, verdict.max_abs_z, rtol=1e-12)
    undamped = fc.damping_margin(fe, move.design.controller, modes=modes)
    assert_allclose(move.damping_margin, undamped, rtol=1e-12)
    assert 0 < undamped < 1e-4  # the spillover of the undamped idealisation is still there, and still reported
    code = main(["control", str(fc.bundled_model()), "--design", "lqg", "--json"])
    data = json.loads(capsys.readouterr().out)
    assert code == 0 and data["stability"] == "stable" and data["verify_damping"] == 1e-3
    assert_allclose(data["damping_margin"], undamped, rtol=1e-12)


@pytest.mark.parametrize("zeta", ["-0.1", "1", "nan", "x"])
def test_verify_damping_out_of_range_is_refused(capsys, zeta):
    code = main(["control", str(fc.bundled_model()), "--design", "lqg", "--verify-damping", zeta])
    err = capsys.readouterr().err
    assert code == 2 and "--verify-damping" in err and err.count("\n") == 1


def test_mpc_in_closed_loop_on_the_full_model_keeps_its_bounds_and_is_judged_by_its_linear_law(capsys):
    # issue 22: control --design mpc. The MPC (PIQP, horizon 50, the LQG's Kalman filter from the encoder) runs
    # the 0.5 rad move on the full FE model of the declared arm; the drive's bounds hold at every sample (hard:
    # |tau| <= 1 N m, |dtau/dt| <= 200 N m/s, the rate counted from rest), and the verdict and zeta* are those
    # of its unconstrained law, computed here again from MPCController.linear_law() (an independent call)
    arm = fc.load_arm(fc.bundled_model())
    spec = dataclasses.replace(arm.controls["lqg"], name="mpc", design="mpc", roll_off=None, schedule=None, verify_elements=16,
                               t_end=3.5, torque_rate_max=200.0, tip_deflection_max=0.05)
    fe = fc.verification_model(arm, spec)
    move = fc.compare_move(fe, spec)
    u = move.closed_loop.u[:-1:round(spec.sample_time / spec.dt)]  # the torque held over each sample
    assert np.abs(u).max() <= 1.0 + 1e-9
    assert np.abs(np.diff(np.concatenate([[0.0], u]))).max() <= 200.0 * spec.sample_time * (1 + 1e-6)
    declared = fc.assemble(dataclasses.replace(fe.arm, damping=fc.Damping(modal_ratio=(1e-3,))))
    law = move.design.controller.linear_law()
    verdict = fc.closed_loop_verdict(declared, law, modes=fc.modal_analysis(declared, method="dense"))
    assert move.stability == verdict.stability != "unstable"
    summary = move.summary()
    assert summary["mpc"]["qp_solver"] == "piqp" and summary["mpc"]["horizon"] == 50
    assert summary["mpc"]["fallback_samples"] == 0 and summary["mpc"]["solve_time_ms"]["median"] > 0
    assert abs(summary["closed_loop"]["final_hub_angle_rad"] - 0.5) < 1e-3


@pytest.mark.parametrize("robust, message", [
    ("arm.tip_mass=1.2:0", r"--robust 'arm.tip_mass=1.2:0': LO = 1.2 > HI = 0: expected LO <= HI"),
    ("arm.tip_mass=x:1", r"--robust 'arm.tip_mass=x:1': expected KEY=LO:HI with finite numbers"),
    ("arm.bogus=0:1", r"ranges: unknown key 'arm.bogus'"),
    ("arm.tip_mass=-1:1", r"arm.tip_mass"),
])
def test_certify_refuses_a_bad_box_before_it_designs(capsys, tmp_path, robust, message):
    # issue 19, bad input: one line naming the key and value, exit 2, nothing written
    code = main(["control", str(fc.bundled_model()), "--design", "lqg", "--certify", "--robust", robust,
                 "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and re.search(message, err), err
    assert not (tmp_path / "out").exists()


def test_an_mpc_exports_its_qp_data_and_says_why_not_its_solver(capsys, tmp_path, write_model):
    # issue 22: the MPC's QP data, Kalman filter and step are written (tests/test_export.py replays them); the QP
    # solver is not, and the command says so and why
    model = write_model(replace={'[control.lqr]\ndesign = "lqr"': '[control.lqr]\ndesign = "mpc"'})
    code = main(["export", str(model), "--design", "lqr", "--out", str(tmp_path / "c")])
    out = capsys.readouterr().out
    assert code == 0 and "not exported: the QP solver is not exported: PIQP" in out and "generates no code" in out
    assert sorted(p.name for p in (tmp_path / "c").iterdir()) == ["QP.md", "driver.c", "lqr.c", "lqr.h",
                                                                  "test_vectors.csv"]


def test_plan_replays_are_judged_on_the_declared_arm(capsys):
    # issue 19 item 1 for plan: --verify-damping judges the replays on the damped arm; its bang-bang replay is
    # the rigid bang-bang simulated here directly on that arm (Newmark, the replays' 1e-5 s step), its residual
    # the RMS tip error after the move, computed by hand
    code = main(["plan", str(fc.bundled_model()), "--angle", "0.5", "--time", "2.5", "--n-modes", "4",
                 "--verify-damping", "1e-3", "--json"])
    data = json.loads(capsys.readouterr().out)
    assert code == 0 and data["verify_damping"] == 1e-3
    arm = fc.load_arm(fc.bundled_model())
    damped = fc.assemble(dataclasses.replace(arm, damping=fc.Damping(modal_ratio=(1e-3,))))
    bang = fc.bangbang_plan(damped, 0.5, final_time=2.5)
    t_end = data["replay"]["zvd"]["move_time_s"] + 2.0
    r = fc.simulate(damped, bang, t_end, 1e-5, outputs=["tip_position"])
    after = r.t >= 2.5 - 1e-12
    rms = np.sqrt(np.mean((r.y["tip_position"][after] - 1.5 * 0.5) ** 2))
    assert_allclose(data["replay"]["bangbang"]["residual_tip_rms_m"], rms, rtol=1e-9)
    assert data["replay"]["plan_lqr"]["stability"] == "stable"  # undamped it is marginal (test_stability)


@pytest.mark.parametrize("model", sorted(p.name for p in fc.bundled_model().parent.glob("*.toml")))
def test_every_bundled_lqg_holds_on_its_declared_arm(capsys, model):
    # issue 19: `flexctrl control models/*.toml --design lqg` exits 0 for every bundled model (the verdict on
    # the arm each declares; the undamped zeta* is still printed)
    code = main(["control", str(fc.bundled_model().parent / model), "--design", "lqg", "--t-end", "2", "--json"])
    data = json.loads(capsys.readouterr().out)
    assert code == 0 and data["stability"] != "unstable" and data["damping_margin"] is not None


def test_control_designs_a_scheduled_spec_on_the_payload_the_schedule_runs():
    # a 0.06 kg payload on an arm scheduled on (0, 0.1, 0.3) kg runs the 0.1 kg design (the nearest grid
    # point): compare_move's controller is design_controller's on that arm built by hand, matrix for matrix;
    # judged on the 0.06 kg arm, its zeta* that arm's; 8 elements for speed
    arm = dataclasses.replace(fc.load_arm(fc.bundled_model()), elements=8, tip_mass=0.06)
    spec = dataclasses.replace(arm.controls["lqg"], schedule=(0.0, 0.1, 0.3), verify_elements=None, n_modes=4,
                               t_end=2.0)
    fe = fc.assemble(arm)
    move = fc.compare_move(fe, spec)
    loaded = fc.assemble(dataclasses.replace(arm, tip_mass=0.1))
    K = fc.design_controller(loaded, spec, fc.modal_analysis(loaded, method="dense")).controller
    for name in "ABCD":
        np.testing.assert_array_equal(getattr(move.design.controller, name), getattr(K, name), err_msg=name)
    damped = fc.assemble(dataclasses.replace(arm, damping=fc.Damping(modal_ratio=(spec.verify_damping,))))
    assert_allclose(move.verdict.max_abs_z, fc.closed_loop_verdict(damped, K, method="dense").max_abs_z, rtol=1e-12)
    assert_allclose(move.damping_margin, fc.damping_margin(fe, K), rtol=1e-12)
    unscheduled = fc.compare_move(fe, dataclasses.replace(spec, schedule=None)).design.controller
    assert not np.array_equal(unscheduled.A, K.A)  # the 0.06 kg arm's own design is another controller


def test_control_certify_of_a_scheduled_spec_runs_each_arms_payload_design(capsys, write_model):
    # the CLI's certificate of a scheduled spec is the schedule's (each arm its own payload's design), said so
    # in the JSON and the text; at the two grid payloads that design is the per-arm redesign, so the ratio
    # is exactly 1 there (8 elements, a 2-point schedule and box, a 0.05 rad move in 1 s, for speed)
    schedule = "[0.0, 0.025, 0.05, 0.075, 0.1, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.1, 1.2]"
    path = write_model(replace={f"schedule = {schedule}": "schedule = [0.0, 0.2]",
                                "verify_elements = 32         # full": "verify_elements = 8  # full",
                                "target = 0.5                 # rad": "target = 0.05", "t_end = 5.0                  # s": "t_end = 1.0"})
    assert main(["control", str(path), "--design", "lqg", "--certify", "--robust", "arm.tip_mass=0:0.2", "--json"]) == 0
    c = json.loads(capsys.readouterr().out)["certificate"]
    assert c["schedule"] == [0.0, 0.2] and list(c["holds_to"]) == ["arm.tip_mass"] and c["n_arms"] == 13
    assert c["stable_fraction"] == 1.0
    from flexctrl.cli import certificate_lines

    assert "(scheduled on 2 payloads, 0..0.2 kg)" in certificate_lines(c)


@pytest.mark.parametrize("argv, schedule", [
    (["--design", "lqg"], "bundled"), (["--design", "lqg", "--schedule", "none"], None),
    (["--design", "lqg", "--schedule", "0,0.5"], (0.0, 0.5)), (["--design", "mpc"], None),
    (["--design", "lqr", "--spec", "lqg", "--schedule", "0.1"], (0.1,))])
def test_the_command_line_sets_or_drops_the_schedule(argv, schedule):
    # --schedule overrides the spec's, "none" drops it; an MPC made from the scheduled LQG table is one
    # prediction model (the regression: control --design mpc of the paper model was refused for the schedule)
    from flexctrl.cli import build_parser, control_spec

    arm = fc.load_arm(fc.bundled_model())
    spec = control_spec(arm, build_parser().parse_args(["control", str(fc.bundled_model()), *argv]))
    assert spec.schedule == (arm.controls["lqg"].schedule if schedule == "bundled" else schedule)


@pytest.mark.parametrize("argv, message", [
    (["--design", "lqg", "--schedule", "0,x"], r"--schedule: '0,x': expected tip masses >= 0 \[kg\], comma-separated"),
    (["--design", "lqg", "--schedule", "-0.1"], r"--schedule: '-0\.1': expected tip masses >= 0"),
    (["--design", "lqg", "--schedule", "0.2,0.1"], r"--schedule: '0\.2,0\.1': expected tip masses in ascending order"),
    (["--design", "mpc", "--schedule", "0,1"], r"--schedule: only for --design lqr or lqg"),
])
def test_a_bad_schedule_option_is_refused_in_one_line(capsys, argv, message):
    code = main(["control", str(fc.bundled_model()), *argv])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and re.search(message, err), err


def test_a_scheduled_export_is_the_design_of_the_models_payload_and_says_so(tmp_path):
    # one C controller is one payload's: with 0.06 kg on an arm scheduled on (0, 0.1) kg, the 0.1 kg design
    # (design_controller on that arm built by hand), and the note says which and how to get the others
    from flexctrl.workflows import export_design

    arm = dataclasses.replace(fc.load_arm(fc.bundled_model()), elements=8, tip_mass=0.06)
    spec = dataclasses.replace(arm.controls["lqg"], schedule=(0.0, 0.1), verify_elements=None, n_modes=4, t_end=2.0)
    run = export_design(arm, spec, str(tmp_path / "c"))
    loaded = fc.assemble(dataclasses.replace(arm, tip_mass=0.1))
    K = fc.design_controller(loaded, spec, fc.modal_analysis(loaded, method="dense")).controller
    np.testing.assert_array_equal(run.design.controller.A, K.A)
    assert "scheduled on 2 payloads: this is the design of 0.1 kg (the model's tip_mass 0.06 kg)" in run.note
