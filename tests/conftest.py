"""Shared fixtures. Numba's cache is srf's (srf/__init__.py: ~/.cache/srf/numba), so reruns skip compilation."""

import os
import shutil
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import pytest


@pytest.fixture(scope="session")
def tiny_store(tmp_path_factory) -> Path:
    """The doll acquired with the `tiny` preset (raw images kept) and built. Do not modify it:
    copy it with `store_copy` first."""
    from srf.acquire import acquire
    from srf.build import build

    path = tmp_path_factory.mktemp("stores") / "doll_tiny.srf"
    acquire(path, scene="doll", preset="tiny", keep_raw=True)
    build(str(path))
    return path


@pytest.fixture
def store_copy(tiny_store, tmp_path) -> Path:
    dst = tmp_path / "copy.srf"
    shutil.copytree(tiny_store, dst)
    return dst


@pytest.fixture(scope="session")
def demo_store(tmp_path_factory) -> Path:
    """The doll acquired with the `demo` preset and built (about a minute). Do not modify it.
    SRF_TEST_DEMO_STORE=out/demo/doll.srf reuses a built one (faster local iterations)."""
    if os.environ.get("SRF_TEST_DEMO_STORE"):
        return Path(os.environ["SRF_TEST_DEMO_STORE"]).resolve()
    from srf.acquire import acquire
    from srf.build import build

    path = tmp_path_factory.mktemp("stores") / "doll_demo.srf"
    acquire(path, scene="doll", preset="demo")
    build(str(path))
    return path


#: near acquisition lights of `near_store`, in object radii (the doll fits the unit sphere)
NEAR_DIST = 2.2


@pytest.fixture(scope="session")
def near_store(tmp_path_factory) -> Path:
    """The tiny doll lit by near point lights at NEAR_DIST radii along the tiny preset's light
    directions (an LED dome), acquired and built. Do not modify it."""
    from srf.acquire import acquire
    from srf.build import build
    from srf.rig import Rig, directions_of, get_preset

    r = get_preset("tiny").rig()
    pos = NEAR_DIST * r.light_dir
    rig = Rig(K=r.K, R=r.R, t=r.t, size=r.size, light_dir=directions_of(pos), light_rgb=r.light_rgb,
              name="near", meta=r.meta, light_pos=pos)
    path = tmp_path_factory.mktemp("stores") / "doll_near.srf"
    acquire(path, scene="doll", preset="tiny", rig=rig)
    build(str(path))
    return path
