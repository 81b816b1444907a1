"""The yardsticks themselves, on inputs whose answers are known by construction: the sphere
fit, and the scores every accuracy test and the accuracy table rely on."""

from __future__ import annotations

import numpy as np
import pytest
from slscan.decode import Correspondence
from slscan.errors import SlscanError
from slscan.pipeline.evaluation import fit_sphere, score_correspondence
from slscan.simulate import GroundTruth


def _cap(n: int, centre, radius: float, half_angle_deg: float, rng) -> np.ndarray:
    """n points on the cap of a sphere facing −z (as a camera sees it) within the angle."""
    cos_max = np.cos(np.radians(half_angle_deg))
    z = rng.uniform(cos_max, 1.0, n)
    phi = rng.uniform(0, 2 * np.pi, n)
    r_xy = np.sqrt(1 - z**2)
    d = np.stack([r_xy * np.cos(phi), r_xy * np.sin(phi), -z], axis=1)
    return np.asarray(centre) + radius * d


def test_fit_sphere_recovers_a_known_sphere():
    rng = np.random.default_rng(0)
    centre, radius = np.array([3.0, -2.0, 500.0]), 25.0
    exact = _cap(5000, centre, radius, 60, rng)
    c, r, res = fit_sphere(exact)
    assert np.allclose(c, centre, atol=1e-9) and r == pytest.approx(radius, abs=1e-9)
    assert np.max(np.abs(res)) < 1e-9
    # Radial noise of 0.02 mm on a 60° cap (what a scan sees): centre and radius within a
    # few standard errors, residual RMS equal to the noise.
    noisy = exact + (exact - centre) / radius * rng.normal(0, 0.02, (len(exact), 1))
    c, r, res = fit_sphere(noisy)
    assert r == pytest.approx(radius, abs=0.004)
    assert np.linalg.norm(c - centre) < 0.006
    assert np.sqrt(np.mean(res**2)) == pytest.approx(0.02, rel=0.05)
    # A depth offset of the whole cap moves the centre, not the radius: a test that checks
    # the radius only cannot see it, one that checks the centre does.
    c, r, _ = fit_sphere(exact + np.array([0, 0, 0.1]))
    assert r == pytest.approx(radius, abs=1e-9) and c[2] - centre[2] == pytest.approx(0.1)
    with pytest.raises(SlscanError, match="at least 4 points"):
        fit_sphere(exact[:3])


def _truth(u: np.ndarray, v: np.ndarray, lit: np.ndarray, mixed: np.ndarray) -> GroundTruth:
    H, W = u.shape
    depth = np.full((H, W), 500.0)
    return GroundTruth(
        u=u,
        v=v,
        depth=depth,
        points=np.zeros((H, W, 3)),
        normals=np.zeros((H, W, 3)),
        hit_mask=np.ones((H, W), bool),
        lit_mask=lit,
        mixed_mask=mixed,
    )


def test_score_correspondence_counts_what_it_says():
    """A 10×10 view, 90 lit pixels (one row unlit), with hand-placed errors."""
    H, W = 10, 10
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    gt_u, gt_v = 3 * xx + 0.2, 2 * yy - 0.3  # continuous truth
    lit = np.ones((H, W), bool)
    lit[9] = False
    mixed = np.zeros((H, W), bool)
    mixed[0, 0] = True
    # An integer decoder: the pixel's projector column and row, floor(truth + 0.5) = 3x and
    # 2y, so u is 0.2 px below the truth and v 0.3 px above it.
    u = np.floor(gt_u + 0.5).astype(np.float32)
    v = np.floor(gt_v + 0.5).astype(np.float32)
    mask = lit.copy()
    mask[8, :5] = False  # 5 lit pixels not decoded
    u[2, 3] += 5.0  # one gross error (not mixed)
    u[0, 0] += 7.0  # one gross error on the mixed pixel
    mask[9, 0] = True  # one decode outside the lit area
    sigma = np.full((H, W), 0.05, np.float32)
    corr = Correspondence(u, v, mask, np.ones((H, W), np.float32), sigma_u=sigma, sigma_v=sigma)
    s = score_correspondence(corr, _truth(gt_u, gt_v, lit, mixed))
    assert s.lit_pixels == 90
    assert s.coverage == pytest.approx(85 / 90)
    assert s.false_positive == pytest.approx(1 / 90)
    # Exact: all decoded pixels but the two gross ones.
    assert s.exact == pytest.approx(83 / 90)
    assert s.off_by_more_than_one == pytest.approx(2 / 90)
    clean = 85 - 1  # decoded lit pixels that are not mixed
    assert s.gross == pytest.approx(1 / clean)
    assert s.gross_mixed == pytest.approx(1.0)
    e = np.full(clean, -0.2)
    e[0] = 4.8
    assert s.rms_u == pytest.approx(np.sqrt(np.mean(e**2)), rel=1e-5)
    assert s.rms_v == pytest.approx(0.3, rel=1e-5)
    assert s.p99_u == pytest.approx(np.percentile(np.abs(e), 99), rel=1e-5)
    # σ honesty over the pixels without gross errors: 0.2 px actual over 0.05 predicted.
    assert s.sigma_ratio_u == pytest.approx(4.0, rel=1e-4)


def test_score_correspondence_refuses_a_view_with_nothing_lit():
    z = np.zeros((4, 4))
    corr = Correspondence(z.astype(np.float32), z.astype(np.float32), z > 0, z.astype(np.float32))
    with pytest.raises(SlscanError, match="no projector-lit pixels"):
        score_correspondence(corr, _truth(z, z, z > 0, z > 0))


def test_depth_scores_on_known_errors():
    """Depth errors placed by hand: signed error map, RMS with and without mixed pixels."""
    from slscan.pipeline.evaluation import depth_error, score_depth
    from slscan.triangulate import RangeMap, default_rig

    camera = default_rig().camera.scaled(0.01)  # 12×10 pixels
    W, H = camera.size
    truth_depth = np.full((H, W), 500.0)
    points = np.zeros((H, W, 3))
    points[..., 2] = 500.0 + 0.01  # every point 0.01 mm behind the truth
    points[0, 0, 2] = 503.0  # a mixed pixel 3 mm off
    mask = np.ones((H, W), bool)
    mask[1, :] = False
    rm = RangeMap(points, np.zeros_like(points), np.zeros_like(points), mask, mask * 1.0, camera)
    mixed = np.zeros((H, W), bool)
    mixed[0, 0] = True
    gt = _truth(truth_depth, truth_depth, mask, mixed)
    err = depth_error(rm, gt)
    assert np.isnan(err[1]).all() and err[0, 0] == pytest.approx(3.0)
    assert err[2, 2] == pytest.approx(0.01)
    s = score_depth(rm, gt)
    n = (H - 1) * W
    assert s.points == n
    assert s.rms == pytest.approx(np.sqrt((9.0 + (n - 1) * 1e-4) / n))
    assert s.rms_unmixed == pytest.approx(0.01)
    assert s.median_abs == pytest.approx(0.01)
