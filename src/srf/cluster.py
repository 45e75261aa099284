"""Dask clusters for distributed work (frames of `srf animate`, views of `srf build`).

Frames and views are independent: each task opens the store from its path or URL itself, so
nothing large travels through the scheduler, and the coordinating process does all writes to
shared state (the store's codes) or writes each result atomically (frames).
"""

from __future__ import annotations

from srf.errors import InputError

#: Local worker processes srf starts at most.
MAX_WORKERS = 256


def check_cluster_args(scheduler: str | None, workers: int | None) -> None:
    """InputError (one line) unless at most one of them is given, ``workers`` is in
    1..MAX_WORKERS and ``scheduler`` looks like an address (``tcp://host:port`` or ``host:port``).
    Cheap: callers check before any work, even when there may be nothing to distribute."""
    if scheduler is not None and workers is not None:
        raise InputError("give --scheduler or --workers, not both")
    if workers is not None and (isinstance(workers, bool) or not 1 <= int(workers) <= MAX_WORKERS):
        raise InputError(f"--workers must be between 1 and {MAX_WORKERS}, got {workers}")
    if scheduler is not None:
        import re

        if not re.fullmatch(r"(?:(?:tcp|tls|inproc|ucx|ws|wss)://)?[A-Za-z0-9_.\-\[\]:]+:\d{1,5}", scheduler.strip()):
            raise InputError(f"--scheduler {scheduler!r} is not an address (expected tcp://host:port)")


def dask_client(scheduler: str | None = None, workers: int | None = None):
    """(client, cluster): a client of the scheduler at ``scheduler`` (an address such as
    tcp://host:8786), or of a new local cluster of ``workers`` single-threaded worker processes
    (cluster is then returned so the caller closes it). InputError naming an address that cannot
    be reached within 5 s."""
    if (scheduler is None) == (workers is None):
        raise InputError("give a scheduler address or a number of workers (one of them)")
    try:
        from distributed import Client, LocalCluster
    except ImportError:  # pragma: no cover - a declared dependency
        raise InputError("distributed work needs dask[distributed] (pip install 'dask[distributed]')") from None
    if scheduler is not None:
        try:
            return Client(scheduler, timeout="5s"), None
        except (OSError, TimeoutError, ValueError) as e:
            raise InputError(f"cannot reach the Dask scheduler at {scheduler}: {e}") from None
    if int(workers) < 1:
        raise InputError(f"--workers must be at least 1, got {workers}")
    # no dashboard: bokeh is not a dependency
    cluster = LocalCluster(n_workers=int(workers), threads_per_worker=1, processes=True,
                           dashboard_address=None)
    return Client(cluster), cluster


def close(client, cluster) -> None:
    if client is not None:
        client.close()
    if cluster is not None:
        cluster.close()
