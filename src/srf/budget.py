"""Budgets: a command's peak memory and its work, estimated before it starts (design §15).

A command that would need more memory than :func:`memory_limit` is refused with one line before
it allocates anything (rather than growing until the kernel's OOM killer ends it), and an
acquisition estimated to run longer than :data:`MAX_WORK_HOURS` asks for ``--force``.

The limit defaults to :data:`DEFAULT_SHARE` of the machine's memory (the smaller of the physical
memory and a cgroup's limit); ``SRF_MEMORY_LIMIT`` overrides it: bytes with an optional K, M, G
or T suffix (``12G``), or a share of the machine's memory (``0.8``).

The estimates are linear models fitted to measured peaks (``/usr/bin/time -f %M``; the figures
are in docs/measurements.md, "Trust"), rounded up: they decide refusals, not allocations.
"""

from __future__ import annotations

import os
import re

from srf.errors import InputError

__all__ = ["DEFAULT_SHARE", "MAX_WORK_HOURS", "machine_memory", "memory_limit", "check_memory",
           "check_work", "render_bytes", "acquire_bytes", "build_bytes", "acquire_seconds", "gb"]

#: Share of the machine's memory a command may plan to use unless SRF_MEMORY_LIMIT says otherwise.
DEFAULT_SHARE = 0.5
#: An acquisition estimated to take longer asks for --force.
MAX_WORK_HOURS = 24.0

# render: a fixed part (interpreter, Numba, the store's surfels and rig), the code cache, and per
# output pixel the splat buffers, deferred shading and tone mapping: 2.9 GB measured at
# 4096 x 4096 on the demo store (140 bytes a pixel above a 0.5 GB base)
_RENDER_BASE = 600 << 20
_RENDER_PER_PIXEL = 180
_RENDER_PER_SURFEL = 400
# acquisition of one view: the light stage's images in float32 (L x H x W x 3), their float16
# copy, the codec's work arrays (about 3 more copies), and the rays of every sample
_ACQ_BASE = 400 << 20
_ACQ_PER_IMAGE_VALUE = 4 * 5
_ACQ_PER_SAMPLE = 200
# rays traced per sample (primary and shadow rays: 3.4 measured on the demo preset) and the rate
# of a two-core laptop (0.6 Mrays/s measured)
_RAYS_PER_SAMPLE = 3.4
_RAYS_PER_SECOND = 0.6e6


def gb(n: float) -> str:
    """Bytes as GiB with one decimal (MiB below 1 GiB, three significant digits beyond 10^6 GiB)."""
    g = n / (1 << 30)
    if g < 1:
        return f"{n / (1 << 20):.1f} MiB"
    return f"{g:.1f} GiB" if g < 1e6 else f"{g:.3g} GiB"


def _cgroup_limit() -> int | None:
    for f in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            text = open(f).read().strip()
        except OSError:
            continue
        if text.isdigit() and int(text) < 1 << 60:
            return int(text)
    return None


def machine_memory() -> int:
    """Bytes of memory this process can have: physical memory, or a cgroup's smaller limit."""
    try:
        phys = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        phys = 8 << 30
    cg = _cgroup_limit()
    return min(phys, cg) if cg else phys


_SUFFIX = {"": 1, "K": 1 << 10, "M": 1 << 20, "G": 1 << 30, "T": 1 << 40}


def memory_limit() -> int:
    """The memory a command may plan to use (bytes): ``SRF_MEMORY_LIMIT`` or
    :data:`DEFAULT_SHARE` of :func:`machine_memory`. InputError for a malformed variable."""
    text = os.environ.get("SRF_MEMORY_LIMIT", "").strip()
    if not text:
        return int(DEFAULT_SHARE * machine_memory())
    m = re.fullmatch(r"(\d+(?:\.\d*)?)\s*([KMGT]?)B?", text.upper())
    if not m:
        raise InputError(f"SRF_MEMORY_LIMIT={text!r}: expected bytes (e.g. 12G, 800M) or a share of "
                         "the machine's memory (e.g. 0.8)")
    x, suffix = float(m.group(1)), m.group(2)
    if not suffix and x <= 1.0:
        if x <= 0:
            raise InputError(f"SRF_MEMORY_LIMIT={text!r}: a share must be in (0, 1]")
        return int(x * machine_memory())
    return int(x * _SUFFIX[suffix])


def check_memory(what: str, need: float) -> None:
    """InputError (one line) when ``what`` would need more than :func:`memory_limit` bytes."""
    limit = memory_limit()
    if need > limit:
        env = os.environ.get("SRF_MEMORY_LIMIT", "").strip()
        src = (f"SRF_MEMORY_LIMIT={env}" if env
               else f"{DEFAULT_SHARE:.0%} of this machine's {gb(machine_memory())}; set SRF_MEMORY_LIMIT to change it")
        raise InputError(f"{what} needs about {gb(need)} of memory, beyond the limit of {gb(limit)} ({src})")


def check_work(what: str, seconds: float, force: bool) -> None:
    """InputError (one line) when ``what`` is estimated to take longer than
    :data:`MAX_WORK_HOURS` and ``force`` is not given."""
    if seconds > MAX_WORK_HOURS * 3600 and not force:
        raise InputError(f"{what} would take about {seconds / 3600:.0f} hours on this kind of machine "
                         f"(beyond {MAX_WORK_HOURS:g} h); pass --force to run it anyway")


def render_bytes(width: int, height: int, n_surfels: int = 0, cache_mb: float = 0.0) -> float:
    """Peak bytes of rendering one frame of width x height pixels from a store of n_surfels
    surfels with a code cache of cache_mb megabytes."""
    return (_RENDER_BASE + cache_mb * (1 << 20) + _RENDER_PER_SURFEL * n_surfels
            + _RENDER_PER_PIXEL * float(width) * float(height))


def acquire_bytes(n_lights: int, width: int, height: int, spp: int, views: int = 1) -> float:
    """Peak bytes of acquiring ``views`` views at once (srf acquire renders one view while it
    encodes the last: 2)."""
    px = float(width) * float(height)
    return _ACQ_BASE + views * (_ACQ_PER_IMAGE_VALUE * n_lights * px * 3 + _ACQ_PER_SAMPLE * px * spp * spp)


def build_bytes(n_views: int, n_lights: int, width: int, height: int, hull_resolution: int) -> float:
    """Peak bytes of a build: every view's coverage in float32 twice (read, and carved from),
    the carving grid (8 bytes a voxel), and one view's images and codec work arrays."""
    px = float(width) * float(height)
    return (_ACQ_BASE + 2 * 4 * n_views * px + 8 * float(hull_resolution) ** 3
            + _ACQ_PER_IMAGE_VALUE * n_lights * px * 3)


def acquire_seconds(n_views: int, width: int, height: int, spp: int) -> float:
    """Estimated seconds of an acquisition (ray tracing dominates)."""
    return n_views * float(width) * float(height) * spp * spp * _RAYS_PER_SAMPLE / _RAYS_PER_SECOND
