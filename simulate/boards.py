"""Calibration boards for the virtual rig: a printed board (chessboard or ChArUco albedo
texture on a plane) in a series of poses that a calibration needs — tilted in every
direction, at several distances, always whole in the camera's view and inside the projector's
image.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np

from ..errors import SlscanError
from ..triangulate.board import Board
from ..triangulate.bundle import BundleResult, BundleView
from ..triangulate.bundle import refine as bundle_refine
from ..triangulate.lens import pixels_to_normalized, project
from ..triangulate.rig import Rig
from .scene import Scene

BOARD_WHITE = 0.8  # albedo of the board's white paper
BOARD_BLACK = 0.06  # and of its printed black (matte laser toner)
MARGIN_SQUARES = 0.75
TILT_DEG = (20.0, 45.0)  # board tilt range of the generated poses
OFFSET = 0.12  # lateral offset range, fraction of the distance


def _srgb_encode(linear: np.ndarray) -> np.ndarray:
    a = np.clip(linear, 0, 1)
    return np.where(a <= 0.0031308, 12.92 * a, 1.055 * a ** (1 / 2.4) - 0.055)


def write_board_texture(board: Board, path: str | Path, pixels_per_square: int = 96) -> float:
    """Write the board's albedo texture (sRGB PNG) and return its side lengths' scale:
    millimetres per texture pixel."""
    img, _ = board.image(pixels_per_square, MARGIN_SQUARES)
    albedo = np.where(img > 127, BOARD_WHITE, BOARD_BLACK)
    # Mitsuba's rectangle puts the bitmap's first row at the -y edge of its uv square, which
    # :func:`board_scene` turns to the sheet's top: flip so that the print is not mirrored.
    albedo = albedo[::-1]
    cv2.imwrite(str(path), np.rint(255 * _srgb_encode(albedo)).astype(np.uint8))
    return board.square / pixels_per_square


def board_outline(board: Board) -> np.ndarray:
    """The four corners of the printed sheet (squares and margin) in the board frame, mm."""
    w, h = board.physical_size
    m = MARGIN_SQUARES * board.square
    x0, y0 = -board.square - m, -board.square - m
    x1, y1 = x0 + w + 2 * m, y0 + h + 2 * m
    return np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]], dtype=np.float64)


def board_center(board: Board) -> np.ndarray:
    nx, ny = board.corner_grid
    return np.array([(nx - 1) / 2, (ny - 1) / 2, 0.0]) * board.square


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    rvec = np.asarray(axis, float) / np.linalg.norm(axis) * angle
    return cv2.Rodrigues(rvec)[0]


def _fits(rig: Rig, points_cam: np.ndarray, margin_px: float, camera: bool = True) -> bool:
    devices = [(rig.projector, points_cam @ rig.R.T + rig.t)]
    if camera:
        devices.append((rig.camera, points_cam))
    for device, pts in devices:
        px = project(pts, device)
        if not np.all(np.isfinite(px)):
            return False
        if np.any(px < margin_px) or np.any(px[:, 0] > device.width - 1 - margin_px):
            return False
        if np.any(px[:, 1] > device.height - 1 - margin_px):
            return False
    return True


def _partly_inside(rig: Rig, corners_cam: np.ndarray, share: float) -> bool:
    """At least ``share`` of the corners inside the camera image, and all of those inside
    the projector's (lit)."""
    cam = project(corners_cam, rig.camera)
    inside = np.all(np.isfinite(cam), axis=1)
    inside &= (cam[:, 0] >= 8) & (cam[:, 0] <= rig.camera.width - 9)
    inside &= (cam[:, 1] >= 8) & (cam[:, 1] <= rig.camera.height - 9)
    if inside.mean() < share or inside.all():
        return False
    return _fits(rig, corners_cam[inside], margin_px=8, camera=False)


def predicted_uncertainty(
    board: Board, rig: Rig, poses: list[np.ndarray], noise: float = 0.05
) -> dict[str, np.ndarray]:
    """The one-sigma parameter uncertainties a calibration from these board poses would have
    with corner noise ``noise`` px (see :func:`slscan.triangulate.bundle.refine`)."""
    views, rvecs, tvecs = [], [], []
    for pose in poses:
        X = board.object_points() @ pose[:3, :3].T + pose[:3, 3]
        cam = project(X, rig.camera)
        seen = np.all((cam >= 0) & (cam <= np.array(rig.camera.size) - 1), axis=1)
        proj = project(X @ rig.R.T + rig.t, rig.projector)
        lit = seen & np.all((proj >= 0) & (proj <= np.array(rig.projector.size) - 1), axis=1)
        views.append(
            BundleView(board.object_points()[seen], cam[seen], proj[lit], np.flatnonzero(lit[seen]))
        )
        rvecs.append(cv2.Rodrigues(pose[:3, :3])[0])
        tvecs.append(pose[:3, 3].reshape(3, 1))
    start = BundleResult(
        rig.camera.K,
        rig.camera.dist,
        rig.projector.K,
        rig.projector.dist,
        rig.R,
        rig.t,
        rvecs,
        tvecs,
    )
    return bundle_refine(views, start, "k1k2", noise=noise)


def _pose_set_score(std: dict[str, np.ndarray]) -> float:
    """Principal-point variance of both devices, each against its tolerance (1 px, 2 px)."""
    cam, proj = std["camera"], std["projector"]
    return float(cam[2] ** 2 + cam[3] ** 2 + (proj[2] ** 2 + proj[3] ** 2) / 4)


def frustum_overlap(rig: Rig, distance: float, grid: int = 33) -> float:
    """Share of the camera image whose surface at ``distance`` mm (on planes facing the
    camera) lies inside the projector image: where the two frustums overlap."""
    cam = rig.camera
    xs = np.linspace(0, cam.width - 1, grid)
    ys = np.linspace(0, cam.height - 1, grid)
    pixels = np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)
    xy = pixels_to_normalized(pixels, cam)
    points = np.concatenate([xy, np.ones((len(xy), 1))], axis=1) * distance
    px = project(points @ rig.R.T + rig.t, rig.projector)
    inside = np.all(np.isfinite(px), axis=1)
    inside &= np.all((px >= 0) & (px <= np.array(rig.projector.size) - 1), axis=1)
    return float(inside.mean())


def working_distances(rig: Rig, near: float = 50.0, far: float = 20000.0) -> list[float]:
    """Distances (mm) at which to calibrate ``rig``, best first: where the camera and
    projector frustums overlap best (within 5 % of the best overlap), the middle of that range
    first (geometric middle: the range is in depth), then outwards; then, for boards too large
    for that range, the distances where at least half as much overlaps, most overlap first.
    Placing the board there, not at a fixed distance, fits rigs aimed nearer or farther than
    the default's 500 mm.

    Raises:
        SlscanError: the two images never overlap.
    """
    z = np.geomspace(near, far, 400)
    overlap = np.array([frustum_overlap(rig, d, grid=17) for d in z])
    best = overlap.max()
    if best <= 0:
        raise SlscanError(
            "the camera and projector images never overlap between "
            f"{near:.0f} and {far:.0f} mm: check the rig's R and T"
        )
    good = overlap >= 0.95 * best
    middle = float(np.sqrt(z[good].min() * z[good].max()))
    first = sorted(z[good], key=lambda d: abs(np.log(d / middle)))
    fair = np.flatnonzero(~good & (overlap >= 0.5 * best))
    then = z[fair[np.argsort(-overlap[fair], kind="stable")]]
    return [float(d) for d in (*first, *then)]


def board_poses(
    board: Board,
    rig: Rig,
    count: int,
    seed: int = 0,
    distance: float | None = None,
    partial: bool = False,
    candidates: int = 12,
) -> list[np.ndarray]:
    """``count`` board poses for calibrating ``rig``: of ``candidates`` random sets (see
    :func:`draw_board_poses`), the one whose calibration would pin the principal points down
    best (:func:`predicted_uncertainty`), as one plans the views of a real calibration.
    ``distance`` (mm, about which the poses vary): default, the first of
    :func:`working_distances` at which the board fits both images."""
    if distance is None:
        distance = _fitting_distance(board, rig, partial)
    rng = np.random.default_rng(seed)
    best, best_score = None, np.inf
    for _ in range(max(candidates, 1)):
        poses = draw_board_poses(board, rig, count, rng, distance, partial)
        if candidates <= 1:
            return poses
        score = _pose_set_score(predicted_uncertainty(board, rig, poses))
        if score < best_score:
            best, best_score = poses, score
    assert best is not None
    return best


def _fitting_distance(board: Board, rig: Rig, partial: bool) -> float:
    """The first of the working distances (about 24 of them, best first) at which one pose
    of the board can be drawn.

    Raises:
        SlscanError: at none of them.
    """
    candidates = working_distances(rig)
    tried = candidates[:: max(1, len(candidates) // 24)]
    for d in tried:
        try:
            draw_board_poses(board, rig, 1, np.random.default_rng(0), d, partial)
            return d
        except SlscanError:
            continue
    raise SlscanError(
        f"cannot place the {board} board inside both the camera and the projector image at "
        f"any distance where they overlap ({min(tried):.0f}-{max(tried):.0f} mm): use a "
        "smaller board (fewer or smaller squares)"
    )


def draw_board_poses(
    board: Board,
    rig: Rig,
    count: int,
    rng: np.random.Generator,
    distance: float = 500.0,
    partial: bool = False,
) -> list[np.ndarray]:
    """``count`` board poses (4×4, board frame → camera frame, mm) for calibrating ``rig``.

    The tilt directions go round the circle (so that the views constrain both focal lengths
    and the principal point), tilts of 20–45°, distances ±12 % about ``distance``, offsets up
    to 12 % of it; each pose is
    drawn until the whole sheet lies inside the camera image and the projector image. With
    ``partial`` (ChArUco boards only), every other view is shifted so that the camera sees
    only 40–90 % of the corners, as happens when a board is moved into the image corners.

    Raises:
        ValueError: when the board cannot be placed (too large for the rig's field of view).
    """
    if partial and board.kind != "charuco":
        raise SlscanError("partial views need a ChArUco board (a chessboard must be seen whole)")
    outline = board_outline(board)
    corners = board.object_points()
    center = board_center(board)
    poses = []
    for k in range(count):
        azimuth = 2 * math.pi * k / count + rng.uniform(-0.2, 0.2)
        cut = partial and k % 2 == 1
        for _ in range(2000):
            tilt = math.radians(rng.uniform(*TILT_DEG))
            roll = math.radians(rng.uniform(-25, 25))
            z = distance * rng.uniform(0.88, 1.12)
            tilt_axis = np.array([math.cos(azimuth), math.sin(azimuth), 0.0])
            R = _rotation(tilt_axis, tilt) @ _rotation(np.array([0, 0, 1.0]), roll)
            offset = rng.uniform(-OFFSET, OFFSET, size=2) * z
            if cut:  # towards the image edge the board tilts away from
                offset = 0.3 * z * np.array([math.cos(azimuth), math.sin(azimuth)])
                offset *= rng.uniform(0.6, 1.4)
            C = np.array([offset[0], offset[1], z])
            t = C - R @ center
            ok = (
                _partly_inside(rig, corners @ R.T + t, 0.4)
                if cut
                else _fits(rig, outline @ R.T + t, margin_px=12)
            )
            if ok:
                pose = np.eye(4)
                pose[:3, :3], pose[:3, 3] = R, t
                poses.append(pose)
                break
        else:
            raise SlscanError(
                f"cannot place the {board} board inside both the camera and the projector "
                f"image at about {distance:.0f} mm: use a smaller board (fewer or smaller squares)"
            )
    return poses


def board_scene(
    board: Board, pose: np.ndarray, texture: str | Path, ambient: float = 0.02
) -> Scene:
    """A scene of the board's sheet in ``pose`` (board → camera), textured with ``texture``
    (from :func:`write_board_texture`), nothing else in view."""
    R, t = pose[:3, :3], pose[:3, 3]
    outline = board_outline(board)
    size = outline[2, :2] - outline[0, :2]
    middle = outline.mean(axis=0)
    return Scene.from_dict(
        {
            "ambient": ambient,
            "objects": [
                {
                    "shape": "plane",
                    "point": (R @ middle + t).tolist(),
                    # Board frame: x right, y down the printed sheet, z into it.
                    "normal": (-R[:, 2]).tolist(),
                    "up": (-R[:, 1]).tolist(),
                    "size": size.tolist(),
                    "texture": str(Path(texture).resolve()),
                }
            ],
        }
    )


def save_board_pose(path: str | Path, board: Board, pose: np.ndarray) -> None:
    """The true board pose of a simulated view, JSON: ``{"board": ..., "pose": 4×4}``."""
    Path(path).write_text(json.dumps({"board": str(board), "pose": pose.tolist()}, indent=1))
