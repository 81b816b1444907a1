"""Gray-code generator and decoder, on synthetic frames and on simulated captures."""

from __future__ import annotations

import numpy as np
import pytest
from slscan.decode import GrayCode
from slscan.decode.frames import FrameError
from slscan.decode.gray import gray_decode, gray_encode
from slscan.pipeline.evaluation import fit_sphere, score_correspondence
from slscan.triangulate import RangeMap


def test_gray_code_round_trip_and_single_bit_steps():
    values = np.arange(4096)
    codes = gray_encode(values)
    assert np.array_equal(gray_decode(codes, 12), values)
    changed = codes[1:] ^ codes[:-1]
    assert np.all(changed & (changed - 1) == 0)  # exactly one bit changes between neighbours


def test_patterns_for_default_projector():
    codec = GrayCode(1280, 800)
    pats = codec.patterns()
    assert codec.column_bits == 11 and codec.row_bits == 10
    assert len(pats) == codec.frame_count == 44 == len(codec.pattern_names())
    assert all(p.shape == (800, 1280) and p.dtype == np.uint8 for p in pats)
    assert pats[0].min() == 255 and pats[1].max() == 0
    for k in range(2, 44, 2):  # every pattern is followed by its inverse
        assert np.array_equal(pats[k].astype(int) + pats[k + 1], np.full((800, 1280), 255))
    # Stripes are constant along the other axis.
    assert np.all(pats[2] == pats[2][:1]) and np.all(pats[24] == pats[24][:, :1])


def _ideal_frames(codec: GrayCode, dtype=np.uint8) -> list[np.ndarray]:
    """Frames of a camera that sees the projector image 1:1."""
    top = np.iinfo(dtype).max
    return [
        (p.astype(np.float64) / 255 * 0.8 * top + 0.1 * top).astype(dtype) for p in codec.patterns()
    ]


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_decode_ideal_frames_8_and_16_bit(dtype):
    codec = GrayCode(100, 60)
    corr = codec.decode(_ideal_frames(codec, dtype))
    cols, rows = np.meshgrid(np.arange(100), np.arange(60))
    assert corr.mask.all()
    assert np.array_equal(corr.u, cols) and np.array_equal(corr.v, rows)
    # Noise-free frames: interior pixels (an edge on both sides) are certain; the image border
    # has no outer edge and keeps the integer uncertainty 1/√12 px.
    assert corr.confidence[1:-1, 1:-1].min() > 0.99
    assert corr.sigma_u[0, 0] == pytest.approx(np.sqrt(1 / 12))


def test_decode_columns_only():
    codec = GrayCode(64, 48, axes="columns")
    assert codec.frame_count == 2 + 2 * 6
    corr = codec.decode(_ideal_frames(codec))
    assert np.all(np.isnan(corr.v)) and corr.mask.all()
    assert np.array_equal(corr.u[0], np.arange(64))


def test_partial_bits_allowed_only_at_a_stripe_edge():
    codec = GrayCode(32, 16, axes="columns")  # 5 bits, frames 2 + 2·(4 − b) hold bit b
    frames = [f.astype(np.float32) / 255 for f in _ideal_frames(codec)]

    def blur_bit(row, col, bit):
        k = 2 + 2 * (4 - bit)
        frames[k][row, col] = frames[k + 1][row, col] = 0.5

    # Column 5 → 6 flips bit 1 of the Gray code: a stripe edge, still valid, within ±1.
    blur_bit(0, 5, 1)
    # A partial most significant bit at column 5 is no stripe edge: mixed light, rejected.
    blur_bit(1, 5, 4)
    # Two partial bits: rejected.
    blur_bit(2, 7, 3)
    blur_bit(2, 7, 1)
    corr = codec.decode(frames)
    assert corr.mask[0, 5] and abs(corr.u[0, 5] - 5) <= 1
    assert corr.sigma_u[0, 5] == pytest.approx(np.sqrt(1 / 12))  # no clean edge to its right
    assert not corr.mask[1, 5] and not corr.mask[2, 7] and np.isnan(corr.u[2, 7])
    assert corr.mask.sum() == corr.mask.size - 2


def test_bad_frames():
    codec = GrayCode(64, 48)
    frames = _ideal_frames(codec)
    with pytest.raises(FrameError, match=f"expected {codec.frame_count} frames.*got 3"):
        codec.decode(frames[:3])
    mixed = [*frames[:-1], np.zeros((10, 10), np.uint8)]
    with pytest.raises(FrameError, match="frame 25 is 10x10 but frame 0 is 64x48"):
        codec.decode(mixed)
    black = [np.zeros_like(f) for f in frames]
    with pytest.raises(FrameError, match="capture is black"):
        codec.decode(black)


def test_gray_on_plane_at_default_noise(gray_plane):
    """Measured: every lit pixel decoded to its exact column and row, none off, none false;
    asserted with a margin of 1e-4."""
    score = score_correspondence(gray_plane.corr, gray_plane.gt)
    assert score.exact >= 0.9999
    assert score.off_by_more_than_one <= 1e-4
    assert score.coverage >= 0.9999
    assert score.false_positive <= 1e-4


def test_gray_on_sphere_at_default_noise(gray_sphere):
    sim = gray_sphere
    score = score_correspondence(sim.corr, sim.gt)
    assert score.exact >= 0.990
    assert score.off_by_more_than_one <= 0.0005
    # Least-squares sphere through the reconstruction (integer precision): radius and form.
    # The sphere is segmented in 3-D (the board behind it is 75 mm away from its surface).
    rm = RangeMap.from_correspondence(sim.rig, sim.corr)
    on_sphere = rm.mask & (np.linalg.norm(rm.points - [0, 0, 500], axis=-1) < 30)
    centre, radius, residuals = fit_sphere(rm.points[on_sphere])
    assert on_sphere.sum() > 5000
    assert abs(radius - 25.0) <= 0.1
    assert np.sqrt(np.mean(residuals**2)) <= 0.35
    np.testing.assert_allclose(centre, [0, 0, 500], atol=0.2)


@pytest.mark.parametrize("code", ["xor02", "xor04"])
def test_xor_codes_decode_exactly_and_have_no_wide_stripes(code):
    codec = GrayCode(128, 64, code=code)
    pats = codec.patterns()
    frames = [p.astype(np.float32) / 255 * 0.8 + 0.1 for p in pats]
    corr = codec.decode(frames)
    cols, rows = np.meshgrid(np.arange(128), np.arange(64))
    assert corr.mask.all() and np.array_equal(corr.u, cols) and np.array_equal(corr.v, rows)
    # Every column pattern alternates at least every 4 (XOR-02) or 8 (XOR-04) pixels.
    longest = max(
        np.diff(np.flatnonzero(np.diff(p[0].astype(int)) != 0)).max()
        for p in pats[2 : 2 + 2 * codec.column_bits]
    )
    assert longest <= (4 if code == "xor02" else 8)


def test_xor_code_on_a_simulated_plane():
    from conftest import roi_rig
    from slscan.simulate import VirtualRig, plane_scene

    rig = roi_rig(160, 128)
    vr = VirtualRig(plane_scene(), rig)
    codec = GrayCode(*rig.projector.size, code="xor04")
    score = score_correspondence(codec.decode(vr.capture(codec.patterns())), vr.ground_truth())
    # Pixels right on a base-plane edge are grey in every plane and are rejected.
    assert score.coverage > 0.85 and score.gross == 0.0 and score.rms_u < 0.15


def test_compiled_edge_kernel_matches_numpy(gray_sphere, monkeypatch):
    from slscan.decode import subpixel

    if subpixel._kernel is None:
        pytest.skip("numba not installed")
    codec = GrayCode(*gray_sphere.rig.projector.size)
    fast = codec.decode(gray_sphere.frames)
    monkeypatch.setenv("SLSCAN_NO_NUMBA", "1")
    slow = codec.decode(gray_sphere.frames)
    assert np.array_equal(fast.mask, slow.mask)
    np.testing.assert_allclose(fast.u[fast.mask], slow.u[slow.mask], atol=1e-4)
    np.testing.assert_allclose(fast.v[fast.mask], slow.v[slow.mask], atol=1e-4)
    np.testing.assert_allclose(fast.sigma_u[fast.mask], slow.sigma_u[slow.mask], rtol=1e-3)
