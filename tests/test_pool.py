"""srf._kernels.pool: the parallel ranges on Python threads and the borrowed arrays."""

import threading

import numba
import numpy as np
import pytest

from srf._kernels.pool import borrow, keep, run_ranges
from srf._kernels.prefetch import prefetch


@numba.njit(nogil=True)
def _mark(a, b, hits, tag):
    for i in range(a, b):
        hits[i] += 1
        tag[i] = i % 7


def _record(calls, lock):
    def fn(a, b, out):
        with lock:
            calls.append((a, b, threading.get_ident()))
        out[a:b] += 1
    return fn


@pytest.mark.parametrize("lo, hi", [(0, 0), (0, 1), (3, 17), (0, 1000)])
@pytest.mark.parametrize("parts, threads", [(None, None), (None, 1), (None, 2), (1, 2), (5, 2), (64, 3)])
def test_run_ranges_covers_the_range_once_in_consecutive_parts(lo, hi, parts, threads):
    calls, lock = [], threading.Lock()
    out = np.zeros(max(hi, 1), np.int64)
    run_ranges(_record(calls, lock), lo, hi, out, parts=parts, threads=threads)
    np.testing.assert_array_equal(out[lo:hi], 1)
    assert not out[:lo].any() and not out[hi:].any()
    spans = sorted((a, b) for a, b, _ in calls)
    assert spans[0][0] == lo and spans[-1][1] == hi
    assert all(b0 == a1 for (_, b0), (a1, _) in zip(spans, spans[1:]))
    t = numba.get_num_threads() if threads is None else threads
    want = max(1, min(t if parts is None else parts, hi - lo))
    assert len(calls) == (1 if min(t, want) == 1 else want)  # one thread: one call over everything
    sizes = [b - a for a, b in spans]
    assert len(calls) == 1 or max(sizes) - min(sizes) <= 1


def test_run_ranges_runs_a_nogil_kernel_on_several_threads():
    hits = np.zeros(10_000, np.int64)
    tag = np.zeros(10_000, np.int64)
    run_ranges(_mark, 0, len(hits), hits, tag, parts=16, threads=2)
    np.testing.assert_array_equal(hits, 1)
    np.testing.assert_array_equal(tag, np.arange(10_000) % 7)


@pytest.mark.parametrize("bad", [0, 3])
def test_run_ranges_raises_a_parts_error_after_the_other_parts(bad):
    done, lock = [], threading.Lock()

    def fn(a, b):
        if a == bad:
            raise ValueError(f"part {a}")
        with lock:
            done.append(a)

    with pytest.raises(ValueError, match=f"part {bad}"):
        run_ranges(fn, 0, 4, parts=4, threads=2)
    assert len(done) <= 3  # no part ran twice, and none is still running


@numba.njit(nogil=True)
def _borrowed_sum(x, out):
    y = borrow(x)
    own = (np.arange(x.shape[0], dtype=np.float64),)
    z = borrow(own[0])
    s = 0.0
    for i in range(y.shape[0]):
        v = y[i:]  # a view of a borrowed array: no reference count
        s += v[0] * z[i]
    keep(own)
    out[0] = s


def test_borrowed_arrays_read_the_same_data():
    x = np.random.default_rng(0).random(1000)
    out = np.zeros(1)
    _borrowed_sum(x, out)
    assert out[0] == pytest.approx(float(np.dot(x, np.arange(1000.0))), rel=1e-12)


@numba.njit
def _prefetched_sum(x, ahead):
    s = 0.0
    for i in range(x.shape[0]):
        if i + ahead < x.shape[0]:
            prefetch(x, np.uint64(i + ahead))
        s += x[i]
    return s


@numba.njit
def _plain_sum(x):
    s = 0.0
    for i in range(x.shape[0]):
        s += x[i]
    return s


def test_prefetch_is_a_hint_that_changes_no_value():
    x = np.random.default_rng(3).random(10_000)
    assert _prefetched_sum(x, 16) == _plain_sum(x)  # the same sum, in the same order


def test_prefetch_takes_only_contiguous_arrays():
    with pytest.raises(numba.core.errors.TypingError):
        _prefetched_sum(np.zeros((100, 2))[:, 0], 4)
