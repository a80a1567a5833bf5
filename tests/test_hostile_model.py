"""Hostile model files: generated mutations of the bundled paper's model, each refused in one line or loaded.

Every case is one file written from ``models/bazezew_pinpin.toml`` with one mutation (a wrong type, NaN
or inf, a huge or negative number, deep nesting, a huge string or key, a duplicate table, an unknown key,
a data-file path that leads outside the model's folder or to something that is not a regular file, ...)
and asserts what ``load_arm`` promises: either the model loads (the input is valid) or a
:class:`~flexctrl.RequestError` is raised whose message is one short line naming the file and the key
(or the file alone, for a file that is not TOML at all); never another exception type, and never a hang
(an alarm interrupts a blocked call after 5 s, and each case must finish in 2 s).
"""

import os
import re
import signal
import time
import tomllib

import pytest

import flexctrl as fc
from flexctrl import limits
from conftest import MODELS, PAPER_TOML

#: Longest message a refusal may have: it names file and key, never repeats a huge value.
MAX_MESSAGE = 500


def set_value(text: str, table: str, key: str, value: str) -> str:
    """``text`` with ``key = ...`` of ``[table]`` set to ``value`` (the key is added if the table lacks it)."""
    head = f"[{table}]\n"
    start = text.index(head) + len(head)
    end = text.find("\n[", start)
    end = len(text) if end < 0 else end + 1
    section = text[start:end]
    line = re.compile(rf"^{re.escape(key)}\s*=.*$", re.M)
    if line.search(section):
        section = line.sub(lambda _: f"{key} = {value}", section, count=1)
    else:
        section = f"{key} = {value}\n" + section
    return text[:start] + section + text[end:]


BIG_INT = "9" * 400
#: Refused for every scalar key: not a number, not finite, or beyond float64.
NEVER = ['"1.5"', "true", "[1.0]", "{ v = 1.0 }", "1979-05-27", "12:00:00", "nan", "inf", "-inf", "1e400",
         BIG_INT, "-" + BIG_INT]
#: (table, key, kind); kinds: "pos" > 0, "nonneg" >= 0, "real" finite, "int" an integer >= 1 within a limit
SCALARS = [
    ("arm", "length", "pos"), ("arm", "youngs_modulus", "pos"), ("arm", "second_moment", "pos"),
    ("arm", "density", "pos"), ("arm", "area", "pos"), ("arm", "hub_inertia", "nonneg"),
    ("arm", "tip_mass", "nonneg"), ("arm", "tip_inertia", "nonneg"),
    ("mesh", "elements", "int"), ("mesh", "mass_quadrature", "int"),
    ("scenario.paper", "t_end", "pos"), ("scenario.paper", "dt", "pos"),
    ("control.lqg", "sample_time", "pos"), ("control.lqg", "target", "real"), ("control.lqg", "t_end", "pos"),
    ("control.lqg", "torque_max", "pos"), ("control.lqg", "process_noise", "pos"),
    ("control.lqg", "verify_elements", "int"), ("control.lqg", "delay", "int0"),
]
#: Values refused or accepted by kind (beyond NEVER).
BY_KIND = {
    "pos": {"-1.0": False, "0.0": False, "-0.0": False},
    "nonneg": {"-1.0": False, "0.0": True, "-0.0": True},
    "real": {"-1.0": True, "0.0": True, "1e300": True},
    "int": {"0": False, "-3": False, "2.5": False, "4.0": False},
    "int0": {"0": True, "-1": False, "2.5": False, BIG_INT: True},  # a delay beyond the run is no measurement
}


def scalar_cases():
    for table, key, kind in SCALARS:
        values = {v: False for v in NEVER} | BY_KIND[kind]
        for value, loads in values.items():
            label = value if len(value) < 20 else f"{value[:6]}...({len(value)})"
            yield pytest.param(table, key, value, loads, id=f"{table}.{key}={label}")


@pytest.fixture
def no_hang():
    """Interrupt a call blocked for 5 s (a FIFO opened for reading blocks until a writer comes)."""
    def alarm(signum, frame):
        raise TimeoutError("blocked for 5 s")

    previous = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, 5.0)
    yield
    signal.setitimer(signal.ITIMER_REAL, 0.0)
    signal.signal(signal.SIGALRM, previous)


def outcome(path, *names):
    """Load ``path``; return the arm, or check the refusal names the file and one of ``names`` in one line."""
    start = time.process_time()  # CPU time: a busy box must not fail a refusal
    try:
        arm = fc.load_arm(path)
    except fc.RequestError as exc:
        message = str(exc)
        assert isinstance(exc, fc.ModelFileError), type(exc)
        assert "\n" not in message and len(message) <= MAX_MESSAGE, message[:MAX_MESSAGE]
        assert message.startswith(f"{path}: "), message
        assert not names or any(n in message for n in names), (names, message)
        arm = None
    assert time.process_time() - start < 2.0  # s of CPU
    return arm


@pytest.mark.parametrize("table, key, value, loads", list(scalar_cases()))
def test_a_scalar_key_with_a_hostile_value(tmp_path, no_hang, table, key, value, loads):
    path = tmp_path / "arm.toml"
    path.write_text(set_value(PAPER_TOML, table, key, value))
    arm = outcome(path, f"{key} ")
    assert (arm is not None) == loads


STRUCTURE = {
    # (mutation of the paper's text, what the message must name); None: the model loads
    "duplicate table": (lambda t: t + "\n[arm]\nname = 'again'\n", "not a valid TOML file"),
    "duplicate key": (lambda t: set_value(t, "arm", "name", '"a"\nname = "b"'), "not a valid TOML file"),
    "arm array of tables": (lambda t: t.replace("[arm]", "[[arm]]"), "arm = "),
    "arm a number": (lambda t: "arm = 3\n" + t[t.index("[mesh]"):], "arm = 3: expected a table [arm]"),
    "unknown table": (lambda t: t + "\n[colour]\nred = 1\n", "unknown table [colour]"),
    "unknown key": (lambda t: set_value(t, "mesh", "colour", "1"), "unknown key 'colour'"),
    "unknown key, long": (lambda t: set_value(t, "mesh", "c" * 150, "1"), "unknown key"),
    "key over 200 characters": (lambda t: set_value(t, "mesh", "c" * 201, "1"), "201 characters"),
    "scenario name over 200": (lambda t: t.replace("[scenario.paper]", f"[scenario.{'p' * 5000}]"), "scenario."),
    "key with a newline": (lambda t: t.replace("[scenario.paper]", '[scenario."a\\nb"]'), "control characters"),
    "name 201 characters": (lambda t: set_value(t, "arm", "name", f'"{"n" * 201}"'), "[arm] name"),
    "name 100000 characters": (lambda t: set_value(t, "arm", "name", f'"{"n" * 100_000}"'), "arm.name"),
    "name a table": (lambda t: set_value(t, "arm", "name", "{ first = 'a' }"), "[arm] name"),
    "frame 4000 characters": (lambda t: set_value(t, "mesh", "frame", f'"{"f" * 4000}"'), "frame = "),
    "deep arrays": (lambda t: t + "\nx = " + "[" * 100_000 + "]" * 100_000 + "\n", "nested too deeply"),
    "deep inline tables": (lambda t: t + "\nx = " + "{a=" * 50_000 + "1" + "}" * 50_000 + "\n", "nested too deeply"),
    "deep in [arm]": (lambda t: set_value(t, "arm", "name", "[" * 300 + "]" * 300), "arm.name"),
    "nested 9 in a table": (lambda t: set_value(t, "control.lqg", "weights", "[" * 7 + "]" * 7), "nested 9"),
    "dotted key 100000 parts": (lambda t: t.replace("[arm]\n", "[arm]\n" + "q." * 100_000 + "z = 1\n"),
                                "dotted key"),
    "dotted table header": (lambda t: t + "\n[" + "q." * 50_000 + "z]\n", "dotted key"),
    "segment a table": (lambda t: t + "\n[segment]\nlength = 1.0\n", "segment = "),
    "segments that do not add up": (lambda t: t.replace("second_moment = 1.0e-10 # m^4\n", "").replace(
        "area = 1.0e-4           # m^2\n", "") + "\n[[segment]]\nlength = 1.0\nsecond_moment = 1e-10\narea = 1e-4\n",
        "lengths add up to 1.0 m"),
    "a segment with NaN": (lambda t: t.replace("second_moment = 1.0e-10 # m^4\n", "").replace(
        "area = 1.0e-4           # m^2\n", "") + "\n[[segment]]\nlength = 1.5\nsecond_moment = nan\narea = 1e-4\n",
        "second_moment = nan"),
    "2000 segments": (lambda t: t.replace("second_moment = 1.0e-10 # m^4\n", "").replace(
        "area = 1.0e-4           # m^2\n", "").replace("elements = 4", "elements = 2000")
        + "\n[[segment]]\nlength = 7.5e-4\nsecond_moment = 1e-10\narea = 1e-4\n" * 2000, None),
    "modal ratios: 10000": (lambda t: t + "\n[damping]\nmodal_ratio = [" + "0.01, " * 10_000 + "]\n", None),
    "modal ratio NaN in a list": (lambda t: t + "\n[damping]\nmodal_ratio = [0.1, nan]\n", "modal_ratio = nan"),
    "rayleigh of three": (lambda t: t + "\n[damping]\nrayleigh = [0.1, 0.2, 0.3]\n", "rayleigh = "),
    "rayleigh strings": (lambda t: t + "\n[damping]\nrayleigh = ['a', 'b']\n", "rayleigh = 'a'"),
    "sensors a table": (lambda t: set_value(t, "control.lqg", "sensors", "{ a = 1 }"), "sensors = "),
    "sensors numbers": (lambda t: set_value(t, "control.lqg", "sensors", "[1, 2]"), "sensors = "),
    "weights a list": (lambda t: set_value(t, "control.lqg", "weights", "[1.0]"), "weights = "),
    "weight negative": (lambda t: set_value(t, "control.lqg", "weights", "{ tip_position = -1.0 }"),
                        "weights.tip_position = -1.0"),
    "weight unknown": (lambda t: set_value(t, "control.lqg", "weights", "{ elbow = 1.0 }"), "weights: unknown key"),
    "roll_off order 9": (lambda t: set_value(t, "control.lqg", "roll_off", "{ frequency = 100.0, order = 9 }"),
                         "roll_off.order = 9"),
    "roll_off order true": (lambda t: set_value(t, "control.lqg", "roll_off", "{ frequency = 100.0, order = true }"),
                            "roll_off.order = True"),
    "roll_off frequency huge int": (lambda t: set_value(t, "control.lqg", "roll_off", f"{{ frequency = {BIG_INT} }}"),
                                    "roll_off.frequency = an integer of 400 digits"),
    "design a list": (lambda t: set_value(t, "control.lqg", "design", '["lqg"]'), "design = "),
    "n_modes huge": (lambda t: set_value(t, "control.lqg", "n_modes", BIG_INT), None),  # checked against the mesh
    "torque profile unknown": (lambda t: t.replace('profile = "bangbang"', 'profile = "' + "s" * 3000 + '"'),
                               "torque.profile = "),
    "torque amplitude huge int": (lambda t: t.replace("amplitude = 0.1", f"amplitude = {BIG_INT}"),
                                  "torque amplitude = an integer of 400 digits"),
    "torque a string": (lambda t: t.replace('torque = { profile = "bangbang", amplitude = 0.1, duration = 0.5 }',
                                            'torque = "bangbang"'), "torque = "),
    "unicode name": (lambda t: set_value(t, "arm", "name", '"Bras flexible à moyeu, ÉÜ — 柔性臂"'), None),
    "name of 200 characters": (lambda t: set_value(t, "arm", "name", f'"{"n" * 200}"'), None),
    "CRLF line ends": (lambda t: t.replace("\n", "\r\n"), None),
    "empty file": (lambda t: "", "missing table [arm]"),
    "only comments": (lambda t: "# nothing\n" * 10, "missing table [arm]"),
    "a byte-order mark": (lambda t: "\ufeff" + t, "not a valid TOML file"),
}


@pytest.mark.parametrize("name", list(STRUCTURE))
def test_a_hostile_structure(tmp_path, no_hang, name):
    mutate, expected = STRUCTURE[name]
    path = tmp_path / "arm.toml"
    path.write_text(mutate(PAPER_TOML), encoding="utf-8")
    arm = outcome(path, *([] if expected is None else [expected]))
    assert (arm is not None) == (expected is None)


@pytest.mark.parametrize("content", [b"\xff\xfe\x00binary", b"\x00" * 1000, bytes(range(256)),
                                     PAPER_TOML.encode("utf-16"), b"[arm]\nname = '\xc3'\n"],
                         ids=["binary", "zeros", "all bytes", "utf-16", "broken utf-8"])
def test_files_that_are_not_text(tmp_path, no_hang, content):
    path = tmp_path / "arm.toml"
    path.write_bytes(content)
    assert outcome(path, "not a text (UTF-8) TOML file", "not a valid TOML file") is None


def test_a_model_file_too_large_is_refused_before_it_is_parsed(tmp_path, no_hang):
    path = tmp_path / "arm.toml"
    path.write_text(PAPER_TOML + "# " + "x" * (10 * 2**20) + "\n")  # 10 MB
    assert outcome(path, f"expected at most {limits.MAX_MODEL_BYTES} bytes") is None


TABLE_LINE = 'torque = { profile = "bangbang", amplitude = 0.1, duration = 0.5 }'
VALID_CSV = "time,torque\n0.0,0.0\n0.1,0.2\n0.3,0.2\n0.4,0.0\n"


@pytest.fixture
def folder(tmp_path):
    """The model's folder, with a valid table, and a valid table outside it reached by links."""
    model, outside = tmp_path / "model", tmp_path / "outside"
    (model / "tables").mkdir(parents=True)
    outside.mkdir()
    for where in (model, model / "tables", outside):
        (where / "torque.csv").write_text(VALID_CSV)
    (model / "out.csv").symlink_to(outside / "torque.csv")
    (model / "outdir").symlink_to(outside)
    (model / "in.csv").symlink_to(model / "tables" / "torque.csv")
    (model / "loop.csv").symlink_to(model / "loop.csv")
    os.mkfifo(model / "fifo.csv")
    with open(model / "big.csv", "wb") as big:  # sparse: refused by its size before a byte is read
        big.truncate(limits.MAX_DATA_BYTES + 1)
    (model / "empty.csv").write_text("")
    (model / "text.csv").write_text("nothing here\njust words\n")
    yield model


PATHS = {
    # the file a model names: None if it loads, else what the message must name
    "torque.csv": None,
    "tables/torque.csv": None,
    "./tables/../torque.csv": None,
    "in.csv": None,
    "../outside/torque.csv": "leads outside the model's folder",
    "tables/../../outside/torque.csv": "leads outside the model's folder",
    "out.csv": "leads outside the model's folder",
    "outdir/torque.csv": "leads outside the model's folder",
    "ABSOLUTE": "is an absolute path",
    "/etc/passwd": "is an absolute path",
    "/dev/zero": "is an absolute path",
    "/dev/stdin": "is an absolute path",
    "../../../../../../../../../../dev/zero": "leads outside the model's folder",
    "/proc/self/environ": "is an absolute path",
    "fifo.csv": "is a FIFO",
    "tables": "is a folder",
    ".": "is a folder",
    "loop.csv": "is a symbolic link",
    "nowhere.csv": "cannot read",
    "": "expected a file name",
    "a\\u0000b": "expected a file name",
    "x" * 300: "cannot read",
    "big.csv": f"expected at most {limits.MAX_DATA_BYTES} bytes",
    "empty.csv": "expected at least two (time, torque) pairs",
    "text.csv": "expected at least two (time, torque) pairs",
    "C:\\\\Windows\\\\win.ini": "cannot read",
}


@pytest.mark.parametrize("name", list(PATHS), ids=lambda n: n if len(n) < 40 else f"{n[:10]}...({len(n)})")
def test_a_data_file_path(folder, no_hang, name):
    expected = PATHS[name]
    file = str(folder.parent / "outside" / "torque.csv") if name == "ABSOLUTE" else name
    path = folder / "arm.toml"
    path.write_text(PAPER_TOML.replace(TABLE_LINE, f'torque = {{ profile = "table", file = "{file}" }}'))
    arm = outcome(path, *([] if expected is None else [expected]))
    assert (arm is not None) == (expected is None)
    if arm is None:
        assert "torque.file = " in str(pytest.raises(fc.ModelFileError, fc.load_arm, path).value)
    else:
        assert arm.scenarios["paper"].torque.values == (0.0, 0.2, 0.2, 0.0)


@pytest.mark.parametrize("value", ["3", "true", "['a.csv']", "{ f = 'a.csv' }"])
def test_a_data_file_name_that_is_not_a_string(folder, no_hang, value):
    path = folder / "arm.toml"
    path.write_text(PAPER_TOML.replace(TABLE_LINE, f'torque = {{ profile = "table", file = {value} }}'))
    assert outcome(path, "torque.file = ", "expected a CSV file name") is None


@pytest.mark.parametrize("path", sorted(MODELS.glob("*.toml")), ids=lambda p: p.stem)
def test_every_bundled_model_loads_within_the_limits(path):
    text = path.read_text()
    assert len(text.encode()) < limits.MAX_MODEL_BYTES / 50
    assert outcome(path) is not None
    data = tomllib.loads(text)
    assert all(len(k) <= limits.MAX_NAME_CHARS for k in data.get("scenario", {}) | data.get("control", {}))

