"""The jobs behind the ``slscan`` subcommands, callable from tests and scripts."""

from __future__ import annotations

import math
import sys
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..acquisition.capture_folder import Capture, CaptureError, read_capture
from ..decode import CodecError, Correspondence, make_codec
from ..decode.frames import FrameError
from ..simulate.ground_truth import GroundTruth
from ..triangulate.rig import Rig, RigFileError
from .progress import progress_bar

if TYPE_CHECKING:
    from ..decode import Codec
    from ..simulate.renderer import RenderSettings
    from ..simulate.scene import Scene
    from ..triangulate.rangemap import RangeMap


def simulate_capture(*args, **kwargs) -> Path:
    """:func:`slscan.acquisition.simulated.simulate_capture`, imported when first used (it
    brings Mitsuba, SciPy and the renderer, which decoding and triangulating do not need)."""
    from ..acquisition.simulated import simulate_capture as simulate

    return simulate(*args, **kwargs)


def simulate_views(
    scene: Scene,
    rig: Rig,
    codec: Codec,
    out: str | Path,
    motions: list[np.ndarray],
    settings: RenderSettings | None = None,
    show_progress: bool = False,
    resume: bool = False,
    turntable: tuple[np.ndarray, np.ndarray] | None = None,
) -> list[Path]:
    """One capture folder per view, ``out/view_00`` …: the scene's objects carried by each
    motion (see :mod:`slscan.simulate.views`), each view's pose in its ground truth, and
    ``out/true_poses.json`` (view name → pose, the answer registration should give).

    ``turntable`` (axis, centre) says the motions are turntable steps of 360°/N: each
    manifest then records its angle."""
    from ..registration.poses import save_poses
    from ..simulate.views import view_pose

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    folders = []
    poses = {}
    for k, motion in enumerate(motions):
        name = f"view_{k:0{max(2, len(str(len(motions) - 1)))}d}"
        if show_progress:
            print(f"view {k + 1}/{len(motions)}", file=sys.stderr)
        pose = view_pose(motion)
        table = None
        if turntable is not None:
            table = (turntable[0], turntable[1], 360.0 * k / len(motions))
        folders.append(
            simulate_capture(
                scene.moved(motion),
                rig,
                codec,
                out / name,
                settings,
                progress_bar if show_progress else None,
                resume,
                pose,
                table,
            )
        )
        poses[name] = pose
    save_poses(out / "true_poses.json", poses, "view_00", {"source": "slscan simulate"})
    return folders


def simulate_turntable(
    scene: Scene,
    rig: Rig,
    codec: Codec,
    out: str | Path,
    views: int = 8,
    axis: tuple[float, float, float] = (0.0, 1.0, 0.0),
    settings: RenderSettings | None = None,
    show_progress: bool = False,
    resume: bool = False,
) -> list[Path]:
    """``views`` turntable views of ``scene`` (about ``axis`` through the scene's centre,
    each manifest recording its angle): :func:`simulate_views` of turntable steps."""
    from ..simulate.views import turntable_motions

    a, center = np.asarray(axis, float), scene.center()
    motions = turntable_motions(views, a, center)
    return simulate_views(
        scene, rig, codec, out, motions, settings, show_progress, resume, (a, center)
    )


def codec_for(capture: Capture) -> Codec:
    if capture.codec_name == "ramp":
        raise CodecError(
            f"capture {capture.folder} is a projector response ramp, not a scan: use "
            "slscan calibrate-response"
        )
    return make_codec(capture.codec_name, **capture.codec_params)


def decode_capture(capture: Capture, rig: Rig | None = None) -> Correspondence:
    """Decode a capture with the codec and parameters its manifest names; ``rig`` (default:
    the capture's rig file, where it has one) orients the frame-order check.

    Raises:
        CaptureError: with the folder named, when the frames do not fit the codec, or when
            not one pixel decodes (with the likely cause: dark, saturated or flat frames).
    """
    codec = codec_for(capture)
    order_check = _frame_order_beside(capture, codec, rig)
    try:
        corr = _decode(codec, capture.frames)
    except FrameError as exc:
        if order_check is not None:  # its frames are as bad: the decode's error is the one
            order_check.cancel() or order_check.exception()
        raise CaptureError(f"capture {capture.folder}: {exc}") from None
    # Frames out of order say so first.
    if order_check is None:
        check_frame_order(capture, codec, rig)
    else:
        order_check.result()
    if not corr.mask.any():
        _check_channel_order(capture, codec, corr)
        raise CaptureError(
            f"capture {capture.folder}: not one pixel decoded ({capture.codec_name}): "
            f"{likely_cause(capture)}"
        )
    _check_channel_order(capture, codec, corr)
    return corr


def _decode(codec: Codec, frames: np.ndarray | list[np.ndarray]) -> Correspondence:
    """``codec.decode(frames)``; for frames held in a frame file (a capture too large for
    memory), in bands of rows where the codec can, else after reading them into memory."""
    from ..acquisition.frame_file import is_frame_file, release

    if not is_frame_file(frames):
        return codec.decode(frames)
    from ..decode.bands import decode_in_bands, decodes_in_bands

    if decodes_in_bands(codec, frames):
        return decode_in_bands(codec, frames, progress=progress_bar("decoding rows"))
    whole = np.array(frames)
    release(frames)
    return codec.decode(whole)


def _frame_order_beside(capture: Capture, codec: Codec, rig: Rig | None) -> Future | None:
    """:func:`check_frame_order` started on a second thread, to run while the capture
    decodes, where the kernels are the one-thread builds made ahead of time (they release
    the GIL); None where Numba's kernels run (they use every core already: the check then
    runs after the decode)."""
    from ..compiled import runs_ahead_of_time

    if not runs_ahead_of_time():
        return None
    pool = ThreadPoolExecutor(1, thread_name_prefix="slscan-order-check")
    future = pool.submit(check_frame_order, capture, codec, rig)
    pool.shutdown(wait=False)
    return future


def _check_channel_order(capture: Capture, codec: Codec, corr: Correspondence) -> None:
    """A one-shot colour frame stored with its channels swapped (OpenCV's BGR read as RGB)
    decodes a few pixels, all wrong. Where a colour frame decodes poorly (under 30 % of the
    image), decoding it as BGR tells: refused if that decodes twice as many pixels."""
    frame = capture.frames[0]
    # By name: importing the De Bruijn decoder (and SciPy) to rule it out costs 0.15 s.
    if codec.name != "debruijn" or frame.ndim != 3 or corr.mask.mean() >= 0.3:
        return
    try:
        swapped = codec.decode([np.ascontiguousarray(frame[..., ::-1])])
    except FrameError:
        return
    if swapped.mask.sum() > 2 * corr.mask.sum():
        raise CaptureError(
            f"capture {capture.folder}: the colour channels look swapped: read as BGR, the "
            f"frame decodes {int(swapped.mask.sum())} pixels instead of {int(corr.mask.sum())}"
            " (store frames as RGB, or convert with cv2.cvtColor before saving)"
        )


def check_frame_order(capture: Capture, codec: Codec, rig: Rig | None = None) -> None:
    """Refuse a Gray / XOR, phase-shift or triangular capture whose frames are out of order
    (it would decode to a confident, wrong map): see :mod:`slscan.decode.frame_order` and
    :mod:`slscan.decode.periodic_order`. The rig (``rig``, else the capture's own when it has
    one) says which way the decoded values must run. (A one-shot De Bruijn capture has no
    order.)"""
    from ..decode.frame_order import check_gray_order, expected_directions
    from ..decode.gray import GrayCode
    from ..decode.periodic_order import check_periodic_order
    from ..decode.phase_shift import PhaseShift
    from ..decode.triangular import Triangular

    if isinstance(codec, GrayCode):
        check = check_gray_order
    elif isinstance(codec, (PhaseShift, Triangular)):
        check = check_periodic_order
    else:
        return
    if rig is None and capture.rig_path is not None and capture.rig_path.is_file():
        try:
            rig = Rig.load(capture.rig_path)
        except RigFileError:
            rig = None  # a bad rig is reported where it is used
    directions = None if rig is None else expected_directions(rig)
    names = capture.pattern_names
    names = names if len(names) == len(capture.frames) else None
    report = check(codec, _order_check_frames(capture.frames), names, directions)
    if not report.ok:
        raise CaptureError(
            f"capture {capture.folder}: the frames look out of order: {report.problem}"
        )


ORDER_CHECK_PIXELS = 1.5e6  # pixels a frame file's frame-order check reads per frame


def _order_check_frames(frames: np.ndarray | list[np.ndarray]) -> np.ndarray | list[np.ndarray]:
    """The frames the frame-order check reads: all of them, but from a frame file (a capture
    too large for memory) every k-th row and column, at most :data:`ORDER_CHECK_PIXELS`
    per frame, in memory (the check's statistics are fractions of the pixels, and sampled so
    the steps between neighbours are those of the captures its limits were measured on)."""
    from ..acquisition.frame_file import decimated, is_frame_file

    if not is_frame_file(frames):
        return frames
    height, width = frames.shape[1:3]
    return decimated(frames, max(1, math.ceil(math.sqrt(height * width / ORDER_CHECK_PIXELS))))


LEVEL_ROWS = 128  # rows of the white and black frames a poor decode's check reads at once
POOR_DECODE = 0.5  # decoded share of the lit pixels under which a decode is called poor


def _has_levels(capture: Capture) -> bool:
    """Whether the capture starts with white and black frames."""
    return len(capture.frames) >= 2 and capture.pattern_names[:2] == ["white", "black"]


def _levels(capture: Capture, rows: slice = slice(None)) -> tuple[np.ndarray, np.ndarray] | None:
    """The white and black frames (fraction of full scale, the brightest channel; of
    ``rows`` only, where given), where the capture has them."""
    from ..decode.frames import full_scale

    if not _has_levels(capture):
        return None
    scale = float(full_scale(capture.frames[0].dtype))
    white = np.asarray(capture.frames[0][rows], np.float32) / scale
    black = np.asarray(capture.frames[1][rows], np.float32) / scale
    if white.ndim == 3:
        white, black = white.max(axis=2), black.max(axis=2)
    return white, black


def likely_cause(capture: Capture) -> str:
    """The likely cause of a poor decode, from the frames' levels and the codec: a black
    capture, saturation, ambient light, low contrast, or a linear projector assumed of one
    with a gamma."""
    from ..decode.frames import full_scale

    frames = capture.frames
    scale = full_scale(frames[0].dtype)
    brightest = max(float(np.percentile(f, 99)) for f in frames) / scale
    if brightest < 0.05:
        return f"the frames are nearly black (99th percentile {brightest:.1%} of full scale)"
    levels = _levels(capture)
    if levels is not None:
        white, black = levels
        lit = white - black >= 0.02
        seen = lit if lit.sum() >= 100 else np.ones_like(lit)
        saturated = float(np.mean(white[seen] >= 0.98))
        ambient = float(np.median(black[seen] / np.maximum(white[seen], 1e-6)))
        contrast = float(np.median(white[seen] - black[seen]))
    else:  # one shot: from the frame alone, the pattern's swing across the image
        saturated = max(float(np.mean(f >= 0.98 * scale)) for f in frames)
        sample = np.asarray(frames[0], np.float32).reshape(-1)[::97] / scale
        ambient = 0.0
        contrast = float(np.percentile(sample, 99) - np.percentile(sample, 1))
    if saturated > 0.1:
        return f"{saturated:.0%} of the pixels are saturated in the white frame: lower the exposure"
    if ambient > 0.5:
        return (
            f"the black frame is {ambient:.0%} as bright as the white one: ambient light "
            "(darken the room, or shorten the exposure)"
        )
    if contrast < 0.1:
        return (
            f"low contrast: the patterns change the image by {contrast:.1%} of full scale (is "
            "the projector on, in focus and aimed at the scene? raise the exposure)"
        )
    from ..decode.parameters import assumes_linear_projector

    params = capture.codec_params
    linear = assumes_linear_projector(capture.codec_name, params.get("steps"))
    if linear and params.get("gamma", 1.0) == 1.0 and params.get("response") is None:
        return (
            f"the {capture.codec_name} codec assumes a linear projector and its patterns were "
            "not pre-compensated (--precompensate-gamma, or slscan calibrate-response and "
            "--response-from)"
        )
    return "check the frame order, the codec parameters and the projector size"


def decode_diagnosis(capture: Capture, corr: Correspondence) -> str | None:
    """A one-line warning for a poor decode (under ``POOR_DECODE`` of the pixels the
    projector lights, or of all pixels where it seems to light none), with its likely cause;
    None otherwise."""
    if not _has_levels(capture):
        return None
    # By blocks of rows: float copies of two whole frames were the decode command's peak
    # memory (it follows the decode, whose outputs are all still held).
    height = capture.frames[0].shape[0]
    lit = np.empty(capture.frames[0].shape[:2], bool)
    for start in range(0, height, LEVEL_ROWS):
        white, black = _levels(capture, slice(start, start + LEVEL_ROWS))
        lit[start : start + LEVEL_ROWS] = white - black >= 0.02
    if lit.sum() < 100:
        lit = np.ones_like(lit)
    share = float((corr.mask & lit).sum() / lit.sum())
    if share >= POOR_DECODE:
        return None
    return (
        f"warning: decoded only {share:.1%} of the {int(lit.sum())} pixels the projector "
        f"lights: {likely_cause(capture)}"
    )


def load_rig(capture: Capture, rig_path: str | Path | None = None) -> Rig:
    """The rig given, or the capture's own rig file; checked against the frame size."""
    path = Path(rig_path) if rig_path is not None else capture.rig_path
    if path is None:
        raise RigFileError(f"capture {capture.folder} has no rig file: pass --rig FILE")
    params = capture.codec_params
    projector = (params["width"], params["height"]) if "width" in params else None
    rig = Rig.load(path, projector_size=projector)
    w, h = capture.size
    if rig.camera.size != (w, h):
        raise RigFileError(
            f"rig {path} is for a {rig.camera.width}x{rig.camera.height} camera but the "
            f"frames of {capture.folder} are {w}x{h}: use the rig calibrated for this camera"
        )
    return rig


def reconstruct(
    folder: str | Path | Capture,
    rig_path: str | Path | None = None,
    method: str = "auto",
    reject: bool = True,
) -> tuple[RangeMap, Correspondence, Capture]:
    """Decode and triangulate one capture (a folder, or a capture already read); ``reject``
    removes flying pixels and isolated points."""
    capture = folder if isinstance(folder, Capture) else read_capture(folder)
    rig = load_rig(capture, rig_path)
    codec = codec_for(capture)
    if (codec.width, codec.height) != rig.projector.size:
        raise RigFileError(
            f"the capture's patterns are for a {codec.width}x{codec.height} projector but the "
            f"rig's projector is {rig.projector.width}x{rig.projector.height}"
        )
    corr = decode_capture(capture, rig)
    from ..triangulate.rangemap import RangeMap  # with its kernels: after the frames are read

    rangemap = RangeMap.from_correspondence(rig, corr, method, reject=reject)
    if rangemap.count == 0:
        raise CaptureError(
            f"capture {capture.folder}: {int(corr.mask.sum())} pixels decoded but not one point "
            "triangulated: the rig does not fit this capture (check the rig file)"
        )
    return rangemap, corr, capture


def load_ground_truth(capture: Capture) -> GroundTruth | None:
    path = capture.ground_truth_path
    return GroundTruth.load(path) if path is not None and path.is_file() else None
