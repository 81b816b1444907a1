"""Merging aligned scans into one model, checked against the simulator's exact mesh:
point fusion, TSDF, VCG and Poisson; scan-to-model end to end; mesh topology; bad input."""

from __future__ import annotations

import json
import subprocess
import sys
import warnings

import numpy as np
import pytest
from conftest import BUNNY_SCENE
from slscan.pipeline.model_evaluation import score_model, seen_truth
from slscan.registration.merge import MergeOptions, merge_scans
from slscan.registration.mesh import Mesh, topology
from slscan.registration.meshing import clean_mesh, distances_to_mesh, subdivide
from slscan.registration.pointcloud import PointCloud, RegistrationError
from slscan.registration.poses import load_poses
from slscan.simulate.ground_truth import GroundTruth
from slscan.simulate.scene import Scene
from slscan.simulate.truth_mesh import scene_mesh
from slscan.triangulate.rangemap import RangeMap


@pytest.fixture(scope="module")
def aligned(turntable):
    """The turntable's range maps, their true poses, the true mesh and the seen surface."""
    out, scans = turntable
    names = [p.stem for p in scans]
    maps = [RangeMap.load_npz(p) for p in scans]
    true = load_poses(out / "views" / "true_poses.json")
    poses = [true[n] for n in names]
    truths = [GroundTruth.load(out / "views" / n / "ground_truth.npz") for n in names]
    V, F = scene_mesh(Scene.from_dict(BUNNY_SCENE))
    return maps, poses, Mesh(V, F), seen_truth(truths), names


def test_tsdf_model_matches_the_true_mesh(aligned):
    """Sparse TSDF + marching cubes at one point spacing (0.4 mm): both-way distance to the
    true mesh mean ≤ 0.05 mm, 95th pct ≤ 0.15 mm, ≥ 95 % of the seen surface covered
    (measured: 0.022, 0.022 mm, 98.9 %)."""
    maps, poses, truth, seen, names = aligned
    result = merge_scans(maps, poses, MergeOptions(method="tsdf"), names)
    score = score_model(result.mesh, truth, seen)
    print(score)
    assert score.mean <= 0.05 and score.p95 <= 0.15 and score.coverage >= 0.95
    assert result.report.removed > 0  # the flecks of noise were found and removed
    assert topology(result.mesh).components == 1


def test_point_fusion_compresses_and_stays_on_the_surface(aligned):
    """Projective point fusion: every fused point within 0.03 mm of the truth on average,
    more than twice fewer points than offered, the unconfirmed ones dropped, ≥ 95 % of the
    seen surface within 0.5 mm of a fused point."""
    maps, poses, truth, seen, names = aligned
    result = merge_scans(maps, poses, MergeOptions(method="fusion"), names)
    fused = result.points
    assert fused is not None and result.mesh is None
    assert fused.compression > 2.0 and fused.dropped > 0
    assert np.all(fused.views >= 2)
    score = score_model(fused.points, truth, seen)
    assert score.to_truth_mean <= 0.03 and score.coverage >= 0.95


def test_poisson_is_watertight_and_follows_the_scans(aligned):
    """Screened Poisson from the fused points: one closed piece (the unseen base filled),
    the seen surface within 0.05 mm of it on average."""
    maps, poses, truth, seen, names = aligned
    result = merge_scans(maps, poses, MergeOptions(method="poisson"), names)
    assert result.report.watertight and topology(result.mesh).components == 1
    assert result.mesh.colors is not None  # the scans' texture carried through
    score = score_model(result.mesh, truth, seen)
    assert score.from_truth_mean <= 0.05 and score.coverage >= 0.99


def test_vcg_peer_merges_every_view(aligned):
    """MeshLab's VCG merge (the peer of the TSDF) covers every view, not only the last."""
    maps, poses, truth, seen, names = aligned
    result = merge_scans(maps, poses, MergeOptions(method="vcg", voxel=2.0), names)
    score = score_model(result.mesh, truth, seen)
    assert score.coverage >= 0.95 and score.mean <= 0.1


def test_scan_to_model_command(turntable, tmp_path):
    """`slscan scan-to-model` on the capture folders: it starts from the turntable angles in
    the manifests, reads no ground truth, and writes a model that meets the accuracy targets
    in the first view's frame, plus the range maps, poses.json and a MeshLab project."""
    out, _ = turntable
    folders = sorted(str(p) for p in (out / "views").glob("view_*"))
    model = tmp_path / "bunny.ply"
    cli = [sys.executable, "-m", "slscan.pipeline.cli", "scan-to-model"]
    run = subprocess.run(
        [*cli, *folders, "--out", str(model)],
        capture_output=True,
        text=True,
    )
    assert run.returncode == 0, run.stderr
    assert "turntable angles" in run.stdout
    work = tmp_path / "bunny_scans"
    assert (work / "scans.mlp").is_file() and (work / "view_03.npz").is_file()
    poses = json.loads((work / "poses.json").read_text())["poses"]
    true = load_poses(out / "views" / "true_poses.json")
    for name, T in poses.items():
        E = np.linalg.inv(true[name.removesuffix(".npz")]) @ np.asarray(T)
        assert np.degrees(np.arccos(min(1.0, (np.trace(E[:3, :3]) - 1) / 2))) < 0.05
    mesh = Mesh.load(model)
    truths = [GroundTruth.load(f"{f}/ground_truth.npz") for f in folders]
    V, F = scene_mesh(Scene.from_dict(BUNNY_SCENE))
    score = score_model(mesh, Mesh(V, F), seen_truth(truths))
    assert score.mean <= 0.05 and score.p95 <= 0.15 and score.coverage >= 0.95


def test_merge_command_refuses_bad_input(turntable, tmp_path):
    """Poses missing for a scan (named), a TSDF of point clouds, a volume too large for the
    memory allowed (with a voxel size that fits), a model that is not PLY: one error line."""
    out, scans = turntable
    poses = out / "views" / "true_poses.json"
    true = load_poses(poses)
    keyed = tmp_path / "poses.json"
    entries = {f"{n}.npz": T.tolist() for n, T in true.items() if n != "view_05"}
    keyed.write_text(json.dumps({"poses": entries}))

    def run(*args):
        return subprocess.run(
            [sys.executable, "-m", "slscan.pipeline.cli", "merge", *map(str, args)],
            capture_output=True,
            text=True,
        )

    r = run(*scans, "--poses", keyed, "--out", tmp_path / "m.ply")
    assert r.returncode == 2 and "no pose for view_05.npz" in r.stderr
    assert "Traceback" not in r.stderr
    few = scans[:2]
    r = run(*few, "--poses", keyed, "--out", tmp_path / "m.obj")
    assert r.returncode == 2 and "written as PLY" in r.stderr
    r = run(*few, "--poses", keyed, "--out", tmp_path / "m.ply", "--max-memory", "0.001")
    assert r.returncode == 2 and "use a voxel of at least" in r.stderr
    assert not (tmp_path / "m.ply").exists()
    ply = tmp_path / "view_00.ply"
    RangeMap.load_npz(scans[0]).save_ply(ply)
    entries["view_00.ply"] = entries["view_00.npz"]
    keyed.write_text(json.dumps({"poses": entries}))
    r = run(ply, scans[1], "--poses", keyed, "--out", tmp_path / "m.ply")
    assert r.returncode == 2 and "needs range maps" in r.stderr and "view_00.ply" in r.stderr


def test_merge_warns_about_units_and_scans_that_overlap_nothing(aligned):
    maps, poses, _, _, _ = aligned
    cloud = PointCloud.from_rangemap(maps[1])
    in_metres = PointCloud(cloud.points / 1000, cloud.normals, name="in metres")
    far = poses[2].copy()
    far[:3, 3] += 5000
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        merge_scans(
            [PointCloud.from_rangemap(maps[0]), in_metres, PointCloud.from_rangemap(maps[2])],
            [poses[0], poses[1], far],
            MergeOptions(method="fusion", min_views=1),
            ["a", "in metres", "far"],
        )
    text = " ".join(str(w.message) for w in caught)
    assert "different length units" in text and "far overlaps none" in text
    with pytest.raises(RegistrationError, match="empty"):
        merge_scans([PointCloud(np.zeros((3, 3)))], [np.eye(4)], MergeOptions(method="fusion"))
    with pytest.raises(RegistrationError, match="2 scans but 1 poses"):
        merge_scans(maps[:2], poses[:1])


def _cube() -> Mesh:
    V = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    F = [t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))]
    return Mesh(V, np.array(F))


def test_topology_counts_pieces_holes_and_watertightness():
    cube = _cube()
    t = topology(cube)
    assert t.watertight and t.components == 1 and t.holes == 0
    opened = Mesh(cube.vertices, cube.faces[2:])
    t = topology(opened)
    assert not t.watertight and t.holes == 1 and t.boundary_edges == 4
    V, F = cube.vertices, cube.faces
    two = Mesh(np.vstack([V, V + 5]), np.vstack([F, F + 8]))
    assert topology(two).components == 2
    fine = subdivide(subdivide(cube))
    assert len(fine.faces) == 16 * 12 and topology(fine).watertight
    small, report = clean_mesh(subdivide(fine), target_faces=100)
    assert topology(small).watertight
    assert report.faces <= 110 and report.watertight


def test_point_to_mesh_distances_are_exact():
    """Against a cube's faces: inside the face's extent the plane distance, outside the
    distance to the nearest edge or corner."""
    cube = _cube()
    pts = np.array([[0.5, 0.5, 1.3], [0.5, 0.5, 0.5], [1.3, 1.4, 0.5], [2, 2, 2]])
    d = distances_to_mesh(pts, cube)
    assert np.allclose(d, [0.3, 0.5, 0.5, np.sqrt(3)])
