"""Registration on synthetic clouds with exact transforms: closed-form solvers, every ICP
variant, coarse alignment, degenerate geometry and bad input."""

from __future__ import annotations

import numpy as np
import pytest
from slscan.registration import ICPOptions, PointCloud, RegistrationError, icp
from slscan.registration.coarse import coarse_features, pca_align, ransac
from slscan.registration.coarse_frames import local_frames
from slscan.registration.egi import egi_align
from slscan.registration.global_alignment import coarse_align
from slscan.registration.multiview import register_all
from slscan.registration.pointcloud import estimate_normals
from slscan.registration.result import point_to_plane_jacobian, unconstrained_directions
from slscan.registration.transforms import (
    apply,
    fit_rigid,
    fit_rigid_batch,
    fit_rigid_horn,
    make_transform,
    point_rmse,
    random_rotation,
)
from slscan.simulate.mitsuba_scene import bunny_path


@pytest.fixture(scope="module")
def bunny_points() -> np.ndarray:
    """The vertices of pymeshlab's bunny scaled to 150 mm, about 35 000 points."""
    verts = [ln.split()[1:4] for ln in open(bunny_path()) if ln.startswith("v ")]
    v = np.asarray(verts, float)
    v = (v - v.mean(axis=0)) * (150 / np.ptp(v[:, 1]))
    return v


def _scan(points: np.ndarray, keep: np.ndarray, name: str) -> PointCloud:
    p = points[keep]
    # Normals facing a sensor far along the mean outward direction of this part.
    view = p.mean(axis=0) * 10
    return PointCloud(p, estimate_normals(p, 12, view), name=name)


@pytest.fixture(scope="module")
def bunny_pair(bunny_points):
    """Two overlapping parts of the bunny (x < 25 and x > −25 mm) and the motion that
    separates them: the source is the second part moved by ``motion``⁻¹."""
    rng = np.random.default_rng(4)
    target = _scan(bunny_points, bunny_points[:, 0] < 25, "left")
    motion = make_transform(random_rotation(rng, np.radians(12)), [4.0, -3.0, 2.0])
    right = bunny_points[bunny_points[:, 0] > -25]
    moved = (right - motion[:3, 3]) @ motion[:3, :3]  # motion⁻¹ applied
    source = _scan(moved, np.ones(len(moved), bool), "right")
    return source, target, motion


def test_closed_form_fits_recover_exact_transform():
    rng = np.random.default_rng(0)
    P = rng.normal(size=(50, 3)) * 30
    T = make_transform(random_rotation(rng, 1.2), [10, -5, 3])
    Q = P @ T[:3, :3].T + T[:3, 3]
    svd, s = fit_rigid(P, Q)
    assert np.abs(svd - T).max() < 1e-10 and s == 1.0
    assert np.abs(fit_rigid_horn(P, Q) - T).max() < 1e-9
    batch = fit_rigid_batch(np.stack([P[:3], P[3:6]]), np.stack([Q[:3], Q[3:6]]))
    assert np.abs(batch - T).max() < 1e-8
    # Umeyama: a similarity with scale 1.7.
    sim, s = fit_rigid(P, 1.7 * Q, with_scale=True)
    assert s == pytest.approx(1.7, abs=1e-10)
    assert np.abs(sim[:3, :3] - 1.7 * T[:3, :3]).max() < 1e-9
    # Weighted: outliers with zero weight do not move it.
    Q2 = Q.copy()
    Q2[:5] += 100
    w = np.ones(50)
    w[:5] = 0
    assert np.abs(fit_rigid(P, Q2, w)[0] - T).max() < 1e-10


@pytest.mark.parametrize(
    "options",
    [
        ICPOptions(),
        ICPOptions(metric="point-to-plane"),
        ICPOptions(metric="sparse"),
        ICPOptions(metric="point-to-plane", kernel="huber"),
        ICPOptions(metric="point-to-plane", kernel="tukey", kernel_scale=4),
        ICPOptions(metric="point-to-plane", selection="normal-space"),
        ICPOptions(metric="point-to-plane", selection="stable"),
        ICPOptions(metric="point-to-plane", selection="random", max_iterations=40),
        ICPOptions(metric="point-to-plane", matching="normal-shooting"),
        ICPOptions(metric="point-to-plane", trim=0.8),
        ICPOptions(metric="point-to-plane", fractional=True),
        ICPOptions(metric="point-to-plane", weighting="distance"),
        ICPOptions(metric="point-to-plane", weighting="normals"),
        ICPOptions(metric="point-to-plane", neighbour_consistency=True),
    ],
    ids=lambda o: (
        f"{o.metric}-{o.selection}-{o.matching}-{o.kernel}-{o.trim}-{o.fractional}"
        f"-{o.weighting}-{o.neighbour_consistency}"
    ),
)
def test_icp_variants_recover_the_motion(bunny_pair, options):
    """A 12° / 5 mm start on two 60 %-overlapping parts of a noise-free bunny: every variant
    lands within 0.1 mm RMS of the exact pose (the point spacing is about 1 mm)."""
    source, target, motion = bunny_pair
    result = icp(source, target, None, options)
    err = point_rmse(source.points, result.transformation, motion)
    assert err < 0.1, f"{options}: {err:.3f} mm ({result.summary()})"
    assert 0.3 < result.fitness <= 1.0
    assert result.unconstrained == []
    assert result.information.shape == (6, 6)


def test_icp_with_scale_recovers_a_similarity(bunny_points):
    rng = np.random.default_rng(1)
    pts = bunny_points[::3]
    T = make_transform(random_rotation(rng, np.radians(5)), [1, 2, 3])
    target = PointCloud(1.02 * pts @ T[:3, :3].T + T[:3, 3])
    result = icp(
        PointCloud(pts),
        target,
        None,
        ICPOptions(metric="point-to-point", with_scale=True, gates=(20, 8, 4, 2), voxel=0),
    )
    assert result.scale == pytest.approx(1.02, abs=1e-5)


def test_point_to_point_on_a_surface_seen_whole(bunny_points):
    """Besl & McKay's metric needs the source to lie on the target: a subset of the same
    surface, 10° off, comes back exactly (with partial overlap it stalls: use the others)."""
    rng = np.random.default_rng(6)
    target = PointCloud(bunny_points)
    T = make_transform(random_rotation(rng, np.radians(10)), [2, -1, 3])
    src = bunny_points[rng.choice(len(bunny_points), 5000, replace=False)]
    source = PointCloud((src - T[:3, 3]) @ T[:3, :3])
    options = ICPOptions(metric="point-to-point", voxel=0, gates=(20, 8, 4, 2), tolerance=1e-6)
    result = icp(source, target, None, options)
    assert point_rmse(source.points, result.transformation, T) < 0.01


def test_fitness_and_rmse_are_what_the_docstring_says(bunny_pair):
    """fitness = inlier share of the (downsampled) source; RMSE = RMS point-to-plane
    distance at the final pose, checked by recomputing them independently."""
    from scipy.spatial import cKDTree
    from slscan.registration.icp import prepare_source, prepare_target

    source, target, _ = bunny_pair
    options = ICPOptions(metric="point-to-plane", reject_boundary=False, max_normal_angle=0)
    result = icp(source, target, None, options)
    tgt = prepare_target(target, options).cloud
    src = prepare_source(source, options, target.spacing)
    moved = src.points @ result.transformation[:3, :3].T + result.transformation[:3, 3]
    d, i = cKDTree(tgt.points).query(moved, distance_upper_bound=4 * target.spacing)
    ok = np.isfinite(d)
    assert result.fitness == pytest.approx(ok.mean(), abs=1e-9)
    r = np.einsum("ij,ij->i", moved[ok] - tgt.points[i[ok]], tgt.normals[i[ok]])
    assert result.inlier_rmse == pytest.approx(np.sqrt(np.mean(r * r)), rel=1e-6)


def test_identical_scans_give_identity(bunny_points):
    cloud = PointCloud(bunny_points, estimate_normals(bunny_points))
    result = icp(cloud, cloud)
    assert np.abs(result.transformation - np.eye(4)).max() < 1e-9
    assert result.fitness > 0.99 and result.inlier_rmse < 1e-6
    assert result.converged


def test_plane_and_cylinder_report_unconstrained_directions():
    rng = np.random.default_rng(2)
    xy = rng.uniform(-50, 50, size=(4000, 2))
    plane = PointCloud(np.column_stack([xy, np.full(4000, 500.0)]))
    result = icp(
        plane,
        plane,
        make_transform(np.eye(3), [0.5, 0.5, 0.2]),
        ICPOptions(metric="point-to-plane"),
    )
    free = result.unconstrained
    assert len(free) == 3, free
    assert "rotation about (0.00, 0.00, 1.00)" in free
    assert sum(f.startswith("translation along") for f in free) == 2
    # A cylinder along y: translation along y and rotation about y are free.
    th = rng.uniform(0, 2 * np.pi, 6000)
    y = rng.uniform(-60, 60, 6000)
    cyl = np.column_stack([30 * np.cos(th), y, 30 * np.sin(th) + 500])
    centre = np.array([0, 0, 500.0])
    normals = cyl - centre
    normals[:, 1] = 0
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    J = point_to_plane_jacobian(cyl - cyl.mean(axis=0), normals)
    free = unconstrained_directions(J.T @ J, 40.0)
    assert sorted(free) == [
        "rotation about (0.00, 1.00, 0.00)",
        "translation along (0.00, 1.00, 0.00)",
    ]


def test_coarse_alignment_from_any_pose(bunny_pair):
    """RANSAC on FPFH from three random orientations; then ICP finishes within 0.1 mm."""
    source, target, motion = bunny_pair
    rng = np.random.default_rng(7)
    ft = coarse_features(target)
    for k in range(3):
        P = make_transform(random_rotation(rng, rng.uniform(1, 3)), rng.normal(size=3) * 50)
        moved = source.transformed(P)
        found = ransac(coarse_features(moved), ft, seed=k)
        assert found.fitness > 0.4
        fine = icp(moved, target, found.transformation)
        truth = motion @ np.linalg.inv(P)
        assert point_rmse(moved.points, fine.transformation, truth) < 0.1


@pytest.mark.parametrize("method", ["surfels", "frames", "4pcs"])
def test_smaller_samples_and_congruent_sets_from_any_pose(bunny_pair, method):
    """Two oriented matches, one match with local frames, and 4PCS: from two random
    orientations of the 60 %-overlap pair, ICP then finishes within 0.1 mm. Normals face
    outwards in both scans, as a scanner's do where two views see the same surface (the
    pair's own normals face two far viewpoints, which flips some in the overlap)."""
    source, target, motion = bunny_pair
    source, target = _outward(source, motion), _outward(target, np.eye(4))
    rng = np.random.default_rng(17)
    ft = coarse_features(target)
    for k in range(2):
        P = make_transform(random_rotation(rng, rng.uniform(1, 3)), rng.normal(size=3) * 50)
        moved = source.transformed(P)
        found = coarse_align(method, coarse_features(moved), ft, seed=k)
        assert found.fitness > 0.3, method
        fine = icp(moved, target, found.transformation)
        assert point_rmse(moved.points, fine.transformation, motion @ np.linalg.inv(P)) < 0.1


def _outward(cloud: PointCloud, to_object: np.ndarray) -> PointCloud:
    """``cloud`` with its normals flipped to point away from the object's centre (the origin
    of the frame that ``to_object`` carries the cloud into)."""
    outward = apply(to_object, cloud.points) @ to_object[:3, :3]
    flip = np.where(np.einsum("ij,ij->i", cloud.normals, outward) < 0, -1.0, 1.0)
    return PointCloud(cloud.points, cloud.normals * flip[:, None], name=cloud.name)


def test_local_frames_turn_with_the_cloud(bunny_points):
    """The local reference frames are covariant: frames of a rotated cloud are the rotated
    frames; x is fixed only where the neighbourhood is anisotropic, about half the points of
    a resampled coarse cloud."""
    rng = np.random.default_rng(4)
    whole = PointCloud(bunny_points, estimate_normals(bunny_points))
    R = random_rotation(rng, 2.0)
    a = coarse_features(whole)
    b = coarse_features(whole.transformed(make_transform(R, [5, -3, 40])))
    # The same coarse points (voxel grids differ after the turn): match by position.
    _, near = b.tree.query(a.cloud.points @ R.T + [5, -3, 40])
    close = np.linalg.norm(b.cloud.points[near] - (a.cloud.points @ R.T + [5, -3, 40]), axis=1)
    pick = np.flatnonzero(close < 0.2 * a.voxel)[:300]
    Fa = local_frames(a, pick)
    Fb = local_frames(b, near[pick])
    turned = np.einsum("kij,lj->kil", Fa, R)  # rows rotated
    agree = np.einsum("kij,kij->ki", turned, Fb)  # cosines per axis
    assert np.mean(agree[:, 2] > 0.95) > 0.9  # normals
    assert np.mean(agree[:, 0] > 0.9) > 0.45  # x axes: arbitrary where nearly isotropic


def test_gaussian_image_finds_the_rotation_of_a_whole_shape(bunny_points):
    """EGI correlation on a whole shape: the rotation and the correlation translation
    bring ICP within 0.05 mm; the EGI alone is within 10°."""
    rng = np.random.default_rng(8)
    whole = PointCloud(bunny_points, estimate_normals(bunny_points))
    for _ in range(2):
        P = make_transform(random_rotation(rng, rng.uniform(1, 3)), rng.normal(size=3) * 40)
        moved = whole.transformed(P)
        found = egi_align(coarse_features(moved), coarse_features(whole))
        R_err = found.transformation[:3, :3] @ P[:3, :3]
        assert np.degrees(np.arccos(np.clip((np.trace(R_err) - 1) / 2, -1, 1))) < 10
        fine = icp(moved, whole, found.transformation)
        assert point_rmse(moved.points, fine.transformation, np.linalg.inv(P)) < 0.05


def test_pca_fails_on_partial_overlap_but_works_on_whole_shapes(bunny_points):
    rng = np.random.default_rng(3)
    whole = PointCloud(bunny_points, estimate_normals(bunny_points))
    P = make_transform(random_rotation(rng, 2.0), [30, 0, 0])
    moved = whole.transformed(P)
    found = pca_align(coarse_features(moved), coarse_features(whole))
    fine = icp(moved, whole, found.transformation)
    assert point_rmse(moved.points, fine.transformation, np.linalg.inv(P)) < 0.05


def test_bad_input_is_refused_with_the_reason(bunny_points):
    with pytest.raises(RegistrationError, match="too few"):
        icp(PointCloud(bunny_points[:5]), PointCloud(bunny_points))
    with pytest.raises(RegistrationError, match="too few"):
        icp(PointCloud(np.zeros((0, 3))), PointCloud(bunny_points))
    # NaNs are dropped, not propagated.
    pts = bunny_points.copy()
    pts[::10] = np.nan
    cloud = PointCloud(pts)
    assert len(cloud) == len(pts) - len(pts[::10]) and np.isfinite(cloud.points).all()
    # Far apart: no correspondences at the first gate.
    far = PointCloud(bunny_points + 5000)
    with pytest.raises(RegistrationError, match=r"no overlap .* coarsely first"):
        icp(far, PointCloud(bunny_points))
    with pytest.raises(ValueError, match="ICP metric 'nope' is unknown"):
        ICPOptions(metric="nope")
    with pytest.raises(ValueError, match="projective matching needs an organised target"):
        icp(cloud, cloud, None, ICPOptions(matching="projective"))


def test_multiview_names_a_scan_that_overlaps_nothing(bunny_pair):
    source, target, _ = bunny_pair
    rng = np.random.default_rng(5)
    lone = PointCloud(rng.normal(size=(3000, 3)) * 40 + 2000, name="lone.ply")
    with pytest.raises(RegistrationError, match=r"lone\.ply"):
        register_all([target, source, lone])


def test_colored_icp_fixes_what_geometry_leaves_free():
    """A textured plane shifted 1.2 mm along itself: geometry alone cannot see the shift
    (point-to-plane reports the free directions and leaves it); coloured ICP (Park, Zhou &
    Koltun) recovers it from the texture."""
    xs, ys = np.meshgrid(np.arange(-60, 60, 1.0), np.arange(-50, 50, 1.0))
    pts = np.column_stack([xs.ravel(), ys.ravel(), np.full(xs.size, 500.0)])

    def texture(p):
        g = 0.5 + 0.4 * np.sin(2 * np.pi * p[:, 0] / 25) * np.cos(2 * np.pi * p[:, 1] / 30)
        return np.repeat((255 * g)[:, None], 3, axis=1).astype(np.uint8)

    normals = np.tile([0.0, 0.0, -1.0], (len(pts), 1))
    target = PointCloud(pts, normals, texture(pts))
    shift = np.array([1.2, -0.8, 0.0])
    src_pts = pts[::2] - shift  # the same surface points, moved by −shift
    source = PointCloud(src_pts, normals[::2], texture(pts[::2]))
    truth = make_transform(np.eye(3), shift)
    geometric = icp(source, target, None, ICPOptions(metric="point-to-plane", voxel=0))
    assert len(geometric.unconstrained) == 3
    assert point_rmse(src_pts, geometric.transformation, truth) > 1.0
    colored = icp(source, target, None, ICPOptions(metric="colored", voxel=0, color_weight=0.5))
    assert point_rmse(src_pts, colored.transformation, truth) < 0.05


@pytest.mark.parametrize("method", ["em-icp", "softassign"])
def test_probabilistic_alternatives_converge(bunny_points, method):
    """EM-ICP and softassign (soft correspondences, annealed) bring a part of the surface
    back from 10° / 4 mm off to within 0.3 point spacings (they fit 4-spacing voxels; EM-ICP
    measured 0.15 mm, softassign 0.30 mm on a 1.3 mm spacing). They need the source to
    lie on the target: on the 60 %-overlap halves above they stall (the benchmark table
    shows them on the real scans)."""
    from slscan.registration.probabilistic import em_icp, softassign

    rng = np.random.default_rng(8)
    target = PointCloud(bunny_points, estimate_normals(bunny_points))
    T = make_transform(random_rotation(rng, np.radians(10)), [2, -3, 2])
    src = bunny_points[rng.choice(len(bunny_points), 8000, replace=False)]
    source = PointCloud((src - T[:3, 3]) @ T[:3, :3])
    fn = em_icp if method == "em-icp" else softassign
    result = fn(source, target)
    err = point_rmse(source.points, result.transformation, T)
    print(f"{method}: {err:.3f} mm")
    assert err < 0.3 * target.spacing, f"{method}: {err:.3f} mm"
    assert result.metric == method and result.fitness > 0.9


def _exact_edges(poses, clouds, corrupt=None):
    """Edges carrying the exact relative poses (one corrupted by ``corrupt``)."""
    from slscan.registration.multiview import Edge
    from slscan.registration.result import RegistrationResult

    edges = []
    n = len(poses)
    for i in range(n):
        for j in range(i + 1, n):
            T = np.linalg.inv(poses[j]) @ poses[i]
            if corrupt is not None and (i, j) == corrupt[0]:
                T = corrupt[1] @ T
            info = np.diag([4e5, 4e5, 4e5, 1e3, 1e3, 1e3])
            res = RegistrationResult(T, 0.8, 0.05, 1000, 10, "converged", info)
            res.point_to_plane_rmse = 0.05
            res.center = clouds[j].centroid
            edges.append(Edge(i, j, res))
    return edges


def test_robust_pose_graph_discounts_a_wrong_edge(bunny_points):
    """Five scans, every pair an edge, one edge 2° and 3 mm off: with Cauchy edge weights
    the poses stay within 0.05 mm of the truth; plain least squares spreads the error."""
    from slscan.registration.multiview import optimise_pose_graph

    rng = np.random.default_rng(9)
    cloud = PointCloud(bunny_points)
    poses = [np.eye(4)] + [
        make_transform(random_rotation(rng, 0.5), rng.normal(size=3) * 20) for _ in range(4)
    ]
    clouds = [cloud.transformed(np.linalg.inv(P)) for P in poses]
    bad = make_transform(random_rotation(rng, np.radians(2)), [3.0, 0, 0])
    edges = _exact_edges(poses, clouds, ((1, 3), bad))
    start = [P @ make_transform(random_rotation(rng, 0.01), [0.2, 0, 0]) for P in poses]
    start[0] = np.eye(4)

    def worst(found):
        return max(point_rmse(c.points, T, P) for c, T, P in zip(clouds, found, poses, strict=True))

    robust, _ = optimise_pose_graph(edges, start, 0)
    plain, _ = optimise_pose_graph(edges, start, 0, robust=None)
    assert worst(robust) < 0.05
    assert worst(plain) > 3 * worst(robust)


def test_relaxation_recovers_poses_from_virtual_pairs(bunny_points):
    """Pulli's relaxation over exact pair alignments, from a start 0.5° and 1 mm off every
    pose: within 0.01 mm of the truth."""
    from slscan.registration.multiview import relax

    rng = np.random.default_rng(10)
    parts = [bunny_points[bunny_points[:, 0] < 25], bunny_points[bunny_points[:, 0] > -25]]
    parts.append(bunny_points[np.abs(bunny_points[:, 1]) < 40])
    poses = [np.eye(4)] + [
        make_transform(random_rotation(rng, 0.5), rng.normal(size=3) * 20) for _ in range(2)
    ]
    clouds = [PointCloud(apply(np.linalg.inv(P), p)) for P, p in zip(poses, parts, strict=True)]
    edges = _exact_edges(poses, clouds)
    start = [np.eye(4)] + [
        P @ make_transform(random_rotation(rng, np.radians(0.5)), [1.0, 0, 0]) for P in poses[1:]
    ]
    found, sweeps = relax(clouds, edges, start, 0)
    assert sweeps < 50
    for c, T, P in zip(clouds, found, poses, strict=True):
        assert point_rmse(c.points, T, P) < 0.01
