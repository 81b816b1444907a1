"""Merging: fusion, TSDF, VCG and Poisson on a simulated turntable (8 views of the bunny,
phase shift, the default rig) against the exact mesh; Poisson on the ten aligned real
Stanford scans against Open3D's screened Poisson; tracking a moving one-shot scanner.

Accuracy: both-way distance between the model and the true mesh (200 000 samples each way:
area-uniform samples of the model; the true surface that the views saw and lit), and the
share of that seen surface within 0.5 mm of the model. Time: the merge alone (the scans
loaded, poses given). Peak memory: Python allocations during the merge (tracemalloc; the
C++ inside pymeshlab is not counted, so VCG's and Poisson's numbers are lower bounds).
"""

from __future__ import annotations

import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
DATA = HERE.parents[1] / "shared" / "data" / "stanford-bunny-scans"


def _turntable(out: Path, scale: float):
    from slscan.decode import make_codec
    from slscan.pipeline.demo_model import BUNNY_ON_TURNTABLE
    from slscan.pipeline.jobs import reconstruct, simulate_turntable
    from slscan.simulate.renderer import RenderSettings
    from slscan.simulate.scene import Scene
    from slscan.triangulate.rig import default_rig

    rig = default_rig()
    if scale != 1.0:
        rig = rig.with_camera(rig.camera.scaled(scale))
    scene = Scene.from_dict(BUNNY_ON_TURNTABLE)
    codec = make_codec("phase", width=rig.projector.width, height=rig.projector.height, steps=8)
    settings = RenderSettings(projector_filter="bilinear")
    folders = simulate_turntable(scene, rig, codec, out, settings=settings, resume=True)
    maps = [reconstruct(f)[0] for f in folders]
    return scene, folders, maps, rig


def simulated_table(quick: bool) -> list[str]:
    from slscan.pipeline.model_evaluation import score_model, seen_truth
    from slscan.registration.merge import MergeOptions, merge_scans
    from slscan.registration.mesh import Mesh
    from slscan.registration.poses import load_poses
    from slscan.simulate.ground_truth import GroundTruth
    from slscan.simulate.truth_mesh import scene_mesh

    scale = 0.5 if quick else 1.0
    scene, folders, maps, rig = _turntable(HERE / "out" / f"turntable-{scale}", scale)
    true = load_poses(folders[0].parent / "true_poses.json")
    poses = [true[f.name] for f in folders]
    truths = [GroundTruth.load(f / "ground_truth.npz") for f in folders]
    seen = seen_truth(truths)
    V, F = scene_mesh(scene)
    truth = Mesh(V, F)
    lines = [
        "",
        "## Merging: simulated turntable, 8 views of the bunny, true poses",
        "",
        f"Camera {rig.camera.width}×{rig.camera.height}, phase shift N = 8 with Gray-code "
        f"unwrapping, {sum(m.count for m in maps)} points in all. Distances in mm; targets: "
        "mean ≤ 0.05, 95th percentile ≤ 0.15, coverage ≥ 95 %. Voxels in point spacings.",
        "",
        "| method | mean | p95 | model → truth mean | seen truth → model mean | coverage | "
        "faces / points | holes | time | peak memory |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    voxel = 2.0 if scale == 1.0 else 1.0
    cases = [
        ("slscan point fusion", MergeOptions(method="fusion")),
        (f"slscan TSDF, voxel {voxel:g}", MergeOptions(method="tsdf", voxel=voxel)),
        ("slscan TSDF, voxel 1", MergeOptions(method="tsdf", voxel=1.0)),
        (f"MeshLab VCG, voxel {voxel:g}", MergeOptions(method="vcg", voxel=voxel)),
        ("slscan Poisson (fused points, refined), closed", MergeOptions(method="poisson")),
        ("slscan Poisson, trimmed 5 %", MergeOptions(method="poisson", trim=0.05)),
    ]
    if scale != 1.0:
        cases.pop(2)
    for name, options in cases:
        tracemalloc.start()
        t0 = time.perf_counter()
        try:
            result = merge_scans(maps, poses, options)
        except Exception as exc:
            tracemalloc.stop()
            lines.append(f"| {name} | failed: {exc} | | | | | | | | |")
            continue
        dt = time.perf_counter() - t0
        peak = tracemalloc.get_traced_memory()[1] / 2**20
        tracemalloc.stop()
        if result.mesh is not None:
            model, size = result.mesh, f"{len(result.mesh.faces)} faces"
            holes = str(result.report.holes)
        else:
            model, size, holes = result.points.points, f"{len(result.points.points)} points", "—"
        s = score_model(model, truth, seen)
        lines.append(
            f"| {name} | {s.mean:.4f} | {s.p95:.4f} | {s.to_truth_mean:.4f} | "
            f"{s.from_truth_mean:.4f} | {100 * s.coverage:.2f} % | {size} | {holes} | "
            f"{dt:.1f} s | {peak:.0f} MB |"
        )
        print(lines[-1], file=sys.stderr, flush=True)
    return lines


def real_table() -> list[str]:
    from slscan.registration.merge import MergeOptions, merge_scans
    from slscan.registration.mesh import Mesh, topology
    from slscan.registration.meshing import distances_to_mesh
    from slscan.registration.multiview import register_all
    from slscan.registration.poses import load_stanford_scans
    from slscan.registration.transforms import apply, rotate

    clouds = list(load_stanford_scans(DATA, scale=1000)[0].values())
    poses = register_all(clouds).poses
    points = np.concatenate([apply(T, c.points) for T, c in zip(poses, clouds, strict=True)])
    lines = [
        "",
        "## Merging: the ten real Stanford bunny scans, registered by slscan",
        "",
        f"{len(points)} points. Distance of every input point to the model, mm (the scans "
        "disagree among themselves by about 0.1 mm: no single surface is much closer). "
        "Targets: one watertight mesh, median ≤ 0.05, 90th percentile ≤ 0.15, ≤ 5 s.",
        "",
        "| method | median | p90 | watertight | pieces | faces | time |",
        "|---|---:|---:|---|---:|---:|---:|",
    ]

    def row(name: str, mesh: Mesh, dt: float) -> str:
        d = distances_to_mesh(points, mesh)
        topo = topology(mesh)
        return (
            f"| {name} | {np.median(d):.4f} | {np.percentile(d, 90):.4f} | "
            f"{'yes' if topo.watertight else 'no'} | {topo.components} | {len(mesh.faces)} | "
            f"{dt:.1f} s |"
        )

    t0 = time.perf_counter()
    merged = merge_scans(clouds, poses, MergeOptions(method="poisson"))
    lines.append(
        row("slscan Poisson (fused, depth 7, refined)", merged.mesh, time.perf_counter() - t0)
    )
    try:
        import open3d as o3d
    except Exception:
        return lines
    normals = np.concatenate(
        [rotate(T, c.with_normals().normals) for T, c in zip(poses, clouds, strict=True)]
    )
    for depth in (8, 9):
        t0 = time.perf_counter()
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        pcd.normals = o3d.utility.Vector3dVector(normals)
        mesh, _ = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=depth)
        dt = time.perf_counter() - t0
        m = Mesh(np.asarray(mesh.vertices), np.asarray(mesh.triangles))
        lines.append(row(f"Open3D screened Poisson, depth {depth}", m, dt))
    return lines


def tracking_table(quick: bool) -> list[str]:
    """60 one-shot De Bruijn frames from a scanner orbiting the bunny (camera at half
    resolution), tracked both ways; drift at the last frame and the fused model's error."""
    from slscan.decode import make_codec
    from slscan.pipeline.demo_model import BUNNY_ON_TURNTABLE
    from slscan.pipeline.jobs import reconstruct, simulate_views
    from slscan.registration.mesh import Mesh
    from slscan.registration.meshing import distances_to_mesh
    from slscan.registration.pointcloud import PointCloud
    from slscan.registration.poses import load_poses
    from slscan.registration.tracking import TrackingOptions, drift, track
    from slscan.registration.transforms import point_rmse
    from slscan.simulate.radiometry import SensorModel
    from slscan.simulate.renderer import RenderSettings
    from slscan.simulate.scene import Scene
    from slscan.simulate.truth_mesh import scene_mesh
    from slscan.simulate.views import orbit_motions
    from slscan.triangulate.rig import default_rig

    frames = 30 if quick else 60
    rig = default_rig()
    rig = rig.with_camera(rig.camera.scaled(0.5))
    scene = Scene.from_dict(BUNNY_ON_TURNTABLE)
    codec = make_codec("debruijn", width=rig.projector.width, height=rig.projector.height)
    settings = RenderSettings(
        projector_filter="bilinear", samples_per_axis=1, sensor=SensorModel(color=True)
    )
    motions = orbit_motions(frames, np.array([0.0, 1.0, 0.0]), scene.center())
    out = HERE / "out" / f"orbit-{frames}"
    folders = simulate_views(scene, rig, codec, out, motions, settings, resume=True)
    clouds = [PointCloud.from_rangemap(reconstruct(f)[0], name=f.name) for f in folders]
    true = load_poses(out / "true_poses.json")
    truth = [true[f.name] for f in folders]
    V, F = scene_mesh(scene)
    gt = Mesh(V, F)
    lines = [
        "",
        f"## Tracking a moving scanner: {frames} one-shot De Bruijn frames orbiting the bunny",
        "",
        f"Camera {rig.camera.width}×{rig.camera.height}, 6° a frame with an 8° rise and fall; "
        "drift of the last frame (RMS of its points, and rotation / translation at the "
        "object's centre) against the simulator's trajectory; the fused model's mean distance "
        "to the true mesh. Targets: frame-to-model drift ≤ 1/5 of frame-to-frame's and ≤ "
        "0.5 mm / 0.2°; model ≤ 0.1 mm.",
        "",
        "| tracking | last-frame drift (RMS) | rotation | translation | model to truth | time |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for name, options, which in (
        ("frame to frame", TrackingOptions(mode="frame-to-frame", refine=False), "tracked"),
        ("frame to model", TrackingOptions(mode="frame-to-model", refine=False), "tracked"),
        ("frame to model + loop-closure pose graph", TrackingOptions(), "poses"),
    ):
        t0 = time.perf_counter()
        result = track(clouds, options)
        dt = time.perf_counter() - t0
        last = getattr(result, which)[-1]
        rms = point_rmse(clouds[-1].points, last, truth[-1])
        angle, shift = drift(last, truth[-1], scene.center())
        err = distances_to_mesh(result.model.points, gt).mean()
        lines.append(
            f"| {name} | {rms:.3f} mm | {angle:.3f}° | {shift:.3f} mm | {err:.4f} mm | {dt:.1f} s |"
        )
        print(lines[-1], file=sys.stderr, flush=True)
    return lines


def run(quick: bool = False) -> list[str]:
    lines: list[str] = []
    for section in (lambda: simulated_table(quick), real_table, lambda: tracking_table(quick)):
        try:
            part = section()
        except Exception as exc:
            part = ["", f"(a merge table failed: {type(exc).__name__}: {exc})"]
        lines += part
        print("\n".join(part), file=sys.stderr, flush=True)
    if not DATA.is_dir():
        lines += ["", f"(real scans skipped: {DATA} not present)"]
    return lines


if __name__ == "__main__":
    print("\n".join(run(quick="--quick" in sys.argv)))
