"""Bounded, confined reads (regular files only, never outside their folder), whole outputs or none
(staging folder, one rename), and strict JSON (null, never NaN)."""

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest

import flexctrl._io as io_module
from flexctrl._io import RefusedFile, StagedOutput, json_dumps, read_confined_file, read_regular_file, strict_json
from conftest import strict_loads


def test_strict_json_has_null_for_every_non_finite_number():
    data = {"a": float("nan"), "b": [1.0, float("inf"), -np.inf], "c": np.float64("nan"), "d": np.array([1.0, np.nan]),
            "e": {"f": (np.int64(3), True, None, "x")}}
    text = json_dumps(data)
    assert strict_loads(text) == {"a": None, "b": [1.0, None, None], "c": None, "d": [1.0, None],
                                  "e": {"f": [3, True, None, "x"]}}
    assert strict_json(2.5) == 2.5


def test_strict_parser_really_refuses_nan():
    with pytest.raises(ValueError, match="non-standard JSON constant NaN"):
        strict_loads(json.dumps(float("nan")))


def test_staged_files_appear_together_with_one_rename(tmp_path):
    out = tmp_path / "a" / "b" / "out"
    with StagedOutput(out) as stage:
        (stage / "one.txt").write_text("1")
        (stage / "two.txt").write_text("2")
        assert not out.exists()
        stage.publish()
    assert sorted(p.name for p in out.iterdir()) == ["one.txt", "two.txt"]
    assert [p.name for p in out.parent.iterdir()] == ["out"]  # no staging folder, no .pid left


@pytest.mark.parametrize("umask, mode", [(0o022, 0o755), (0o077, 0o700), (0o002, 0o775)])
def test_a_published_folder_has_the_mode_mkdir_would_give_it(tmp_path, umask, mode):
    # the stage is mkdtemp's (0700); published as it was, every output folder came out private whatever the umask
    old = os.umask(umask)
    try:
        with StagedOutput(tmp_path / "out") as stage:
            (stage / "a.txt").write_text("a")
            stage.publish()
        os.mkdir(tmp_path / "by_mkdir")
    finally:
        os.umask(old)
    assert (tmp_path / "out").stat().st_mode & 0o777 == mode == (tmp_path / "by_mkdir").stat().st_mode & 0o777


def test_a_failure_leaves_nothing_not_even_the_parents_it_made(tmp_path):
    out = tmp_path / "new" / "out"
    with pytest.raises(RuntimeError, match="boom"):
        with StagedOutput(out) as stage:
            (stage / "one.txt").write_text("1")
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_into_an_existing_folder_every_destination_is_checked_first(tmp_path):
    out = tmp_path / "out"
    (out / "b.txt").mkdir(parents=True)  # a folder where a file should go
    (out / "keep.txt").write_text("old")
    with pytest.raises(OSError, match=r"^output folder .*out: b\.txt is a folder there: cannot replace it with a file"):
        with StagedOutput(out) as stage:
            (stage / "a.txt").write_text("new")
            (stage / "b.txt").write_text("new")
            stage.publish()
    assert sorted(p.name for p in out.iterdir()) == ["b.txt", "keep.txt"]  # a.txt did not move in alone
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


def test_existing_folder_files_replaced(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "a.txt").write_text("old")
    with StagedOutput(out) as stage:
        (stage / "a.txt").write_text("new")
        stage.publish()
    assert (out / "a.txt").read_text() == "new"


def test_a_killed_run_s_staging_folder_is_removed_by_the_next_run(tmp_path):
    out = tmp_path / "out"
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    stale = tmp_path / ".out.flexctrl-stage-abc123"
    stale.mkdir()
    (stale / ".pid").write_text(dead.stdout.strip())
    (stale / "half.csv").write_text("1,2")
    orphan = tmp_path / ".out.flexctrl-stage-nopid"  # killed before it wrote its pid
    orphan.mkdir()
    live = tmp_path / ".out.flexctrl-stage-live"  # a run in progress into the same folder
    live.mkdir()
    (live / ".pid").write_text(str(os.getppid()))
    with StagedOutput(out) as stage:
        stage.publish()
    assert sorted(p.name for p in tmp_path.iterdir()) == [".out.flexctrl-stage-live", "out"]


@pytest.mark.parametrize("where", ["/proc/x", "/proc/x/y"])
def test_errors_name_the_requested_folder_never_the_staging_path(where):
    with pytest.raises(OSError) as info:
        with StagedOutput(where, label="--out") as stage:
            stage.publish()
    assert str(info.value).startswith(f"--out {where}: cannot write there")
    assert "flexctrl-stage" not in str(info.value)


def test_an_existing_file_is_not_a_folder(tmp_path):
    (tmp_path / "f").write_text("x")
    with pytest.raises(OSError, match=r"^--out .*f: exists and is not a folder"):
        with StagedOutput(tmp_path / "f", label="--out"):
            pass


# -- reading ----------------------------------------------------------------------

def test_a_regular_file_within_the_limit_is_read_whole(tmp_path):
    (tmp_path / "a.csv").write_bytes(b"0,1\n" * 1000)
    assert read_regular_file(tmp_path / "a.csv", 4000) == b"0,1\n" * 1000  # exactly at the limit
    with pytest.raises(RefusedFile, match=r"^is 4000 bytes: expected at most 3999 bytes \(3\.91 KiB\)$") as info:
        read_regular_file(tmp_path / "a.csv", 3999)
    assert info.value.too_large


@pytest.fixture
def fifo(tmp_path):
    path = tmp_path / "fifo.csv"
    os.mkfifo(path)
    yield path
    # if a buggy reader opened the FIFO it is blocked in open(): a writer releases it
    try:
        fd = os.open(path, os.O_WRONLY | os.O_NONBLOCK)
        os.close(fd)
    except OSError:
        pass


@pytest.mark.parametrize("target, kind", [("/dev/zero", "a character device"), ("fifo", "a FIFO"), ("dir", "a folder")])
def test_what_is_not_a_regular_file_is_refused_before_it_is_opened(tmp_path, fifo, monkeypatch, target, kind):
    path = {"fifo": fifo, "dir": tmp_path}.get(target, target)
    opened = []
    real_open = os.open
    monkeypatch.setattr(io_module.os, "open", lambda *a, **k: opened.append(a[0]) or real_open(*a, **k))
    start = time.perf_counter()
    with pytest.raises(RefusedFile, match=rf"^is {kind}: expected a regular file$"):
        read_regular_file(path, 2**20)
    assert time.perf_counter() - start < 1.0 and opened == []  # stat-ed, never opened, never read


def test_a_file_swapped_between_stat_and_open_is_refused(tmp_path, monkeypatch):
    # the check is made again on the opened descriptor: the file stat-ed must be the file read
    (tmp_path / "a.csv").write_text("0,0\n")
    (tmp_path / "b.csv").write_text("secret\n")
    real_open = os.open

    def swap_then_open(path, *args, **kwargs):
        os.replace(tmp_path / "b.csv", tmp_path / "a.csv")
        return real_open(path, *args, **kwargs)

    monkeypatch.setattr(io_module.os, "open", swap_then_open)
    with pytest.raises(RefusedFile, match=r"^was replaced while it was opened$"):
        read_regular_file(tmp_path / "a.csv", 100)


@pytest.mark.parametrize("name, message", [
    ("../outside.csv", r"^leads outside the model's folder .*: expected a file inside it$"),
    ("sub/../../outside.csv", r"^leads outside the model's folder"),
    ("out_link.csv", r"^leads outside the model's folder"),
    ("sub_link/outside.csv", r"^leads outside the model's folder"),
    ("OUTSIDE_ABSOLUTE", r"^is an absolute path: expected a file in the model's folder, named relative to it$"),
    ("/dev/zero", r"^is an absolute path"),
    ("", r"^expected a file name$"),
    ("a\x00b", r"^expected a file name$"),
    (".", r"^is a folder: expected a regular file$"),
])
def test_a_confined_read_never_leaves_its_folder(tmp_path, name, message):
    folder = tmp_path / "model"
    (folder / "sub").mkdir(parents=True)
    (tmp_path / "outside.csv").write_text("0,0\n1,1\n")
    (folder / "out_link.csv").symlink_to(tmp_path / "outside.csv")
    (folder / "sub_link").symlink_to(tmp_path)
    name = str(tmp_path / "outside.csv") if name == "OUTSIDE_ABSOLUTE" else name
    with pytest.raises(RefusedFile, match=message):
        read_confined_file(folder, name, 2**20)


def test_links_and_subfolders_inside_the_folder_are_followed(tmp_path):
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "t.csv").write_text("0,0\n")
    (tmp_path / "in_link.csv").symlink_to(tmp_path / "sub" / "t.csv")
    for name in ("sub/t.csv", "in_link.csv", "sub/../sub/t.csv", "./sub/t.csv"):
        path, data = read_confined_file(tmp_path, name, 100)
        assert (path, data) == (tmp_path.resolve() / "sub" / "t.csv", b"0,0\n")


def test_a_link_swapped_in_after_the_check_does_not_lead_out(tmp_path, monkeypatch):
    # the race of issue 24: "sub" is a real folder when the path is resolved and a link to the outside
    # when it is opened; opening folder by folder with O_NOFOLLOW refuses the link instead of following it
    folder, outside = tmp_path / "model", tmp_path / "outside"
    (folder / "sub").mkdir(parents=True)
    (folder / "sub" / "t.csv").write_text("0,0\n")
    outside.mkdir()
    (outside / "t.csv").write_text("secret\n")
    real_realpath = os.path.realpath
    resolved = []

    def resolve_then_swap(path):
        result = real_realpath(path)
        resolved.append(result)
        if len(resolved) == 2:  # the folder, then the file: swap after both are resolved
            (folder / "sub" / "t.csv").unlink()
            (folder / "sub").rmdir()
            (folder / "sub").symlink_to(outside)
        return result

    monkeypatch.setattr(io_module.os.path, "realpath", resolve_then_swap)
    with pytest.raises(OSError) as info:
        read_confined_file(folder, "sub/t.csv", 100)
    assert not isinstance(info.value, RefusedFile) and "secret" not in str(info.value)
    assert len(resolved) == 2


def test_write_csv_with_a_column_of_words(tmp_path):
    # certificate.csv: numbers to 12 significant digits beside verdicts, None as an empty cell
    import csv

    from flexctrl._io import write_csv

    path = write_csv(tmp_path / "c.csv", {"arm.tip_mass": [0.0, 0.1], "stability": ["stable", "unstable"],
                                          "redesign_stability": [None, "stable"], "max_abs_z": [0.99, 1.0000413]})
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    assert rows == [["arm.tip_mass", "stability", "redesign_stability", "max_abs_z"],
                    ["0", "stable", "", "0.99"], ["0.1", "unstable", "stable", "1.0000413"]]
