"""The `srf` command line: thin; parses arguments, calls the API, prints.

User errors (:class:`srf.errors.SrfError`) print one line on stderr and exit with status 2.
"""

from __future__ import annotations

import functools
import json
import math
import os

# Small batched eigendecompositions (the codec) run up to 25x slower with OpenBLAS's own threads
# competing against Embree's and Numba's; one BLAS thread is faster here. Must precede numpy.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table
from typer.core import TyperGroup

from srf.errors import SrfError
from srf.render.options import DEFAULTS as RENDER
from srf.render.options import option_doc
from srf.settings import TARGET_PSNR_DB
from srf.viz import MAX_EXPOSURE_EV

out = Console()
err = Console(stderr=True)


class _Group(TyperGroup):
    """The `srf` group: a usage error (a missing argument, a value typer cannot convert) is one
    line on stderr and exit status 2, like every other refusal, not typer's boxed panel."""

    def main(self, *args, standalone_mode: bool = True, **kwargs):
        import sys

        try:  # typer >= 0.23 vendors click
            from typer._click.exceptions import ClickException, NoArgsIsHelpError
        except ImportError:
            from click.exceptions import ClickException
            NoArgsIsHelpError = getattr(__import__("click.exceptions").exceptions, "NoArgsIsHelpError", ())
        try:
            code = super().main(*args, standalone_mode=False, **kwargs)
        except NoArgsIsHelpError as e:
            e.show()
            code = 2
        except ClickException as e:
            where = f" (see `{e.ctx.command_path} --help`)" if getattr(e, "ctx", None) is not None else ""
            msg = " ".join(e.format_message().split())
            err.print(f"[bold red]error:[/] {escape(one_line(msg + where))}", highlight=False, soft_wrap=True)
            code = 2
        except typer.Abort:
            err.print("interrupted", highlight=False)
            code = 130
        if not standalone_mode:
            return code
        sys.exit(code if isinstance(code, int) else 0)


app = typer.Typer(
    cls=_Group,
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="srf: render deformable surface reflectance fields.",
)


def one_line(msg: str) -> str:
    """A message as one printable line: line breaks and other control characters (a key or a
    path from a file may hold them) escaped, so a refusal is always one line on the terminal."""
    if msg.isprintable():
        return msg
    return "".join(c if c.isprintable() else c.encode("unicode_escape").decode("ascii") for c in msg)


def user_errors(fn):
    """Turn SrfError into a one-line message and exit status 2 (no traceback)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except SrfError as e:
            err.print(f"[bold red]error:[/] {escape(one_line(str(e)))}", highlight=False, soft_wrap=True)
            raise typer.Exit(2) from None
        except OSError as e:
            # the file system refused (permissions, a full disk, a path that is not a folder):
            # the user's environment, not a bug
            where = f": {e.filename}" if getattr(e, "filename", None) else ""
            err.print(f"[bold red]error:[/] {escape(one_line(f'{e.strerror or e}{where}'))}", highlight=False,
                      soft_wrap=True)
            raise typer.Exit(2) from None
        except KeyboardInterrupt:
            err.print("interrupted", highlight=False)
            raise typer.Exit(130) from None

    return wrapper


def _output(path: Optional[Path], folder: bool = False, suffixes: tuple[str, ...] = ()) -> Optional[Path]:
    """Check an output path before any work (None passes): a file output must not be a folder
    (and must end in one of ``suffixes`` when given), a folder output not a file, and the folder
    it goes in must be creatable and writable (nothing is created here). InputError with one
    line otherwise."""
    from srf.errors import InputError

    if path is None:
        return None
    if "\0" in str(path):
        raise InputError("an output path must not contain a NUL character")
    if suffixes and path.suffix.lower() not in suffixes:
        raise InputError(f"output must end in {' or '.join(suffixes)}, got {path.name!r}")
    if folder and path.exists() and not path.is_dir():
        raise InputError(f"cannot write into {path}: it is a file, not a folder")
    if not folder and path.is_dir():
        raise InputError(f"cannot write {path}: it is a folder")
    # the nearest folder that exists must take new entries; missing folders below it are
    # made by the writer once there is something to write (a refusal creates nothing)
    parent = path.parent
    for p in (parent, *parent.parents):
        if p.exists():
            if not p.is_dir():
                raise InputError(f"cannot write {path}: {p} is not a folder")
            if not os.access(p, os.W_OK | os.X_OK):
                raise InputError(f"cannot write {path}: {p} is not writable")
            break
    return path


class _LazyProgress:
    """A rich progress bar that appears only once work starts, so an early error prints alone."""

    def __init__(self) -> None:
        self.prog: Progress | None = None
        self.tasks: dict[str, int] = {}

    def update(self, name: str, done: int, total: int | None) -> None:
        if self.prog is None:
            self.prog = Progress(
                TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn(),
                console=err, transient=False,
            )
            self.prog.start()
        if name not in self.tasks:
            self.tasks[name] = self.prog.add_task(name, total=total)
        self.prog.update(self.tasks[name], completed=done, total=total)

    def __enter__(self) -> "_LazyProgress":
        return self

    def __exit__(self, exc_type, *exc) -> None:
        if self.prog is not None:
            if exc_type is not None:  # a refusal prints its one line alone
                self.prog.live.transient = True
            self.prog.stop()


@app.command()
@user_errors
def acquire(
    ctx: typer.Context,
    output: Path = typer.Option(..., "-o", "--output", help="Store to write (a directory, e.g. doll.srf)."),
    scene: str = typer.Option("doll", "--scene", help="Builtin scene: doll, materials, bunny or mug (the mug: Mitsuba backend)."),
    preset: str = typer.Option("demo", "--preset", help="Rig and settings preset: tiny, demo, doll or mug."),
    rig: Optional[Path] = typer.Option(None, "--rig", help="Rig JSON replacing the preset's rig (see docs/rig.md)."),
    keep_raw: bool = typer.Option(False, "--keep-raw", help="Also store the raw float16 images."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing store or partial acquisition."),
    codec_psnr: Optional[float] = typer.Option(None, "--codec-psnr", help=f"Codec PSNR target in dB (default: the preset's, 51 for demo and doll, else {TARGET_PSNR_DB:g}; higher: more detail, more bytes)."),
    force: bool = typer.Option(False, "--force", help="Run even an acquisition estimated to take more than a day."),
    mesh: Optional[Path] = typer.Option(None, "--mesh", help="Capture your own model instead of a builtin scene: glTF/GLB, OBJ+MTL or PLY (see docs/meshes.md)."),
    up: str = typer.Option("y", "--up", help="The model's up axis, y or z (with --mesh; glTF is y)."),
    scale: str = typer.Option("auto", "--scale", help="auto (fit the stage's sphere) or model units to stage units (with --mesh)."),
    backend: Optional[str] = typer.Option(None, "--backend", help="stage (direct light, Embree) or mitsuba (Mitsuba 3's path tracer: pip install 'srf[mitsuba]'); default stage, mitsuba for the mug."),
    spp: Optional[int] = typer.Option(None, "--spp", help="Mitsuba samples per pixel (default 64; with --backend mitsuba)."),
    max_depth: Optional[int] = typer.Option(None, "--max-depth", help="Mitsuba path length (default 8, the mug 16; 2 = direct light only)."),
    light_size: Optional[float] = typer.Option(None, "--light-size", help="Mitsuba: the acquisition lights' angular diameter in degrees (default 0: ideal lights; the mug 8)."),
    mitsuba_variant: str = typer.Option("auto", "--mitsuba-variant", help="auto, scalar_rgb or llvm_ad_rgb (needs LLVM 19)."),
    mitsuba_scene: Optional[Path] = typer.Option(None, "--mitsuba-scene", help="Capture a Mitsuba XML scene as it is (its sensors, emitters and integrator replaced by the rig's)."),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", help="Dask scheduler address (tcp://host:8786): render views on that cluster."),
    workers: Optional[int] = typer.Option(None, "--workers", help="Render views on a local Dask cluster of N processes."),
):
    """Render a builtin scene or your own model in the virtual light stage into a new SRF store (resumable)."""
    from srf.acquire import acquire as run
    from srf.errors import InputError
    from srf.rig import Rig, get_preset

    def given(name):  # (by name: typer may carry its own copy of click's ParameterSource)
        return getattr(ctx.get_parameter_source(name), "name", "DEFAULT") != "DEFAULT"

    if mesh is not None and given("scene"):
        raise InputError("--scene conflicts with --mesh (the model is the scene)")
    if mitsuba_scene is not None and given("scene"):
        raise InputError("--scene conflicts with --mitsuba-scene (the Mitsuba scene is the scene)")
    from srf.acquire import default_backend

    backend = backend if backend is not None else default_backend(scene if mesh is None and mitsuba_scene is None else None)
    if backend != "mitsuba" and (given("mitsuba_variant") or mitsuba_scene is not None or spp is not None
                                 or max_depth is not None or light_size is not None):
        raise InputError("--spp, --max-depth, --light-size, --mitsuba-variant and --mitsuba-scene need --backend mitsuba")
    if mesh is None and (given("up") or given("scale")):
        raise InputError(f"{'--up' if given('up') else '--scale'} needs --mesh")
    get_preset(preset)
    _output(output, folder=True)
    the_rig = Rig.from_json(rig) if rig is not None else None
    what = mesh.name if mesh is not None else mitsuba_scene.name if mitsuba_scene is not None else scene

    def warn(m: str) -> None:
        err.print(f"[yellow]warning:[/] {escape(one_line(m))}", highlight=False, soft_wrap=True)

    with _LazyProgress() as prog:

        def cb(done: int, total: int) -> None:
            prog.update(f"acquire {what}/{preset}", done, total)

        res = run(output, scene=scene, preset=preset, rig=the_rig, keep_raw=keep_raw,
                  overwrite=overwrite, progress=cb, codec_psnr_db=codec_psnr, force=force,
                  mesh=mesh, up=up, scale=scale, warn=warn, backend=backend, mitsuba_spp=spp,
                  max_depth=max_depth, mitsuba_variant=mitsuba_variant, mitsuba_scene=mitsuba_scene,
                  light_size_deg=light_size, scheduler=scheduler, workers=workers)
    rate = ""
    if res.seconds > 0 and res.rays:
        rate = f", {res.rays / res.seconds / 1e6:.1f} M{'samples' if backend == 'mitsuba' else 'rays'}/s"
    out.print(f"acquired {res.views_rendered} views{' (resumed)' if res.resumed else ''} "
              f"in {res.seconds:.1f} s{rate} -> {res.path}", highlight=False)


@app.command("import")
@user_errors
def import_cmd(
    source: Path = typer.Argument(..., help="Capture folder (see docs/import.md)."),
    output: Path = typer.Option(..., "-o", "--output", help="Store to write (a directory, e.g. vase.srf)."),
    fmt: str = typer.Option("auto", "--format", help="Layout: auto, folder, diligent-mv, openillumination or nerf."),
    views: Optional[str] = typer.Option(None, "--views", help="Views to import: a slice a:b[:step] or a list i,j,k."),
    lights: Optional[str] = typer.Option(None, "--lights", help="Lights to import, as --views."),
    mask_threshold: Optional[float] = typer.Option(None, "--mask-threshold", help="Threshold of derived masks (captures without masks), a fraction of the view's bright level (default 0.05)."),
    keep_raw: bool = typer.Option(False, "--keep-raw", help="Also store the raw float16 images."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing store or partial import."),
    codec_psnr: Optional[float] = typer.Option(None, "--codec-psnr", help=f"Codec PSNR target in dB (default: the one the capture records, srf exports the store's, else {TARGET_PSNR_DB:g})."),
    light_positions: Optional[Path] = typer.Option(None, "--light-positions", help="openillumination: the LED positions file (light_pos.npy, (N, 3); default: found in the capture folder or the two above it)."),
    scene: Optional[str] = typer.Option(None, "--scene", help="The builtin scene the capture shows (an export of a stage store), so that srf eval --suite static scores the import against the stage's truth."),
):
    """Import a real capture (cameras, lights, images) into a new SRF store (resumable)."""
    from srf.ingest.pipeline import import_capture

    _output(output, folder=True)

    layout = {}

    def opened(cap) -> None:
        layout["name"] = (f"{cap.format}, {cap.rig.n_views} views x {cap.rig.n_lights} lights x "
                          f"{cap.rig.width}x{cap.rig.height}")
        for w in cap.warnings:
            err.print(f"[yellow]warning:[/] {escape(one_line(w))}", highlight=False, soft_wrap=True)

    with _LazyProgress() as prog:

        def cb(phase: str, done: int, total: int) -> None:
            prog.update(f"{phase} ({layout.get('name', fmt)})", done, total)

        res = import_capture(source, output, fmt=fmt, views=views, lights=lights, overwrite=overwrite,
                             progress=cb, codec_psnr_db=codec_psnr, keep_raw=keep_raw,
                             mask_threshold=mask_threshold, on_open=opened, light_positions=light_positions, scene=scene)
    out.print(f"imported {res.views_written} views{' (resumed)' if res.resumed else ''} of {layout['name']} "
              f"in {res.seconds:.1f} s ({res.images_per_second:.1f} images/s) -> {res.path}; "
              f"next: srf build {res.path}", highlight=False, soft_wrap=True)


@app.command("export")
@user_errors
def export_cmd(
    store: str = typer.Argument(..., help="SRF store to export."),
    output: Path = typer.Option(..., "-o", "--output", help="Folder to write (new or empty)."),
    fmt: str = typer.Option("folder", "--format", help="Layout: folder, diligent-mv or nerf (near point lights)."),
    images: Optional[str] = typer.Option(None, "--images", help="Image files: exr or png16 (16-bit linear PNG; default exr for folder, png16 for diligent-mv)."),
    views: Optional[str] = typer.Option(None, "--views", help="Views to export: a slice a:b[:step] or a list i,j,k."),
    truth: bool = typer.Option(False, "--truth", help="Also render the virtual stage's ground truth (novel views, novel lights, deformed poses) into DIR/truth (a store of a builtin scene)."),
):
    """Write a store's decoded images, cameras and lights in a standard capture layout."""
    from srf.export import export_store

    _output(output, folder=True)
    kind = images or {"diligent-mv": "png16"}.get(fmt, "exr")
    with _LazyProgress() as prog:

        def cb(done: int, total: int) -> None:
            prog.update("export", done, total)

        def tcb(done: int, total: int) -> None:
            prog.update("truth", done, total)

        res = export_store(store, output, fmt=fmt, image_type=kind, progress=cb, views=views, truth=truth,
                           truth_progress=tcb)
    out.print(f"exported {store} as {fmt} ({kind}) -> {res}", highlight=False)


@app.command()
@user_errors
def build(
    store: str = typer.Argument(..., help="SRF store to build."),
    force: bool = typer.Option(False, "--force", help="Rebuild stages already complete."),
    no_eval: bool = typer.Option(False, "--no-eval", help="Skip measuring the hull against the true mesh."),
    spacing_px: Optional[float] = typer.Option(None, "--spacing-px", help="Surfel spacing in acquisition pixels (default: the preset's)."),
    hull_resolution: Optional[int] = typer.Option(None, "--hull-resolution", help="Voxels along the longest side of the carving grid."),
    carve_tolerance: Optional[float] = typer.Option(None, "--carve-tolerance", help="Keep voxels outside the masks of up to this fraction of the views that see them, in [0, 0.5) (calibration and mask error; rebuilds the impostor)."),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", help="Dask scheduler address: compress views on that cluster."),
    workers: Optional[int] = typer.Option(None, "--workers", help="Compress views on a local Dask cluster of N processes."),
    codec_psnr: Optional[float] = typer.Option(None, "--codec-psnr", help="Re-encode every view at this codec PSNR target in dB (needs the raw images)."),
    photo_consistency: Optional[bool] = typer.Option(None, "--photo-consistency/--no-photo-consistency", help="Clear the visibility bits of cameras whose images disagree with the surfel's other cameras (they see another surface: the hull's error); on by default; the other choice rebuilds the impostor."),
):
    """Build the impostor (visual hull surfels with visibility) and the codes of a store."""
    from srf.build import build as run
    from srf.cluster import check_cluster_args

    check_cluster_args(scheduler, workers)
    with _LazyProgress() as prog:
        cb = prog.update

        res = run(store, force=force, progress=cb, evaluate=not no_eval, spacing_px=spacing_px,
                  hull_resolution=hull_resolution, scheduler=scheduler, workers=workers,
                  codec_psnr_db=codec_psnr, carve_tolerance=carve_tolerance,
                  photo_consistency=photo_consistency)
    if res.stages_run:
        out.print("built " + ", ".join(f"{s} ({res.seconds[s]:.1f} s)" for s in res.stages_run),
                  highlight=False)
    else:
        out.print("nothing to build: every stage is complete", highlight=False)


@app.command()
@user_errors
def info(
    store: str = typer.Argument(..., help="SRF store."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON instead of a table."),
    verify: bool = typer.Option(True, "--verify/--no-verify", help="Read every chunk to check its checksum."),
):
    """Describe a store: shape, stages, size, compression, impostor quality."""
    from srf.build import store_info
    from srf.store import SrfStore

    s = SrfStore.open(store, require=("acquire",))
    if verify:
        s.verify()
    d = store_info(s)
    if as_json:
        from srf.eval.protocol import jsonable

        # strict JSON: a figure that is not finite (no hull evaluation, say) is null, not NaN
        print(json.dumps(jsonable(d), indent=1, allow_nan=False))
        return
    t = Table(show_header=False, box=None)
    for k, v in d.items():
        if isinstance(v, float):
            v = f"{v:.4g}"
        t.add_row(k, str(v))
    out.print(t)


@app.command()
@user_errors
def sheet(
    store: str = typer.Argument(..., help="SRF store."),
    output: Path = typer.Option(..., "-o", "--output", help="PNG to write."),
    views: int = typer.Option(4, "--views", min=1, max=64),
    lights: int = typer.Option(6, "--lights", min=1, max=64),
    verify: bool = typer.Option(True, "--verify/--no-verify", help="Read every chunk to check its checksum first."),
):
    """Write a tone-mapped contact sheet of reflectance images (decoded) and masks."""
    from srf.files import write_png
    from srf.store import SrfStore
    from srf.viz import contact_sheet

    _output(output, suffixes=(".png",))
    s = SrfStore.open(store, require=("acquire", "codes"))
    if verify:  # the sheet shows a few views: a damaged other one would pass unseen
        s.verify()
    img = contact_sheet(s, views=views, lights=min(lights, s.n_lights))
    write_png(output, img)
    out.print(f"wrote {output}", highlight=False)


def _parse_pixel_sizes(sizes: Optional[str]) -> tuple[int, ...]:
    """``--pixel-sizes 256,512,1024`` -> (256, 512, 1024); each a square frame's side."""
    from srf.errors import InputError

    if sizes is None:
        return ()
    try:
        out = tuple(int(x) for x in sizes.split(","))
    except ValueError:
        raise InputError(f"bad --pixel-sizes {sizes!r}: expected sides, e.g. 256,512,1024") from None
    for n in out:
        _parse_size(f"{n}x{n}")
    return out


def _parse_size(size: Optional[str]) -> Optional[tuple[int, int]]:
    from srf.errors import InputError

    if size is None:
        return None
    w, sep, h = size.lower().partition("x")
    try:
        W, H = int(w), int(h)
    except ValueError:
        raise InputError(f"bad --size {size!r}: expected WxH, e.g. 512x512") from None
    if not sep or not (8 <= W <= 16384 and 8 <= H <= 16384):
        raise InputError(f"bad --size {size!r}: expected WxH with sides in [8, 16384]")
    from srf import budget

    # before anything is read: the frame's buffers alone may not fit
    budget.check_memory(f"rendering a {W}x{H} frame", budget.render_bytes(W, H))
    return W, H


@app.command()
@user_errors
def render(
    ctx: typer.Context,
    store: Optional[str] = typer.Argument(None, help="Built SRF store (not with --scene: the scene file names it)."),
    output: Path = typer.Option(..., "-o", "--output", help="Image to write: .exr (linear HDR + alpha + depth) or .png."),
    scene: Optional[Path] = typer.Option(None, "--scene", help="Render a scene file (docs/scene-files.md; what `srf view` exports) at --time: its store, size, camera, lights, environment, warps and render settings."),
    camera: Optional[str] = typer.Option(None, "--camera", help="orbit:az=..,el=..,dist=..,fov=..  |  view:N  |  camera.json"),
    light: list[str] = typer.Option([], "--light", help="point:pos=x,y,z:rgb=r,g,b[:atten=c,l,q]  |  dir:dir=x,y,z:rgb=r,g,b (repeatable)"),
    env: Optional[str] = typer.Option(None, "--env", help="Lat-long HDR environment map (EXR), or a builtin: studio, sunset."),
    env_rotate: float = typer.Option(0.0, "--env-rotate", help="Turn the map about +Z (degrees)."),
    env_scale: float = typer.Option(1.0, "--env-scale", help="Multiply the map's radiance."),
    env_path: str = typer.Option(RENDER.env_path, "--env-path", help=f"auto | project | sample: {option_doc('env_path')}."),
    light_prior: str = typer.Option(RENDER.light_prior, "--light-prior", help=f"cosine | none: {option_doc('light_prior')}."),
    env_samples: int = typer.Option(RENDER.env_samples, "--env-samples", help=option_doc("env_samples").capitalize() + "."),
    size: Optional[str] = typer.Option(None, "--size", help="WxH (default: the acquisition size)."),
    exposure: Optional[float] = typer.Option(None, "--exposure", help="PNG exposure in stops (default: automatic)."),
    filmic: bool = typer.Option(False, "--filmic", help="PNG: filmic shoulder instead of clipping."),
    lowpass: float = typer.Option(RENDER.lowpass_px, "--lowpass", help=option_doc("lowpass_px").capitalize() + "."),
    cache_mb: float = typer.Option(RENDER.cache_mb, "--cache-mb", help=option_doc("cache_mb").capitalize() + "."),
    sampling: str = typer.Option(RENDER.sampling, "--sampling", help=f"auto | nearest | bilinear: {option_doc('sampling')}."),
    shade_at: str = typer.Option(RENDER.shade_at, "--shade-at", help=f"surfel | pixel: {option_doc('shade_at')}."),
    k_cameras: int = typer.Option(RENDER.k_cameras, "--k-cameras", help=option_doc("k_cameras").capitalize() + "."),
    k_lights: int = typer.Option(RENDER.k_lights, "--k-lights", help=option_doc("k_lights").capitalize() + "."),
    stats: bool = typer.Option(False, "--stats", help="Print the frame statistics and stage times."),
    warp: list[str] = typer.Option([], "--warp", help="name:key=value,... (repeatable, applied in order; see docs/warps.md)."),
    warp_file: Optional[Path] = typer.Option(None, "--warp-file", help="Warp stack as a JSON or TOML file (applied after --warp)."),
    time_: float = typer.Option(0.0, "--time", help="Time t at which keyframed warp parameters are evaluated."),
    lookup: str = typer.Option(RENDER.lookup, "--lookup", help="rotation | none | inverse-jacobian | fitted-brdf"),
    viz: Optional[str] = typer.Option(None, "--viz", help="blend-cameras | blend-lights | anisotropy"),
    allow_degenerate: bool = typer.Option(False, "--allow-degenerate", help="Warn (and skip those surfels) instead of failing where the warp's Jacobian is singular or flips orientation."),
):
    """Render a stored reflectance field from a new viewpoint under new light, optionally deformed."""
    from srf.errors import InputError
    from srf.files import write_exr, write_png
    from srf.render import Renderer, RenderOptions
    from srf.render.envmap import EnvironmentMap
    from srf.render.lights import parse_light
    from srf.rig import camera_from_spec
    from srf.store import SrfStore
    from srf.viz import auto_exposure, tonemap

    if exposure is not None and not (abs(exposure) <= MAX_EXPOSURE_EV):
        raise InputError(f"bad --exposure {exposure!r}: stops must be a number in [-{MAX_EXPOSURE_EV:g}, {MAX_EXPOSURE_EV:g}]")
    suffix = output.suffix.lower()
    if suffix not in (".exr", ".png"):
        raise InputError(f"output must end in .exr or .png, got {output.name!r}")
    if not math.isfinite(time_) or abs(time_) > 1e9:
        raise InputError(f"bad --time {time_!r}: must be a finite number of seconds")
    if scene is not None:
        # (by name: typer may carry its own copy of click's ParameterSource)
        given = [p.opts[0] for p in ctx.command.params if p.name not in ("output", "scene", "time_", "stats")
                 and getattr(ctx.get_parameter_source(p.name), "name", "DEFAULT") != "DEFAULT"]
        if given:
            raise InputError(f"{given[0] if given[0].startswith('-') else 'STORE'} conflicts with --scene "
                             "(the scene file sets the store, camera, lights, size and render settings)")
        _output(output)
        return _render_scene(scene, output, time_, stats)
    if store is None:
        raise InputError("give a STORE to render, or --scene FILE")
    _output(output)
    wh = _parse_size(size)
    lights = [parse_light(s) for s in light]
    envmap = None
    if env is not None:
        if env in ("studio", "sunset"):
            envmap = EnvironmentMap.builtin(env, rotate_deg=env_rotate, scale=env_scale)
        else:
            envmap = EnvironmentMap.from_exr(env, rotate_deg=env_rotate, scale=env_scale)
    s = SrfStore.open(store, require=("acquire", "codes", "impostor"))
    cam = camera_from_spec(camera, s.rig, wh)
    if not lights and envmap is None:
        lights = [parse_light("dir:dir=0.5,-0.6,0.62:rgb=1,1,1")]
    warp_obj = _warp_stack(warp, warp_file)
    r = Renderer(s, RenderOptions(lowpass_px=lowpass, cache_mb=cache_mb, env_path=env_path,
                                  env_samples=env_samples, sampling=sampling, shade_at=shade_at, k_cameras=k_cameras,
                                  k_lights=k_lights, lookup=lookup, viz=viz, light_prior=light_prior))
    deformed = None
    if warp_obj is not None:
        deformed = r.deform(warp_obj, time_, allow_degenerate=allow_degenerate,
                            warn=lambda m: err.print(f"[yellow]warning:[/] {m}", highlight=False))
    r.check_camera(cam, deformed)
    frame = r.render(cam, lights, env=envmap, deformed=deformed)
    if viz is not None:
        # visualizations are colors in [0, 1]: no exposure, no tone curve
        exposure, filmic = 0.0, False
    if suffix == ".exr":
        write_exr(output, frame.rgb, frame.alpha, frame.depth)
    else:
        import numpy as np

        if exposure is None:
            k = auto_exposure(frame.rgb, np.repeat((frame.alpha > 0.5)[..., None], 3, -1), 99.0)
            ev = float(np.log2(k))
        else:
            ev = exposure
        write_png(output, tonemap(frame.rgb, ev, "filmic" if filmic else "clip"), frame.alpha)
    if stats:
        _print_stats(frame.stats)
    out.print(f"wrote {output} ({cam.width}x{cam.height}, {frame.stats.get('ms_total', 0):.0f} ms)",
              highlight=False)


def _render_scene(scene: Path, output: Path, t: float, stats: bool) -> None:
    """`srf render --scene`: the scene file's frame at time t, written as `srf animate` writes
    its frames (EXR linear; PNG with the file's exposure and tone; "auto" exposure as animate
    decides it, from the frame itself here)."""
    from srf import animate as am
    from srf import budget
    from srf.files import write_exr, write_png

    anim = am.load_scene(scene)
    budget.check_memory(f"rendering a {anim.size[0]}x{anim.size[1]} frame", budget.render_bytes(*anim.size))
    r = am._renderer(anim)
    deformed = None
    if anim.warp is not None:
        deformed = r.deform(anim.warp, t, allow_degenerate=anim.scene.render.allow_degenerate,
                            warn=lambda m: err.print(f"[yellow]warning:[/] {m}", highlight=False))
    frame = am.render_at(r, anim, t, deformed=deformed)
    if output.suffix.lower() == ".exr":
        write_exr(output, frame.rgb, frame.alpha, frame.depth)
    else:
        ev = anim.scene.output.exposure
        if ev == "auto":
            ev = am.median_exposure(frame)
        write_png(output, am.ldr_frame(anim, frame.rgb, frame.alpha, float(ev)))
    if stats:
        _print_stats(frame.stats)
    W, H = anim.size
    out.print(f"wrote {output} ({W}x{H}, t={t:g} s, {frame.stats.get('ms_total', 0):.0f} ms)", highlight=False)


def _print_stats(stats: dict) -> None:
    t = Table(title="frame statistics", show_header=False, box=None)
    for k, v in stats.items():
        t.add_row(k, f"{v:.2f}" if isinstance(v, float) else str(v))
    out.print(t)


def _warp_stack(specs: list[str], path: Optional[Path]):
    """The warp of --warp specs then --warp-file, composed in order; None when none is given."""
    if not specs and path is None:
        return None
    from srf import warps

    stack = [warps.parse_warp(spec) for spec in specs]
    if path is not None:
        stack.append(warps.load_warps(path))
    return stack[0] if len(stack) == 1 else warps.Compose(stack)


@app.command("eval")
@user_errors
def eval_cmd(
    stores: list[str] = typer.Argument(..., help="Built SRF store(s): of builtin scenes for the suites (deform takes several); any store for --hold-out and --mesh-gt."),
    suite: str = typer.Option("static", "--suite", help="static: new views and lights of the undeformed object; deform: warps against the deformed ground truth."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the records as JSON."),
    figures: Optional[Path] = typer.Option(None, "--figures", help="Write ground truth | render | error PNGs here (deform: also deform.md)."),
    markdown: Optional[Path] = typer.Option(None, "--markdown", help="deform: write the results table as markdown here."),
    size: Optional[str] = typer.Option(None, "--size", help="WxH (default: the acquisition size)."),
    cases: list[str] = typer.Option([], "--case", help="Run only these cases (static) or warps (deform) (repeatable)."),
    hold_out: Optional[str] = typer.Option(None, "--hold-out", help="Any store: leave these views (a:b[:step] or i,j,k) out of the blend and score their renders against their own images."),
    hold_out_lights: int = typer.Option(3, "--hold-out-lights", help="Acquisition lights per held-out view (its best-lit ones)."),
    leave_out_lights: Optional[str] = typer.Option(None, "--leave-out-lights", help="Any store: leave these acquisition lights (a:b[:step] or i,j,k) out of the blend and score views under them (the --hold-out views, or 8 spread over the rig)."),
    mesh_gt: Optional[Path] = typer.Option(None, "--mesh-gt", help="Any store: the impostor's error against this mesh (capture frame and units)."),
    light_prior: str = typer.Option(RENDER.light_prior, "--light-prior", help=f"--suite: cosine | none: {option_doc('light_prior')}."),
):
    """Measure renders against ground truth: the virtual stage's (--suite), or the store's own
    held-out views and lights and a given mesh (--hold-out, --leave-out-lights, --mesh-gt) for any store (PSNR, SSIM, FLIP)."""
    from srf.errors import InputError

    from srf.render import RenderOptions

    _output(json_out, suffixes=(".json",))
    _output(figures, folder=True)
    _output(markdown, suffixes=(".md",))
    options = RenderOptions(light_prior=light_prior)  # a bad value: one line, exit 2

    if hold_out is not None or mesh_gt is not None or leave_out_lights is not None:
        from srf.eval import holdout as eh
        from srf.files import write_text

        if len(stores) != 1:
            raise InputError(f"--hold-out, --leave-out-lights and --mesh-gt take one store, got {len(stores)}")
        report: dict = {"store": stores[0]}
        if mesh_gt is not None:
            report["mesh"] = eh.mesh_error(stores[0], mesh_gt)
            m = report["mesh"]
            out.print(f"hull error against {mesh_gt}: mean {m['mean']:.4f}, p95 {m['p95']:.4f}, max {m['max']:.4f} "
                      f"(of the mesh's diagonal, {m['diagonal']:.4g})", highlight=False)
        if hold_out is not None or leave_out_lights is not None:
            with _LazyProgress() as prog:
                report["hold_out"] = eh.run_holdout(stores[0], hold_out, hold_out_lights,
                                                    progress=lambda c, d, t: prog.update(c, d, t),
                                                    leave_out_lights=leave_out_lights)
            out.print(eh.format_holdout(report["hold_out"]), highlight=False)
        if json_out is not None:
            write_text(json_out, json.dumps(report, indent=1) + "\n")
        return
    if suite == "static":
        from srf.eval.static import format_table, run_static_suite, write_report

        if len(stores) != 1:
            raise InputError(f"the static suite takes one store, got {len(stores)}")
        with _LazyProgress() as prog:
            recs = run_static_suite(stores[0], size=_parse_size(size), cases=cases or None, options=options,
                                    figure_dir=figures, progress=lambda c, d, t: prog.update("eval", d, t))
        if json_out is not None:
            write_report(recs, json_out)
        out.print(format_table(recs), highlight=False)
    elif suite == "deform":
        from srf.eval import deform as ed

        with _LazyProgress() as prog:
            recs = ed.run_deform_suite(stores, size=_parse_size(size), warps=cases or None,
                                       figure_dir=figures, options=options,
                                       progress=lambda c, d, t: prog.update("eval deform", d, t))
        if markdown is None and figures is not None:
            markdown = figures / "deform.md"
        ed.write_report(recs, json_out, markdown)
        out.print(ed.format_table(recs), highlight=False)
    else:
        raise InputError(f"unknown suite {suite!r}: choose static or deform")


@app.command()
@user_errors
def animate(
    scene: Path = typer.Argument(..., help="Scene file (TOML, see docs/scene-files.md)."),
    output: Path = typer.Option(..., "-o", "--output", help="Output folder (frames/, the video, the contact sheet)."),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", help="Dask scheduler address (tcp://host:8786): render frames on that cluster."),
    workers: Optional[int] = typer.Option(None, "--workers", help="Start a local Dask cluster of N worker processes."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace frames of another scene in the output folder."),
    truth: bool = typer.Option(False, "--truth", help="Also render the light stage's truth of every frame (the deformed mesh, same camera, lights and environment) and score srf against it: OUT/truth/ gets truth.json (per-frame PSNR, FLIP), truth_plot.png and side_by_side.mp4 (truth | srf | FLIP error). Stores of stage scenes only."),
    truth_every: int = typer.Option(1, "--truth-every", help="With --truth: score every n-th frame (and the last)."),
    truth_spp: Optional[int] = typer.Option(None, "--truth-spp", help="With --truth: the stage's samples per pixel side (default: the store's acquisition spp)."),
    truth_env_lights: int = typer.Option(512, "--truth-env-lights", help="With --truth: directional lights the environment is sampled into for the truth."),
):
    """Render an animation: every frame of a scene file, then the video (resumes where it stopped)."""
    from srf.animate import animate as run
    from srf.cluster import check_cluster_args
    from srf.eval.animation import TruthSettings

    check_cluster_args(scheduler, workers)
    tset = TruthSettings(spp=truth_spp, env_lights=truth_env_lights, every=truth_every)
    tset.check()  # bad truth options, or a store without a truth, are errors before any frame
    if truth:
        from srf.eval.animation import check_truth

        check_truth(scene)
    _output(output, folder=True)
    with _LazyProgress() as prog:
        res = run(scene, output, scheduler=scheduler, workers=workers, overwrite=overwrite,
                  progress=lambda d, t: prog.update("frames", d, t))
    ms = sorted(res.frame_ms)
    # frames per second of the rendering itself (the median frame), as a viewer would see it
    med = (f", median {ms[len(ms) // 2]:.0f} ms per frame, {1e3 / max(ms[len(ms) // 2], 1e-9):.1f} frames/s"
           if ms else "")
    out.print(f"{res.frames} frames ({res.rendered} rendered, {res.skipped} already done{med}) "
              f"in {res.seconds:.1f} s, exposure {res.exposure_ev:+.2f} EV", highlight=False)
    for what, p in (("video", res.video), ("contact sheet", res.contact_sheet)):
        if p is not None:
            out.print(f"{what}: {p}", highlight=False)
    out.print(f"frames: {res.out_dir / 'frames'}", highlight=False)
    if res.lights_inside:
        err.print(f"[yellow]warning:[/] a point light is inside the object in {len(res.lights_inside)} frame(s) "
                  f"({_ranges(res.lights_inside)}): srf casts no shadows, so it lights the object from within "
                  "where the real object would be dark; keep light paths outside the object", highlight=False)
    if truth:
        from srf.eval.animation import animation_truth, format_summary

        with _LazyProgress() as prog:
            rep = animation_truth(scene, output, res.exposure_ev, tset,
                                  progress=lambda d, t: prog.update("truth", d, t))
        out.print(format_summary(rep), highlight=False)
        out.print(f"truth: {Path(output) / 'truth'} (truth.json, truth_plot.png, side_by_side.mp4, worst.png)",
                  highlight=False)


def _ranges(xs: list[int]) -> str:
    """Sorted integers as ranges: [3, 4, 5, 9] -> "frames 3-5, 9"."""
    parts, start = [], None
    for k, x in enumerate(xs):
        if start is None:
            start = x
        if k + 1 == len(xs) or xs[k + 1] != x + 1:
            parts.append(f"{start}" if start == x else f"{start}-{x}")
            start = None
    return "frames " + ", ".join(parts)


@app.command()
@user_errors
def bench(
    store: Optional[str] = typer.Option(None, "--store", help="Benchmark this built store instead of the cached one of --preset."),
    preset: str = typer.Option("doll", "--preset", help="Cached benchmark store: the doll scene at this preset, generated on first use (tiny: seconds; doll: about 50 min)."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the figures as JSON."),
    frames: int = typer.Option(8, "--frames", min=1, max=10_000, help="Frames of the orbit (after a warm-up pass)."),
    size: str = typer.Option("512x512", "--size", help="WxH of the frames."),
    cache_mb: float = typer.Option(RENDER.cache_mb, "--cache-mb", help="Chunk cache budget of the cold runs (MB)."),
    views: Optional[int] = typer.Option(None, "--views", help="Blend over this many acquisition views (spread over the rig; the scaling table)."),
    cold: bool = typer.Option(True, "--cold/--no-cold", help="Also measure cold frames and the orbit's cache traffic at --cache-mb."),
    shade_at: str = typer.Option(RENDER.shade_at, "--shade-at", help=f"surfel | pixel: {option_doc('shade_at')}."),
    pixel_sizes: Optional[str] = typer.Option(None, "--pixel-sizes", help="Also run the orbit at these square output sizes (e.g. 256,512,1024): the scaling table in output pixels."),
    viewer: bool = typer.Option(False, "--viewer", help="Measure `srf view` in headless Chromium instead: time to the first frame (Numba compile apart), latency from a changed field to the new image, frames per second while dragging (needs chromium and playwright)."),
):
    """Measure frame time per stage, compile time, memory and cache traffic (sorted vs naive)."""
    import json as _json

    import numpy as np

    from srf.bench import cache_dir, ensure_store, format_report, run_bench, run_pixel_scaling, store_name
    from srf.errors import InputError
    from srf.store import SrfStore

    if not cache_mb > 0:
        raise InputError("--cache-mb must be positive")
    _output(json_out)
    if viewer:
        from srf.viewer.bench import format_viewer_report, run_viewer_bench

        wh = _parse_size(size)
        if wh[0] != wh[1]:
            raise InputError("--viewer measures square frames: give --size NxN")
        with _LazyProgress() as prog:
            path = store if store is not None else str(ensure_store("doll", preset, progress=prog.update))
        SrfStore.open(path, require=("acquire", "codes", "impostor"))
        res = run_viewer_bench(path, size=wh[0], cold=cold)
        if json_out is not None:
            from srf.files import write_text

            write_text(json_out, _json.dumps(res, indent=2) + "\n")
        out.print(format_viewer_report(res), highlight=False)
        return
    with _LazyProgress() as prog:
        made = store is None and not (cache_dir() / store_name("doll", preset)).exists()
        path = store if store is not None else str(ensure_store("doll", preset, progress=prog.update))
        sub = None
        if views is not None:
            V = SrfStore.open(path).n_views
            if not 1 <= views <= V:
                raise InputError(f"--views must be between 1 and {V}")
            sub = tuple(int(v) for v in np.unique(np.linspace(0, V - 1, views).round().astype(int)))
        sizes = _parse_pixel_sizes(pixel_sizes)
        res = run_bench(path, frames=frames, size=_parse_size(size), cache_mb=cache_mb, views=sub,
                        cold=cold, progress=prog.update, shade_at=shade_at)
        if sizes:
            res["pixel_scaling"] = run_pixel_scaling(path, sizes, frames=frames, cache_mb=cache_mb, views=sub,
                                                     progress=prog.update, shade_at=shade_at)
        # the process's peak memory then includes the acquisition: say so, not a figure
        res["store_made_in_this_run"] = made
    if json_out is not None:
        from srf.files import write_text

        write_text(json_out, _json.dumps(res, indent=2) + "\n")
    out.print(format_report(res), highlight=False)


@app.command()
@user_errors
def view(
    store: str = typer.Argument(..., help="Built SRF store to look at."),
    scene: Optional[Path] = typer.Argument(None, help="Scene file to start from (docs/scene-files.md): its camera, lights, environment, warps, keys and settings."),
    host: str = typer.Option("127.0.0.1", "--host", help="Address to listen on (127.0.0.1: this machine only; anything else exposes the viewer and warns)."),
    port: int = typer.Option(8080, "--port", help="Port to listen on."),
    env: list[Path] = typer.Option([], "--env", help="An EXR environment map the page may choose besides the builtins (repeatable; the page reads no other file)."),
    resolution: int = typer.Option(512, "--resolution", help="Full frames: pixels on the longer side (the canvas's aspect ratio sets the other)."),
    preview: float = typer.Option(0.4, "--preview", help="Preview frames while dragging, as a fraction of the full frame's sides."),
):
    """Look at, light, deform and stage a store interactively in the browser."""
    import time as _time

    from srf.errors import InputError
    from srf.render import Renderer
    from srf.render.envmap import EnvironmentMap
    from srf.store import SrfStore
    from srf.viewer import Session, doc_from_scene_file, serve
    from srf.viewer.app import check_port

    if not 64 <= resolution <= 4096:
        raise InputError(f"bad --resolution {resolution}: pixels on the longer side, 64 to 4096")
    if not 0.05 <= preview <= 1.0:
        raise InputError(f"bad --preview {preview}: a fraction of the frame's sides, 0.05 to 1")
    t0 = _time.perf_counter()
    s = SrfStore.open(store, require=("acquire", "codes", "impostor"))
    doc, base = doc_from_scene_file(scene) if scene is not None else (None, None)
    if doc is not None and doc.get("store") and os.path.abspath(str(base / doc["store"])) != os.path.abspath(store) \
            and doc["store"] != store:
        err.print(f"[yellow]note:[/] viewing {store}, not the scene's store {doc['store']}", highlight=False)
    env_files: dict[str, str] = {}
    for p in env:
        EnvironmentMap.from_exr(p)  # a missing or malformed map is refused before the server starts
        name = p.name if p.name not in env_files and p.name not in ("studio", "sunset", "none") else str(p)
        env_files[name] = str(p.resolve())
    store_path = store if "://" in store else os.path.abspath(store)
    session = Session(store_path, doc, env_files, resolution=resolution, base_dir=base)
    check_port(host, port)
    if host not in ("127.0.0.1", "localhost", "::1"):
        err.print(f"[yellow]warning:[/] listening on {host}: anyone who reaches this address can use the viewer "
                  "and read the store", highlight=False)
    renderer = Renderer(s, session.anim.render_options())
    viewer = serve(session, renderer, host=host, port=port, preview_scale=preview)
    shown = "localhost" if host in ("127.0.0.1", "::1") else host
    out.print(f"srf view: http://{shown}:{port}  ({s.rig.n_views} views x {s.rig.n_lights} lights; "
              f"opened in {_time.perf_counter() - t0:.1f} s; Ctrl-C stops)", highlight=False)
    try:
        while True:
            _time.sleep(3600)
    finally:
        viewer.stop()


@app.command("rig")
@user_errors
def rig_cmd(
    output: Path = typer.Option(..., "-o", "--output", help="Rig JSON to write."),
    preset: str = typer.Option("demo", "--preset"),
):
    """Export a preset's rig as JSON (edit it to describe your own scanner)."""
    from srf.rig import get_preset

    _output(output, suffixes=(".json",))
    get_preset(preset).rig().to_json(output)
    out.print(f"wrote {output}", highlight=False)


@app.command()
def scenes():
    """List the builtin scenes and presets."""
    from srf.capture.scenes import SCENES
    from srf.rig import PRESETS

    out.print("scenes:  " + ", ".join(SCENES))
    for name, p in PRESETS.items():
        r = p.turntable
        V = len(r.camera_elevations_deg) * r.steps
        L = len(r.light_elevations_deg) * r.light_rotations
        out.print(f"preset {name}: {V} views x {L} lights x {r.width}x{r.height}", highlight=False)


if __name__ == "__main__":  # pragma: no cover
    app()
