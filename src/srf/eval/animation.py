"""``srf animate SCENE --truth``: an animation scored frame by frame against the light stage.

For a store of a stage scene (a builtin scene or a recorded user mesh), every scored frame is
rendered twice at its time t = frame / fps: by srf (the scene file's camera, lights, environment,
warps and render options) and by the stage that captured the store, on the scene's mesh deformed
by the same warps (:meth:`srf.capture.scenes.Scene.deformed`), from the same camera under the
same point and directional lights, the environment sampled into ``env_lights`` directional
lights (:meth:`srf.render.envmap.EnvironmentMap.to_directional`). The stage's images are linear,
so a frame lit by both is the sum of two stage renders.

Each frame is scored by the evaluation protocol (:func:`srf.metrics.compare`: exposure from the
truth's 99.5th percentile, sRGB, PSNR / SSIM / FLIP over the truth's mask). Written under
``OUT/truth/``:

- ``frames/truth_NNNN.exr``: the stage's HDR frame with its coverage as alpha, and its material
  ids beside it (``.material.npy``), kept so that a rerun with the same scene and truth settings
  scores without re-rendering them;
- ``truth.json``: per frame ``frame, t, psnr_db, ssim, flip, per_material``, timings, and the
  summary (median and worst PSNR and FLIP, the worst frame's FLIP over the median's);
- ``truth_plot.png``: PSNR and FLIP over time;
- ``side_by_side.mp4`` and ``worst.png``: truth | srf | FLIP error per frame, the image panels
  tone-mapped like the clip (its exposure and curve), the error panel FLIP's per-pixel map.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from srf.errors import InputError

#: directional lights an environment is sampled into for the truth (the renderer's default
#: ``env_samples`` is far fewer: the truth should not share its approximation)
ENV_LIGHTS = 512
#: the issue's steadiness target: the worst frame's FLIP within this factor of the median's
WORST_OVER_MEDIAN = 1.5
TRUTH_DIR = "truth"
#: FLIP error shown at full brightness in the side-by-side's error panel
FLIP_FULL_SCALE = 0.5


@dataclass(frozen=True)
class TruthSettings:
    """How the truth is made: ``spp`` samples per pixel side (None: the store's acquisition
    spp), ``env_lights`` directional lights for an environment, ``every``: score every n-th
    frame of the scene's range (the first and the last always)."""

    spp: int | None = None
    env_lights: int = ENV_LIGHTS
    every: int = 1
    seed: int = 0

    def check(self) -> None:
        for name, v, lo, hi in (("--truth-every", self.every, 1, 10_000),
                                ("--truth-env-lights", self.env_lights, 1, 1 << 16)):
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or not lo <= v <= hi:
                raise InputError(f"{name} must be an integer in {lo}..{hi}, got {v!r}")
        if self.spp is not None and (not isinstance(self.spp, (int, np.integer)) or not 1 <= self.spp <= 16):
            raise InputError(f"--truth-spp must be an integer in 1..16, got {self.spp!r}")


def scored_frames(frames: range, every: int) -> list[int]:
    """The frames of ``frames`` scored at step ``every`` (the last one always included)."""
    out = list(frames[::every])
    if len(frames) and out[-1] != frames[-1]:
        out.append(frames[-1])
    return out


def stage_light_sets(lights, env, env_lights: int, seed: int) -> list:
    """The stage's light sets for a frame's renderer ``lights`` (point and directional) and
    environment ``env`` (None or an EnvironmentMap, sampled into ``env_lights`` directional
    lights): one set per kind (point lights per attenuation), their renders to be summed."""
    from srf.capture.stage import DirectionalLights, PointLights
    from srf.render.lights import DirectionalLight, PointLight

    sets = []
    dirs = [x for x in lights if isinstance(x, DirectionalLight)]
    d = [x.direction for x in dirs]
    c = [x.rgb for x in dirs]
    if env is not None:
        ed, ec = env.to_directional(int(env_lights), seed=int(seed) + 1)
        d += list(ed)
        c += list(ec)
    if d:
        sets.append(DirectionalLights(np.asarray(d, np.float64), np.asarray(c, np.float64)))
    by_att: dict[tuple, list] = {}
    for x in lights:
        if isinstance(x, PointLight):
            by_att.setdefault(tuple(np.asarray(x.attenuation, float).tolist()), []).append(x)
        elif not isinstance(x, DirectionalLight):
            raise InputError(f"the truth renders point and directional lights, not {type(x).__name__}")
    for att, xs in by_att.items():
        sets.append(PointLights(np.stack([x.position for x in xs]), np.stack([x.rgb for x in xs]),
                                attenuation=att))
    return sets


def truth_frame(scene, anim, t: float, spp: int, store_settings: dict, env_lights: int, seed: int):
    """The stage's frame of ``anim`` at time ``t``: (rgb (H, W, 3) f4 linear, coverage (H, W)
    f4, material (H, W) i4, seconds)."""
    from srf.capture.stage import DirectionalLights, stage_for

    t0 = time.perf_counter()
    dscene = scene.deformed(anim.warp, t) if anim.warp is not None else scene
    stage = stage_for(dscene, store_settings, spp)
    cam = anim.camera(t)
    sets = stage_light_sets(anim.lights(t), anim.environment(t), env_lights, seed)
    if not sets:  # an unlit frame: black, but its coverage still counts
        sets = [DirectionalLights(np.array([[0.0, 0.0, 1.0]]), np.zeros((1, 3)))]
    rgb = mask = material = None
    for s in sets:
        img = stage.render(cam, s, combine=True)
        rgb = img.images if rgb is None else rgb + img.images
        mask, material = img.mask, img.material
    return rgb.astype(np.float32), mask.astype(np.float32), material, time.perf_counter() - t0


def _digest(anim, store, settings: TruthSettings, spp: int) -> str:
    from srf.animate import store_identity

    # the acquisition's identity too: acquired again (another model of the scene), its truth
    # differs; a rebuilt impostor or new codes do not change it
    doc = {"scene": anim.digest, "store": store_identity(store, ("acquire",)), "spp": spp,
           "env_lights": settings.env_lights, "seed": settings.seed}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:16]


def _truth_path(tdir: Path, frame: int) -> Path:
    from srf.animate import FRAME_DIGITS

    return tdir / "frames" / f"truth_{frame:0{FRAME_DIGITS}d}.exr"


def _prepare(tdir: Path, digest: str) -> None:
    """Keep truth frames made with the same scene and settings; drop others."""
    import shutil

    man = tdir / "manifest.json"
    if man.exists():
        try:
            old = json.loads(man.read_text()).get("digest")
        except (OSError, ValueError, AttributeError):
            old = None
        if old != digest:
            shutil.rmtree(tdir / "frames", ignore_errors=True)
    from srf.files import write_text

    (tdir / "frames").mkdir(parents=True, exist_ok=True)
    write_text(man, json.dumps({"digest": digest}) + "\n")


def flip_colors(fmap: np.ndarray, mask: np.ndarray, full_scale: float = FLIP_FULL_SCALE) -> np.ndarray:
    """(H, W, 3) colours of a FLIP map (H, W) in [0, 1]: the protocol's dark-to-bright map,
    ``full_scale`` at its brightest, black outside ``mask``."""
    from srf.eval.protocol import _CMAP

    x = np.clip(np.asarray(fmap, np.float64) / full_scale, 0.0, 1.0) * (len(_CMAP) - 1)
    i0 = np.minimum(np.floor(x).astype(int), len(_CMAP) - 2)
    w = (x - i0)[..., None]
    rgb = _CMAP[i0] * (1 - w) + _CMAP[i0 + 1] * w
    rgb[mask <= 0.5] = 0.0
    return rgb.astype(np.float32)


def side_by_side(anim, truth, tmask, frame, exposure_ev: float, fmap: np.ndarray, gap: int = 4) -> np.ndarray:
    """(H, 3W + 2 gap, 3) LDR panel: truth | srf (tone-mapped like the clip) | FLIP error."""
    from srf.animate import ldr_frame

    a = ldr_frame(anim, truth, tmask, exposure_ev)
    b = ldr_frame(anim, frame.rgb, frame.alpha, exposure_ev)
    c = flip_colors(fmap, np.maximum(tmask, frame.alpha))
    H, W = a.shape[:2]
    out = np.ones((H, 3 * W + 2 * gap, 3), np.float32)
    for k, p in enumerate((a, b, c)):
        out[:, k * (W + gap):k * (W + gap) + W] = p
    return out


def _over_black_summary(records: list[dict]) -> dict:
    """Median and worst PSNR and FLIP of the frames composited by their coverage."""
    if not all("over_black" in r for r in records):
        return {}
    psnr = np.array([r["over_black"]["psnr_db"] for r in records], np.float64)
    flip = np.array([r["over_black"]["flip"] for r in records], np.float64)
    return {"over_black": {"psnr_db_median": float(np.nanmedian(psnr)), "psnr_db_worst": float(np.nanmin(psnr)),
                           "flip_median": float(np.nanmedian(flip)), "flip_worst": float(np.nanmax(flip))}}


def summarize(records: list[dict]) -> dict:
    """Median and worst PSNR and FLIP over the scored frames, and the worst FLIP over the
    median (the steadiness figure, target <= :data:`WORST_OVER_MEDIAN`)."""
    psnr = np.array([r["psnr_db"] for r in records], np.float64)
    flip = np.array([r["flip"] for r in records], np.float64)
    wp, wf = int(np.nanargmin(psnr)), int(np.nanargmax(flip))
    med_f = float(np.nanmedian(flip))
    ratio = float(flip[wf] / med_f) if med_f > 0 else float("nan")
    return {"frames": len(records),
            "psnr_db_median": float(np.nanmedian(psnr)), "psnr_db_worst": float(psnr[wp]),
            "psnr_db_worst_frame": records[wp]["frame"],
            "flip_median": med_f, "flip_worst": float(flip[wf]), "flip_worst_frame": records[wf]["frame"],
            "flip_worst_over_median": ratio, "target_worst_over_median": WORST_OVER_MEDIAN,
            **_over_black_summary(records),
            "meets_target": bool(ratio <= WORST_OVER_MEDIAN)}


def write_plot(path: Path, records: list[dict], summary: dict, title: str) -> None:
    """PSNR (left axis) and FLIP (right axis) over time, the worst FLIP frame marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from srf.files import atomic

    t = [r["t"] for r in records]
    fig, ax = plt.subplots(figsize=(8, 3.6), dpi=120)
    ax.plot(t, [r["psnr_db"] for r in records], color="#1f5fa8", lw=1.6, label="PSNR (dB)")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("PSNR (dB)", color="#1f5fa8")
    ax.grid(alpha=0.3)
    ax2 = ax.twinx()
    flip = [r["flip"] for r in records]
    ax2.plot(t, flip, color="#c4501b", lw=1.6, label="FLIP")
    ax2.axhline(summary["flip_median"] * WORST_OVER_MEDIAN, color="#c4501b", ls=":", lw=1,
                label=f"{WORST_OVER_MEDIAN:g}x median FLIP")
    wf = [r["frame"] for r in records].index(summary["flip_worst_frame"])
    ax2.plot([t[wf]], [flip[wf]], "o", color="#c4501b", ms=5)
    ax2.set_ylabel("FLIP (lower is better)", color="#c4501b")
    top = max(max(flip), summary["flip_median"] * WORST_OVER_MEDIAN)  # the target line shows too
    ax2.set_ylim(0, top * 1.15 if top > 0 else 1)
    lines = ax.get_lines() + ax2.get_lines()[:2]
    ax.legend(lines, [x.get_label() for x in lines], loc="lower left", fontsize=8, framealpha=0.8)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    with atomic(path, mkdir=True) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def check_truth(scene_path) -> str:
    """The stage scene's name of the animation's store; StoreError (one line) when the store
    is an import of a real capture, which has no truth. Called before any frame is rendered."""
    from srf.animate import _renderer, load_scene
    from srf.eval.protocol import scene_of

    return scene_of(_renderer(load_scene(scene_path)).store)[0]


def animation_truth(scene_path, out_dir, exposure_ev: float, settings: TruthSettings = TruthSettings(),
                    progress: Callable[[int, int], None] | None = None) -> dict:
    """Score the animation of ``scene_path`` against the stage's truth (module docstring);
    ``exposure_ev``: the clip's exposure (for the side-by-side). Returns the report (also
    written to ``out_dir/truth/truth.json``)."""
    from srf.animate import _renderer, load_scene, render_frame, write_video
    from srf.settings import AcquireSettings
    from srf.eval.protocol import per_class_psnr, scene_of
    from srf.files import atomic, read_exr, write_exr, write_png, write_text
    from srf.metrics import exposure_of, flip_map, psnr_masked, ssim_bbox
    from srf.viz import to_ldr

    settings.check()
    anim = load_scene(scene_path)
    store = _renderer(anim).store
    scene_name, scene = scene_of(store)  # a real capture has no truth: StoreError, one line
    spp = int(settings.spp if settings.spp is not None else AcquireSettings.from_attrs(store.settings).spp)
    tdir = Path(out_dir) / TRUTH_DIR
    _prepare(tdir, _digest(anim, store, settings, spp))
    todo = scored_frames(anim.frames, settings.every)
    records, panels = [], []
    if progress:
        progress(0, len(todo))
    for n, i in enumerate(todo):
        t = anim.time_of(i)
        tp = _truth_path(tdir, i)
        gt_s = 0.0
        mp = tp.with_suffix(".material.npy")
        if tp.exists() and mp.exists():
            ch = read_exr(tp)["RGBA"]
            truth, tmask, material = ch[..., :3], ch[..., 3], np.load(mp)
        else:
            truth, tmask, material, gt_s = truth_frame(scene, anim, t, spp, store.settings,
                                                       settings.env_lights, settings.seed)
            with atomic(mp) as tmp, open(tmp, "wb") as fh:
                np.save(fh, material.astype(np.int16))
            write_exr(tp, truth, tmask)  # last: its presence says the frame is complete
        frame, _ = render_frame(anim, i)
        k = exposure_of(truth, tmask)
        g = to_ldr(truth, k)
        s = to_ldr(np.nan_to_num(frame.rgb, nan=0.0, posinf=0.0, neginf=0.0), k)
        m = tmask > 0.5
        fmap = flip_map(g, s)
        rec = {"frame": int(i), "t": float(t), "psnr_db": float(psnr_masked(g, s, m)),
               "ssim": float(ssim_bbox(g, s, tmask)), "flip": float(np.mean(fmap[m])) if m.any() else float("nan"),
               "exposure_k": float(k), "mask_pixels": int(np.count_nonzero(m)),
               "gt_s": float(gt_s), "render_ms": float(frame.stats.get("ms_total", 0.0))}
        rec["per_material"] = per_class_psnr(truth, frame.rgb, tmask, material, k, scene)
        # as the clip shows it: composited by its coverage (pinholes and silhouettes count)
        sb = to_ldr(np.nan_to_num(frame.over_black, nan=0.0, posinf=0.0, neginf=0.0), k)
        fb = flip_map(g, sb)
        rec["over_black"] = {"psnr_db": float(psnr_masked(g, sb, m)),
                             "flip": float(np.mean(fb[m])) if m.any() else float("nan")}
        records.append(rec)
        pp = tdir / "panels" / f"{tp.stem}.png"
        write_png(pp, side_by_side(anim, truth, tmask, frame, exposure_ev, fmap))
        panels.append(pp)
        if progress:
            progress(n + 1, len(todo))
    summary = summarize(records)
    write_plot(tdir / "truth_plot.png", records, summary,
               f"{anim.scene.output.name}: srf against the light stage ({scene_name}, {len(records)} frames)")
    worst = records[[r["frame"] for r in records].index(summary["flip_worst_frame"])]
    import shutil

    shutil.copyfile(panels[records.index(worst)], tdir / "worst.png")
    video = write_video(tdir / "side_by_side.mp4", panels,
                         anim.scene.output.fps / max(1, settings.every))
    report = {"scene_file": str(anim.path), "store": anim.store_path, "scene": scene_name,
              "settings": {"spp": spp, "env_lights": settings.env_lights, "every": settings.every,
                           "seed": settings.seed},
              "protocol": "srf.metrics.compare: exposure from the truth's 99.5th percentile, sRGB, over the truth's mask",
              "summary": summary, "frames": records,
              "plot": str(tdir / "truth_plot.png"), "video": str(video), "worst": str(tdir / "worst.png")}
    write_text(tdir / "truth.json", json.dumps(report, indent=2) + "\n")
    return report


def format_summary(report: dict) -> str:
    s = report["summary"]
    return (f"truth: {s['frames']} frames scored against the light stage; PSNR median {s['psnr_db_median']:.2f} dB "
            f"(worst {s['psnr_db_worst']:.2f}, frame {s['psnr_db_worst_frame']}); FLIP median {s['flip_median']:.4f}, "
            f"worst {s['flip_worst']:.4f} at frame {s['flip_worst_frame']} = {s['flip_worst_over_median']:.2f}x the "
            f"median (target <= {s['target_worst_over_median']:g}x: {'met' if s['meets_target'] else 'not met'})"
            + (f"; composited by coverage: PSNR median {b['psnr_db_median']:.2f} dB, FLIP median "
               f"{b['flip_median']:.4f}, worst {b['flip_worst']:.4f}" if (b := s.get("over_black")) else ""))


__all__ = ["TruthSettings", "animation_truth", "check_truth", "format_summary", "scored_frames", "stage_light_sets",
           "truth_frame", "summarize", "flip_colors", "ENV_LIGHTS", "WORST_OVER_MEDIAN"]
