"""Compiled CasADi functions (flexctrl._compiled): built once, cached, and the virtual machine otherwise.

The reference is CasADi's own virtual machine evaluating the same function: a compiled library must give
its numbers to round-off, and every way compilation can fail must fall back to it with the reason.
"""

import contextlib
import hashlib
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from numpy.testing import assert_allclose

from flexctrl import _compiled
from flexctrl._compiled import compile_function, find_compiler

needs_compiler = pytest.mark.skipif(find_compiler() is None, reason="no C compiler on this machine")


#: Who "another user" is: the tests run as root, who passes every permission check, so other users' folders
#: and files are made by chown to nobody's uid; the cache's rules go by owner and mode, never by access().
NOBODY = 65534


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

    real_mkdir = os.mkdir

    def refuse(name, *args, **kwargs):  # root writes anywhere: the refusal is simulated
        if str(name).startswith(".build-"):
            raise PermissionError(13, "Permission denied", str(name))
        return real_mkdir(name, *args, **kwargs)

    monkeypatch.setattr(_compiled.os, "mkdir", refuse)
    built, backend = compile_function(function("flexctrl_test_readonly"))
    assert backend.startswith("casadi-vm (cache directory ") and "Permission denied" in backend


@pytest.mark.parametrize("env, reason", [
    ({"FLEXCTRL_COMPILE": "0"}, r"casadi-vm \(FLEXCTRL_COMPILE=0\)"),
    ({"CC": "/nonexistent/cc"}, r"casadi-vm \(CC='/nonexistent/cc' is not a command on the PATH\)"),
    ({"CC": "false"}, r"casadi-vm \(C compiler .*false failed: exit status 1\)"),
    ({"CC": 'cc "-O2'}, r"casadi-vm \(CC='cc \"-O2' cannot be read as a command: No closing quotation\)"),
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


def test_an_unbalanced_quote_in_cc_is_no_compiler_not_an_error(monkeypatch):
    monkeypatch.setenv("CC", "gcc '-O2")
    assert find_compiler() is None  # shlex.split's ValueError is not raised to every caller


def script(path: Path, body: str) -> Path:
    path.write_text("#!/bin/sh\n" + body)
    path.chmod(0o755)
    return path


def running(pid: int) -> bool:
    """Whether a process is alive (a zombie, killed and waiting for its reaper, is not)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, ProcessLookupError):
        return False


def test_a_hung_compiler_is_killed_with_its_children_and_not_tried_again(cache, tmp_path, monkeypatch):
    """Its whole process group is ended (the child it started too), and other processes are not held up."""
    runs, child = tmp_path / "runs", tmp_path / "child"
    slow = script(tmp_path / "slow-cc", f"echo run >> {runs}\nsleep 30 &\necho $! > {child}\nwait\n")
    monkeypatch.setenv("CC", str(slow))
    monkeypatch.setattr(_compiled, "TIMEOUT_S", 0.5)
    started = time.perf_counter()
    built, backend = compile_function(function("flexctrl_test_hung"))
    pid = int(child.read_text())
    try:
        assert backend == f"casadi-vm (C compiler {slow} failed: no library after 0.5 s (its processes were ended))"
        deadline = time.monotonic() + 5
        while running(pid) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert not running(pid), "the compiler's child is still running"
    finally:
        if running(pid):
            os.kill(pid, 9)
    assert time.perf_counter() - started < 5
    assert not list(cache.glob("*.so")) and not list(cache.glob(".build-*"))
    _compiled._DONE.clear()  # another process, the same cache
    started = time.perf_counter()
    built, again = compile_function(function("flexctrl_test_hung_other"))
    assert time.perf_counter() - started < 0.3 and runs.read_text() == "run\n"  # not run again
    assert re.fullmatch(rf"casadi-vm \(C compiler {re.escape(str(slow))} failed: no library after 0\.5 s \(its "
                        rf"processes were ended\) \(\d+ s ago\); not tried again before 3600 s have passed or "
                        rf"{re.escape(str(cache))}/\.failed-\w+ is removed\)", again), again


def test_a_failed_compiler_is_remembered_until_it_expires_or_changes(cache, tmp_path, monkeypatch):
    runs = tmp_path / "runs"
    broken = script(tmp_path / "broken-cc", f"echo run >> {runs}\necho 'broken compiler' >&2\nexit 1\n")
    monkeypatch.setenv("CC", str(broken))
    f = function("flexctrl_test_broken")
    assert compile_function(f)[1] == f"casadi-vm (C compiler {broken} failed: broken compiler)"
    _compiled._DONE.clear()
    assert "not tried again" in compile_function(f)[1] and runs.read_text().count("run") == 1
    marker = next(cache.glob(".failed-*"))
    hours_ago = time.time() - 2 * 3600
    os.utime(marker, (hours_ago, hours_ago))  # expired: tried again
    _compiled._DONE.clear()
    assert compile_function(f)[1] == f"casadi-vm (C compiler {broken} failed: broken compiler)"
    assert runs.read_text().count("run") == 2
    _compiled._DONE.clear()
    assert "not tried again" in compile_function(f)[1] and runs.read_text().count("run") == 2
    script(broken, f"echo run >> {runs}\nexit 1\n# fixed, or a new version: another size\n")
    _compiled._DONE.clear()
    assert compile_function(f)[1] == f"casadi-vm (C compiler {broken} failed: exit status 1)"
    assert runs.read_text().count("run") == 3


def test_a_compiler_that_writes_no_library_is_named_not_the_cache(cache, tmp_path, monkeypatch):
    idle = script(tmp_path / "idle-cc", "exit 0\n")
    monkeypatch.setenv("CC", str(idle))
    built, backend = compile_function(function("flexctrl_test_idle"))
    assert backend == f"casadi-vm (C compiler {idle} exited 0 but wrote no library)"


# ---------------------------------------------------------------- who may choose what is loaded


def test_a_folder_above_the_cache_of_another_user_is_refused(tmp_path, monkeypatch):
    theirs = tmp_path / "theirs"
    theirs.mkdir(mode=0o755)
    os.chown(theirs, NOBODY, NOBODY)  # they could rename the cache folder away and put theirs in its place
    monkeypatch.setenv("FLEXCTRL_CACHE_DIR", str(theirs / "cache"))
    with pytest.raises(OSError, match=rf"^{re.escape(str(theirs))} belongs to another user \(uid {NOBODY}\)"):
        _compiled.cache_dir()
    assert not (theirs / "cache").exists()  # refused before anything was made there
    _, backend = compile_function(function("flexctrl_test_theirs"))
    assert backend.startswith("casadi-vm (no usable cache directory: ") or find_compiler() is None


@pytest.mark.parametrize("mode, refused", [(0o777, True), (0o775, True), (0o1777, False), (0o755, False)])
def test_a_folder_above_the_cache_others_can_write_to_is_refused_unless_sticky(tmp_path, monkeypatch, mode,
                                                                               refused):
    """Like /tmp, a sticky folder lets others add entries but not rename or remove the user's."""
    shared = tmp_path / "shared"
    shared.mkdir()
    shared.chmod(mode)
    monkeypatch.setenv("FLEXCTRL_CACHE_DIR", str(shared / "cache"))
    if refused:
        with pytest.raises(OSError, match=rf"^{re.escape(str(shared))} is writable by other users \(mode {mode:o}\)"):
            _compiled.cache_dir()
    else:
        assert _compiled.cache_dir() == shared / "cache"
        assert (shared / "cache").stat().st_mode & 0o777 == 0o700


def test_a_cache_folder_of_another_user_is_refused(tmp_path, monkeypatch):
    theirs = tmp_path / "cache"
    theirs.mkdir(mode=0o700)
    os.chown(theirs, NOBODY, NOBODY)
    monkeypatch.setenv("FLEXCTRL_CACHE_DIR", str(theirs))
    with pytest.raises(OSError, match=rf"^{re.escape(str(theirs))} belongs to another user \(uid {NOBODY}\)"):
        _compiled.cache_dir()


def test_a_symlinked_cache_path_is_resolved_once_and_a_later_swap_refused(tmp_path, monkeypatch):
    private = tmp_path / "private"
    private.mkdir(mode=0o700)
    (tmp_path / "link").symlink_to(private)
    monkeypatch.setenv("FLEXCTRL_CACHE_DIR", str(tmp_path / "link" / "cache"))
    assert _compiled.cache_dir() == private / "cache"  # followed when resolved: then checked as what it is
    resolve = os.path.realpath

    def resolve_then_swap(path):  # what another process could do between the resolution and the walk
        resolved = resolve(path)
        private.rename(tmp_path / "moved")
        private.symlink_to(tmp_path / "moved")
        return resolved

    monkeypatch.setattr(_compiled.os.path, "realpath", resolve_then_swap)
    with pytest.raises(OSError, match=rf"^{re.escape(str(private))} is no longer a folder"):
        _compiled.cache_dir()


@pytest.fixture
def planted(tmp_path_factory):
    """A foreign shared library whose constructor (run by dlopen, before any symbol is looked up) leaves a
    marker file: if the marker appears, another user's code ran in this process."""
    if find_compiler() is None:
        pytest.skip("no C compiler on this machine")
    folder = tmp_path_factory.mktemp("planted")
    marker = folder / "ran"
    (folder / "planted.c").write_text(
        '#include <stdio.h>\n'
        '__attribute__((constructor)) static void planted(void) {\n'
        f'  FILE *f = fopen("{marker}", "a"); if (f) {{ fputs("ran\\n", f); fclose(f); }}\n'
        '}\n')
    subprocess.run([*find_compiler(), "-shared", "-fPIC", "-o", str(folder / "planted.so"),
                    str(folder / "planted.c")], check=True)
    return (folder / "planted.so").read_bytes(), marker


def plant(folder: Path, library_name: str, data: bytes) -> None:
    """Another user's folder holding their library under the cache's name, with a matching checksum."""
    folder.mkdir(mode=0o755, exist_ok=True)
    for name, content in ((library_name, data),
                          (library_name[:-3] + ".sha256", hashlib.sha256(data).hexdigest().encode())):
        (folder / f".{name}").write_bytes(content)
        os.replace(folder / f".{name}", folder / name)  # a new file: never rewrite one that may be mapped
        os.chown(folder / name, NOBODY, NOBODY)
    os.chown(folder, NOBODY, NOBODY)


@pytest.mark.parametrize("swapped", ["the cache folder", "the library file"])
def test_a_swap_between_the_checks_and_the_load_does_not_load_a_planted_library(cache, tmp_path_factory,
                                                                              monkeypatch, planted, swapped):
    """The swap is made at the last moment, inside casadi.external: what is loaded was fixed before."""
    data, marker = planted
    f = function(f"flexctrl_test_swap_{swapped.split()[1]}")
    compile_function(f)
    good = next(cache.glob(f"{f.name()}-*.so"))
    theirs = tmp_path_factory.mktemp("theirs") / "cache"
    plant(theirs, good.name, data)
    external, loaded_from = ca.external, []

    def swap_then_load(name, path, *args):
        loaded_from.append(path)
        if len(loaded_from) > 1:
            pass  # swapped already
        elif swapped == "the cache folder":
            cache.rename(cache.with_name(f"{cache.name}-aside"))
            cache.symlink_to(theirs)
        else:
            for name_ in (good.name, good.with_suffix(".sha256").name):
                (cache / name_).unlink()
                (cache / name_).symlink_to(theirs / name_)
        return external(name, path, *args)

    monkeypatch.setattr(_compiled.ca, "external", swap_then_load)
    _compiled._DONE.clear()
    built, backend = compile_function(f)
    assert not marker.exists(), f"a planted library was loaded ({loaded_from})"
    assert backend == "compiled" and re.fullmatch(r"/proc/self/fd/\./\d+", loaded_from[0])
    assert_allclose(np.array(built([1.0, 2.0, 3.0])).ravel(), np.array(f([1.0, 2.0, 3.0])).ravel(), rtol=1e-15)


def test_a_cache_path_swapped_continuously_never_loads_a_planted_library(tmp_path_factory, monkeypatch,
                                                                         planted):
    """A thread keeps swapping a symlink on the cache path between the user's folder and another user's
    (holding a library of the cache's name with a matching checksum) while the cache is opened, checked
    and loaded from, 200 times, each through a path not loaded before (dlopen would reuse a loaded one)."""
    data, marker = planted
    root = tmp_path_factory.mktemp("race")
    good, theirs = root / "good", root / "theirs"
    good.mkdir(mode=0o700)
    monkeypatch.setenv("FLEXCTRL_CACHE_DIR", str(good / "cache"))
    f = function("flexctrl_test_race")
    compile_function(f)
    name = next((good / "cache").glob(f"{f.name()}-*.so")).name
    theirs.mkdir(mode=0o755)
    plant(theirs / "cache", name, data)
    os.chown(theirs, NOBODY, NOBODY)
    current, stop, swaps = [None], threading.Event(), [0]

    def swap():
        while not stop.is_set():
            link = current[0]
            if link is None:
                continue
            for target in (theirs, good):
                with contextlib.suppress(OSError):
                    os.symlink(target, link.with_name("next"))
                    os.replace(link.with_name("next"), link)
                    swaps[0] += 1

    backends = []
    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # the threads interleave between the cache's steps, not only at its ends
    swapper = threading.Thread(target=swap, daemon=True)
    started = time.perf_counter()
    swapper.start()
    try:
        for attempt in range(200):
            link = root / f"link-{attempt}"
            link.symlink_to(good)
            current[0] = link
            monkeypatch.setenv("FLEXCTRL_CACHE_DIR", str(link / "cache"))
            _compiled._DONE.clear()
            backends.append(compile_function(f)[1])
            if not (theirs / "cache" / name).exists() or (theirs / "cache" / name).stat().st_uid != NOBODY:
                plant(theirs / "cache", name, data)  # the old code unlinks and rebuilds where it looks
            assert not marker.exists(), f"a planted library was loaded at attempt {attempt}"
    finally:
        stop.set()
        swapper.join()
        sys.setswitchinterval(interval)
    elapsed = time.perf_counter() - started
    assert not marker.exists()
    assert swaps[0] > 200 and backends.count("compiled") > 20, (swaps[0], set(backends))
    assert all(b == "compiled" or b.startswith("casadi-vm (no usable cache directory: ") for b in backends)
    print(f"200 attempts, {swaps[0]} swaps, {backends.count('compiled')} compiled, {elapsed:.2f} s")


@needs_compiler
@pytest.mark.parametrize("memory", ["missing", "not executable"])
def test_without_usable_memory_files_the_verified_file_is_loaded(cache, monkeypatch, memory):
    """Kernels with vm.memfd_noexec (or no memfd_create): the verified file's own descriptor instead."""
    f = function(f"flexctrl_test_memfd_{memory.split()[-1]}")
    compile_function(f)

    def no_memory(symbol, data):
        if memory == "missing":
            raise OSError(38, "Function not implemented")
        fd = os.memfd_create("not-a-library")  # dlopen refuses it, as it refuses a non-executable one
        os.write(fd, b"not a library")
        return fd

    monkeypatch.setattr(_compiled, "_sealed_copy", no_memory)
    _compiled._DONE.clear()
    notes = []
    built, backend = compile_function(f, note=notes.append)
    assert backend == "compiled" and notes == []
    assert_allclose(np.array(built([1.0, 2.0, 3.0])).ravel(), np.array(f([1.0, 2.0, 3.0])).ravel(), rtol=1e-15)


def test_a_remembered_failure_does_not_stop_a_library_already_built(cache, tmp_path, monkeypatch):
    # a helper's slow build of another function left a failure marker, and every referee run on the machine fell
    # back to the virtual machine for an hour although their libraries were in the cache: the marker stops new
    # builds only
    f = function("flexctrl_test_built_before")
    built, backend = compile_function(f)
    assert backend == "compiled"
    broken = script(tmp_path / "broken-cc", "echo 'broken compiler' >&2\nexit 1\n")
    monkeypatch.setenv("CC", str(broken))
    _compiled._DONE.clear()
    assert compile_function(function("flexctrl_test_new_one"))[1].startswith("casadi-vm (C compiler")
    monkeypatch.delenv("CC")
    marker = next(cache.glob(".failed-*"))
    # the same marker now stands for the default compiler too (as a hung default compiler's would)
    default = _compiled._failure_marker(find_compiler())
    marker.rename(cache / default)
    _compiled._DONE.clear()
    again, backend = compile_function(f)
    assert backend == "compiled" and float(again([0.0, 1.0, 0.0])[0]) == float(built([0.0, 1.0, 0.0])[0])
    _compiled._DONE.clear()
    assert "not tried again" in compile_function(function("flexctrl_test_another"))[1]
