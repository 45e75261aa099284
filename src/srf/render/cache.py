"""The decoded-chunk cache of deferred execution (design §12).

A decoded chunk (a cache slot, ``srf._kernels.shading``) stays compact: per pixel the codes'
8-bit coefficients, unpacked (``Q``), per codec tile its 8-bit basis rows (``B``, transposed,
k innermost), its colour rotation times scales as float32 (``F``) and its ranks (``R``), and the
coverage (``M``). The execution turns the integers into light: an operation's corner costs O(K)
per channel, the light sum O(K) per light entry and codec tile. Slots have a fixed size (the
store's largest rank Ke), so a byte budget is a number of slots.
"""

from __future__ import annotations

import numpy as np

from srf.errors import InputError
from srf.render.options import DEFAULTS
from srf.render.source import ChunkGeometry

__all__ = ["DEFAULT_CACHE_BYTES", "ChunkCache"]

#: Default byte budget of a decoded-chunk cache: ``RenderOptions.cache_mb`` (the renderer passes
#: its options' budget).
DEFAULT_CACHE_BYTES = int(DEFAULTS.cache_mb * 2**20)

_SLOT_ARRAYS = ("Q", "B", "F", "M", "R")


class ChunkCache:
    """Decoded chunks in ``n_slots`` fixed-size slots (``geometry.slot_bytes`` each) with LRU
    eviction, for a byte budget ``cache_bytes``. ``cache_bytes=None`` makes an unlimited cache:
    it starts small and :func:`execute` grows it to hold every chunk a frame needs, so nothing
    is ever evicted. A cache can be kept across frames: chunks resident from the last frame are
    hits."""

    def __init__(self, geometry: ChunkGeometry, cache_bytes: int | None = DEFAULT_CACHE_BYTES):
        g = geometry
        self.geometry = g
        self.unlimited = cache_bytes is None
        if self.unlimited:
            S = min(g.n_chunks, 64)
        else:
            if isinstance(cache_bytes, bool) or not isinstance(cache_bytes, (int, np.integer)):
                raise InputError(f"cache_bytes must be an integer or None, got {cache_bytes!r}")
            S = min(g.n_chunks, int(cache_bytes) // g.slot_bytes)
            if S < 1:
                raise InputError(f"cache_bytes={cache_bytes} holds no decoded chunk "
                                 f"(one takes {g.slot_bytes} bytes)")
        self.n_slots = S
        T, nc, Ke, L = g.tile, g.nc, g.k_eff, g.n_lights
        self.Q = np.zeros((S, T, T, 3, Ke), np.int8)
        self.B = np.zeros((S, nc, nc, L, Ke), np.int8)
        self.F = np.zeros((S, nc, nc, 3, 3, Ke), np.float32)
        self.M = np.zeros((S, T, T), np.float32)
        self.R = np.zeros((S, nc, nc, 3), np.int32)
        if not self.unlimited:
            # reserve the budget now: the pages of a fresh allocation are mapped on first write,
            # which would otherwise land in the first frame's decode (measured 0.7 s for 256 MB
            # in a VM whose host maps guest memory lazily; ~0.1 s elsewhere)
            for a in self.slots:
                a.fill(0)
        self.clear()

    def grow(self, n_slots: int) -> None:
        """Make room for n_slots chunks (an unlimited cache only), keeping what is resident; the
        new empty slots go to the LRU end, so they fill before anything is evicted."""
        S, S2 = self.n_slots, min(int(n_slots), self.geometry.n_chunks)
        if S2 <= S:
            return
        if not self.unlimited:
            raise InputError("ChunkCache.grow: a cache with a byte budget has a fixed size")
        from srf import budget

        def need(n):
            return float(n) * self.geometry.slot_bytes + budget.render_bytes(0, 0)

        # doubling keeps the copies amortized, unless that alone would pass the memory limit
        doubled = min(max(S2, 2 * S), self.geometry.n_chunks)
        if need(doubled) <= budget.memory_limit():
            S2 = doubled
        budget.check_memory(f"an unbounded chunk cache of {S2:,} chunks", need(S2))
        for name in _SLOT_ARRAYS:
            a = getattr(self, name)
            b = np.zeros((S2,) + a.shape[1:], a.dtype)
            b[:S] = a
            setattr(self, name, b)
        new = np.arange(S, S2, dtype=np.int32)
        self.slot_chunk = np.concatenate([self.slot_chunk, np.full(S2 - S, -1, np.int32)])
        tail = int(self.ends[1])
        self.next = np.concatenate([self.next, new + 1])
        self.next[tail] = S
        self.next[-1] = -1
        self.prev = np.concatenate([self.prev, new - 1])
        self.prev[S] = tail
        self.ends[1] = S2 - 1
        self.n_slots = S2

    @property
    def slots(self) -> tuple[np.ndarray, ...]:
        """The slot arrays (Q, B, F, M, R), in the order the kernels take them."""
        return tuple(getattr(self, name) for name in _SLOT_ARRAYS)

    @property
    def nbytes(self) -> int:
        return self.n_slots * self.geometry.slot_bytes

    def clear(self) -> None:
        """Forget every resident chunk."""
        S = self.n_slots
        self.chunk_slot = np.full(self.geometry.n_chunks, -1, np.int32)
        self.slot_chunk = np.full(S, -1, np.int32)
        # list from the head (most recent) S - 1 down to the tail 0: slots fill in order 0, 1, ...
        self.prev = np.arange(1, S + 1, dtype=np.int32)
        self.prev[-1] = -1
        self.next = np.arange(-1, S - 1, dtype=np.int32)
        self.ends = np.array([S - 1, 0], np.int32)

    def lru_state(self) -> tuple[np.ndarray, ...]:
        """Copies of the LRU state (chunk_slot, slot_chunk, prev, next, ends), for simulations."""
        return tuple(a.copy() for a in (self.chunk_slot, self.slot_chunk, self.prev, self.next, self.ends))

    @property
    def resident(self) -> int:
        return int(np.count_nonzero(self.slot_chunk >= 0))
