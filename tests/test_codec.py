"""Tests of srf.codec: tile-based adaptive-rank SVD compression of reflectance images."""

from __future__ import annotations

import numpy as np
import pytest

from srf import codec
from srf._kernels import codec as kern
from srf.errors import InputError
from srf.rig import Rig, TurntableSpec

# --------------------------------------------------------------------------------------------
# synthetic light-stage data: a textured glossy sphere over a textured plate
# --------------------------------------------------------------------------------------------

_SPHERE_C = np.array([0.0, 0.0, 0.05])
_SPHERE_R = 0.55
_PLATE_Z = -0.5
_PLATE_HALF = 0.8


def _rig(size: int = 64) -> Rig:
    """The demo preset's lights (30) and camera arc at a small image size."""
    return Rig.turntable(
        TurntableSpec(
            name="test", camera_elevations_deg=(-10.0, 10.0, 30.0, 50.0, 70.0), steps=6,
            width=size, height=size, light_elevations_deg=(-15.0, 20.0, 55.0), light_rotations=10,
        )
    )


def _sphere_hit(o, d):
    """Ray-sphere distance (inf where missed); o, d (N, 3)."""
    oc = o - _SPHERE_C
    b = np.einsum("ni,ni->n", oc, d)
    c = np.einsum("ni,ni->n", oc, oc) - _SPHERE_R**2
    disc = b * b - c
    t = -b - np.sqrt(np.maximum(disc, 0.0))
    return np.where((disc > 0) & (t > 1e-6), t, np.inf)


def _plate_hit(o, d):
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (_PLATE_Z - o[:, 2]) / d[:, 2]
    p = o + t[:, None] * d
    ok = (t > 1e-6) & (np.abs(p[:, 0]) < _PLATE_HALF) & (np.abs(p[:, 1]) < _PLATE_HALF)
    return np.where(ok, t, np.inf)


def synthetic_view(rig: Rig, v: int, spp: int = 2, seed: int = 0):
    """Reflectance images (L, H, W, 3) f32 and coverage mask (H, W) f32 of view v.

    Lambert (textured) plus a normalized Blinn-Phong lobe, n.l clamped (self-shadowing), the
    sphere's cast shadow on the plate, spp x spp supersampled (anti-aliased edges). Radiance is
    for unit light intensity, as the store's reflectance images are.
    """
    rng = np.random.default_rng(seed)
    cam = rig.camera(v)
    H, W = cam.height, cam.width
    o, d = cam.pixel_rays(spp)
    o, d = o.reshape(-1, 3), d.reshape(-1, 3)
    ts, tp = _sphere_hit(o, d), _plate_hit(o, d)
    on_s = np.isfinite(ts) & (ts <= tp)
    on_p = np.isfinite(tp) & ~on_s
    t = np.where(on_s, ts, np.where(on_p, tp, 0.0))
    p = o + t[:, None] * d
    n = np.where(on_s[:, None], (p - _SPHERE_C) / _SPHERE_R, 0.0)
    n[on_p] = [0.0, 0.0, 1.0]
    flip = np.einsum("ni,ni->n", n, d) > 0
    n[flip] *= -1.0  # the plate is two-sided
    # textures: colored stripes on the sphere, a noisy checkerboard on the plate
    phase = rng.uniform(0, 2 * np.pi, 3)
    lon = np.arctan2(p[:, 1] - _SPHERE_C[1], p[:, 0] - _SPHERE_C[0])
    alb_s = 0.45 + 0.3 * np.sin(5 * lon[:, None] + phase[None, :])
    chk = ((np.floor(p[:, 0] * 6) + np.floor(p[:, 1] * 6)) % 2)[:, None]
    noise = rng.uniform(0.85, 1.15, (len(p), 1))
    alb_p = noise * np.where(chk > 0, [0.7, 0.55, 0.3], [0.15, 0.25, 0.5])
    albedo = np.where(on_s[:, None], alb_s, alb_p)
    ks = np.where(on_s, 0.6, 0.15)[:, None]
    shin = np.where(on_s, 60.0, 12.0)
    hit = on_s | on_p
    vdir = -d
    L = rig.n_lights
    out = np.zeros((L, len(p), 3))
    for j in range(L):
        l = rig.light_dir[v, j]
        ndl = np.clip(n @ l, 0.0, None)
        h = vdir + l
        h /= np.linalg.norm(h, axis=1, keepdims=True)
        ndh = np.clip(np.einsum("ni,ni->n", n, h), 0.0, None)
        spec = (shin + 8) / (8 * np.pi) * ndh**shin
        # shadow of the sphere on the plate
        lit = ~(on_p & np.isfinite(_sphere_hit(p + 1e-4 * n, np.broadcast_to(l, p.shape))))
        f = albedo / np.pi + ks * spec[:, None]
        out[j] = np.where((hit & lit)[:, None], f * ndl[:, None] * rig.light_rgb[v, j], 0.0)
    S = spp * spp
    images = out.reshape(L, H, W, S, 3).mean(axis=3).astype(np.float32)
    mask = hit.reshape(H, W, S).mean(axis=2).astype(np.float32)
    return images, mask


# --------------------------------------------------------------------------------------------
# fixtures
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def views():
    """Three synthetic 64 x 64 views under the demo preset's 30 lights, spread over the rig."""
    rig = _rig(64)
    return [synthetic_view(rig, v, seed=v) for v in (0, 13, 27)]


@pytest.fixture(scope="module")
def coded(views):
    """(images, mask, code) of the first synthetic view, encoded with the defaults."""
    images, mask = views[0]
    return images, mask, codec.encode_view(images, mask)


def _code_arrays(code):
    return code.kernel_args()


# --------------------------------------------------------------------------------------------
# acceptance figures on synthetic data
# --------------------------------------------------------------------------------------------


def test_psnr_and_ratio_on_synthetic_views(views):
    for images, mask in views:
        code = codec.encode_view(images, mask, target_psnr_db=40.5)
        decoded = codec.decode_view(code)
        measured = codec.psnr_db(images, decoded, mask)
        assert measured >= 40.0
        # the encoder reports the PSNR of what a decoder gets
        assert measured == pytest.approx(code.psnr_db, abs=0.01)
        assert code.raw_bytes == int((mask > 0).sum()) * images.shape[0] * 3 * 2
        assert code.ratio >= 10.0, code.ratio


def test_target_controls_the_tradeoff(views):
    images, mask = views[1]
    lo = codec.encode_view(images, mask, target_psnr_db=38.0)
    hi = codec.encode_view(images, mask, target_psnr_db=46.0)
    assert 38.0 <= lo.psnr_db < hi.psnr_db
    assert hi.psnr_db >= 46.0
    assert hi.code_bytes > lo.code_bytes


def test_code_uses_both_coefficient_widths(coded):
    _, _, code = coded
    used = code.rank > 0
    assert np.any(code.wide[used] > 0)  # 8-bit rows
    assert np.any(code.wide[used] < code.rank[used])  # 4-bit rows
    assert np.any(code.rank[used] > 1)


# --------------------------------------------------------------------------------------------
# decoder laws
# --------------------------------------------------------------------------------------------


def test_relight_is_linear_in_the_light_weights(coded):
    images, mask, code = coded
    L = images.shape[0]
    rng = np.random.default_rng(1)
    decoded = codec.decode_view(code).astype(np.float64)
    w = rng.uniform(0.0, 1.0, L)
    expect = np.einsum("l,lhwc->hwc", w, decoded)
    got = codec.relight_view(code, w)
    assert got.shape == (64, 64, 3) and got.dtype == np.float32
    np.testing.assert_allclose(got, expect, rtol=1e-4, atol=1e-5 * np.abs(expect).max())
    # RGB weights: channel c takes column c
    w3 = rng.uniform(0.0, 1.0, (L, 3))
    expect3 = np.einsum("lc,lhwc->hwc", w3, decoded)
    np.testing.assert_allclose(codec.relight_view(code, w3), expect3, rtol=1e-4,
                               atol=1e-5 * np.abs(expect3).max())
    # additivity and homogeneity in code space
    a, b = rng.uniform(0, 1, L), rng.uniform(0, 1, L)
    lhs = codec.relight_view(code, 2.0 * a - 3.0 * b)
    rhs = 2.0 * codec.relight_view(code, a) - 3.0 * codec.relight_view(code, b)
    np.testing.assert_allclose(lhs, rhs, rtol=1e-4, atol=1e-5 * np.abs(rhs).max())
    # a one-hot weight decodes one reflectance image
    e = np.zeros(L)
    e[5] = 1.0
    np.testing.assert_allclose(codec.relight_view(code, e), decoded[5], rtol=1e-4, atol=1e-6)


def test_decode_pixels_matches_decode_view(coded):
    images, mask, code = coded
    L = images.shape[0]
    rng = np.random.default_rng(2)
    N = 500
    rows, cols = rng.integers(0, 64, N), rng.integers(0, 64, N)
    w = rng.uniform(-0.5, 1.0, (N, L))
    decoded = codec.decode_view(code).astype(np.float64)
    expect = np.einsum("nl,lnc->nc", w, decoded[:, rows, cols, :])
    got = codec.decode_pixels(code, rows, cols, w)
    assert got.shape == (N, 3) and got.dtype == np.float32
    np.testing.assert_allclose(got, expect, rtol=1e-4, atol=1e-5 * np.abs(expect).max())
    w3 = rng.uniform(0.0, 1.0, (N, L, 3))
    expect3 = np.einsum("nlc,lnc->nc", w3, decoded[:, rows, cols, :])
    np.testing.assert_allclose(codec.decode_pixels(code, rows, cols, w3), expect3, rtol=1e-4,
                               atol=1e-5 * np.abs(expect3).max())


def test_decode_tile_matches_decode_view(coded):
    images, mask, code = coded
    T = code.tile
    rng = np.random.default_rng(3)
    w = rng.uniform(0, 1, images.shape[0])
    full = codec.relight_view(code, w)
    ranks = code.rank.max(axis=-1)
    for ti, tj in zip(*np.nonzero(ranks)):
        tile = codec.decode_tile(code.coef[ti * T:(ti + 1) * T, tj * T:(tj + 1) * T], code.basis[ti, tj], w,
                                 code.scale[ti, tj], code.color[ti, tj], code.rank[ti, tj], code.wide[ti, tj])
        np.testing.assert_allclose(tile, full[ti * T:(ti + 1) * T, tj * T:(tj + 1) * T], rtol=1e-4, atol=1e-6)


def test_background_decodes_to_zero(coded):
    images, mask, code = coded
    bg = ~(mask > 0)
    assert bg.sum() > 1000
    assert np.all(code.coef[bg] == 0)
    decoded = codec.decode_view(code)
    assert np.all(decoded[:, bg, :] == 0.0)
    assert np.all(codec.relight_view(code, np.ones(images.shape[0]))[bg] == 0.0)
    # decode_view's mask zeroes the pixels it is told to
    cut = mask.copy()
    cut[:, :32] = 0.0
    assert np.all(codec.decode_view(code, cut)[:, :, :32] == 0.0)


def test_rank_r_input_is_reproduced_with_r_rows():
    """Images of rank 3 over lights in every tile: at most 3 rows, error at quantization level."""
    rng = np.random.default_rng(4)
    L, H, W, r = 30, 48, 40, 3
    basis = np.abs(rng.normal(size=(r, L)))
    a = rng.uniform(0.0, 1.0, (H, W, 3, r))  # per-pixel, per-channel coefficients
    images = np.einsum("hwck,kl->lhwc", a, basis).astype(np.float32)
    mask = np.ones((H, W), np.float32)
    mask[:5, :7] = 0.0  # some background, and tiles that are partly object
    images[:, mask == 0] = 0.0
    code = codec.encode_view(images, mask, tile=8, target_psnr_db=48.0)
    assert code.rank.max() <= r
    assert np.all(code.rank.max(axis=-1)[1:, 1:] == r)  # full object tiles need all 3 rows
    assert code.psnr_db >= 48.0
    # with a budget below what 2 rows can reach, the 3rd row is what closes the gap
    two = codec.encode_view(images, mask, tile=8, k_max=2, target_psnr_db=48.0)
    assert two.rank.max() == 2 and two.psnr_db < 35.0


def _allocation_inputs(seed: int, n: int = 9, K: int = 12):
    """Random inputs of the rate allocation, with ties on purpose (integer gains)."""
    rng = np.random.default_rng(seed)
    g8 = rng.integers(0, 5, size=(n, 3, K)).astype(np.float64)
    g4 = g8 - rng.integers(0, 2, size=(n, 3, K))
    zero = np.zeros((n, 3, 1))
    c8 = np.concatenate([zero, np.cumsum(g8, axis=2)], axis=2)
    c4 = np.concatenate([zero, np.cumsum(g4, axis=2)], axis=2)
    total = c8[:, :, -1] + rng.integers(0, 3, size=(n, 3))
    npx = rng.integers(1, 64, n).astype(np.float64)
    row_cost = rng.integers(1, 30, n).astype(np.float64)
    tile_cost = np.full(n, 10.0)
    fl = rng.uniform(0.0, 4.0, (n, 3))
    return total, c8, c4, npx, row_cost, tile_cost, fl


@pytest.mark.parametrize("has_floor", [False, True])
def test_allocation_kernel_matches_its_twin(has_floor):
    """One price of the encoder's search: the kernel and its NumPy twin agree bit for bit, and
    each color component's w is the first minimizer of f over w <= r (the running minimum's)."""
    for seed in range(6):
        total, c8, c4, npx, row_cost, tile_cost, fl = _allocation_inputs(seed)
        for lam in (0.0, 0.003, 0.05, 0.4, 3.0):
            got = kern.allocate_at(lam, total, c8, c4, npx, row_cost, tile_cost, 2.0, fl, has_floor)
            ref = kern.allocate_at_ref(lam, total, c8, c4, npx, row_cost, tile_cost, 2.0, fl, has_floor)
            for g, e in zip(got, ref):
                np.testing.assert_array_equal(g, e)
            R, r, w, _ = got
            assert np.all(r <= R[:, None]) and np.all(w <= r)
            f = c4 - c8 + lam * 0.5 * npx[:, None, None] * np.arange(c8.shape[2])
            for i, c in np.ndindex(r.shape):
                assert w[i, c] == int(np.argmin(f[i, c, : r[i, c] + 1]))


def test_allocation_search_is_the_same_with_either_solver():
    """The whole Lagrangian search gives the same allocation with the kernel or the twin."""
    total, c8, c4, npx, row_cost, tile_cost, fl = _allocation_inputs(11, n=20, K=16)
    g8, g4 = np.diff(c8, axis=2), np.diff(c4, axis=2)
    for floor in (None, fl):
        err0 = float(np.maximum(kern.allocate_at(0.0, total, c8, c4, npx, row_cost, tile_cost, 2.0,
                                                 np.zeros_like(fl) if floor is None else fl, floor is not None)[3],
                                0.0).sum())
        for frac in (0.02, 0.2, 0.6):
            budget = frac * float(total.sum())
            a = codec._allocate(total, g8, g4, npx, row_cost, tile_cost, budget, floor)
            b = codec._allocate(total, g8, g4, npx, row_cost, tile_cost, budget, floor, kernel=kern.allocate_at_ref)
            for x, y in zip(a, b):
                np.testing.assert_array_equal(x, y)
            assert a[3] <= budget or a[3] == err0  # the budget, or every useful row when out of reach
        assert err0 < 0.2 * float(total.sum())  # the larger budgets are within reach


def _noisy_view(seed=5):
    """A clean rank-3 view with heavy white noise on a quarter of it: (clean, noisy, mask, noise map)."""
    rng = np.random.default_rng(seed)
    L, H, W, r = 24, 64, 64, 3
    basis = np.abs(rng.normal(size=(r, L)))
    a = rng.uniform(0.2, 1.0, (H, W, 3, r))
    clean = np.einsum("hwck,kl->lhwc", a, basis).astype(np.float32) / 4.0
    sigma = np.zeros((H, W), np.float32)
    sigma[:32, :32] = 0.25  # the noisy quarter (glints behind glass, say)
    noisy = clean + sigma[None, :, :, None] * rng.normal(size=clean.shape).astype(np.float32)
    noise_map = (sigma ** 2 * L * 3).astype(np.float32)  # variance summed over lights and channels
    return clean, noisy, np.ones((H, W), np.float32), noise_map


def test_noise_floor_spends_no_bytes_on_noise_and_keeps_clean_tiles():
    """A per-pixel noise floor: the noisy tiles are coded down to their noise (not fitted), the
    clean tiles keep the target; a global target lowered to the noise level (the old floor)
    ruins the clean tiles, and no floor fits the noise at many times the bytes."""
    clean, noisy, mask, noise_map = _noisy_view()
    quiet = np.zeros_like(mask)
    quiet[32:, :] = 1.0
    quiet[:32, 32:] = 1.0
    target = 40.0
    floor = codec.encode_view(noisy, mask, tile=16, target_psnr_db=target, noise=noise_map)
    none = codec.encode_view(noisy, mask, tile=16, target_psnr_db=target)
    noise_db = 10 * np.log10(codec._peak(noisy[:, mask > 0]) ** 2 / float(noise_map.mean() / 72.0))
    lowered = codec.encode_view(noisy, mask, tile=16, target_psnr_db=float(noise_db))
    dec = {k: codec.decode_view(c) for k, c in (("floor", floor), ("none", none), ("lowered", lowered))}
    q = {k: codec.psnr_db(noisy * quiet[None, :, :, None], d * quiet[None, :, :, None], quiet) for k, d in dec.items()}
    # clean tiles near the target: the view's budget is theirs alone (3/4 of the pixels: -1.25 dB)
    assert q["floor"] >= target - 2.0, q
    assert q["lowered"] < target - 6.0, q  # a global floor spends the noise's budget on them
    assert floor.code_bytes < 0.5 * none.code_bytes, (floor.code_bytes, none.code_bytes)
    # against the noise-free signal the floor's code is no worse than the noisy data itself
    noisy_q = (slice(None), slice(0, 32), slice(0, 32))
    err_code = np.mean((dec["floor"][noisy_q] - clean[noisy_q]) ** 2)
    err_data = np.mean((noisy[noisy_q] - clean[noisy_q]) ** 2)
    assert err_code < err_data, (err_code, err_data)
    # the reported PSNR is the plain one (noise included) and matches the decode
    assert codec.psnr_db(noisy, dec["floor"], mask) == pytest.approx(floor.psnr_db, abs=0.01)
    with pytest.raises(InputError, match="noise"):
        codec.encode_view(noisy, mask, tile=16, noise=noise_map[:10])


def test_image_size_not_a_multiple_of_the_tile(views):
    images, mask = views[2]
    images, mask = images[:, 3:61, 5:55], mask[3:61, 5:55]  # 58 x 50
    code = codec.encode_view(images, mask, tile=8)
    assert code.coef.shape[:2] == (58, 50) and code.basis.shape[:2] == (8, 7)
    decoded = codec.decode_view(code)
    assert decoded.shape == images.shape
    assert codec.psnr_db(images, decoded, mask) >= 40.0
    rng = np.random.default_rng(5)
    w = rng.uniform(0, 1, images.shape[0])
    np.testing.assert_allclose(codec.relight_view(code, w), np.einsum("l,lhwc->hwc", w, decoded),
                               rtol=1e-4, atol=1e-5)


def test_empty_mask_and_black_object():
    images = np.zeros((4, 16, 16, 3), np.float32)
    code = codec.encode_view(images, np.zeros((16, 16), np.float32))
    assert code.rank.max() == 0 and code.raw_bytes == 0 and np.isinf(code.psnr_db)
    assert np.all(codec.decode_view(code) == 0)
    code = codec.encode_view(images, np.ones((16, 16), np.float32))
    assert code.rank.max() == 0 and np.isinf(code.psnr_db)


def test_encoding_is_deterministic(views):
    images, mask = views[1]
    a, b = codec.encode_view(images, mask), codec.encode_view(images, mask)
    for name in ("coef", "basis", "scale", "color", "rank", "wide"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert a.code_bytes == b.code_bytes and a.psnr_db == b.psnr_db


# --------------------------------------------------------------------------------------------
# kernels against their NumPy twins
# --------------------------------------------------------------------------------------------


def test_relight_kernel_matches_reference(coded):
    images, _, code = coded
    rng = np.random.default_rng(6)
    for C in (1, 3):
        w = rng.normal(size=(images.shape[0], C)).astype(np.float32)
        got = kern.relight(*_code_arrays(code), w)
        ref = kern.relight_ref(*_code_arrays(code), w)
        np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-6 * np.abs(ref).max())


def test_decode_pixels_kernel_matches_reference(coded):
    images, _, code = coded
    rng = np.random.default_rng(7)
    N = 300
    rows, cols = rng.integers(0, 64, N).astype(np.int64), rng.integers(0, 64, N).astype(np.int64)
    for C in (1, 3):
        w = rng.normal(size=(N, images.shape[0], C)).astype(np.float32)
        got = kern.decode_pixels(*_code_arrays(code), rows, cols, w)
        ref = kern.decode_pixels_ref(*_code_arrays(code), rows, cols, w)
        np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-6 * np.abs(ref).max())


def test_quantize_kernel_matches_reference():
    rng = np.random.default_rng(8)
    C = (rng.standard_t(3, size=(20, 50, 6)) * rng.uniform(0.01, 10, (20, 1, 6))).astype(np.float32)
    C[3, :, 2] = 0.0  # an all-zero column gets scale 0
    for qmax in (127.0, 7.0):
        q, s, e = kern.quantize(C, qmax)
        qr, sr, er = kern.quantize_ref(C, qmax)
        np.testing.assert_array_equal(q, qr)
        np.testing.assert_allclose(s, sr, rtol=1e-12)
        np.testing.assert_allclose(e, er, rtol=1e-9, atol=1e-12)
        assert np.abs(q).max() == qmax and s[3, 2] == 0 and np.all(q[3, :, 2] == 0)
        # error is what it claims and within half a step per value
        np.testing.assert_allclose(e, ((C - q * s[:, None, :]) ** 2).sum(axis=1), rtol=1e-6)
        assert np.all(np.abs(C - q * s[:, None, :]) <= 0.5 * s[:, None, :] * (1 + 1e-6) + 1e-30)


def test_pack_unpack_round_trip():
    rng = np.random.default_rng(9)
    n, K = 400, 12
    rank = rng.integers(0, K + 1, (n, 3))
    wide = rng.integers(0, K + 1, (n, 3)) % (rank + 1)
    k = np.arange(K)
    q = np.where(k < wide[..., None], rng.integers(-127, 128, (n, 3, K)), rng.integers(-7, 8, (n, 3, K)))
    q = np.where(k < rank[..., None], q, 0)
    slots = kern.pack_slots(q, rank, wide, K)
    assert slots.dtype == np.int8
    need = wide + (rank - wide + 1) // 2
    assert np.all(slots[k >= need[..., None]] == 0)  # nothing stored beyond the used slots
    np.testing.assert_array_equal(kern.unpack_slots(slots, rank, wide), q)


# --------------------------------------------------------------------------------------------
# PSNR definition and input validation
# --------------------------------------------------------------------------------------------


def test_psnr_definition():
    rng = np.random.default_rng(10)
    raw = rng.uniform(0, 1, (5, 8, 8, 3)).astype(np.float32)
    mask = np.zeros((8, 8), np.float32)
    mask[2:6, 1:7] = 0.5
    dec = raw + 0.01
    dec[:, mask == 0] += 5.0  # background errors do not count
    peak = np.percentile(raw[:, mask > 0, :], 99.5)
    assert codec.psnr_db(raw, dec, mask) == pytest.approx(10 * np.log10(peak**2 / 1e-4), abs=1e-3)
    assert np.isinf(codec.psnr_db(raw, raw, mask))


def test_invalid_inputs_raise(coded):
    images, mask, code = coded
    with pytest.raises(InputError):
        codec.encode_view(images[0], mask)
    with pytest.raises(InputError):
        codec.encode_view(images, mask[:10])
    with pytest.raises(InputError):
        codec.encode_view(images, mask * 2.0)
    bad = images.copy()
    bad[0, 0, 0, 0] = np.nan
    with pytest.raises(InputError):
        codec.encode_view(bad, mask)
    with pytest.raises(InputError):
        codec.encode_view(images, mask, tile=0)
    with pytest.raises(InputError):
        codec.relight_view(code, np.ones(images.shape[0] + 1))
    with pytest.raises(InputError):
        codec.decode_pixels(code, [0, 64], [0, 0], np.ones((2, images.shape[0])))
    with pytest.raises(InputError):
        codec.decode_pixels(code, [0], [0], np.ones((2, images.shape[0])))
    broken = codec.ViewCode(**{**code.__dict__, "rank": code.rank.astype(np.int32)})
    with pytest.raises(InputError):
        codec.decode_view(broken)


def test_arrays_round_trip(coded):
    images, mask, code = coded
    arrays = code.arrays()
    assert set(arrays) == set(codec.CODE_ARRAYS)
    back = codec.ViewCode.from_arrays({k: v.copy() for k, v in arrays.items()}, code.tile, code.psnr_db,
                                      code.raw_bytes, code.code_bytes)
    np.testing.assert_array_equal(codec.decode_view(back), codec.decode_view(code))
    assert back.ratio == code.ratio
    with pytest.raises(InputError):
        codec.ViewCode.from_arrays({k: v for k, v in arrays.items() if k != "wide"}, code.tile)
