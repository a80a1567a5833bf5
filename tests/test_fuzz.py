"""Fuzz-style refusals: generated bad model files and command lines all end the same clean way.

Each case asserts what the README promises for a bad request: exit status 2, exactly one line on
stderr and it starts with ``flexctrl: error:``, no traceback, nothing on stdout, nothing in (or beside)
``--out``, and under 5 s.  Most cases call :func:`flexctrl.cli.main` in-process (the module runs in
seconds); a few run the real console entry point in a subprocess.
"""

import os
import subprocess
import sys
import time

import pytest

from flexctrl.cli import main
from conftest import MODELS, PAPER_TOML

PAPER = str(MODELS / "bazezew_pinpin.toml")

POSITIVE = ['"x"', "-1.0", "0.0", "nan", "inf", "-inf", "true", "[1.0]", "1e300", "1e-300"]
NON_NEGATIVE = ['"x"', "-1.0", "nan", "inf", "-inf", "true", "[0.0]", "1e300"]

# (line as in the paper's file, the key's value there, bad values, the command that reads it)
KEYS = [
    ('length = 1.5            # m', "1.5", POSITIVE, "modes"),
    ("youngs_modulus = 2.0e11 # Pa", "2.0e11", POSITIVE, "modes"),
    ("second_moment = 1.0e-10 # m^4", "1.0e-10", POSITIVE, "modes"),
    ("density = 8000.0        # kg/m^3", "8000.0", POSITIVE, "modes"),
    ("area = 1.0e-4           # m^2", "1.0e-4", POSITIVE, "modes"),
    ("hub_inertia = 0.0       # kg m^2, the paper", "0.0", NON_NEGATIVE, "modes"),
    ("tip_mass = 0.0          # kg", "0.0", NON_NEGATIVE, "modes"),
    ("elements = 4\n", "4", ["0", "-3", "2.5", '"4"', "1000000", "100000000000000000000", "true", "[4]"], "modes"),
    ('frame = "chord" ', '"chord"', ['"polar"', "3", "true"], "modes"),
    ("mass_quadrature = 4 ", "4", ["0", "1", "3", "33", "100000", "2.5", '"4"'], "modes"),
    ('t_end = 2.0             # s, "analyzed', "2.0", ["-1.0", "0.0", "nan", '"x"', "1e9"], "simulate"),
    ("dt = 1.0e-4             # s\n", "1.0e-4", ["-1.0", "0.0", "inf", "3.0", "1e-12"], "simulate"),
    ("amplitude = 0.1, duration = 0.5 }", "0.1", ["nan", "inf", '"x"'], "simulate"),
    ("amplitude = 0.1, duration = 0.5 }", "0.5 }", ["-0.5 }", "0.0 }", "nan }"], "simulate"),
]


def key_cases():
    for line, good, bad_values, command in KEYS:
        assert line in PAPER_TOML, line
        for bad in bad_values:
            head, tail = line.rsplit(good, 1) if good in line else (line, "")
            yield pytest.param({line: head + bad + tail}, command, id=f"{line.split('=')[0].strip()}={bad}")


STRUCTURE = [
    ({"[mesh]": "[meshes]"}, "unknown table"),
    ({"[arm]": "[[arm]]"}, "arm as an array of tables"),
    ({"[arm]": "arm = 3\n[not_arm]"}, "arm a number"),
    ({"tip_inertia = 0.0": "tip_inertia = 0.0\ncolour = 1"}, "unknown key"),
    ({"tip_inertia = 0.0": "tip_inertia = 0.0\nlength = 2.0"}, "duplicate key"),
    ({'name = "Bazezew pin-pin arm"': "name = 3"}, "name a number"),
    ({"[mesh]": "[damping]\nmodal_ratio = -0.1\n[mesh]"}, "negative damping"),
    ({"[mesh]": "[damping]\nmodal_ratio = [0.1, nan]\n[mesh]"}, "nan damping"),
    ({"[mesh]": "[damping]\nrayleigh = [0.1]\n[mesh]"}, "rayleigh one number"),
    ({"[mesh]": "[damping]\nrayleigh = 0.1\n[mesh]"}, "rayleigh scalar"),
    ({"[mesh]": "[damping]\nmodal_ratio = 0.1\nrayleigh = [0.0, 1e-4]\n[mesh]"}, "both dampings"),
    ({"[mesh]": "[[segment]]\nlength = 1.0\nsecond_moment = 1e-10\narea = 1e-4\n[mesh]"}, "segments and [arm] area"),
    ({'profile = "bangbang"': 'profile = "square"'}, "unknown torque profile"),
    ({'profile = "bangbang"': 'profile = "table"'}, "table without file"),
    ({"torque = {": "torque = 3\nx = {"}, "torque a number"),
    ({"sensors = \"encoder\"          # hub encoder alone": 'sensors = ["sonar"]'}, "unknown sensor"),
    ({'design = "lqg"': 'design = "pid"'}, "unknown design"),
    ({"noise_std = 1.0e-4": "noise_std = -1.0"}, "negative noise"),
    ({"sample_time = 1.0e-3         # s": "sample_time = 10.0"}, "sample time above t_end"),
    ({"weights = { tip_position = 100.0, modal_energy = 10.0, torque = 1.0 }  #":
      "weights = { tip = 1.0 }  #"}, "unknown weight"),
    ({"[arm]": "[arm\n"}, "not TOML"),
    ({"[arm]": "[arm]]"}, "not TOML either"),
]


@pytest.fixture
def refused(capsys, tmp_path):
    """Run the CLI in-process and check the promise for a refused request."""

    def check(argv, *, with_out=True):
        out = tmp_path / "out"
        argv = [str(a) for a in argv] + (["--out", str(out)] if with_out else [])
        start = time.perf_counter()
        code = main(argv)
        elapsed = time.perf_counter() - start
        stdout, stderr = capsys.readouterr()
        lines = stderr.splitlines()
        assert code == 2, (argv, code, stderr)
        assert len(lines) == 1 and lines[0].startswith("flexctrl: error: "), stderr
        assert "Traceback" not in stderr and "flexctrl-stage" not in stderr
        assert stdout == ""
        assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
        assert elapsed < 5.0, (argv, elapsed)
        return lines[0]

    return check


@pytest.mark.parametrize("replace, command", list(key_cases()))
def test_bad_values_of_every_key(write_model, refused, replace, command):
    path = write_model(replace=replace)
    line = refused([command, path])
    assert str(path) in line  # the file is named


@pytest.mark.parametrize("replace, what", STRUCTURE, ids=[w for _, w in STRUCTURE])
def test_bad_structure(write_model, refused, replace, what):
    path = write_model(replace=replace)
    in_control = any(k in next(iter(replace)) for k in ("sensors", "design", "noise_std", "sample_time", "weights"))
    line = refused(["control", path, "--design", "lqg"] if in_control else ["simulate", path])
    assert str(path) in line


@pytest.mark.parametrize("content", [b"", b"\x00\x01\x02binary\xff\xfe", b"\x89PNG\r\n\x1a\n" + bytes(range(256)),
                                     PAPER_TOML.encode()[:300], PAPER_TOML.encode("utf-16")],
                         ids=["empty", "binary", "png", "truncated", "utf16"])
def test_files_that_are_not_model_files(tmp_path, refused, content):
    path = tmp_path / "arm.toml"
    path.write_bytes(content)
    assert str(path) in refused(["modes", path])


def test_a_torque_table_that_is_not_a_csv(write_model, refused, tmp_path):
    (tmp_path / "torque.csv").write_bytes(b"\xff\xfe\x00garbage")
    path = write_model(replace={'torque = { profile = "bangbang", amplitude = 0.1, duration = 0.5 }':
                                'torque = { profile = "table", file = "torque.csv" }'})
    assert "torque.csv" in refused(["simulate", path])


CLI = [
    ["modes", "/nonexistent/arm.toml"],
    ["modes", MODELS],
    ["modes", PAPER, "--elements", "0"],
    ["modes", PAPER, "--elements", "x"],
    ["modes", PAPER, "--elements", "1000000"],
    ["modes", PAPER, "--n-modes", "9"],
    ["modes", PAPER, "--n-modes", "-1"],
    ["modes", PAPER, "--bogus"],
    ["simulate", PAPER, "--dt", "nan"],
    ["simulate", PAPER, "--dt", "-1"],
    ["simulate", PAPER, "--dt", "0"],
    ["simulate", PAPER, "--dt", "1e-12"],
    ["simulate", PAPER, "--t-end", "inf"],
    ["simulate", PAPER, "--t-end", "1e9"],
    ["simulate", PAPER, "--dt", "5"],
    ["simulate", PAPER, "--scenario", "nope"],
    ["bode", PAPER, "--output", "nope"],
    ["bode", PAPER, "--output", "hub_angle", "--n-modes", "10000"],
    ["pzmap", PAPER, "--output", "tip_position", "--n-modes", "9"],
    ["pzmap", PAPER],
    ["control", PAPER],
    ["control", PAPER, "--design", "pid"],
    ["control", PAPER, "--design", "lqr", "--spec", "nope"],
    ["control", PAPER, "--design", "lqr", "--target", "nan"],
    ["control", PAPER, "--design", "lqr", "--target", "inf"],
    ["control", PAPER, "--design", "lqr", "--target", "1e9"],
    ["control", PAPER, "--design", "lqr", "--torque-max", "0"],
    ["control", PAPER, "--design", "lqr", "--torque-max", "1e-300"],
    ["control", PAPER, "--design", "lqr", "--t-end", "1e5"],
    ["control", PAPER, "--design", "lqr", "--t-end", "0.5"],
    ["control", PAPER, "--design", "lqr", "--sample-time", "7"],
    ["control", PAPER, "--design", "lqr", "--n-modes", "10000"],
    ["control", PAPER, "--design", "lqg", "--sensors", "sonar"],
    ["plan", PAPER, "--angle", "0.5"],
    ["plan", PAPER, "--angle", "nan", "--time", "2.5"],
    ["plan", PAPER, "--angle", "0.5", "--time", "1e5"],
    ["plan", PAPER, "--angle", "1e9", "--min-time"],
    ["plan", PAPER, "--angle", "0.5", "--time", "2.5", "--intervals", "1"],
    ["plan", PAPER, "--angle", "0.5", "--time", "2.5", "--intervals", "17"],
    ["plan", PAPER, "--angle", "0.5", "--time", "2.5", "--intervals", "1000000"],
    ["plan", PAPER, "--angle", "0.5", "--time", "2.5", "--n-modes", "10000"],
    ["plan", PAPER, "--angle", "0.5", "--time", "2.5", "--torque-max", "-1"],
    ["plan", PAPER, "--angle", "0.5", "--time", "2.5", "--min-time"],
    ["frobnicate"],
    [],
]


@pytest.mark.parametrize("argv", CLI, ids=[" ".join(str(a) for a in c).replace(PAPER, "PAPER") for c in CLI])
def test_bad_command_lines(refused, argv):
    with_out = bool(argv) and argv[0] in ("modes", "simulate", "bode", "pzmap", "control", "plan") and "--bogus" not in argv
    refused(argv, with_out=with_out)


def test_out_that_cannot_be_written_names_it(refused, tmp_path):
    line = refused(["modes", PAPER, "--out", "/proc/x"], with_out=False)
    assert line.startswith("flexctrl: error: --out /proc/x: cannot write there")


@pytest.mark.parametrize("argv", [
    ["modes", "{bad}"],
    ["simulate", PAPER, "--dt", "1e-12", "--out", "{out}"],
    ["control", PAPER, "--design", "lqr", "--target", "1e9", "--out", "{out}"],
    ["plan", PAPER, "--angle", "0.5", "--time", "2.5", "--intervals", "5", "--out", "{out}"],
])
def test_real_processes(write_model, tmp_path, argv):
    bad = write_model(replace={"elements = 4\n": "elements = 1000000\n"})
    out = tmp_path / "out"
    argv = [a.format(bad=bad, out=out) for a in argv]
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "flexctrl.cli", *argv], capture_output=True, text=True, timeout=30,
                          env={**os.environ, "PYTHONPATH": str(MODELS.parent)})
    elapsed = time.perf_counter() - start
    lines = proc.stderr.splitlines()
    assert proc.returncode == 2 and proc.stdout == ""
    assert len(lines) == 1 and lines[0].startswith("flexctrl: error: ") and "Traceback" not in proc.stderr
    assert not out.exists()
    assert elapsed < 5.0, elapsed
