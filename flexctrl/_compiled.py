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
``PATH``; ``FLEXCTRL_COMPILE=0`` turns compilation off.  A compiler that
fails (or hangs, :data:`TIMEOUT_S`) is remembered in the cache for
:data:`FAILED_S`, so other processes do not try it again.  Whatever goes wrong
(no compiler, a failed build, a cache directory that is not writable or not
private to the user, a library that does not load), the virtual machine runs
the function and the reason is returned.

Trust
-----
Loading a library runs its code, so nobody but the user (and root) may be able
to choose what is loaded.  The cache path is resolved once (``realpath``) and
then opened one component at a time from ``/`` (``O_DIRECTORY | O_NOFOLLOW``,
so a component swapped for a symlink afterwards is refused, not followed).
Every component must be owned by the user or root; a folder above the cache
may be writable by others only if it is sticky (``/tmp``: others can add
entries but not rename or remove ours); the cache folder itself must be the
user's and writable by nobody else.  Every later file operation (build, checksum,
prune, failure marker) is relative to that opened descriptor, so renaming or
replacing any path component after the check changes nothing.  The compiler
writes into a private folder made under it, and a library is loaded from the
bytes whose checksum was verified: they are read once from a descriptor
(``O_NOFOLLOW``), copied into a sealed memory file and loaded as
``/proc/self/fd/N``.  Platforms without ``/proc/self/fd`` run the virtual
machine.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import os
import platform
import secrets
import shlex
import shutil
import signal
import stat
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import casadi as ca

__all__ = ["cache_dir", "compile_function", "find_compiler"]

#: Optimisation flags: measured on the nonlinear residual (32 elements), -O1 runs 3.4x faster than -O0
#: (10.6 against 36 µs per call) and builds in 0.3 s; -O2 without errno for the square roots (CasADi's code
#: never reads errno; the results are bit-identical) runs 8 % faster than -O1 (paired, 60 rounds), building in
#: 1.1x its time (-O3: 9 %, 1.5x); the Newton iterations of the referee are over half of its run.
FLAGS = ("-O2", "-fno-math-errno", "-fPIC", "-shared")
#: A build that takes longer is abandoned and its process group killed (they take 0.3 s) [s].
TIMEOUT_S = 60.0
#: A compiler that failed is not tried again for this long by any process using the cache (a library it built
#: before still loads): a hung one would otherwise cost every run TIMEOUT_S.  A changed compiler (another file, size or time) is tried at
#: once; removing the ``.failed-*`` marker the reason names retries sooner [s].
FAILED_S = 3600.0
#: Build folders of killed processes older than this are removed at the next build [s].
_STALE_S = 3600.0
#: Libraries not loaded for this long are removed at the next build (a changed residual leaves its old
#: library behind; one pruned by mistake is built again in a fraction of a second) [s].
_UNUSED_S = 30 * 86400.0

# getattr: the module imports everywhere; where these are missing, _open_cache refuses
_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
_DIRECTORY = os.O_RDONLY | getattr(os, "O_DIRECTORY", 0) | _NOFOLLOW
# O_NONBLOCK: a FIFO in place of a file must not block the open
_READ = os.O_RDONLY | _NOFOLLOW | getattr(os, "O_NONBLOCK", 0)
_WRITE = os.O_WRONLY | os.O_CREAT | os.O_EXCL | _NOFOLLOW
_OTHERS_WRITE = stat.S_IWGRP | stat.S_IWOTH
#: Descriptors libraries were loaded through (see _external).
_PINNED: list[int] = []


@dataclass(frozen=True)
class _Target:
    """One function's library: its symbol, its C source and its two file names in the cache folder."""

    symbol: str
    source: str
    library: str
    checksum: str


def _configured_root() -> Path:
    root = os.environ.get("FLEXCTRL_CACHE_DIR")
    if root:
        return Path(root)
    base = os.environ.get("XDG_CACHE_HOME")
    if not base:
        try:
            base = Path.home() / ".cache"
        except RuntimeError as err:  # no HOME and no password entry
            raise OSError(f"no home directory for the cache ({err}); set FLEXCTRL_CACHE_DIR") from None
    return Path(base) / "flexctrl"


def _check_ancestor(fd: int, where: str) -> None:
    info = os.fstat(fd)
    if info.st_uid not in (os.getuid(), 0):
        raise OSError(f"{where} belongs to another user (uid {info.st_uid}): the cache folder beneath it "
                      f"could be replaced; set FLEXCTRL_CACHE_DIR to a folder of yours")
    if info.st_mode & _OTHERS_WRITE and not info.st_mode & stat.S_ISVTX:
        raise OSError(f"{where} is writable by other users (mode {stat.S_IMODE(info.st_mode):o}): the cache "
                      f"folder beneath it could be replaced; set FLEXCTRL_CACHE_DIR to a folder of yours")


def _open_cache() -> tuple[int, str]:
    """The cache folder opened (created if missing) through trusted folders only, and its resolved path.

    Raises
    ------
    OSError
        It cannot be created or opened, a folder on its way could be replaced by another user, or the
        folder itself is not private to the user.
    """
    if not (hasattr(os, "getuid") and hasattr(os, "O_DIRECTORY") and hasattr(os, "O_NOFOLLOW")):
        raise OSError("no owner checks or O_NOFOLLOW on this platform: a cache of libraries is not safe here")
    # resolved once: a symlink anywhere is followed here only, and whatever it led to is checked below
    path = os.path.realpath(_configured_root())
    fd = os.open("/", _DIRECTORY)
    where = "/"
    try:
        for name in Path(path).parts[1:]:
            _check_ancestor(fd, where)
            where = os.path.join(where, name)
            try:
                opened = os.open(name, _DIRECTORY, dir_fd=fd)
            except FileNotFoundError:
                with contextlib.suppress(FileExistsError):  # another process made it meanwhile
                    os.mkdir(name, 0o700, dir_fd=fd)
                opened = os.open(name, _DIRECTORY, dir_fd=fd)
            except OSError as err:
                if err.errno in (errno.ELOOP, errno.ENOTDIR):  # replaced since it was resolved
                    raise OSError(f"{where} is no longer a folder (a symlink or a file now)") from None
                raise
            os.close(fd)
            fd = opened
        info = os.fstat(fd)
        if info.st_uid != os.getuid():
            raise OSError(f"{path} belongs to another user (uid {info.st_uid}): a library they put there "
                          f"would be loaded; set FLEXCTRL_CACHE_DIR to a folder of yours")
        if info.st_mode & _OTHERS_WRITE:
            raise OSError(f"{path} is writable by other users (expected a private folder, e.g. chmod 700)")
    except BaseException:
        os.close(fd)
        raise
    return fd, path


def cache_dir() -> Path:
    """Where compiled functions are kept (created, private to the user), resolved.

    Returns
    -------
    pathlib.Path
        The folder, with symlinks resolved: the path that was checked.

    Raises
    ------
    OSError
        It cannot be created, or another user could write to it or replace a folder on its way (a
        library planted there would be loaded).
    """
    fd, path = _open_cache()
    os.close(fd)
    return Path(path)


def _switched_off() -> bool:
    return os.environ.get("FLEXCTRL_COMPILE", "1").strip() == "0"


def _compiler() -> tuple[list[str] | None, str]:
    """The compiler command, or None and why there is none (the reason's text)."""
    if _switched_off():
        return None, "FLEXCTRL_COMPILE=0"
    given = os.environ.get("CC")
    if given:
        try:
            command = shlex.split(given)
        except ValueError as err:  # an unbalanced quote
            return None, f"CC={given!r} cannot be read as a command: {err}"
        if command and shutil.which(command[0]):
            return command, ""
        return None, f"CC={given!r} is not a command on the PATH"
    for name in ("cc", "gcc", "clang"):
        found = shutil.which(name)
        if found:
            return [found], ""
    return None, "no C compiler found: cc, gcc, clang; set CC"


def find_compiler() -> list[str] | None:
    """The C compiler command (``$CC`` or ``cc``/``gcc``/``clang`` on the PATH), or None."""
    return _compiler()[0]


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
    compiler, why = _compiler()
    if compiler is None:
        return f, f"casadi-vm ({why})"
    if not os.path.isdir("/proc/self/fd"):
        return f, "casadi-vm (no /proc/self/fd to load a verified library from)"
    try:
        fd, directory = _open_cache()
    except OSError as err:
        return f, f"casadi-vm (no usable cache directory: {err})"
    try:
        memo = (id(f), tuple(compiler), directory)
        if memo not in _DONE:  # once per function, compiler and cache in a process (code generation: 0.1 s)
            _DONE[memo] = f, _compile(f, compiler, fd, directory, note)
        return _DONE[memo][1]
    finally:
        os.close(fd)


_DONE: dict = {}


def _target(f: ca.Function, compiler: list[str]) -> _Target:
    generator = ca.CodeGenerator(f"{f.name()}.c", {"with_header": False})
    generator.add(f)
    source = generator.dump()
    key = hashlib.sha256("\0".join([source, *FLAGS, *compiler, ca.__version__, sys.platform,
                                    platform.machine()]).encode()).hexdigest()[:24]
    return _Target(f.name(), source, f"{f.name()}-{key}.so", f"{f.name()}-{key}.sha256")


def _compile(f: ca.Function, compiler: list[str], fd: int, directory: str, note) -> tuple[ca.Function, str]:
    target = _target(f, compiler)
    # a library already built loads whatever a later build did: the remembered failure only stops new builds
    marker = _failure_marker(compiler)
    for _ in range(2):
        built = False
        try:
            found = _verified(fd, target)
            if found is None:  # missing, or damaged (a truncated library would crash the process when loaded)
                remembered = _remembered_failure(fd, marker)
                if remembered:
                    return f, (f"casadi-vm (C compiler {compiler[0]} {remembered}; not tried again before "
                               f"{FAILED_S:g} s have passed or {os.path.join(directory, marker)} is removed)")
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(target.library, dir_fd=fd)
                found = _build(target, compiler, fd, directory, note)
                if isinstance(found, str):
                    _remember_failure(fd, marker, found)
                    return f, f"casadi-vm (C compiler {compiler[0]} {found})"
                built = True
            file_fd, data = found
            try:
                loaded = _load(target.symbol, data, file_fd)
                with contextlib.suppress(OSError):
                    os.utime(file_fd)  # its modification time is its last use: what pruning goes by
            except RuntimeError:  # intact but not loadable here: built again, once
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(target.library, dir_fd=fd)
                if built:
                    _remember_failure(fd, marker, f"built a library that does not load ({target.library})")
                    break
                continue
            finally:
                os.close(file_fd)
        except OSError as err:
            return f, f"casadi-vm (cache directory {directory}: {err})"
        return loaded, "compiled"
    return f, f"casadi-vm (the library built in {directory} does not load)"


def _read_file(fd: int, name: str, limit: int | None = None) -> tuple[int, bytes]:
    """A regular file of the user's in the folder ``fd``, opened without following a symlink: (fd, bytes)."""
    opened = os.open(name, _READ, dir_fd=fd)
    try:
        info = os.fstat(opened)
        if not stat.S_ISREG(info.st_mode) or info.st_uid != os.getuid():
            raise FileNotFoundError(errno.ENOENT, "not a regular file of yours", name)
        with open(opened, "rb", closefd=False) as stream:
            data = stream.read(limit if limit is not None else -1)
    except BaseException:
        os.close(opened)
        raise
    return opened, data


def _verified(fd: int, target: _Target) -> tuple[int, bytes] | None:
    """The cached library, opened and read once, if its bytes match its checksum; else None."""
    try:
        summed, expected = _read_file(fd, target.checksum, 200)
        os.close(summed)
        opened, data = _read_file(fd, target.library)
    except (FileNotFoundError, NotADirectoryError):
        return None
    except OSError as err:
        if err.errno != errno.ELOOP:  # a symlink in its place: built again, never followed
            raise
        return None
    if expected.decode(errors="replace").strip() != hashlib.sha256(data).hexdigest():
        os.close(opened)
        return None
    return opened, data


def _load(symbol: str, data: bytes, file_fd: int) -> ca.Function:
    """The library whose bytes were verified, loaded from a sealed copy of those bytes.

    Where memory files are missing or not executable (``vm.memfd_noexec``), it is loaded through a
    duplicate of ``file_fd``, the verified file itself: a file of the user's in the user's private folder,
    which nobody else can change.

    Raises
    ------
    RuntimeError
        CasADi cannot load it.
    """
    try:
        memory = _sealed_copy(symbol, data)
    except (OSError, AttributeError):  # AttributeError: no memfd_create or sealing on this platform
        memory = None
    if memory is not None:
        try:
            return _external(symbol, memory)
        except RuntimeError:  # a non-executable memory file, or a library that does not load anywhere
            pass
    return _external(symbol, os.dup(file_fd))


def _sealed_copy(symbol: str, data: bytes) -> int:
    import fcntl  # POSIX only; the module imports everywhere

    memory = os.memfd_create(f"flexctrl-{symbol}", os.MFD_CLOEXEC | os.MFD_ALLOW_SEALING)
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(memory, view):]
        # sealed: the bytes loaded are the bytes whose checksum was verified, whoever holds the descriptor
        fcntl.fcntl(memory, fcntl.F_ADD_SEALS,
                    fcntl.F_SEAL_SHRINK | fcntl.F_SEAL_GROW | fcntl.F_SEAL_WRITE | fcntl.F_SEAL_SEAL)
    except BaseException:
        os.close(memory)
        raise
    return memory


def _external(symbol: str, fd: int) -> ca.Function:
    # never closed, even when the load fails (the library may be mapped): glibc's dlopen returns an
    # already loaded library of the same path without opening it, so a reused number would load the old one
    _PINNED.append(fd)
    # "./": CasADi appends ".so" to a name without a dot.  CasADi tries the path under each folder of
    # CASADI_PLUGIN_SEARCH_PATH, its own install folder and CASADIPATH before the path itself; it loads its
    # plugins from those folders, so whoever can write there gets code loaded anyway
    return ca.external(symbol, f"/proc/self/fd/./{fd}")


def _failure_marker(compiler: list[str]) -> str:
    """The marker file's name for this compiler and flags (its file's identity included: a fixed one is new)."""
    found = shutil.which(compiler[0])
    identity = ""
    with contextlib.suppress(OSError, TypeError):
        info = os.stat(found)
        identity = f"{os.path.realpath(found)}:{info.st_size}:{info.st_mtime_ns}"
    key = hashlib.sha256("\0".join([*compiler, *FLAGS, identity]).encode()).hexdigest()[:24]
    return f".failed-{key}"


def _remembered_failure(fd: int, marker: str) -> str | None:
    """Why this compiler failed, if it did less than FAILED_S ago (in any process using this cache)."""
    try:
        opened, text = _read_file(fd, marker, 2000)
    except (FileNotFoundError, NotADirectoryError):
        return None
    except OSError as err:
        if err.errno != errno.ELOOP:
            raise
        return None
    try:
        age = time.time() - os.fstat(opened).st_mtime
    finally:
        os.close(opened)
    if not 0 <= age < FAILED_S:
        return None
    return f"{text.decode(errors='replace').strip() or 'failed'} ({age:.0f} s ago)"


def _remember_failure(fd: int, marker: str, why: str) -> None:
    temporary = f"{marker}.{secrets.token_hex(8)}"
    with contextlib.suppress(OSError):  # not remembered: tried again next time, no worse than before
        _write_file(fd, temporary, why.encode())
        os.replace(temporary, marker, src_dir_fd=fd, dst_dir_fd=fd)  # atomic: no reader sees half of it


def _write_file(fd: int, name: str, data: bytes) -> None:
    opened = os.open(name, _WRITE, 0o600, dir_fd=fd)
    with open(opened, "wb") as stream:
        stream.write(data)


def _tidy(fd: int) -> None:
    """Remove build folders of killed processes and libraries unused for a month."""
    now = time.time()
    names = os.listdir(fd)
    for name in names:
        with contextlib.suppress(OSError):
            info = os.stat(name, dir_fd=fd, follow_symlinks=False)
            if name.startswith(".build-") and now - info.st_mtime > _STALE_S:  # left by killed processes
                shutil.rmtree(name, dir_fd=fd, ignore_errors=True)
            # ours only (a checksum beside it): the folder may be shared with other tools
            elif (name.startswith("flexctrl_") and name.endswith(".so") and name[:-3] + ".sha256" in names
                  and now - info.st_mtime > _UNUSED_S):
                os.unlink(name, dir_fd=fd)
                os.unlink(name[:-3] + ".sha256", dir_fd=fd)


def _build(target: _Target, compiler: list[str], fd: int, directory: str, note) -> tuple[int, bytes] | str:
    """Compile ``target`` into the cache folder ``fd`` (atomically, with its checksum).

    Returns
    -------
    library : (int, bytes) or str
        The new library's descriptor and bytes, or what went wrong (``"failed: <the compiler's complaint>"``).
    """
    if note is not None:
        note(f"compiling {target.symbol} (once, cached in {directory})")
    _tidy(fd)
    build = f".build-{secrets.token_hex(8)}"
    os.mkdir(build, 0o700, dir_fd=fd)  # private, made by us under the verified folder
    try:
        build_fd = os.open(build, _DIRECTORY, dir_fd=fd)
        try:
            _write_file(build_fd, "source.c", target.source.encode())
            failed = _run(compiler, build_fd)
            if failed:
                return failed
            try:
                opened, data = _read_file(build_fd, "library.so")
            except FileNotFoundError:
                return "exited 0 but wrote no library"
            _write_file(build_fd, "library.sha256", hashlib.sha256(data).hexdigest().encode())
            # the checksum first: a library without its checksum (a crash between the two) is built again
            os.replace("library.sha256", target.checksum, src_dir_fd=build_fd, dst_dir_fd=fd)
            os.replace("library.so", target.library, src_dir_fd=build_fd, dst_dir_fd=fd)  # atomic: whole or none
            return opened, data
        finally:
            os.close(build_fd)
    finally:
        shutil.rmtree(build, dir_fd=fd, ignore_errors=True)


def _run(compiler: list[str], build_fd: int) -> str | None:
    """Run the compiler in the build folder ``build_fd``; what went wrong, or None."""
    found = shutil.which(compiler[0])
    # absolute: the compiler runs in the build folder, where a relative CC would not be found
    command = [os.path.abspath(found) if found else compiler[0], *compiler[1:]]
    try:
        # the build folder by its descriptor (the child's /proc/self is its own, holding the same
        # descriptor until exec): no path to it that another process could redirect
        process = subprocess.Popen([*command, *FLAGS, "-o", "library.so", "source.c", "-lm"],
                                   cwd=f"/proc/self/fd/{build_fd}", stdin=subprocess.DEVNULL,
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                   start_new_session=True)
    except OSError as err:
        return f"failed: {err}"
    try:
        _, complaint = process.communicate(timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired:
        # the whole group, before the compiler is reaped (so its id cannot be reused): cc1, as, ld or
        # whatever a wrapper started would otherwise run on, holding the pipes
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(process.pid, signal.SIGKILL)
        process.communicate()
        return f"failed: no library after {TIMEOUT_S:g} s (its processes were ended)"
    if process.returncode != 0:
        return f"failed: {(complaint.strip().splitlines() or [f'exit status {process.returncode}'])[0]}"
    return None
