"""The decoded-chunk cache of deferred execution (design §12).

A decoded chunk (a cache slot, ``srf._kernels.shading``) stays compact: per pixel the codes'
8-bit coefficients, unpacked, each colour row only as wide as that row's largest rank in the
chunk (``widths``); per codec tile its 8-bit basis rows (transposed, k innermost), its colour
rotation times scales as float32 and its ranks; and the coverage. The execution turns the
integers into light: an operation's corner costs O(K) per channel, the light sum O(K) per light
entry and codec tile.

Slots are sized by each chunk's own widths (a chunk of low rank takes a fraction of the
largest), so the cache is an arena of ``cache_bytes`` bytes in which chunks load one after
another and wrap around at its end, evicting the oldest first (first in first out: in sorted
order a frame accesses each chunk once, so recency and age differ little).
"""

from __future__ import annotations

import numpy as np

from srf.errors import InputError
from srf.render.options import DEFAULTS
from srf.render.source import SLOT_ALIGN, ChunkGeometry

__all__ = ["DEFAULT_CACHE_BYTES", "SLOT_ALIGN", "ChunkCache", "slot_sizes"]

#: Default byte budget of a decoded-chunk cache: ``RenderOptions.cache_mb`` (the renderer passes
#: its options' budget).
DEFAULT_CACHE_BYTES = int(DEFAULTS.cache_mb * 2**20)


def slot_sizes(widths: np.ndarray, g: ChunkGeometry) -> np.ndarray:
    """Bytes of each chunk's slot (n_chunks,) i8 from its row widths (n_chunks, 3): ranks
    (4 per codec tile and row), coverage (4 T^2), colour factors (36 Kc per codec tile), basis
    rows (L Kc per codec tile) and coefficients (T^2 (K0 + K1 + K2)), Kc = max(K0, K1, K2);
    rounded up to :data:`SLOT_ALIGN`."""
    w = np.asarray(widths, np.int64)
    Kc, Ks = w.max(axis=1), w.sum(axis=1)
    T, n2, L = g.tile, g.nc * g.nc, g.n_lights
    n = 4 * (3 * n2 + T * T + 9 * n2 * Kc) + n2 * L * Kc + T * T * Ks
    return (n + SLOT_ALIGN - 1) // SLOT_ALIGN * SLOT_ALIGN


class ChunkCache:
    """Decoded chunks in an arena of ``cache_bytes`` bytes (slots sized by ``widths``, the row
    widths of each chunk (n_chunks, 3), ``CodeChunkSource.row_widths``; None: every chunk at
    the store's largest rank), first in first out. ``cache_bytes=None`` makes an unlimited
    cache: it starts small and :func:`execute` grows it to hold every chunk a frame needs, so
    nothing is ever evicted. A cache can be kept across frames: chunks resident from the last
    frame are hits.

    State (``srf._kernels.shading.arena_access``): ``off`` (n_chunks,) i8 each chunk's byte
    offset (-1: not resident), ``ring`` (n_chunks,) i4 the resident chunks in load order,
    ``st`` = (head, front, count, capacity) i8.
    """

    def __init__(self, geometry: ChunkGeometry, cache_bytes: int | None = DEFAULT_CACHE_BYTES,
                 widths: np.ndarray | None = None):
        g = geometry
        self.geometry = g
        if widths is None:
            widths = np.full((g.n_chunks, 3), g.k_eff, np.int32)
        widths = np.ascontiguousarray(widths, np.int32)
        if widths.shape != (g.n_chunks, 3) or widths.min(initial=0) < 0 or widths.max(initial=0) > g.k_eff:
            raise InputError(f"ChunkCache: widths must be (n_chunks, 3) = ({g.n_chunks}, 3) in [0, {g.k_eff}]")
        self.widths = widths
        self.sizes = slot_sizes(widths, g)
        self.largest = int(self.sizes.max(initial=SLOT_ALIGN))
        total = int(self.sizes.sum())
        self.unlimited = cache_bytes is None
        if self.unlimited:
            cap = min(total, 64 * self.largest)
        else:
            if isinstance(cache_bytes, bool) or not isinstance(cache_bytes, (int, np.integer)):
                raise InputError(f"cache_bytes must be an integer or None, got {cache_bytes!r}")
            if int(cache_bytes) < self.largest:
                raise InputError(f"cache_bytes={cache_bytes} holds no decoded chunk "
                                 f"(the largest takes {self.largest} bytes)")
            cap = min(int(cache_bytes), total) // SLOT_ALIGN * SLOT_ALIGN
        self._allocate(max(cap, self.largest))
        if not self.unlimited:
            # reserve the budget now: the pages of a fresh allocation are mapped on first write,
            # which would otherwise land in the first frame's decode (measured 0.7 s for 256 MB
            # in a VM whose host maps guest memory lazily; ~0.1 s elsewhere)
            self.arena.fill(0)
        self.ring = np.zeros(g.n_chunks, np.int32)
        self.off = np.full(g.n_chunks, -1, np.int64)
        self.st = np.zeros(4, np.int64)
        self.clear()

    def _allocate(self, cap: int, keep: int = 0) -> None:
        """A new arena of cap bytes, keeping the first ``keep`` bytes of the old one."""
        arena = np.zeros(int(cap), np.uint8)
        if keep:
            arena[:keep] = self.arena[:keep]
        self.arena = arena
        # the kernels' views of it: 8-bit codes, float32 factors and coverage, int32 ranks
        self.A8 = arena.view(np.int8)
        self.Af = arena.view(np.float32)
        self.Ai = arena.view(np.int32)

    def grow(self, need: int) -> None:
        """Make room for ``need`` more bytes of slots (an unlimited cache only), keeping what is
        resident."""
        head, cap = int(self.st[0]), int(self.st[3])
        want = head + int(need)
        if want <= cap:
            return
        if not self.unlimited:
            raise InputError("ChunkCache.grow: a cache with a byte budget has a fixed size")
        from srf import budget

        def total(n):
            return float(n) + budget.render_bytes(0, 0)

        # doubling keeps the copies amortized, unless that alone would pass the memory limit
        doubled = max(want, 2 * cap)
        new = doubled if total(doubled) <= budget.memory_limit() else want
        budget.check_memory(f"an unbounded chunk cache of {new / 2**20:,.0f} MB", total(new))
        new = (new + SLOT_ALIGN - 1) // SLOT_ALIGN * SLOT_ALIGN
        self._allocate(new, keep=head)
        self.st[3] = new

    @property
    def slots(self) -> tuple[np.ndarray, ...]:
        """What the kernels take after the positions: (widths, A8, Af, Ai)."""
        return self.widths, self.A8, self.Af, self.Ai

    @property
    def nbytes(self) -> int:
        return int(self.st[3])

    @property
    def resident(self) -> int:
        return int(self.st[2])

    def resident_chunks(self) -> np.ndarray:
        """Ids of the resident chunks, oldest first."""
        front, count = int(self.st[1]), int(self.st[2])
        return self.ring[(front + np.arange(count)) % len(self.ring)].copy()

    def clear(self) -> None:
        """Forget every resident chunk."""
        self.off.fill(-1)
        self.st[:] = (0, 0, 0, len(self.arena))

    def state(self) -> tuple[np.ndarray, ...]:
        """The arena's state (off, ring, st), as ``arena_access`` takes it."""
        return self.off, self.ring, self.st

    def state_copy(self) -> tuple[np.ndarray, ...]:
        """Copies of the state, for simulations."""
        return tuple(a.copy() for a in self.state())
