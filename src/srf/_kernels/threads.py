"""Parallel blocks of one-thread kernels on Python threads.

Some kernels run their one-thread (``nogil``) form over blocks of their work on a pool of
Python threads instead of as ``prange`` kernels: the same parallel work, without compiling a
parallel variant of each (a cold frame's compilation spent about 30 of its 88 s on the
parallel variants of decoding and execution). The pool has Numba's thread count
(``NUMBA_NUM_THREADS``); blocks are taken as threads free up.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numba

_POOL: ThreadPoolExecutor | None = None
_POOL_SIZE = 0


def n_threads() -> int:
    """Threads of the parallel blocks: Numba's thread count."""
    return max(1, numba.get_num_threads())


def run_blocks(fn, n: int, n_blocks: int) -> None:
    """fn(i0, i1) over n_blocks contiguous blocks of range(n) (n_blocks clipped to [1, n]), in
    parallel on :func:`n_threads` Python threads; on the calling thread when one block or one
    thread. fn must release the GIL (a ``nogil`` kernel) to run in parallel."""
    global _POOL, _POOL_SIZE
    n = int(n)
    nb = max(1, min(int(n_blocks), n))
    if n <= 0:
        return
    if nb == 1 or n_threads() == 1:
        fn(0, n)
        return
    if _POOL is None or _POOL_SIZE != n_threads():
        _POOL_SIZE = n_threads()
        _POOL = ThreadPoolExecutor(max_workers=_POOL_SIZE, thread_name_prefix="srf-kernels")
    futures = [_POOL.submit(fn, n * b // nb, n * (b + 1) // nb) for b in range(nb)]
    for f in futures:
        f.result()
