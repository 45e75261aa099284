"""`srf bench --viewer`: the viewer's speed as a user meets it, in a real browser.

Starts `srf view STORE` as its own process and drives headless Chromium (playwright) against it,
with a square canvas so that full frames are ``size`` x ``size``:

- ``startup_s``: process start to the page being served; ``first_frame_s``: process start to
  the first full frame in the page (the page is opened as soon as it is served). Run twice, first
  with an empty Numba cache: ``compile_s`` is the difference of the two first frames (the
  kernels compiled, against loaded from the cache);
- ``latency_ms``: a warp parameter typed into its field, to the page showing the next frame
  (the preview) and the next full frame; median and 90th percentile over ``changes`` changes,
  0.8 s apart (a user's pace: the page has drawn the last frame).
  Times are taken in the page (performance.now, a MutationObserver on the frame counter, which
  the server updates right after sending the image);
- ``drag_fps``: frames the page shows per second while a slider is dragged with the mouse
  (previews at ``--preview`` of the full size), with the mouse moves per second that reached
  the page (headless Chromium draws with its software GL on the same cores) and the server's
  median preview render time (``preview_render_ms_median``); and the server alone, without a
  browser on the same cores (``server_drag_fps``: a warp parameter changed 30 times a second,
  the previews rendered per second, ``server_preview_ms_median`` their time).
"""

from __future__ import annotations

import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request

import numpy as np

from srf.errors import InputError

__all__ = ["run_viewer_bench", "format_viewer_report"]

_WAIT_FRAME = """([after, kind]) => new Promise(resolve => {
  const t0 = performance.now();
  const check = () => { const m = document.body.innerText.match(/frame (\\d+) · (full|preview)/);
    return m && +m[1] > after && (!kind || m[2] === kind) ? +m[1] : 0; };
  if (check()) return resolve([check(), 0]);
  const obs = new MutationObserver(() => { const n = check();
    if (n) { obs.disconnect(); resolve([n, performance.now() - t0]); } });
  obs.observe(document.body, {subtree: true, childList: true, characterData: true});
})"""


_ARM = """(after) => {
  const lat = window.__srfLat = {first: null, full: null, n: after};
  const t0 = performance.now();
  const obs = new MutationObserver(() => {
    const m = document.body.innerText.match(/frame (\\d+) · (full|preview)/);
    if (!m || +m[1] <= after) return;
    if (lat.first === null) lat.first = performance.now() - t0;
    if (m[2] === 'full') { lat.full = performance.now() - t0; lat.n = +m[1]; obs.disconnect(); }
  });
  obs.observe(document.body, {subtree: true, childList: true, characterData: true});
}"""


def _chromium() -> str:
    path = os.environ.get("SRF_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")
    if path is None:
        raise InputError("the viewer benchmark needs Chromium (apt-get install chromium, or SRF_CHROMIUM=PATH)")
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        raise InputError("the viewer benchmark needs playwright (pip install playwright)") from None
    return path


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _frame_no(pg) -> int:
    m = re.search(r"frame (\d+)", pg.inner_text("body"))
    return int(m.group(1)) if m else 0


def _session(store: str, size: int, numba_dir: str, measure):
    """Start `srf view`, open the page; ``measure(page, t_start)`` runs with it; returns
    (startup_s, first_frame_s, measure's result)."""
    from playwright.sync_api import sync_playwright

    port = _free_port()
    env = dict(os.environ, NUMBA_CACHE_DIR=numba_dir)
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "srf.cli", "view", store, "--port", str(port),
                             "--resolution", str(size)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, env=env)
    try:
        while True:
            try:
                urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=1).close()
                break
            except OSError:
                if proc.poll() is not None:
                    raise InputError(f"srf view stopped: {proc.stderr.read().strip()[-300:]}")
                if time.perf_counter() - t0 > 300:
                    raise InputError("srf view did not start within 300 s")
                time.sleep(0.05)
        startup = time.perf_counter() - t0
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=_chromium(), headless=True,
                                        args=["--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader"])
            pg = browser.new_page(viewport={"width": 900, "height": 900})
            pg.goto(f"http://127.0.0.1:{port}/")
            pg.evaluate(_WAIT_FRAME, [0, "full"])
            first = time.perf_counter() - t0
            result = measure(pg) if measure else None
            browser.close()
        return startup, first, result
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()


def _measure(changes: int, drag_s: float):
    def run(pg):
        pg.get_by_role("tab", name="Warps").click()
        pg.get_by_role("button", name="Add warp").click()  # bend, angle 0
        n = pg.evaluate(_WAIT_FRAME, [0, "full"])[0]
        pg.get_by_text("1. bend").first.wait_for()
        ident = pg.evaluate("""() => [...document.querySelectorAll('label')].find(
            l => l.textContent === 'angle' && l.offsetParent !== null).getAttribute('for')""")
        row = pg.locator(f"label[for='{ident}']").locator("xpath=ancestor::div[3]")
        box = row.locator("input:not([type=hidden])").first
        pg.wait_for_timeout(500)
        n = _frame_no(pg)
        first, full = [], []
        for k in range(changes):
            value = 5.0 + 50.0 * ((k * 7) % changes) / changes
            # at a user's pace: the page has drawn the last frame before the next change
            pg.wait_for_timeout(800)
            # the clock starts in the page before the change is typed (playwright's own round
            # trips count against the viewer: a conservative figure)
            pg.evaluate(_ARM, n)
            box.fill(f"{value:.2f}")
            box.press("Enter")
            pg.wait_for_function("window.__srfLat && window.__srfLat.full !== null", timeout=120_000)
            lat = pg.evaluate("window.__srfLat")
            first.append(lat["first"])
            full.append(lat["full"])
            n = lat["n"]
        # a mouse drag on the slider for drag_s seconds
        track = pg.locator(f"[id='{ident}']")
        tb = track.bounding_box()
        thumb = track.locator("[role=slider]").bounding_box()
        y = thumb["y"] + thumb["height"] / 2
        pg.mouse.move(thumb["x"] + thumb["width"] / 2, y)
        pg.mouse.down()
        n0 = _frame_no(pg)
        t0 = time.perf_counter()
        k = 0
        preview_ms = {}
        while time.perf_counter() - t0 < drag_s:
            u = 0.5 + 0.4 * np.sin(2 * np.pi * k / 60.0)
            pg.mouse.move(tb["x"] + tb["width"] * u, y)
            pg.wait_for_timeout(16)
            k += 1
            m = re.search(r"frame (\d+) · preview \d+x\d+ · (\d+) ms", pg.inner_text("body"))
            if m:
                preview_ms[int(m.group(1))] = float(m.group(2))
        dt = time.perf_counter() - t0
        n1 = _frame_no(pg)
        pg.mouse.up()
        return {"first": first, "full": full, "drag_frames": n1 - n0, "drag_s": dt, "drag_events": k,
                "preview_ms": list(preview_ms.values())}

    return run


def _server_drag(store: str, size: int, seconds: float, rate_hz: float = 30.0) -> dict:
    """The server alone (no browser on the cores): a bend angle changed ``rate_hz`` times a second
    as a drag for ``seconds``; previews rendered per second and their median time."""
    from srf.render import Renderer
    from srf.store import SrfStore
    from srf.viewer.app import Viewer
    from srf.viewer.session import Session

    session = Session(store, resolution=size)
    session.set_camera(*session.camera_pose(), aspect=1.0)
    session.add_warp("bend")
    v = Viewer(session, Renderer(SrfStore.open(store), session.anim.render_options()), port=_free_port())
    done = []

    def deliver(job, result, error):
        if error is None and not job.full:
            done.append((time.perf_counter(), result[2]))

    v.scheduler._deliver = deliver
    try:
        v.scheduler.request("bench")
        v.scheduler.wait_idle(120)
        t0 = time.perf_counter()
        k = 0
        while time.perf_counter() - t0 < seconds:
            session.set_value(("warp", 0, "angle"), 40.0 * np.sin(2 * np.pi * k / 60.0))
            v.scheduler.request("bench", interactive=True)
            k += 1
            time.sleep(max(0.0, t0 + k / rate_hz - time.perf_counter()))
        dt = time.perf_counter() - t0
        n = sum(1 for t, _ in done if t <= t0 + dt)
        return {"server_drag_fps": round(n / dt, 2),
                "server_preview_ms_median": round(float(np.median([ms for _, ms in done])), 1) if done else None}
    finally:
        v.stop()


def run_viewer_bench(store: str, size: int = 512, changes: int = 20, drag_s: float = 4.0,
                     cold: bool = True) -> dict:
    """The figures of the module docstring, as a dict."""
    _chromium()
    res: dict = {"store": str(store), "size": [size, size], "changes": changes}
    with tempfile.TemporaryDirectory(prefix="srf-numba-") as cache:
        if cold:
            s0, f0, _ = _session(store, size, cache, None)
            res["cold_startup_s"], res["cold_first_frame_s"] = round(s0, 2), round(f0, 2)
        else:
            cache = os.environ.get("NUMBA_CACHE_DIR", cache)
        s1, f1, m = _session(store, size, cache, _measure(changes, drag_s))
    res["startup_s"], res["first_frame_s"] = round(s1, 2), round(f1, 2)
    if cold:
        res["compile_s"] = round(res["cold_first_frame_s"] - f1, 2)
    first, full = np.asarray(m["first"]), np.asarray(m["full"])
    res["latency_ms"] = {"first_median": round(float(np.median(first)), 1),
                         "first_p90": round(float(np.percentile(first, 90)), 1),
                         "full_median": round(float(np.median(full)), 1),
                         "full_p90": round(float(np.percentile(full, 90)), 1)}
    res["drag_fps"] = round(m["drag_frames"] / m["drag_s"], 2)
    res["drag_events_per_s"] = round(m["drag_events"] / m["drag_s"], 1)
    if m["preview_ms"]:
        res["preview_render_ms_median"] = round(float(np.median(m["preview_ms"])), 1)
    res.update(_server_drag(store, size, drag_s))
    import platform

    res["machine"] = {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count()}
    return res


def format_viewer_report(res: dict) -> str:
    lat = res["latency_ms"]
    lines = [f"srf view on {res['store']} ({res['size'][0]}x{res['size'][1]} full frames, "
             f"{res['machine']['cores']} cores)"]
    if "cold_first_frame_s" in res:
        lines.append(f"  first frame, empty Numba cache   {res['cold_first_frame_s']:.1f} s "
                     f"(server up in {res['cold_startup_s']:.1f} s; compile {res['compile_s']:.1f} s)")
    lines.append(f"  first frame, warm cache          {res['first_frame_s']:.1f} s "
                 f"(server up in {res['startup_s']:.1f} s)")
    lines.append(f"  field change -> new image        median {lat['first_median']:.0f} ms, "
                 f"p90 {lat['first_p90']:.0f} ms")
    lines.append(f"  field change -> full frame       median {lat['full_median']:.0f} ms, "
                 f"p90 {lat['full_p90']:.0f} ms")
    lines.append(f"  while dragging a slider          {res['drag_fps']:.1f} frames/s in the page "
                 f"({res['drag_events_per_s']:.0f} mouse moves/s reached it)")
    if "preview_render_ms_median" in res:
        lines.append(f"  its previews on the server       median {res['preview_render_ms_median']:.0f} ms "
                     "(Chromium's software GL shares the cores)")
    if res.get("server_preview_ms_median") is not None:
        lines.append(f"  the server alone, dragging       {res['server_drag_fps']:.1f} frames/s "
                     f"(previews median {res['server_preview_ms_median']:.0f} ms)")
    return "\n".join(lines)
