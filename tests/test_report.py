"""flexctrl demo: every promised file, and the report's numbers equal the individual commands'."""

import json

import pytest
from numpy.testing import assert_allclose

import flexctrl as fc
from flexctrl.cli import main

PAPER = str(fc.bundled_model())
FILES = ("report.html", "summary.json", "mode_shapes.png", "bode_hub_angle.png", "bode_tip_position.png",
         "pzmap_hub_angle.png", "pzmap_tip_position.png", "response.csv", "fig5_rigid_motion.png",
         "fig6_tip_displacement.png", "fig7_hub_rotation.png", "control_lqr.png", "control_lqg.png",
         "sensitivity_lqr.png", "sensitivity_lqg.png", "truncation_study.png",
         "plan_comparison.png", "plan.csv", "sweep.csv", "sweep.png", "linearity.png")


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "out"
    assert main(["demo", "--out", str(out)]) == 0
    return out, json.loads((out / "summary.json").read_text())


def cli_json(capsys, *argv, code=0):
    assert main(list(argv)) == code
    return json.loads(capsys.readouterr().out)


def test_demo_writes_every_promised_file(demo):
    out, summary = demo
    for name in FILES:
        assert (out / name).stat().st_size > 100, name
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") == sum(f.endswith(".png") for f in FILES)
    assert "<table>" in html and "closed form" in html
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]  # staging folder gone


def test_report_numbers_equal_the_commands_json(demo, capsys):
    _, summary = demo
    modes = cli_json(capsys, "modes", PAPER, "--json")
    assert_allclose(summary["modes"]["frequencies_rad_s"], modes["frequencies_rad_s"][:8], rtol=1e-12)
    sim = cli_json(capsys, "simulate", PAPER, "--json")
    for key in ("tip_position_final", "tip_position_min", "hub_angle_final", "steps"):
        assert_allclose(summary["simulation"][key], sim[key], rtol=1e-12)
    for design, code in (("lqr", 0), ("lqg", 0)):  # both stable on the declared arm (verify_damping = 1e-3)
        ctl = cli_json(capsys, "control", PAPER, "--design", design, "--json", code=code)
        for key in ("closed_loop_stable", "stability", "damping_margin", "elements"):
            assert summary["control"][design][key] == ctl[key]
        for run in ("open_loop", "closed_loop"):
            for key, value in ctl[run].items():
                assert_allclose(summary["control"][design][run][key], value, rtol=1e-12)
    plan = cli_json(capsys, "plan", PAPER, "--angle", str(summary["plan"]["angle_rad"]), "--time",
                    repr(summary["plan"]["final_time_s"]), "--json")
    assert plan["status"] == summary["plan"]["status"] == "optimal"
    assert_allclose(plan["torque_peak_nm"], summary["plan"]["torque_peak_nm"], rtol=1e-6)
    for name in ("plan", "bangbang", "zv", "zvd"):
        assert_allclose(plan["replay"][name]["residual_tip_rms_m"],
                        summary["plan"]["replay"][name]["residual_tip_rms_m"], rtol=1e-6, atol=1e-12)


def test_a_failing_demo_leaves_no_report(tmp_path, write_model, capsys):
    # a model whose control table cannot be designed: the demo stops with a message, writes nothing
    path = write_model(replace={"verify_elements = 32         # full FE model of the closed-loop check":
                                "verify_elements = 2"})
    out = tmp_path / "out"
    code = main(["demo", str(path), "--out", str(out)])
    assert code == 2 and "n_modes = 6: expected at most 4" in capsys.readouterr().err
    assert not out.exists() or not any(out.iterdir())
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_demo_sweep_rows_and_worst_sample(demo):
    # the report's robustness summary is the sweep.csv it ships; its worst loop checked directly
    import dataclasses

    import numpy as np

    from flexctrl.report import SWEEP_DAMPING
    from flexctrl.sweep import read_rows

    out, summary = demo
    s = summary["sweep"]
    _, rows = read_rows(out / "sweep.csv")
    assert s["n_samples"] == len(rows) == 15 and s["n_failed"] == 0
    assert s["n_stable"] == sum(r["stability"] != "unstable" for r in rows)
    arm = fc.load_arm(PAPER)
    spec = next(c for c in arm.controls.values() if c.design == "lqg" and c.robust)  # the demo's: [control.lqg]
    assert s["spec"] == spec.name == "lqg" and s["schedule"] == list(spec.schedule)
    assert s["n_stable"] == 15  # it holds on every payload x stiffness arm of the demo's sweep (issue 19)
    # its verification mesh, with the light structural damping the demo's sweep gives the undamped paper arm
    arm = dataclasses.replace(arm, elements=spec.verify_elements or arm.elements,
                              damping=fc.Damping(modal_ratio=(SWEEP_DAMPING,)))
    assert s["modal_ratio"] == [SWEEP_DAMPING]
    values = s["worst"]["values"]
    segments = tuple(dataclasses.replace(g, youngs_modulus=values["arm.youngs_modulus"]) for g in arm.segments)
    truth = fc.assemble(dataclasses.replace(arm, tip_mass=values["arm.tip_mass"], segments=segments))
    # the schedule's design of that payload: the nearest grid point's (the heavier at a midpoint), nominal E
    grabbed = min(spec.schedule, key=lambda p: (abs(p - values["arm.tip_mass"]), -p))
    controller = fc.design_controller(fc.assemble(dataclasses.replace(arm, tip_mass=grabbed)), spec).controller
    # an eigen-solve of the same loop by another route: equal to round-off
    assert_allclose(s["worst"]["metrics"]["max_abs_z"], np.abs(fc.full_order_poles(truth, controller)).max(),
                    rtol=1e-9)
    assert s["worst"]["metrics"]["max_abs_z"] == max(r["max_abs_z"] for r in rows)
