"""Robustness sweeps on Dask: one design against many perturbed full models, nothing lost.

One two-worker LocalCluster serves most tests (module fixture); the model is
the paper's 4-element arm with its own [control.*] tables and short moves, so
the tests do not depend on the bundled designs.
"""

import dataclasses
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import dask
import numpy as np
import pytest
from distributed import Client
from numpy.testing import assert_allclose, assert_array_equal

import flexctrl.sweep as sw
from flexctrl.cli import main
from flexctrl.design import design_controller
from flexctrl.loop import full_order_poles
from flexctrl.fe import assemble
from flexctrl.modal import modal_analysis
from flexctrl.model import load_arm
from conftest import MODELS, cluster_from_user_env

ARM_TABLES = (MODELS / "bazezew_pinpin.toml").read_text().split("[scenario.paper]")[0]
# today's bundled LQG of the paper's arm (hub encoder, all 8 modes), on 1.5 s runs (the rigid bang-bang takes 1.34 s)
CONTROLS = """
[control.lqg]
design = "lqg"
sensors = "encoder"
n_modes = 8
sample_time = 1.0e-3
target = 0.5
t_end = 1.5
torque_max = 1.0
weights = { tip_position = 100.0, modal_energy = 10.0, torque = 1.0 }
process_noise = 1.0e-2
sensor_noise = 1.0e-6
noise_std = 1.0e-4

[control.lqr]
design = "lqr"
n_modes = 8
sample_time = 1.0e-3
target = 0.5
t_end = 1.5
torque_max = 1.0
weights = { tip_position = 100.0, modal_energy = 10.0, torque = 1.0 }
"""


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    path = tmp_path_factory.mktemp("sweep_model") / "arm.toml"
    path.write_text(ARM_TABLES + CONTROLS)
    return path


@pytest.fixture(scope="module")
def cluster():
    """Two single-threaded worker processes, shared by the tests of this module.

    The suite pins BLAS to one thread (conftest.py); the workers are started from an environment without
    that setting, as a user's shell is, so that their one thread is local_cluster's doing
    (test_workers_run_one_blas_thread).
    """
    with cluster_from_user_env(2) as c:
        yield c


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def sweep_rows(out):
    return sw.read_rows(Path(out) / "sweep.csv")[1]


# -- the specs ------------------------------------------------------------------------

@pytest.mark.parametrize("text, match", [
    ("arm.tip_mas=0:1:3", r"unknown key 'arm.tip_mas': expected one of arm.length"),
    ("arm.tip_mass=1:0:3", r"LO = 1 > HI = 0: expected LO <= HI"),
    ("arm.tip_mass=0:1:0", r"N = 0: expected a whole number of points >= 1"),
    ("arm.tip_mass=0:1:2.5", r"N = '2.5': expected a whole number"),
    ("arm.tip_mass=normal:0.1:-0.01", r"STD = -0.01: expected a standard deviation >= 0"),
    ("arm.tip_mass=a:1:3", r"LO = 'a': expected a number"),
    ("arm.tip_mass=0:nan:3", r"HI = 'nan': expected a finite number"),
    ("arm.tip_mass=uniform:1:0", r"LO = 1 > HI = 0"),
    ("arm.tip_mass=normal:0.1", r"expected arm.tip_mass=normal:MEAN:STD"),
    ("arm.tip_mass=0:1:3:lin", r"expected KEY=LO:HI:N, KEY=LO:HI:N:log"),
    ("arm.tip_mass", r"expected KEY=LO:HI:N"),
    ("arm.tip_mass=0:1:3:log", r"LO = 0: a log grid expects LO > 0"),
    ("mesh.elements=4:8:4", r"mesh.elements takes whole numbers: expected LO, HI and N that give whole-number"),
    ("control.delay=uniform:0:3", r"control.delay takes whole numbers: expected a grid"),
])
def test_parse_vary_refuses(text, match):
    with pytest.raises(ValueError, match=match):
        sw.parse_vary(text)


def test_grid_points_and_order():
    # first key slowest; log grid is geometric; whole-number keys give ints
    a = sw.parse_vary("arm.tip_mass=0.1:10:3:log")
    b = sw.parse_vary("mesh.elements=4:8:2")
    samples = sw.grid_samples([a, b])
    assert_allclose([s["arm.tip_mass"] for s in samples], [0.1, 0.1, 1.0, 1.0, 10.0, 10.0], rtol=1e-14)
    assert [s["mesh.elements"] for s in samples] == [4, 8] * 3


@pytest.mark.parametrize("argv, match", [
    (["--vary", "arm.tip_mass=1:0:3"], r"LO = 1 > HI = 0"),
    (["--vary", "arm.bogus=0:1:3"], r"unknown key 'arm.bogus'"),
    (["--vary", "arm.tip_mass=0:1:0"], r"N = 0"),
    (["--vary", "arm.tip_mass=normal:0:-1", "--samples", "5"], r"STD = -1"),
    (["--vary", "arm.tip_mass=x:1:3"], r"LO = 'x': expected a number"),
    (["--vary", "arm.tip_mass=-1:1:3"], r"arm.tip_mass: \[arm\] tip_mass = -1.0: expected a finite number >= 0"),
    (["--vary", "control.sample_time=1e-3:2:2"], r"\[control.lqg\] sample_time = 2.0: expected <= t_end = 1.5"),
    (["--vary", "arm.tip_mass=0:1:3", "--vary", "arm.tip_mass=0:2:3"], r"arm.tip_mass: given twice"),
    (["--vary", "arm.tip_mass=0:1:3", "--samples", "5"], r"a grid: with --samples N \(Monte Carlo\) expected"),
    (["--vary", "arm.tip_mass=uniform:0:1"], r"a distribution: expected --samples N"),
    ([], r"expected at least one --vary"),
    (["--vary", "arm.tip_mass=0:1:1000", "--vary", "arm.hub_inertia=0:1:1001"],
     r"sweep: grid 1000 x 1001 = 1e\+06 samples: expected at most 1000000"),
    (["--vary", "arm.tip_mass=uniform:0:1", "--samples", "2000000"], r"--samples = 2e\+06 samples: expected at most"),
    (["--vary", "arm.tip_mass=0:1:3", "--scheduler", "tcp://127.0.0.1:1", "--workers", "2"],
     r"--workers: caps the local cluster only"),
])
def test_bad_specs_exit_2_nothing_started(capsys, model, tmp_path, argv, match):
    out = tmp_path / "never"
    code, stdout, err = run(capsys, "sweep", model, "--design", "lqg", "--out", out, *argv)
    assert code == 2 and stdout == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("flexctrl: error: ")
    assert re.search(match, lines[0]), lines[0]
    assert not out.exists()  # nothing started: no cluster, no file


def test_plan_refuses_controller_keys(capsys, model, tmp_path):
    code, _, err = run(capsys, "sweep", model, "--design", "plan", "--time", "2.5", "--out", tmp_path / "x",
                       "--vary", "control.delay=0:2:3")
    assert code == 2 and "control.delay: a controller quantity: expected arm.*, mesh.* or damping.*" in err


def test_wilson_interval_against_newcombe():
    # Newcombe (1998), Stat. Med. 17:857, Table II, method 3 (score, no continuity correction)
    for (k, n), expected in {(81, 263): (0.2553, 0.3662), (15, 148): (0.0624, 0.1605), (0, 20): (0.0, 0.1611),
                             (1, 29): (0.0061, 0.1718)}.items():
        assert_allclose(sw.wilson_interval(k, n), expected, atol=5e-5)
    assert sw.wilson_interval(0, 0) is None


# -- the semantics ----------------------------------------------------------------------

def test_sensor_noise_enters_the_rows_by_superposition(model, cluster, tmp_path):
    # With the torque bound out of reach the sampled-data loop is linear, and the sensor noise it is fed is one
    # seeded draw scaled by noise_std (closed_loop.simulate_closed_loop), so every output is affine in noise_std:
    # e(0) + e(2 s) = 2 e(s) (superposition). A seed that changed with the sample, or noise that did not
    # enter, or entered squared, breaks it. The noise-free row is the in-process replay of the same move.
    from flexctrl.workflows import verify_move

    arm = load_arm(model)
    spec = dataclasses.replace(arm.controls["lqg"], torque_max=1e6, t_end=0.5)
    setup = sw.make_setup(arm, "lqg", spec=spec)
    samples = sw.grid_samples([sw.parse_vary("control.noise_std=0:2e-3:3")])
    result = sw.run_sweep(setup, samples, tmp_path, scheduler=cluster.scheduler_address, progress=False)
    assert [r["sample"] for r in result.rows] == [0, 1, 2] and all(r["status"] == "ok" for r in result.rows)
    e = np.array([r["final_hub_angle_error_rad"] for r in result.rows])
    assert abs(e[1] - e[0]) > 1e-7  # the noise entered
    # round-off of 5000 Newmark steps on |e| ~ 0.5: ~1e-13 absolute, far below the noise's effect
    assert_allclose(e[0] + e[2] - 2 * e[1], 0.0, atol=1e-6 * abs(e[1] - e[0]))
    fe = assemble(arm)
    controller = design_controller(fe, spec, modal_analysis(fe, method="dense")).controller
    _, metrics = verify_move(fe, controller, dataclasses.replace(spec, noise_std=(0.0,)))
    for key in ("residual_tip_rms_m", "peak_torque_nm", "energy_j"):
        assert_allclose(result.rows[0][key], metrics[key], rtol=1e-12, err_msg=key)


@pytest.mark.parametrize("spec, expected", [
    ("mesh.elements=4:64:5:log", [4, 8, 16, 32, 64]),  # 4 * 2^k
    ("mesh.elements=3:48:5:log", [3, 6, 12, 24, 48]),  # 3 * 2^k
    ("mesh.elements=1:1000:4:log", [1, 10, 100, 1000]),  # 10^k
    ("mesh.elements=4:20:5", [4, 8, 12, 16, 20]),  # 4 + 4k
    ("control.delay=0:3:4", [0, 1, 2, 3]),
])
def test_whole_number_grids_are_exact(model, spec, expected):
    # the points of a geometric grid of whole numbers are round-off away from them (np.geomspace);
    # they must be exactly the whole numbers, and reach the model as ints
    points = [s[spec.split("=")[0]] for s in sw.grid_samples([sw.parse_vary(spec)])]
    assert points == expected and all(float(p).is_integer() for p in points)
    if spec.startswith("mesh"):
        perturbed = [sw.perturb(load_arm(model), None, {"mesh.elements": p})[0].elements for p in points]
        assert perturbed == expected and all(type(n) is int for n in perturbed)


def test_marginal_rows_count_as_not_unstable():
    # flexctrl.stability: "marginal" (on the circle, uncoupled) is not unstable; a row without a verdict
    # (failed before it) is left out. Counted by hand: 2 not unstable of 3 judged.
    rows = [
        {"sample": 0, "status": "ok", "stability": "stable", "max_abs_z": 0.99},
        {"sample": 1, "status": "ok", "stability": "marginal", "max_abs_z": 1.0},
        {"sample": 2, "status": "ok", "stability": "unstable", "max_abs_z": 1.2},
        {"sample": 3, "status": "failed", "stability": None, "max_abs_z": None},
    ]
    for r in rows:
        r.update({"reason": "", "arm.tip_mass": 0.1 * r["sample"]},
                 **{m: 0.01 * (1 + r["sample"]) for m in sw.METRICS if m not in r})
    s = sw.summarize(rows, ["arm.tip_mass"], "lqg")
    assert s["n_stable"] == 2 and s["n_failed"] == 1 and s["n_samples"] == 4
    assert_allclose(s["stable_fraction"], 2 / 3, rtol=1e-15)
    assert_allclose(s["stable_fraction_ci95"], sw.wilson_interval(2, 3), rtol=1e-15)
    assert s["worst"]["sample"] == 2


def test_failed_rows_are_never_counted_stable():
    # a row whose verdict came before its move failed is not counted stable (the move it is judged by did not
    # run); one found unstable stays unstable (its verdict stands; leaving it out would flatter the fraction).
    # Counted by hand: 1 not unstable of the 3 judged (samples 0, 1, 3); 2 failed.
    rows = [
        {"sample": 0, "status": "ok", "stability": "stable", "max_abs_z": 0.99},
        {"sample": 1, "status": "ok", "stability": "unstable", "max_abs_z": 1.01},
        {"sample": 2, "status": "failed", "stability": "stable", "max_abs_z": 0.98, "reason": "RequestError: first"},
        {"sample": 3, "status": "failed", "stability": "unstable", "max_abs_z": 1.2, "reason": "FloatingPointError"},
    ]
    for r in rows:
        r.setdefault("reason", "")
        r.update({"arm.tip_mass": 0.1 * r["sample"]}, **{m: None for m in sw.METRICS if m not in r})
    s = sw.summarize(rows, ["arm.tip_mass"], "lqr")
    assert (s["n_samples"], s["n_failed"], s["n_judged"], s["n_stable"]) == (4, 2, 3, 1)
    assert_allclose(s["stable_fraction"], 1 / 3, rtol=1e-15)
    assert_allclose(s["stable_fraction_ci95"], sw.wilson_interval(1, 3), rtol=1e-15)
    assert s["first_failure"] == "RequestError: first" and s["worst"]["sample"] == 3
    assert s["n_unsettled"] == 0


def test_stable_moves_that_never_settled_are_counted():
    # "stable" is the loop's verdict, not the move's: the review's lqg_robust sweep had a stable sample 12 % short
    # of its target at the end (settling_time inf); counted by hand, 2 of the 3 moves that ran (the failed row's
    # inf is not a move that ran)
    settle = (1.2, math.inf, math.inf, math.inf)
    rows = [{**dict.fromkeys(sw.METRICS), "sample": i, "status": "failed" if i == 3 else "ok", "reason": "",
             "stability": "stable", "max_abs_z": 0.99, "settling_time_s": t, "arm.tip_mass": 0.1 * i}
            for i, t in enumerate(settle)]
    assert sw.summarize(rows, ["arm.tip_mass"], "lqr")["n_unsettled"] == 2


@pytest.mark.parametrize("failing, code, line", [
    (2, 3, "0 of 2 ran; 2 failed: RequestError: planted: the move did not run"),
    (1, 0, "not unstable: 1 of 1 that ran (100.0 %, 95 % CI 20.7-100.0 %)"),
])
def test_a_sweep_with_failed_rows_says_so(capsys, model, tmp_path, monkeypatch, failing, code, line):
    # the verdict first, then the move fails (as a nonlinear referee's refusal did): in this process, so the
    # planted failure reaches the rows (the cluster's workers would import the real module)
    from flexctrl.errors import RequestError

    evaluate = sw._evaluate

    def planted(setup, values, row):
        row["stability"], row["max_abs_z"] = "stable", 0.99
        if failing == 2 or values["arm.tip_mass"] > 0.1:  # both samples, or the 0.2 kg one
            raise RequestError("planted: the move did not run")
        evaluate(setup, values, row)

    def in_process(setup, samples, todo, log, *args):
        log.append([sw.evaluate_sample(setup, i, samples[i]) for i in todo])
        return sw._Timing(workers=1)

    monkeypatch.setattr(sw, "_evaluate", planted)
    monkeypatch.setattr(sw, "_compute", in_process)
    got, out, err = run(capsys, "sweep", model, "--design", "lqr", "--vary", "arm.tip_mass=0:0.2:2", "--out", tmp_path)
    assert got == code, err
    assert line in out.splitlines()
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["n_failed"] == failing and summary["n_judged"] == 2 - failing
    assert summary["n_stable"] == (None if failing == 2 else 1)
    assert summary["first_failure"] == "RequestError: planted: the move did not run"
    if failing == 2:
        assert summary["stable_fraction"] is None and "residual tip RMS not measured" in out


def test_monte_carlo_figure_of_values_equal_but_for_round_off(tmp_path, monkeypatch):
    # a metric that every draw leaves unchanged but for round-off (0.1 + 0.2 against 0.3: one ulp apart):
    # its histogram is one bar holding every sample, not numpy's "too many bins for data range"
    import matplotlib.axes

    from flexctrl.plots import plot_sweep

    counts = []
    hist = matplotlib.axes.Axes.hist

    def recording(self, x, *args, **kwargs):
        n, edges, patches = hist(self, x, *args, **kwargs)
        counts.append(np.sum(n))
        return n, edges, patches

    monkeypatch.setattr(matplotlib.axes.Axes, "hist", recording)
    base = {"status": "ok", "reason": "", "stability": "stable", "max_abs_z": 0.997, "settling_time_s": np.inf,
            "final_hub_angle_error_rad": -0.48, "peak_tip_deflection_m": 0.0326, "energy_j": 0.0546}
    rows = tuple({**base, "sample": i, "arm.tip_mass": 0.1 + 1e-3 * i, "residual_tip_rms_m": 0.3 * (1 + 2.2e-16 * i),
                  "residual_tip_peak_m": 0.4, "peak_torque_nm": (0.1 + 0.2) if i % 2 else 0.3} for i in range(12))
    result = sw.SweepResult(rows=rows, keys=("arm.tip_mass",), design="lqg", kind="monte_carlo",
                            csv_path=tmp_path / "sweep.csv", wall_time_s=1.0, workers=1, scheduler="local",
                            computed=12, compute_s=1.0, compute_cpu_s=1.0, engine_wall_s=1.0)
    path = plot_sweep(result, tmp_path / "sweep.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # every panel's bars hold the 12 samples (settling time: all inf, no bar)
    assert counts and all(c == 12 for c in counts), counts


@pytest.mark.parametrize("design, referee", [("lqg", []), ("lqr", []), ("lqg", ["--nonlinear"])])
def test_one_point_sweep_equals_control(capsys, model, cluster, tmp_path, design, referee):
    code, out, _ = run(capsys, "control", model, "--design", design, "--json", *referee)
    control = json.loads(out)
    code, out, _ = run(capsys, "sweep", model, "--design", design, "--vary", "arm.tip_mass=0:0:1", "--json",
                       "--scheduler", cluster.scheduler_address, "--out", tmp_path, *referee)
    assert code == 0
    summary = json.loads(out)
    assert summary["n_samples"] == 1 and summary["workers"] == 2
    assert summary["referee"] == ("nonlinear" if referee else "linear")
    (row,) = sweep_rows(tmp_path)
    cl = control["closed_loop"]
    # the same computation in another process: equal to round-off
    for key in ("residual_tip_rms_m", "residual_tip_peak_m", "peak_torque_nm", "peak_tip_deflection_m", "energy_j"):
        assert_allclose(row[key], cl[key], rtol=1e-9, err_msg=key)
    assert_allclose(row["final_hub_angle_error_rad"] + 0.5, cl["final_hub_angle_rad"], rtol=1e-9)
    assert_allclose(row["settling_time_s"], np.inf if cl["settling_time_s"] is None else cl["settling_time_s"])
    assert_allclose(row["max_abs_z"], control["max_pole_abs"], rtol=1e-12)
    assert (row["stability"] == "stable") == control["closed_loop_stable"]


def test_stability_boundary_in_payload_matches_bisection(model, cluster, tmp_path):
    arm = load_arm(model)
    spec = dataclasses.replace(arm.controls["lqg"], t_end=0.05)
    setup = sw.make_setup(arm, "lqg", spec=spec)
    vary = sw.parse_vary("arm.tip_mass=0.4:1.2:9")
    result = sw.run_sweep(setup, sw.grid_samples([vary]), tmp_path, scheduler=cluster.scheduler_address,
                          progress=False)
    masses = np.array([r["arm.tip_mass"] for r in result.rows])
    stable = np.array([r["stability"] == "stable" for r in result.rows])
    # one boundary: stable below, unstable above
    k = int(np.argmin(stable))
    assert stable[:k].all() and not stable[k:].any() and 0 < k < masses.size

    # direct search: bisection on the full-order closed-loop eigenvalues, nominal controller
    controller = design_controller(assemble(arm), spec).controller

    def radius(m):
        return np.abs(full_order_poles(assemble(dataclasses.replace(arm, tip_mass=m)), controller)).max()

    lo, hi = 0.4, 1.2
    assert radius(lo) < 1 < radius(hi)
    while hi - lo > 1e-6:
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if radius(mid) < 1 else (lo, mid)
    assert masses[k - 1] <= lo <= masses[k]
    # the grid is 0.4 + 0.1 j (closed form), and the rows' max |z| on either side of the boundary are those of
    # the eigenvalues of the full-order loop built directly (another code path than closed_loop_verdict)
    assert_allclose(masses, 0.4 + 0.1 * np.arange(9), rtol=1e-14)
    for j in (k - 1, k):
        assert_allclose(result.rows[j]["max_abs_z"], radius(masses[j]), rtol=1e-9)


def test_monte_carlo_bit_for_bit_with_1_and_2_workers(capsys, model, cluster, tmp_path):
    argv = ["sweep", model, "--design", "lqg", "--samples", "12", "--seed", "7", "--json",
            "--vary", "arm.tip_mass=uniform:0:0.5", "--vary", "arm.youngs_modulus=normal:2e11:1e10"]
    code, out, _ = run(capsys, *argv, "--workers", "1", "--out", tmp_path / "one")
    assert code == 0 and json.loads(out)["workers"] == 1 and json.loads(out)["scheduler"] == "local"
    code, out, _ = run(capsys, *argv, "--scheduler", cluster.scheduler_address, "--batch-size", "1",
                       "--out", tmp_path / "two")
    assert code == 0 and json.loads(out)["workers"] == 2
    one, two = ((tmp_path / d / "sweep.csv").read_bytes() for d in ("one", "two"))
    assert one == two
    # the draws are the seed's, made up front
    expected = sw.monte_carlo_samples([sw.parse_vary("arm.tip_mass=uniform:0:0.5"),
                                       sw.parse_vary("arm.youngs_modulus=normal:2e11:1e10")], 12, 7)
    assert_array_equal([r["arm.tip_mass"] for r in sweep_rows(tmp_path / "one")],
                       [s["arm.tip_mass"] for s in expected])


def test_resume_computes_only_missing_rows(model, cluster, tmp_path):
    arm = load_arm(model)
    setup = sw.make_setup(arm, "lqr", spec=arm.controls["lqr"])
    samples = sw.grid_samples([sw.parse_vary("arm.hub_inertia=0:0.1:6")])
    full = sw.run_sweep(setup, samples, tmp_path / "full", scheduler=cluster.scheduler_address, progress=False)
    reference = (tmp_path / "full" / "sweep.csv").read_text()
    # an interrupted run: two complete rows and a line cut off mid-write
    lines = reference.splitlines(keepends=True)
    (tmp_path / "cut").mkdir()
    (tmp_path / "cut" / "sweep.csv").write_text("".join([lines[0], lines[3], lines[1], lines[5][:20]]))
    resumed = sw.run_sweep(setup, samples, tmp_path / "cut", scheduler=cluster.scheduler_address, resume=True,
                           progress=False)
    assert resumed.computed == 4 and full.computed == 6
    assert (tmp_path / "cut" / "sweep.csv").read_text() == reference
    again = sw.run_sweep(setup, samples, tmp_path / "cut", resume=True, progress=False)
    assert again.computed == 0 and again.workers == 0  # nothing missing: no cluster started


def test_resume_refuses_another_sweeps_file(model, cluster, tmp_path):
    arm = load_arm(model)
    setup = sw.make_setup(arm, "lqr", spec=arm.controls["lqr"])
    sw.run_sweep(setup, sw.grid_samples([sw.parse_vary("arm.hub_inertia=0:0.1:2")]), tmp_path,
                 scheduler=cluster.scheduler_address, progress=False)
    with pytest.raises(ValueError, match=r"sample 1: arm.hub_inertia = 0.1, this sweep has 0.2 .*another sweep"):
        sw.run_sweep(setup, sw.grid_samples([sw.parse_vary("arm.hub_inertia=0:0.2:2")]), tmp_path,
                     resume=True, progress=False)
    with pytest.raises(ValueError, match=r"columns .*: expected sample,status,reason,arm.tip_mass"
                                         r"|columns .*expected sample, status, reason, arm.tip_mass"):
        sw.run_sweep(setup, [{"arm.tip_mass": 0.0}], tmp_path, resume=True, progress=False)


def test_failed_samples_are_rows_with_the_reason(capsys, model, cluster, tmp_path):
    vary = "damping.modal_ratio=normal:0.001:0.002"
    code, out, _ = run(capsys, "sweep", model, "--design", "lqr", "--samples", "10", "--seed", "3", "--vary", vary,
                       "--scheduler", cluster.scheduler_address, "--json", "--out", tmp_path)
    assert code == 0
    summary = json.loads(out, parse_constant=lambda c: pytest.fail(f"non-strict JSON: {c}"))
    draws = np.array([s["damping.modal_ratio"] for s in sw.monte_carlo_samples([sw.parse_vary(vary)], 10, 3)])
    rows = sweep_rows(tmp_path)
    assert [r["sample"] for r in rows] == list(range(10))
    failed = [r for r in rows if r["status"] == "failed"]
    assert 0 < len(failed) == int(np.sum(draws < 0)) == summary["n_failed"]
    for r in failed:
        assert r["reason"].startswith("ModelFileError: [damping] modal_ratio = -")
        assert r["stability"] is None and r["residual_tip_rms_m"] is None
    assert summary["n_stable"] <= 10 - len(failed)


def test_diverged_sample_is_failed_with_its_verdict(model):
    # the modal-state LQR with a 5-sample measurement delay it was not designed for: |z| = 1.046 per sample;
    # with no effective saturation 15 s of it overflow (1.046^15000), which is a failed row, never numbers.
    # (A payload no longer does it: with the modes' sign convention the LQR reads the same eta_k on the
    # perturbed arm and keeps its margins; before, a flipped mode sign made it |z| = 1.06.)
    arm = load_arm(model)
    setup = sw.make_setup(arm, "lqr", spec=dataclasses.replace(arm.controls["lqr"], t_end=15.0))
    row = sw.evaluate_sample(setup, 4, {"control.delay": 5, "control.torque_max": 1e300})
    assert row["status"] == "failed" and row["reason"].startswith("FloatingPointError: diverged: non-finite")
    assert row["stability"] == "unstable" and row["max_abs_z"] > 1.04 and row["residual_tip_rms_m"] is None


def test_workers_run_one_blas_thread(cluster):
    with Client(cluster.scheduler_address) as client:
        env = client.run(lambda: os.environ.get("OPENBLAS_NUM_THREADS"))
    assert set(env.values()) == {"1"}


def test_killed_worker_loses_no_row(model, cluster, tmp_path):
    arm = load_arm(model)
    spec = dataclasses.replace(arm.controls["lqg"], t_end=2.0)
    setup = sw.make_setup(arm, "lqg", spec=spec)
    samples = sw.grid_samples([sw.parse_vary("arm.tip_mass=0:0.4:16")])
    address = cluster.scheduler_address
    reference = sw.run_sweep(setup, samples, tmp_path / "ref", scheduler=address, batch_size=1, progress=False)
    with Client(address) as client:
        pids = client.run(os.getpid)
    victim = max(pids.values())
    killed = []

    def kill_once(n_rows):
        if not killed:
            os.kill(victim, signal.SIGKILL)
            killed.append(n_rows)

    result = sw.run_sweep(setup, samples, tmp_path / "kill", scheduler=address, batch_size=1, progress=False,
                          on_rows=kill_once)
    assert killed and killed[0] < len(samples)
    assert [r["sample"] for r in result.rows] == list(range(len(samples)))
    assert (tmp_path / "kill" / "sweep.csv").read_bytes() == (tmp_path / "ref" / "sweep.csv").read_bytes()
    assert reference.rows == result.rows
    with Client(address) as client:  # the nanny restarted it: the cluster is whole again for later tests
        client.wait_for_workers(2, timeout=30)


def test_external_scheduler_and_workers(capsys, model, tmp_path):
    dask_cli = Path(sys.executable).with_name("dask")
    # workers without a nanny start twice as fast; then the environment pins BLAS, as a user would
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
           "PYTHONPATH": os.pathsep.join([str(Path(__file__).resolve().parents[1]), os.environ.get("PYTHONPATH", "")])}
    file = tmp_path / "scheduler.json"
    procs = []
    try:
        procs.append(subprocess.Popen([dask_cli, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                                       "--scheduler-file", file], env=env, stdout=subprocess.DEVNULL,
                                      stderr=subprocess.DEVNULL))
        deadline = time.monotonic() + 30
        while not file.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        address = json.loads(file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        for _ in range(2):
            procs.append(subprocess.Popen([dask_cli, "worker", address, "--nthreads", "1", "--host", "127.0.0.1",
                                           "--no-dashboard", "--no-nanny"], env=env, stdout=subprocess.DEVNULL,
                                          stderr=subprocess.DEVNULL))
        with Client(address, timeout=30) as client:
            client.wait_for_workers(2, timeout=60)
        code, out, _ = run(capsys, "sweep", model, "--design", "lqr", "--vary", "arm.tip_mass=0:0.3:4", "--json",
                           "--scheduler", address, "--out", tmp_path / "ext")
        assert code == 0
        summary = json.loads(out)
        assert summary["scheduler"] == address and summary["workers"] == 2 and summary["n_samples"] == 4
        assert [r["sample"] for r in sweep_rows(tmp_path / "ext")] == [0, 1, 2, 3]
        assert all(r["status"] == "ok" for r in sweep_rows(tmp_path / "ext"))
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=10)


def test_unreachable_scheduler_is_one_line(capsys, model, tmp_path):
    with dask.config.set({"distributed.comm.timeouts.connect": "1s"}):
        code, _, err = run(capsys, "sweep", model, "--design", "lqr", "--vary", "arm.tip_mass=0:0.3:2",
                           "--scheduler", "tcp://127.0.0.1:9", "--out", tmp_path)
    assert code == 2 and err.startswith("flexctrl: error: --scheduler 'tcp://127.0.0.1:9': cannot connect")


def test_outputs_png_summary_and_strict_json(capsys, model, cluster, tmp_path):
    code, out, _ = run(capsys, "sweep", model, "--design", "lqg", "--vary", "arm.tip_mass=0:1:3",
                       "--vary", "arm.youngs_modulus=1.8e11:2.2e11:2", "--scheduler", cluster.scheduler_address,
                       "--out", tmp_path)
    assert code == 0 and "worst: sample" in out
    assert (tmp_path / "sweep.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads((tmp_path / "summary.json").read_text(),
                         parse_constant=lambda c: pytest.fail(f"non-strict JSON: {c}"))
    for key in ("n_samples", "n_stable", "stable_fraction", "stable_fraction_ci95", "worst", "wall_time_s",
                "workers", "scheduler"):
        assert key in summary
    rows = sweep_rows(tmp_path)
    z = [r["max_abs_z"] for r in rows]
    assert summary["worst"]["values"]["arm.tip_mass"] == rows[int(np.argmax(z))]["arm.tip_mass"]
    assert summary["n_stable"] == sum(r["stability"] != "unstable" for r in rows)
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())  # no temporary files left


def test_plan_sweep_nominal_row_is_the_plan_replay(capsys, model, cluster, tmp_path):
    code, out, _ = run(capsys, "plan", model, "--angle", "0.5", "--time", "2.5", "--json")
    replay = json.loads(out)["replay"]["plan"]
    # flexctrl plan replays every move until the longest (ZVD: T + one period of mode 1) + 2 s
    omega1 = modal_analysis(assemble(load_arm(model)), method="dense").flexible_omega[0]
    t_end = float(2.5 + 2 * np.pi / omega1 + 2.0)
    code, out, _ = run(capsys, "sweep", model, "--design", "plan", "--angle", "0.5", "--time", "2.5",
                       "--t-end", repr(t_end), "--vary", "arm.tip_mass=0:0:1", "--scheduler",
                       cluster.scheduler_address, "--json", "--out", tmp_path)
    assert code == 0 and json.loads(out)["n_stable"] is None  # an open-loop plan has no loop to judge
    (row,) = sweep_rows(tmp_path)
    # the same Newmark replay (dt = 1e-5, move + 2 s); the residual window may differ by the one
    # sample at t = T (round-off in k dt), which moves the RMS by ~1e-4 relative
    assert_allclose(row["residual_tip_rms_m"], replay["residual_tip_rms_m"], rtol=1e-3)
    assert_allclose(row["residual_tip_peak_m"], replay["residual_tip_peak_m"], rtol=1e-3)
    assert_allclose(row["final_hub_angle_error_rad"] + 0.5, replay["final_hub_angle_rad"], rtol=1e-9)
    assert row["stability"] is None and row["status"] == "ok"


def test_killed_client_then_resume_gives_every_row_once(capsys, model, cluster, tmp_path):
    # the command itself dies (SIGKILL, no clean-up) half-way; --resume finishes the file
    argv = [sys.executable, "-m", "flexctrl.cli", "sweep", str(model), "--design", "lqg", "--t-end", "2",
            "--vary", "arm.tip_mass=0:0.4:12", "--batch-size", "1", "--scheduler", cluster.scheduler_address]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).resolve().parents[1]),
                                                         os.environ.get("PYTHONPATH", "")])}
    csv_path = tmp_path / "cut" / "sweep.csv"
    proc = subprocess.Popen([*argv, "--out", str(tmp_path / "cut")], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None:
            if csv_path.exists() and csv_path.read_text().count("\n") >= 4:  # header + 3 rows
                break
            time.sleep(0.02)
        proc.kill()
    finally:
        proc.wait(timeout=30)
    kept = len(sw.read_rows(csv_path)[1])
    assert 3 <= kept < 12, kept
    code, out, _ = run(capsys, *argv[3:], "--out", tmp_path / "cut", "--resume", "--json")
    assert code == 0 and json.loads(out)["computed"] == 12 - kept
    assert main([*argv[3:], "--out", str(tmp_path / "full"), "--json"]) == 0
    assert csv_path.read_bytes() == (tmp_path / "full" / "sweep.csv").read_bytes()


def test_controller_side_keys_change_the_loop_not_the_design(model):
    # the nominal controller's matrices, run at another period / with a measurement delay: checked
    # against the full-order eigenvalues of that loop built directly
    import control

    arm = load_arm(model)
    spec = dataclasses.replace(arm.controls["lqg"], t_end=0.05)
    setup = sw.make_setup(arm, "lqg", spec=spec)
    nominal = design_controller(assemble(arm), spec).controller
    fe = assemble(arm)
    for values, Ts, delay in (({"control.sample_time": 1.05e-3}, 1.05e-3, 0), ({"control.delay": 2}, 1e-3, 2)):
        row = sw.evaluate_sample(setup, 0, values)
        assert row["status"] == "ok", row["reason"]
        clock = control.ss(nominal.A, nominal.B, nominal.C, nominal.D, Ts, inputs=nominal.input_labels,
                           outputs=nominal.output_labels)
        assert_allclose(row["max_abs_z"], np.abs(full_order_poles(fe, clock, delay=delay)).max(), rtol=1e-12)
    # 1.05 ms is not a multiple of the 0.1 ms step: the step shrinks to divide it (11 steps per sample)
    _, perturbed = sw.perturb(arm, spec, {"control.sample_time": 1.05e-3})
    assert_allclose(perturbed.dt, 1.05e-3 / 11, rtol=1e-15)
    assert sw.perturb(arm, spec, {"control.sample_time": 2e-3})[1].dt == spec.dt


@pytest.mark.parametrize("redesign, verify_damping", [(False, None), (True, None), (True, 1e-3)])
def test_a_sweeps_nominal_row_is_the_move_control_runs(redesign, verify_damping):
    # issue 22's wound-up move (LQR with integral = 1e3, torque_max = 1 N m, 0.5 rad): a sweep's row is the
    # move compare_move runs (with the spec's back-calculation), not the wound-up one; and a redesign is made,
    # as compare_move makes it, on the model file's (undamped) arm and judged on the declared one; 8 elements
    # for speed
    from flexctrl.workflows import compare_move

    arm = dataclasses.replace(load_arm(MODELS / "bazezew_pinpin.toml"), elements=8)
    spec = dataclasses.replace(arm.controls["lqr"], integral=1e3, torque_max=1.0, target=0.5, t_end=4.0,
                               anti_windup=100.0, verify_elements=None, verify_damping=verify_damping, n_modes=4)
    reference = compare_move(assemble(arm), spec).metrics["closed_loop"]
    row = sw.evaluate_sample(sw.make_setup(arm, "lqr", spec=spec, redesign=redesign), 0, {})
    assert row["status"] == "ok", row["reason"]
    for key in ("residual_tip_rms_m", "peak_torque_nm", "peak_tip_deflection_m", "energy_j"):
        assert_allclose(row[key], reference[key], rtol=1e-9, err_msg=key)
    assert_allclose(row["final_hub_angle_error_rad"] + 0.5, reference["final_hub_angle_rad"], rtol=1e-9)


@pytest.mark.parametrize("tip_mass, designed_on", [(0.0, 0.0), (0.07, 0.1), (0.2, 0.3), (0.6, 0.3)])
def test_a_scheduled_sweep_runs_each_samples_own_payloads_design(tip_mass, designed_on):
    # issue 19: a robot knows what it grabbed, not its link's modulus.  Each sample runs the schedule's design
    # of its payload (the nearest grid point), made on the nominal arm with that tip mass: checked against
    # the full-order eigenvalues of that loop built by hand on the judged arm (the declared 0.1 % damping);
    # 8 elements for speed
    from flexctrl.model import Damping

    arm = dataclasses.replace(load_arm(MODELS / "bazezew_pinpin.toml"), elements=8)
    spec = dataclasses.replace(arm.controls["lqg"], schedule=(0.0, 0.1, 0.3), verify_elements=None, t_end=0.05,
                               n_modes=4)
    row = sw.evaluate_sample(sw.make_setup(arm, "lqg", spec=spec), 0,
                             {"arm.tip_mass": tip_mass, "arm.youngs_modulus": 2.1e11})
    assert row["status"] == "ok", row["reason"]
    K = design_controller(assemble(dataclasses.replace(arm, tip_mass=designed_on)), spec).controller
    stiffer = tuple(dataclasses.replace(seg, youngs_modulus=2.1e11) for seg in arm.segments)
    judged = dataclasses.replace(arm, tip_mass=tip_mass, segments=stiffer, damping=Damping(modal_ratio=(1e-3,)))
    assert_allclose(row["max_abs_z"], np.abs(full_order_poles(assemble(judged), K)).max(), rtol=1e-12)


def test_a_linear_grid_has_the_values_as_written():
    # 0:1.2:7 is 0, 0.2, ..., 1.2 in decimal; np.linspace gave 0.39999999999999997 (the review found it in sweep.csv)
    points = sw.parse_vary("arm.tip_mass=0:1.2:7").points()
    assert [repr(float(v)) for v in points] == ["0.0", "0.2", "0.4", "0.6", "0.8", "1.0", "1.2"]


def test_across_sample_times_the_worst_sample_is_the_slowest_decay_in_time():
    # |z| = exp(sigma T): the same decay rate sigma = -1.153 1/s gives a smaller |z| at a longer sample time, so
    # ranking by |z| named the shortest T worst (the review's sample_time sweep); sample 2 decays slowest
    # (sigma -0.5) though its |z| is the smallest
    from flexctrl.sweep_log import METRICS

    rates, times = (-1.153, -1.153, -0.5), (1e-3, 2e-3, 3e-2)
    rows = [{**dict.fromkeys(METRICS, 1e-3), "sample": i, "status": "ok", "stability": "stable",
             "max_abs_z": math.exp(s * T), "control.sample_time": T} for i, (s, T) in enumerate(zip(rates, times))]
    assert min(rows, key=lambda r: r["max_abs_z"])["sample"] == 2
    assert sw.summarize(rows, ["control.sample_time"], "lqr")["worst"]["sample"] == 2
    fixed = [{**r, "arm.tip_mass": 0.1 * r["sample"], "max_abs_z": math.exp(s * 1e-3)} for r, s in zip(rows, rates)]
    assert sw.summarize(fixed, ["arm.tip_mass"], "lqr")["worst"]["sample"] == 2  # one T: the largest |z|
