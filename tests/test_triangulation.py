"""Lens model, triangulation against ground truth, range maps, meshes and PLY files."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from conftest import small_rig
from slscan.decode import Correspondence
from slscan.simulate import Scene, VirtualRig
from slscan.triangulate import (
    Device,
    RangeMap,
    Rig,
    TriangulationError,
    default_rig,
    read_ply,
    triangulate_ray_plane,
    triangulate_ray_ray,
    write_ply,
)
from slscan.triangulate.lens import distort, pixel_grid, project, undistort
from slscan.triangulate.outliers import flying_pixels, reject_outliers
from slscan.triangulate.triangulation import triangulate_optimal

DIST_CAM = np.array([-0.12, 0.08, 0.0005, -0.0003, -0.01])
DIST_PROJ = np.array([0.05, -0.02, -0.0004, 0.0002, 0.0])


def _distorted_rig() -> Rig:
    rig = small_rig(0.25)
    cam = Device(rig.camera.K, DIST_CAM, rig.camera.size)
    proj = Device(rig.projector.K, DIST_PROJ, rig.projector.size)
    return Rig(cam, proj, rig.R, rig.t)


def test_projection_matches_opencv():
    rig = _distorted_rig()
    rng = np.random.default_rng(0)
    pts = rng.uniform([-80, -60, 400], [80, 60, 600], (500, 3))
    ours = project(pts @ rig.R.T + rig.t, rig.projector)
    rvec = cv2.Rodrigues(rig.R)[0]
    cv, _ = cv2.projectPoints(pts, rvec, rig.t, rig.projector.K, rig.projector.dist)
    np.testing.assert_allclose(ours, cv.reshape(-1, 2), atol=1e-6)


def test_undistort_inverts_distort_beyond_opencv_precision():
    rng = np.random.default_rng(1)
    xy = rng.uniform(-0.3, 0.3, (1000, 2))
    back = undistort(distort(xy, DIST_CAM), DIST_CAM)
    assert np.abs(back - xy).max() < 1e-12


def _synthetic_correspondence(rig: Rig, points: np.ndarray) -> Correspondence:
    uv = project(points @ rig.R.T + rig.t, rig.projector)
    mask = np.ones(points.shape[:2], bool)
    return Correspondence(uv[..., 0], uv[..., 1], mask, np.ones(points.shape[:2], np.float32))


def _surface_points(rig: Rig) -> np.ndarray:
    """3-D points seen by each (distorted) camera pixel on a wavy surface z = f(x, y)."""
    from slscan.triangulate.lens import camera_rays

    rays = camera_rays(rig.camera)
    # Intersect z = 500 + 20 sin(x/30): solve per ray by fixed-point iteration.
    s = 500 / rays[..., 2]
    for _ in range(50):
        p = s[..., None] * rays
        s = (500 + 20 * np.sin(p[..., 0] / 30)) / rays[..., 2]
    return s[..., None] * rays


@pytest.mark.parametrize("distorted", [False, True], ids=["pinhole", "k1-both-devices"])
def test_triangulating_exact_correspondences_is_exact(distorted):
    rig = _distorted_rig() if distorted else small_rig(0.25)
    truth = _surface_points(rig)
    corr = _synthetic_correspondence(rig, truth)
    for pts in (
        triangulate_optimal(rig, corr.u, corr.v, corr.mask)[0],
        triangulate_ray_ray(rig, corr.u, corr.v, corr.mask),
        triangulate_ray_plane(rig, corr.u, corr.mask),
    ):
        err = np.linalg.norm(pts - truth, axis=-1)
        assert np.nanmax(err) < 1e-3
        assert np.isfinite(err).all()


def test_triangulating_ground_truth_correspondences_of_a_render():
    """Ground-truth (u, v) of a Mitsuba-rendered bunny triangulate back onto the ground-truth
    points within 0.001 mm, by ray-ray and by ray-plane."""
    from test_simulator import BUNNY_GREY

    rig = small_rig(0.25)
    gt = VirtualRig(BUNNY_GREY, rig).ground_truth()
    lit = gt.lit_mask
    for pts in (triangulate_ray_ray(rig, gt.u, gt.v, lit), triangulate_ray_plane(rig, gt.u, lit)):
        err = np.linalg.norm(pts - gt.points, axis=-1)[lit]
        assert np.all(np.isfinite(err))
        assert err.max() < 1e-3


def test_triangulation_errors():
    rig = small_rig(0.25)
    empty = np.zeros((256, 320), bool)
    nan = np.full((256, 320), np.nan)
    with pytest.raises(TriangulationError, match="no valid correspondences"):
        triangulate_ray_ray(rig, nan, nan, empty)
    with pytest.raises(TriangulationError, match="320x256"):
        triangulate_ray_plane(rig, np.zeros((10, 10)), np.ones((10, 10), bool))
    same_place = Rig(rig.camera, rig.projector, np.eye(3), np.zeros(3))
    with pytest.raises(TriangulationError, match="baseline"):
        triangulate_ray_plane(same_place, np.zeros((256, 320)), ~empty)


def _box_on_plane_rangemap() -> tuple[RangeMap, np.ndarray]:
    rig = small_rig(0.25)
    scene = Scene.from_dict(
        {
            "objects": [
                {
                    "shape": "plane",
                    "point": [0, 0, 600],
                    "normal": [0, 0, -1],
                    "size": [2000, 2000],
                },
                {"shape": "box", "center": [0, 0, 480], "size": [60, 60, 40]},
            ]
        }
    )
    gt = VirtualRig(scene, rig).ground_truth()
    corr = Correspondence(gt.u, gt.v, gt.lit_mask, gt.lit_mask.astype(np.float32))
    return RangeMap.from_correspondence(rig, corr), gt.depth


def test_mesh_does_not_bridge_depth_discontinuities_and_normals_face_camera():
    rm, _ = _box_on_plane_rangemap()
    faces = rm.faces()
    assert len(faces) > 0.8 * 2 * rm.count
    z = rm.depth.ravel()[faces]
    # The box front (z = 460) and the board (z = 600) are never joined by a triangle.
    assert np.all(np.ptp(z, axis=1) < 5.0)
    n = rm.normals[rm.mask & (np.abs(rm.depth - 600) < 1e-6)]
    n = n[np.all(np.isfinite(n), axis=1)]
    np.testing.assert_allclose(np.median(n, axis=0), [0, 0, -1], atol=1e-6)
    assert np.mean(n[:, 2] < -0.999) > 0.99
    # Triangles wind counter-clockwise as seen by the camera: normals towards it.
    p = rm.points.reshape(-1, 3)[faces]
    fn = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    assert np.all(np.einsum("ij,ij->i", fn, p[:, 0]) < 0)


def test_ply_files_open_in_pymeshlab(tmp_path):
    import pymeshlab

    rm, _ = _box_on_plane_rangemap()
    cloud, mesh = tmp_path / "cloud.ply", tmp_path / "mesh.ply"
    rm.save_ply(cloud)
    rm.save_ply(mesh, mesh=True)
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(cloud))
    assert ms.current_mesh().vertex_number() == rm.count
    assert ms.current_mesh().has_vertex_color()
    ms.load_new_mesh(str(mesh))
    assert ms.current_mesh().face_number() == len(rm.faces())
    verts = ms.current_mesh().vertex_matrix()
    np.testing.assert_allclose(verts, rm.points[rm.mask], atol=1e-4)


def test_ply_round_trip_binary_and_ascii(tmp_path):
    rng = np.random.default_rng(2)
    pts = rng.normal(size=(50, 3))
    nrm = rng.normal(size=(50, 3))
    col = rng.integers(0, 255, (50, 3)).astype(np.uint8)
    faces = rng.integers(0, 50, (20, 3))
    path = tmp_path / "a.ply"
    write_ply(path, pts, nrm, col, {"confidence": np.arange(50.0)}, faces)
    back = read_ply(path)
    np.testing.assert_allclose(back.points, pts, atol=1e-6)
    np.testing.assert_allclose(back.normals, nrm, atol=1e-6)
    assert np.array_equal(back.colors, col) and np.array_equal(back.faces, faces)
    assert np.array_equal(back.scalars["confidence"], np.arange(50.0))
    ascii_path = tmp_path / "b.ply"
    ascii_path.write_text(
        "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\n"
        "property float y\nproperty float z\nend_header\n1 2 3\n4 5 6\n"
    )
    np.testing.assert_allclose(read_ply(ascii_path).points, [[1, 2, 3], [4, 5, 6]])


def test_default_rig_pixel_grid_helper():
    rig = default_rig()
    grid = pixel_grid(*rig.camera.size)
    assert grid.shape == (1024, 1280, 2) and grid[3, 7].tolist() == [7.0, 3.0]


def test_optimal_triangulation_weighs_by_the_decoders_sigma():
    """Projector rows far noisier than columns (σ_v = 10 σ_u, as with a codec that encodes
    rows coarsely): the reprojection-optimal point keeps to the camera pixel's ray where the
    midpoint moves half-way to the noisy projector ray, so its 3-D error is smaller; and its
    predicted depth σ matches the actual scatter. Distorted rig, so the Gauss–Newton meets
    distortion."""
    rig = _distorted_rig()
    truth = _surface_points(rig)
    corr = _synthetic_correspondence(rig, truth)
    rng = np.random.default_rng(5)
    su, sv = 0.05, 0.5
    u = corr.u + rng.normal(0, su, corr.u.shape)
    v = corr.v + rng.normal(0, sv, corr.v.shape)
    sigma_u, sigma_v = np.full(u.shape, su), np.full(v.shape, sv)
    optimal, sigma = triangulate_optimal(rig, u, v, corr.mask, sigma_u, sigma_v, sigma_floor=0)
    midpoint = triangulate_ray_ray(rig, u, v, corr.mask)
    rays = truth / np.linalg.norm(truth, axis=-1, keepdims=True)
    err_opt = np.sum((optimal - truth) * rays, axis=-1)
    err_mid = np.sum((midpoint - truth) * rays, axis=-1)
    rms_opt, rms_mid = np.sqrt(np.mean(err_opt**2)), np.sqrt(np.mean(err_mid**2))
    full_opt = np.sqrt(np.mean(np.sum((optimal - truth) ** 2, axis=-1)))
    full_mid = np.sqrt(np.mean(np.sum((midpoint - truth) ** 2, axis=-1)))
    print(
        f"depth RMS: optimal {rms_opt:.4f} mm, midpoint {rms_mid:.4f} mm; 3-D RMS: optimal "
        f"{full_opt:.4f} mm, midpoint {full_mid:.4f} mm"
    )
    assert rms_opt <= rms_mid and full_opt < 0.7 * full_mid
    ratio = rms_opt / np.sqrt(np.mean(sigma**2))
    print(f"actual / predicted depth RMS {ratio:.4f} over {sigma.size} points")
    # The predicted σ is calibrated: measured 0.9941 over 81 920 points, whose sampling error is
    # 1/√(2N) ≈ 0.3 %; asserted within 1 %, with the error's mean (a bias) apart.
    assert abs(ratio - 1) < 0.01
    assert abs(np.mean(err_opt)) < 0.05 * rms_opt


def test_flying_pixels_and_isolated_points_are_rejected():
    """A step from 500 to 600 mm with a column of mixed pixels between (points halfway, as a
    pixel straddling the edge triangulates) and scattered single points on an empty area."""
    H, W, f = 60, 80, 2600.0
    ys, xs = np.mgrid[0:H, 0:W].astype(float)
    z = np.where(xs < 40, 500.0, 600.0)
    z[:, 40] = 550.0  # the flying column
    pts = np.stack([(xs - 40) * z / f, (ys - 30) * z / f, z], axis=-1)
    mask = np.ones((H, W), bool)
    mask[:, 60:] = False
    specks = [(5, 65), (20, 70), (40, 75), (50, 62)]
    for y, x in specks:
        mask[y, x] = True
    mask[30:33, 66:69] = True  # a 9-pixel island
    fly = flying_pixels(pts, mask, f)
    assert fly[:, 40].all() and fly.sum() == H
    keep = reject_outliers(pts, mask, f, min_component=20)
    assert not keep[:, 40].any()
    assert not any(keep[y, x] for y, x in specks) and not keep[30:33, 66:69].any()
    good = mask.copy()
    good[:, 40] = False
    good[:, 60:] = False
    assert keep[good].all()  # both surfaces kept whole, edges included


def test_range_map_rejection_and_sigma_in_ply(tmp_path):
    rig = small_rig(0.25)
    truth = _surface_points(rig)
    corr = _synthetic_correspondence(rig, truth)
    corr.sigma_u = np.full(corr.u.shape, 0.1, np.float32)
    corr.sigma_v = np.full(corr.u.shape, 0.1, np.float32)
    rm = RangeMap.from_correspondence(rig, corr)
    assert rm.rejected is not None and rm.rejected.sum() == 0  # a smooth surface loses nothing
    assert np.all(np.isfinite(rm.sigma[rm.mask])) and 0.001 < np.nanmedian(rm.sigma) < 0.2
    rm.save_ply(tmp_path / "s.ply")
    ply = read_ply(tmp_path / "s.ply")
    assert set(ply.scalars) >= {"confidence", "sigma"}
    np.testing.assert_allclose(ply.scalars["sigma"], rm.sigma[rm.mask], rtol=1e-6)
    # An independent reader: pymeshlab (MeshLab's loader) gets the confidence as the vertex
    # quality, value for value, in slscan's vertex order.
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(tmp_path / "s.ply"))
    m = ms.current_mesh()
    np.testing.assert_allclose(m.vertex_matrix(), rm.points[rm.mask], atol=1e-4)
    np.testing.assert_allclose(m.vertex_scalar_array(), rm.confidence[rm.mask], rtol=1e-6)
    # pymeshlab skips the other float properties: the file read here by its header alone,
    # as any PLY reader does, holds sigma value for value.
    vertex = _read_binary_ply_vertices(tmp_path / "s.ply")
    np.testing.assert_allclose(vertex["sigma"], rm.sigma[rm.mask], rtol=1e-6)
    np.testing.assert_allclose(vertex["z"], rm.points[rm.mask][:, 2], rtol=1e-6)
    plane = RangeMap.from_correspondence(rig, corr, method="ray-plane")
    assert 0.5 < np.nanmedian(plane.sigma) / np.nanmedian(rm.sigma) < 3
    with pytest.raises(ValueError, match="unknown triangulation method"):
        RangeMap.from_correspondence(rig, corr, method="best")


def test_optimal_triangulation_is_no_worse_than_midpoint_on_a_render():
    """Sub-pixel Gray code through an ideal pixelated projector: its σ models noise only, so
    without the σ floor the weighting would be misled (depth scatter 2× the midpoint's)."""
    from conftest import roi_rig
    from slscan.decode import GrayCode
    from slscan.simulate import sphere_scene

    rig = roi_rig(200, 200)
    vr = VirtualRig(sphere_scene(), rig)
    gt = vr.ground_truth()
    codec = GrayCode(*rig.projector.size)
    corr = codec.decode(vr.capture(codec.patterns()))
    sel = corr.mask & gt.lit_mask & ~gt.mixed_mask
    optimal, _ = triangulate_optimal(rig, corr.u, corr.v, corr.mask, corr.sigma_u, corr.sigma_v)
    midpoint = triangulate_ray_ray(rig, corr.u, corr.v, corr.mask)
    e_opt = np.std((optimal[..., 2] - gt.depth)[sel])
    e_mid = np.std((midpoint[..., 2] - gt.depth)[sel])
    print(f"depth scatter: optimal {e_opt:.4f} mm, midpoint {e_mid:.4f} mm")
    assert e_opt <= 1.05 * e_mid


def _read_binary_ply_vertices(path) -> np.ndarray:
    """The vertex element of a binary little-endian PLY, by its header (independent of
    slscan's reader): a structured array with one field per property."""
    types = {"float": "<f4", "double": "<f8", "uchar": "u1", "int": "<i4", "uint": "<u4"}
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    assert header[1] == "format binary_little_endian 1.0"
    fields, count, in_vertex = [], 0, False
    for line in header:
        words = line.split()
        if words[0] == "element":
            in_vertex = words[1] == "vertex"
            count = int(words[2]) if in_vertex else count
        elif words[0] == "property" and in_vertex:
            fields.append((words[2], types[words[1]]))
    return np.frombuffer(data, dtype=np.dtype(fields), count=count, offset=end)


def test_camera_rays_kept_only_outside_camera_rays_not_kept():
    """The camera's rays are kept for the next triangulation, except within
    :func:`camera_rays_not_kept` (a single triangulation: they go when it is done); the same
    rays either way."""
    from slscan.triangulate import lens

    camera = small_rig(0.1).camera
    lens._RAY_CACHE.clear()
    with lens.camera_rays_not_kept():
        fresh = lens.cached_camera_rays(camera)
        assert not lens._RAY_CACHE
    kept = lens.cached_camera_rays(camera)
    assert len(lens._RAY_CACHE) == 1 and lens.cached_camera_rays(camera) is kept
    np.testing.assert_array_equal(fresh, kept)
    np.testing.assert_allclose(np.linalg.norm(kept, axis=-1), 1.0, rtol=0, atol=1e-12)
