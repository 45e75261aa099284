"""`srf view` in a real browser: headless Chromium (Debian's `chromium` package) driven by
playwright against a viewer serving the tiny doll. The page loads, the object appears, moving a
warp slider and a light change the image, the exported scene file rendered by `srf render
--scene` equals the viewer's full frame, and a bad value shows an error while the next valid
change still renders.

Skipped where Chromium or playwright is missing, unless SRF_REQUIRE_BROWSER=1 (CI sets it).
"""

import io
import os
import shutil
import socket

import time

import numpy as np
import pytest
from typer.testing import CliRunner

from srf.cli import app
from srf.files import read_exr

CHROMIUM = os.environ.get("SRF_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")


def _need_browser():
    missing = None
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        missing = "playwright is not installed"
    if missing is None and CHROMIUM is None:
        missing = "no chromium on PATH (apt-get install chromium)"
    if missing:
        if os.environ.get("SRF_REQUIRE_BROWSER"):
            pytest.fail(f"browser tests required but {missing}")
        pytest.skip(missing)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def viewer(tiny_store):
    _need_browser()
    from srf.render import Renderer
    from srf.store import SrfStore
    from srf.viewer import Session, serve

    session = Session(str(tiny_store), resolution=128)
    v = serve(session, Renderer(SrfStore.open(str(tiny_store)), session.anim.render_options()),
              port=_free_port(), idle_s=0.1)
    yield v
    v.stop()


@pytest.fixture(scope="module")
def page(viewer):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True,
                                    args=["--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader"])
        pg = browser.new_page(viewport={"width": 900, "height": 600}, accept_downloads=True)
        pg.goto(f"http://127.0.0.1:{viewer.server.get_port()}/")
        _wait_frame(pg, 0, full=True)
        yield pg
        browser.close()


def _frame_no(pg) -> int:
    import re

    m = re.search(r"frame (\d+)", pg.inner_text("body"))
    return int(m.group(1)) if m else 0


def _wait_frame(pg, after: int, full: bool = True, timeout_ms: int = 60_000) -> int:
    """Wait until the status shows a frame newer than ``after`` (a full one if ``full``)."""
    kind = "full" if full else ""
    pg.wait_for_function(
        """([after, kind]) => { const m = document.body.innerText.match(/frame (\\d+) · (full|preview)/);
             return m && +m[1] > after && (!kind || m[2] === kind); }""",
        arg=[after, kind], timeout=timeout_ms)
    return _frame_no(pg)


def _idle(pg, viewer) -> int:
    assert viewer.scheduler.wait_idle(60)
    return _wait_frame(pg, 0)


def _canvas(pg) -> np.ndarray:
    from PIL import Image

    png = pg.locator("canvas").first.screenshot()
    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(np.float32)
    return img[:, : int(img.shape[1] * 0.55)]  # left of the control panel


def _label_id(pg, folder: str | None, label: str) -> str:
    """The id a control's label points at, inside the panel folder titled ``folder`` (None:
    the first visible label of that text)."""
    if folder is not None:
        pg.get_by_text(folder).first.wait_for()
    pg.locator("label", has_text=label).first.wait_for()
    return pg.evaluate(
        """([folder, label]) => {
             const f = folder === null ? document : [...document.querySelectorAll('div')].find(
                 d => d.textContent.startsWith(folder) && d.querySelector('label'));
             const l = [...f.querySelectorAll('label')].find(l => l.textContent === label
                 && l.offsetParent !== null);
             return l.getAttribute('for'); }""", [folder, label])


def _drag_slider(pg, folder: str, label: str, frac: float) -> None:
    """Drag a slider's thumb with the mouse to ``frac`` of its track."""
    track = pg.locator(f"[id='{_label_id(pg, folder, label)}']")
    box = track.bounding_box()
    thumb = track.locator("[role=slider]").bounding_box()
    y = thumb["y"] + thumb["height"] / 2
    pg.mouse.move(thumb["x"] + thumb["width"] / 2, y)
    pg.mouse.down()
    for k in range(1, 9):
        pg.mouse.move(box["x"] + box["width"] * (0.5 + (frac - 0.5) * k / 8), y)
        pg.wait_for_timeout(30)
    pg.mouse.up()


def _row_inputs(pg, folder: str, label: str):
    """The number inputs of a control row (a vector: three)."""
    ident = _label_id(pg, folder, label)
    row = pg.locator(f"label[for='{ident}']").locator("xpath=ancestor::div[3]")
    return row.locator("input:not([type=hidden])")


def _type(inp, value) -> None:
    inp.fill(str(value))
    inp.press("Enter")


def test_page_shows_the_object(page, viewer):
    img = _canvas(page)
    bg = np.median(np.concatenate([img[:8].reshape(-1, 3), img[-8:].reshape(-1, 3)]), axis=0)
    differs = np.abs(img - bg).max(axis=-1) > 30
    assert differs.mean() > 0.02, "the object does not appear"
    assert "error" not in page.inner_text("body").lower()


def test_warp_slider_changes_the_image(page, viewer):
    page.get_by_role("tab", name="Warps").click()
    page.get_by_role("button", name="Add warp").click()  # bend
    n = _idle(page, viewer)
    before = _canvas(page)
    _drag_slider(page, "1. bend", "angle", 0.85)
    n = _wait_frame(page, n, full=True)
    assert viewer.scheduler.wait_idle(60)
    after = _canvas(page)
    angle = viewer.session.doc["warp"][0]["angle"]
    assert angle > 60, angle
    assert np.abs(after - before).max(axis=-1).mean() > 2.0, "bending did not change the image"


def test_light_changes_the_image(page, viewer):
    page.get_by_role("tab", name="Lights").click()
    n = _idle(page, viewer)
    before = _canvas(page)
    x, y, z = _row_inputs(page, "light 1", "position").all()
    _type(x, -1.6)
    # the server's echo of the first edit re-sends the whole vector: type the second after it,
    # or the echo can overwrite it with the old value (seen once under load)
    t0 = time.time()
    while viewer.session.doc["light"][0]["position"][0] != -1.6 and time.time() - t0 < 30:
        time.sleep(0.05)
    page.wait_for_timeout(200)
    _type(y, 1.2)
    _wait_frame(page, n)
    assert viewer.scheduler.wait_idle(60)
    assert viewer.session.doc["light"][0]["position"][:2] == [-1.6, 1.2]
    assert np.abs(_canvas(page) - before).max(axis=-1).mean() > 2.0, "moving the light did not change the image"


def test_bad_value_shows_an_error_and_the_next_change_renders(page, viewer):
    page.get_by_role("tab", name="Warps").click()
    page.locator(f"[id='{_label_id(page, None, 'warp')}']").click()
    page.get_by_role("option", name="twist").click()
    page.get_by_role("button", name="Add warp").click()
    n = _idle(page, viewer)
    inputs = _row_inputs(page, "2. twist", "axis").all()
    for inp in inputs:
        _type(inp, 0)
    page.wait_for_function("document.body.innerText.includes('error:')", timeout=30_000)
    assert "non-zero" in page.inner_text("body")
    assert viewer.session.doc["warp"][1].get("axis", [0, 0, 1]) != [0.0, 0.0, 0.0]
    _type(inputs[0], 1)  # a valid axis again: (1, 0, 0)
    _wait_frame(page, n)
    page.wait_for_function("!document.body.innerText.includes('error:')", timeout=30_000)
    assert viewer.session.doc["warp"][1]["axis"] == [1.0, 0.0, 0.0]


def test_exported_scene_renders_the_viewer_frame(page, viewer, tmp_path):
    page.get_by_role("tab", name="Save").click()
    _idle(page, viewer)
    with page.expect_download() as d:
        page.get_by_role("button", name="Save frame (EXR)").click()
    d.value.save_as(tmp_path / "viewer.exr")
    with page.expect_download() as d:
        page.get_by_role("button", name="Export scene (TOML)").click()
    d.value.save_as(tmp_path / "scene.toml")
    text = (tmp_path / "scene.toml").read_text()
    assert "[[warp]]" in text and "look_at" in text
    res = CliRunner().invoke(app, ["render", "--scene", str(tmp_path / "scene.toml"), "-o", str(tmp_path / "cli.exr")])
    assert res.exit_code == 0, res.output
    a, b = read_exr(tmp_path / "viewer.exr")["RGBA"], read_exr(tmp_path / "cli.exr")["RGBA"]
    W, H = viewer.session.anim.size
    assert a.shape == b.shape == (H, W, 4)
    mse = float(np.mean((a[..., :3] - b[..., :3]) ** 2))
    peak = float(a[..., :3].max())
    psnr = np.inf if mse == 0 else 10 * np.log10(peak**2 / mse)
    assert psnr > 80.0, psnr  # the same frame (within 0.1 dB of anything, by far)


def test_dragging_a_light_gizmo_moves_the_light(page, viewer):
    """Grab a light's gizmo by its z arrow and drag it up the screen: the light rises."""
    from srf.rig import Camera, direction_from_angles

    s = viewer.session
    box = page.locator("canvas").first.bounding_box()
    W, H = int(box["width"]), int(box["height"])
    # a view from far enough to see the lights, with a light's gizmo left of the panel
    found = None
    for az in range(0, 360, 30):
        eye = 6.0 * direction_from_angles(az, 20.0)
        cam = Camera.look_at(eye, (0, 0, 0), (0, 0, 1), 60.0, W, H)
        for i, light in enumerate(s.doc["light"]):
            p0 = np.asarray(light["position"], float)
            (a, b), z = cam.project(np.array([p0 + [0, 0, 0.3], p0 + [0, 0, 0.9]]))
            if z.min() > 0 and 20 < a[0] < W * 0.5 and 170 < a[1] < H - 20:
                # 80 px up the z arrow, from near its head (the easiest part to grab)
                found = (eye, i, p0, a, a + 80.0 * (b - a) / np.linalg.norm(b - a))
                break
        if found:
            break
    assert found, "no view shows a light's gizmo left of the panel"
    eye, i, p0, a, b = found
    s.set_camera(eye, [0.0, 0.0, 0.0], [0.0, 0.0, 1.0], 60.0)
    for c in viewer.server.get_clients().values():
        viewer._push_camera(c)
    viewer._request_all()
    # the page eases its camera to the new pose: wait until it reports the pose
    client = next(iter(viewer.server.get_clients().values()))
    for _ in range(100):
        if np.allclose(client.camera.position, eye, atol=1e-3):
            break
        page.wait_for_timeout(50)
    page.wait_for_timeout(300)
    n = _idle(page, viewer)
    page.mouse.move(box["x"] + a[0], box["y"] + a[1])
    page.mouse.down()
    for k in range(1, 11):
        page.mouse.move(box["x"] + a[0] + (b[0] - a[0]) * k / 10, box["y"] + a[1] + (b[1] - a[1]) * k / 10)
        page.wait_for_timeout(40)
    page.mouse.up()
    _wait_frame(page, n)
    assert viewer.scheduler.wait_idle(60)
    p1 = np.asarray(s.doc["light"][i]["position"], float)
    assert p1[2] > p0[2] + 0.05 and np.allclose(p1[:2], p0[:2], atol=1e-3), (p0, p1)


def test_degenerate_warp_is_shown_in_the_page(page, viewer):
    """A bend of 180 degrees over a short range folds the doll: the render's refusal (a Jacobian
    singular or flipping orientation) appears in the page, the server keeps running, and with
    "skip degenerate surfels" the frame renders."""
    page.get_by_role("tab", name="Warps").click()
    n = _idle(page, viewer)
    _type(_row_inputs(page, "1. bend", "z0").first, -0.1)
    _type(_row_inputs(page, "1. bend", "z1").first, 0.1)
    _type(_row_inputs(page, "1. bend", "angle").first, 180)
    page.wait_for_function("document.body.innerText.includes('error:')", timeout=60_000)
    assert "orientation-flipping" in page.inner_text("body")
    page.get_by_text("skip degenerate surfels").click()
    _wait_frame(page, n)
    page.wait_for_function("!document.body.innerText.includes('error:')", timeout=60_000)
    assert viewer.session.doc["render"]["allow_degenerate"] is True
    page.wait_for_function("document.body.innerText.includes('warning:')", timeout=60_000)
    assert "not rendering those surfels" in page.inner_text("body")


def test_play_advances_time_and_stops_on_a_full_frame(page, viewer):
    """"play" runs the timeline (previews of the newest time); unticking it renders the full
    frame where it stopped."""
    page.get_by_role("tab", name="Time").click()
    _idle(page, viewer)
    s = viewer.session
    t_before = s.t
    page.get_by_text("play (previews, looping)").click()
    page.wait_for_function(
        "/frame \\d+ · preview .* t = (\\d+\\.\\d+) s/.test(document.body.innerText)", timeout=30_000)
    page.wait_for_timeout(1500)
    page.get_by_text("play (previews, looping)").click()
    assert viewer.scheduler.wait_idle(60)
    n = _wait_frame(page, 0, full=True)
    assert s.t != t_before and 0.0 <= s.t <= s.duration()
    assert f"t = {s.t:.2f} s" in page.inner_text("body") and n > 0


def test_jump_to_an_acquisition_view(page, viewer):
    """"Jump to view" puts the camera at that acquisition camera, looking along its axis."""
    page.get_by_role("tab", name="View").click()
    n = _idle(page, viewer)
    _type(_row_inputs(page, None, "acquisition view").first, 5)
    page.get_by_role("button", name="Jump to view").click()
    _wait_frame(page, n)
    assert viewer.scheduler.wait_idle(60)
    cam = viewer.renderer.rig.camera(5)
    eye, target, up, fov = viewer.session.camera_pose()
    assert np.allclose(eye, cam.center, atol=1e-6)
    d = np.asarray(target) - np.asarray(eye)
    assert np.allclose(d / np.linalg.norm(d), cam.forward, atol=1e-6)
