"""``slscan demo``: a synthetic scan of the built-in bunny scene, end to end, with pictures."""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np

from ..acquisition.capture_folder import is_capture_folder
from ..acquisition.simulated import simulate_capture
from ..decode.gray import GrayCode
from ..simulate.renderer import RenderSettings
from ..simulate.scene import default_scene
from ..simulate.variant import mitsuba
from ..triangulate.rig import Rig, default_rig
from .evaluation import depth_error, score_correspondence, score_depth
from .jobs import load_ground_truth, reconstruct
from .pictures import save_map, save_montage, save_row
from .progress import progress_bar

CALIBRATION_BOARD = "chess:9x7:12"


def run_demo(
    out: str | Path = "demo-out", camera_scale: float = 1.0, seed: int = 0, calibrate: bool = False
) -> dict:
    """Render the bunny scene through the default rig with Gray code, decode, triangulate,
    and write PLYs, pictures and an accuracy summary into ``out``.

    Args:
        camera_scale: camera resolution factor (1.0 = 1280×1024; tests use less).
        calibrate: first calibrate the rig from eight rendered chessboard views (into
            ``out/calibration``) and triangulate the scan through the calibrated rig, as a
            real scanner would; the summary compares it with the true rig.

    Returns:
        The summary (also written to ``out/summary.json``).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rig = default_rig()
    if camera_scale != 1.0:
        rig = rig.with_camera(rig.camera.scaled(camera_scale))
    codec = GrayCode(*rig.projector.size)
    capture_dir = out / "capture"
    timings = {}
    t0 = time.perf_counter()
    mi = mitsuba()
    simulate_capture(
        default_scene(),
        rig,
        codec,
        capture_dir,
        RenderSettings(seed=seed),
        progress=progress_bar,
        resume=is_capture_folder(capture_dir),
    )
    timings["render_s"] = time.perf_counter() - t0

    rig_path = None
    calibration = None
    if calibrate:
        t0 = time.perf_counter()
        calibration, rig_path = _calibrate(rig, out / "calibration", seed)
        timings["calibrate_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    rangemap, corr, capture = reconstruct(capture_dir, rig_path)
    timings["decode_triangulate_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    rangemap.save_ply(out / "scan.ply")
    rangemap.save_ply(out / "scan_mesh.ply", mesh=True)
    timings["ply_s"] = time.perf_counter() - t0

    gt = load_ground_truth(capture)
    assert gt is not None
    dscore = score_correspondence(corr, gt)
    zscore = score_depth(rangemap, gt)

    names = codec.pattern_names()
    picks = [i for i in (0, 1, 2, 3, 8, 20, 22, 23, 30, 42) if i < codec.frame_count]
    save_montage(
        out / "captures.png",
        [capture.frames[i] for i in picks],
        [names[i] for i in picks],
        columns=5,
    )
    save_map(
        out / "decoded_u.png", corr.u, corr.mask, "projector column u", "px", 0, rig.projector.width
    )
    save_map(
        out / "decoded_v.png", corr.v, corr.mask, "projector row v", "px", 0, rig.projector.height
    )
    save_map(out / "depth.png", rangemap.depth, rangemap.mask, "depth z", "mm")
    err = depth_error(rangemap, gt)
    save_map(
        out / "depth_error.png",
        err,
        np.isfinite(err),
        "depth error vs ground truth",
        "mm",
        -1.0,
        1.0,
        cv2.COLORMAP_JET,
    )
    sigma = np.where(rangemap.mask, rangemap.sigma, np.nan)
    save_map(
        out / "depth_sigma.png",
        sigma,
        np.isfinite(sigma),
        "predicted depth sigma (from the decoder)",
        "mm",
        0.0,
        float(np.nanpercentile(sigma, 99)),
    )
    # The predicted σ against the actual error, where the truth is unambiguous.
    clean = np.isfinite(err) & np.isfinite(sigma) & ~gt.mixed_mask
    uncertainty = {
        "predicted_sigma_median": float(np.median(sigma[clean])),
        "actual_error_rms_over_predicted_rms": float(
            np.sqrt(np.mean(err[clean] ** 2) / np.mean(sigma[clean] ** 2))
        ),
        "rejected_points": int(rangemap.rejected.sum()) if rangemap.rejected is not None else 0,
    }
    frame = out / "frame_col_bit03.png"
    bit = names.index("col_bit03")
    save_montage(frame, [capture.frames[bit]], [names[bit]], columns=1, width=rig.camera.width)
    save_row(out / "overview.png", [frame, out / "decoded_u.png", out / "depth_error.png"])

    summary = {
        "mitsuba_variant": mi.variant(),
        "camera": f"{rig.camera.width}x{rig.camera.height}",
        "projector": f"{rig.projector.width}x{rig.projector.height}",
        "frames": codec.frame_count,
        "decode": dscore.as_dict(),
        "depth_mm": zscore.as_dict(),
        "points": rangemap.count,
        "uncertainty": uncertainty,
        "calibration": calibration,
        "timings_s": timings,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def _calibrate(rig: Rig, folder: Path, seed: int) -> tuple[dict, Path]:
    """Eight chessboard views through the virtual rig, calibrated; errors against the truth."""
    from ..triangulate.board import Board
    from .calibrate import calibrate_folders, simulate_board_views

    board = Board.parse(CALIBRATION_BOARD)
    views = folder / "views"
    if not is_capture_folder(views / "view_07"):
        simulate_board_views(board, rig, 8, views, seed=seed, show_progress=True, resume=True)
    rig_path = folder / "rig.yml"
    result = calibrate_folders([views], board, rig_path, pictures=folder / "pictures")
    got = result.rig
    errors = {
        "stereo_rms_px": result.stereo_rms,
        "camera_f_error_pct": 100 * (got.camera.fx / rig.camera.fx - 1),
        "camera_c_error_px": [got.camera.cx - rig.camera.cx, got.camera.cy - rig.camera.cy],
        "projector_f_error_pct": 100 * (got.projector.fx / rig.projector.fx - 1),
        "projector_c_error_px": [
            got.projector.cx - rig.projector.cx,
            got.projector.cy - rig.projector.cy,
        ],
        "translation_error_mm": float(np.linalg.norm(got.t - rig.t)),
        "board": CALIBRATION_BOARD,
    }
    return errors, rig_path


def format_summary(summary: dict, out: Path) -> str:
    d, z, t = summary["decode"], summary["depth_mm"], summary["timings_s"]
    u = summary["uncertainty"]
    c = summary.get("calibration")
    calibration_lines = []
    if c:
        calibration_lines = [
            f"  calibrated from 8 {c['board']} views: stereo RMS {c['stereo_rms_px']:.3f} px; "
            f"vs the true rig: camera f {c['camera_f_error_pct']:+.3f} %, c "
            f"{c['camera_c_error_px'][0]:+.2f} {c['camera_c_error_px'][1]:+.2f} px; projector "
            f"f {c['projector_f_error_pct']:+.3f} %, c {c['projector_c_error_px'][0]:+.2f} "
            f"{c['projector_c_error_px'][1]:+.2f} px; t {c['translation_error_mm']:.3f} mm "
            "(the scan below is triangulated through the calibrated rig)"
        ]
    return "\n".join(
        [
            f"slscan demo: bunny at 500 mm, camera {summary['camera']}, projector "
            f"{summary['projector']}, {summary['frames']} Gray-code frames "
            f"(Mitsuba {summary['mitsuba_variant']})",
            *calibration_lines,
            f"  decoded {d['coverage']:.2%} of {d['lit_pixels']} projector-lit pixels (sub-pixel "
            f"Gray); column error RMS {d['rms_u']:.3f} px, 99th pct {d['p99_u']:.3f} px, gross "
            f"(>1 px) {d['gross']:.3%}",
            f"  depth error vs ground truth over {z['points']} points: median |e| "
            f"{z['median_abs']:.3f} mm, 99th pct {z['p99_abs']:.3f} mm, RMS {z['rms']:.3f} mm "
            f"({z['rms_unmixed']:.3f} mm without the mixed pixels at silhouettes)",
            f"  predicted depth sigma median {u['predicted_sigma_median']:.3f} mm; actual "
            f"error / predicted (RMS) {u['actual_error_rms_over_predicted_rms']:.2f}; "
            f"{u['rejected_points']} flying or isolated points rejected",
            "  time: "
            + (f"calibrate {t['calibrate_s']:.1f} s, " if "calibrate_s" in t else "")
            + f"render {t['render_s']:.1f} s, decode+triangulate "
            f"{t['decode_triangulate_s']:.2f} s, PLY {t['ply_s']:.2f} s",
            f"  wrote {out}/scan.ply, scan_mesh.ply, captures.png, decoded_u.png, decoded_v.png, "
            "depth.png, depth_error.png, depth_sigma.png, overview.png, summary.json",
        ]
    )
