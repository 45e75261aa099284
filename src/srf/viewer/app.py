"""`srf view`: the browser viewer (viser). The page's controls edit a :class:`Session`; frames
are rendered by srf on the server (:class:`srf.viewer.frames.FrameScheduler`, off the UI thread)
and streamed to the page as its background image.

Panels: Status (the frame, its statistics, errors), View (acquisition views, field of view),
Lights (point lights as draggable gizmos, directional lights as gizmos on a sphere, colour and
power, add and remove), Environment, Warps (the stack: add, remove, reorder, a slider per
parameter), Time (the time slider, add key at t, clear keys), Render (look-up, sampling, look-ups at surfels or pixels,
visualization, exposure and tone) and Save (the frame as EXR or PNG, the scene as TOML).
"""

from __future__ import annotations

import json
import math
import socket
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from srf.errors import InputError
from srf.viewer.frames import FrameScheduler, Job
from srf.viewer.session import Session, shown_params

__all__ = ["Viewer", "check_port", "PREVIEW_SCALE"]

#: Preview frames (while dragging) at this fraction of the full frame's sides.
PREVIEW_SCALE = 0.4
#: Previews draw every k-th surfel, k = PREVIEW_DENSITY / scale^2 (rounded; at least 1), their
#: splats grown by PREVIEW_GROW * sqrt(k) so that they still cover the object: the frame's work
#: is mostly per surfel, so a smaller image alone hardly saves time (demo doll, 205x205:
#: 109 ms with every surfel, 30 ms with every third).
PREVIEW_DENSITY = 0.5
PREVIEW_GROW = 1.27
#: The full frame follows once the page has been still this long (seconds).
IDLE_S = 0.15
#: Distance of a directional light's gizmo from the origin (object units; the object fits the unit sphere).
DIR_GIZMO_R = 2.2


def check_port(host: str, port: int) -> None:
    """InputError (one line) unless ``host:port`` can be bound now (viser would silently move
    to the next port)."""
    if not (0 < port < 65536):
        raise InputError(f"bad --port {port}: a port is 1 to 65535")
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as e:
        raise InputError(f"bad --host {host!r}: {e.strerror or e}") from None
    fam, _, _, _, addr = infos[0]
    s = socket.socket(fam, socket.SOCK_STREAM)
    try:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(addr)
    except OSError as e:
        raise InputError(f"port {port} on {host} is in use or not available ({e.strerror or e}); "
                         "choose another with --port") from None
    finally:
        s.close()


def _hfov_deg(vfov_rad: float, canvas: float, frame: float | None = None) -> float:
    """The frame's horizontal fov (degrees) for the page's vertical fov ``vfov_rad`` on a canvas
    of aspect ``canvas`` (width / height), the frame (aspect ``frame``, default the canvas's)
    fitted inside it: the frame spans the canvas's height when it is the narrower, else its
    width."""
    frame = canvas if frame is None else frame
    return math.degrees(2.0 * math.atan(math.tan(vfov_rad / 2.0) * min(frame, canvas)))


def _vfov_rad(hfov_deg: float, canvas: float, frame: float | None = None) -> float:
    """The page's vertical fov (radians) showing a frame of horizontal fov ``hfov_deg`` and
    aspect ``frame`` fitted inside a canvas of aspect ``canvas`` (inverse of :func:`_hfov_deg`)."""
    frame = canvas if frame is None else frame
    return 2.0 * math.atan(math.tan(math.radians(hfov_deg) / 2.0) / min(frame, canvas))


def _letterbox(img: np.ndarray, canvas: float) -> np.ndarray:
    """``img`` (H, W, 3) u8 padded with black to the canvas's aspect ratio, centred (the page
    stretches its background image to the canvas)."""
    H, W = img.shape[:2]
    if abs(W / H - canvas) < 0.01:
        return img
    if W / H < canvas:
        W2, H2 = int(round(H * canvas)), H
    else:
        W2, H2 = W, int(round(W / canvas))
    out = np.zeros((H2, W2, 3), np.uint8)
    y0, x0 = (H2 - H) // 2, (W2 - W) // 2
    out[y0:y0 + H, x0:x0 + W] = img
    return out


def _slider_range(key: str, p, value: float) -> tuple[float, float, float]:
    """(min, max, step) of a float warp parameter's slider: the parameter's declared range
    where it has one, else a range that suits its kind of quantity; widened to hold ``value``."""
    named = {"angle": (-180.0, 180.0), "rate": (-180.0, 180.0), "direction": (0.0, 360.0),
             "phase": (0.0, 360.0), "speed": (-2.0, 2.0), "amplitude": (-0.2, 0.2), "k": (-1.0, 1.0),
             "weight": (0.0, 2.0), "radius": (0.05, 2.0), "wavelength": (0.2, 4.0)}
    lo, hi = named.get(key, (-1.5, 1.5))
    if p.lo is not None and p.hi is not None:
        lo, hi = p.lo, p.hi
    elif p.lo is not None:
        lo, hi = p.lo, max(hi, p.lo + 1.0)
        if p.lo == 0.0 and p.lo_open and key not in named:
            hi = 3.0  # factors: (0, 3]
    elif p.hi is not None:
        hi = p.hi
    step = (hi - lo) / 200.0
    if p.lo_open:
        lo = lo + step
    if p.hi_open:
        hi = hi - step
    return min(lo, value), max(hi, value), step


def _vec(v) -> tuple[float, float, float]:
    """A warp's vector parameter as three numbers (an axis may be named: x, -y, ...)."""
    from srf.warps.params import _AXES

    if isinstance(v, str):
        v = _AXES.get(v.strip().lower(), (0.0, 0.0, 1.0))
    return tuple(float(x) for x in v)


@dataclass
class _Shown:
    """The last full frame a client got (for saving)."""

    frame: object
    ldr: np.ndarray
    t: float


class Viewer:
    """The viser server, its panels and the render thread. ``renderer``: a Renderer of the
    session's store (opened by the caller, before the port is bound)."""

    def __init__(self, session: Session, renderer, host: str = "127.0.0.1", port: int = 8080,
                 preview_scale: float = PREVIEW_SCALE, idle_s: float = IDLE_S, verbose: bool = False):
        import viser

        self.session = session
        self.renderer = renderer
        self.preview_scale = float(preview_scale)
        self._deformed_key = None
        self._deformed = None
        self._shown: dict[int, _Shown] = {}
        self._frames = 0
        self._latency: list[float] = []
        self._aspects: dict[int, float] = {}
        self._frame_failed = False
        self._player: threading.Thread | None = None
        self._warp_note: str | None = None  # the deformation's warning (surfels skipped)
        self._gui_lock = threading.RLock()
        self.server = viser.ViserServer(host=host, port=port, label="srf view", verbose=verbose)
        if self.server.get_port() != port:  # someone took the port since check_port
            self.server.stop()
            raise InputError(f"port {port} on {host} is in use; choose another with --port")
        self.server.scene.set_up_direction("+z")
        self.server.gui.configure_theme(control_width="large", dark_mode=True, show_logo=False)
        eye, target, up, fov = session.camera_pose()
        ic = self.server.initial_camera
        ic.position, ic.look_at, ic.up = tuple(eye), tuple(target), tuple(up)
        ic.fov = _vfov_rad(fov, session.anim.size[0] / session.anim.size[1])  # until the page says its aspect
        self.scheduler = FrameScheduler(self._render, self._deliver, idle_s=idle_s)
        self._build_gui()
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(lambda c: self.scheduler.forget(c.client_id))

    # ------------------------------------------------------------------ clients and frames
    def _connect(self, client) -> None:
        s = self.session
        if s.fit_fov:  # the default view: 32 degrees across the canvas's shorter side
            s.fit_fov = False
            aspect = max(client.camera.aspect, 1e-3)
            e, tg, u, fov = s.camera_pose()
            if aspect > 1:
                s.set_camera(e, tg, u, _hfov_deg(math.radians(fov), aspect), aspect)
            self._sync_fov()
        client.camera.on_update(self._camera_moved)
        self._push_camera(client)
        self.scheduler.request(client.client_id)

    def _client(self, cid):
        return self.server.get_clients().get(cid)

    def _frame_aspect(self) -> float:
        W, H = self.session.anim.size
        return W / H

    def _push_camera(self, client) -> None:
        """Set the page's camera to the scene's camera at t."""
        eye, target, up, fov = self.session.camera_pose()
        aspect = max(client.camera.aspect, 1e-3)
        with client.atomic():
            # position first: viser moves look_at with the position
            client.camera.up_direction = tuple(up)
            client.camera.position = tuple(eye)
            client.camera.look_at = tuple(target)
            client.camera.fov = _vfov_rad(fov, aspect, None if self.session.follow_canvas else self._frame_aspect())

    def _camera_moved(self, cam) -> None:
        if self.play.value:  # playback moves the page's camera; the user's moves wait for it to stop
            return
        aspect = max(cam.aspect, 1e-3)
        frame = None if self.session.follow_canvas else self._frame_aspect()
        try:
            changed = self.session.set_camera(cam.position, cam.look_at, cam.up_direction,
                                              _hfov_deg(cam.fov, aspect, frame), aspect)
        except InputError as e:
            self._error(str(e))
            return
        cid = cam.client.client_id
        resized = abs(self._aspects.get(cid, aspect) - aspect) > 0.01 * aspect
        self._aspects[cid] = aspect
        if changed or resized:  # (a resized page needs the frame letterboxed anew)
            self._sync_fov()
            self.scheduler.request(cid, interactive=changed)

    def _request_all(self, interactive: bool = False) -> None:
        for cid in self.server.get_clients():
            self.scheduler.request(cid, interactive=interactive)

    def _render(self, job: Job):
        from srf.animate import ldr_frame, median_exposure, render_at

        anim, t, _ = self.session.snapshot()
        opts = anim.render_options()
        if opts != self.renderer.options:
            self.renderer.reconfigure(opts)
        k = 1 if job.full else max(1, int(round(PREVIEW_DENSITY / self.preview_scale**2)))
        N = len(self.renderer.surfels.p0)
        subset = None if k == 1 else np.arange(0, N, k)
        key = (json.dumps(anim.scene.warp, sort_keys=True, default=str), t, anim.scene.render.allow_degenerate, k)
        t0 = time.perf_counter()
        if anim.warp is None:
            deformed = None
            self._warp_note = None
        elif key == self._deformed_key:
            deformed = self._deformed
        else:
            self._deformed_key, self._deformed = None, None
            notes: list[str] = []
            deformed = self.renderer.deform(anim.warp, t, allow_degenerate=anim.scene.render.allow_degenerate,
                                            subset=subset, warn=notes.append)
            self._deformed_key, self._deformed = key, deformed
            self._warp_note = notes[0] if notes else None
        W, H = anim.size
        size = (W, H) if job.full else (max(16, int(W * self.preview_scale)), max(16, int(H * self.preview_scale)))
        keep = None
        if subset is not None and deformed is None:
            keep = np.zeros(N, bool)
            keep[subset] = True
        frame = render_at(self.renderer, anim, t, size, deformed, keep=keep,
                          splat_scale=1.0 if k == 1 else PREVIEW_GROW * math.sqrt(k))
        ms = 1e3 * (time.perf_counter() - t0)
        ev = anim.scene.output.exposure
        if ev == "auto":  # decided once, as srf animate does (the middle frame), and kept in the scene
            mid = anim.time_of(anim.frames[len(anim.frames) // 2])
            ev = median_exposure(frame if mid == t and job.full else render_at(self.renderer, anim, mid))
            try:
                self.session.set_value(("output", "exposure"), round(ev, 3))
                ev = round(ev, 3)
            except InputError:
                ev = 0.0
            self._sync_gui()
        ldr = ldr_frame(anim, frame.rgb, frame.alpha, float(ev))
        return frame, ldr, ms, t, size

    def _deliver(self, job: Job, result, error) -> None:
        client = self._client(job.client)
        if client is None:
            return
        if error is not None:
            self._error(str(error) if isinstance(error, InputError) else f"{type(error).__name__}: {error}")
            self._frame_failed = True
            return
        frame, ldr, ms, t, size = result
        img = np.clip(ldr * 255.0 + 0.5, 0, 255).astype(np.uint8)
        img = _letterbox(img, max(client.camera.aspect, 1e-3))
        client.scene.set_background_image(img, format="jpeg", jpeg_quality=92 if job.full else 80)
        self._frames += 1
        latency = 1e3 * (time.perf_counter() - job.asked_at)
        if job.full:
            self._shown[job.client] = _Shown(frame, ldr, t)
            self._latency = (self._latency + [latency])[-200:]
        if self._frame_failed:  # the error was the frame's: this one rendered
            self._frame_failed = False
            self._error(None)
        note = self._warp_note
        self.note_md.content = "" if note is None else f"**warning:** {note}"
        self.note_md.visible = note is not None
        s = frame.stats
        stages = " · ".join(f"{k[3:]} {v:.0f}" for k, v in s.items() if k.startswith("ms_") and k != "ms_total")
        lat = np.asarray(self._latency) if self._latency else np.zeros(1)
        self.status_md.content = (
            f"**frame {self._frames}** · {'full' if job.full else 'preview'} {size[0]}x{size[1]} · "
            f"{ms:.0f} ms · t = {t:.2f} s\n\n"
            f"surfels {s.get('surfels_active', 0):,} of {s.get('surfels', 0):,} · "
            f"server latency median {np.median(lat):.0f} ms, p90 {np.percentile(lat, 90):.0f} ms\n\n"
            f"<small>{stages}</small>")

    def _error(self, msg: str | None) -> None:
        self.error_md.content = "" if msg is None else f"**error:** {msg}"
        self.error_md.visible = msg is not None

    # ------------------------------------------------------------------ edits from the page
    def _apply(self, fn, interactive: bool = False, rebuild: bool = False) -> bool:
        """Run an edit of the session; an InputError is shown in the page (the session keeps
        its last valid state). Then new frames for every client."""
        try:
            fn()
        except InputError as e:
            self._error(str(e))
            self._sync_gui()
            return False
        self._error(None)
        if rebuild:
            self._build_lists()
        self._request_all(interactive)
        return True

    def _bind(self, handle, fn, interactive: bool = True, rebuild: bool = False) -> None:
        """Call ``fn(value)`` as an edit when the user changes ``handle`` (not when the viewer
        sets it)."""
        @handle.on_update
        def _(ev):
            if ev.client is None:
                return
            self._apply(lambda: fn(handle.value), interactive=interactive, rebuild=rebuild)

    # ------------------------------------------------------------------ panels
    def _build_gui(self) -> None:
        g = self.server.gui
        s = self.session
        self.status_md = g.add_markdown("**rendering the first frame** (the first one after installing srf "
                                        "compiles its kernels: about a minute; they are cached)")
        self.error_md = g.add_markdown("", visible=False)
        self.note_md = g.add_markdown("", visible=False)
        tabs = g.add_tab_group()

        with tabs.add_tab("View"):
            n = self.renderer.rig.n_views
            self.view_no = g.add_number("acquisition view", 0, min=0, max=n - 1, step=1)
            b = g.add_button("Jump to view")
            b.on_click(lambda ev: self._jump(int(self.view_no.value)))
            self.fov = g.add_slider("fov (horizontal)", 5.0, 120.0, 0.5, float(s.camera_pose()[3]))

            def set_fov(v):
                e, tg, u, _ = s.camera_pose()
                s.set_camera(e, tg, u, float(v))
                for c in self.server.get_clients().values():
                    self._push_camera(c)

            self._bind(self.fov, set_fov)
            g.add_markdown(f"<small>{self.renderer.rig.n_views} views · frames {s.resolution} px "
                           "on the longer side (--resolution)</small>")

        with tabs.add_tab("Lights"):
            self.lights_folder = g.add_folder("lights", expand_by_default=True)
            b1 = g.add_button("Add point light")
            b2 = g.add_button("Add directional light")
            b1.on_click(lambda ev: self._apply(lambda: s.add_light("point"), rebuild=True))
            b2.on_click(lambda ev: self._apply(lambda: s.add_light("directional"), rebuild=True))

        with tabs.add_tab("Environment"):
            self.env = g.add_dropdown("map", ("none", *s.env_choices), initial_value=s.environment_name())
            self.env_rot = g.add_slider("rotate (deg)", 0.0, 360.0, 1.0, 0.0)
            self.env_scale = g.add_slider("scale", 0.0, 4.0, 0.01, 1.0)
            self._bind(self.env, lambda v: s.set_environment(v), interactive=False)
            self._bind(self.env_rot, lambda v: s.set_value(("environment", "rotate"), float(v)))
            self._bind(self.env_scale, lambda v: s.set_value(("environment", "scale"), float(v)))

        with tabs.add_tab("Warps"):
            from srf.warps import WARPS

            names = tuple(w for w in WARPS if w != "identity")
            self.warp_pick = g.add_dropdown("warp", names, initial_value="bend")
            b = g.add_button("Add warp")
            b.on_click(lambda ev: self._apply(lambda: s.add_warp(self.warp_pick.value), rebuild=True))
            self.degenerate = g.add_checkbox("skip degenerate surfels", False)
            self._bind(self.degenerate, lambda v: s.set_value(("render", "allow_degenerate"), bool(v)),
                       interactive=False)
            self.warps_folder = g.add_folder("stack (applied in order)", expand_by_default=True)

        with tabs.add_tab("Time"):
            dur = s.duration()
            self.time = g.add_slider("t (s)", 0.0, dur, 1.0 / s.anim.scene.output.fps, 0.0)
            self._bind(self.time, self._set_time)
            self.duration = g.add_number("duration (s)", dur, min=0.05, max=3600.0, step=0.05)

            def set_duration(v):
                def fn(doc):
                    doc["output"].pop("frames", None)
                    doc["output"]["duration"] = float(v)
                s.edit(fn)
                self.time.max = s.duration()

            self._bind(self.duration, set_duration, interactive=False)
            kb = g.add_button("Add key at t")
            kb.on_click(lambda ev: self._apply(lambda: s.add_key(), rebuild=True))
            cb = g.add_button("Clear keys")
            cb.on_click(lambda ev: self._apply(lambda: s.clear_keys(), rebuild=True))
            self.play = g.add_checkbox("play (previews, looping)", False,
                                       hint="Plays the timeline in real time with preview frames; the view "
                                            "follows the camera's keys, and does not move the camera while playing.")

            @self.play.on_update
            def _(ev):
                if ev.client is not None and self.play.value:
                    self._start_playback()

            self.keys_md = g.add_markdown("")

        with tabs.add_tab("Render"):
            from srf.render.options import LIGHT_PRIORS, LOOKUPS, SAMPLINGS, SHADE_AT, VIZ

            r = s.anim.scene.render
            self.lookup = g.add_dropdown("look-up", LOOKUPS, initial_value=r.lookup)
            self.sampling = g.add_dropdown("sampling", SAMPLINGS, initial_value=r.sampling)
            self.shade_at = g.add_dropdown("look-ups at", SHADE_AT, initial_value=r.shade_at)
            self.light_prior = g.add_dropdown("light prior", LIGHT_PRIORS, initial_value=r.light_prior)
            self.viz = g.add_dropdown("visualization", ("off", *VIZ), initial_value=r.viz or "off")
            self.kc = g.add_slider("cameras blended", 1, 16, 1, r.k_cameras)
            self.kl = g.add_slider("lights blended", 1, 16, 1, r.k_lights)
            self.lowpass = g.add_slider("low-pass (px)", 0.0, 4.0, 0.05, r.lowpass_px)
            o = s.anim.scene.output
            self.exposure = g.add_slider("exposure (stops)", -12.0, 12.0, 0.05,
                                         0.0 if o.exposure == "auto" else float(o.exposure))
            self.tone = g.add_dropdown("tone", ("filmic", "clip"), initial_value=o.tone)
            ab = g.add_button("Auto exposure")
            ab.on_click(lambda ev: self._apply(lambda: s.set_value(("output", "exposure"), "auto")))
            self._bind(self.lookup, lambda v: s.set_value(("render", "lookup"), v), interactive=False)
            self._bind(self.sampling, lambda v: s.set_value(("render", "sampling"), v), interactive=False)
            self._bind(self.shade_at, lambda v: s.set_value(("render", "shade_at"), v), interactive=False)
            self._bind(self.light_prior, lambda v: s.set_value(("render", "light_prior"), v), interactive=False)
            self._bind(self.viz, lambda v: s.set_value(("render", "viz"), None if v == "off" else v),
                       interactive=False)
            self._bind(self.kc, lambda v: s.set_value(("render", "k_cameras"), int(v)))
            self._bind(self.kl, lambda v: s.set_value(("render", "k_lights"), int(v)))
            self._bind(self.lowpass, lambda v: s.set_value(("render", "lowpass_px"), float(v)))
            self._bind(self.exposure, lambda v: s.set_value(("output", "exposure"), float(v)))
            self._bind(self.tone, lambda v: s.set_value(("output", "tone"), v), interactive=False)

        with tabs.add_tab("Save"):
            g.add_markdown("The current frame at full resolution, or the whole setup as a scene file "
                           "for `srf animate` and `srf render --scene`.")
            for label, fn in (("Save frame (EXR)", lambda ev: self._save_frame(ev, "exr")),
                              ("Save frame (PNG)", lambda ev: self._save_frame(ev, "png")),
                              ("Export scene (TOML)", self._save_toml)):
                b = g.add_button(label)
                b.on_click(fn)
        self._list_handles: list = []
        self._gizmos: list = []
        self._build_lists()

    def _jump(self, v: int) -> None:
        rig = self.renderer.rig
        if not 0 <= v < rig.n_views:
            self._error(f"there is no acquisition view {v} (0 to {rig.n_views - 1})")
            return
        cam = rig.camera(v)
        C = cam.center
        target = C + cam.forward * float(np.linalg.norm(C))
        fov = math.degrees(2 * math.atan(cam.width / 2 / cam.K[0, 0]))
        self._apply(lambda: self.session.set_camera(C, target, -cam.R[1], fov))
        for c in self.server.get_clients().values():
            self._push_camera(c)
        self._sync_fov()

    def _start_playback(self) -> None:
        """Advance t in real time (looping over the duration) while "play" is ticked: preview
        frames of the newest time, the page's camera following a keyed camera; the full frame
        of the time where it stops."""
        if self._player is not None and self._player.is_alive():
            return
        s = self.session

        def run():
            fps = float(s.anim.scene.output.fps)
            t0, wall0 = s.t, time.perf_counter()
            keyed = s.camera_keyed()
            while self.play.value:
                t = (t0 + time.perf_counter() - wall0) % max(s.duration(), 1e-6)
                t = round(t * fps) / fps  # on the scene's frames
                try:
                    s.set_time(min(t, s.duration()))
                except InputError:
                    break
                if keyed:
                    for c in self.server.get_clients().values():
                        self._push_camera(c)
                with self._gui_lock:
                    self.time.value = s.t
                self._request_all(interactive=True)
                time.sleep(1.0 / fps)
            self._sync_gui()
            self._request_all()

        self._player = threading.Thread(target=run, name="srf-view-play", daemon=True)
        self._player.start()

    def _set_time(self, v) -> None:
        self.session.set_time(float(v))
        for c in self.server.get_clients().values():
            self._push_camera(c)
        self._sync_gui()

    def _sync_fov(self) -> None:
        self.fov.value = round(float(self.session.camera_pose()[3]), 3)

    def _sync_gui(self) -> None:
        """The page's controls to the session's values at t (after time moves, or a refusal)."""
        s = self.session
        with self._gui_lock:
            o = s.anim.scene.output
            if o.exposure != "auto":
                self.exposure.value = float(o.exposure)
            env = s.anim.scene.environment
            self.env.value = s.environment_name()
            if env is not None:
                self.env_rot.value = float(s.value(("environment", "rotate")) or 0.0) % 360.0
                self.env_scale.value = min(float(s.value(("environment", "scale"))
                                                 if s.value(("environment", "scale")) is not None else 1.0), 4.0)
            for sync in getattr(self, "_syncers", []):
                sync()
            keys = s.key_times()
            self.keys_md.content = ("keys at t = " + ", ".join(f"{k:g}" for k in keys) + " s") if keys \
                else "no keys: every value is a constant"

    # ------------------------------------------------------------------ lights and warps lists
    def _build_lists(self) -> None:
        """(Re)build the per-light and per-warp controls and the light gizmos."""
        with self._gui_lock:
            for h in self._list_handles + self._gizmos:
                h.remove()
            self._list_handles, self._gizmos, self._syncers = [], [], []
            for i, light in enumerate(self.session.doc.get("light", [])):
                self._light_controls(i, light)
            for i, w in enumerate(self.session.doc.get("warp", [])):
                self._warp_controls(i, w)
        self._sync_gui()

    def _light_controls(self, i: int, light: dict) -> None:
        g, s = self.server.gui, self.session
        point = light.get("type", "point") == "point"
        with self.lights_folder:
            f = g.add_folder(f"light {i + 1} ({'point' if point else 'directional'})")
        self._list_handles.append(f)
        with f:
            rgb = np.asarray(s.value(("light", i, "rgb")) or [1, 1, 1], float)
            power = float(rgb.max()) if rgb.max() > 0 else 1.0
            colour = g.add_rgb("colour", tuple(int(round(255 * c / power)) for c in rgb))
            pw = g.add_number("power", round(power, 4), min=0.0, max=1e6, step=0.1)
            inten = g.add_slider("intensity", 0.0, 4.0, 0.01, float(s.value(("light", i, "intensity")) or 1.0))
            where = "position" if point else "direction"
            vec = g.add_vector3(where, tuple(round(x, 4) for x in s.value(("light", i, where))), step=0.01)
            rm = g.add_button("Remove light")

        def set_rgb(_):
            c = np.asarray(colour.value, float) / 255.0
            s.set_value(("light", i, "rgb"), [float(x) for x in c * float(pw.value)])

        self._bind(colour, set_rgb)
        self._bind(pw, set_rgb, interactive=False)
        self._bind(inten, lambda v: s.set_value(("light", i, "intensity"), float(v)))
        self._bind(vec, lambda v: s.set_value(("light", i, where), [float(x) for x in v]), interactive=False)
        rm.on_click(lambda ev: self._apply(lambda: s.remove_light(i), rebuild=True))

        # the gizmo: at the light (point) or on a sphere around the object (directional)
        def gizmo_pos():
            p = np.asarray(s.value(("light", i, where)), float)
            return p if point else DIR_GIZMO_R * p / max(np.linalg.norm(p), 1e-9)

        gz = self.server.scene.add_transform_controls(f"/lights/l{i}", scale=0.35, disable_rotations=True,
                                                      position=tuple(gizmo_pos()), depth_test=False)
        c = np.clip(np.asarray(s.value(("light", i, "rgb")), float) / power, 0, 1)
        bulb = self.server.scene.add_icosphere(f"/lights/l{i}/bulb", radius=0.05,
                                               color=tuple(int(255 * x) for x in c))
        self._gizmos += [bulb, gz]

        @gz.on_update
        def _(ev):
            p = np.asarray(gz.position, float)
            v = p if point else p / max(np.linalg.norm(p), 1e-9)
            phase = getattr(ev, "phase", "update")
            if self._apply(lambda: s.set_value(("light", i, where), [float(x) for x in v]),
                           interactive=phase != "end"):
                vec.value = tuple(round(float(x), 4) for x in v)

        def sync():
            vec.value = tuple(round(float(x), 4) for x in s.value(("light", i, where)))
            inten.value = float(s.value(("light", i, "intensity")) or 1.0)
            gz.position = tuple(gizmo_pos())

        self._syncers.append(sync)

    def _warp_controls(self, i: int, w: dict) -> None:
        g, s = self.server.gui, self.session
        name = w.get("name")
        with self.warps_folder:
            f = g.add_folder(f"{i + 1}. {name}")
        self._list_handles.append(f)
        syncs = []
        with f:
            for key, p in shown_params(w).items():
                cur = s.value(("warp", i, key))
                if cur is None:
                    cur = list(p.default) if isinstance(p.default, tuple) else p.default
                h = None
                if p.kind == "float":
                    lo, hi, step = _slider_range(key, p, float(cur))
                    h = g.add_slider(key, lo, hi, step, float(cur), hint=p.doc)
                    self._bind(h, lambda v, k=key: s.set_value(("warp", i, k), float(v)))
                elif p.kind in ("vec3", "axis"):
                    h = g.add_vector3(key, _vec(cur), step=0.01, hint=p.doc)
                    self._bind(h, lambda v, k=key: s.set_value(("warp", i, k), [float(x) for x in v]),
                               interactive=False)
                elif p.kind in ("coord", "choice"):
                    opts = ("x", "y", "z") if p.kind == "coord" else p.choices
                    h = g.add_dropdown(key, tuple(opts), initial_value=str(cur) if cur in opts else opts[0],
                                       hint=p.doc)
                    self._bind(h, lambda v, k=key: s.set_value(("warp", i, k), v), interactive=False)
                elif p.kind == "int":
                    h = g.add_number(key, int(cur), min=int(p.lo) if p.lo is not None else -1000,
                                     max=int(p.hi) if p.hi is not None else 1000, step=1, hint=p.doc)
                    self._bind(h, lambda v, k=key: s.set_value(("warp", i, k), int(v)), interactive=False)
                if h is not None and p.kind in ("float", "vec3", "axis"):
                    syncs.append((h, key, p))
            n = len(s.doc.get("warp", []))
            row = g.add_button_group("move", ("up", "down", "remove"))

        @row.on_click
        def _(ev):
            v = row.value
            if v == "remove":
                self._apply(lambda: s.remove_warp(i), rebuild=True)
            elif v == "up" and i > 0:
                self._apply(lambda: s.move_warp(i, -1), rebuild=True)
            elif v == "down" and i < n - 1:
                self._apply(lambda: s.move_warp(i, +1), rebuild=True)

        def sync():
            for h, key, p in syncs:
                v = s.value(("warp", i, key))
                if v is None:
                    continue
                h.value = float(v) if p.kind == "float" else _vec(v)

        self._syncers.append(sync)

    # ------------------------------------------------------------------ saving
    def _last(self, ev):
        shown = self._shown.get(ev.client_id) if ev.client is not None else None
        if shown is None:
            self._error("no full frame yet: wait for the frame to finish")
        return shown

    def _save_frame(self, ev, kind: str) -> None:
        """The client's last full frame as a download: EXR (linear HDR, alpha, depth) or PNG
        (as shown)."""
        from srf.files import write_exr, write_png

        shown = self._last(ev)
        if shown is None:
            return
        with tempfile.TemporaryDirectory() as d:
            p = Path(d) / f"frame.{kind}"
            if kind == "exr":
                write_exr(p, shown.frame.rgb, shown.frame.alpha, shown.frame.depth)
            else:
                write_png(p, shown.ldr)
            ev.client.send_file_download(f"srf_frame_t{shown.t:.2f}.{kind}", p.read_bytes(), save_immediately=True)

    def _save_toml(self, ev) -> None:
        if ev.client is None:
            return
        ev.client.send_file_download("srf_scene.toml", self.session.to_toml().encode(), save_immediately=True)

    # ------------------------------------------------------------------ running
    def stop(self) -> None:
        self.play.value = False
        if self._player is not None:
            self._player.join(timeout=5)
        self.scheduler.stop()
        self.server.stop()
