"""Parallel loops of independent ranges on Python threads, for kernels compiled without
``parallel=True``.

A kernel whose parallel loop runs independent blocks (each writing only its own rows of the
outputs) can be one serial kernel ``fn(lo, hi, *args)`` over the blocks ``lo <= b < hi``,
compiled with ``nogil=True``, that :func:`run_ranges` calls on consecutive parts of the range
from ``numba.get_num_threads()`` threads at once (the caller's and a pool's). The results are
those of the parfor (each block computes the same thing wherever it runs), and the compile is
the serial kernel's: a parfor costs two more optimized and generated copies of the whole loop
body (its gufunc and the function that launches it, each linking the body and everything it
calls) and Numba's parfor passes over the body, which took the larger kernels from 4 to 12 s
of LLVM time each (``srf bench``'s ``numba_compile_s`` with an empty cache). The one-thread
path of a small batch is the same kernel over the whole range.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor, wait

import numba

_lock = threading.Lock()
_pool: ThreadPoolExecutor | None = None
_pool_size = 0
_pool_pid = -1


def _executor(n: int) -> ThreadPoolExecutor:
    """A pool of at least n threads (a new one in a forked child: the parent's threads do not
    exist there)."""
    global _pool, _pool_size, _pool_pid
    with _lock:
        if _pool is None or _pool_size < n or _pool_pid != os.getpid():
            old = _pool if _pool_pid == os.getpid() else None
            _pool = ThreadPoolExecutor(max_workers=n, thread_name_prefix="srf-kernel")
            _pool_size, _pool_pid = n, os.getpid()
            if old is not None:
                old.shutdown(wait=False)
        return _pool


def run_ranges(fn, lo: int, hi: int, *args, parts: int | None = None, threads: int | None = None) -> None:
    """Call ``fn(a, b, *args)`` over [lo, hi) cut into ``parts`` consecutive ranges [a, b) of
    equal size (default: one per thread), on ``threads`` threads at once (default: Numba's
    thread count), the calling thread one of them; each thread takes the next range until
    none is left. fn must release the GIL (``nogil=True``) and ``fn(lo, hi)`` must do what the
    parts do one after the other (it is the call on one thread). Returns when every range is
    done; an error raised by one is raised again after all have finished (they share the
    outputs)."""
    lo, hi = int(lo), int(hi)
    n = hi - lo
    t = numba.get_num_threads() if threads is None else int(threads)
    p = t if parts is None else int(parts)
    p = max(1, min(p, n))
    t = max(1, min(t, p))
    if t == 1:
        fn(lo, hi, *args)
        return
    bounds = [lo + n * i // p for i in range(p + 1)]
    todo = iter(range(p))
    take = threading.Lock()

    def drain():
        while True:
            with take:
                i = next(todo, -1)
            if i < 0:
                return
            fn(bounds[i], bounds[i + 1], *args)

    futs = [_executor(t - 1).submit(drain) for _ in range(t - 1)]
    err = None
    try:
        drain()
    except BaseException as e:  # the other threads finish first: they write the same outputs
        err = e
        with take:
            for _ in todo:  # no new ranges
                pass
    wait(futs)
    if err is not None:
        raise err
    for f in futs:
        f.result()
