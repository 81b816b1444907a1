"""``slscan demo``: the whole job on a virtual rig — a turntable of the bunny scanned in 8
views, decoded, triangulated, registered without the true poses, merged into one model —
then the model checked against the true mesh, with pictures and a one-page report."""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np

from ..decode import make_codec
from ..errors import SlscanError
from ..registration.merge import MergeOptions
from ..registration.mesh import Mesh
from ..registration.meshing import distances_to_mesh
from ..registration.poses import load_poses
from ..registration.tracking import drift
from ..simulate.ground_truth import GroundTruth
from ..simulate.preview import orbit_views, render_mesh
from ..simulate.renderer import RenderSettings
from ..simulate.scene import Scene
from ..simulate.truth_mesh import scene_mesh
from ..simulate.variant import mitsuba
from ..triangulate.rig import default_rig
from .jobs import simulate_turntable
from .model_evaluation import score_model, seen_truth
from .pictures import _colorbar, save_map, save_montage, write_png
from .progress import stage_progress
from .report import write_report
from .scan_to_model import scan_to_model

BUNNY_ON_TURNTABLE = {
    "ambient": 0.02,
    "objects": [
        {
            "shape": "bunny",
            "height": 150,
            "albedo": [0.8, 0.78, 0.72],
            "pose": [[1, 0, 0, 10], [0, 1, 0, 75], [0, 0, 1, 500], [0, 0, 0, 1]],
        }
    ],
}
"""The bunny 500 mm in front of the camera, standing on a turntable (no background: the
turntable's axis is −y through the bunny's base, and a board behind would turn with it)."""

TARGETS = {"mean": 0.05, "p95": 0.15, "coverage": 0.95}


def run_model_demo(
    out: str | Path = "demo-out",
    camera_scale: float = 1.0,
    views: int = 8,
    seed: int = 0,
    method: str = "tsdf",
    log=print,
) -> dict:
    """Scan the bunny on a virtual turntable and build its model; returns the summary (also
    ``out/summary.json``) after writing the model, the aligned scans, pictures and
    ``out/report.html``."""
    if views < 2:
        raise SlscanError(
            f"--views must be at least 2 (a model needs overlapping views), got {views}"
        )
    if not camera_scale > 0:
        raise SlscanError(f"--camera-scale must be positive, got {camera_scale}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    rig = default_rig()
    if camera_scale != 1.0:
        rig = rig.with_camera(rig.camera.scaled(camera_scale))
    scene = Scene.from_dict(BUNNY_ON_TURNTABLE)
    codec = make_codec("phase", width=rig.projector.width, height=rig.projector.height, steps=8)
    center = scene.center()
    t0 = time.perf_counter()
    log(f"render {views} turntable views ({codec.frame_count} phase-shift frames each)")
    folders = simulate_turntable(
        scene,
        rig,
        codec,
        out / "views",
        views,
        settings=RenderSettings(seed=seed, projector_filter="bilinear"),
        show_progress=True,
        resume=True,
    )
    timings["render_s"] = time.perf_counter() - t0

    # Voxels of 2 point spacings at full resolution (0.4 mm): the band then fits in
    # ~250 MB and integrates in seconds; 1 spacing at lower resolutions.
    voxel = 2.0 if camera_scale >= 0.75 else 1.0
    log("scan to model: decode, triangulate, register (no true poses), merge")
    t0 = time.perf_counter()
    outcome = scan_to_model(
        folders,
        out / "model.ply",
        merge=MergeOptions(method=method, voxel=voxel),
        work=out / "scans",
        progress=stage_progress(),
    )
    timings["scan_to_model_s"] = time.perf_counter() - t0
    timings.update({f"{k}_s": v for k, v in outcome.seconds.items()})

    t0 = time.perf_counter()
    truths = [GroundTruth.load(f / "ground_truth.npz") for f in folders]
    V, F = scene_mesh(scene)
    truth = Mesh(V, F)
    model = outcome.merge.mesh
    assert model is not None
    score = score_model(model, truth, seen_truth(truths))
    true_poses = load_poses(out / "views" / "true_poses.json")
    # The translation error where it matters: at the object, 500 mm from the camera.
    pose_errors = [
        drift(T, true_poses[name], center)
        for name, T in zip(outcome.names, outcome.registration.poses, strict=True)
    ]
    timings["evaluate_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    log("pictures and report")
    pictures = _pictures(out, outcome, model, truth, rig)
    timings["pictures_s"] = time.perf_counter() - t0
    report = outcome.merge.report
    assert report is not None
    summary = {
        "mitsuba_variant": mitsuba().variant(),
        "camera": f"{rig.camera.width}x{rig.camera.height}",
        "projector": f"{rig.projector.width}x{rig.projector.height}",
        "views": views,
        "frames_per_view": codec.frame_count,
        "codec": "phase shift N=8, Gray-code unwrapping",
        "method": method,
        "voxel_mm": voxel * outcome.merge.spacing,
        "points_per_view": [r.count for r in outcome.rangemaps],
        "registration": {
            "started_from": "turntable angles in the manifests"
            if outcome.started_from_turntable
            else "no initial guess",
            "edges_kept": sum(e.kept for e in outcome.registration.edges),
            "pairs": len(outcome.registration.edges),
            "max_rotation_error_deg": max(a for a, _ in pose_errors),
            "max_translation_error_mm": max(t for _, t in pose_errors),
        },
        "model": {
            "vertices": len(model.vertices),
            "faces": len(model.faces),
            "holes": report.holes,
            "pieces_removed": report.removed,
            "watertight": report.watertight,
        },
        "accuracy_mm": score.as_dict(),
        "targets": TARGETS,
        "meets_targets": bool(
            score.mean <= TARGETS["mean"]
            and score.p95 <= TARGETS["p95"]
            and score.coverage >= TARGETS["coverage"]
        ),
        "timings_s": timings,
        "pictures": pictures,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    write_report(out / "report.html", summary)
    return summary


def _pictures(out: Path, outcome, model: Mesh, truth: Mesh, rig) -> dict[str, str]:
    """Captures, decoded maps, every range map, the model from four sides, and the model
    coloured by its distance to the true mesh (with a colour bar)."""
    pics = out / "pictures"
    pics.mkdir(exist_ok=True)
    written: dict[str, str] = {}
    capture = outcome.captures[0]
    names = capture.manifest["frames"]
    picks = [0, 1, 2, 3, 8, 12, 16, 20]
    picks = [i for i in picks if i < len(capture.frames)]
    save_montage(
        pics / "captures.png",
        [capture.frames[i] for i in picks],
        [names[i]["pattern"] for i in picks],
        columns=4,
    )
    written["captures"] = "pictures/captures.png"
    corr = outcome.correspondences[0]
    save_map(pics / "decoded_u.png", corr.u, corr.mask, "view 0: projector column u", "px")
    save_map(pics / "decoded_v.png", corr.v, corr.mask, "view 0: projector row v", "px")
    written["decoded_u"] = "pictures/decoded_u.png"
    written["decoded_v"] = "pictures/decoded_v.png"
    depth_tiles = []
    for name, rm in zip(outcome.names, outcome.rangemaps, strict=True):
        path = pics / f"depth_{name}.png"
        save_map(path, rm.depth, rm.mask, f"{name}: depth", "mm")
        depth_tiles.append(cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB))
    save_montage(pics / "range_maps.png", depth_tiles, outcome.names, columns=4)
    written["range_maps"] = "pictures/range_maps.png"

    camera = rig.camera.scaled(640 / rig.camera.width)
    lo, hi_corner = model.vertices.min(axis=0), model.vertices.max(axis=0)
    size = float(np.linalg.norm(hi_corner - lo))
    views = orbit_views((lo + hi_corner) / 2, 2.4 * size, np.array([0.0, -1.0, 0.0]), 4, 15.0)
    shaded = [
        render_mesh(model.vertices, model.faces, model.colors, camera, v, spp=16) for v in views
    ]
    write_png(pics / "model.png", cv2.cvtColor(np.hstack(shaded), cv2.COLOR_RGB2BGR))
    written["model"] = "pictures/model.png"

    error = distances_to_mesh(model.vertices, truth)
    hi = float(max(0.05, np.ceil(np.percentile(error, 99) * 100) / 100))
    scaled = np.clip(error / hi, 0, 1)
    colors = cv2.applyColorMap((scaled * 255).astype(np.uint8)[:, None], cv2.COLORMAP_TURBO)
    colors = colors[:, 0, ::-1]  # BGR → RGB per vertex
    errs = [render_mesh(model.vertices, model.faces, colors, camera, v, spp=16) for v in views]
    strip = cv2.cvtColor(np.hstack(errs), cv2.COLOR_RGB2BGR)
    bar = _colorbar(strip.shape[0], 0.0, hi, "mm", cv2.COLORMAP_TURBO)
    write_png(pics / "model_error.png", np.hstack([strip, bar]))
    written["model_error"] = "pictures/model_error.png"
    return written


def format_model_summary(summary: dict, out: Path) -> str:
    a, r, m, t = (summary[k] for k in ("accuracy_mm", "registration", "model", "timings_s"))
    verdict = "meets" if summary["meets_targets"] else "DOES NOT meet"
    return "\n".join(
        [
            f"slscan demo: bunny on a turntable, {summary['views']} views, camera "
            f"{summary['camera']}, {summary['frames_per_view']} phase-shift frames each "
            f"(Mitsuba {summary['mitsuba_variant']})",
            f"  registered from {r['started_from']}: worst view "
            f"{r['max_rotation_error_deg']:.4f} deg, {r['max_translation_error_mm']:.4f} mm "
            f"from the true pose ({r['edges_kept']} of {r['pairs']} pairs kept)",
            f"  merged by {summary['method']} ({summary['voxel_mm']:.3f} mm voxels): "
            f"{m['faces']} faces, {m['holes']} holes",
            f"  model vs the true mesh, both ways: mean {a['mean']:.4f} mm, 95th pct "
            f"{a['p95']:.4f} mm; {100 * a['coverage']:.2f} % of the seen surface covered "
            f"({verdict} the targets mean <= 0.05, p95 <= 0.15 mm, coverage >= 95 %)",
            "  time: " + ", ".join(f"{k[:-2]} {v:.1f} s" for k, v in t.items()),
            f"  wrote {out}/model.ply, scans/ (range maps, poses.json, scans.mlp), pictures/, "
            "report.html, summary.json",
        ]
    )
