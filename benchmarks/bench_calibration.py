"""Calibration against its usual peer, on the same data.

slscan's pipeline against the method most Python procam users run, that of
kamino410/procam-calibration (integer Gray decoding as OpenCV's ``getProjPixel``, the classic
chessboard detector with ``cornerSubPix``, a least-squares local homography around each
corner, OpenCV's 5-term distortion, stereo with the intrinsics fixed), re-implemented here on
the same frames.
On eight simulated views of the default rig (exact parameters known) and on the real
kamino410 captures (stereo RMS only: no truth).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from slscan.acquisition.capture_folder import read_capture, read_frame_folder
from slscan.decode import GrayCode
from slscan.pipeline.calibrate import calibrate_folders, expand_view_folders, simulate_board_views
from slscan.triangulate import default_rig
from slscan.triangulate.board import Board
from slscan.triangulate.calibration import white_to_uint8
from slscan.triangulate.lens import project

HERE = Path(__file__).resolve().parent
KAMINO = HERE.parents[1] / "shared" / "data" / "procam-calibration-kamino410" / "sample_data"
BOARD = Board.parse("chess:9x7:12")


def _kamino_style(captures, board: Board, camera_size, projector_size, half_window: int):
    """kamino410's procedure: integer decode, classic detector + cornerSubPix, LS local
    homography, OpenCV defaults."""
    objects, cam_pts, proj_pts = [], [], []
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.001)
    for frames in captures:
        codec = GrayCode(*projector_size, subpixel=False)  # agrees with getProjPixel
        corr = codec.decode(frames)
        gray = white_to_uint8(corr.white)
        found, corners = cv2.findChessboardCorners(gray, (board.cols, board.rows))
        if not found:
            continue
        corners = cv2.cornerSubPix(gray, corners, (11, 11), (-1, -1), criteria).reshape(-1, 2)
        obj, cps, pps = [], [], []
        for i, (x, y) in enumerate(corners):
            xi, yi = round(x), round(y)
            ys, xs = np.mgrid[
                yi - half_window : yi + half_window + 1, xi - half_window : xi + half_window + 1
            ]
            ok = (xs >= 0) & (ys >= 0) & (xs < camera_size[0]) & (ys < camera_size[1])
            xs, ys = xs[ok], ys[ok]
            good = corr.mask[ys, xs]
            if good.sum() < 20:
                continue
            src = np.stack([xs[good], ys[good]], axis=-1).astype(np.float64)
            dst = np.stack([corr.u[ys, xs][good], corr.v[ys, xs][good]], axis=-1).astype(float)
            H, _ = cv2.findHomography(src, dst)
            if H is None:
                continue
            p = H @ [x, y, 1.0]
            obj.append(board.object_points()[i])
            cps.append((x, y))
            pps.append(p[:2] / p[2])
        objects.append(np.float32(obj).reshape(-1, 1, 3))
        cam_pts.append(np.float32(cps).reshape(-1, 1, 2))
        proj_pts.append(np.float32(pps).reshape(-1, 1, 2))
    _, Kc, dc, _, _ = cv2.calibrateCamera(objects, cam_pts, camera_size, None, None)
    _, Kp, dp, _, _ = cv2.calibrateCamera(objects, proj_pts, projector_size, None, None)
    rms, Kc, dc, Kp, dp, R, T, _, _ = cv2.stereoCalibrate(
        objects, cam_pts, proj_pts, Kc, dc, Kp, dp, None
    )
    return rms, Kc, Kp, R, T.ravel()


def _errors(Kc, Kp, R, T, truth) -> list[str]:
    rot = np.degrees(np.linalg.norm(cv2.Rodrigues(R @ truth.R.T)[0]))
    out = []
    for K, dev in ((Kc, truth.camera), (Kp, truth.projector)):
        out += [
            f"{100 * abs(K[0, 0] / dev.fx - 1):.3f} %",
            f"{abs(K[0, 2] - dev.cx):.2f} / {abs(K[1, 2] - dev.cy):.2f} px",
        ]
    return [*out, f"{rot:.4f}°", f"{np.linalg.norm(T - truth.t):.3f} mm"]


def calibration_section(quick: bool) -> list[str]:
    truth = default_rig()
    out = HERE / "out" / "board_views"
    if not (out / "view_07").is_dir():
        simulate_board_views(BOARD, truth, 8, out, seed=3)
    folders = expand_view_folders([out])
    ours = calibrate_folders(folders, BOARD)
    r = ours.rig
    captures = [read_capture(f).frames for f in folders]
    k_rms, Kc, Kp, R, T = _kamino_style(
        captures,
        BOARD,
        truth.camera.size,
        truth.projector.size,
        ours.observations[0].half_window,
    )
    lines = [
        "## Calibration accuracy (8 simulated chessboard views, default rig, exact truth)",
        "",
        "| method | stereo RMS | camera f err | camera cx / cy err | projector f err | "
        "projector cx / cy err | rotation err | translation err |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
        f"| slscan | {ours.stereo_rms:.3f} px | "
        + " | ".join(_errors(r.camera.K, r.projector.K, r.R, r.t, truth))
        + " |",
        f"| kamino410-style (OpenCV defaults) | {k_rms:.3f} px | "
        + " | ".join(_errors(Kc, Kp, R, T, truth))
        + " |",
    ]
    if KAMINO.is_dir():
        views = sorted(KAMINO.glob("capture_*"))
        real = calibrate_folders(
            views, Board.parse("chess:9x7:75"), layout="opencv-graycode", projector=(1024, 768)
        )
        frames = [read_frame_folder(v, "opencv-graycode", (1024, 768)).frames for v in views]
        k_real = _kamino_style(
            frames,
            Board.parse("chess:9x7:75"),
            (1280, 1024),
            (1024, 768),
            real.observations[0].half_window,
        )[0]
        lines += [
            "",
            f"Real kamino410 captures (3 poses): stereo RMS slscan {real.stereo_rms:.3f} px, "
            f"kamino410-style {k_real:.3f} px (the author's own result from 5 poses: 0.857 px).",
        ]
    return lines


def back_end_section(quick: bool) -> list[str]:
    """The estimation back ends alone, over many random pose sets: exact corners of eight
    random views (tilts 20-50°) of the default rig with 0.05 px noise, calibrated by OpenCV
    (calibrateCamera for each device, stereoCalibrate with the intrinsics fixed, k1 k2 as ours)
    and by slscan (DLT start and joint bundle adjustment)."""
    import slscan.simulate.boards as boards
    from slscan.triangulate.calibration import ViewObservation, calibrate

    truth = default_rig()
    sets = 15 if quick else 50
    flags = cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST
    errors = {"slscan": [], "OpenCV": []}
    saved = boards.TILT_DEG
    boards.TILT_DEG = (20.0, 50.0)
    try:
        for seed in range(sets):
            rng = np.random.default_rng(1000 + seed)
            poses = boards.draw_board_poses(BOARD, truth, 8, rng)
            obs = []
            for i, pose in enumerate(poses):
                obj = BOARD.object_points()
                X = obj @ pose[:3, :3].T + pose[:3, 3]
                cam = project(X, truth.camera) + rng.normal(0, 0.05, (len(obj), 2))
                proj = project(X @ truth.R.T + truth.t, truth.projector)
                proj = proj + rng.normal(0, 0.05, proj.shape)
                obs.append(
                    ViewObservation(
                        f"v{i}", obj, cam, proj, np.zeros(len(obj)), np.zeros((2, 2), np.uint8), 10
                    )
                )
            r = calibrate(obs, truth.camera.size, truth.projector.size).rig
            errors["slscan"].append(_error_vector(r.camera.K, r.projector.K, r.R, r.t, truth))
            o = [np.float32(v.object_points).reshape(-1, 1, 3) for v in obs]
            c = [np.float32(v.camera_points).reshape(-1, 1, 2) for v in obs]
            q = [np.float32(v.projector_points).reshape(-1, 1, 2) for v in obs]
            _, Kc, dc, _, _ = cv2.calibrateCamera(o, c, truth.camera.size, None, None, flags=flags)
            _, Kp, dp, _, _ = cv2.calibrateCamera(
                o, q, truth.projector.size, None, None, flags=flags
            )
            _, Kc, dc, Kp, dp, R, T, _, _ = cv2.stereoCalibrate(o, c, q, Kc, dc, Kp, dp, None)
            errors["OpenCV"].append(_error_vector(Kc, Kp, R, T.ravel(), truth))
    finally:
        boards.TILT_DEG = saved
    lines = [
        "",
        f"## Calibration back ends over {sets} random sets of 8 views (synthetic corners, "
        "0.05 px noise)",
        "",
        "RMS over the sets (and worst set) of the errors; *failed*: sets with a principal "
        "point more than 5 px off.",
        "",
        "| back end | camera cx, cy | projector cx, cy | projector f | translation | failed |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for name, rows in errors.items():
        e = np.array(rows)
        rms, worst = np.sqrt(np.mean(e**2, axis=0)), e.max(axis=0)
        failed = int(np.sum(np.max(e[:, :4], axis=1) > 5))
        lines.append(
            f"| {name} | {rms[0]:.2f}, {rms[1]:.2f} px (worst {worst[0]:.1f}, {worst[1]:.1f}) | "
            f"{rms[2]:.2f}, {rms[3]:.2f} px (worst {worst[2]:.1f}, {worst[3]:.1f}) | "
            f"{rms[4]:.3f} % | {rms[5]:.3f} mm (worst {worst[5]:.2f}) | {failed} of {sets} |"
        )
    return lines


def _error_vector(Kc, Kp, R, T, truth) -> list[float]:
    return [
        abs(Kc[0, 2] - truth.camera.cx),
        abs(Kc[1, 2] - truth.camera.cy),
        abs(Kp[0, 2] - truth.projector.cx),
        abs(Kp[1, 2] - truth.projector.cy),
        100 * abs(Kp[0, 0] / truth.projector.fx - 1),
        float(np.linalg.norm(np.ravel(T) - truth.t)),
    ]


def run(quick: bool = False) -> list:
    return calibration_section(quick) + back_end_section(quick)
