"""Acquisition settings: the one place their defaults live.

:class:`AcquireSettings` is what an acquisition does beyond the rig (supersampling, the
impostor's carving grid and surfel spacing, the store's chunk tile, the codec's tile, rank and
PSNR target); presets (``srf.rig.PRESETS``) choose some of them, a store records all of them
(``attrs["settings"]``), and build and render read them back with :meth:`AcquireSettings.from_attrs`.
The codec target's default is :data:`srf.codec.TARGET_PSNR_DB`.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import TYPE_CHECKING

from srf import codec
from srf.errors import StoreError

if TYPE_CHECKING:
    from srf.rig import Preset

__all__ = ["AcquireSettings", "CODEC_PSNR_RANGE", "TARGET_PSNR_DB", "check_codec_psnr"]

#: The default codec target (dB), :data:`srf.codec.TARGET_PSNR_DB`.
TARGET_PSNR_DB = codec.TARGET_PSNR_DB


#: The codec targets a store may ask for (dB, the codec's PSNR): below, the codes are useless;
#: above, int8 codes fall short of the target (from about 55 dB at 30 lights).
CODEC_PSNR_RANGE = (20.0, 60.0)


def check_codec_psnr(db) -> float:
    """A codec PSNR target (dB) checked against :data:`CODEC_PSNR_RANGE`; StoreError otherwise."""
    lo, hi = CODEC_PSNR_RANGE
    try:
        x = float(db)
    except (TypeError, ValueError):
        raise StoreError(f"codec PSNR target must be a number of dB, got {db!r}") from None
    if not (lo <= x <= hi):
        raise StoreError(f"codec PSNR target must be in [{lo:g}, {hi:g}] dB, got {db!r}")
    return x


@dataclass(frozen=True)
class AcquireSettings:
    """What an acquisition does beyond the rig; stored in the store's ``settings`` attribute."""

    spp: int = 2
    hull_resolution: int = 128
    surfel_spacing_px: float = 1.0
    tile: int = 16
    codec_tile: int = codec.DEFAULT_TILE
    k_max: int = 32
    target_psnr_db: float = codec.TARGET_PSNR_DB
    keep_raw: bool = False
    #: Carving tolerance in [0, 0.5) (srf.impostor.hull). Only ``srf build --carve-tolerance``
    #: records it in a store (not :meth:`as_attrs`, which resuming an acquisition compares).
    carve_tolerance: float = 0.0

    @staticmethod
    def from_preset(p: Preset, keep_raw: bool = False,
                    codec_psnr_db: float | None = None) -> "AcquireSettings":
        db = codec_psnr_db if codec_psnr_db is not None else p.codec_psnr_db
        extra = {} if db is None else {"target_psnr_db": check_codec_psnr(db)}
        return AcquireSettings(spp=p.spp, hull_resolution=p.hull_resolution,
                               surfel_spacing_px=p.surfel_spacing_px, tile=p.tile,
                               keep_raw=keep_raw, **extra)

    @staticmethod
    def from_attrs(attrs: dict) -> "AcquireSettings":
        """The settings a store records (``SrfStore.settings``); keys a store lacks (older
        stores) take the defaults above."""
        names = {f.name for f in fields(AcquireSettings)}
        return AcquireSettings(**{k: v for k, v in attrs.items() if k in names})

    def as_attrs(self) -> dict:
        return {"spp": self.spp, "hull_resolution": self.hull_resolution,
                "surfel_spacing_px": self.surfel_spacing_px, "codec_tile": self.codec_tile,
                "k_max": self.k_max, "target_psnr_db": self.target_psnr_db}
