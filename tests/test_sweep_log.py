"""The resumable row log of a sweep: resumed rows validated, a failed start leaves --out as it was.

The sweeps here run on a one-thread Dask worker inside the test process (no
worker start-up) on the paper's 4-element arm with 0.05 s moves; the rows a
resumed run keeps are compared with those of a fresh run of the same samples.
"""

import csv
import dataclasses
import warnings

import dask
import pytest

import flexctrl.sweep as sw
from flexctrl.model import load_arm
from flexctrl.sweep_log import RowLog, sweep_columns, sweep_row_problem
from test_sweep import ARM_TABLES, CONTROLS


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    path = tmp_path_factory.mktemp("log_model") / "arm.toml"
    path.write_text(ARM_TABLES + CONTROLS)
    arm = load_arm(path)
    return sw.make_setup(arm, "lqr", spec=dataclasses.replace(arm.controls["lqr"], t_end=0.05))


@pytest.fixture(scope="module")
def inproc():
    with sw.local_cluster(1, processes=False) as c:
        yield c.scheduler_address


@pytest.fixture(scope="module")
def reference(setup, inproc, tmp_path_factory):
    """A fresh three-sample sweep: its file and rows."""
    out = tmp_path_factory.mktemp("ref")
    samples = sw.grid_samples([sw.parse_vary("arm.tip_mass=0:0.2:3")])
    result = sw.run_sweep(setup, samples, out, scheduler=inproc, progress=False)
    return samples, (out / "sweep.csv").read_text(), result


def test_a_garbage_row_is_recomputed_not_counted(setup, inproc, reference, tmp_path):
    # sample 1's row claims "stable" with max|z| = 5 and a status no sweep writes: it must be computed again
    # (and then equal the fresh run's row), never kept and counted
    samples, text, fresh = reference
    lines = text.splitlines(keepends=True)
    cells = next(csv.reader([lines[2]]))
    columns = sweep_columns(["arm.tip_mass"])
    cells[columns.index("status")] = "okay"
    cells[columns.index("max_abs_z")] = "5.0"
    (tmp_path / "sweep.csv").write_text(lines[0] + lines[1] + ",".join(cells) + "\n" + lines[3])
    with pytest.warns(UserWarning, match=r"1 resumed rows not kept, computed again \(row 3: sample 1: status = 'okay'"):
        resumed = sw.run_sweep(setup, samples, tmp_path, scheduler=inproc, resume=True, progress=False)
    assert resumed.computed == 1
    assert resumed.rows == fresh.rows and (tmp_path / "sweep.csv").read_text() == text
    assert resumed.summary()["n_stable"] == sum(r["stability"] != "unstable" for r in fresh.rows)


def test_a_failed_start_leaves_the_resumed_file_as_it_was(setup, reference, tmp_path):
    # a garbage row and a cut-off line: the log would rewrite them, but only once a new row arrives;
    # an unreachable scheduler (nothing arrives) leaves the bytes and the folder untouched
    samples, text, _ = reference
    original = text.splitlines(keepends=True)[0] + "1,garbage\n" + text.splitlines(keepends=True)[3][:25]
    (tmp_path / "sweep.csv").write_text(original)
    with dask.config.set({"distributed.comm.timeouts.connect": "0.3s"}), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(ValueError, match=r"--scheduler 'tcp://127.0.0.1:1': cannot connect within 0.3 s"):
            sw.run_sweep(setup, samples, tmp_path, scheduler="tcp://127.0.0.1:1", resume=True, progress=False)
    assert (tmp_path / "sweep.csv").read_text() == original
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sweep.csv"]


@pytest.mark.parametrize("address", ["tcp://127.0.0.1:1", "http://127.0.0.1:8786", "garbage"])
def test_a_failed_start_creates_no_folder(setup, reference, tmp_path, address):
    # the leftover: a header-only sweep.csv in --out after a scheduler that never answered
    out = tmp_path / "never"
    with dask.config.set({"distributed.comm.timeouts.connect": "0.3s"}):
        with pytest.raises(ValueError, match=r"^--scheduler "):
            sw.run_sweep(setup, reference[0], out, scheduler=address, progress=False)
    assert not out.exists()


def test_an_oversized_field_is_one_line_naming_file_and_row(setup, reference, tmp_path):
    samples, text, _ = reference
    lines = text.splitlines(keepends=True)
    path = tmp_path / "sweep.csv"
    path.write_text(lines[0] + lines[1] + '2,failed,"' + "x" * (csv.field_size_limit() + 10) + '"\n')
    with pytest.raises(ValueError, match=rf"^{path}: row 3: field larger than field limit .*drop --resume\)$"):
        sw.run_sweep(setup, samples, tmp_path, resume=True, progress=False)


def test_a_resumed_marginal_row_is_kept(reference, tmp_path):
    # "marginal" is a verdict flexctrl.stability gives: a resumed row with it is whole and kept
    samples, text, fresh = reference
    columns = sweep_columns(["arm.tip_mass"])
    row = dict(fresh.rows[1], stability="marginal", max_abs_z=1.0)
    path = tmp_path / "sweep.csv"
    path.write_text(text.splitlines(keepends=True)[0] + ",".join(
        "" if row[c] is None else (repr(row[c]) if isinstance(row[c], float) else str(row[c])) for c in columns) + "\n")
    log = RowLog(path, columns, samples, resume=True, check=sweep_row_problem)
    assert sorted(log.rows) == [1] and log.rows[1]["stability"] == "marginal" and log.dropped == []
    assert sw.summarize(list(log.rows.values()), ["arm.tip_mass"], "lqr")["n_stable"] == 1
