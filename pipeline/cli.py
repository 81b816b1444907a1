"""The ``slscan`` command line: a thin layer over the library's jobs."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from ..allocator import reuse_freed_memory  # light: ctypes
from ..compiled import prefer_ahead_of_time, skip_numba_blas_probe  # light: os, signal, threading
from ..errors import SlscanError
from .progress import progress_bar, stage_progress  # light: sys and time only

if TYPE_CHECKING:
    from ..decode import Codec
    from ..triangulate.board import Board

# Heavy modules (OpenCV, SciPy, Mitsuba, Numba kernels) are imported by the commands that use
# them, so that `slscan --help` and a bad option answer at once.

# The codec families and capture layouts, named here for the parser without importing them
# (tests check that they match decode.CODECS and capture_folder.LAYOUTS).
CODEC_NAMES = ("gray", "xor02", "xor04", "phase", "triangular", "debruijn")
LAYOUT_NAMES = ("slscan", "opencv-graycode")


# Everything the projector can show: the codecs, and the response ramp.
PATTERN_FAMILIES = [*CODEC_NAMES, "ramp"]


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected WIDTHxHEIGHT, e.g. 1280x800, got {text!r}"
        ) from None
    if w < 2 or h < 2:
        raise argparse.ArgumentTypeError(f"size must be at least 2x2, got {text!r}")
    if w > 16384 or h > 16384:  # a pattern sequence that large does not fit in memory
        raise argparse.ArgumentTypeError(
            f"{text!r} is larger than any projector or camera (at most 16384 a side)"
        )
    return w, h


# CLI-only help added to a codec parameter's: what the command line does when it is not given.
_GAMMA_DEFAULT = (
    "default: the projector's known gamma where the codec needs it (triangular, and phase "
    "with fewer than 6 steps): the virtual projector's in simulate, the rig's calibrated "
    "projector_gamma in capture; otherwise 1, none"
)


def _codec_options(
    p: argparse.ArgumentParser, families: Sequence[str], patterns_only: bool = False
) -> None:
    """Options of the named codec families, built from their parameter table
    (:mod:`slscan.decode.parameters`); ``patterns_only``: only those that change the
    patterns. An option several families share (``--steps``, ``--axes``) appears once, with
    each family's default. Values are stored as ``codec_<name>`` (None where not given, so the
    codec's own default applies)."""
    from ..decode.parameters import PARAMETERS, PRESETS

    uses: dict[str, list[tuple[str, object]]] = {}
    groups: dict[str, list[str]] = {}  # group label → options first seen in it
    for table in dict.fromkeys(PARAMETERS[f] for f in families):  # in order, once each
        label = " / ".join(f for f in families if PARAMETERS[f] is table)
        for prm in table:
            if patterns_only and not prm.patterns:
                continue
            if prm.option not in uses:
                groups.setdefault(label, []).append(prm.option)
            uses.setdefault(prm.option, []).append((label, prm))
    response_added = False
    for label, options in groups.items():
        g = p.add_argument_group(f"{label} options")
        for option in options:
            found = uses[option]
            prm = found[0][1]
            defaults = dict.fromkeys(str(q.default) for _, q in found)
            if prm.name == "gamma":
                told = _GAMMA_DEFAULT
            elif prm.negate:
                told = ""
            elif len(defaults) == 1:
                told = f"default {next(iter(defaults))}"
            else:
                told = "default " + ", ".join(f"{lab} {q.default}" for lab, q in found)
            text = prm.help + (f" ({told})" if told else "")
            dest = f"codec_{prm.name}"
            if prm.negate:
                g.add_argument(option, dest=dest, action="store_const", const=False, help=text)
                continue
            choices = prm.choices if all(q.choices == prm.choices for _, q in found) else None
            g.add_argument(
                option,
                dest=dest,
                type=prm.type,
                choices=choices,
                default=None,
                metavar=None if choices else (prm.metavar or prm.name.upper()),
                help=text,
            )
        if label in ("phase", "triangular") and not response_added:
            response_added = True
            g.add_argument(
                "--response-from",
                metavar="RIG",
                help="pre-compensate the patterns with the projector response measured by "
                "`slscan calibrate-response` and stored in this rig file",
            )
        for family in label.split(" / "):
            for preset, (_, text) in PRESETS.get(family, {}).items():
                g.add_argument(
                    f"--{preset}", dest=f"preset_{preset}", action="store_true", help=text
                )


def _measured_response(args: argparse.Namespace) -> list[float] | None:
    path = getattr(args, "response_from", None)
    if path is None:
        return None
    from ..triangulate.rig import Rig, RigFileError

    rig = Rig.load(path)
    if rig.projector_response is None:
        raise RigFileError(
            f"rig file {path} has no projector response: run slscan calibrate-response first"
        )
    return rig.projector_response.tolist()


def _gamma(family: str, args: argparse.Namespace, known: float | None) -> float:
    """The gamma to pre-compensate patterns for: the one asked for, else the projector's
    known gamma where the codec's decoding assumes a linear projector
    (:func:`~slscan.decode.parameters.assumes_linear_projector`), else none."""
    from ..decode.parameters import assumes_linear_projector

    if args.codec_gamma is not None:
        return args.codec_gamma
    needs = assumes_linear_projector(family, args.codec_steps)
    return known if needs and known else 1.0


def _make_codec(
    family: str, args: argparse.Namespace, size: tuple[int, int], known_gamma: float | None = None
) -> Codec:
    """The codec ``family`` from the command-line options (those given; the codec's defaults
    otherwise); ``known_gamma`` is the projector's gamma where known (see :func:`_gamma`)."""
    from ..decode import make_codec
    from ..decode.parameters import PARAMETERS, PRESETS

    params = {
        prm.name: getattr(args, f"codec_{prm.name}")
        for prm in PARAMETERS[family]
        if getattr(args, f"codec_{prm.name}", None) is not None
    }
    for preset, (values, _) in PRESETS.get(family, {}).items():
        if getattr(args, f"preset_{preset}", False):
            params.update(values)
    if family == "ramp":
        from ..decode.response import ResponseRamp

        return ResponseRamp(size[0], size[1], **params)  # type: ignore[return-value]
    if family in ("gray", "xor02", "xor04"):
        params["code"] = family
    if family in ("phase", "triangular"):
        params["gamma"] = _gamma(family, args, known_gamma)
        params["response"] = _measured_response(args)
    return make_codec(family, width=size[0], height=size[1], **params)


# ---------------------------------------------------------------------- subcommands
def cmd_rig_default(args: argparse.Namespace) -> None:
    from ..triangulate.rig import default_rig

    default_rig().save(args.out)
    print(f"wrote {args.out}")


def cmd_patterns(args: argparse.Namespace) -> None:
    import cv2

    from .pictures import write_png

    codec = _make_codec(args.family, args, args.projector)
    w, h = args.projector
    need = codec.frame_count * w * h * 3  # the patterns are generated at once, RGB at most
    if need > 4 * 2**30:
        raise SlscanError(
            f"--projector {w}x{h}: {codec.frame_count} patterns would need {need / 2**30:.0f} "
            "GiB of memory (at most 4): is the size right?"
        )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for i, (name, img) in enumerate(zip(codec.pattern_names(), codec.patterns(), strict=True)):
        bgr = cv2.cvtColor(img, cv2.COLOR_RGB2BGR) if img.ndim == 3 else img
        write_png(out / f"pattern_{i:03d}_{name}.png", bgr)
    print(
        f"wrote {codec.frame_count} {args.family} patterns for {codec.width}x{codec.height} "
        f"to {out}"
    )


def _board(text: str) -> Board:
    from ..triangulate.board import Board, BoardError

    try:
        return Board.parse(text)
    except BoardError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def cmd_simulate(args: argparse.Namespace) -> None:
    from ..acquisition.simulated import simulate_capture
    from ..simulate.radiometry import ProjectorResponse, SensorModel
    from ..simulate.renderer import RenderSettings
    from ..triangulate.rig import Rig, default_rig

    rig = Rig.load(args.rig) if args.rig else default_rig()
    if args.scene is not None and args.board is not None:
        raise SlscanError("give --scene FILE or --board SPEC (with --poses N), not both")
    settings = RenderSettings(
        light=args.light,
        method=args.method,
        samples_per_axis=args.samples,
        global_spp=args.spp,
        projector_filter=args.projector_filter,
        seed=args.seed,
        projector=ProjectorResponse(gamma=args.gamma, black_level=args.black_level),
        sensor=SensorModel(
            color=args.color_camera or args.codec == "debruijn",
            exposure=args.exposure,
            read_noise=args.read_noise,
            bits=args.bits,
            full_well=args.full_well,
        ),
    )
    if args.board is not None:
        from .calibrate import simulate_board_views

        if args.poses < 1:
            raise SlscanError(f"--poses must be at least 1, got {args.poses}")
        if args.codec != "gray":
            raise SlscanError("board views are captured under Gray code (--codec gray)")
        folders = simulate_board_views(
            args.board,
            rig,
            args.poses,
            args.out,
            settings,
            args.seed,
            True,
            args.resume,
            args.partial,
        )
        print(f"wrote {len(folders)} board views under {args.out} (Gray code, ground truth)")
        return
    scene = _scene(args.scene)
    # The virtual rig knows its projector's response, as if calibrate-response had been run.
    codec = _make_codec(args.codec, args, rig.projector.size, args.gamma)
    motions, turntable = _view_motions(args, scene)
    if motions is not None:
        from .jobs import simulate_views

        folders = simulate_views(
            scene,
            rig,
            codec,
            args.out,
            motions,
            settings,
            show_progress=True,
            resume=args.resume,
            turntable=turntable,
        )
        print(
            f"wrote {len(folders)} views under {args.out} ({codec.frame_count} frames each, "
            "ground truth with each view's pose; true_poses.json)"
        )
        return
    out = simulate_capture(
        scene, rig, codec, args.out, settings, progress=progress_bar, resume=args.resume
    )
    print(f"wrote capture {out} ({codec.frame_count} frames, ground truth, rig)")


def _scene(path: str | None):
    """The scene file given, or the built-in demo scene (said so)."""
    from ..simulate.scene import Scene, default_scene

    if path is not None:
        return Scene.load(path)
    print("no --scene given: the built-in demo scene (the bunny before a board)")
    return default_scene()


def _sim_options(args: argparse.Namespace):
    """The simulated rig behind --projector sim / --camera sim, or None."""
    if "sim" not in (args.projector, args.camera):
        return None
    from ..acquisition.rig_capture import VirtualRigOptions
    from ..simulate.renderer import RenderSettings
    from ..triangulate.rig import Rig, default_rig

    if args.latency < 0 or args.jitter < 0 or args.buffered < 0 or args.camera_fps <= 0:
        raise SlscanError("--latency, --jitter and --buffered must be >= 0, --camera-fps > 0")
    rig = Rig.load(args.rig) if args.rig else default_rig()
    return VirtualRigOptions(
        _scene(args.scene),
        rig,
        # the virtual projector of slscan simulate's defaults (a lens that blurs)
        RenderSettings(seed=args.seed, projector_filter="bilinear"),
        latency=args.latency / 1e3,
        jitter=args.jitter / 1e3,
        buffered=args.buffered,
        camera_fps=args.camera_fps,
        realtime=args.realtime,
    )


def _open_devices(args: argparse.Namespace, grey: bool = True):
    from ..acquisition.rig_capture import open_devices

    sim = _sim_options(args)
    rig = None
    if sim is None and args.rig:
        from ..triangulate.rig import Rig

        rig = Rig.load(args.rig)
    size = args.projector_size or (rig.projector.size if rig is not None else None)
    return open_devices(args.projector, args.camera, size, grey, sim), rig


def cmd_capture(args: argparse.Namespace) -> None:
    from ..acquisition.rig_capture import run_capture
    from ..acquisition.session import SyncPolicy

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise SlscanError(f"--out {out} is a file; give a folder for the capture")
    if args.settle is not None and args.settle < 0:
        raise SlscanError(f"--settle must be >= 0 ms, got {args.settle}")
    if args.retries < 0:
        raise SlscanError(f"--retries must be >= 0, got {args.retries}")
    if args.exposure is not None and not args.exposure > 0:
        raise SlscanError(f"--exposure must be > 0 ms, got {args.exposure}")
    hdr = _exposures(args.hdr)
    devices, rig = _open_devices(args, grey=args.codec != "debruijn")
    try:
        replay = args.camera.startswith("folder:") or "%" in args.camera
        gamma = args.projector_gamma
        if gamma is None:  # the virtual projector's; a real one is checked as linear
            gamma = devices.sim.settings.projector.gamma if devices.sim else 1.0
        policy = SyncPolicy(
            settle=0.0 if replay else (args.settle or 0.0) / 1e3,
            exposure=None if args.exposure is None else args.exposure / 1e3,
            verify=not args.no_verify,
            retries=args.retries,
            gamma=gamma,
            dark_reference=not replay,
            hdr=hdr,
        )
        known = devices.sim.settings.projector.gamma if devices.sim else None
        if rig is not None and rig.projector_gamma is not None:
            known = rig.projector_gamma  # from slscan calibrate-response
        codec = _make_codec(args.codec, args, devices.projector.size, known)
        info = {"source": f"{args.projector} + {args.camera}"}
        if devices.sim is not None:
            info |= devices.sim.record()
        if args.exposure is not None:
            info["exposure_ms"] = args.exposure
        run_capture(
            codec,
            devices,
            out,
            policy,
            info,
            rig=rig,
            calibrate=args.settle is None and not replay,
            resume=args.resume,
            progress=progress_bar,
        )
    finally:
        devices.close()
    from ..acquisition.capture_folder import read_capture

    sync = read_capture(out).manifest.get("sync", {})
    print(
        f"wrote capture {out} ({codec.frame_count} frames; settle {sync.get('settle_ms')} ms, "
        f"{sync.get('retakes', 0)} frames retaken, "
        f"{1e3 * sync.get('seconds_per_pattern', 0):.0f} ms per pattern)"
    )


def _exposures(text: str | None) -> tuple[float, ...]:
    """``--hdr 8,32`` (ms) → (0.008, 0.032) s."""
    if not text:
        return ()
    try:
        values = tuple(float(x) / 1e3 for x in text.split(","))
    except ValueError:
        values = ()
    if len(values) < 2 or any(not v > 0 for v in values):
        raise SlscanError(f"--hdr takes two or more exposures in ms, e.g. 8,32; got {text!r}")
    return values


def cmd_calibrate_latency(args: argparse.Namespace) -> None:
    import json

    from ..acquisition.capture_folder import atomic_write_bytes
    from ..acquisition.rig_capture import measure_latency

    out = _output_file(args.out) if args.out else None
    if args.steps < 1 or args.hold <= 0:
        raise SlscanError("--steps must be >= 1 and --hold > 0 ms")
    devices, _ = _open_devices(args)
    try:
        cal = measure_latency(devices, args.steps, args.hold / 1e3)
    finally:
        devices.close()
    record = cal.record()
    lat = record["latency_ms"]
    print(
        f"display latency {lat['median']:.1f} ms median, {lat['p95']:.1f} ms 95th percentile "
        f"({lat['min']:.1f}-{lat['max']:.1f} over {lat['steps']} steps); settle time "
        f"{record['settle_ms']:.1f} ms: slscan capture --settle {record['settle_ms']:.0f}"
    )
    if out is not None:
        atomic_write_bytes(out, json.dumps(record, indent=1).encode())
        print(f"wrote {out}")


def cmd_devices(args: argparse.Namespace) -> None:
    from ..acquisition.cameras import list_cameras
    from ..acquisition.devices import DeviceError
    from ..acquisition.screen import list_monitors

    try:
        monitors = list_monitors()
        print("monitors (--projector screen:N):")
        for m in monitors:
            print(f"  {m.describe()}")
    except DeviceError as exc:
        print(f"monitors: none ({exc})")
    cameras = list_cameras(args.max_index)
    print("cameras (--camera opencv:N):" if cameras else "cameras: none found by OpenCV")
    for index, w, h in cameras:
        print(f"  {index}: {w}x{h}")
    from ..acquisition.genicam import list_genicam

    try:
        found = list_genicam(args.producer)
        print("GenICam cameras (--camera genicam:N):" if found else "GenICam cameras: none")
        for line in found:
            print(f"  {line}")
    except DeviceError as exc:
        print(f"GenICam cameras: none ({exc})")


def _view_motions(args: argparse.Namespace, scene):
    """The object motions of a multi-view simulation (None for one view), and the turntable
    (axis, centre) they step around (None for --view-poses)."""
    import numpy as np

    from ..simulate.views import parse_axis, turntable_motions

    if args.orbit is not None:
        from ..simulate.views import orbit_motions

        if args.view_poses is not None:
            raise SlscanError("give --orbit or --trajectory, not both")
        if args.orbit < 2:
            raise SlscanError(f"--orbit needs at least 2 frames, got {args.orbit}")
        axis = parse_axis(args.turntable or "y")
        return orbit_motions(args.orbit, axis, scene.center(), args.orbit_degrees), None
    if args.view_poses is not None:
        from ..registration.poses import load_poses
        from ..simulate.views import view_pose

        if args.turntable is not None:
            raise SlscanError("give --turntable or --view-poses, not both")
        poses = load_poses(args.view_poses)
        # A pose carries the view into the common frame; its motion is the inverse.
        return [view_pose(T) for T in poses.values()], None
    if args.turntable is None:
        if args.views != 1:
            raise SlscanError("--views N needs --turntable AXIS (or give --view-poses FILE)")
        return None, None
    if args.views < 2:
        raise SlscanError(f"--views must be at least 2 for a turntable, got {args.views}")
    axis = parse_axis(args.turntable)
    if args.turntable_center is not None:
        try:
            center = np.asarray([float(x) for x in args.turntable_center.split(",")])
        except ValueError:
            center = np.zeros(0)
        if center.shape != (3,):
            raise SlscanError(
                f"--turntable-center must be X,Y,Z in mm, got {args.turntable_center!r}"
            )
    else:
        center = scene.center()
    return turntable_motions(args.views, axis, center), (axis, center)


def _read(args: argparse.Namespace):
    from ..acquisition.capture_folder import open_capture
    from ..compiled import prefers_ahead_of_time, warm_up_in_background

    if not prefers_ahead_of_time():  # without kernels built ahead, Numba's are needed next:
        warm_up_in_background()  # it starts while the frames are read
    progress = progress_bar("reading frames")  # shown for a capture read into a frame file
    return open_capture(args.capture, args.layout, args.projector, progress)


def _layout_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--layout",
        choices=list(LAYOUT_NAMES),
        default="slscan",
        help="capture folder layout: slscan (capture.json) or a plain folder of "
        "frames in OpenCV GrayCodePattern order then white and black",
    )
    p.add_argument("--projector", type=_size, help="projector WIDTHxHEIGHT (plain layouts)")


def _output_file(path: str) -> Path:
    """``--out FILE`` checked before any work: its folder exists and it is not a folder."""
    out = Path(path)
    if out.is_dir():
        raise SlscanError(f"--out {out} is a folder; give a file name")
    if not out.parent.is_dir():
        raise SlscanError(f"--out {out}: {out.parent} is not an existing folder")
    return out


def cmd_decode(args: argparse.Namespace) -> None:
    from .jobs import decode_capture, decode_diagnosis
    from .pictures import save_map

    _output_file(args.out)
    capture = _read(args)
    corr = decode_capture(capture)
    corr.save(args.out)
    print(
        f"decoded {int(corr.mask.sum())} of {corr.mask.size} pixels "
        f"({corr.mask.mean():.1%}); wrote {args.out}"
    )
    diagnosis = decode_diagnosis(capture, corr)
    if diagnosis:
        print(diagnosis)
    if args.pictures:
        stem = Path(args.out).with_suffix("")
        for axis in ("u", "v"):
            values = getattr(corr, axis)
            if getattr(corr, f"has_{axis}"):
                save_map(f"{stem}_{axis}.png", values, corr.mask, f"projector {axis}", "px")
        save_map(f"{stem}_confidence.png", corr.confidence, corr.mask, "confidence", "", 0, 1)


def cmd_reconstruct(args: argparse.Namespace) -> None:
    from .jobs import reconstruct

    out = _output_file(args.out)
    if out.suffix.lower() not in (".ply", ".npz"):
        raise SlscanError(f"--out {out}: write a .ply (point cloud or mesh) or an .npz (range map)")
    if out.suffix.lower() == ".npz" and args.mesh:
        raise SlscanError("--mesh writes a PLY mesh: give --out SCAN.ply")
    from ..triangulate.lens import camera_rays_not_kept
    from .jobs import decode_diagnosis

    with camera_rays_not_kept():  # one triangulation: its rays go once it is done
        rangemap, corr, capture = reconstruct(
            _read(args), args.rig, args.method, not args.keep_outliers
        )
    diagnosis = decode_diagnosis(capture, corr)
    if diagnosis:
        print(diagnosis)
    # Only the range map is written: the frames and the decoded maps go before it is (with
    # the rays, 1 GB of a 12-megapixel capture's peak memory).
    corr = capture = None
    if out.suffix.lower() == ".npz":
        rangemap.save_npz(out)
        kind = "range map"
    else:
        rangemap.save_ply(out, mesh=args.mesh)
        kind = "mesh" if args.mesh else "point cloud"
    rejected = 0 if rangemap.rejected is None else int(rangemap.rejected.sum())
    print(
        f"wrote {kind} {args.out} with {rangemap.count} points ({rejected} flying or isolated "
        "points rejected)"
    )


def cmd_calibrate(args: argparse.Namespace) -> None:
    from .calibrate import (
        calibrate_folders,
        evaluate_folders,
        format_uncertainty,
        format_view_table,
    )

    def log(message: str) -> None:  # views skipped: on stdout with the view table
        print(message)

    if args.evaluate:
        errors = evaluate_folders(
            args.evaluate,
            args.views,
            args.board,
            args.layout,
            args.projector,
            args.window,
            args.pictures,
            log,
        )
        print(f"rig {args.evaluate} on {len(errors)} views not used to calibrate it:")
        print(format_view_table(errors))
        _print_overall(errors)
        return
    if args.out is None:
        raise SlscanError("pass --out RIG.yml for the calibrated rig (or --evaluate RIG.yml)")
    result = calibrate_folders(
        args.views,
        args.board,
        args.out,
        args.layout,
        args.projector,
        args.distortion,
        not args.no_refine,
        args.drop_bad,
        args.window,
        args.pictures,
        log,
        args.keep_flagged,
    )
    print(format_view_table(result.views))
    for name, reason in result.dropped:
        print(f"not used: {name}: {reason.removeprefix(f'view {name}: ')}")
    print(
        f"RMS reprojection error: camera {result.camera_rms:.3f} px (calibrated alone), "
        f"projector {result.projector_rms:.3f} px, stereo {result.stereo_rms:.3f} px (joint)"
    )
    for line in format_uncertainty(result):
        print(line)
    flagged = [e.name for e in result.views if e.flag]
    if flagged:
        print(f"flagged views: {', '.join(flagged)} (kept: --keep-flagged)")
    if len(result.views) < 5:
        print(
            f"warning: {len(result.views)} views constrain the principal points and the "
            "distortion weakly; 8 or more views, tilted in every direction, are better"
        )
    rig = result.rig
    print(
        f"camera fx {rig.camera.fx:.2f} fy {rig.camera.fy:.2f} cx {rig.camera.cx:.2f} "
        f"cy {rig.camera.cy:.2f}; projector fx {rig.projector.fx:.2f} fy {rig.projector.fy:.2f} "
        f"cx {rig.projector.cx:.2f} cy {rig.projector.cy:.2f}; baseline {rig.baseline:.2f} mm"
    )
    print(f"wrote {args.out} and {Path(args.out).with_suffix('.json')}")


def cmd_calibrate_response(args: argparse.Namespace) -> None:
    from .calibrate import calibrate_response

    curve, rig_path = calibrate_response(args.capture, args.out, args.rig)
    print(
        f"projector response from {curve.pixels} pixels: gamma {curve.gamma:.2f} (fit RMS "
        f"{curve.gamma_rms:.4f} of full scale); LUT at levels 64/128/192: "
        f"{curve.lut[64]:.4f} {curve.lut[128]:.4f} {curve.lut[192]:.4f}"
    )
    print(f"wrote {rig_path} (projector_gamma, projector_response)")


def cmd_register(args: argparse.Namespace) -> None:
    from dataclasses import replace

    from ..registration.multiview import MultiviewOptions
    from .register import register_scans

    chosen = {
        "metric": args.method,
        "selection": args.selection,
        "matching": args.matching,
        "samples": args.samples,
        "voxel": args.voxel,
    }
    icp_options = replace(
        MultiviewOptions().icp, **{k: v for k, v in chosen.items() if v is not None}
    )
    progress = stage_progress()
    outcome = register_scans(
        args.scans,
        args.out,
        init=args.init,
        pairs=args.pairs,
        anchor=args.anchor,
        icp_options=icp_options,
        strategy=args.strategy,
        coarse=args.coarse,
        meshlab=not args.no_meshlab,
        progress=progress,
    )
    result = outcome.result
    names = outcome.names
    kept = [e for e in result.edges if e.kept]
    print(f"{len(kept)} of {len(result.edges)} pairs kept as edges:")
    for e in result.edges:
        status = (
            f"kept: overlap {e.overlap:.2f}, median residual {e.residual:.3g}"
            if e.kept
            else f"rejected: {e.reason}"
        )
        print(f"  {names[e.source]} -> {names[e.target]}: {status}")
        if e.kept and e.result.unconstrained:
            print(f"    warning: unconstrained {', '.join(e.result.unconstrained)}")
    print(f"wrote {outcome.poses_path} (poses into the frame of {names[result.anchor]})", end="")
    print(f" and {outcome.project_path}" if outcome.project_path else "")
    if args.pictures:
        from .registration_pictures import save_registration_pictures

        unit = "mm" if all(Path(p).suffix.lower() == ".npz" for p in args.scans) else ""
        written = save_registration_pictures(args.pictures, outcome.clouds, result.poses, unit)
        print(f"wrote {len(written)} residual pictures to {args.pictures}")


def _print_overall(errors) -> None:
    import numpy as np

    from ..triangulate.calibration import rms_px

    cam = np.concatenate([e.camera_residuals for e in errors])
    proj = np.concatenate([e.projector_residuals for e in errors])
    both = np.concatenate([cam, proj])
    print(
        f"overall: camera {rms_px(cam):.3f} px, projector {rms_px(proj):.3f} px, all "
        f"{rms_px(both):.3f} px"
    )


def _merge_options(args: argparse.Namespace):
    from ..registration.merge import MergeOptions

    chosen = {
        "method": args.method,
        "voxel": args.voxel,
        "min_views": args.min_views,
        "depth": args.depth,
        "trim": args.trim,
        "target_faces": args.target_faces,
        "max_bytes": None if args.max_memory is None else int(args.max_memory * 2**30),
    }
    return MergeOptions(**{k: v for k, v in chosen.items() if v is not None})


def cmd_merge(args: argparse.Namespace) -> None:
    from .merge import describe, merge_files

    outcome = merge_files(
        args.scans, args.poses, args.out, _merge_options(args), progress=stage_progress()
    )
    print("\n".join(describe(outcome, args.method)))


def cmd_scan_to_model(args: argparse.Namespace) -> None:
    from .merge import MergeOutcome, describe
    from .scan_to_model import scan_to_model

    outcome = scan_to_model(
        args.captures,
        args.out,
        rig=args.rig,
        merge=_merge_options(args),
        work=args.work,
        use_turntable=not args.no_turntable,
        progress=stage_progress(),
    )
    reg = outcome.registration
    kept = sum(e.kept for e in reg.edges)
    print(
        f"registered {len(outcome.names)} views ({kept} of {len(reg.edges)} pairs kept as edges; "
        + ("started from the turntable angles" if outcome.started_from_turntable else "no guess")
        + f"); scans, poses.json and scans.mlp in {outcome.work}"
    )
    total = sum(outcome.seconds.values())
    summary = MergeOutcome(outcome.merge, outcome.out, outcome.names, total)
    print("\n".join(describe(summary, args.method)))


def cmd_track(args: argparse.Namespace) -> None:
    from ..registration.tracking import TrackingOptions
    from .track import track_files

    outcome = track_files(
        args.frames,
        args.out,
        args.trajectory_out,
        rig=args.rig,
        options=TrackingOptions(mode=args.mode),
        progress=stage_progress(),
    )
    r = outcome.result
    worst = min(range(len(r.fitness)), key=lambda k: r.fitness[k])
    print(
        f"tracked {len(outcome.names)} frames ({r.mode}); lowest overlap "
        f"{r.fitness[worst]:.2f} at {outcome.names[worst]}; {len(r.model.points)} fused points"
    )
    written = f"wrote {outcome.out}"
    if outcome.trajectory:
        written += f" and {outcome.trajectory} (each frame into the frame of {outcome.names[0]})"
    print(f"{written} in {outcome.seconds:.1f} s")


def cmd_demo(args: argparse.Namespace) -> None:
    if not 0 < args.camera_scale <= 4:
        raise SlscanError(f"--camera-scale must be in (0, 4], got {args.camera_scale}")
    if args.seed < 0:
        raise SlscanError(f"--seed must be >= 0, got {args.seed}")
    if args.single or args.calibrate:
        from .demo import format_summary, run_demo

        summary = run_demo(
            args.out, camera_scale=args.camera_scale, seed=args.seed, calibrate=args.calibrate
        )
        print(format_summary(summary, Path(args.out)))
        return
    from .demo_model import format_model_summary, run_model_demo

    summary = run_model_demo(
        args.out,
        camera_scale=args.camera_scale,
        views=args.views,
        seed=args.seed,
        method=args.method,
        log=lambda m: print(m, file=sys.stderr),
    )
    print(format_model_summary(summary, Path(args.out)))


def cmd_dataset(args: argparse.Namespace) -> None:
    from .dataset import generate_dataset
    from .dataset_spec import DatasetSpec

    spec = DatasetSpec.load(args.spec)
    print(f"dataset: {spec.scans} scans from {args.spec} into {args.out}", file=sys.stderr)
    try:
        summary = generate_dataset(
            spec,
            args.out,
            workers=args.workers,
            scheduler=args.scheduler,
            serial=args.serial,
            resume=args.resume,
            retries=args.retries,
            memory_limit=args.memory_limit,
            progress=progress_bar("scans"),
            log=lambda message: print(message, file=sys.stderr),
        )
    except KeyboardInterrupt:
        print(
            "\nslscan: error: interrupted; every finished scan is kept: run again with "
            "--resume to make the rest",
            file=sys.stderr,
        )
        raise SystemExit(130) from None
    rate = summary["scans_per_hour"]
    print(
        f"{summary['ok']} of {summary['scans']} scans ok, {summary['failed']} failed "
        f"({summary['made_now']} made now in {summary['wall_seconds']:.1f} s"
        + (f", {rate:.0f} scans/hour" if rate else "")
        + f"); median point error {summary['median_point_error_mm']} mm; "
        f"index {Path(args.out) / 'index.jsonl'}"
    )
    if summary["failed"]:
        from .dataset import DatasetError

        raise DatasetError(
            f"{summary['failed']} scans failed (ids {summary['failed_ids'][:10]}): their "
            "errors are in index.jsonl"
        )


def _merge_arguments(p: argparse.ArgumentParser) -> None:
    from ..registration.merge import MERGE_METHODS

    p.add_argument(
        "--method",
        choices=MERGE_METHODS,
        default="tsdf",
        help="tsdf: truncated signed distance volume + marching cubes (default; range maps); "
        "fusion: fused points; poisson: screened Poisson, closed and watertight; vcg: "
        "MeshLab's volumetric merge (range maps)",
    )
    p.add_argument("--voxel", type=float, help="TSDF/VCG voxel in point spacings (default 1)")
    p.add_argument("--min-views", type=int, help="fusion: drop points fewer views saw (default 2)")
    p.add_argument("--depth", type=int, help="Poisson octree depth (default from the spacing)")
    p.add_argument(
        "--trim", type=float, help="Poisson: drop the least dense fraction (default 0: closed)"
    )
    p.add_argument("--target-faces", type=int, help="decimate the mesh to about this many faces")
    p.add_argument("--max-memory", type=float, help="GiB allowed for the TSDF volume (default 2)")


# ---------------------------------------------------------------------- parser
def _device_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--projector",
        required=True,
        metavar="DEVICE",
        help="screen:N (full screen on monitor N, see slscan devices), sim (the virtual "
        "rig) or none (with a replayed camera)",
    )
    p.add_argument(
        "--camera",
        required=True,
        metavar="DEVICE",
        help="opencv:INDEX, opencv:URL, opencv:DIR/frame_%%03d.png (an image sequence), "
        "genicam:INDEX[@PRODUCER.cti] (GenICam through harvesters), folder:DIR (replay a "
        "folder of frames) or sim",
    )
    p.add_argument(
        "--projector-size",
        type=_size,
        help="projector resolution WIDTHxHEIGHT (default: the rig's, else the monitor's)",
    )
    p.add_argument("--rig", help="rig file: its camera must match the frames (sim: the rig)")
    g = p.add_argument_group("the virtual rig (--projector sim --camera sim)")
    g.add_argument("--scene", help="scene (JSON; default: the demo's bunny scene)")
    g.add_argument("--latency", type=float, default=30.0, help="display latency, ms (default 30)")
    g.add_argument("--jitter", type=float, default=2.0, help="latency jitter ±ms (default 2)")
    g.add_argument(
        "--buffered",
        type=int,
        default=2,
        help="stale frames the camera's driver buffers (default 2)",
    )
    g.add_argument("--camera-fps", type=float, default=30.0, help="camera frame rate (default 30)")
    g.add_argument(
        "--realtime",
        action="store_true",
        help="run on the wall clock (default: a virtual clock, no waiting)",
    )
    g.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")


def _capture_parsers(sub) -> None:
    p = sub.add_parser(
        "capture",
        help="capture a scan with a projector and a camera (or the virtual rig), "
        "verifying every frame",
        description="Show each pattern, take the first frame exposed after the settle time, "
        "check it from the images alone (a stale, blended or torn frame breaks the patterns' "
        "relations) and retake it at a longer settle time if needed; frames are written as "
        "they come, so an interrupted capture keeps them and --resume completes it.",
    )
    _device_options(p)
    p.add_argument(
        "--codec", choices=CODEC_NAMES, default="gray", help="pattern family (options below)"
    )
    p.add_argument("--out", required=True, help="capture folder to write")
    p.add_argument("--resume", action="store_true", help="complete an interrupted capture")
    p.add_argument(
        "--settle",
        type=float,
        help="ms from a pattern's swap to the first exposure (default: measure the display "
        "latency first, as slscan calibrate-latency does)",
    )
    p.add_argument(
        "--exposure",
        type=float,
        help="camera exposure, ms (rounded to whole projector refresh periods)",
    )
    p.add_argument(
        "--hdr",
        metavar="MS,MS,...",
        help="take every pattern at these exposures and merge them into one linear 16-bit "
        "frame (saturated pixels marked); lower the codec's contrast threshold by the "
        "exposures' ratio",
    )
    p.add_argument("--retries", type=int, default=4, help="retakes of a failing frame")
    p.add_argument(
        "--projector-gamma",
        type=float,
        help="the projector's gamma, for checking grey-level patterns (default: the "
        "virtual projector's; 1 for a real one, whose binary patterns are checked exactly "
        "whatever its response)",
    )
    p.add_argument("--no-verify", action="store_true", help="keep frames unchecked")
    _codec_options(p, CODEC_NAMES)
    p.set_defaults(func=cmd_capture)

    p = sub.add_parser(
        "calibrate-latency",
        help="measure the display latency (black/white steps, free-running camera)",
    )
    _device_options(p)
    p.add_argument("--steps", type=int, default=10, help="black/white step pairs (default 10)")
    p.add_argument("--hold", type=float, default=500.0, help="ms each step is held (default 500)")
    p.add_argument("--out", help="write the result as JSON")
    p.set_defaults(func=cmd_calibrate_latency)


class _Parser(argparse.ArgumentParser):
    """argparse with the one-line error of every other bad input (not usage + error)."""

    command: str | None = None  # set on the root parser: where its errors point for help

    def error(self, message: str):
        if self.prog == "slscan":  # the root parser: unknown commands, unrecognized arguments
            where = f"slscan {self.command}" if self.command else "slscan"
            self.exit(2, f"slscan: error: {message} (see {where} --help)\n")
        self.exit(
            2,
            f"slscan: error: {self.prog.removeprefix('slscan ')}: {message} "
            f"(see {self.prog} --help)\n",
        )


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``slscan`` parser. With ``command``, the options of other commands whose choices
    come from heavy modules (registration's methods) are left out, so that a command (or
    ``--help``) does not import what it does not use."""

    def wants(*names: str) -> bool:
        return command is None or command in names

    parser = _Parser(
        prog="slscan",
        description="Structured-light 3D scanning with a projector and a camera "
        "(and a Mitsuba-rendered virtual rig).",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p_rig = sub.add_parser("rig", help="rig files")
    rig_sub = p_rig.add_subparsers(dest="rig_command", required=True, metavar="ACTION")
    p = rig_sub.add_parser("default", help="write the built-in virtual rig (OpenCV YAML)")
    p.add_argument("--out", default="rig.yml", help="output file (default rig.yml)")
    p.set_defaults(func=cmd_rig_default)

    p_pat = sub.add_parser("patterns", help="write a codec's projector patterns as PNG")
    pat_sub = p_pat.add_subparsers(dest="family", required=True, metavar="FAMILY")
    family_help = {
        "gray": "Gray code with inverse patterns (sub-pixel decoding by default)",
        "xor02": "XOR-02 code (Gupta et al. 2011): Gray code XORed with its 2-pixel stripes, "
        "for interreflections",
        "xor04": "XOR-04 code (Gupta et al. 2011): Gray code XORed with its 4-pixel stripes",
        "phase": "sinusoidal N-step phase shift with Gray-code or heterodyne unwrapping",
        "debruijn": "one-shot De Bruijn colour stripes, multi-pass dynamic programming "
        "(Zhang, Curless, Seitz 2002)",
        "triangular": "triangular phase shift by intensity ratio (2/3/4/6 steps), Gray-code "
        "unwrapping",
        "ramp": "uniform grey levels for the projector response (slscan calibrate-response)",
    }
    for family in PATTERN_FAMILIES:
        p = pat_sub.add_parser(family, help=family_help[family])
        p.add_argument(
            "--projector",
            type=_size,
            default=(1280, 800),
            help="projector resolution WIDTHxHEIGHT (default 1280x800)",
        )
        p.add_argument("--out", required=True, help="output folder")
        _codec_options(p, [family], patterns_only=True)
        p.set_defaults(func=cmd_patterns)

    p = sub.add_parser("simulate", help="render a capture folder through the virtual rig")
    p.add_argument(
        "--scene", help="scene description (JSON, see README; default: the demo's bunny scene)"
    )
    p.add_argument(
        "--board",
        type=_board,
        help="instead of a scene, render calibration views of a board: chess:COLSxROWS:MM "
        "(inner corners) or charuco:COLSxROWS:SQUARE_MM:MARKER_MM (squares), e.g. chess:9x7:12",
    )
    p.add_argument("--poses", type=int, default=8, help="board views to render (default 8)")
    p.add_argument(
        "--partial",
        action="store_true",
        help="with a ChArUco board: every other view shows only part of the board",
    )
    p.add_argument("--rig", help="rig file (default: the built-in rig)")
    p.add_argument(
        "--views",
        type=int,
        default=1,
        help="with --turntable: N views, view k turned by k*360/N degrees (folders view_00 …)",
    )
    p.add_argument(
        "--turntable",
        metavar="AXIS",
        help="turntable axis in the camera frame: x, y, z (signed, e.g. -y) or X,Y,Z",
    )
    p.add_argument(
        "--turntable-center",
        metavar="X,Y,Z",
        help="a point on the turntable axis, mm (default: the scene's centre)",
    )
    p.add_argument(
        "--view-poses",
        "--trajectory",
        dest="view_poses",
        metavar="POSES",
        help="render one view per pose of this poses.json (each the view's pose into the "
        "scene's frame, as slscan register and slscan track write them): a moving scanner's "
        "trajectory",
    )
    p.add_argument(
        "--orbit",
        type=int,
        metavar="N",
        help="a scanner moving around the scene's objects: N frames over --orbit-degrees "
        "about --turntable's axis (default y) through the scene's centre, rising and falling "
        "by 8 degrees (folders view_00 ...)",
    )
    p.add_argument(
        "--orbit-degrees", type=float, default=360.0, help="the orbit's sweep (default 360)"
    )
    p.add_argument(
        "--codec",
        choices=sorted(PATTERN_FAMILIES),
        default="gray",
        help="pattern family (its options below)",
    )
    p.add_argument("--out", required=True, help="capture folder to write")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue an interrupted capture in --out, keeping its frames",
    )
    p.add_argument(
        "--light",
        choices=["direct", "global"],
        default="direct",
        help="direct light or global illumination with interreflections",
    )
    p.add_argument(
        "--method",
        choices=["transport", "mitsuba"],
        default="transport",
        help="direct light: precomputed light transport (fast, exact) or a full "
        "Mitsuba render per frame",
    )
    p.add_argument(
        "--samples",
        type=int,
        default=3,
        help="n for n×n samples per pixel in direct light (odd, default 3)",
    )
    p.add_argument("--spp", type=int, default=64, help="samples per pixel, global light")
    p.add_argument("--gamma", type=float, default=2.2, help="projector gamma (default 2.2)")
    p.add_argument(
        "--black-level",
        type=float,
        default=0.002,
        help="projector black level, fraction of white (default 0.002)",
    )
    p.add_argument(
        "--exposure",
        type=float,
        default=0.7,
        help="fraction of full well reached by a white surface at 500 mm",
    )
    p.add_argument("--read-noise", type=float, default=5.0, help="electrons RMS (default 5)")
    p.add_argument("--full-well", type=float, default=10000.0, help="electrons (default 1e4)")
    p.add_argument(
        "--bits", type=int, default=8, choices=[8, 10, 12, 14, 16], help="ADC bit depth (default 8)"
    )
    p.add_argument(
        "--projector-filter",
        choices=["nearest", "bilinear"],
        default="bilinear",
        help="projector pixels blended over one pixel like a real lens (bilinear, "
        "default) or ideal sharp pixels (nearest: phase shifting then sees a staircase)",
    )
    p.add_argument(
        "--color-camera",
        action="store_true",
        help="an RGB camera with channel crosstalk (always for debruijn)",
    )
    p.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    _codec_options(p, PATTERN_FAMILIES)
    p.set_defaults(func=cmd_simulate)

    if wants("capture", "calibrate-latency"):
        _capture_parsers(sub)
    p = sub.add_parser("devices", help="list the monitors and cameras a capture can use")
    p.add_argument(
        "--max-index", type=int, default=8, help="OpenCV camera indices to try (default 8)"
    )
    p.add_argument("--producer", metavar="CTI", help="a GenTL producer for GenICam cameras")
    p.set_defaults(func=cmd_devices)

    p = sub.add_parser("decode", help="decode a capture folder to a correspondence .npz")
    p.add_argument("capture", help="capture folder")
    p.add_argument("--out", required=True, help="output .npz (u, v, mask, confidence)")
    p.add_argument("--pictures", action="store_true", help="also write PNGs of the maps")
    _layout_options(p)
    p.set_defaults(func=cmd_decode)

    p = sub.add_parser("reconstruct", help="decode and triangulate a capture to PLY")
    p.add_argument("capture", help="capture folder")
    p.add_argument("--rig", help="rig file (default: the capture's rig.yml)")
    p.add_argument(
        "--out",
        required=True,
        help="output .ply (point cloud, or mesh with --mesh) or .npz (the organised range map "
        "with its camera model, for slscan register)",
    )
    _layout_options(p)
    p.add_argument(
        "--mesh",
        action="store_true",
        help="write a mesh of the pixel grid instead of a point cloud",
    )
    p.add_argument(
        "--method",
        choices=["auto", "ray-ray", "midpoint", "ray-plane"],
        default="auto",
        help="triangulation: ray-ray (reprojection-optimal, σ-weighted), midpoint, ray-plane "
        "(columns only); default: ray-ray when rows are decoded",
    )
    p.add_argument(
        "--keep-outliers",
        action="store_true",
        help="keep flying pixels at depth edges and small isolated groups of points",
    )
    p.set_defaults(func=cmd_reconstruct)

    p = sub.add_parser(
        "calibrate",
        help="calibrate camera and projector from board views under Gray code",
        description="Calibrate a projector-camera rig from capture folders of a board under "
        "Gray code (a folder of view folders also works). Prints per-view and overall "
        "reprojection errors, writes the rig (OpenCV YAML) and a JSON summary.",
    )
    p.add_argument("views", nargs="+", help="capture folders, one per board pose")
    p.add_argument(
        "--board", type=_board, required=True, help="e.g. chess:9x7:25 or charuco:11x8:15:11"
    )
    p.add_argument("--out", help="rig file to write (OpenCV YAML)")
    p.add_argument(
        "--evaluate",
        metavar="RIG",
        help="instead of calibrating, report this rig's errors on the views given",
    )
    _layout_options(p)
    p.add_argument(
        "--distortion",
        choices=["none", "k1", "k1k2", "k1k2p", "full"],
        default="k1k2",
        help="distortion terms to estimate for both devices (default k1k2: radial k1, k2; "
        "k1k2p adds tangential p1, p2, full adds k3)",
    )
    p.add_argument(
        "--no-refine",
        action="store_true",
        help="keep the camera's own calibration; fit only the projector and the extrinsics "
        "(default: all parameters refined together)",
    )
    p.add_argument(
        "--drop-bad",
        action="store_true",
        help="drop flagged views one at a time, worst first, recalibrating each time",
    )
    p.add_argument(
        "--keep-flagged",
        action="store_true",
        help="write the rig even though views look bad (by default it is not written)",
    )
    p.add_argument(
        "--window",
        type=int,
        help="half window of the local projector fit around each corner, camera px "
        "(default: 40%% of the corner spacing)",
    )
    p.add_argument("--pictures", help="folder for diagnostics PNGs (corners, residuals, coverage)")
    p.set_defaults(func=cmd_calibrate)

    p = sub.add_parser(
        "calibrate-response",
        help="fit the projector-camera response (gamma and LUT) to a capture of a grey ramp",
        description="Fit the projector's response to a capture of `--codec ramp` patterns "
        "(uniform grey levels) of any matte surface, and store it in a rig file: "
        "projector_gamma and the 256-level projector_response. Phase-shift and triangular "
        "patterns use it with --response-from RIG.",
    )
    p.add_argument("capture", help="capture folder of a ramp")
    p.add_argument(
        "--out", required=True, help="rig file to write; an existing one gains the response"
    )
    p.add_argument(
        "--rig",
        help="rig to start from (default: --out if it exists, else the capture's own rig)",
    )
    p.set_defaults(func=cmd_calibrate_response)

    p = sub.add_parser(
        "register",
        help="align scans (PLY or range-map .npz) into one frame",
        description="Align the scans of an object into the frame of one of them (the first "
        "unless --anchor), with no initial guess needed: FPFH + RANSAC for every pair, ICP, "
        "wrong pairs rejected, then all poses optimised together. Writes poses.json (file "
        "name -> 4x4 row-major matrix into the common frame, plus every pair's overlap and "
        "residual) and a MeshLab project beside it. Sizes follow the scans' point spacing, "
        "so any length unit works.",
    )
    p.add_argument("scans", nargs="+", help="scan files (.ply, or .npz from slscan reconstruct)")
    p.add_argument("--out", required=True, help="poses file to write (.json)")
    p.add_argument("--init", help="initial poses (poses.json or a Stanford .conf): no RANSAC")
    p.add_argument(
        "--pairs",
        help="initial poses from picked point pairs (JSON, at least 3 pairs per scan pair)",
    )
    p.add_argument("--anchor", help="file name of the scan whose frame is the common frame")
    if wants("register"):
        from ..registration.global_alignment import COARSE_METHODS
        from ..registration.icp import METRICS
        from ..registration.matching import MATCHINGS
        from ..registration.multiview import STRATEGIES
        from ..registration.sampling import SELECTIONS

        p.add_argument(
            "--method", choices=METRICS, help="ICP metric (default plane-to-plane: generalised ICP)"
        )
        p.add_argument(
            "--strategy",
            choices=STRATEGIES,
            default="pose-graph",
            help="multi-view strategy (default pose-graph)",
        )
        p.add_argument(
            "--coarse",
            choices=COARSE_METHODS,
            default="ransac",
            help="coarse alignment of each pair without --init: FPFH + RANSAC on three matches "
            "(default), on two oriented matches (surfels) or on one match with local frames "
            "(frames), 4-points congruent sets, Extended Gaussian Image rotation search (egi; "
            "large overlaps), or principal axes (whole objects with distinct axes only)",
        )
        p.add_argument(
            "--selection", choices=SELECTIONS, help="ICP point selection (default subset)"
        )
        p.add_argument(
            "--matching",
            choices=MATCHINGS,
            help="ICP matching (default kdtree; projective needs range-map .npz scans)",
        )
        p.add_argument("--samples", type=int, help="ICP points per pair (default 5000)")
        p.add_argument(
            "--voxel", type=float, help="downsampling voxel in point spacings (default 1.5)"
        )
        p.add_argument("--no-meshlab", action="store_true", help="do not write the .mlp project")
        p.add_argument(
            "--pictures",
            metavar="DIR",
            help="write a PNG per scan of its distance to the other scans (registration residuals)",
        )
    p.set_defaults(func=cmd_register)

    p = sub.add_parser(
        "merge", help="merge aligned scans (range-map .npz or PLY) into one model (PLY)"
    )
    p.add_argument("scans", nargs="+", help="the scans (.npz range maps or .ply)")
    p.add_argument("--poses", required=True, help="poses.json from slscan register")
    p.add_argument("--out", required=True, help="the model (.ply)")
    if wants("merge"):
        _merge_arguments(p)
    p.set_defaults(func=cmd_merge)

    p = sub.add_parser(
        "scan-to-model",
        help="capture folders of one object -> decode, triangulate, register, merge -> model",
    )
    p.add_argument("captures", nargs="+", help="one capture folder per view")
    p.add_argument("--rig", help="rig file (default: each capture's own rig.yml)")
    p.add_argument("--out", required=True, help="the model (.ply), in the first view's frame")
    p.add_argument(
        "--work", help="folder for the range maps, poses.json, scans.mlp (default OUT_scans)"
    )
    p.add_argument(
        "--no-turntable",
        action="store_true",
        help="ignore turntable angles in the manifests (start registration from no guess)",
    )
    if wants("scan-to-model"):
        _merge_arguments(p)
    p.set_defaults(func=cmd_scan_to_model)

    p = sub.add_parser(
        "track", help="a moving scanner: track a sequence of one-shot scans and fuse them"
    )
    p.add_argument("frames", nargs="+", help="capture folders or range-map .npz, in order")
    p.add_argument("--rig", help="rig file (default: each capture's own rig.yml)")
    p.add_argument("--out", required=True, help="the fused model (.ply)")
    p.add_argument("--trajectory-out", help="write each frame's pose (poses.json)")
    p.add_argument(
        "--mode",
        choices=("frame-to-model", "frame-to-frame"),
        default="frame-to-model",
        help="align each frame to the model fused so far (default) or to the previous frame",
    )
    p.set_defaults(func=cmd_track)

    p = sub.add_parser(
        "demo",
        help="scan the built-in bunny on a virtual turntable and build its model, end to end",
    )
    p.add_argument("--out", default="demo-out", help="output folder (default demo-out)")
    p.add_argument(
        "--single", action="store_true", help="one Gray-code view only (the scanner core demo)"
    )
    p.add_argument("--views", type=int, default=8, help="turntable views (default 8)")
    p.add_argument(
        "--method",
        choices=("tsdf", "poisson", "vcg"),
        default="tsdf",
        help="how the views are merged (default tsdf)",
    )
    p.add_argument(
        "--camera-scale",
        type=float,
        default=1.0,
        help="camera resolution factor (default 1 = 1280x1024)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--calibrate",
        action="store_true",
        help="single view: first calibrate the rig from 8 rendered chessboard views (about a "
        "minute) and scan through the calibrated rig",
    )
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser(
        "dataset",
        help="render a synthetic scan dataset from a spec (JSON) on a Dask cluster",
        description="Render every scan of a dataset spec (see the README and "
        "examples/dataset-small.json), each into its own capture folder under --out, with "
        "index.jsonl and summary.json. Scan i depends only on the spec's seed and i: the same "
        "spec gives the same files on any number of workers.",
    )
    p.add_argument("spec", help="the dataset spec (.json)")
    p.add_argument("--out", required=True, help="the dataset folder (new or empty)")
    where = p.add_mutually_exclusive_group()
    where.add_argument(
        "--workers", type=int, help="local Dask workers (default: one per two cores)"
    )
    where.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="a running Dask scheduler (tcp://host:8786, or its --scheduler-file)",
    )
    where.add_argument("--serial", action="store_true", help="in this process, without Dask")
    p.add_argument(
        "--resume", action="store_true", help="finish a dataset begun in --out (same spec)"
    )
    p.add_argument(
        "--retries",
        type=int,
        default=2,
        help="tries again for a scan lost to a worker crash or similar (default 2)",
    )
    p.add_argument(
        "--memory-limit",
        default="4GiB",
        help="per local worker; Dask restarts a worker above it (default 4GiB)",
    )
    p.set_defaults(func=cmd_dataset)
    parser.command = command if command in sub.choices else None
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit status (2 for bad input, with a one-line message)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    command = next((a for a in argv if not a.startswith("-")), "")
    args = build_parser(command).parse_args(argv)
    skip_numba_blas_probe()  # slscan's own process: no compiled code of it needs BLAS
    prefer_ahead_of_time()  # kernels built ahead of time where current: no Numba start-up
    reuse_freed_memory()  # its arrays reuse freed pages instead of faulting fresh ones in
    try:
        args.func(args)
    except SlscanError as exc:
        print(f"slscan: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a file or folder that cannot be read or written
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"slscan: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("\nslscan: error: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
