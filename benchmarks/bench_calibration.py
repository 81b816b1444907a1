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


def run(quick: bool = False) -> list:
    return calibration_section(quick)
