"""The viewer's session: the scene being staged, as a scene-file document, and the time t.

The viewer edits exactly what a scene file holds (docs/scene-files.md): a JSON-like ``doc``
with ``store``, ``[output]``, ``[render]``, ``[camera]``, ``[[light]]``, ``[environment]`` and
``[[warp]]``. Every edit is validated by the scene-file model and compiled into an
:class:`srf.animate.Animation` (the one `srf animate` and `srf render --scene` render); an
invalid edit raises InputError and leaves the session as it was. So the frame the viewer shows
is the scene file's frame at t by construction, and the exported TOML reproduces it.

Keyframes: a value that is keyed (a ``[[t, v], ...]`` list) is auto-keyed: an edit at time t
replaces the key at t or inserts one. :meth:`Session.add_key` keys every animatable value
(camera, lights, environment, warp parameters) at t; a constant becomes a one-key track.

Frames: the camera is a look-at camera (eye, target, up, horizontal fov), the browser's orbit
camera; a keyframed orbit camera from a scene file is kept as it is until the view is moved,
then turned into look-at keys at its key times.
"""

from __future__ import annotations

import copy
import math
import os
import threading
from pathlib import Path

import numpy as np

from srf.errors import InputError

#: The environment maps every viewer offers (srf.render.envmap builtins).
BUILTIN_MAPS = ("studio", "sunset")
#: Keys of the animatable values, by table (warp parameters: their float/vec3/axis kinds).
KEYED = {"camera": ("eye", "target", "fov", "azimuth", "elevation", "distance"),
         "light": ("position", "direction", "rgb", "intensity"),
         "environment": ("rotate", "scale")}
#: Animatable values a table may leave out, with the scene files' defaults (keyed too).
KEY_DEFAULTS = {"light": {"intensity": 1.0}, "environment": {"rotate": 0.0, "scale": 1.0}}
#: Two key times closer than this (seconds) are the same key.
KEY_TOL = 1e-6
#: Warps added from the page start from these parameters (a visible but gentle pose where the
#: library's defaults do nothing or need a choice: twist/bend need an angle, skin a rig).
WARP_PRESETS = {
    "rigid": {"axis": [0.0, 0.0, 1.0], "angle": 0.0},
    "twist": {"angle": 0.0},
    "bend": {"angle": 0.0},
    "skin": {"rig": "doll", "arm": "left", "angle": 0.0},
    "rbf": {"radius": 0.4, "x": 0.0, "y": 0.0, "z": 0.0, "dx": 0.0, "dy": 0.0, "dz": 0.0},
    "ffd": {"res": 3, "amplitude": 0.0, "seed": 0},
    "sinusoid": {"amplitude": 0.0},
}


def is_keys(v) -> bool:
    """A keyframed value ``[[t, value], ...]`` (not a constant number or 3-vector)?"""
    return (isinstance(v, (list, tuple)) and len(v) > 0
            and all(isinstance(p, (list, tuple)) and len(p) == 2 and not isinstance(p[0], (list, tuple))
                    for p in v))


def value_at(v, t: float):
    """A constant or keyframed value at time t (keys interpolated as scene files do); vectors
    as lists."""
    if not is_keys(v):
        return list(v) if isinstance(v, (list, tuple)) else v
    from srf.warps import Keyframes

    vals = [tuple(x) if isinstance(x, (list, tuple)) else float(x) for _, x in v]
    out = Keyframes(tuple(float(k) for k, _ in v), tuple(vals))(t)
    return [float(c) for c in out] if isinstance(out, np.ndarray) else float(out)


def set_key(v, t: float, new):
    """``v`` with ``new`` as its value at time t: the key at t replaced or inserted when v is
    keyed, else ``new`` (the constant)."""
    if not is_keys(v):
        return new
    keys = [[float(k), x] for k, x in v if abs(float(k) - t) > KEY_TOL]
    keys.append([float(t), new])
    return sorted(keys, key=lambda p: p[0])


def add_key(v, t: float):
    """``v`` keyed at time t with its current value there (a constant becomes one key)."""
    if is_keys(v):
        return set_key(v, t, value_at(v, t))
    return [[float(t), list(v) if isinstance(v, (list, tuple)) else v]]


def _warp_keyed(name: str) -> dict:
    """The keyframable parameters of warp ``name`` (float, vec3, axis) with their specs."""
    from srf.warps import WARPS

    cls = WARPS.get(name)
    return {} if cls is None else {k: p for k, p in cls.PARAMS.items() if p.kind in ("float", "vec3", "axis")}


def shown_params(w: dict) -> dict:
    """The parameters of warp table ``w`` the page shows: those it sets and those with a
    default, except structured ones (file form only). name -> Param."""
    from srf.warps import WARPS

    cls = WARPS.get(w.get("name"))
    if cls is None:
        return {}
    return {k: p for k, p in cls.PARAMS.items()
            if p.kind != "data" and (k in w or p.default is not None)}


def fit_size(resolution: int, aspect: float) -> tuple[int, int]:
    """The frame size (W, H) of a canvas of ``aspect`` = width / height with the longer side
    ``resolution`` (even sides: a scene's mp4 needs them)."""
    aspect = min(max(float(aspect), 0.1), 10.0)
    if aspect >= 1:
        W, H = resolution, resolution / aspect
    else:
        W, H = resolution * aspect, resolution
    return max(16, 2 * int(round(W / 2))), max(16, 2 * int(round(H / 2)))


class Session:
    """The scene the viewer stages (module docstring). Thread-safe: edits and snapshots take a
    lock (the page's callbacks and the render thread run on different threads).

    store_path: the built store (absolute); doc: a scene document to start from (a loaded
    scene file's, its relative paths already resolved) or None for a default scene; env_files:
    name -> absolute path of the EXR maps named on the command line (the only files besides
    the store the page may make the viewer read); resolution: the longer side of full frames.
    """

    def __init__(self, store_path: str, doc: dict | None = None, env_files: dict[str, str] | None = None,
                 resolution: int = 512, base_dir: str | Path | None = None):
        self.store_path = str(store_path)
        self.resolution = int(resolution)
        self.env_choices: dict[str, str] = {m: m for m in BUILTIN_MAPS}
        self.env_choices.update(env_files or {})
        self.base_dir = Path(base_dir) if base_dir is not None else Path.cwd()
        self.t = 0.0
        self.version = 0
        self._lock = threading.RLock()
        self._env_maps: dict = {}
        #: the camera's fov is the default's, to be fitted to the first canvas (32 degrees across
        #: its shorter side) rather than taken as the scene's horizontal fov
        self.fit_fov = doc is None
        #: the frame's size follows the page's canvas (the default scene); a scene file keeps its
        #: own size, and the page shows its frame letterboxed
        self.follow_canvas = doc is None
        if doc is None:
            doc = default_doc(self.store_path, self.resolution)
        doc = copy.deepcopy(doc)
        doc["store"] = self.store_path
        env = doc.get("environment")
        if env is not None and env.get("map") not in self.env_choices.values():
            self.env_choices.setdefault(Path(env["map"]).name, env["map"])
        self.doc = doc
        self.anim = self._compile(doc)
        if self.anim.scene.camera.type == "orbit" and not self._camera_keyed(doc):
            self.doc["camera"] = self._look_at_doc(self.anim, 0.0)  # the same camera, exactly
            self.anim = self._compile(self.doc)

    # ------------------------------------------------------------------ compile and edit
    def _compile(self, doc: dict):
        from srf.animate import Animation, validate_scene

        scene = validate_scene(doc, "scene")
        return Animation(scene, self.base_dir / "viewer.toml", "", env_maps=self._env_maps)

    def edit(self, fn) -> None:
        """Apply ``fn(doc)`` to a copy of the document and make it current if it compiles;
        InputError (the session unchanged) otherwise."""
        with self._lock:
            doc = copy.deepcopy(self.doc)
            fn(doc)
            anim = self._compile(doc)
            self.doc, self.anim = doc, anim
            self.version += 1

    def snapshot(self):
        """(anim, t, version): a consistent view for a frame."""
        with self._lock:
            return self.anim, self.t, self.version

    def set_time(self, t: float) -> None:
        if not (isinstance(t, (int, float)) and math.isfinite(t) and 0.0 <= t <= self.duration()):
            raise InputError(f"time must lie in [0, {self.duration():g}] s, got {t!r}")
        with self._lock:
            self.t = float(t)
            self.version += 1

    def duration(self) -> float:
        o = self.anim.scene.output
        return len(o.frame_range()) / o.fps if o.frames is None else o.frames[1] / o.fps

    def set_value(self, path: tuple, value) -> None:
        """Set the value at ``path`` (e.g. ("light", 0, "rgb"), ("render", "lookup"),
        ("warp", 1, "angle")): the key at t where the value is keyed, else the constant."""
        def fn(doc):
            node = doc
            for p in path[:-1]:
                node = node[p]
            key = path[-1]
            node[key] = set_key(node.get(key), self.t, value) if key in node else value

        self.edit(fn)

    def value(self, path: tuple):
        """The value at ``path`` at the current time (None where unset)."""
        with self._lock:
            node = self.doc
            for p in path[:-1]:
                node = node[p]
            v = node.get(path[-1])
            return None if v is None else value_at(v, self.t)

    def keyed(self, path: tuple) -> bool:
        with self._lock:
            node = self.doc
            for p in path[:-1]:
                node = node[p]
            return is_keys(node.get(path[-1]))

    # ------------------------------------------------------------------ camera
    def camera_keyed(self) -> bool:
        """Whether the scene's camera has keys (playback moves the page's camera then)."""
        with self._lock:
            return self._camera_keyed(self.doc)

    @staticmethod
    def _camera_keyed(doc: dict) -> bool:
        return any(is_keys(v) for v in doc.get("camera", {}).values())

    @staticmethod
    def _look_at_doc(anim, t: float) -> dict:
        """The scene's camera at t as a constant look-at table (exact: an orbit is a look-at
        with up +Z)."""
        c = anim.scene.camera
        cam = anim.camera(t)
        target = [float(x) for x in np.asarray(anim._cam["target"](t), np.float64)]
        up = [0.0, 0.0, 1.0] if c.type == "orbit" else list(c.up)
        return {"type": "look_at", "eye": [float(x) for x in cam.center], "target": target,
                "up": up, "fov": float(anim._cam["fov"](t))}

    def camera_pose(self):
        """(eye, target, up, horizontal fov degrees) of the scene's camera at t."""
        with self._lock:
            d = self._look_at_doc(self.anim, self.t)
            return d["eye"], d["target"], d["up"], d["fov"]

    def set_camera(self, eye, target, up, fov_deg: float, aspect: float | None = None) -> bool:
        """The browser's camera at t (auto-keyed where the camera is keyed); ``aspect``: the
        canvas's width / height, which sets the frame size where it follows the canvas. False
        (nothing changed) when it equals the scene's camera at t within 1e-5 (the echo of a
        camera the viewer set)."""
        eye = [float(x) for x in eye]
        target = [float(x) for x in target]
        up = [float(x) for x in up]
        size = list(fit_size(self.resolution, aspect)) if aspect and self.follow_canvas else None
        with self._lock:
            e0, t0, u0, f0 = self.camera_pose()
            same = (np.allclose(e0, eye, atol=1e-5) and np.allclose(t0, target, atol=1e-5)
                    and np.allclose(u0, up, atol=1e-5) and abs(f0 - fov_deg) < 1e-4)
            if same:
                if size is None or tuple(size) == tuple(self.anim.size):
                    return False
                self.edit(lambda doc: doc["output"].__setitem__("size", size))
                return True

            def fn(doc):
                cam = self._to_look_at(doc)
                cam["up"] = up
                for f, v in (("eye", eye), ("target", target), ("fov", float(fov_deg))):
                    cam[f] = set_key(cam.get(f), self.t, v)
                if size is not None:
                    doc["output"]["size"] = size

            self.edit(fn)
            return True

    def _to_look_at(self, doc: dict) -> dict:
        """doc's camera as a look-at table (converted in place where it is an orbit: a
        keyframed one becomes look-at keys at its key times and at t, its poses there)."""
        cam = doc["camera"]
        if cam.get("type", "orbit") != "orbit":
            return cam
        if not self._camera_keyed(doc):
            cam = doc["camera"] = self._look_at_doc(self.anim, self.t)
            return cam
        times = sorted({float(k) for v in cam.values() if is_keys(v) for k, _ in v} | {self.t})
        poses = [self._look_at_doc(self.anim, k) for k in times]
        cam = doc["camera"] = {"type": "look_at", "up": poses[0]["up"],
                               **{f: [[k, p[f]] for k, p in zip(times, poses)] for f in ("eye", "target", "fov")}}
        return cam

    # ------------------------------------------------------------------ lights, environment, warps
    def add_light(self, kind: str) -> None:
        if kind == "point":
            light = {"type": "point", "position": [1.6, -1.2, 1.4], "rgb": [6.0, 6.0, 6.0]}
        elif kind == "directional":
            light = {"type": "directional", "direction": [0.5, -0.6, 0.62], "rgb": [1.0, 1.0, 1.0]}
        else:
            raise InputError(f"a light is point or directional, got {kind!r}")
        self.edit(lambda doc: doc.setdefault("light", []).append(light))

    def remove_light(self, i: int) -> None:
        def fn(doc):
            if not 0 <= i < len(doc.get("light", [])):
                raise InputError(f"there is no light {i}")
            del doc["light"][i]

        self.edit(fn)

    def set_environment(self, name: str | None) -> None:
        """The environment map by its name in :attr:`env_choices` (None: off). A name the
        viewer was not given is refused: the page never names a file."""
        if name is None or name == "none":
            self.edit(lambda doc: doc.pop("environment", None))
            return
        if name not in self.env_choices:
            raise InputError(f"unknown environment {name!r}: choose one of {', '.join(self.env_choices)}")

        def fn(doc):
            env = doc.setdefault("environment", {"map": self.env_choices[name]})
            env["map"] = self.env_choices[name]

        self.edit(fn)

    def environment_name(self) -> str:
        with self._lock:
            env = self.doc.get("environment")
            if env is None:
                return "none"
            return next((k for k, v in self.env_choices.items() if v == env["map"]), env["map"])

    def add_warp(self, name: str) -> None:
        from srf.warps import WARPS

        if name not in WARPS or name in ("identity",):
            raise InputError(f"unknown warp {name!r}; choose one of {', '.join(w for w in WARPS if w != 'identity')}")
        w = {"name": name, **copy.deepcopy(WARP_PRESETS.get(name, {}))}
        self.edit(lambda doc: doc.setdefault("warp", []).append(w))

    def remove_warp(self, i: int) -> None:
        def fn(doc):
            if not 0 <= i < len(doc.get("warp", [])):
                raise InputError(f"there is no warp {i}")
            del doc["warp"][i]

        self.edit(fn)

    def move_warp(self, i: int, step: int) -> None:
        """Move warp i by ``step`` places in the stack (warps apply in order)."""
        def fn(doc):
            ws = doc.get("warp", [])
            j = i + step
            if not (0 <= i < len(ws) and 0 <= j < len(ws)):
                raise InputError(f"warp {i} cannot move to place {j}")
            ws[i], ws[j] = ws[j], ws[i]

        self.edit(fn)

    # ------------------------------------------------------------------ keyframes
    def add_key(self) -> int:
        """Key every animatable value at t: the camera, the lights, the environment and the
        warps' parameters (those the page shows). Returns how many values were keyed."""
        n = 0

        def fn(doc):
            nonlocal n
            tables = [("camera", self._to_look_at(doc))] + [("light", l) for l in doc.get("light", [])]
            if "environment" in doc:
                tables.append(("environment", doc["environment"]))
            for kind, tab in tables:
                for k, v in KEY_DEFAULTS.get(kind, {}).items():
                    tab.setdefault(k, v)
                for k in KEYED[kind]:
                    if k in tab:
                        tab[k] = add_key(tab[k], self.t)
                        n += 1
            for w in doc.get("warp", []):
                keyed = _warp_keyed(w.get("name"))
                for k, p in shown_params(w).items():
                    if k in keyed:
                        cur = w.get(k, list(p.default) if isinstance(p.default, tuple) else p.default)
                        w[k] = add_key(cur, self.t)
                        n += 1

        self.edit(fn)
        return n

    def clear_keys(self) -> None:
        """Every keyed value back to a constant: its value at t."""
        def fn(doc):
            env = [doc["environment"]] if "environment" in doc else []
            tables = [self._to_look_at(doc), *doc.get("light", []), *env, *doc.get("warp", [])]
            for tab in tables:
                for k, v in list(tab.items()):
                    if is_keys(v):
                        tab[k] = value_at(v, self.t)

        self.edit(fn)

    def key_times(self) -> list[float]:
        with self._lock:
            ts = set()
            tabs = [self.doc["camera"], *self.doc.get("light", []), *self.doc.get("warp", []),
                    *([self.doc["environment"]] if "environment" in self.doc else [])]
            for tab in tabs:
                for v in tab.values():
                    if is_keys(v):
                        ts |= {float(k) for k, _ in v}
            return sorted(ts)

    # ------------------------------------------------------------------ export
    def to_toml(self) -> str:
        """The scene as a scene file (TOML) that `srf animate` and `srf render --scene` take:
        paths absolute (the file may be saved anywhere)."""
        import tomli_w

        with self._lock:
            doc = self.anim.scene.model_dump(mode="json", exclude_none=True)
            doc["store"] = os.path.abspath(self.store_path) if "://" not in self.store_path else self.store_path
            if self.anim.scene.render.viz is None:
                doc["render"].pop("viz", None)
            doc["warp"] = [dict(w) for w in self.doc.get("warp", [])]
            if not doc["warp"]:
                del doc["warp"]
            if not doc.get("light"):
                doc.pop("light", None)
            t = self.t
        head = (f"# A scene staged in `srf view` (t = {t:g} s when exported).\n"
                "# Render it: srf animate THIS.toml -o OUT/   or\n"
                f"#            srf render --scene THIS.toml --time {t:g} -o frame.exr\n")
        return head + tomli_w.dumps(doc)


def default_doc(store_path: str, resolution: int = 512) -> dict:
    """The scene a viewer opens without a scene file: a three-quarter view under a warm key
    and a cool fill (the demo's lights), the store's full frame size at ``resolution``."""
    return {
        "store": store_path,
        "output": {"size": [resolution, resolution], "duration": 4.0, "exposure": "auto", "tone": "filmic"},
        # bilinear: a viewer's frames magnify the captures (nearest shows their pixels)
        "render": {"sampling": "bilinear"},
        "camera": {"type": "orbit", "azimuth": 35.0, "elevation": 18.0, "distance": 3.2, "fov": 32.0},
        "light": [{"type": "point", "position": [1.6, -1.2, 1.4], "rgb": [9.0, 7.0, 5.0]},
                  {"type": "point", "position": [-1.4, 1.6, 0.8], "rgb": [2.0, 3.0, 7.0]}],
    }


def doc_from_scene_file(path: str | Path) -> tuple[dict, Path]:
    """A scene file as the viewer's starting document (validated as `srf animate` does; its
    environment path made absolute) and the folder its relative paths were relative to."""
    import tomllib

    from srf.animate import load_scene

    anim = load_scene(path)  # the file's own errors, with its lines
    doc = tomllib.loads(anim.text)
    base = Path(path).resolve().parent
    env = doc.get("environment")
    if env is not None and env.get("map") not in BUILTIN_MAPS and not os.path.isabs(env["map"]):
        env["map"] = str((base / env["map"]).resolve())
    return doc, base


__all__ = ["Session", "default_doc", "doc_from_scene_file", "fit_size", "is_keys", "value_at", "set_key",
           "add_key", "shown_params", "BUILTIN_MAPS", "WARP_PRESETS"]
