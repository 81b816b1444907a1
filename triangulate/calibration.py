"""Projector-camera calibration from views of a board under Gray code.

Per view (:func:`observe_view`): the board's corners in the white frame give camera points;
a local homography fit of the decoded projector coordinates around each corner gives projector
points (:mod:`.projector_corners`). Then (:func:`calibrate`):

1. camera intrinsics and board poses from the camera points of every view (OpenCV
   ``calibrateCamera``);
2. the projector, as an inverse camera: the camera's board poses place each corner in 3-D, so
   its projection matrix follows linearly (DLT over all views) and splits into intrinsics and
   extrinsics (:mod:`.bundle` says why not OpenCV's projector calibration);
3. all parameters refined together over both devices' reprojection errors (with ``refine``
   off, only the projector's intrinsics and extrinsics, the camera's kept);
4. per-view reprojection errors; views far worse than the rest are flagged and, on request,
   dropped and the calibration redone without them.

:func:`evaluate` measures a given rig on views that were not used to calibrate it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.optimize import least_squares

from ..errors import SlscanError
from .board import Board
from .bundle import BundleResult, BundleView, projector_from_dlt
from .bundle import refine as bundle_refine
from .projector_corners import corner_spacing, fit_projector_corners
from .rig import Device, Rig

MIN_VIEWS = 3
DISTORTION_MODELS = {
    "none": cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
    "k1": cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
    "k1k2": cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
    "k1k2p": cv2.CALIB_FIX_K3,
    "full": 0,
}


class CalibrationError(SlscanError):
    """Calibration cannot proceed: too few usable views, board not found, degenerate data."""


@dataclass
class ViewObservation:
    """What one view contributes: board corners in the camera and in the projector.

    Attributes:
        name: the view's name (its folder).
        object_points: (N, 3) board-frame corners, mm.
        camera_points: (N, 2) camera pixels.
        projector_points: (N, 2) projector pixels, NaN where the local fit failed.
        fit_residual: (N,) RMS of the local homography fit, projector px.
        white: the white frame as 8-bit grey (for diagnostics).
        half_window: the local fit's half window, camera px.
    """

    name: str
    object_points: np.ndarray
    camera_points: np.ndarray
    projector_points: np.ndarray
    fit_residual: np.ndarray
    white: np.ndarray
    half_window: int

    @property
    def projector_valid(self) -> np.ndarray:
        return np.all(np.isfinite(self.projector_points), axis=1)


@dataclass
class ViewError:
    """Reprojection errors of one view, pixels (RMS of the 2-D error), and its residuals.

    ``held_out_rms`` is the view's stereo RMS under a calibration made without it (when
    there were enough views to leave it out; without the worst view too, where that one
    spoiled the judgement); ``flag`` says why a view looks bad.
    """

    name: str
    corners: int
    projector_corners: int
    camera_rms: float
    projector_rms: float
    stereo_rms: float
    camera_residuals: np.ndarray = field(repr=False)
    projector_residuals: np.ndarray = field(repr=False)
    flag: str = ""
    held_out_rms: float = float("nan")


@dataclass
class CalibrationResult:
    """A calibrated rig with its errors.

    Attributes:
        rig: the calibrated rig.
        views: errors of the views used, in their order.
        camera_rms: the camera's calibration alone, px; projector_rms: the projector's
            corners in the final joint solution, px.
        stereo_rms: the final stereo RMS over both devices, px (OpenCV's definition, as other
            procam tools report it).
        dropped: ``(view, reason)`` for views not used.
        observations: the views used.
        std: one-sigma uncertainties of the parameters from the joint fit (``names`` of the
            intrinsics; ``camera``, ``projector`` in px or unitless for distortion;
            ``rotation_deg``, ``translation_mm``): how well the views constrain the rig.
    """

    rig: Rig
    views: list[ViewError]
    camera_rms: float
    projector_rms: float
    stereo_rms: float
    dropped: list[tuple[str, str]]
    observations: list[ViewObservation] = field(repr=False)
    std: dict[str, np.ndarray] | None = None


def white_to_uint8(white: np.ndarray) -> np.ndarray:
    """A white frame as float in [0, 1] (NaN allowed) → 8-bit grey for board detection."""
    return np.clip(np.nan_to_num(np.asarray(white, dtype=np.float64)) * 255 + 0.5, 0, 255).astype(
        np.uint8
    )


def refine_corners(gray: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """Refine sector-detector corners by OpenCV's gradient-orthogonality corner refinement
    (halves their error on the simulator's renders: 0.12 → 0.05 px RMS)."""
    half = int(np.clip(round(0.15 * corner_spacing(pixels)), 3, 11))
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4)
    refined = cv2.cornerSubPix(
        gray, pixels.astype(np.float32).reshape(-1, 1, 2).copy(), (half, half), (-1, -1), criteria
    )
    return refined.reshape(-1, 2).astype(np.float64)


def observe_view(
    name: str,
    white: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    mask: np.ndarray,
    board: Board,
    half_window: int | None = None,
) -> ViewObservation:
    """Detect the board in a view and find its corners in the projector.

    Args:
        white: the white frame, float in [0, 1] (``H×W``).
        u, v, mask: the view's decoded projector coordinates.
        half_window: local-fit half window, camera px (default: 40 % of the corner spacing,
            clipped to [4, 40]).

    Raises:
        CalibrationError: when the board is not found, naming the view.
    """
    gray = white_to_uint8(white)
    det = board.detect(gray)
    if det is None:
        raise CalibrationError(
            f"view {name}: board {board} not found in the white frame (check --board: "
            "chess counts inner corners COLSxROWS; is the whole board lit and in focus?)"
        )
    # ChArUco corners come refined by the detector (a second refinement is disturbed by the
    # markers next to each corner).
    pixels = refine_corners(gray, det.pixels) if board.kind == "chess" else det.pixels
    spacing = corner_spacing(pixels)
    if half_window is None:
        half_window = int(np.clip(round(0.4 * spacing), 4, 40))
    fit = fit_projector_corners(u, v, mask, pixels, half_window, min_inlier_fraction=0.2)
    return ViewObservation(
        name,
        board.object_points()[det.ids],
        pixels,
        fit.pixels,
        fit.residual,
        gray,
        half_window,
    )


# ---------------------------------------------------------------------------- calibration
def _f32(points: np.ndarray, dims: int) -> np.ndarray:
    return np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 1, dims)


def _intrinsics(
    objects: list[np.ndarray], images: list[np.ndarray], size: tuple[int, int], flags: int
) -> tuple[float, np.ndarray, np.ndarray, list[np.ndarray], list[np.ndarray]]:
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(
        [_f32(o, 3) for o in objects],
        [_f32(i, 2) for i in images],
        size,
        None,
        None,
        flags=flags,
        criteria=criteria,
    )
    rvecs = [np.asarray(r, float).reshape(3, 1) for r in rvecs]
    tvecs = [np.asarray(t, float).reshape(3, 1) for t in tvecs]
    return float(rms), K, dist.ravel()[:5], rvecs, tvecs


def _project(obj: np.ndarray, rvec: np.ndarray, tvec: np.ndarray, dev: Device) -> np.ndarray:
    px, _ = cv2.projectPoints(obj.astype(np.float64), rvec, tvec, dev.K, dev.dist)
    return px.reshape(-1, 2)


def rms_px(residuals: np.ndarray) -> float:
    """RMS length of 2-D residuals (N, 2), px; NaN for none."""
    return float(np.sqrt(np.mean(np.sum(residuals**2, axis=1)))) if len(residuals) else np.nan


def _view_error(obs: ViewObservation, rig: Rig, rvec: np.ndarray, tvec: np.ndarray) -> ViewError:
    """Errors of a view given the board pose ``(rvec, tvec)`` (board → camera)."""
    ok = obs.projector_valid
    cam_res = _project(obs.object_points, rvec, tvec, rig.camera) - obs.camera_points
    R_board = cv2.Rodrigues(rvec)[0]
    R_p = rig.R @ R_board
    t_p = rig.R @ tvec.ravel() + rig.t
    proj_res = (
        _project(obs.object_points[ok], cv2.Rodrigues(R_p)[0], t_p, rig.projector)
        - obs.projector_points[ok]
    )
    # Stereo RMS as OpenCV's stereoCalibrate: over the corners both devices saw.
    both = np.concatenate([cam_res[ok], proj_res])
    return ViewError(
        obs.name,
        len(obs.camera_points),
        int(ok.sum()),
        rms_px(cam_res),
        rms_px(proj_res),
        rms_px(both),
        cam_res,
        proj_res,
    )


def _flag_bad_views(
    views: list[ViewObservation],
    errors: list[ViewError],
    factor: float,
    calibrate_without,
) -> None:
    """Flag views that disagree with the others.

    A bad view pulls the joint solution towards itself and spreads its error over the other
    views, so each view is judged against a calibration made *without* it (leave one out):
    its held-out stereo RMS against that calibration's own RMS. Without a bad view the two
    are close; a bad view's held-out error is many times the clean calibration's. A bad view
    also spoils the calibrations that judge the others, so when several are flagged, each but
    the worst is judged again with the worst left out too, and cleared if it then agrees.
    """
    ratios = {}
    for i, e in enumerate(errors):
        if len(views) > MIN_VIEWS:
            rig, reference = calibrate_without(i)
            e.held_out_rms = evaluate(rig, [views[i]])[0].stereo_rms
            held = e.held_out_rms
        else:  # too few views to leave one out: compare with the median of the others
            held = e.stereo_rms
            reference = float(np.median([o.stereo_rms for o in errors if o is not e]))
        if held > max(factor * reference, reference + 0.25):
            what = "held-out stereo RMS" if len(views) > MIN_VIEWS else "stereo RMS"
            e.flag = (
                f"{what} {held:.3f} px is over {factor:g}x the {reference:.3f} px of the "
                "other views"
            )
            ratios[i] = held / max(reference, 1e-9)
        elif e.projector_corners < 0.5 * e.corners:
            e.flag = f"only {e.projector_corners} of {e.corners} corners found in the projector"
    if len(ratios) > 1 and len(views) - 2 >= MIN_VIEWS:
        worst = max(ratios, key=ratios.get)
        for i in ratios:
            if i == worst:
                continue
            rig, reference = calibrate_without(i, worst)
            held = evaluate(rig, [views[i]])[0].stereo_rms
            if held <= max(factor * reference, reference + 0.25):
                errors[i].flag = ""
                errors[i].held_out_rms = held


def calibrate(
    observations: list[ViewObservation],
    camera_size: tuple[int, int],
    projector_size: tuple[int, int],
    distortion: str = "k1k2",
    refine: bool = True,
    drop_bad: bool = False,
    bad_view_factor: float = 3.0,
    dropped: list[tuple[str, str]] | None = None,
) -> CalibrationResult:
    """Calibrate camera, projector and their extrinsics from board views.

    Args:
        observations: views from :func:`observe_view`.
        camera_size, projector_size: (width, height) in pixels.
        distortion: which distortion terms to estimate for both devices: ``none``, ``k1``,
            ``k1k2``, ``k1k2p`` (k1, k2, p1, p2; default) or ``full`` (adds k3).
        refine: refine all intrinsics and extrinsics together after the stereo step.
        drop_bad: drop the worst flagged view and recalibrate, until no view is flagged
            (or only three are left).
        bad_view_factor: a view is flagged when its held-out stereo RMS exceeds this many
            times the stereo RMS of the calibration without it (and by at least 0.25 px).
        dropped: views already excluded by the caller, ``(name, reason)``; reported back.

    Raises:
        CalibrationError: with fewer than three usable views, or when OpenCV fails.
    """
    if distortion not in DISTORTION_MODELS:
        raise CalibrationError(
            f"unknown distortion model {distortion!r}; use one of {', '.join(DISTORTION_MODELS)}"
        )
    dropped = list(dropped or [])
    usable = []
    for obs in observations:
        if obs.projector_valid.sum() < 6:
            dropped.append(
                (obs.name, f"only {int(obs.projector_valid.sum())} corners in the projector")
            )
        else:
            usable.append(obs)
    if len(usable) < MIN_VIEWS:
        skipped = "; ".join(f"{n}: {r}" for n, r in dropped) or "none"
        raise CalibrationError(
            f"too few usable views: {len(usable)} (need at least {MIN_VIEWS}); views skipped: "
            f"{skipped}"
        )
    try:
        result = _calibrate_once(usable, camera_size, projector_size, distortion, refine)
    except cv2.error as exc:
        raise CalibrationError(f"OpenCV calibration failed: {exc.err}") from None
    rig, cam_rms, proj_rms, stereo_rms, errors, std = result

    def calibrate_without(*skip: int) -> tuple[Rig, float]:
        rest = [o for k, o in enumerate(usable) if k not in skip]
        out = _calibrate_once(rest, camera_size, projector_size, distortion, refine)
        return out[0], out[3]

    _flag_bad_views(usable, errors, bad_view_factor, calibrate_without)
    bad = [e for e in errors if e.flag]
    if drop_bad and bad and len(usable) > MIN_VIEWS:
        # One at a time, worst first: a bad view also makes its neighbours look worse.
        worst = max(bad, key=lambda e: e.held_out_rms if np.isfinite(e.held_out_rms) else 0)
        dropped.append((worst.name, worst.flag))
        return calibrate(
            [o for o in usable if o.name != worst.name],
            camera_size,
            projector_size,
            distortion,
            refine,
            drop_bad=True,
            bad_view_factor=bad_view_factor,
            dropped=dropped,
        )
    return CalibrationResult(rig, errors, cam_rms, proj_rms, stereo_rms, dropped, usable, std)


def _calibrate_once(
    views: list[ViewObservation],
    camera_size: tuple[int, int],
    projector_size: tuple[int, int],
    distortion: str,
    refine: bool,
) -> tuple[Rig, float, float, float, list[ViewError], dict | None]:
    objects = [o.object_points for o in views]
    cam_rms, Kc, dc, rvecs, tvecs = _intrinsics(
        objects, [o.camera_points for o in views], camera_size, DISTORTION_MODELS[distortion]
    )
    # The camera's board poses put every corner in 3-D: the projector follows linearly.
    corners_cam, corners_proj = [], []
    for o, r, t in zip(views, rvecs, tvecs, strict=True):
        ok = o.projector_valid
        corners_cam.append(o.object_points[ok] @ cv2.Rodrigues(r)[0].T + np.ravel(t))
        corners_proj.append(o.projector_points[ok])
    try:
        Kp, R, t = projector_from_dlt(np.vstack(corners_cam), np.vstack(corners_proj))
    except ValueError as exc:
        raise CalibrationError(f"cannot initialise the projector: {exc}") from None
    bundle_views = [
        BundleView(
            o.object_points,
            o.camera_points,
            o.projector_points[o.projector_valid],
            np.flatnonzero(o.projector_valid),
        )
        for o in views
    ]
    start = BundleResult(Kc, dc, Kp, np.zeros(5), R, t, list(rvecs), list(tvecs))
    out = bundle_refine(bundle_views, start, distortion, refine_camera=refine)
    rig = Rig(
        Device(out.Kc, out.dc, camera_size), Device(out.Kp, out.dp, projector_size), out.R, out.t
    )
    errors = [
        _view_error(o, rig, r, tv) for o, r, tv in zip(views, out.rvecs, out.tvecs, strict=True)
    ]
    proj_res = np.concatenate([e.projector_residuals for e in errors])
    # Stereo RMS as OpenCV's stereoCalibrate defines it: both devices, the common corners.
    common = np.concatenate(
        [
            np.concatenate([e.camera_residuals[o.projector_valid], e.projector_residuals])
            for e, o in zip(errors, views, strict=True)
        ]
    )
    return rig, cam_rms, rms_px(proj_res), rms_px(common), errors, out.std


# ---------------------------------------------------------------------------- evaluation
def board_pose(obs: ViewObservation, rig: Rig) -> tuple[np.ndarray, np.ndarray]:
    """The board pose (rvec, tvec: board → camera) that minimises the reprojection error in
    both devices for a fixed rig: PnP in the camera, then least squares over both."""
    ok, rvec, tvec = cv2.solvePnP(
        obs.object_points.astype(np.float64),
        obs.camera_points.astype(np.float64),
        rig.camera.K,
        rig.camera.dist,
        flags=cv2.SOLVEPNP_ITERATIVE,
    )
    if not ok:
        raise CalibrationError(f"view {obs.name}: cannot find the board pose")

    def residuals(x: np.ndarray) -> np.ndarray:
        e = _view_error(obs, rig, x[:3].reshape(3, 1), x[3:].reshape(3, 1))
        return np.concatenate([e.camera_residuals.ravel(), e.projector_residuals.ravel()])

    x = least_squares(residuals, np.concatenate([rvec.ravel(), tvec.ravel()]), method="lm").x
    return x[:3].reshape(3, 1), x[3:].reshape(3, 1)


def evaluate(rig: Rig, observations: list[ViewObservation]) -> list[ViewError]:
    """Reprojection errors of ``rig`` on views (not used to calibrate it): each view's board
    pose is fitted to both devices with the rig fixed, so only the rig's errors remain."""
    errors = []
    for obs in observations:
        if obs.projector_valid.sum() < 4:
            raise CalibrationError(f"view {obs.name}: too few corners found in the projector")
        rvec, tvec = board_pose(obs, rig)
        errors.append(_view_error(obs, rig, rvec, tvec))
    return errors
