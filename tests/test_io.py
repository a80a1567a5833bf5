"""Whole outputs or none (staging folder, one rename), and strict JSON (null, never NaN)."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from flexctrl._io import StagedOutput, json_dumps, strict_json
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
