"""A STREAM-like probe of the machine's memory bandwidth (``srf bench``), with its twin.

The triad ``a = b + s c`` over float64 arrays much larger than the caches moves 24 bytes per
element (two reads, one write; STREAM's convention, which leaves out the write-allocate read).
"""

from __future__ import annotations

import numba
import numpy as np
from numba import prange


@numba.njit(cache=True, parallel=True)
def triad(a, b, c, s):
    """a[i] = b[i] + s * c[i] over (n,) f8 arrays, in parallel."""
    for i in prange(a.shape[0]):
        a[i] = b[i] + s * c[i]


def triad_ref(a, b, c, s):
    """NumPy twin of :func:`triad`."""
    np.multiply(c, s, out=a)
    a += b
