"""Where a sweep's samples are computed: a local Dask cluster of single-threaded workers, or a scheduler by address.

A sweep's samples (each a full FE model of a perturbed arm, verified by a
closed-loop move) are independent: they run on Dask workers, one BLAS thread
each so that the cores are shared by processes, not by threads fighting over
them.  This module starts a local cluster (:func:`local_cluster`, capped at
:data:`MAX_WORKERS_PER_CORE` processes per core), checks a scheduler address
before anything connects (:func:`check_scheduler`: ``tcp://HOST:PORT``,
``tls://HOST:PORT`` or an in-process ``inproc://`` one), and connects with a
short timeout (:func:`sweep_client`), so that a wrong address is one refused
option, not a 30 s wait.
"""

from __future__ import annotations

import logging
import math
import os
import re
from collections.abc import Iterator
from contextlib import contextmanager

from ._validate import whole_number
from .errors import RequestError

__all__ = ["CONNECT_TIMEOUT_S", "MAX_WORKERS_PER_CORE", "WORKER_WAIT_S", "check_scheduler", "check_workers",
           "local_cluster", "max_workers", "pin_blas", "sweep_client"]

#: Local worker processes per core at most (each one is a Python process of ~100 MB importing flexctrl).
MAX_WORKERS_PER_CORE = 4

#: Longest wait for a scheduler to answer [s] (a shorter ``distributed.comm.timeouts.connect`` wins).
CONNECT_TIMEOUT_S = 10.0

#: Longest wait for a scheduler's first worker [s].
WORKER_WAIT_S = 60.0

_SCHEMES = ("tcp", "tls")
_HOST = re.compile(r"^(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+)$")
_FORMS = "tcp://HOST:PORT or tls://HOST:PORT (a Dask scheduler's address)"


def max_workers() -> int:
    """Most local worker processes one sweep starts: :data:`MAX_WORKERS_PER_CORE` per core."""
    return MAX_WORKERS_PER_CORE * (os.cpu_count() or 1)


def check_workers(workers, name: str = "--workers") -> int:
    """``workers`` as an int in ``1 … max_workers()``, else refused naming ``name``."""
    cap = max_workers()
    return whole_number(name, workers, 1, cap, what=f"a whole number of local worker processes >= 1 and <= {cap} "
                                                    f"({MAX_WORKERS_PER_CORE} per core on this machine)")


def check_scheduler(address) -> str:
    """A Dask scheduler address, checked for its form before anything connects.

    Parameters
    ----------
    address : str
        ``tcp://HOST:PORT``, ``tls://HOST:PORT``, ``inproc://…`` (a scheduler
        in this process), or ``HOST:PORT`` (read as ``tcp://``).  ``HOST`` a
        name, an IPv4 address or a bracketed IPv6 one; ``PORT`` in 1 … 65535.

    Returns
    -------
    str
        The address (``tcp://`` prefixed when it had no scheme).

    Raises
    ------
    RequestError
        Any other form (``http://…``, no port, a port out of range, spaces), naming ``--scheduler``.
    """
    def refuse(why: str) -> RequestError:
        return RequestError(f"--scheduler {address!r:.80}: {why}: expected {_FORMS}")

    if not isinstance(address, str):
        raise refuse("not a string")
    scheme, sep, rest = address.partition("://")
    if not sep:
        scheme, rest = "tcp", address
    if scheme == "inproc" and rest and len(address) <= 300 and not any(c.isspace() for c in rest):
        return address
    if scheme not in _SCHEMES:
        raise refuse(f"scheme {scheme!r:.20}")
    host, colon, port = rest.rpartition(":")
    if not colon or not port.isdigit() or not port.isascii():
        raise refuse("no PORT")
    if len(port) > 5 or not 1 <= int(port) <= 65535:
        raise refuse(f"port {port[:8]}")
    if len(host) > 253 or not _HOST.match(host):
        raise refuse(f"host {host!r:.40}")
    return address if sep else f"tcp://{address}"


def local_cluster(workers: int, processes: bool = True):
    """A ``distributed.LocalCluster`` on 127.0.0.1: ``workers`` single-threaded worker processes, no dashboard.

    Parameters
    ----------
    workers : int
        Worker processes, 1 … :func:`max_workers` (each with one thread and,
        through its nanny, ``OMP/OPENBLAS/MKL_NUM_THREADS=1`` set before numpy loads).
    processes : bool
        ``False``: worker threads in this process instead (no start-up cost; for small sweeps).

    Returns
    -------
    distributed.LocalCluster
        Close it (or use it as a context manager).
    """
    workers = check_workers(workers, "workers")
    import dask
    from distributed import LocalCluster

    # Dask's nannies start workers with MALLOC_TRIM_THRESHOLD_=65536, which makes glibc hand every freed
    # array back to the OS: each sample's many mid-sized numpy temporaries then cost 20 % more (measured:
    # 45.8 against 37.8 ms per 32-element sample in one process). A sweep's memory is small and steady.
    with dask.config.set({"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}):
        # the scheduler's HTTP endpoint would otherwise try port 8787 (and warn when another cluster has it)
        return LocalCluster(n_workers=workers, threads_per_worker=1, processes=processes, host="127.0.0.1",
                            protocol="tcp://", dashboard_address=None,
                            scheduler_kwargs={"dashboard_address": "127.0.0.1:0"}, silence_logs=logging.ERROR)


def _connect_timeout() -> float:
    import dask
    from dask.utils import parse_timedelta

    configured = parse_timedelta(dask.config.get("distributed.comm.timeouts.connect", CONNECT_TIMEOUT_S), "s")
    return min(CONNECT_TIMEOUT_S, configured) if configured and math.isfinite(configured) else CONNECT_TIMEOUT_S


@contextmanager
def _remote(address: str) -> Iterator[tuple[object, int, str]]:
    from distributed import Client

    timeout = _connect_timeout()
    try:
        client = Client(address, timeout=timeout)
    except (OSError, ValueError) as exc:  # refused, timed out, an address Dask cannot use
        reason = str(exc).splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise RequestError(f"--scheduler {address!r}: cannot connect within {timeout:g} s: {reason:.200}") from None
    try:
        try:
            client.wait_for_workers(1, timeout=WORKER_WAIT_S)
        except (OSError, TimeoutError):
            raise RequestError(f"--scheduler {address!r}: no worker joined within {WORKER_WAIT_S:g} s: expected a "
                               "scheduler with workers") from None
        yield client, len(client.scheduler_info()["workers"]), address
    finally:
        client.close()


@contextmanager
def sweep_client(scheduler: str | None, workers: int) -> Iterator[tuple[object, int, str]]:
    """A Dask client on ``scheduler``, or on a local cluster of ``workers`` single-threaded worker processes.

    Parameters
    ----------
    scheduler : str or None
        A checked address (:func:`check_scheduler`), or ``None`` for a local cluster.
    workers : int
        Local cluster size (checked: :func:`check_workers`).

    Yields
    ------
    client : distributed.Client
    workers : int
        Workers it has.
    address : str
        ``"local"`` or the scheduler's address.

    Raises
    ------
    RequestError
        A scheduler that does not answer within :data:`CONNECT_TIMEOUT_S`, or has no
        worker within :data:`WORKER_WAIT_S`, named as ``--scheduler``.
    """
    if scheduler is not None:
        with _remote(scheduler) as connected:
            yield connected
        return
    from distributed import Client

    cluster = local_cluster(workers)
    try:
        client = Client(cluster)
        try:
            yield client, workers, "local"
        finally:
            client.close()
    finally:
        cluster.close()


_BLAS_PINNED = False


def pin_blas(client_pid: int) -> None:
    """One BLAS thread in this worker process (the nanny's environment already asks for it; threadpoolctl enforces it).

    Not in the caller's own process (a threaded in-process cluster): its BLAS is its business.
    """
    global _BLAS_PINNED
    if _BLAS_PINNED or os.getpid() == client_pid:
        return
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # optional: OMP/OPENBLAS/MKL_NUM_THREADS=1 are set before the worker starts
        pass
    else:
        threadpool_limits(limits=1)
    _BLAS_PINNED = True
