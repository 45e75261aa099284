"""Parallel loops of independent ranges on Python threads, for kernels compiled without
``parallel=True``.

A kernel whose parallel loop runs independent blocks (each writing only its own rows of the
outputs) is one serial kernel ``fn(lo, hi, *args)`` over the blocks ``lo <= b < hi``, compiled
with ``nogil=True``, that :func:`run_ranges` calls on consecutive parts of the range from
``numba.get_num_threads()`` threads at once (the caller's and a pool's). The results are those
of the parfor it replaces (each block computes the same thing on whichever thread), and the
compile is the serial kernel's alone: a parfor also types and optimizes its loop body in Numba's
parfor passes and generates it twice more (its gufunc, and the function that launches the
gufunc, each link the body and everything it calls and run LLVM over all of it). On the demo
doll's first frame that was 2 to 3 times the serial kernel's compile time (the camera search
15 -> 6 s, the chunk decode 14 -> 4 s; ``srf bench`` ``numba_compile_s`` with an empty cache).
The one-thread path of a small batch is the same kernel over the whole range.

:func:`borrow` and :func:`keep` give such a kernel its arrays as Numba gives a parfor's gufunc
its own: views without an owner (no reference count), so that the views and the inlined helpers
of its inner loops do not each pay an atomic increment and decrement of a shared count (the
light weights ran 25 % slower without, the camera search 10 %).
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor, wait

import numba
from numba.core import cgutils, types
from numba.extending import intrinsic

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

    ex = _executor(t - 1)
    futs = [ex.submit(drain) for _ in range(t - 1)]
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


@intrinsic
def borrow(typingctx, arr):
    """``borrow(a)`` in a kernel: the array a without its owner (a view of the same data with
    no reference count and no parent object), as a parfor's loop body gets its arrays. Whatever
    holds a must keep it alive while the view is used: an argument of the kernel (its caller
    holds it), or an array of the kernel's own passed to :func:`keep` after the last use."""
    if not isinstance(arr, types.Array):
        return None

    def codegen(context, builder, sig, args):
        a = context.make_array(sig.args[0])(context, builder, value=args[0])
        a.meminfo = cgutils.get_null_value(a.meminfo.type)
        a.parent = cgutils.get_null_value(a.parent.type)
        return a._getvalue()

    return arr(arr), codegen


@intrinsic
def keep(typingctx, owners):
    """``keep(x)`` in a kernel: does nothing, but x (an array, or a tuple of them) lives (is not
    freed) until this point, so :func:`borrow` views of it may be used before it."""
    def codegen(context, builder, sig, args):
        return context.get_dummy_value()

    return types.none(owners), codegen
