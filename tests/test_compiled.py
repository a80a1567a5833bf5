"""Compiled CasADi functions (flexctrl._compiled): built once, cached, and the virtual machine otherwise.

The reference is CasADi's own virtual machine evaluating the same function: a compiled library must give
its numbers to round-off, and every way compilation can fail must fall back to it with the reason.
"""

import os
import re
import time

import casadi as ca
import numpy as np
import pytest
from numpy.testing import assert_allclose

from flexctrl import _compiled
from flexctrl._compiled import compile_function, find_compiler

needs_compiler = pytest.mark.skipif(find_compiler() is None, reason="no C compiler on this machine")


def function(name: str) -> ca.Function:
    x = ca.SX.sym("x", 3)
    return ca.Function(name, [x], [ca.vertcat(ca.sqrt(1 + x[0] ** 2) * x[1], ca.sin(x[2]) / (2 + x[0]))])


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("FLEXCTRL_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(_compiled, "_DONE", {})  # a fresh process as far as the memo goes
    return tmp_path


@needs_compiler
def test_compiled_function_gives_the_virtual_machines_numbers_and_is_cached(cache):
    f = function("flexctrl_test_cached")
    built, backend = compile_function(f)
    assert backend == "compiled"
    x = np.array([0.3, -1.2, 2.0])
    assert_allclose(np.array(built(x)).ravel(), np.array(f(x)).ravel(), rtol=1e-15, atol=0)
    libraries = list(cache.glob("flexctrl_test_cached-*.so"))
    assert len(libraries) == 1 and not list(cache.glob(".build-*"))  # no half-written build left behind
    _compiled._DONE.clear()
    notes = []
    _, again = compile_function(f, note=notes.append)
    assert again == "compiled" and notes == []  # loaded from the cache, not compiled again


@needs_compiler
@pytest.mark.parametrize("damage", ["text", "truncated", "no checksum"])
def test_a_damaged_cached_library_is_built_again_not_loaded(cache, tmp_path_factory, monkeypatch, damage):
    """A truncated library would kill the process (SIGBUS) when loaded: its checksum catches it."""
    f = function(f"flexctrl_test_damaged_{damage.replace(' ', '_')}")
    elsewhere = tmp_path_factory.mktemp("first")  # built there, damaged copies here: this process never loaded them
    monkeypatch.setenv("FLEXCTRL_CACHE_DIR", str(elsewhere))
    compile_function(f)
    good = next(elsewhere.glob(f"{f.name()}-*.so"))
    damaged = {"text": b"not a shared library", "truncated": good.read_bytes()[:3000],
               "no checksum": good.read_bytes()}[damage]
    (cache / good.name).write_bytes(damaged)
    if damage != "no checksum":
        (cache / good.with_suffix(".sha256").name).write_text(good.with_suffix(".sha256").read_text())
    monkeypatch.setenv("FLEXCTRL_CACHE_DIR", str(cache))
    _compiled._DONE.clear()
    notes = []
    built, backend = compile_function(f, note=notes.append)
    assert backend == "compiled" and len(notes) == 1  # built again
    assert (cache / good.name).read_bytes() == good.read_bytes()
    assert_allclose(np.array(built([1.0, 2.0, 3.0])).ravel(), np.array(f([1.0, 2.0, 3.0])).ravel(), rtol=1e-15)


@needs_compiler
def test_libraries_unused_for_a_month_are_pruned_at_the_next_build(cache):
    old_time = time.time() - 40 * 86400
    stale, recent, foreign = (cache / "flexctrl_old-1.so", cache / "flexctrl_recent-2.so", cache / "other.so")
    for library in (stale, recent, foreign):
        library.write_bytes(b"library")
        library.with_suffix(".sha256").write_text("checksum")
    for path in (stale, stale.with_suffix(".sha256"), foreign):
        os.utime(path, (old_time, old_time))
    compile_function(function("flexctrl_test_prune"))
    assert not stale.exists() and not stale.with_suffix(".sha256").exists()
    assert recent.exists() and foreign.exists()  # used lately; not flexctrl's
    # loading touches a library: its time is its last use
    built = next(cache.glob("flexctrl_test_prune-*.so"))
    os.utime(built, (old_time, old_time))
    _compiled._DONE.clear()
    compile_function(function("flexctrl_test_prune"))
    assert time.time() - built.stat().st_mtime < 60


def test_a_cache_others_can_write_to_is_not_used(cache):
    cache.chmod(0o777)  # another user could plant a library there
    built, backend = compile_function(function("flexctrl_test_shared"))
    assert re.fullmatch(r"casadi-vm \(no usable cache directory: .* is writable by other users .*\)", backend), backend


def test_no_home_directory_falls_back_with_the_reason(monkeypatch):
    monkeypatch.delenv("FLEXCTRL_CACHE_DIR", raising=False)
    monkeypatch.delenv("XDG_CACHE_HOME", raising=False)

    def no_home():
        raise RuntimeError("Could not determine home directory.")

    monkeypatch.setattr(_compiled.Path, "home", staticmethod(no_home))
    built, backend = compile_function(function("flexctrl_test_homeless"))
    assert "set FLEXCTRL_CACHE_DIR" in backend and backend.startswith("casadi-vm (no usable cache directory")


def test_an_unwritable_build_folder_falls_back_with_the_reason(cache, monkeypatch):
    if find_compiler() is None:
        pytest.skip("no C compiler on this machine")

    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied", str(cache))

    monkeypatch.setattr(_compiled.tempfile, "TemporaryDirectory", refuse)
    built, backend = compile_function(function("flexctrl_test_readonly"))
    assert backend.startswith("casadi-vm (cache directory ") and "Permission denied" in backend


def test_a_hung_compiler_is_abandoned(cache, tmp_path, monkeypatch):
    slow = tmp_path / "slow-cc"
    slow.write_text("#!/bin/sh\nsleep 30\n")
    slow.chmod(0o755)
    monkeypatch.setenv("CC", str(slow))
    monkeypatch.setattr(_compiled, "TIMEOUT_S", 0.5)
    built, backend = compile_function(function("flexctrl_test_hung"))
    assert built is not None and backend == f"casadi-vm (C compiler {slow} failed: no library after 0.5 s)"
    assert not list(cache.glob("*.so")) and not list(cache.glob(".build-*"))


@pytest.mark.parametrize("env, reason", [
    ({"FLEXCTRL_COMPILE": "0"}, r"casadi-vm \(FLEXCTRL_COMPILE=0\)"),
    ({"CC": "/nonexistent/cc"}, r"casadi-vm \(CC='/nonexistent/cc' is not a command on the PATH\)"),
    ({"CC": "false"}, r"casadi-vm \(C compiler .*false failed: exit status 1\)"),
    ({"CC": "", "PATH": "/nonexistent"}, r"casadi-vm \(no C compiler found: cc, gcc, clang; set CC\)"),
])
def test_without_a_working_compiler_the_virtual_machine_runs_and_says_why(cache, monkeypatch, env, reason):
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    f = function("flexctrl_test_fallback")
    built, backend = compile_function(f)
    assert built is f
    assert pytest.approx(float(built([0.0, 1.0, 0.0])[0])) == 1.0
    assert re.fullmatch(reason, backend), backend
    assert not list(cache.glob("*.so"))
