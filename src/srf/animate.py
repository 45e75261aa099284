"""Animation: scene files, keyframed timelines, frames, video, resumable and distributed.

A scene file (TOML, docs/scene-files.md) names a store, the output (resolution, frame range and
rate, formats), a camera path, lights and an environment with keyframed parameters, a warp stack
(srf.warps, keyframed) and render options. :func:`load_scene` validates it with pydantic and
reports the key and the line of the first problem. :func:`animate` renders every frame (time
``t = frame / fps`` seconds), each written atomically, skips frames already finished (so a rerun
after an interruption resumes and yields the same frames), optionally on a Dask cluster, then
encodes the video (H.264, imageio-ffmpeg) and a contact sheet.

Keyframes everywhere have the form ``[[t, value], ...]`` (seconds, strictly increasing; values
numbers or 3-vectors), interpolated by :class:`srf.warps.Keyframes` (linear between two keys,
monotone cubic for more, constant outside); a plain value is a constant.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import shutil
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, Union

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    Strict,
    ValidationError,
    create_model,
    field_validator,
    model_validator,
)

from srf.errors import InputError, SrfError
from srf.files import read_text
from srf.viz import MAX_EXPOSURE_EV
from srf.warps import Keyframes

#: Frames a scene file may have (a bound on the work one file can start).
MAX_FRAMES = 100_000

FRAME_DIGITS = 5
MANIFEST = "animation.json"
FORMATS = ("png", "exr", "mp4")

# --------------------------------------------------------------------------------------------
# Keyframed values
# --------------------------------------------------------------------------------------------

# numbers are finite and really numbers (no true for 1, no "3" for 3, no nan)
Number = Annotated[float, Strict(), Field(allow_inf_nan=False)]
Vec3 = tuple[Number, Number, Number]
KeyNumber = Union[Number, Annotated[list[tuple[Number, Number]], Field(min_length=1)]]
KeyVec3 = Union[Vec3, Annotated[list[tuple[Number, Vec3]], Field(min_length=1)]]


def _values(v) -> list:
    """Every value a constant or keyframed field takes at its keys."""
    return [x for _, x in v] if isinstance(v, list) else [v]


def _check_range(name: str, v, lo: float | None = None, hi: float | None = None, open_lo: bool = False,
                 open_hi: bool = False) -> None:
    """ValueError unless every value (every component of a vector) of field ``name`` lies in range."""
    for x in _values(v):
        for c in (x if isinstance(x, tuple) else (x,)):
            if ((lo is not None and (c < lo or (open_lo and c == lo)))
                    or (hi is not None and (c > hi or (open_hi and c == hi)))):
                rng = f"{'(' if open_lo else '['}{'-inf' if lo is None else f'{lo:g}'}, " \
                      f"{'inf' if hi is None else f'{hi:g}'}{')' if open_hi or hi is None else ']'}"
                raise ValueError(f"{name} must lie in {rng}, got {c:g}")


def _check_nonzero(name: str, v) -> None:
    for x in _values(v):
        if all(c == 0 for c in x):
            raise ValueError(f"{name} must not be the zero vector")


def _keys(v) -> Keyframes:
    """A validated constant (a number, or a 3-vector as a tuple) or keyframes ([(t, value), ...],
    order checked by the model) as Keyframes."""
    if isinstance(v, list):
        return Keyframes(tuple(t for t, _ in v), tuple(x for _, x in v))
    return Keyframes((0.0,), (v,))


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def _check_order(v, info):
    if isinstance(v, list) and v and isinstance(v[0], tuple):
        times = [t for t, _ in v]
        if any(b <= a for a, b in zip(times, times[1:])):
            raise ValueError(f"keyframes out of order (times must strictly increase, got "
                             f"{', '.join(f'{t:g}' for t in times)})")
    return v


class OutputSpec(_Model):
    """[output]: image size, frames, rate, formats and tone mapping."""

    size: tuple[Annotated[int, Field(ge=16, le=8192)], Annotated[int, Field(ge=16, le=8192)]] = (512, 512)
    fps: Annotated[Number, Field(gt=0, le=240)] = 24.0
    frames: tuple[Annotated[int, Field(ge=0)], Annotated[int, Field(ge=1)]] | None = None
    duration: Annotated[Number, Field(gt=0)] | None = None
    formats: Annotated[list[Literal["png", "exr", "mp4"]], Field(min_length=1)] = ["png", "mp4"]
    exposure: Union[Annotated[float, Field(ge=-MAX_EXPOSURE_EV, le=MAX_EXPOSURE_EV, allow_inf_nan=False)],
                    Literal["auto"]] = "auto"
    tone: Literal["clip", "filmic"] = "filmic"
    background: Vec3 = (0.0, 0.0, 0.0)
    contact_sheet: bool = True
    name: Annotated[str, Field(pattern=r"^[A-Za-z0-9_.-]+$")] = "animation"

    @model_validator(mode="after")
    def _range(self):
        if self.frames is not None and self.duration is not None:
            raise ValueError("give frames or duration, not both")
        if self.frames is not None and self.frames[1] <= self.frames[0]:
            raise ValueError(f"frames [{self.frames[0]}, {self.frames[1]}) is empty")
        n = (self.frames[1] - self.frames[0] if self.frames is not None
             else (self.duration or 4.0) * self.fps)
        if n > MAX_FRAMES:
            raise ValueError(f"{n:.0f} frames, more than a scene may have ({MAX_FRAMES}: "
                             f"{MAX_FRAMES / 24 / 60:.0f} minutes at 24 fps)")
        if "mp4" in self.formats and (self.size[0] % 2 or self.size[1] % 2):
            raise ValueError("mp4 needs an even width and height")
        _check_range("background", self.background, 0.0, 1.0)  # an LDR colour
        return self

    def frame_range(self) -> range:
        if self.frames is not None:
            return range(*self.frames)
        return range(0, max(1, int(round((self.duration or 4.0) * self.fps))))


def _render_spec() -> type[BaseModel]:
    """The ``[render]`` table's model, derived from :class:`srf.render.RenderOptions` (its
    scene-file fields, their types, defaults and ranges: one source of defaults), plus
    ``allow_degenerate``."""
    from srf.render.options import scene_fields

    types = {"int": int, "float": float, "str": str}
    fields: dict[str, Any] = {}
    for name, f in scene_fields().items():
        m = f.metadata
        if "choices" in m:
            typ = Literal[tuple(m["choices"])]
        else:
            typ = Annotated[types[f.type], Field(**{k: m[k] for k in ("ge", "gt", "le") if k in m})]
        fields[name] = (typ, Field(f.default, description=m["doc"]))
    fields["allow_degenerate"] = (bool, Field(False, description="warn and skip surfels where the "
                                              "warp's Jacobian is singular or flips orientation"))
    from srf.render.options import VIZ

    fields["viz"] = (Union[Literal[VIZ], None], Field(None, description="a visualization instead of "
                                                     "shading (PNG frames then skip exposure and tone)"))
    return create_model("RenderSpec", __base__=_Model, __doc__="[render]: the renderer's options "
                        "(srf.render.RenderOptions).", **fields)


RenderSpec = _render_spec()


class CameraSpec(_Model):
    """[camera]: an orbit (azimuth, elevation, distance about a target) or look-at (eye,
    target); every number and vector may be keyframed; fov is horizontal, degrees."""

    type: Literal["orbit", "look_at"] = "orbit"
    azimuth: KeyNumber = 30.0
    elevation: KeyNumber = 15.0
    distance: KeyNumber = 3.2
    eye: KeyVec3 | None = None
    target: KeyVec3 = (0.0, 0.0, 0.0)
    up: Vec3 = (0.0, 0.0, 1.0)
    fov: KeyNumber = 32.0

    _order = field_validator("azimuth", "elevation", "distance", "eye", "target", "fov")(_check_order)

    @model_validator(mode="after")
    def _eye(self):
        if self.type == "look_at" and self.eye is None:
            raise ValueError("a look_at camera needs 'eye'")
        if self.type == "orbit" and self.eye is not None:
            raise ValueError("'eye' is for type = \"look_at\" (an orbit has azimuth, elevation, distance)")
        _check_range("distance", self.distance, 0.0, open_lo=True)
        _check_range("elevation", self.elevation, -90.0, 90.0, open_lo=True, open_hi=True)
        _check_range("fov", self.fov, 0.0, 180.0, open_lo=True, open_hi=True)
        _check_nonzero("up", self.up)
        if self.eye is not None and not isinstance(self.eye, list) and not isinstance(self.target, list) \
                and self.eye == self.target:
            raise ValueError("the camera's eye and target coincide")
        return self


class LightSpec(_Model):
    """[[light]]: a point light (position, attenuation) or a directional one (direction);
    rgb and the intensity multiplier keyframable."""

    type: Literal["point", "directional"] = "point"
    position: KeyVec3 | None = None
    direction: KeyVec3 | None = None
    rgb: KeyVec3 = (1.0, 1.0, 1.0)
    intensity: KeyNumber = 1.0
    attenuation: Vec3 = (0.0, 0.0, 1.0)

    _order = field_validator("position", "direction", "rgb", "intensity")(_check_order)

    @model_validator(mode="after")
    def _where(self):
        if self.type == "point" and (self.position is None or self.direction is not None):
            raise ValueError("a point light needs 'position' (and no 'direction')")
        if self.type == "directional" and (self.direction is None or self.position is not None):
            raise ValueError("a directional light needs 'direction' (and no 'position')")
        from srf.render.lights import MAX_INTENSITY

        _check_range("rgb", self.rgb, 0.0)
        _check_range("intensity", self.intensity, 0.0)
        peak = max(max(x) for x in _values(self.rgb)) * max(_values(self.intensity))
        if peak > MAX_INTENSITY:
            raise ValueError(f"rgb times intensity must be at most {MAX_INTENSITY:g}, got {peak:g}")
        _check_range("attenuation", self.attenuation, 0.0)
        _check_nonzero("attenuation", self.attenuation)
        if self.direction is not None:
            _check_nonzero("direction", self.direction)
        return self


class EnvironmentSpec(_Model):
    """[environment]: a lat-long HDR map (builtin name or EXR path) turned about +Z and scaled."""

    map: str
    rotate: KeyNumber = 0.0
    scale: KeyNumber = 1.0

    _order = field_validator("rotate", "scale")(_check_order)

    @model_validator(mode="after")
    def _scale(self):
        _check_range("scale", self.scale, 0.0)
        return self


class SceneFile(_Model):
    """A whole scene file."""

    store: str
    output: OutputSpec = OutputSpec()
    render: RenderSpec = RenderSpec()
    camera: CameraSpec = CameraSpec()
    light: list[LightSpec] = []
    environment: EnvironmentSpec | None = None
    warp: list[dict[str, Any]] = []

    @model_validator(mode="after")
    def _lit(self):
        if not self.light and self.environment is None:
            raise ValueError("nothing lights the scene: add a [[light]] or an [environment]")
        return self


# --------------------------------------------------------------------------------------------
# Loading, with the key and the line of an error
# --------------------------------------------------------------------------------------------

_HEADER = re.compile(r"^\s*(\[\[?)\s*([A-Za-z0-9_.-]+)\s*\]\]?")
_KEY = re.compile(r"^\s*([A-Za-z0-9_-]+)\s*=")


def line_of(text: str, loc: tuple) -> int | None:
    """The line (1-based) of the key at pydantic location ``loc`` (e.g. ("light", 1, "rgb")) in
    TOML ``text``: tracks table headers and [[array]] counts; the table's header line when the
    key is not written (a missing key), None when nothing matches."""
    loc = tuple(loc)
    counts: dict[str, int] = {}
    path: tuple = ()
    best = None
    for i, line in enumerate(text.splitlines(), start=1):
        m = _HEADER.match(line)
        if m:
            name = m.group(2)
            if m.group(1) == "[[":
                counts[name] = counts.get(name, -1) + 1
                path = (name, counts[name])
            else:
                path = tuple(name.split("."))
            if loc[:len(path)] == path and (best is None or len(path) > best[0]):
                best = (len(path), i)
            continue
        m = _KEY.match(line)
        if m:
            full = path + (m.group(1),)
            if loc[:len(full)] == full and (best is None or len(full) >= best[0]):
                best = (len(full), i)
    return None if best is None else best[1]


def _fmt_loc(loc) -> str:
    """A pydantic location as the user writes the key; a key with characters that are not
    printable (a newline in a quoted TOML key) is shown escaped, so a message stays one line."""
    out = ""
    for part in loc:
        if not isinstance(part, int):
            part = str(part)
            if not part.isprintable():
                part = part.encode("unicode_escape").decode("ascii")
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else part)
    return out


def load_scene(path) -> "Animation":
    """Read and validate a scene file; InputError ``FILE:LINE: key: problem`` on any error."""
    path = Path(path)
    text = read_text(path, "scene file")
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise InputError(f"{path}: not valid TOML: {e}") from None
    except RecursionError:
        raise InputError(f"{path}: not valid TOML: nests too deeply") from None
    return Animation(validate_scene(doc, str(path), text), path, text)


def validate_scene(doc: dict, where: str, text: str = "") -> SceneFile:
    """A parsed scene document (a TOML file's, or the viewer's) as a validated SceneFile;
    InputError ``WHERE[:LINE]: key: problem`` (the line found in ``text`` where given)."""
    try:
        return SceneFile.model_validate(doc)
    except RecursionError:
        raise InputError(f"{where}: nests too deeply") from None
    except ValidationError as e:
        err = e.errors()[0]
        loc = tuple(p for p in err["loc"] if not (isinstance(p, str) and ("[" in p or p in (
            "float", "list[tuple[float,float]]", "tuple[float,float,float]", "function-after"))))
        loc = tuple(p for p in loc if not (isinstance(p, str) and p.startswith(("list[", "tuple["))))
        m = re.match(r"(?:the camera's )?(\w+) must", err["msg"].removeprefix("Value error, "))
        if m and err["type"] == "value_error":  # a model's range check names its field
            loc = loc + (m.group(1),)
        line = line_of(text, loc) if text else None
        at = f"{where}:{line}" if line else where
        msg = err["msg"].removeprefix("Value error, ")
        key = _fmt_loc(loc) or "scene"
        raise InputError(f"{at}: {key}: {msg}") from None


# --------------------------------------------------------------------------------------------
# The compiled timeline
# --------------------------------------------------------------------------------------------


class Animation:
    """A validated scene file with its keyframes compiled: camera, lights, environment and warp
    at any time t (seconds)."""

    def __init__(self, scene: SceneFile, path: Path, text: str, env_maps: dict | None = None):
        """``path``: the scene file (relative paths in it are relative to its folder; a
        document without a file passes a path in the folder it is relative to); ``env_maps``:
        a cache of loaded environment maps by name, shared across Animations (the viewer)."""
        from srf import warps

        self.scene = scene
        self.path = Path(path)
        self.text = text
        s = scene.store
        self.store_path = s if "://" in s or os.path.isabs(s) else str((self.path.parent / s).resolve())
        c = scene.camera
        self._cam = {k: _keys(getattr(c, k))
                     for k in ("azimuth", "elevation", "distance", "target", "fov")}
        if c.eye is not None:
            self._cam["eye"] = _keys(c.eye)
        self._lights = []
        for l in scene.light:
            pos = l.position if l.type == "point" else l.direction
            self._lights.append((l, _keys(pos), _keys(l.rgb), _keys(l.intensity)))
        self._env = None
        self._env_map = None
        self._env_maps = env_maps if env_maps is not None else {}
        if scene.environment is not None:
            self._env = (_keys(scene.environment.rotate), _keys(scene.environment.scale))
        try:
            self.warp = warps.warps_from_dict({"warp": [dict(w) for w in scene.warp]}, source=str(path)) \
                if scene.warp else None
        except InputError as e:
            # name the line of the warp the message is about
            m = re.search(r"warp\[(\d+)\]|warp #(\d+)", str(e))
            line = None
            if m:
                idx = int(m.group(1) or m.group(2))
                line = line_of(text, ("warp", idx))
            raise InputError(f"{path}:{line}: {e}" if line else str(e)) from None
        self.frames = scene.output.frame_range()
        if scene.environment is not None:
            self._load_env_map()  # a missing or malformed map is an error before any frame
        # (without viz when it is off: frames rendered before the key existed stay valid)
        dump = scene.model_dump_json(exclude={"render": {"viz"}} if scene.render.viz is None else None)
        self.digest = hashlib.sha256(dump.encode()).hexdigest()[:16]

    @property
    def size(self) -> tuple[int, int]:
        return self.scene.output.size

    def time_of(self, frame: int) -> float:
        return frame / self.scene.output.fps

    def camera(self, t: float):
        from srf.rig import Camera

        c, k = self.scene.camera, self._cam
        W, H = self.size
        if c.type == "orbit":
            return Camera.orbit(k["azimuth"](t), k["elevation"](t), k["distance"](t), k["fov"](t),
                                W, H, target=k["target"](t))
        return Camera.look_at(k["eye"](t), k["target"](t), c.up, k["fov"](t), W, H)

    def lights(self, t: float) -> list:
        from srf.render.lights import DirectionalLight, PointLight

        out = []
        for spec, where, rgb, inten in self._lights:
            c = np.maximum(np.asarray(rgb(t), np.float64) * float(inten(t)), 0.0)
            if not c.any():
                continue  # a light faded out
            if spec.type == "point":
                out.append(PointLight(where(t), c, attenuation=spec.attenuation))
            else:
                out.append(DirectionalLight(where(t), c))
        return out

    def _load_env_map(self) -> None:
        from srf.render.envmap import EnvironmentMap

        if self._env_map is None:
            m = self.scene.environment.map
            if m in ("studio", "sunset"):
                key = m
            else:
                key = str(Path(m) if os.path.isabs(m) else self.path.parent / m)
            if key not in self._env_maps:
                self._env_maps[key] = EnvironmentMap.builtin(m) if key == m else EnvironmentMap.from_exr(key)
            self._env_map = self._env_maps[key]

    def environment(self, t: float):
        if self._env is None:
            return None
        rot, scale = self._env
        s = float(scale(t))
        if s <= 0:
            return None
        self._load_env_map()
        return self._env_map.posed(float(rot(t)), s)

    def render_options(self):
        from srf.render import RenderOptions
        from srf.render.options import SCENE_KEYS

        r = self.scene.render
        return RenderOptions(**{k: getattr(r, k) for k in SCENE_KEYS}, viz=r.viz, naive_stats=False)


# --------------------------------------------------------------------------------------------
# Rendering frames
# --------------------------------------------------------------------------------------------

_RENDERERS: dict[tuple, Any] = {}


def _renderer(anim: Animation):
    """A Renderer per (store, options), kept across frames (and across tasks on a worker)."""
    from srf.render import Renderer
    from srf.store import SrfStore

    key = (anim.store_path, json.dumps(anim.scene.render.model_dump(), sort_keys=True))
    if key not in _RENDERERS:
        store = SrfStore.open(anim.store_path, require=("acquire", "codes", "impostor"))
        _RENDERERS[key] = Renderer(store, anim.render_options())
    return _RENDERERS[key]


def frame_paths(out_dir: Path, frame: int, formats) -> dict[str, Path]:
    d = Path(out_dir) / "frames"
    return {f: d / f"frame_{frame:0{FRAME_DIGITS}d}.{f}" for f in formats if f in ("png", "exr")}


def render_frame(anim: Animation, frame: int):
    """The frame's image: (Frame, time s) rendered at t = frame / fps."""
    t = anim.time_of(frame)
    return render_at(_renderer(anim), anim, t), t


def render_at(renderer, anim: Animation, t: float, size: tuple[int, int] | None = None, deformed=None,
              **render_kw):
    """The scene at time ``t`` (seconds) rendered by ``renderer`` (a Renderer of the scene's
    store and options): a Frame of ``size`` (W, H; default the scene's, the camera's
    intrinsics scaled with it). ``deformed``: the warp's deformation at t where the caller
    keeps it (the viewer), else computed here; ``render_kw`` go to ``Renderer.render`` (the
    viewer's previews)."""
    from srf.rig import _scaled

    if deformed is None and anim.warp is not None:
        deformed = renderer.deform(anim.warp, t, allow_degenerate=anim.scene.render.allow_degenerate)
    cam = _scaled(anim.camera(t), size)
    return renderer.render(cam, anim.lights(t), env=anim.environment(t), deformed=deformed, **render_kw)


def ldr_frame(anim: Animation, rgb, alpha, exposure_ev: float) -> np.ndarray:
    """A frame's PNG pixels: tone-mapped (a visualization's colours as they are) over the
    background colour."""
    from srf.viz import tonemap

    if anim.scene.render.viz is not None:
        ldr = np.clip(rgb, 0.0, 1.0)  # visualizations are colours in [0, 1]
    else:
        ldr = tonemap(rgb, exposure_ev, anim.scene.output.tone)
    bg = np.asarray(anim.scene.output.background, np.float32)
    return ldr * alpha[..., None] + bg * (1.0 - alpha[..., None])


def write_frame(anim: Animation, out_dir: Path, frame: int, exposure_ev: float) -> tuple[float, int]:
    """Render and write one frame (each file atomically); returns the frame's milliseconds (the
    deformation and the render, not the files) and the number of point lights inside the object
    (``lights_inside``: srf casts no shadows)."""
    from srf.files import write_exr, write_png

    t0 = time.perf_counter()
    f, _ = render_frame(anim, frame)
    ms = 1e3 * (time.perf_counter() - t0)
    # the frame files a scene needs (_needed: PNG too where a video or contact sheet is made)
    paths = frame_paths(out_dir, frame, _needed(anim))
    if "exr" in paths:
        write_exr(paths["exr"], f.rgb, f.alpha, f.depth)
    if "png" in paths:
        write_png(paths["png"], ldr_frame(anim, f.rgb, f.alpha, exposure_ev))
    return ms, int(f.stats.get("lights_inside", 0))


def _needed(anim: Animation) -> list[str]:
    fm = set(anim.scene.output.formats)
    if "mp4" in fm or anim.scene.output.contact_sheet:
        fm.add("png")  # the video and the contact sheet are made from the PNG frames
    return sorted(fm - {"mp4"})


def frame_done(anim: Animation, out_dir: Path, frame: int) -> bool:
    return all(p.exists() for p in frame_paths(out_dir, frame, _needed(anim)).values())


def _batch(scene_path: str, out_dir: str, frames: list[int], exposure_ev: float) -> list[tuple[int, float, int]]:
    """A worker's task: load the scene (cached per process) and write ``frames``."""
    anim = _SCENES.get(scene_path)
    if anim is None:
        anim = _SCENES[scene_path] = load_scene(scene_path)
    return [(i, *write_frame(anim, Path(out_dir), i, exposure_ev)) for i in frames]


_SCENES: dict[str, Animation] = {}


# --------------------------------------------------------------------------------------------
# The job
# --------------------------------------------------------------------------------------------


@dataclass
class AnimateResult:
    out_dir: Path
    frames: int
    rendered: int
    skipped: int
    exposure_ev: float
    video: Path | None
    contact_sheet: Path | None
    seconds: float
    frame_ms: list[float]
    #: frames (rendered in this run) with a point light inside the object
    lights_inside: list[int] = dataclasses.field(default_factory=list)


def store_identity(store, stages: tuple[str, ...] | None = None) -> str:
    """A digest of a store's creation time and stage records (all, or those named in
    ``stages``): it changes when the store is acquired or built again, so frames rendered from an
    earlier build are not taken as done."""
    rec = store.attrs.get("stages") or {}
    if stages is not None:
        rec = {k: rec.get(k) for k in stages}
    doc = {"created": store.attrs.get("created"), "stages": rec}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _prepare_out(anim: Animation, out_dir: Path, overwrite: bool) -> None:
    """Create ``out_dir`` (or check it), and its manifest: the scene's digest and the store's
    identity. Frames of another scene, or of another build of the store, there are an error (or
    removed with ``overwrite``)."""
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        probe = out_dir / ".srf-write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise InputError(f"output folder {out_dir} is not writable: {e.strerror or e}") from None
    man = out_dir / MANIFEST
    if man.exists():
        try:
            old = json.loads(man.read_text())
        except (OSError, ValueError):
            old = {}
        same_scene = old.get("digest") == anim.digest
        if not same_scene or old.get("store_id") != store_identity(_renderer(anim).store):
            if not overwrite:
                what = ("another scene (or other settings)" if not same_scene
                        else "another build of the store (acquired or built again since)")
                raise InputError(f"{out_dir} holds frames of {what}; "
                                 "use --overwrite to replace them, or another folder")
            shutil.rmtree(out_dir / "frames", ignore_errors=True)
            man.unlink()


def _write_manifest(anim: Animation, out_dir: Path, exposure_ev: float) -> None:
    doc = {"digest": anim.digest, "store_id": store_identity(_renderer(anim).store),
           "scene_file": str(anim.path), "store": anim.store_path,
           "frames": [anim.frames.start, anim.frames.stop], "fps": anim.scene.output.fps,
           "exposure_ev": exposure_ev, "scene": anim.scene.model_dump(mode="json")}
    from srf.files import write_text

    write_text(out_dir / MANIFEST, json.dumps(doc, indent=2) + "\n")


def _exposure(anim: Animation, out_dir: Path) -> float:
    """The animation's exposure (stops): the scene's number, or for "auto" the one that takes the
    middle frame's median object luminance to 0.18 (decided once and kept in the manifest, so
    reruns and workers agree)."""
    e = anim.scene.output.exposure
    if e != "auto":
        return float(e)
    man = out_dir / MANIFEST
    if man.exists():
        try:
            return float(json.loads(man.read_text())["exposure_ev"])
        except (OSError, ValueError, KeyError, TypeError):
            pass
    mid = anim.frames[len(anim.frames) // 2]
    f, _ = render_frame(anim, mid)
    return median_exposure(f)


def median_exposure(frame) -> float:
    """The exposure (stops) that takes a Frame's median object luminance to 0.18, middle grey
    (photographic: a percentile near the top would be set by the metals' highlights and leave
    everything else dark); 0 for an empty frame."""
    lum = frame.rgb[frame.alpha > 0.5] @ np.array([0.2126, 0.7152, 0.0722])
    med = float(np.median(lum)) if lum.size else 0.0
    return float(np.log2(0.18 / med)) if med > 0 else 0.0


def animate(scene_path, out_dir, scheduler: str | None = None, workers: int | None = None,
            overwrite: bool = False, progress: Callable[[int, int], None] | None = None,
            batch: int = 4) -> AnimateResult:
    """Render the scene file's frames into ``out_dir``/frames, then the video and the contact
    sheet. Frames already written are skipped. ``scheduler``/``workers``: render on a Dask
    cluster (each worker opens the store itself). ``progress(done, total)``."""
    t0 = time.perf_counter()
    anim = load_scene(scene_path)
    out_dir = Path(out_dir)
    from srf import budget

    # the frame's own buffers (the renderer adds its cache and surfels when it draws)
    budget.check_memory(f"rendering {anim.size[0]}x{anim.size[1]} frames", budget.render_bytes(*anim.size))
    # the store must open here too: a bad path or URL is an error before anything is written;
    # so is a damaged chunk (a full read costs seconds, the frames minutes), and a scheduler
    # that cannot be reached
    _renderer(anim).store.verify()
    client = cluster = None
    if scheduler is not None or workers is not None:
        from srf.cluster import dask_client

        client, cluster = dask_client(scheduler, workers)
    try:
        _prepare_out(anim, out_dir, overwrite)
        exposure_ev = _exposure(anim, out_dir)
        _write_manifest(anim, out_dir, exposure_ev)
        (out_dir / "frames").mkdir(exist_ok=True)

        todo = [i for i in anim.frames if not frame_done(anim, out_dir, i)]
        total = len(anim.frames)
        done = total - len(todo)
        if progress:
            progress(done, total)
        frame_ms: list[float] = []
        inside: list[int] = []
        if client is None:
            for i in todo:
                ms, n_in = write_frame(anim, out_dir, i, exposure_ev)
                frame_ms.append(ms)
                if n_in:
                    inside.append(i)
                done += 1
                if progress:
                    progress(done, total)
        elif todo:
            from distributed import as_completed

            chunks = [todo[k:k + batch] for k in range(0, len(todo), batch)]
            futs = [client.submit(_batch, str(Path(scene_path).resolve()), str(out_dir.resolve()),
                                  c, exposure_ev, pure=False) for c in chunks]
            for fut in as_completed(futs):
                res = fut.result()
                frame_ms += [ms for _, ms, _ in res]
                inside += [i for i, _, n_in in res if n_in]
                done += len(res)
                if progress:
                    progress(done, total)
    finally:
        from srf.cluster import close

        close(client, cluster)

    video = encode_video(anim, out_dir) if "mp4" in anim.scene.output.formats else None
    sheet = write_contact_sheet(anim, out_dir) if anim.scene.output.contact_sheet else None
    return AnimateResult(out_dir=out_dir, frames=total, rendered=len(todo), skipped=total - len(todo),
                         exposure_ev=exposure_ev, video=video, contact_sheet=sheet,
                         seconds=time.perf_counter() - t0, frame_ms=frame_ms, lights_inside=sorted(inside))


def _read_png(path: Path) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def write_video(path: Path, pngs: list[Path], fps: float) -> Path:
    """H.264 MP4 (yuv420p, plays everywhere) of the PNG files ``pngs`` (one size), written to a
    temporary file and renamed to ``path``."""
    import imageio_ffmpeg

    H, W = _read_png(pngs[0]).shape[:2]
    tmp = path.with_name(f".{path.stem}.tmp.mp4")
    gen = imageio_ffmpeg.write_frames(str(tmp), (W, H), fps=fps, codec="libx264", pix_fmt_out="yuv420p",
                                      quality=8, macro_block_size=1, output_params=["-movflags", "+faststart"])
    try:
        gen.send(None)
        for p in pngs:
            gen.send(np.ascontiguousarray(_read_png(p)))
        gen.close()
    except BaseException:
        gen.close()
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)
    return path


def encode_video(anim: Animation, out_dir: Path) -> Path:
    """The clip's MP4 (``NAME.mp4``) of its PNG frames (:func:`write_video`)."""
    return write_video(out_dir / f"{anim.scene.output.name}.mp4",
                       [frame_paths(out_dir, i, ["png"])["png"] for i in anim.frames], anim.scene.output.fps)


def write_contact_sheet(anim: Animation, out_dir: Path, count: int = 8, cols: int = 4, gap: int = 4) -> Path:
    """A grid of ``count`` frames spread over the animation (PNG)."""
    from srf.files import write_png

    idx = [anim.frames[int(round(k))] for k in np.linspace(0, len(anim.frames) - 1, min(count, len(anim.frames)))]
    imgs = [_read_png(frame_paths(out_dir, i, ["png"])["png"]).astype(np.float32) / 255.0 for i in idx]
    H, W = imgs[0].shape[:2]
    rows = -(-len(imgs) // cols)
    c = min(cols, len(imgs))
    sheet = np.ones((rows * (H + gap) - gap, c * (W + gap) - gap, 3), np.float32)
    for k, img in enumerate(imgs):
        r, q = divmod(k, cols)
        sheet[r * (H + gap):r * (H + gap) + H, q * (W + gap):q * (W + gap) + W] = img
    path = out_dir / "contact_sheet.png"
    write_png(path, sheet)
    return path


__all__ = ["SceneFile", "Animation", "AnimateResult", "load_scene", "validate_scene", "ldr_frame", "render_at",
           "median_exposure", "animate", "render_frame",
           "write_frame", "encode_video", "write_video", "write_contact_sheet", "line_of", "SrfError"]
