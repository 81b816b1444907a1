"""The compiled (Numba) kernels against the NumPy code they replace, on the same simulated
captures: masks identical, coordinates and σ equal up to float rounding. The NumPy path runs
with ``SLSCAN_NO_NUMBA=1`` (and where Numba is missing)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import roi_rig
from slscan.decode import GrayCode, PhaseShift
from slscan.decode.triangular import Triangular
from slscan.simulate import RenderSettings, SensorModel, VirtualRig, sphere_scene
from slscan.triangulate import triangulation

pytest.importorskip("numba")


@pytest.fixture(scope="module")
def sphere_rig():
    rig = roi_rig(240, 200)
    return rig, VirtualRig(sphere_scene(), rig, RenderSettings())


def _both(codec, frames, monkeypatch):
    fast = codec.decode(frames)
    monkeypatch.setenv("SLSCAN_NO_NUMBA", "1")
    slow = codec.decode(frames)
    monkeypatch.delenv("SLSCAN_NO_NUMBA")
    return fast, slow


def _assert_same(fast, slow, atol: float, sigma_rtol: float = 1e-5) -> None:
    assert np.array_equal(fast.mask, slow.mask)
    assert fast.mask.mean() > 0.3  # a real decode, not two empty ones
    m = fast.mask
    for name in ("u", "v"):
        a, b = getattr(fast, name), getattr(slow, name)
        assert np.array_equal(np.isnan(a), np.isnan(b))
        np.testing.assert_allclose(a[m], b[m], atol=atol)
    for name in ("sigma_u", "sigma_v"):
        a, b = getattr(fast, name), getattr(slow, name)
        assert np.array_equal(np.isnan(a), np.isnan(b))
        np.testing.assert_allclose(a[m], b[m], rtol=sigma_rtol)
    np.testing.assert_allclose(fast.confidence, slow.confidence, atol=10 * sigma_rtol)
    np.testing.assert_array_equal(fast.white, slow.white)


@pytest.mark.parametrize(
    "options",
    [
        {},
        {"subpixel": False},
        {"code": "xor04"},
        {"code": "xor02"},
        {"axes": "rows"},
        {"robust": False},
        {"subpixel": False, "code": "xor04"},
        {"subpixel": False, "axes": "rows"},
        {"subpixel": False, "robust": False},
    ],
    ids=[
        "gray", "integer", "xor04", "xor02", "rows", "plain",
        "integer-xor04", "integer-rows", "integer-plain",
    ],
)  # fmt: skip
def test_gray_kernels_match_numpy(sphere_rig, options, monkeypatch):
    rig, vr = sphere_rig
    codec = GrayCode(*rig.projector.size, **options)
    fast, slow = _both(codec, vr.capture(codec.patterns()), monkeypatch)
    # The NumPy refinement keeps edge positions in float32 (1e-4 px at x ≈ 1000).
    _assert_same(fast, slow, atol=2e-4, sigma_rtol=1e-4)
    if not codec.subpixel:  # the integer decode's one compiled pass: every array identical
        for name in ("u", "v", "sigma_u", "sigma_v", "confidence", "white", "black"):
            a, b = getattr(fast, name), getattr(slow, name)
            assert a.dtype == b.dtype == np.float32
            assert np.array_equal(a, b, equal_nan=True), name


def test_gray_kernel_reads_uint16_and_stacks(sphere_rig):
    """16-bit frames and a ready N×H×W stack decode as the 8-bit list does (same scale)."""
    rig, vr = sphere_rig
    codec = GrayCode(*rig.projector.size)
    frames = vr.capture(codec.patterns())
    ref = codec.decode(frames)
    stacked = codec.decode(np.stack(frames))
    wide = codec.decode([f.astype(np.uint16) * 257 for f in frames])
    for other in (stacked, wide):
        assert np.array_equal(other.mask, ref.mask)
        np.testing.assert_allclose(other.u[ref.mask], ref.u[ref.mask], atol=1e-4)


@pytest.mark.parametrize("steps", [3, 8])
def test_phase_kernel_matches_numpy(sphere_rig, steps, monkeypatch):
    rig, vr = sphere_rig
    codec = PhaseShift(*rig.projector.size, steps=steps, gamma=2.2)
    fast, slow = _both(codec, vr.capture(codec.patterns()), monkeypatch)
    _assert_same(fast, slow, atol=2e-4)


def test_phase_kernel_arctangent_is_accurate():
    """The phase kernel's own arctan2 (a polynomial, in selects) against NumPy's in float64
    over every octant and six decades of magnitude: within 1e-11 rad, on the axes and the
    diagonals too."""
    from numba import njit
    from slscan.decode.phase_kernel import atan2

    @njit
    def many(y, x):
        out = np.empty(y.size)
        for i in range(y.size):
            out[i] = atan2(y[i], x[i])
        return out

    rng = np.random.default_rng(5)
    scale = 10.0 ** rng.uniform(-3, 3, (2, 200_000))
    y, x = rng.normal(size=(2, 200_000)) * scale
    axes = np.array([1.0, -1.0, 0.0, 0.0, 1.0, 1.0, -1.0, -1.0, np.sqrt(2) - 1])
    y = np.concatenate([y, [0.0, 0.0, 1.0, -1.0, 1.0, -1.0, 1.0, -1.0, 1.0]])
    x = np.concatenate([x, axes])
    err = np.abs(many(y, x) - np.arctan2(y, x))
    assert err.max() < 1e-11
    assert many(np.zeros(1), np.zeros(1))[0] == 0.0  # no phase at all: 0, not NaN


@pytest.mark.parametrize("steps", [2, 3, 4, 6])
def test_triangular_kernel_matches_numpy(sphere_rig, steps, monkeypatch):
    rig, vr = sphere_rig
    codec = Triangular(*rig.projector.size, steps=steps, gamma=2.2)
    fast, slow = _both(codec, vr.capture(codec.patterns()), monkeypatch)
    _assert_same(fast, slow, atol=1e-5)


@pytest.mark.parametrize("distortion", [False, True], ids=["pinhole", "distorted"])
@pytest.mark.parametrize("with_sigma", [True, False], ids=["sigma", "no-sigma"])
def test_triangulation_kernel_matches_numpy(distortion, with_sigma, monkeypatch):
    from dataclasses import replace

    from slscan.triangulate import default_rig
    from slscan.triangulate.lens import project

    rig = default_rig()
    if distortion:
        dist = np.array([-0.08, 0.05, 0.001, -0.0005, 0.0])
        rig = replace(
            rig,
            camera=replace(rig.camera, dist=dist),
            projector=replace(rig.projector, dist=0.5 * dist),
        )
    rig = rig.with_camera(rig.camera.scaled(0.25))
    H, W = rig.camera.height, rig.camera.width
    rng = np.random.default_rng(1)
    from slscan.triangulate.lens import camera_rays

    truth = camera_rays(rig.camera) * rng.uniform(400, 600, (H, W, 1))
    uv = project(truth @ rig.R.T + rig.t, rig.projector)
    u = (uv[..., 0] + rng.normal(0, 0.05, (H, W))).astype(np.float32)
    v = (uv[..., 1] + rng.normal(0, 0.5, (H, W))).astype(np.float32)
    u[:5, :5] = np.nan
    mask = rng.random((H, W)) > 0.1
    sigmas = (np.full((H, W), 0.05, np.float32), np.full((H, W), 0.5, np.float32))
    args = sigmas if with_sigma else (None, None)
    fast = triangulation.triangulate_optimal(rig, u, v, mask, *args)
    monkeypatch.setenv("SLSCAN_NO_NUMBA", "1")
    slow = triangulation.triangulate_optimal(rig, u, v, mask, *args)
    for a, b in zip(fast, slow, strict=True):
        assert np.array_equal(np.isnan(a), np.isnan(b))
        np.testing.assert_allclose(a[np.isfinite(a)], b[np.isfinite(b)], rtol=1e-10)
    assert np.isfinite(fast[1]).mean() > 0.8
    err = np.linalg.norm(fast[0] - truth, axis=-1)
    assert np.nanmedian(err) < 0.1  # mm: the points are right, not only equal


def test_range_map_kernels_match_numpy(monkeypatch):
    """Continuity, flying pixels, small components, normals and mesh triangles on a surface
    with a step (flying pixels along it), scattered holes and isolated specks."""
    from conftest import small_rig
    from slscan.triangulate import outliers
    from slscan.triangulate.lens import camera_rays
    from slscan.triangulate.rangemap import grid_faces, grid_normals

    rig = small_rig(0.25)
    H, W = rig.camera.height, rig.camera.width
    rng = np.random.default_rng(3)
    xx = np.mgrid[:H, :W][1]
    depth = 500 + 20 * np.sin(xx / 15.0) + np.where(xx > W // 2, 200.0, 0.0)
    depth[:, W // 2] = 600  # a column of mixed pixels between the two levels
    points = camera_rays(rig.camera) * depth[..., None]
    mask = rng.random((H, W)) > 0.05
    mask[10:13, 10:13] = True
    mask[9, 9:14] = mask[13, 9:14] = mask[9:14, 9] = mask[9:14, 13] = False  # a 3×3 speck
    points[~mask] = np.nan
    fx = rig.camera.fx

    def products():
        return (
            outliers.reject_outliers(points, mask, fx, 8.0, 20),
            grid_normals(points, mask, fx, 8.0),
            grid_faces(points, mask, fx, 8.0),
            # the kept pixels and their continuity (one compiled call), with and without
            # the small components' removal
            [outliers.reject_outliers_with_continuity(points, mask, fx, 8.0, m) for m in (0, 20)],
        )

    fast = products()
    monkeypatch.setenv("SLSCAN_NO_NUMBA", "1")
    slow = products()
    for (keep_a, (right_a, down_a)), (keep_b, (right_b, down_b)) in zip(
        fast[3], slow[3], strict=True
    ):
        assert np.array_equal(keep_a, keep_b)
        assert np.array_equal(right_a, right_b) and np.array_equal(down_a, down_b)
    assert fast[3][1][0].sum() < fast[3][0][0].sum()  # the speck goes with components only
    assert np.array_equal(fast[2], slow[2])  # the same triangles in the same order
    assert len(fast[2]) > 1.5 * mask.sum()
    assert np.array_equal(fast[0], slow[0])
    assert not fast[0][11, 11] and not fast[0][:, W // 2].any()  # speck and step rejected
    assert fast[0].sum() > 0.8 * mask.sum()
    assert np.array_equal(np.isnan(fast[1]), np.isnan(slow[1]))
    np.testing.assert_allclose(fast[1][np.isfinite(fast[1])], slow[1][np.isfinite(slow[1])])


@pytest.mark.parametrize("bits", [8, 16])
def test_quantised_median_kernel_matches_partition(bits, monkeypatch):
    """The De Bruijn noise's interpolated median of quantised neighbour differences, from a
    histogram of the levels (compiled), from a partial sort (NumPy) and from counts per level
    (the 8-bit decoder's): the same σ to the bit, from well below one camera level of noise
    to several, and all-zero samples."""
    from slscan.decode.debruijn import _noise_from_level_counts, _noise_from_samples

    rng = np.random.default_rng(5)
    full = 2**bits - 1
    lsb = 1.0 / full
    sigmas = []
    for noise in (0.3, 0.6, 1.0, 2.5, 6.0):
        level = rng.integers(0, full - 50, 100_000).astype(np.float32)
        noisy = np.clip(level + np.round(rng.normal(0, noise, level.size)), 0, full)
        samples = np.abs(noisy.astype(np.float32) / np.float32(full) - level / np.float32(full))
        fast = _noise_from_samples(samples, lsb)
        monkeypatch.setenv("SLSCAN_NO_NUMBA", "1")
        slow = _noise_from_samples(samples, lsb)
        monkeypatch.delenv("SLSCAN_NO_NUMBA")
        assert fast == slow
        # The same σ from the samples counted by level (the compiled 8-bit decoder's way).
        steps = np.abs(noisy.astype(np.int64) - level.astype(np.int64))
        assert _noise_from_level_counts(np.bincount(steps), lsb) == fast
        sigmas.append(float(fast) * full)
    # One noisy sample against its exact level: σ / √2 of what two noisy neighbours give.
    assert sigmas == sorted(sigmas) and 0.15 < sigmas[0] < 0.5
    assert 6.0 / np.sqrt(2) * 0.9 < sigmas[-1] < 6.0 / np.sqrt(2) * 1.1
    assert _noise_from_samples(np.zeros(1001, np.float32), lsb) > 0  # half a level, spread


@pytest.mark.parametrize("link", [0.45, 0.6, 0.9], ids=["fragments", "mixed", "surface"])
def test_component_sizes_match_scipy(link, monkeypatch):
    """Small components by the compiled union–find over row runs and by SciPy's connected
    components, on random masks and links: from many small fragments to one large surface
    with holes (links given where the mask is off too: they join, only masked pixels
    count)."""
    from slscan.triangulate import outliers

    rng = np.random.default_rng(7)
    H, W = 96, 128
    mask = rng.random((H, W)) > 0.2
    right = rng.random((H, W - 1)) < link
    down = rng.random((H - 1, W)) < link
    for min_component in (2, 20, 200):
        fast = outliers.small_components(None, mask, 1.0, min_component, edges=(right, down))
        monkeypatch.setenv("SLSCAN_NO_NUMBA", "1")
        slow = outliers.small_components(None, mask, 1.0, min_component, edges=(right, down))
        monkeypatch.delenv("SLSCAN_NO_NUMBA")
        assert np.array_equal(fast, slow)
        assert 0 < slow.sum() < mask.sum() or min_component == 2


@pytest.mark.parametrize("reject", [True, False], ids=["reject", "keep-all"])
def test_range_map_products_match_numpy(sphere_rig, reject, monkeypatch):
    """A range map from a decoded sphere with its grid products by the compiled kernels (the
    finite points, σ, colours, confidence and rejection in one pass) and by NumPy: equal; a
    texture with NaN and out-of-range values, and no texture or no σ at all."""
    from dataclasses import replace

    from slscan.triangulate import RangeMap, outliers

    rig, vr = sphere_rig
    gray = GrayCode(*rig.projector.size)
    corr = gray.decode(vr.capture(gray.patterns()))
    white = corr.white.copy()
    white[::7, ::5] = np.nan
    white[1::9, ::3] = 1.7
    white[2::11, ::4] = -0.2
    variants = [
        replace(corr, white=white),
        replace(corr, white=None),
        replace(corr, sigma_u=None, sigma_v=None),
    ]
    fast = [RangeMap.from_correspondence(rig, c, reject=reject) for c in variants]
    monkeypatch.setattr(outliers, "compiled", lambda: False)
    slow = [RangeMap.from_correspondence(rig, c, reject=reject) for c in variants]
    for a, b in zip(fast, slow, strict=True):
        for name in ("points", "colors", "mask", "confidence", "sigma", "rejected"):
            x, y = getattr(a, name), getattr(b, name)
            assert x.dtype == y.dtype and x.shape == y.shape, name
            assert np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), name
        assert np.array_equal(np.isnan(a.normals), np.isnan(b.normals))
        finite = np.isfinite(a.normals)
        np.testing.assert_allclose(a.normals[finite], b.normals[finite], atol=1e-12)
    assert fast[0].mask.mean() > 0.3
    assert fast[0].rejected.any() == reject
    assert np.isnan(fast[2].sigma).all() and not fast[1].colors.any()
    assert {0, 255} <= set(np.unique(fast[0].colors[fast[0].mask]))


def test_ply_vertices_match_numpy(sphere_rig, tmp_path, monkeypatch):
    """A scan's PLY with its vertex records filled by the compiled pass and by NumPy's
    gathers: the same bytes, with and without mesh faces, NaN and infinite normals among the
    points (written as NumPy's ``nan_to_num`` writes them); a map without σ keeps NumPy's
    writer and no ``sigma`` property."""
    from dataclasses import replace

    from slscan.triangulate import RangeMap, outliers, read_ply

    rig, vr = sphere_rig
    gray = GrayCode(*rig.projector.size)
    scan = RangeMap.from_correspondence(rig, gray.decode(vr.capture(gray.patterns())))
    ys, xs = np.nonzero(scan.mask)
    scan.normals[ys[::50], xs[::50], 1] = np.nan
    scan.normals[ys[7::60], xs[7::60], 0] = np.inf
    scan.normals[ys[9::70], xs[9::70], 2] = -np.inf
    for mesh in (False, True):
        scan.save_ply(tmp_path / "fast.ply", mesh=mesh)
        with monkeypatch.context() as m:
            m.setattr(outliers, "compiled", lambda: False)
            scan.save_ply(tmp_path / "slow.ply", mesh=mesh)
        assert (tmp_path / "fast.ply").read_bytes() == (tmp_path / "slow.ply").read_bytes()
    read = read_ply(tmp_path / "fast.ply")
    assert len(read.points) == scan.count > 1000 and read.faces is not None
    np.testing.assert_array_equal(read.points, scan.points[scan.mask].astype(np.float32))
    assert np.isfinite(read.normals).all() and np.abs(read.normals).max() > 1e38
    replace(scan, sigma=None).save_ply(tmp_path / "no_sigma.ply")
    header = (tmp_path / "no_sigma.ply").read_bytes()[:600]
    assert b"property float confidence" in header and b"sigma" not in header


@pytest.mark.parametrize(
    "settings",
    [
        RenderSettings(),
        RenderSettings(projector_filter="nearest"),
        RenderSettings(sensor=SensorModel(color=True)),
    ],
    ids=["bilinear", "nearest", "colour"],
)
def test_transport_kernel_matches_numpy(settings, monkeypatch):
    """The light-transport matrix assembled by the kernel equals the NumPy/SciPy one."""
    rig = roi_rig(160, 120)
    fast = VirtualRig(sphere_scene(), rig, settings)
    fast.precompute()
    monkeypatch.setenv("SLSCAN_NO_NUMBA", "1")
    slow = VirtualRig(sphere_scene(), rig, settings)
    slow.precompute()
    pairs = [(fast._transport, slow._transport)]
    if settings.sensor.color:
        pairs += list(zip(fast._transport_rgb, slow._transport_rgb, strict=True))
    for a, b in pairs:
        assert a.shape == b.shape and a.nnz == b.nnz > 0
        diff = abs(a - b).max()
        assert diff <= 1e-6 * abs(b).max()
    assert np.array_equal(fast.ground_truth().mixed_mask, slow.ground_truth().mixed_mask)
    # A frame through the compiled transport product and sensor equals the NumPy one
    # (the same matrix, so only the product, the ambient light and the noise differ in code).
    pattern = GrayCode(*rig.projector.size).patterns()[6]
    monkeypatch.delenv("SLSCAN_NO_NUMBA")
    frame_fast, radiance_fast = fast.frame(pattern, 6), fast.radiance(pattern, 6)
    monkeypatch.setenv("SLSCAN_NO_NUMBA", "1")
    frame_slow, radiance_slow = fast.frame(pattern, 6), fast.radiance(pattern, 6)
    np.testing.assert_allclose(radiance_fast, radiance_slow, rtol=1e-6, atol=1e-7)
    assert np.abs(frame_fast.astype(int) - frame_slow).max() <= 1
    assert np.mean(frame_fast != frame_slow) < 1e-4


@pytest.mark.parametrize(
    "sensor",
    [SensorModel(), SensorModel(bits=12), SensorModel(shot_noise=False), SensorModel(read_noise=0)],
    ids=["8bit", "12bit", "read-only", "shot-only"],
)
def test_sensor_kernel_matches_numpy(sensor, monkeypatch):
    """The compiled sensor gives the NumPy sensor's counts, Poisson-dim pixels included."""
    radiance = np.random.default_rng(0).uniform(-0.1, 1.6, (300, 400)).astype(np.float32)
    radiance[:40] *= 1e-3  # below the Poisson threshold
    fast = sensor.capture(radiance, np.random.default_rng([3, 4]))
    monkeypatch.setenv("SLSCAN_NO_NUMBA", "1")
    slow = sensor.capture(radiance, np.random.default_rng([3, 4]))
    assert fast.dtype == slow.dtype == sensor.dtype
    assert np.array_equal(fast, slow)
    assert 0 < fast.mean() < sensor.max_dn


@pytest.mark.parametrize("swap", [None, (10, 11), (14, 16), (30, 31)], ids=str)
def test_frame_order_kernel_matches_numpy(sphere_rig, swap, monkeypatch):
    """The compiled first pass of the frame-order check (a stack read as it is) gives the
    NumPy check's numbers and verdict (a list of frames), on a correct capture and on
    captures with frames swapped."""
    from slscan.decode.frame_order import check_gray_order

    rig, vr = sphere_rig
    codec = GrayCode(*rig.projector.size)
    frames = vr.capture(codec.patterns())
    if swap is not None:
        i, j = swap
        frames[i], frames[j] = frames[j], frames[i]
    fast = check_gray_order(codec, np.stack(frames))
    monkeypatch.setenv("SLSCAN_NO_NUMBA", "1")
    slow = check_gray_order(codec, np.stack(frames))
    assert fast == slow
    assert fast.ok == (swap is None)
    assert fast.violations and fast.violations == slow.violations


@pytest.mark.parametrize("bits", [8, 12])
def test_noise_sampling_kernel_matches_numpy(sphere_rig, bits, monkeypatch):
    """The noise model fitted from the compiled pair sampling (sorted by the camera's
    integer levels) is the NumPy one, to the last bit, for 8- and 16-bit stacks."""
    from slscan.decode.noise import noise_from_pairs

    rig, _ = sphere_rig
    vr = VirtualRig(sphere_scene(), rig, RenderSettings(sensor=SensorModel(bits=bits)))
    codec = GrayCode(*rig.projector.size)
    stack = np.stack(vr.capture(codec.patterns()))
    if bits > 8:
        stack <<= 16 - bits  # as a capture folder expands a 12-bit camera's frames
    scale = np.float32(1.0 / np.iinfo(stack.dtype).max)
    white = np.multiply(stack[0], scale, dtype=np.float32)
    black = np.multiply(stack[1], scale, dtype=np.float32)
    fast = noise_from_pairs(stack[2:], white, black, scale)
    monkeypatch.setenv("SLSCAN_NO_NUMBA", "1")
    slow = noise_from_pairs(stack[2:], white, black, scale)
    assert fast == slow
    assert 0 < fast.a < 1e-3 and 0 < fast.b < 1e-2


def test_noise_binning_kernel_matches_numpy(monkeypatch):
    """The compiled bins of the noise fit (trimmed means in NumPy's quantile and summation
    order) give the NumPy fit to the last bit: many or few distinct codes, ties among the
    residuals, more samples than the fit keeps and fewer, bins under the minimum, and levels
    that do not follow the codes (which the kernel hands back to the NumPy sort)."""
    from slscan.decode.noise import BIN_QUANTILES, fit_noise_model
    from slscan.decode.noise_kernel import binned_levels

    rng = np.random.default_rng(7)
    cases = []
    for n, n_codes, max_samples in [
        (300_000, 256, 200_000), (150, 3, 200_000), (50_000, 65_536, 1000),
        (120_000, 30, 200_000), (5_000, 4096, 150), (400_000, 1024, 200_000),
    ]:  # fmt: skip
        codes = rng.integers(0, n_codes, n).astype(np.uint16)
        levels = codes / 65535.0 * (65535 / max(n_codes - 1, 1)) * 0.8
        residuals = rng.chisquare(1, n) * 2 * (1e-5 + 1e-4 * levels)
        cases.append((levels, residuals, codes, max_samples))
    levels, residuals, codes, _ = cases[0]
    cases.append((levels, np.round(residuals * 1e6) / 1e6, codes, 200_000))  # ties
    cases.append((np.sort(levels), residuals, np.sort(codes), 200_000))  # sorted input
    cases.append((levels + rng.normal(0, 1e-4, levels.size), residuals, codes, 200_000))
    cases.append((1 - levels, residuals, codes, 200_000))  # falling with the code
    followed = [binned_levels(x, y, c, m, BIN_QUANTILES, 0.99, 20, 1.0)[0] for x, y, c, m in cases]
    assert followed == [True] * 8 + [False] * 2  # the last two sorted by NumPy
    for levels, residuals, codes, max_samples in cases:
        args = (levels, residuals)
        kwargs = {"dof": 1, "scale": 2.0, "codes": codes, "max_samples": max_samples}
        monkeypatch.delenv("SLSCAN_NO_NUMBA", raising=False)
        fast = fit_noise_model(*args, **kwargs)
        monkeypatch.setenv("SLSCAN_NO_NUMBA", "1")
        slow = fit_noise_model(*args, **kwargs)
        assert fast == slow
        assert fast.a > 0


def test_noise_kernel_sums_and_quantiles_as_numpy():
    """Its pieces against NumPy over many sizes: the pairwise sum (bit for bit), the trimmed
    mean (quantile, selection and sum) and the even sample of ``np.linspace``."""
    from slscan.decode.noise_kernel import _even_sample, _pairwise_sum, _trimmed_mean

    rng = np.random.default_rng(11)
    for n in [*range(1, 300, 7), 1000, 1023, 1024, 4097, 65_537, 200_000]:
        a = rng.exponential(size=n) * 10.0 ** rng.integers(-8, 3)
        assert _pairwise_sum(a, 0, n) == np.sum(a)
        if n >= 20:
            b = np.round(a, 2) if n % 2 else a
            assert _trimmed_mean(b, 0.99) == b[b <= np.quantile(b, 0.99)].mean()
    for n, m in [(459_624, 200_000), (200_001, 200_000), (10**6, 777)]:
        assert np.array_equal(_even_sample(n, m), np.linspace(0, n - 1, m).astype(np.int64))


WARM_UP_PROBE = """
import hashlib, sys, time
import numpy as np
import slscan.compiled as compiled
compiled.skip_numba_blas_probe()  # as the command line does
compiled.warm_up_in_background()
time.sleep(float(sys.argv[1]))
from slscan.decode.gray import GrayCode
codec = GrayCode(64, 32)
frames = [np.asarray(p * 200 + 20, np.uint8) for p in codec.patterns()]
corr = codec.decode(frames)
import numba.np.arraymath, numba.np.linalg
print(int(corr.mask.sum()), hashlib.sha1(corr.u.tobytes()).hexdigest(),
      numba.np.arraymath._HAVE_BLAS, numba.np.linalg.ensure_blas.__name__,
      "scipy.linalg" in sys.modules)
"""


@pytest.mark.parametrize("delay", [0.0, 0.05, 0.3, 1.0])
def test_numba_started_beside_the_first_kernel_call(delay):
    """Numba's start-up on a background thread (while a command reads frames) meets the
    command's first kernel call at any point of it: no deadlock (Numba's own locks and
    Python's import locks taken in Numba's order), the decode as without it, Numba's
    BLAS probe skipped in slscan's own process and Numba's linear algebra left as it was."""
    import subprocess
    import sys

    codec = GrayCode(64, 32)
    frames = [np.asarray(p * 200 + 20, np.uint8) for p in codec.patterns()]
    corr = codec.decode(frames)
    import hashlib

    expected = f"{int(corr.mask.sum())} {hashlib.sha1(corr.u.tobytes()).hexdigest()}"
    run = subprocess.run(
        [sys.executable, "-c", WARM_UP_PROBE, str(delay)],
        capture_output=True,
        text=True,
        timeout=180,  # a deadlock would hang here
    )
    assert run.returncode == 0, run.stderr
    assert run.stdout.split() == [*expected.split(), "False", "ensure_blas", "False"]


def test_stale_kernel_cache_dropped_when_an_inlined_helper_changes(tmp_path):
    """Numba keys a cached kernel on its own file: a kernel module whose helpers come from
    another file drops its cache files when that file changes, and only then."""
    import os

    from slscan.compiled import drop_stale_cache

    kernel, helper = tmp_path / "phase_kernel.py", tmp_path / "gray_kernel.py"
    kernel.write_text("# kernels\n")
    helper.write_text("# helpers\n")
    cache = tmp_path / "__pycache__"
    cache.mkdir()
    mine = [cache / "phase_kernel.axis-59.py311.nbi", cache / "phase_kernel.axis-59.py311.1.nbc"]
    other = cache / "gray_kernel.axis_codes-131.py311.nbi"

    def write_cache() -> None:
        for f in (*mine, other):
            f.write_bytes(b"cached")

    write_cache()
    drop_stale_cache(str(kernel), str(helper))  # no record yet: dropped
    assert not any(f.exists() for f in mine) and other.exists()
    write_cache()
    drop_stale_cache(str(kernel), str(helper))  # helper unchanged: kept
    assert all(f.exists() for f in mine)
    helper.write_text("# helpers, changed\n")
    os.utime(helper, ns=(1, 1))
    drop_stale_cache(str(kernel), str(helper))
    assert not any(f.exists() for f in mine) and other.exists()


def test_ply_written_in_blocks_of_rows(sphere_rig, tmp_path, monkeypatch):
    """A scan's PLY written a few rows of records at a time (as a 12-megapixel scan's are)
    has the bytes of the one written at once; a write interrupted part way (here by an error
    in the records' second block) leaves the file that was there and no temporary file."""
    from slscan.triangulate import RangeMap, rangemap

    rig, vr = sphere_rig
    gray = GrayCode(*rig.projector.size)
    scan = RangeMap.from_correspondence(rig, gray.decode(vr.capture(gray.patterns())))
    scan.save_ply(tmp_path / "whole.ply", mesh=True)
    width = scan.mask.shape[1]
    for pixels in (1, 3 * width, 7 * width + 5):
        monkeypatch.setattr(rangemap, "PLY_BLOCK_PIXELS", pixels)
        scan.save_ply(tmp_path / "blocks.ply", mesh=True)
        assert (tmp_path / "blocks.ply").read_bytes() == (tmp_path / "whole.ply").read_bytes()
    records = RangeMap._records

    def failing(self, dtype):
        for i, block in enumerate(records(self, dtype)):
            if i == 1:
                raise OSError(28, "No space left on device")
            yield block

    monkeypatch.setattr(RangeMap, "_records", failing)
    with pytest.raises(OSError, match="No space"):
        scan.save_ply(tmp_path / "whole.ply")
    assert (tmp_path / "whole.ply").read_bytes() == (tmp_path / "blocks.ply").read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["blocks.ply", "whole.ply"]


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "numpy"])
def test_noise_fit_matches_the_sensor_on_a_uniform_plane(compiled, monkeypatch):
    """On a uniformly lit plane (under strong ambient light: black level ≈ 0.27, white
    ≈ 0.83) the noise fitted from the Gray pairs is the sensor's own: shot noise I/10 000,
    read noise 5 e⁻ and the 8-bit quantisation, within 15 % at both levels (measured 2–8 %;
    with each sample binned by its reference frame's value, the black level's came out 40 %
    high: its bins sorted by the noise of that value)."""
    from slscan.decode.noise import noise_from_frames
    from slscan.simulate.scene import plane_scene

    if not compiled:
        monkeypatch.setenv("SLSCAN_NO_NUMBA", "1")
    rig = roi_rig(200, 200)
    sensor = SensorModel()
    vr = VirtualRig(plane_scene(ambient=0.5), rig, RenderSettings(projector_filter="bilinear"))
    frames = vr.capture(GrayCode(*rig.projector.size).patterns())
    model = noise_from_frames(frames, 2, len(frames))
    for frame in frames[:2]:
        level = float(np.mean(frame)) / sensor.max_dn
        electrons = level * sensor.full_well
        true = (electrons + sensor.read_noise**2) / sensor.full_well**2 + 1 / (
            12 * sensor.max_dn**2
        )
        assert abs(model.variance(np.array(level)) / true - 1) < 0.15, (level, model)
