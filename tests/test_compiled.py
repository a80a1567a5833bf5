"""Compiled CasADi functions (flexctrl._compiled): built once, cached, and the virtual machine otherwise.

The reference is CasADi's own virtual machine evaluating the same function: a compiled library must give
its numbers to round-off, and every way compilation can fail must fall back to it with the reason.
"""

import re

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
def test_a_damaged_cached_library_is_built_again(cache, tmp_path_factory, monkeypatch):
    f = function("flexctrl_test_damaged")
    elsewhere = tmp_path_factory.mktemp("first")
    monkeypatch.setenv("FLEXCTRL_CACHE_DIR", str(elsewhere))
    compile_function(f)
    name = next(elsewhere.glob("flexctrl_test_damaged-*.so")).name
    (cache / name).write_text("not a shared library")  # e.g. a disk that filled up mid-write elsewhere
    monkeypatch.setenv("FLEXCTRL_CACHE_DIR", str(cache))
    notes = []
    built, backend = compile_function(f, note=notes.append)
    assert backend == "compiled" and len(notes) == 1
    assert_allclose(np.array(built([1.0, 2.0, 3.0])).ravel(), np.array(f([1.0, 2.0, 3.0])).ravel(), rtol=1e-15)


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
