"""RenderOptions is the one source of render defaults: the scene-file schema, the CLI, srf bench
and docs/scene-files.md agree with it; the acquisition settings have one codec target."""

from __future__ import annotations

import dataclasses
import inspect
import re
import tomllib
from pathlib import Path

import pytest
import typer

from srf import codec
from srf.animate import RenderSpec
from srf.cli import app
from srf.errors import InputError
from srf.render.options import DEFAULTS, SCENE_KEYS, RenderOptions, option_doc, scene_fields
from srf.settings import AcquireSettings

ROOT = Path(__file__).resolve().parents[2]


def _cli_params(command: str) -> dict:
    cmd = typer.main.get_command(app).commands[command]
    return {p.name: p for p in cmd.params}


def test_every_field_is_documented_and_checked():
    for f in dataclasses.fields(RenderOptions):
        assert option_doc(f.name), f.name
        _ = getattr(DEFAULTS, f.name)
    with pytest.raises(dataclasses.FrozenInstanceError):
        DEFAULTS.lookup = "none"
    for bad in ({"k_cameras": 0}, {"k_lights": 17}, {"lowpass_px": float("nan")}, {"lowpass_px": 5.0},
                {"cache_mb": 0}, {"env_samples": 2.5}, {"sampling": "cubic"}, {"lookup": "L"},
                {"viz": "fields"}, {"order": "random"}, {"k_cameras": True}):
        with pytest.raises(InputError, match=next(iter(bad))):
            RenderOptions(**bad)
    assert RenderOptions(cache_mb=float("inf")).cache_mb == float("inf")


def test_scene_file_schema_derives_from_render_options():
    spec = RenderSpec()
    assert list(spec.model_dump())[:len(SCENE_KEYS)] == list(SCENE_KEYS)
    for name, f in scene_fields().items():
        assert getattr(spec, name) == f.default, name
        assert RenderSpec.model_fields[name].description == option_doc(name)
    # the ranges are RenderOptions' too: its bounds pass, one step beyond fails in both
    for name, f in scene_fields().items():
        m = f.metadata
        for key, ok, bad in (("ge", m.get("ge"), None if m.get("ge") is None else m["ge"] - 1),
                             ("le", m.get("le"), None if m.get("le") is None else m["le"] + 1)):
            if ok is None:
                continue
            RenderSpec(**{name: ok})
            RenderOptions(**{name: ok})
            with pytest.raises(Exception):
                RenderSpec(**{name: bad})
            with pytest.raises(InputError):
                RenderOptions(**{name: bad})


def test_docs_scene_file_table_matches_the_defaults():
    text = (ROOT / "docs" / "scene-files.md").read_text()
    table = text[text.index("## `[render]`"):text.index("## `[camera]`")]
    rows = dict(re.findall(r"^\| `(\w+)` \| `([^`]+)` \|", table, re.M))
    unset = set(re.findall(r"^\| `(\w+)` \| - \|", table, re.M))  # no default (None)
    want = RenderSpec().model_dump()
    assert unset == {k for k, v in want.items() if v is None}
    want = {k: v for k, v in want.items() if v is not None}
    assert set(rows) == set(want)
    for key, value in rows.items():
        assert tomllib.loads(f"x = {value}")["x"] == want[key], key


def test_cli_render_and_bench_defaults_derive_from_render_options():
    p = _cli_params("render")
    for opt, field in (("lowpass", "lowpass_px"), ("cache_mb", "cache_mb"), ("env_path", "env_path"),
                       ("env_samples", "env_samples"), ("sampling", "sampling"), ("lookup", "lookup"),
                       ("k_cameras", "k_cameras"), ("k_lights", "k_lights"), ("light_prior", "light_prior")):
        assert p[opt].default == getattr(DEFAULTS, field), opt
    assert _cli_params("bench")["cache_mb"].default == DEFAULTS.cache_mb
    from srf.bench import run_bench

    assert inspect.signature(run_bench).parameters["cache_mb"].default is None  # RenderOptions'


def test_one_codec_target():
    assert AcquireSettings().target_psnr_db == codec.TARGET_PSNR_DB
    assert inspect.signature(codec.encode_view).parameters["target_psnr_db"].default == codec.TARGET_PSNR_DB
    assert f"else {codec.TARGET_PSNR_DB:g}" in _cli_params("acquire")["codec_psnr"].help
    # presets may ask their own target (demo and doll: captured at 36 dB); the others take it
    from srf.rig import PRESETS

    for name, p in PRESETS.items():
        want = codec.TARGET_PSNR_DB if p.codec_psnr_db is None else p.codec_psnr_db
        assert AcquireSettings.from_preset(p).target_psnr_db == want, name
        assert AcquireSettings.from_preset(p, codec_psnr_db=45.0).target_psnr_db == 45.0
        if p.codec_psnr_db is not None:
            assert f"{p.codec_psnr_db:g} for" in _cli_params("acquire")["codec_psnr"].help, name
    # a store that predates a setting reads the default
    assert AcquireSettings.from_attrs({"spp": 3}) == AcquireSettings(spp=3)
    # no module writes the target out again
    hits = [str(p.relative_to(ROOT)) for p in (ROOT / "src" / "srf").rglob("*.py")
            if re.search(rf"(?<![\d.]){re.escape(repr(codec.TARGET_PSNR_DB))}(?![\d])", p.read_text())]
    assert hits == ["src/srf/codec.py"], hits
