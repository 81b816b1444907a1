"""Calibration diagnostics as PNG: detected corners with residual vectors per view, coverage
of the camera and projector images by corners, and a scatter of all residuals."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..triangulate.calibration import ViewError, ViewObservation
from ..triangulate.rig import Rig
from .pictures import _label, write_png

GREEN, RED, BLUE, YELLOW = (60, 200, 60), (40, 40, 230), (230, 120, 30), (0, 220, 240)
COVERAGE_CELLS = 8


def _residual_scale(errors: list[ViewError], extent: float) -> float:
    """Magnification that draws the largest residual at ``extent`` pixels (a round number)."""
    biggest = max(
        (
            float(np.max(np.linalg.norm(r, axis=1)))
            for e in errors
            for r in (e.camera_residuals, e.projector_residuals)
            if len(r)
        ),
        default=1.0,
    )
    raw = extent / max(biggest, 1e-6)
    return float(10 ** np.floor(np.log10(raw))) if raw >= 1 else 1.0


def _view_picture(obs: ViewObservation, err: ViewError, scale: float) -> np.ndarray:
    img = cv2.cvtColor(obs.white, cv2.COLOR_GRAY2BGR)
    ok = obs.projector_valid
    proj_res = np.zeros_like(obs.camera_points)
    proj_res[ok] = err.projector_residuals
    thick = max(1, round(img.shape[1] / 800))
    for i, (p, rc, rp) in enumerate(
        zip(obs.camera_points, err.camera_residuals, proj_res, strict=True)
    ):
        c = tuple(round(x) for x in p)
        cv2.circle(img, c, 4 * thick, GREEN if ok[i] else YELLOW, thick, cv2.LINE_AA)
        for vec, color in ((rc, RED), (rp, BLUE)):
            if ok[i] or color is RED:
                end = tuple(round(x) for x in p + scale * vec)
                cv2.line(img, c, end, color, thick + 1, cv2.LINE_AA)
    text = (
        f"{obs.name}: camera {err.camera_rms:.3f} px (red), projector {err.projector_rms:.3f} px "
        f"(blue), residuals x{scale:g}; {err.projector_corners}/{err.corners} corners in projector"
    )
    return _label(img, text + (f"  FLAGGED: {err.flag}" if err.flag else ""))


def _coverage(size: tuple[int, int], point_sets: list[np.ndarray], title: str) -> np.ndarray:
    W, H = size
    img = np.full((H, W, 3), 255, np.uint8)
    cells = np.zeros((COVERAGE_CELLS, COVERAGE_CELLS), bool)
    colors = cv2.applyColorMap(
        np.linspace(0, 255, max(len(point_sets), 2)).astype(np.uint8)[:, None], cv2.COLORMAP_TURBO
    )[:, 0]
    for pts, color in zip(point_sets, colors, strict=False):
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        inside = (pts[:, 0] >= 0) & (pts[:, 0] < W) & (pts[:, 1] >= 0) & (pts[:, 1] < H)
        pts = pts[inside]
        cx = np.clip((pts[:, 0] * COVERAGE_CELLS / W).astype(int), 0, COVERAGE_CELLS - 1)
        cy = np.clip((pts[:, 1] * COVERAGE_CELLS / H).astype(int), 0, COVERAGE_CELLS - 1)
        cells[cy, cx] = True
        if len(pts) >= 3:
            hull = cv2.convexHull(pts.astype(np.float32)).astype(np.int32)
            cv2.polylines(img, [hull], True, tuple(int(c) for c in color), 2, cv2.LINE_AA)
        for p in pts:
            cv2.circle(img, (int(p[0]), int(p[1])), 3, tuple(int(c) for c in color), -1)
    for j in range(COVERAGE_CELLS):
        for i in range(COVERAGE_CELLS):
            if not cells[j, i]:
                x0, y0 = i * W // COVERAGE_CELLS, j * H // COVERAGE_CELLS
                x1, y1 = (i + 1) * W // COVERAGE_CELLS, (j + 1) * H // COVERAGE_CELLS
                overlay = img[y0:y1, x0:x1].astype(np.float32)
                img[y0:y1, x0:x1] = (0.6 * overlay + 0.4 * np.array([200, 200, 255])).astype(
                    np.uint8
                )
    share = cells.mean()
    return _label(
        img,
        f"{title}: corners of every view; {share:.0%} of the {COVERAGE_CELLS}x"
        f"{COVERAGE_CELLS} cells covered (uncovered: pink)",
    )


def _residual_scatter(errors: list[ViewError], size: int = 600) -> np.ndarray:
    img = np.full((size, size, 3), 255, np.uint8)
    all_res = [r for e in errors for r in (e.camera_residuals, e.projector_residuals) if len(r)]
    extent = max((float(np.abs(r).max()) for r in all_res), default=1.0) * 1.1
    half = size // 2
    cv2.line(img, (half, 0), (half, size), (180, 180, 180), 1)
    cv2.line(img, (0, half), (size, half), (180, 180, 180), 1)
    for e in errors:
        for res, color in ((e.camera_residuals, RED), (e.projector_residuals, BLUE)):
            for r in res:
                p = (int(half + r[0] / extent * half), int(half + r[1] / extent * half))
                cv2.circle(img, p, 2, color, -1)
    return _label(img, f"residuals (px), box +-{extent:.2f}; camera red, projector blue")


def save_calibration_pictures(
    folder: str | Path, rig: Rig, observations: list[ViewObservation], errors: list[ViewError]
) -> list[Path]:
    """Write ``corners_<view>.png`` per view, ``coverage_camera.png``,
    ``coverage_projector.png`` and ``residuals.png``; returns the paths."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    scale = _residual_scale(errors, extent=0.02 * rig.camera.width)
    paths = []
    for obs, err in zip(observations, errors, strict=True):
        path = folder / f"corners_{obs.name}.png"
        write_png(path, _view_picture(obs, err, scale))
        paths.append(path)
    for name, size, sets in (
        ("camera", rig.camera.size, [o.camera_points for o in observations]),
        ("projector", rig.projector.size, [o.projector_points for o in observations]),
    ):
        path = folder / f"coverage_{name}.png"
        write_png(path, _coverage(size, sets, name))
        paths.append(path)
    path = folder / "residuals.png"
    write_png(path, _residual_scatter(errors))
    paths.append(path)
    return paths
