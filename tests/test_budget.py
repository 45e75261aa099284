"""Budgets: memory limits parse, estimates refuse beyond them in one line, before any work."""

import json

import pytest
from typer.testing import CliRunner

from srf import budget
from srf.cli import app
from srf.errors import InputError

runner = CliRunner()


def test_memory_limit_default_and_overrides(monkeypatch):
    monkeypatch.delenv("SRF_MEMORY_LIMIT", raising=False)
    total = budget.machine_memory()
    assert total > 0
    assert budget.memory_limit() == int(budget.DEFAULT_SHARE * total)
    for text, want in (("12G", 12 << 30), ("800M", 800 << 20), ("1.5g", int(1.5 * (1 << 30))),
                       ("2048", 2048), ("0.25", int(0.25 * total)), ("1", total), ("3TB", 3 << 40)):
        monkeypatch.setenv("SRF_MEMORY_LIMIT", text)
        assert budget.memory_limit() == want, text
    for bad in ("abc", "-1G", "0", "12Q", "1e9"):
        monkeypatch.setenv("SRF_MEMORY_LIMIT", bad)
        with pytest.raises(InputError, match="SRF_MEMORY_LIMIT"):
            budget.memory_limit()


def test_check_memory_names_need_limit_and_override(monkeypatch):
    monkeypatch.setenv("SRF_MEMORY_LIMIT", "1G")
    budget.check_memory("x", 1 << 29)
    with pytest.raises(InputError) as ei:
        budget.check_memory("rendering a 9x9 frame", 3 << 30)
    msg = str(ei.value)
    assert "\n" not in msg and "3.0 GiB" in msg and "1.0 GiB" in msg and "SRF_MEMORY_LIMIT=1G" in msg


def test_estimates_grow_with_the_work():
    assert budget.render_bytes(4096, 4096) > 4 * budget.render_bytes(1024, 1024) - 4 * budget._RENDER_BASE
    # measured: 2.9 GB peak at 4096 x 4096 on the demo store; the model must not undercut it
    assert budget.render_bytes(4096, 4096, 67_581, 256) > 2.9e9
    assert budget.acquire_bytes(60, 512, 512, 2) > budget.acquire_bytes(30, 128, 128, 2)
    # the demo preset took 55 s here; the doll preset 31 min
    assert 20 < budget.acquire_seconds(150, 128, 128, 2) < 200
    assert 900 < budget.acquire_seconds(432, 512, 512, 2) < 7200


def test_work_beyond_a_day_needs_force():
    budget.check_work("x", 3600.0, force=False)
    budget.check_work("x", 1e9, force=True)
    with pytest.raises(InputError, match="--force"):
        budget.check_work("acquiring", 1e6, force=False)


def test_render_beyond_the_limit_is_refused_before_reading_the_store(tmp_path, monkeypatch):
    monkeypatch.delenv("SRF_MEMORY_LIMIT", raising=False)
    out = tmp_path / "x.png"
    # the store path does not exist: the size is refused first
    res = runner.invoke(app, ["render", str(tmp_path / "nothing.srf"), "-o", str(out), "--size", "16384x16384"])
    assert res.exit_code == 2 and "memory" in res.output and len(res.output.strip().splitlines()) == 1
    assert not out.exists()


def test_render_within_an_explicit_limit_is_refused(tiny_store, tmp_path, monkeypatch):
    monkeypatch.setenv("SRF_MEMORY_LIMIT", "100M")
    out = tmp_path / "x.png"
    res = runner.invoke(app, ["render", str(tiny_store), "-o", str(out), "--size", "64x64"])
    assert res.exit_code == 2 and "SRF_MEMORY_LIMIT=100M" in res.output, res.output
    assert not out.exists()


def test_acquisition_of_more_than_a_day_asks_for_force(tmp_path):
    rig = tmp_path / "big.json"
    rig.write_text(json.dumps({"srf_rig": 1, "turntable": {
        "camera_elevations_deg": [0, 20, 40, 60], "steps": 5000, "width": 512, "height": 512}}))
    out = tmp_path / "big.srf"
    # 20,000 views of 512 x 512 pixels at the demo preset's 2 x 2 samples: about 33 hours
    res = runner.invoke(app, ["acquire", "--preset", "demo", "--rig", str(rig), "-o", str(out)])
    assert res.exit_code == 2 and "--force" in res.output and "hours" in res.output, res.output
    assert not out.exists() and not (tmp_path / "big.srf.partial").exists()


def test_build_beyond_the_limit_is_refused_and_changes_nothing(store_copy, monkeypatch):
    import hashlib

    def digest():
        h = hashlib.sha256()
        for f in sorted(store_copy.rglob("*")):
            if f.is_file():
                h.update(str(f.relative_to(store_copy)).encode() + f.read_bytes())
        return h.hexdigest()

    before = digest()
    monkeypatch.setenv("SRF_MEMORY_LIMIT", "100M")
    res = runner.invoke(app, ["build", str(store_copy), "--force"])
    assert res.exit_code == 2 and "building 24 views" in res.output, res.output
    assert digest() == before
    assert budget.build_bytes(432, 60, 512, 512, 128) > budget.build_bytes(150, 30, 128, 128, 128)


def test_unbounded_cache_checks_its_growth(tiny_store, monkeypatch):
    """An unbounded chunk cache is not charged the whole store up front (a frame touches a
    fraction of it: 5.7 GB of the doll preset's 51 GB of decoded codes); each growth is checked
    against the limit instead, and refused in one line beyond it."""
    from srf.render.cache import ChunkCache
    from srf.render.source import CodeChunkSource
    from srf.store import SrfStore

    g = CodeChunkSource(SrfStore.open(tiny_store)).geometry
    c = ChunkCache(g, None)  # starts at 64 of the largest slots
    S = g.slot_bytes
    assert c.nbytes == 64 * S and g.n_chunks > 200
    room = budget.render_bytes(0, 0) + 100 * S
    monkeypatch.setattr(budget, "memory_limit", lambda: int(room))
    c.grow(90 * S)
    assert c.nbytes == 90 * S  # doubling (128) would pass the limit: exactly what is needed
    with pytest.raises(InputError, match="unbounded chunk cache") as ei:
        c.grow(g.n_chunks * S)
    assert "\n" not in str(ei.value)
    assert c.nbytes == 90 * S
