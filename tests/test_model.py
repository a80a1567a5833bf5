"""Model files: the bundled arms load, and every bad input is refused clearly."""

import dataclasses
import math
import os
import re
import time

import numpy as np
import pytest
from numpy.testing import assert_allclose

import flexctrl as fc
from conftest import MODELS, PAPER_TOML


@pytest.mark.parametrize("path", sorted(MODELS.glob("*.toml")), ids=lambda p: p.stem)
def test_bundled_models_load_and_assemble(path):
    arm = fc.load_arm(path)
    fe = fc.assemble(arm)
    assert fe.n_elements == arm.elements
    assert arm.source == str(path)


def test_paper_model_has_the_paper_values():
    # seed paper, "Arm characteristics": l = 1.5 m, I = 1e-10, A = 1e-4, E = 2e11, rho = 8000
    arm = fc.load_arm(fc.bundled_model())
    (seg,) = arm.segments
    assert (arm.length, seg.second_moment, seg.area, seg.youngs_modulus, seg.density) == (1.5, 1e-10, 1e-4, 2e11, 8000.0)
    assert (arm.elements, arm.frame, arm.mass_quadrature) == (4, "chord", 4)
    sc = arm.scenarios["paper"]
    assert sc.torque.profile == "bangbang" and sc.torque.duration == 0.5 and sc.t_end == 2.0


def test_rigid_inertia_is_rho_a_l_cubed_over_three_plus_loads():
    # I_O = rhoA L^3 / 3 + J_h + m L^2 + J_t (rigid body about the hub axis)
    arm = fc.load_arm(MODELS / "bazezew_payload.toml")
    assert_allclose(arm.hub_axis_inertia, 0.8 * 1.5**3 / 3 + 0.1 + 0.1 * 1.5**2, rtol=1e-15)


def test_overrides_and_replace():
    arm = fc.load_arm(fc.bundled_model(), elements=12, frame="tangent")
    assert (arm.elements, arm.frame) == (12, "tangent")
    assert dataclasses.replace(arm, tip_mass=0.2).tip_mass == 0.2


@pytest.mark.parametrize("n_el, expected", [(3, (1, 1, 1)), (24, (8, 8, 8)), (25, (9, 8, 8))])
def test_elements_are_shared_by_length(n_el, expected):
    arm = fc.load_arm(MODELS / "stepped_arm.toml", elements=n_el)
    assert sum(arm.elements_per_segment()) == n_el
    assert sorted(arm.elements_per_segment(), reverse=True) == sorted(expected, reverse=True)


BAD_FILES = [
    ({"[mesh]": "[meshes]"}, r"unknown table \[meshes\]"),
    ({"tip_inertia = 0.0": "tip_inertia = 0.0\ncolour = 1"}, r"\[arm\] unknown key 'colour'"),
    ({"length = 1.5            # m\n": ""}, r"\[arm\] missing key 'length'"),
    ({"length = 1.5 ": 'length = "long" '}, r"\[arm\] length = 'long': expected a finite number > 0"),
    ({"youngs_modulus = 2.0e11": "youngs_modulus = -2.0e11"}, r"youngs_modulus = -200000000000\.0: expected a finite number > 0"),
    ({"density = 8000.0": "density = 0.0"}, r"density = 0\.0: expected a finite number > 0"),
    ({"area = 1.0e-4": "area = nan"}, r"area = nan: expected a finite number > 0"),
    ({"second_moment = 1.0e-10": "second_moment = inf"}, r"second_moment = inf: expected a finite number > 0"),
    ({"tip_mass = 0.0": "tip_mass = -0.1"}, r"tip_mass = -0\.1: expected a finite number >= 0"),
    ({"elements = 4": "elements = 0"}, r"\[mesh\] elements = 0: expected an integer >= 1"),
    ({"elements = 4": "elements = 2.5"}, r"\[mesh\] elements = 2\.5: expected an integer >= 1"),
    ({'frame = "chord"': 'frame = "polar"'}, r"\[mesh\] frame = 'polar': expected one of chord, tangent"),
    ({"mass_quadrature = 4": "mass_quadrature = 0"}, r"mass_quadrature = 0: expected an integer from 4"),
    # 3 Gauss points integrate degree 5 only; the Hermite mass integrand is degree 6 (1 point: a singular mass)
    ({"mass_quadrature = 4": "mass_quadrature = 3"}, r"mass_quadrature = 3: expected an integer from 4 \(fewer Gauss"),
    ({"mass_quadrature = 4": "mass_quadrature = 100000"}, r"mass_quadrature = 100000: expected .* to 32 \(more add"),
    ({"elements = 4": "elements = 1000000"}, r"\[mesh\] elements = 1000000 is 2e\+06 DOFs; the limit is 20000 elements"),
    ({"elements = 4": "elements = 100000000000000000000"}, r"elements = 100000000000000000000 is 2e\+20 DOFs; the limit"),
    ({"youngs_modulus = 2.0e11": "youngs_modulus = 1e300"}, r"sqrt\(EI / rhoA\) / length\^2 = 4\.97e\+144 rad/s, expected"),
    ({"density = 8000.0": "density = 1e-300"}, r"sqrt\(EI / rhoA\) / length\^2 = .* rad/s, expected 0\.0001 to 1e\+08"),
    ({"tip_mass = 0.0": "tip_mass = 1e300"}, r"\[arm\] tip_mass = 1e\+300: expected at most 1e\+09 times the beam's own"),
    ({"hub_inertia = 0.0": "hub_inertia = 1e300"}, r"\[arm\] hub_inertia = 1e\+300: expected at most 1e\+09 times"),
    ({"[mesh]": "[damping]\nmodal_ratio = -0.1\n[mesh]"}, r"\[damping\] modal_ratio = -0\.1"),
    ({"[mesh]": "[damping]\nmodal_ratio = 0.1\nrayleigh = [0.0, 1e-4]\n[mesh]"}, r"either modal_ratio or rayleigh"),
    ({"[mesh]": "[damping]\nrayleigh = [0.1]\n[mesh]"}, r"rayleigh = \[0\.1\]: expected \[alpha, beta\]"),
    ({'profile = "bangbang"': 'profile = "square"'}, r"\[scenario\.paper\] torque\.profile = 'square'"),
    ({"amplitude = 0.1": "amplitude = nan"}, r"\[scenario\.paper\] torque amplitude = nan: expected a finite number"),
    ({"duration = 0.5": "duration = -0.5"}, r"torque duration = -0\.5: expected a number > 0"),
    ({"duration = 0.5 }": "duration = 0.5, ramp = 0.1 }"}, r"torque: unknown key 'ramp'"),
    ({"dt = 1.0e-4": "dt = 0.0"}, r"\[scenario\.paper\] dt = 0\.0: expected a finite number > 0"),
    ({"t_end = 2.0": "t_end = -1.0"}, r"\[scenario\.paper\] t_end = -1\.0"),
    ({"dt = 1.0e-4": "dt = 3.0"}, r"dt = 3\.0: expected dt <= t_end = 2\.0"),
    ({"t_end = 2.0             # s, \"analyzed for 2 s\"\n": ""}, r"\[scenario\.paper\] missing key 't_end'"),
    ({"[arm]": "[arm\n"}, r"not a valid TOML file"),
]


def test_binary_model_file_is_a_model_file_error(tmp_path):
    path = tmp_path / "arm.toml"
    path.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe\x00binary")
    with pytest.raises(fc.ModelFileError, match=r"arm\.toml: not a text \(UTF-8\) TOML file: undecodable byte at offset 0"):
        fc.load_arm(path)


def test_load_arm_checks_its_argument_type():
    with pytest.raises(TypeError, match=r"load_arm\(path\): expected a str or a Path, got int"):
        fc.load_arm(3)


@pytest.mark.parametrize("replace, message", BAD_FILES)
def test_bad_model_files_are_refused_naming_file_key_and_value(write_model, replace, message):
    path = write_model(replace=replace)
    with pytest.raises(fc.ModelFileError, match=message) as info:
        fc.load_arm(path)
    assert str(path) in str(info.value)


SEGMENTED = """
[arm]
name = "two steps"
length = 1.0
youngs_modulus = 7e10
density = 2700.0
[[segment]]
length = 0.4
second_moment = 2e-10
area = 2e-4
[[segment]]
length = 0.6
second_moment = 1e-10
area = 1e-4
[mesh]
elements = 5
"""


@pytest.mark.parametrize(
    "replace, message",
    [
        ({"length = 0.6": "length = 0.5"}, r"lengths add up to 0\.9 m: expected \[arm\] length = 1\.0 m"),
        ({"density = 2700.0": "density = 2700.0\narea = 1e-4"}, r"area = 0\.0001: expected it in the \[\[segment\]\] tables only"),
        ({"area = 1e-4\n[mesh]": "[mesh]"}, r"\[\[segment\]\] #2 missing key 'area'"),
        ({"second_moment = 1e-10": "second_moment = 1e-10\ncolour = 2"}, r"#2 unknown key 'colour'"),
        ({"elements = 5": "elements = 1"}, r"elements = 1: expected at least one per segment \(>= 2\)"),
    ],
)
def test_bad_segments_are_refused(write_model, replace, message):
    with pytest.raises(fc.ModelFileError, match=message):
        fc.load_arm(write_model(SEGMENTED, replace))


def test_segment_materials_default_to_the_arm(write_model):
    arm = fc.load_arm(write_model(SEGMENTED))
    assert [s.youngs_modulus for s in arm.segments] == [7e10, 7e10]
    assert_allclose(arm.mass, 2700 * (0.4 * 2e-4 + 0.6 * 1e-4), rtol=1e-15)


def test_table_torque_reads_a_csv_next_to_the_model(write_model, tmp_path):
    (tmp_path / "torque.csv").write_text("time,torque\n0.0,0.0\n0.1,0.2\n0.3,0.2\n0.4,0.0\n")
    path = write_model(replace={'torque = { profile = "bangbang", amplitude = 0.1, duration = 0.5 }':
                                'torque = { profile = "table", file = "torque.csv" }'})
    torque = fc.load_arm(path).scenarios["paper"].torque
    assert torque.duration == 0.4
    assert_allclose(torque(np.array([0.05, 0.2, 0.35, 0.5])), [0.1, 0.2, 0.1, 0.0], rtol=1e-14)


@pytest.mark.parametrize(
    "csv_text, message",
    [
        ("0.0,0.0\n0.2,1.0\n0.1,0.0\n", r"time\[2\] = 0\.1 after 0\.2: expected strictly increasing times"),
        # the row is named, never shown (a model file must not get a file's content echoed)
        ("0.0,0.0\n0.2,x\n", r"\[scenario\.paper\] torque\.file = 'torque\.csv': row 2: expected two numbers, "
                             r"time \[s\] and torque \[N m\]$"),
        ("0.0,0.0\n0.2,nan\n", r"expected finite times and torques"),
        ("0.0,0.0\n", r"expected at least two \(time, torque\) pairs"),
    ],
)
def test_bad_torque_tables_are_refused(write_model, tmp_path, csv_text, message):
    (tmp_path / "torque.csv").write_text(csv_text)
    path = write_model(replace={'torque = { profile = "bangbang", amplitude = 0.1, duration = 0.5 }':
                                'torque = { profile = "table", file = "torque.csv" }'})
    with pytest.raises(fc.ModelFileError, match=message):
        fc.load_arm(path)


def test_missing_torque_table_file(write_model):
    path = write_model(replace={'torque = { profile = "bangbang", amplitude = 0.1, duration = 0.5 }':
                                'torque = { profile = "table", file = "nowhere.csv" }'})
    with pytest.raises(fc.ModelFileError, match=r"torque\.file = 'nowhere\.csv': cannot read"):
        fc.load_arm(path)


def test_unreadable_path():
    with pytest.raises(fc.ModelFileError, match=r"nope\.toml: cannot read model file"):
        fc.load_arm("nope.toml")


def test_loading_never_executes_code(write_model, tmp_path):
    # TOML has no code; a string that looks like Python stays a string
    marker = tmp_path / "pwned"
    path = write_model(replace={'name = "Bazezew pin-pin arm"': f'name = "__import__(\'os\').system(\'touch {marker}\')"'})
    arm = fc.load_arm(path)
    assert arm.name.startswith("__import__") and not marker.exists()


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"elements": 0}, r"\[mesh\] elements = 0"),
        ({"frame": "x"}, r"\[mesh\] frame = 'x'"),
        ({"hub_inertia": -1.0}, r"\[arm\] hub_inertia = -1\.0"),
        ({"tip_mass": math.nan}, r"\[arm\] tip_mass = nan"),
    ],
)
def test_python_constructed_arms_are_validated_too(kwargs, message):
    with pytest.raises(fc.ModelFileError, match=message):
        fc.Arm.uniform(length=1.0, youngs_modulus=7e10, second_moment=1e-10, density=2700, area=1e-4, **kwargs)


def test_segment_validation():
    with pytest.raises(fc.ModelFileError, match=r"\[\[segment\]\] length = -1\.0"):
        fc.Segment(-1.0, 7e10, 1e-10, 2700, 1e-4)


# -- what a model file may make flexctrl read (issue 24) ------------------------------

TABLE = 'torque = { profile = "table", file = "torque.csv" }'
PAPER_TORQUE = 'torque = { profile = "bangbang", amplitude = 0.1, duration = 0.5 }'
VALID_CSV = "0.0,0.0\n0.1,0.2\n0.3,0.2\n0.4,0.0\n"


@pytest.fixture
def model_folder(tmp_path):
    """A model folder beside an 'outside' folder holding a valid torque table, a FIFO and links out of the model's folder."""
    folder, outside = tmp_path / "model", tmp_path / "outside"
    folder.mkdir()
    outside.mkdir()
    (outside / "torque.csv").write_text(VALID_CSV)  # valid: were it read, the model would load
    os.mkfifo(folder / "fifo.csv")
    (folder / "link.csv").symlink_to(outside / "torque.csv")
    (folder / "etc.csv").symlink_to("/etc/passwd")
    (folder / "up").symlink_to(outside)
    yield folder
    try:  # release a reader that (wrongly) blocked on the FIFO
        os.close(os.open(folder / "fifo.csv", os.O_WRONLY | os.O_NONBLOCK))
    except OSError:
        pass


@pytest.mark.parametrize("name, reason", [
    ("../outside/torque.csv", r"leads outside the model's folder .*model: expected a file inside it"),
    ("OUTSIDE", r"is an absolute path: expected a file in the model's folder, named relative to it"),
    ("/etc/passwd", r"is an absolute path"),
    ("link.csv", r"leads outside the model's folder"),
    ("etc.csv", r"leads outside the model's folder"),
    ("up/torque.csv", r"leads outside the model's folder"),
    ("/dev/zero", r"is an absolute path"),
    ("../../../../../../../../dev/zero", r"leads outside the model's folder"),
    ("fifo.csv", r"is a FIFO: expected a regular file"),
    (".", r"is a folder: expected a regular file"),
])
def test_a_model_file_cannot_make_flexctrl_read_outside_its_folder(model_folder, name, reason):
    name = str(model_folder.parent / "outside" / "torque.csv") if name == "OUTSIDE" else name
    path = model_folder / "arm.toml"
    path.write_text(PAPER_TOML.replace(PAPER_TORQUE, f'torque = {{ profile = "table", file = "{name}" }}'))
    start = time.perf_counter()
    with pytest.raises(fc.ModelFileError) as info:
        fc.load_arm(path)
    elapsed = time.perf_counter() - start
    message = str(info.value)
    assert re.match(rf"{re.escape(str(path))}: \[scenario\.paper\] torque\.file = "
                        rf"{re.escape(repr(name))}: {reason}", message), message
    assert "\n" not in message and "root:" not in message  # one line, nothing of /etc/passwd
    assert elapsed < 1.0


def test_a_table_in_a_subfolder_or_through_a_link_inside_the_folder_loads(tmp_path):
    (tmp_path / "tables").mkdir()
    (tmp_path / "tables" / "torque.csv").write_text(VALID_CSV)
    (tmp_path / "torque.csv").symlink_to(tmp_path / "tables" / "torque.csv")
    for name in ("tables/torque.csv", "torque.csv"):
        path = tmp_path / "arm.toml"
        path.write_text(PAPER_TOML.replace(PAPER_TORQUE, f'torque = {{ profile = "table", file = "{name}" }}'))
        torque = fc.load_arm(path).scenarios["paper"].torque
        assert torque.times == (0.0, 0.1, 0.3, 0.4) and torque.values == (0.0, 0.2, 0.2, 0.0)


def test_a_linked_model_file_reads_its_tables_from_the_folder_it_is_in(tmp_path):
    # the model's folder is the real one: a link to a model elsewhere takes its tables from there
    (tmp_path / "shared").mkdir()
    (tmp_path / "shared" / "torque.csv").write_text(VALID_CSV)
    (tmp_path / "shared" / "arm.toml").write_text(PAPER_TOML.replace(PAPER_TORQUE, TABLE))
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "arm.toml").symlink_to(tmp_path / "shared" / "arm.toml")
    assert fc.load_arm(tmp_path / "mine" / "arm.toml").scenarios["paper"].torque.duration == 0.4


def test_the_tables_of_one_model_are_bounded_together(tmp_path, monkeypatch):
    import flexctrl.model as model

    monkeypatch.setattr(model, "MAX_DATA_BYTES", 2 * len(VALID_CSV) - 1)  # room for one table, not two
    (tmp_path / "torque.csv").write_text(VALID_CSV)
    text = PAPER_TOML.replace(PAPER_TORQUE, TABLE) + f"\n[scenario.again]\n{TABLE}\nt_end = 1.0\ndt = 1e-3\n"
    (tmp_path / "arm.toml").write_text(text)
    with pytest.raises(fc.ModelFileError, match=r"\[scenario\.again\] torque\.file = 'torque\.csv': is 32 bytes: "
                                                r"expected at most 31 bytes \(the data files of one model may add "
                                                r"up to 63 bytes; the tables before it hold 32\)$"):
        fc.load_arm(tmp_path / "arm.toml")


@pytest.mark.parametrize("what, message", [
    ("fifo", r"model file is a FIFO: expected a regular file$"),
    ("/dev/zero", r"^/dev/zero: model file is a character device: expected a regular file$"),
    ("folder", r"model file is a folder: expected a regular file$"),
    ("large", r"model file is 262145 bytes: expected at most 262144 bytes \(256 KiB\)$"),
])
def test_the_model_file_itself_is_a_bounded_regular_file(tmp_path, what, message):
    path = {"fifo": tmp_path / "arm.toml", "folder": tmp_path, "large": tmp_path / "arm.toml"}.get(what, what)
    if what == "fifo":
        os.mkfifo(path)
    if what == "large":
        path.write_text(PAPER_TOML + "#" * (2**18 - len(PAPER_TOML.encode()) + 1))
    start = time.perf_counter()
    with pytest.raises(fc.ModelFileError, match=message):
        fc.load_arm(path)
    assert time.perf_counter() - start < 1.0


def test_a_model_file_at_the_size_limit_loads(tmp_path):
    path = tmp_path / "arm.toml"
    path.write_text(PAPER_TOML + "#" * (2**18 - len(PAPER_TOML.encode()) - 1) + "\n")
    assert path.stat().st_size == 2**18
    assert fc.load_arm(path).name == "Bazezew pin-pin arm"


@pytest.mark.parametrize("csv_bytes, message", [
    (b"0.0,0.0\n0.2,\x00\n", r"torque\.file = 'torque\.csv': row 2: expected two numbers"),
    (b"0.0,0.0\n0.2," + b"9" * 200_000 + b"\n", r"row 2: not a CSV row \(field larger than field limit"),
    (b"0.0,0.0\nroot:x:0:0:root:/root:/bin/bash\n", r"torque\.file = 'torque\.csv': row 2: expected two numbers"),
])
def test_a_bad_csv_row_is_named_never_shown(write_model, tmp_path, csv_bytes, message):
    (tmp_path / "torque.csv").write_bytes(csv_bytes)
    with pytest.raises(fc.ModelFileError, match=message) as info:
        fc.load_arm(write_model(replace={PAPER_TORQUE: TABLE}))
    assert "/bin/bash" not in str(info.value) and "99999" not in str(info.value)


@pytest.mark.parametrize("make, message", [
    (lambda: fc.Arm.uniform(length=1.0, youngs_modulus=7e10, second_moment=1e-10, density=2700, area=1e-4,
                            name="x" * 201), r"^\[arm\] name = 'xxx.*\.\.\. \(201 characters\): expected a name of at most 200"),
    (lambda: fc.Arm.uniform(length=1.0, youngs_modulus=7e10, second_moment=1e-10, density=2700, area=1e-4,
                            name=3), r"^\[arm\] name = 3: expected a string$"),
    (lambda: fc.ControlSpec(name="c" * 10**7), r"^\[control\.'ccc.*\.\.\.\] name = .* \(10000000 characters\)"),
    (lambda: fc.Scenario(name="s" * 201, torque=fc.TorqueProfile("pulse", amplitude=1.0, duration=1.0), t_end=1.0,
                         dt=0.1), r"^\[scenario\.'sss.*\] name = .* \(201 characters\): expected a name of at most 200"),
])
def test_names_are_bounded_in_python_too(make, message):
    # a 10 MB arm name hung figure writing (issue 24); names become titles and labels
    start = time.process_time()  # CPU time: a busy box must not fail a refusal
    with pytest.raises(fc.ModelFileError, match=message) as info:
        make()
    assert len(str(info.value)) < 300 and time.process_time() - start < 1.0


def test_a_name_of_200_characters_loads(write_model):
    arm = fc.load_arm(write_model(replace={'name = "Bazezew pin-pin arm"': f'name = "{"n" * 200}"',
                                           "[scenario.paper]": f"[scenario.{'p' * 200}]"}))
    assert arm.name == "n" * 200 and list(arm.scenarios) == ["p" * 200]


def test_numpy_scalars_are_numbers_and_bools_are_not():
    # one rule everywhere (flexctrl._validate): numpy integers and floats accepted, a bool never
    arm = fc.Arm.uniform(length=np.float64(1.0), youngs_modulus=7e10, second_moment=1e-10, density=np.int64(2700),
                         area=1e-4, elements=np.int64(6), mass_quadrature=np.int32(5), tip_mass=np.float32(0.5))
    assert (arm.elements, arm.mass_quadrature, arm.tip_mass) == (6, 5, 0.5)
    assert type(arm.elements) is int and type(arm.mass_quadrature) is int
    assert fc.ControlSpec(delay=np.int64(2), n_modes=np.int16(3), target=np.float32(0.25)).delay == 2
    for kwargs, message in [({"elements": True}, r"\[mesh\] elements = True: expected an integer >= 1"),
                            ({"tip_mass": np.bool_(True)}, r"\[arm\] tip_mass = (np\.)?True_?: expected a finite number >= 0")]:
        with pytest.raises(fc.ModelFileError, match=message):
            fc.Arm.uniform(length=1.0, youngs_modulus=7e10, second_moment=1e-10, density=2700, area=1e-4, **kwargs)


@pytest.mark.parametrize("schedule, message", [
    ("0.1", r"\[control\.c\] schedule = '0\.1': expected a list of tip masses \[kg\], e\.g\. \[0\.0, 0\.1, 0\.3\]"),
    ((), r"\[control\.c\] schedule = \(\): expected a list of tip masses"),
    ((0.0, "x"), r"\[control\.c\] schedule = 'x': expected a tip mass >= 0 \[kg\]"),
    ((0.0, math.nan), r"\[control\.c\] schedule = nan: expected a tip mass >= 0 \[kg\]"),
    ((-0.1, 0.2), r"\[control\.c\] schedule\[0\] = -0\.1: expected a tip mass >= 0 \[kg\]"),
    ((0.0, 0.3, 0.3), r"schedule\[2\] = 0\.3: expected tip masses in ascending order, each once \(after 0\.3\)"),
    ((0.5, 0.1), r"schedule\[1\] = 0\.1: expected tip masses in ascending order"),
])
def test_a_bad_schedule_is_refused_naming_the_entry(schedule, message):
    with pytest.raises(fc.ModelFileError, match=message):
        fc.ControlSpec(name="c", schedule=schedule)


def test_an_mpc_is_not_scheduled():
    with pytest.raises(fc.ModelFileError, match=r"\[control\.c\] schedule: only for design = 'lqr' or 'lqg'"):
        fc.ControlSpec(name="c", design="mpc", schedule=(0.0, 0.1))


@pytest.mark.parametrize("tip_mass, designed_on", [
    (0.0, 0.0), (0.04, 0.0), (0.05, 0.1), (0.06, 0.1), (0.1, 0.1), (0.5, 0.3), (2.0, 0.3)])
def test_a_schedule_designs_on_its_nearest_payload(tip_mass, designed_on):
    # the switching rule a robot's schedule follows: the nearest grid payload, the heavier one at a midpoint
    # (0.05 is half-way between 0 and 0.1); past the last point, the last
    arm = dataclasses.replace(fc.load_arm(MODELS / "bazezew_pinpin.toml"), tip_mass=tip_mass)
    spec = fc.ControlSpec(name="c", schedule=[0.0, 0.1, 0.3])
    assert spec.schedule == (0.0, 0.1, 0.3)
    scheduled = spec.scheduled_arm(arm)
    assert scheduled.tip_mass == designed_on
    assert dataclasses.replace(scheduled, tip_mass=tip_mass) == arm  # nothing else changed
    assert dataclasses.replace(spec, schedule=None).scheduled_arm(arm) is arm


def test_the_bundled_lqg_is_scheduled_on_its_robust_payload_range():
    spec = fc.load_arm(MODELS / "bazezew_pinpin.toml").controls["lqg"]
    assert spec.schedule[0] == spec.robust["arm.tip_mass"][0] and spec.schedule[-1] == spec.robust["arm.tip_mass"][1]
