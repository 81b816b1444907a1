"""The calibration jobs: board views rendered by the virtual rig, and calibrating or
evaluating a rig from capture folders of a board under Gray code."""

from __future__ import annotations

import json
import sys
from collections import Counter
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from ..acquisition.capture_folder import (
    IMAGE_SUFFIXES,
    Capture,
    CaptureError,
    atomic_write_bytes,
    image_files,
    is_capture_folder,
    open_capture,
    read_capture,
)
from ..acquisition.simulated import simulate_capture
from ..decode import GrayCode
from ..decode.frames import FrameError
from ..decode.response import ResponseCurve, ResponseRamp, fit_response
from ..simulate.boards import (
    board_poses,
    board_scene,
    save_board_pose,
    write_board_texture,
)
from ..simulate.renderer import RenderSettings
from ..triangulate.board import Board
from ..triangulate.calibration import (
    CalibrationError,
    CalibrationResult,
    ViewError,
    ViewObservation,
    calibrate,
    evaluate,
    observe_view,
)
from ..triangulate.rig import Rig, RigFileError
from .jobs import check_frame_order
from .progress import progress_bar

BOARD_POSE_FILE = "board_pose.json"


def simulate_board_views(
    board: Board,
    rig: Rig,
    poses: int,
    out: str | Path,
    settings: RenderSettings | None = None,
    seed: int = 0,
    show_progress: bool = False,
    resume: bool = False,
    partial: bool = False,
) -> list[Path]:
    """Render ``poses`` views of ``board`` under Gray code into ``out/view_00`` ... (capture
    folders with ground truth and the true board pose ``board_pose.json``); ``partial`` cuts
    every other ChArUco view by the image edge."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    texture = out / "board_texture.png"
    write_board_texture(board, texture)
    codec = GrayCode(*rig.projector.size)
    folders = []
    for i, pose in enumerate(board_poses(board, rig, poses, seed=seed, partial=partial)):
        folder = out / f"view_{i:02d}"
        if show_progress:
            print(f"view {i + 1}/{poses}", file=sys.stderr)
        # Each view its own noise.
        view_settings = replace(settings or RenderSettings(), seed=seed + i)
        simulate_capture(
            board_scene(board, pose, texture),
            rig,
            codec,
            folder,
            view_settings,
            progress=progress_bar if show_progress else None,
            resume=resume,
        )
        save_board_pose(folder / BOARD_POSE_FILE, board, pose)
        folders.append(folder)
    return folders


def _is_view(folder: Path, layout: str) -> bool:
    if layout == "slscan":
        return is_capture_folder(folder)
    return any(p.suffix.lower() in IMAGE_SUFFIXES for p in folder.iterdir())


def expand_view_folders(folders: Sequence[str | Path], layout: str = "slscan") -> list[Path]:
    """Capture folders as given; a folder that is not a capture but whose subfolders are
    (``slscan simulate --board`` output, or kamino410's ``sample_data`` of ``capture_*``
    folders with a plain layout) stands for those subfolders."""
    out: list[Path] = []
    for f in map(Path, folders):
        if f.is_dir() and not _is_view(f, layout):
            subs = sorted(p for p in f.iterdir() if p.is_dir() and _is_view(p, layout))
            if subs:
                out += subs
                continue
        out.append(f)
    return out


def calibration_codec(capture: Capture) -> GrayCode:
    """The capture's Gray codec, decoding every lit pixel: calibration fits each corner's
    window robustly, so it is better served by all pixels with an occasional wrong one than
    by the scan decoder's partial-bit rule, which on real boards rejects most of the dark
    squares and of the pixels where stripe edges blur (half of the board in kamino410's
    captures)."""
    params = {**capture.codec_params, "robust": False}
    return GrayCode(**params)


def _first_frame_size(folder: Path) -> tuple[int, int] | None:
    """(width, height) of a folder's first image, read cheaply; None if there is none."""
    if not folder.is_dir():
        return None
    images = image_files(folder)
    if not images:
        return None
    img = cv2.imread(str(images[0]), cv2.IMREAD_UNCHANGED)
    return None if img is None else (img.shape[1], img.shape[0])


def observe_folders(
    folders: Sequence[str | Path],
    board: Board,
    layout: str = "slscan",
    projector: tuple[int, int] | None = None,
    half_window: int | None = None,
    log=print,
) -> tuple[list[ViewObservation], list[tuple[str, str]], tuple[int, int], tuple[int, int]]:
    """Decode each view and find the board in it; views that fail are reported and skipped.

    Returns:
        the observations, the skipped views ``(name, reason)``, the camera size and the
        projector size.
    """
    observations: list[ViewObservation] = []
    skipped: list[tuple[str, str]] = []
    views = expand_view_folders(folders, layout)
    # The camera is the one most views were taken with (not whichever folder sorts first).
    sizes = Counter(s for s in map(_first_frame_size, views) if s is not None)
    camera_size = sizes.most_common(1)[0][0] if sizes else None
    projector_size = None
    for folder in views:
        name = folder.name
        try:
            capture = open_capture(folder, layout, projector)
            if capture.codec_name != "gray":
                raise CalibrationError(
                    f"view {name}: the capture is coded with {capture.codec_name!r}; "
                    "calibration needs Gray-code frames of both axes (codec 'gray')"
                )
            params = capture.codec_params
            if params.get("axes", "both") != "both":
                raise CalibrationError(
                    f"view {name}: the Gray code covers only {params['axes']}; calibration "
                    "needs both projector axes"
                )
            if camera_size is not None and capture.size != camera_size:
                raise CalibrationError(
                    f"view {name}: frames are {capture.size[0]}x{capture.size[1]} but most "
                    f"views are {camera_size[0]}x{camera_size[1]}"
                )
            codec = calibration_codec(capture)
            corr = codec.decode(capture.frames)
            obs = observe_view(name, corr.white, corr.u, corr.v, corr.mask, board, half_window)
            # Frames out of order decode to confident wrong corners (a swapped pattern and
            # inverse gave a rig with 26 px held-out error): refuse the view instead.
            check_frame_order(capture, codec)
        except (CaptureError, CalibrationError, ValueError) as exc:
            skipped.append((name, str(exc)))
            log(f"skipping {exc}" if str(exc).startswith("view") else f"skipping {name}: {exc}")
            continue
        camera_size = capture.size
        projector_size = (params["width"], params["height"])
        observations.append(obs)
    if not observations:
        details = "; ".join(r for _, r in skipped)
        raise CalibrationError(f"no usable view among {len(skipped)}: {details}")
    assert camera_size is not None and projector_size is not None
    return observations, skipped, camera_size, projector_size


def format_view_table(errors: list[ViewError]) -> str:
    lines = [
        f"{'view':<16}{'corners':>8}{'in proj':>8}{'camera px':>11}{'proj px':>9}"
        f"{'stereo px':>11}{'held out':>10}"
    ]
    for e in errors:
        flag = f"  <- {e.flag}" if e.flag else ""
        lines.append(
            f"{e.name:<16}{e.corners:>8}{e.projector_corners:>8}{e.camera_rms:>11.3f}"
            f"{e.projector_rms:>9.3f}{e.stereo_rms:>11.3f}{e.held_out_rms:>10.3f}{flag}"
        )
    return "\n".join(lines)


def format_uncertainty(result: CalibrationResult) -> list[str]:
    """The parameters' one-sigma uncertainties, and warnings where the views constrain them
    poorly (principal point σ over 1 px, focal length σ over 0.2 %)."""
    std = result.std
    if not std:
        return []
    lines = []
    names = [str(n) for n in std["names"]]
    for device_name, device in (("camera", result.rig.camera), ("projector", result.rig.projector)):
        if device_name not in std:
            continue
        sd = dict(zip(names, std[device_name], strict=True))
        parts = [f"{n} {sd[n]:.2f} px" for n in ("fx", "fy", "cx", "cy")]
        parts += [f"{n} {sd[n]:.4f}" for n in names[4:]]
        lines.append(f"1-sigma {device_name}: " + ", ".join(parts))
        if max(sd["cx"], sd["cy"]) > 1.0 or sd["fx"] / device.fx > 0.002:
            lines.append(
                f"warning: the views constrain the {device_name}'s intrinsics poorly: add views "
                "tilted 30-50 degrees in other directions and reaching the image corners"
            )
    rot, tr = std["rotation_deg"], std["translation_mm"]
    lines.append(
        f"1-sigma extrinsics: rotation {np.linalg.norm(rot):.4f} deg, translation "
        f"{np.linalg.norm(tr):.3f} mm"
    )
    return lines


def result_summary(result: CalibrationResult) -> dict:
    rig = result.rig
    std = {k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in (result.std or {}).items()}
    return {
        "std": std,
        "camera_rms_px": result.camera_rms,
        "projector_rms_px": result.projector_rms,
        "stereo_rms_px": result.stereo_rms,
        "camera": {"K": rig.camera.K.tolist(), "dist": rig.camera.dist.tolist()},
        "projector": {"K": rig.projector.K.tolist(), "dist": rig.projector.dist.tolist()},
        "R": rig.R.tolist(),
        "T": rig.t.tolist(),
        "views": [
            {
                "name": e.name,
                "corners": e.corners,
                "projector_corners": e.projector_corners,
                "camera_rms_px": e.camera_rms,
                "projector_rms_px": e.projector_rms,
                "stereo_rms_px": e.stereo_rms,
                "held_out_stereo_rms_px": e.held_out_rms,
                "flag": e.flag,
            }
            for e in result.views
        ],
        "dropped": [{"name": n, "reason": r} for n, r in result.dropped],
    }


def calibrate_folders(
    folders: Sequence[str | Path],
    board: Board,
    out: str | Path | None = None,
    layout: str = "slscan",
    projector: tuple[int, int] | None = None,
    distortion: str = "k1k2",
    refine: bool = True,
    drop_bad: bool = False,
    half_window: int | None = None,
    pictures: str | Path | None = None,
    log=print,
    keep_flagged: bool = False,
) -> CalibrationResult:
    """Calibrate a rig from capture folders; write it to ``out`` (OpenCV YAML) with a
    ``.json`` summary beside it, and diagnostics PNGs into ``pictures``.

    Raises:
        CalibrationError: no usable view; or, unless ``keep_flagged``, views that look bad
            (their held-out error far above the others'): such a rig is not written, the
            message names them (``drop_bad`` leaves them out instead).
    """
    observations, skipped, camera_size, projector_size = observe_folders(
        folders, board, layout, projector, half_window, log
    )
    result = calibrate(
        observations,
        camera_size,
        projector_size,
        distortion=distortion,
        refine=refine,
        drop_bad=drop_bad,
        dropped=skipped,
    )
    flagged = [e for e in result.views if e.flag]
    if out is not None and flagged and not keep_flagged:
        raise CalibrationError(
            f"the rig was not written: {'; '.join(f'{e.name}: {e.flag}' for e in flagged)} "
            f"(stereo RMS {result.stereo_rms:.3f} px with them): rerun with --drop-bad to "
            "leave them out, or --keep-flagged to write this rig anyway"
        )
    if out is not None:
        out = Path(out)
        if out.is_file():  # keep a radiometric calibration the file already holds
            previous = Rig.load(out)
            result.rig = replace(
                result.rig,
                projector_gamma=previous.projector_gamma,
                projector_response=previous.projector_response,
            )
        result.rig.save(out)
        summary = json.dumps(result_summary(result), indent=1).encode()
        atomic_write_bytes(out.with_suffix(".json"), summary)
    if pictures is not None:
        from .calibration_pictures import save_calibration_pictures

        save_calibration_pictures(pictures, result.rig, result.observations, result.views)
    return result


def evaluate_folders(
    rig_path: str | Path,
    folders: Sequence[str | Path],
    board: Board,
    layout: str = "slscan",
    projector: tuple[int, int] | None = None,
    half_window: int | None = None,
    pictures: str | Path | None = None,
    log=print,
) -> list[ViewError]:
    """Reprojection errors of a rig on views that were not used to calibrate it."""
    observations, _, camera_size, projector_size = observe_folders(
        folders, board, layout, projector, half_window, log
    )
    rig = Rig.load(rig_path, projector_size=projector_size)
    if rig.camera.size != camera_size or rig.projector.size != projector_size:
        raise CalibrationError(
            f"rig {rig_path} is for a {rig.camera.width}x{rig.camera.height} camera and a "
            f"{rig.projector.width}x{rig.projector.height} projector, but the views are "
            f"{camera_size[0]}x{camera_size[1]} and {projector_size[0]}x{projector_size[1]}"
        )
    errors = evaluate(rig, observations)
    if pictures is not None:
        from .calibration_pictures import save_calibration_pictures

        save_calibration_pictures(pictures, rig, observations, errors)
    return errors


def calibrate_response(
    capture_folder: str | Path, out: str | Path, base_rig: str | Path | None = None
) -> tuple[ResponseCurve, Path]:
    """Fit the projector response to a ramp capture and store it in a rig file.

    The geometry comes from ``base_rig``, else from ``out`` when it exists, else from the
    capture's own rig file.

    Raises:
        CaptureError: the capture is not a ramp; RigFileError: no rig to add the response to.
    """
    capture = read_capture(capture_folder)
    if capture.codec_name != "ramp":
        raise CaptureError(
            f"capture {capture.folder} holds {capture.codec_name!r} patterns; the response "
            "needs a ramp: slscan simulate/capture --codec ramp"
        )
    ramp = ResponseRamp(**capture.codec_params)
    try:
        curve = fit_response(capture.frames, ramp.level_values())
    except FrameError as exc:
        raise CaptureError(f"capture {capture.folder}: {exc}") from None
    out = Path(out)
    source = Path(base_rig) if base_rig else out if out.is_file() else capture.rig_path
    if source is None:
        raise RigFileError(
            f"no rig to store the response in: {out} does not exist and capture "
            f"{capture.folder} has no rig file; pass --rig RIG.yml"
        )
    rig = Rig.load(source)
    replace(rig, projector_gamma=curve.gamma, projector_response=curve.lut).save(out)
    return curve, out
