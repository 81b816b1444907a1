"""``slscan register`` and the simulated turntable: poses read back by the tools users open
them with, exact simulated poses recovered, projective ICP, and bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
from conftest import BUNNY_SCENE
from slscan.registration import ICPOptions, PointCloud, icp
from slscan.registration.multiview import register_all
from slscan.registration.poses import load_poses, relative_pose_error, save_poses
from slscan.triangulate.rangemap import RangeMap


def run_cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "slscan.pipeline.cli", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
    )


def test_turntable_poses_are_recovered(turntable):
    """Every registered pose within 0.02° and 0.12 mm of the simulator's exact pose (the
    translation error is taken at the camera, 500 mm from the object, where 0.01° is
    0.09 mm). Over ICP seeds 0–7 the worst pose was 0.005–0.010° and 0.016–0.092 mm off."""
    out, scans = turntable
    truth = load_poses(out / "views" / "true_poses.json")
    assert np.allclose(truth["view_00"], np.eye(4))
    clouds = [PointCloud.load(p) for p in scans]
    result = register_all(clouds)
    worst_deg = worst_mm = 0.0
    for path, T in zip(scans, result.poses, strict=True):
        deg, mm = relative_pose_error(T, truth[path.stem])
        worst_deg, worst_mm = max(worst_deg, deg), max(worst_mm, mm)
    print(f"turntable: worst {worst_deg:.4f} deg, {worst_mm:.4f} mm")
    assert worst_deg < 0.02 and worst_mm < 0.12


def test_projective_icp_matches_kdtree(turntable):
    """Projective association on the organised target reaches the k-d tree's pose from a
    start 3° and 3 mm off (the speed comparison is in benchmarks/bench_registration.py).

    Each run's sampled points move its result by more than the method does: over ICP seeds
    0–3 the k-d tree ended 0.017–0.030° and 0.14–0.25 mm (at the camera, 500 mm from the
    object) from the true pose, projective matching 0.008–0.014° and 0.04–0.08 mm; so each is
    held to 0.04° and 0.35 mm, and the projective pose to the k-d tree's error + 0.005°, for
    two seeds."""
    from slscan.registration.transforms import make_transform, rotation_from_vector

    out, scans = turntable
    truth = load_poses(out / "views" / "true_poses.json")
    a, b = PointCloud.load(scans[1]), PointCloud.load(scans[0])
    ref = np.linalg.inv(truth["view_00"]) @ truth["view_01"]
    start = ref @ make_transform(rotation_from_vector(np.radians([2.0, 2.0, 1.0])), [2, 2, 1])
    for seed in (0, 1):
        errors = []
        for matching in ("kdtree", "projective"):
            options = ICPOptions(metric="point-to-plane", matching=matching, seed=seed)
            r = icp(a, b, start, options)
            deg, mm = relative_pose_error(r.transformation, ref)
            assert r.converged and deg < 0.04 and mm < 0.35, (matching, seed, r.summary(), deg, mm)
            errors.append(deg)
        assert errors[1] <= errors[0] + 0.005, (seed, errors)


def test_rangemap_npz_round_trip(turntable):
    out, scans = turntable
    rm = RangeMap.load_npz(scans[0])
    rm.save_npz(out / "copy.npz")
    again = RangeMap.load_npz(out / "copy.npz")
    assert again.camera.size == rm.camera.size and np.array_equal(again.camera.K, rm.camera.K)
    assert np.array_equal(again.mask, rm.mask)
    assert np.allclose(again.points[again.mask], rm.points[rm.mask])


def test_register_cli_writes_poses_and_meshlab_project(turntable, tmp_path):
    import pymeshlab

    out, scans = turntable
    sub = [str(p) for p in scans[:3]]
    r = run_cli("register", *sub, "--out", str(tmp_path / "poses.json"))
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    poses = load_poses(tmp_path / "poses.json")
    truth = load_poses(out / "views" / "true_poses.json")
    for name, T in poses.items():
        deg, mm = relative_pose_error(T, truth[Path(name).stem])
        assert deg < 0.05 and mm < 0.1
    data = json.loads((tmp_path / "poses.json").read_text())
    assert data["anchor"] == "view_00.npz" and len(data["edges"]) == 3
    # MeshLab opens the project (range maps exported as PLY beside it) with the same matrices.
    ms = pymeshlab.MeshSet()
    ms.load_project(str(tmp_path / "poses.mlp"))
    assert ms.mesh_number() == 3
    for k, name in enumerate(poses):
        assert np.allclose(ms.mesh(k).transform_matrix(), poses[name], atol=1e-6)
        assert ms.mesh(k).vertex_number() == len(PointCloud.load(scans[k]))


def test_simulate_turntable_cli_bad_input(tmp_path):
    scene = tmp_path / "scene.json"
    scene.write_text(json.dumps(BUNNY_SCENE))
    for args, message in [
        (["--views", "8"], "--views N needs --turntable"),
        (["--views", "1", "--turntable", "y"], "--views must be at least 2"),
        (["--views", "4", "--turntable", "w"], "turntable axis must be x, y, z"),
        (["--views", "4", "--turntable", "0,0,0"], "turntable axis must be x, y, z"),
        (["--views", "4", "--turntable", "y", "--turntable-center", "1,2"], "X,Y,Z"),
    ]:
        r = run_cli("simulate", "--scene", str(scene), "--out", str(tmp_path / "o"), *args)
        assert r.returncode == 2 and message in r.stderr, (args, r.stderr)
        assert "Traceback" not in r.stderr
        assert r.stderr.strip().count("\n") == 0


def test_register_cli_on_real_scans_and_bad_input(tmp_path, bunny_half_folder):
    """Real Stanford scans (the repository's half-resolution copy) through ``slscan register``."""
    import cv2

    scans = [str(bunny_half_folder / f"{n}.ply") for n in ("bun000", "bun045", "bun315")]
    pics = tmp_path / "pics"
    r = run_cli("register", *scans, "--out", str(tmp_path / "poses.json"), "--pictures", str(pics))
    assert r.returncode == 0, r.stderr
    assert "3 of 3 pairs kept" in r.stdout
    for n in ("bun000", "bun045", "bun315"):
        img = cv2.imread(str(pics / f"residual_{n}.png"))
        assert img is not None and img.shape[0] >= 200  # the 200-row range grid, plus a bar
    # --init from the result, and from Stanford's .conf.
    r = run_cli(
        "register",
        *scans,
        "--out",
        str(tmp_path / "p2.json"),
        "--init",
        str(tmp_path / "poses.json"),
    )
    assert r.returncode == 0, r.stderr
    r = run_cli(
        "register",
        *scans,
        "--out",
        str(tmp_path / "p3.json"),
        "--init",
        str(bunny_half_folder / "bun.conf"),
    )
    assert r.returncode == 0, r.stderr
    # A rough start from four picked point pairs (MeshLab's manual alignment), 2 mm off each.
    from slscan.registration import PointCloud as Cloud
    from slscan.registration.poses import read_stanford_conf

    conf = read_stanford_conf(bunny_half_folder / "bun.conf")
    ref = np.linalg.inv(conf["bun000.ply"]) @ conf["bun045.ply"]
    src = Cloud.from_ply(scans[1]).points[::2500][:4]
    dst = src @ ref[:3, :3].T + ref[:3, 3] + np.random.default_rng(0).normal(size=(4, 3)) * 0.002
    picked = tmp_path / "pairs.json"
    entry = {"source": "bun045.ply", "target": "bun000.ply", "points": np.stack([src, dst], 1)}
    entry["points"] = entry["points"].tolist()
    picked.write_text(json.dumps({"pairs": [entry]}))
    r = run_cli("register", *scans[:2], "--out", str(tmp_path / "p4.json"), "--pairs", str(picked))
    assert r.returncode == 0, r.stderr
    got = load_poses(tmp_path / "p4.json")["bun045.ply"]
    from slscan.registration.transforms import point_rmse

    assert point_rmse(Cloud.from_ply(scans[1]).points, got, ref) < 1e-3  # 1 mm (metres here)
    partial = tmp_path / "partial.json"
    save_poses(partial, {"bun000.ply": np.eye(4)}, "bun000.ply")
    text = tmp_path / "notaply.ply"
    text.write_text("hello")
    dup = tmp_path / "bun000.ply"
    dup.write_bytes((bunny_half_folder / "bun000.ply").read_bytes())
    out = str(tmp_path / "x.json")
    cases = [
        ([scans[0], "--out", out], "at least two scans"),
        ([scans[0], str(tmp_path / "missing.ply"), "--out", out], "scan not found"),
        ([scans[0], str(text), "--out", out], "not a PLY file"),
        ([scans[0], str(dup), "--out", out], "must be unique"),
        ([*scans[:2], "--out", str(tmp_path / "x.txt")], "written as JSON"),
        ([*scans[:2], "--out", str(tmp_path / "nofolder" / "p.json")], "does not exist"),
        ([*scans, "--out", out, "--init", str(partial)], "no pose for bun045.ply, bun315.ply"),
        ([*scans, "--out", out, "--anchor", "nope.ply"], "--anchor nope.ply is not one"),
        ([*scans, "--out", out, "--init", str(text)], "not valid JSON"),
    ]
    for args, message in cases:
        r = run_cli("register", *args)
        assert r.returncode == 2, (args, r.stdout, r.stderr)
        assert message in r.stderr, (args, r.stderr)
        assert "Traceback" not in r.stderr and r.stderr.strip().count("\n") == 0
        assert not Path(out).exists()
