"""CasADi functions built to machine code by the system's C compiler, cached on disk.

A CasADi function is evaluated by CasADi's virtual machine (a few
nanoseconds per scalar operation, no compiler needed).  Where a C compiler is
found, :func:`compile_function` generates the function's C code with
CasADi's code generator, builds it into a shared library once and loads it
(``casadi.external``): the same arithmetic, several times faster.  The
library is named after a hash of its C source, the flags, the compiler and the
platform, in the per-user cache directory (``$FLEXCTRL_CACHE_DIR``, else
``$XDG_CACHE_HOME/flexctrl``, else ``~/.cache/flexctrl``), written atomically
with a checksum beside it, so a second run (or another process) loads it
without compiling and a damaged file is built again rather than loaded;
libraries unused for 30 days are removed when another is built.  The
compiler is ``$CC`` if set, else the first of ``cc``, ``gcc``, ``clang`` on the
``PATH``; ``FLEXCTRL_COMPILE=0`` turns compilation off.  Whatever goes wrong
(no compiler, a failed build, a cache directory that is not writable or not
private to the user, a library that does not load), the virtual machine runs
the function and the reason is returned.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import platform
import shlex
import shutil
import stat
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import casadi as ca

__all__ = ["cache_dir", "compile_function", "find_compiler"]

#: Optimisation flags: measured on the nonlinear residual (32 elements), -O1 runs 3.4x faster than -O0
#: (10.6 against 36 µs per call) and builds in 0.3 s; -O2 and -O3 gain under 15 % for up to twice the time.
FLAGS = ("-O1", "-fPIC", "-shared")
#: A build that takes longer is abandoned (they take 0.3 s): a hung compiler does not hang the run.
TIMEOUT_S = 60.0
#: Build folders of killed processes older than this are removed at the next build [s].
_STALE_S = 3600.0
#: Libraries not loaded for this long are removed at the next build (a changed residual leaves its old
#: library behind; one pruned by mistake is built again in a fraction of a second) [s].
_UNUSED_S = 30 * 86400.0


def cache_dir() -> Path:
    """Where compiled functions are kept (created, private to the user).

    Raises
    ------
    OSError
        It cannot be created, or another user could write to it (a library planted there would be loaded).
    """
    root = os.environ.get("FLEXCTRL_CACHE_DIR")
    if not root:
        base = os.environ.get("XDG_CACHE_HOME")
        if not base:
            try:
                base = Path.home() / ".cache"
            except RuntimeError as err:  # no HOME and no password entry
                raise OSError(f"no home directory for the cache ({err}); set FLEXCTRL_CACHE_DIR") from None
        root = Path(base) / "flexctrl"
    path = Path(root)
    path.mkdir(mode=0o700, parents=True, exist_ok=True)
    if hasattr(os, "getuid"):
        info = path.stat()
        if info.st_uid != os.getuid() or info.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
            raise OSError(f"{path} is writable by other users (expected a private folder, e.g. chmod 700)")
    return path


def _switched_off() -> bool:
    return os.environ.get("FLEXCTRL_COMPILE", "1").strip() == "0"


def find_compiler() -> list[str] | None:
    """The C compiler command (``$CC`` or ``cc``/``gcc``/``clang`` on the PATH), or None."""
    if _switched_off():
        return None
    if os.environ.get("CC"):
        command = shlex.split(os.environ["CC"])
        return command if command and shutil.which(command[0]) else None
    for name in ("cc", "gcc", "clang"):
        found = shutil.which(name)
        if found:
            return [found]
    return None


def compile_function(f: ca.Function, note=None) -> tuple[ca.Function, str]:
    """``f`` built to machine code (from the cache if it was built before), else ``f`` itself.

    Parameters
    ----------
    f : casadi.Function
        The function (its name is the library's symbol).
    note : callable, optional
        Called with one line before a build (e.g. print to stderr).

    Returns
    -------
    function : casadi.Function
        The compiled function, or ``f`` (CasADi's virtual machine).
    backend : str
        ``"compiled"``, or ``"casadi-vm (<why not compiled>)"``.
    """
    compiler = find_compiler()
    if compiler is None:
        if _switched_off():
            return f, "casadi-vm (FLEXCTRL_COMPILE=0)"
        if os.environ.get("CC"):
            return f, f"casadi-vm (CC={os.environ['CC']!r} is not a command on the PATH)"
        return f, "casadi-vm (no C compiler found: cc, gcc, clang; set CC)"
    try:
        directory = cache_dir()
    except OSError as err:
        return f, f"casadi-vm (no usable cache directory: {err})"
    memo = (id(f), tuple(compiler), str(directory))
    if memo not in _DONE:  # once per function, compiler and cache in a process (code generation costs 0.1 s)
        _DONE[memo] = f, _compile(f, compiler, directory, note)
    return _DONE[memo][1]


_DONE: dict = {}


def _checksum(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _compile(f: ca.Function, compiler: list[str], directory: Path, note) -> tuple[ca.Function, str]:
    generator = ca.CodeGenerator(f"{f.name()}.c", {"with_header": False})
    generator.add(f)
    source = generator.dump()
    key = hashlib.sha256("\0".join([source, *FLAGS, *compiler, ca.__version__, sys.platform,
                                    platform.machine()]).encode()).hexdigest()[:24]
    library = directory / f"{f.name()}-{key}.so"
    checksum = library.with_suffix(".sha256")
    for _ in range(2):
        try:
            intact = library.exists() and checksum.exists() and checksum.read_text().strip() == _checksum(library)
            if not intact:  # missing, or damaged (a truncated library would crash the process when loaded)
                library.unlink(missing_ok=True)
                failed = _build(source, library, checksum, compiler, directory, f, note)
                if failed:
                    return f, f"casadi-vm (C compiler {compiler[0]} failed: {failed})"
        except OSError as err:
            return f, f"casadi-vm (cache directory {directory}: {err})"
        try:
            loaded = ca.external(f.name(), str(library))
        except RuntimeError:  # intact but not loadable here: built again, once
            library.unlink(missing_ok=True)
            continue
        with contextlib.suppress(OSError):
            os.utime(library)  # its modification time is its last use: what pruning goes by
        return loaded, "compiled"
    return f, f"casadi-vm (the library built in {directory} does not load)"


def _build(source: str, library: Path, checksum: Path, compiler: list[str], directory: Path, f: ca.Function,
           note) -> str | None:
    """Compile ``source`` into ``library`` (atomically) and its checksum; the compiler's complaint, or None."""
    if note is not None:
        note(f"compiling {f.name()} (once, cached in {directory})")
    now = time.time()
    for stale in directory.glob(".build-*"):  # left by killed processes
        if now - stale.stat().st_mtime > _STALE_S:
            shutil.rmtree(stale, ignore_errors=True)
    for old in directory.glob("flexctrl_*.so"):  # ours only (a checksum beside it): the folder may be shared
        if old.with_suffix(".sha256").exists() and now - old.stat().st_mtime > _UNUSED_S:
            old.unlink(missing_ok=True)
            old.with_suffix(".sha256").unlink(missing_ok=True)
    with tempfile.TemporaryDirectory(dir=directory, prefix=".build-") as build:
        c_file, built = Path(build) / "source.c", Path(build) / "library.so"
        c_file.write_text(source)
        try:
            done = subprocess.run([*compiler, *FLAGS, "-o", str(built), str(c_file), "-lm"],
                                  capture_output=True, text=True, timeout=TIMEOUT_S)
        except subprocess.TimeoutExpired:
            return f"no library after {TIMEOUT_S:g} s"
        except OSError as err:
            return str(err)
        if done.returncode != 0:
            return (done.stderr.strip().splitlines() or [f"exit status {done.returncode}"])[0]
        summed = Path(build) / "library.sha256"
        summed.write_text(_checksum(built))
        # the checksum first: a library without its checksum (a crash between the two) is built again
        os.replace(summed, checksum)
        os.replace(built, library)  # atomic: another process sees no library or a whole one
    return None
