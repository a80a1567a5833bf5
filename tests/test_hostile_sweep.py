"""Hostile input to the sweep surfaces: every refusal is one line naming the option, fast, and starts nothing.

Generated cases over the ``--vary`` grammar (garbage, huge, negative, NaN,
overflowing values, bad keys), sample counts, seeds, worker counts, scheduler
addresses, resume files with garbage rows, and malformed samples given to the
API; a few through ``flexctrl.cli.main`` (exit 2 and one line
``flexctrl: error: ...`` naming the option; exit 3 would be an internal error,
a bug).  Nothing here computes a sample: refusals come before any file or
process (the folder given as ``out`` must not exist afterwards).
"""

import math
import re
import time

import dask
import numpy as np
import pytest

import flexctrl.sweep as sw
from flexctrl.cli import main
from flexctrl.errors import RequestError
from flexctrl.model import load_arm
from flexctrl.sweep_cluster import check_scheduler, max_workers
from flexctrl.sweep_log import RowLog, sweep_columns, sweep_row_problem
from test_sweep import ARM_TABLES, CONTROLS


def one_line(exc) -> str:
    text = str(exc.value)
    assert "\n" not in text and len(text) < 600, text[:600]
    return text


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    path = tmp_path_factory.mktemp("hostile_model") / "arm.toml"
    path.write_text(ARM_TABLES + CONTROLS)
    return path


@pytest.fixture(scope="module")
def setup(model):
    arm = load_arm(model)
    return sw.make_setup(arm, "lqr", spec=arm.controls["lqr"])


# -- the --vary grammar ------------------------------------------------------------------------

@pytest.mark.parametrize("spec, match", [
    ("", r"expected KEY=LO:HI:N"),
    ("=", r"expected KEY=LO:HI:N"),
    ("=0:1:3", r"expected KEY=LO:HI:N"),
    ("arm.tip_mass=", r"expected KEY=LO:HI:N"),
    ("arm.tip_mass=::", r"LO = '': expected a number"),
    ("arm.tip_mass=0:1:3:log:x", r"expected KEY=LO:HI:N"),
    ("arm.tip_mass=0:1:3:LOG", r"expected KEY=LO:HI:N"),
    ("ARM.TIP_MASS=0:1:3", r"unknown key 'ARM.TIP_MASS'"),
    ("arm.tip_mass.x=0:1:3", r"unknown key"),
    ("arm.=0:1:3", r"unknown key 'arm.'"),
    ("arm.tip_mass=0:1:1e9", r"N = '1e9': expected a whole number"),
    ("arm.tip_mass=0:1:-3", r"N = -3: expected a whole number of points >= 1"),
    ("arm.tip_mass=0:1:" + "9" * 30, r"N = 1e\+30: expected at most 1000000 points \(the sample limit"),
    ("arm.tip_mass=0:1:1000001", r"N = 1e\+06: expected at most 1000000 points"),
    ("arm.tip_mass=inf:1:3", r"LO = 'inf': expected a finite number"),
    ("arm.tip_mass=0:1e999:3", r"HI = '1e999': expected a finite number"),
    ("arm.tip_mass=nan:nan:3", r"LO = 'nan': expected a finite number"),
    ("arm.tip_mass=-1e308:1e308:3", r"HI - LO overflows"),
    ("arm.tip_mass=uniform:-1e308:1e308", r"HI - LO overflows"),
    ("arm.tip_mass=normal:1e308:1e307", r"\|MEAN\| \+ 40 STD finite"),
    ("arm.tip_mass=normal:0:-0.0001", r"STD = -0.0001: expected a standard deviation >= 0"),
    ("arm.tip_mass=normal:0:nan", r"STD = 'nan': expected a finite number"),
    ("arm.tip_mass=uniform:1", r"expected arm.tip_mass=uniform:LO:HI"),
    ("arm.tip_mass=lognormal:0:1", r"LO = 'lognormal': expected a number"),
    ("arm.tip_mass=1e-300:1e300:3:log", None),  # accepted: a geometric grid over 600 decades is finite
    ("mesh.elements=normal:8:1", r"mesh.elements takes whole numbers: expected a grid"),
    ("mesh.elements=4:5:3", r"takes whole numbers: expected LO, HI and N that give whole-number points"),
    ("mesh.elements=4:5:900000", r"\(got 4, 4, .*, \.\.\.\)$"),  # shown points capped
    ("arm.tip_mass=0:1:3\x00", r"N = '3\\x00': expected a whole number"),
    ("x" * 1_000_000, r"expected KEY=LO:HI:N"),  # a 1 MB spec: the message stays one short line
])
def test_vary_grammar(spec, match):
    if match is None:
        vary = sw.parse_vary(spec)
        assert np.all(np.isfinite(vary.points()))
        return
    with pytest.raises(RequestError, match=match) as exc:
        sw.parse_vary(spec)
    assert one_line(exc).startswith("--vary ")


@pytest.mark.parametrize("spec", [None, 3, 1.5, b"arm.tip_mass=0:1:3", ["arm.tip_mass=0:1:3"]])
def test_vary_not_a_string(spec):
    with pytest.raises(RequestError, match=r"^--vary .*: expected a string") as exc:
        sw.parse_vary(spec)
    one_line(exc)


@pytest.mark.parametrize("ns", [(1000, 1000, 2), (10**6, 10**6), (10**3,) * 6, (4,) * 11])
def test_huge_grid_refused_from_its_counts_fast(model, ns):
    # the product of the N's is refused before a point is made or checked (grid_samples would need
    # prod(N) dicts; check_varies used to perturb every point first: 17 us each, 34 s for 2 x 1e6)
    arm = load_arm(model)
    keys = ["arm.tip_mass", "arm.hub_inertia", "arm.tip_inertia", "arm.density", "arm.youngs_modulus", "arm.area",
            "control.torque_max", "control.noise_std", "damping.modal_ratio", "arm.length", "arm.second_moment"]
    varies = [sw.Vary(key, "linear", 0.1, 0.2, n) for key, n in zip(keys, ns)]
    total = re.escape(f"{math.prod(ns):.3g}")
    start = time.process_time()  # CPU time: a busy box must not fail a refusal
    with pytest.raises(RequestError, match=rf"^sweep: grid {' x '.join(map(str, ns))} = {total} samples: "
                                           r"expected at most 1000000") as exc:
        sw.check_varies(arm, arm.controls["lqr"], varies)
    assert time.process_time() - start < 0.1  # s of CPU
    one_line(exc)


# -- samples and seeds ---------------------------------------------------------------------------

UNIFORM = [sw.parse_vary("arm.tip_mass=uniform:0:1")]


@pytest.mark.parametrize("seed", [-1, -(2**70), 1.5, "3", True, None, np.float64(2.0)])
def test_seed_is_named(seed):
    with pytest.raises(RequestError, match=r"^seed = .*: expected a whole number >= 0 \(the Monte Carlo seed, "
                                           r"--seed\)$") as exc:
        sw.monte_carlo_samples(UNIFORM, 3, seed)
    one_line(exc)


def test_large_seed_and_numpy_integers_are_seeds():
    # numpy's default_rng takes any non-negative integer; the same seed gives the same draws
    assert sw.monte_carlo_samples(UNIFORM, 2, 2**100) == sw.monte_carlo_samples(UNIFORM, 2, 2**100)
    assert sw.monte_carlo_samples(UNIFORM, 2, np.int64(7)) == sw.monte_carlo_samples(UNIFORM, 2, 7)


@pytest.mark.parametrize("n, match", [(0, r"samples = 0"), (-5, r"samples = -5"), (2.0, r"samples = 2.0"),
                                      (True, r"samples = True"), (10**6 + 1, r"--samples = 1e\+06 samples")])
def test_sample_count_refused(n, match):
    with pytest.raises(RequestError, match=match) as exc:
        sw.monte_carlo_samples(UNIFORM, n, 0)
    one_line(exc)


@pytest.mark.parametrize("samples, match", [
    ([], r"samples = \[\]: expected at least one sample"),
    ([{}], r"samples\[0\]: keys \(\): expected one or more of arm.length"),
    ([{"bogus": 1.0}], r"samples\[0\]: keys \('bogus',\)"),
    ([{"status": 1.0}], r"samples\[0\]: keys \('status',\)"),
    ([{"arm.tip_mass": math.nan}], r"samples\[0\]\['arm.tip_mass'\] = nan: expected a finite number"),
    ([{"arm.tip_mass": math.inf}], r"= inf: expected a finite number"),
    ([{"arm.tip_mass": "0.1"}], r"= '0.1': expected a finite number"),
    ([{"arm.tip_mass": True}], r"= True: expected a finite number"),
    ([{"arm.tip_mass": 0.1}, {"arm.hub_inertia": 0.1}], r"samples\[1\]: keys \('arm.hub_inertia',\): expected"),
])
def test_malformed_samples_refused_before_anything(setup, tmp_path, samples, match):
    out = tmp_path / "never"
    with pytest.raises(RequestError, match=match) as exc:
        sw.run_sweep(setup, samples, out, progress=False)
    one_line(exc)
    assert not out.exists()


# -- workers and schedulers ----------------------------------------------------------------------

ONE = [{"arm.tip_mass": 0.0}]


@pytest.mark.parametrize("workers", [0, -1, 1000, 10**9, 1.5, True, "2", max_workers() + 1])
def test_workers_capped_and_named(setup, tmp_path, workers):
    out = tmp_path / "never"
    with pytest.raises(RequestError, match=r"^--workers = .*: expected a whole number of local worker processes "
                                           rf">= 1 and <= {max_workers()} \(4 per core") as exc:
        sw.run_sweep(setup, ONE, out, workers=workers, progress=False)
    one_line(exc)
    assert not out.exists()


@pytest.mark.parametrize("batch_size", [0, -3, 2.5, "4"])
def test_batch_size_named(setup, tmp_path, batch_size):
    with pytest.raises(RequestError, match=r"^--batch-size = .*: expected a whole number of samples"):
        sw.run_sweep(setup, ONE, tmp_path / "never", batch_size=batch_size, progress=False)
    assert not (tmp_path / "never").exists()


@pytest.mark.parametrize("address", [
    "http://127.0.0.1:8786", "https://example.org:443", "udp://127.0.0.1:1", "ws://h:1", "garbage", "", "tcp://",
    "tcp://host", "tcp://:8786", "tcp://host:0", "tcp://host:65536", "tcp://host:99999999999", "tcp://ho st:1",
    "tcp://127.0.0.1:abc", "tcp://127.0.0.1:８７８６", "tcp://[::1:1", "tcp://host/path:1", 42, None.__class__,
    "tcp://" + "a" * 300 + ":1",
])
def test_scheduler_form_refused_naming_the_option(setup, tmp_path, address):
    out = tmp_path / "never"
    start = time.perf_counter()
    with pytest.raises(RequestError, match=r"^--scheduler .*: expected tcp://HOST:PORT or tls://HOST:PORT") as exc:
        sw.run_sweep(setup, ONE, out, scheduler=address, progress=False)
    assert time.perf_counter() - start < 0.5  # refused by its form: nothing connects
    one_line(exc)
    assert not out.exists()


@pytest.mark.parametrize("address, expected", [
    ("tcp://127.0.0.1:8786", "tcp://127.0.0.1:8786"), ("127.0.0.1:8786", "tcp://127.0.0.1:8786"),
    ("tls://scheduler.example.org:8786", "tls://scheduler.example.org:8786"), ("tcp://[::1]:8786", "tcp://[::1]:8786"),
    ("inproc://10.0.0.1/1234/1", "inproc://10.0.0.1/1234/1"),
])
def test_scheduler_forms_accepted(address, expected):
    assert check_scheduler(address) == expected


def test_unreachable_scheduler_is_named_within_the_timeout(setup, tmp_path):
    out = tmp_path / "never"
    start = time.perf_counter()
    with dask.config.set({"distributed.comm.timeouts.connect": "0.3s"}):
        with pytest.raises(RequestError, match=r"^--scheduler 'tcp://127.0.0.1:1': cannot connect within 0.3 s") as exc:
            sw.run_sweep(setup, ONE, out, scheduler="tcp://127.0.0.1:1", progress=False)
    assert time.perf_counter() - start < 5
    one_line(exc)
    assert not out.exists()


def test_out_that_is_a_file_is_refused_before_anything(setup, tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(RequestError, match=r"^--out .*file: exists and is not a folder"):
        sw.run_sweep(setup, ONE, tmp_path / "file", progress=False)
    assert (tmp_path / "file").read_text() == "x"


# -- resumed rows ----------------------------------------------------------------------------------

COLUMNS = sweep_columns(["arm.tip_mass"])
GOOD = {"sample": "0", "status": "ok", "reason": "", "arm.tip_mass": "0.0", "stability": "stable",
        "max_abs_z": "0.997", "residual_tip_rms_m": "0.75", "residual_tip_peak_m": "0.75", "settling_time_s": "inf",
        "peak_torque_nm": "1.0", "final_hub_angle_error_rad": "-0.48", "peak_tip_deflection_m": "0.03",
        "energy_j": "0.06"}


@pytest.mark.parametrize("changes, problem", [
    ({}, None),
    ({"stability": "marginal", "max_abs_z": "1.0"}, None),
    ({"stability": "unstable", "max_abs_z": "1.2"}, None),
    ({"status": "failed", "reason": "FloatingPointError: diverged", **dict.fromkeys(
        ["residual_tip_rms_m", "residual_tip_peak_m", "settling_time_s", "peak_torque_nm",
         "final_hub_angle_error_rad", "peak_tip_deflection_m", "energy_j"], "")}, None),
    ({"status": "OK"}, r"status = 'OK': expected one of ok, failed"),
    ({"status": ""}, r"status = ''"),
    ({"stability": "banana"}, r"stability = 'banana': expected one of stable, marginal, unstable or empty"),
    ({"stability": "Stable"}, r"stability = 'Stable'"),
    ({"max_abs_z": "nan"}, r"max_abs_z = nan: expected a finite number >= 0"),
    ({"max_abs_z": "inf"}, r"max_abs_z = inf"),
    ({"residual_tip_rms_m": "-1e-3"}, r"residual_tip_rms_m = -0.001: expected a finite number >= 0"),
    ({"energy_j": "-inf"}, r"energy_j = -inf"),
    ({"final_hub_angle_error_rad": "nan"}, r"final_hub_angle_error_rad = nan: expected a finite number$"),
    ({"settling_time_s": "-inf"}, r"settling_time_s = -inf"),
    ({"max_abs_z": "5.0"}, r"'stable' with max_abs_z = 5.0: expected max_abs_z < 1"),
    ({"max_abs_z": ""}, r"stability and max_abs_z: expected both or neither"),
    ({"peak_torque_nm": ""}, r"status = 'ok': expected every move metric"),
    ({"reason": "because"}, r"status = 'ok' with a reason"),
    ({"status": "failed"}, r"status = 'failed': expected its reason and no move metrics"),
])
def test_resumed_row_validation(tmp_path, changes, problem):
    # a row is kept only if flexctrl could have written it; a refused one is dropped (recomputed), never counted
    row = {**GOOD, **changes}
    path = tmp_path / "sweep.csv"
    path.write_text(",".join(COLUMNS) + "\n" + ",".join(row[c] for c in COLUMNS) + "\n")
    log = RowLog(path, COLUMNS, [{"arm.tip_mass": 0.0}], resume=True, check=sweep_row_problem)
    if problem is None:
        assert list(log.rows) == [0] and log.dropped == []
    else:
        assert log.rows == {} and len(log.dropped) == 1
        line, reason = log.dropped[0]
        assert line == 2 and re.search(problem, reason), reason
    assert path.read_text().count("\n") == 2  # nothing rewritten before a new row arrives


@pytest.mark.parametrize("body, match", [
    (b"\xff\xfe garbage\n", r"row 2: not UTF-8 text"),
    (("0," + '"' + "x" * 200_000 + '"\n').encode(), r"row 2: field larger than field limit"),
])
def test_resume_file_that_is_not_ours_is_one_line(setup, tmp_path, body, match):
    path = tmp_path / "sweep.csv"
    path.write_bytes((",".join(COLUMNS) + "\n").encode() + body)
    with pytest.raises(RequestError, match=match) as exc:
        sw.run_sweep(setup, ONE, tmp_path, resume=True, progress=False)
    assert one_line(exc).startswith(str(path))


@pytest.mark.parametrize("line, match", [
    ("5,ok,,0.0" + "," * 9, r"sample 5: expected ids 0..0"),
    ("-1,ok,,0.0" + "," * 9, r"sample -1: expected ids 0..0"),
    ("9" * 40 + ",ok,,0.0" + "," * 9, r"sample 9{20}: expected ids"),
])
def test_resume_ids_of_another_sweep(setup, tmp_path, line, match):
    path = tmp_path / "sweep.csv"
    path.write_text(",".join(COLUMNS) + "\n" + line + "\n")
    with pytest.raises(RequestError, match=match) as exc:
        sw.run_sweep(setup, ONE, tmp_path, resume=True, progress=False)
    one_line(exc)


# -- the command line ------------------------------------------------------------------------------

@pytest.mark.parametrize("argv, match", [
    (["--vary", "arm.tip_mass=uniform:0:1", "--samples", "3", "--seed", "-1"], r"--seed\)"),
    (["--vary", "arm.tip_mass=0:1:2", "--workers", "100000"], r"^--workers = 100000: expected"),
    (["--vary", "arm.tip_mass=0:1:2", "--scheduler", "http://127.0.0.1:8786"], r"^--scheduler 'http://"),
    (["--vary", "arm.tip_mass=0:1:99999999"], r"^--vary .*: N = 1e\+08: expected at most 1000000 points"),
    (["--vary", "arm.tip_mass=0:1:1000", "--vary", "arm.hub_inertia=0:1:1000", "--vary", "arm.tip_inertia=0:1:2"],
     r"^sweep: grid 1000 x 1000 x 2 = 2e\+06 samples: expected at most 1000000"),
    (["--vary", "arm.tip_mass=normal:1e308:1e307", "--samples", "2"], r"^--vary .*overflow"),
])
def test_cli_refusals_exit_2_one_line(capsys, model, tmp_path, argv, match):
    out = tmp_path / "never"
    start = time.perf_counter()
    code = main(["sweep", str(model), "--design", "lqr", "--elements", "4", "--out", str(out), *argv])
    _, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert code == 2, err  # 3 would be an internal error
    assert len(lines) == 1 and lines[0].startswith("flexctrl: error: "), err
    assert re.search(match, lines[0][len("flexctrl: error: "):]), lines[0]
    assert "out of memory" not in lines[0] and time.perf_counter() - start < 5
    assert not out.exists()
