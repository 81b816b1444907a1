"""Decoder speed at 1280×1024 against OpenCV's structured_light module and plain NumPy.

Gray code runs on the real kamino410 capture (42 frames, 1024×768 projector) when
``../shared/data`` is present, else on a simulated one; phase shift on a simulated capture of
the bunny scene through the default rig.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
from harness import Row, median_time
from slscan.acquisition.capture_folder import read_frame_folder
from slscan.decode import GrayCode, PhaseShift
from slscan.decode.gray import gray_decode
from slscan.simulate import RenderSettings, VirtualRig, default_scene
from slscan.triangulate import default_rig

KAMINO = (
    Path(__file__).resolve().parents[2]
    / "shared"
    / "data"
    / "procam-calibration-kamino410"
    / "sample_data"
    / "capture_0"
)


def naive_gray(frames: list[np.ndarray], width: int, height: int) -> tuple[np.ndarray, ...]:
    """The textbook NumPy Gray decoder: float64, threshold each bit against its inverse,
    Gray → binary bit by bit, contrast mask. No sub-pixel, no mixed-pixel rejection."""
    f = [x.astype(np.float64) for x in frames]
    white, black = f[0], f[1]
    mask = (white - black) > 10
    out = []
    k = 2
    for size in (width, height):
        bits = int(np.ceil(np.log2(size)))
        code = np.zeros(white.shape, np.int64)
        for b in range(bits - 1, -1, -1):
            code |= (f[k] > f[k + 1]).astype(np.int64) << b
            k += 2
        binary = code.copy()
        for b in range(1, bits):
            binary ^= code >> b
        out.append(binary)
    return out[0], out[1], mask


def naive_phase(frames: list[np.ndarray], codec: PhaseShift) -> np.ndarray:
    """Textbook N-step phase (float64 arctan2) + Gray period index, columns only."""
    f = np.stack([x.astype(np.float64) for x in frames])
    bits = int(np.ceil(np.log2(np.ceil(2 * codec.width / codec.period))))
    gray = f[2 : 2 + 2 * bits]
    ph = f[2 + 2 * bits : 2 + 2 * bits + codec.steps]
    d = 2 * np.pi * np.arange(codec.steps) / codec.steps
    phase = np.mod(
        np.arctan2(np.tensordot(np.sin(d), ph, 1), np.tensordot(np.cos(d), ph, 1)), 2 * np.pi
    )
    code = np.zeros(phase.shape, np.int64)
    for i in range(bits):
        code |= (gray[2 * i] > gray[2 * i + 1]).astype(np.int64) << (bits - 1 - i)
    half = gray_decode(code, bits)
    return ((half >> 1) + phase / (2 * np.pi)) * codec.period - 0.5


def opencv_getprojpixel_all(frames: list[np.ndarray], width: int, height: int) -> int:
    gp = cv2.structured_light.GrayCodePattern.create(width, height)
    patterns = frames[2:]
    H, W = frames[0].shape[:2]
    ok = 0
    for y in range(H):
        for x in range(W):
            err, _ = gp.getProjPixel(patterns, x, y)
            ok += not err
    return ok


def run(quick: bool = False) -> list[Row]:
    rows: list[Row] = []
    group = "Gray decode 1280×1024"
    if KAMINO.is_dir():
        capture = read_frame_folder(KAMINO, "opencv-graycode", (1024, 768))
        frames, (pw, ph), source = capture.frames, (1024, 768), "real kamino410 capture_0"
    else:
        rig = default_rig()
        codec = GrayCode(*rig.projector.size)
        frames = VirtualRig(default_scene(), rig).capture(codec.patterns())
        (pw, ph), source = rig.projector.size, "simulated bunny"
    reps = 3 if quick else 7
    sub = GrayCode(pw, ph)
    whole = GrayCode(pw, ph, subpixel=False)
    t_sub = median_time(lambda: sub.decode(frames), reps)
    t_int = median_time(lambda: whole.decode(frames), reps)
    t_naive = median_time(lambda: naive_gray(frames, pw, ph), reps)
    base = "slscan gray, integer"
    rows.append(Row(group, base, t_int, reps, note=f"{len(frames)} frames, {source}"))
    rows.append(
        Row(
            group,
            "slscan gray, sub-pixel (default)",
            t_sub,
            reps,
            baseline=base,
            note="target ≤ 0.25 s",
        )
    )
    rows.append(Row(group, "plain NumPy Gray decoder", t_naive, reps, baseline=base))
    # The 44-frame capture of the default 1280×800 projector, simulated (the bunny).
    rig = default_rig()
    sim_codec = GrayCode(*rig.projector.size)
    sim_frames = VirtualRig(default_scene(), rig).capture(sim_codec.patterns())
    t_sim = median_time(lambda: sim_codec.decode(sim_frames), reps)
    rows.append(
        Row(
            group,
            "slscan gray, sub-pixel, 44 frames (simulated bunny)",
            t_sim,
            reps,
            baseline=base,
            note="target ≤ 0.25 s",
        )
    )
    gp = cv2.structured_light.GrayCodePattern.create(pw, ph)
    pats = frames[2:]
    if not quick:
        t_cv = median_time(lambda: opencv_getprojpixel_all(frames, pw, ph), 1, warmup=0)
        rows.append(
            Row(
                group,
                "OpenCV GrayCodePattern.getProjPixel, every pixel",
                t_cv,
                1,
                baseline=base,
                note="Python loop over pixels, as its API requires",
            )
        )
    # OpenCV's own decode() is for a rectified stereo pair; time it with the capture as both.
    gp.decode(  # warm-up
        [pats, pats],
        None,
        [frames[1], frames[1]],
        [frames[0], frames[0]],
        cv2.structured_light.DECODE_3D_UNDERWORLD,
    )
    t_stereo = median_time(
        lambda: gp.decode(
            [pats, pats],
            None,
            [frames[1], frames[1]],
            [frames[0], frames[0]],
            cv2.structured_light.DECODE_3D_UNDERWORLD,
        ),
        1 if quick else 3,
    )
    rows.append(
        Row(
            group,
            "OpenCV GrayCodePattern.decode (stereo, same image twice)",
            t_stereo,
            1 if quick else 3,
            baseline=base,
        )
    )

    group = "phase shift decode 1280×1024"
    rig = default_rig()
    vr = VirtualRig(default_scene(), rig, RenderSettings(projector_filter="bilinear"))
    ps = PhaseShift(*rig.projector.size, steps=8)
    ps_frames = vr.capture(ps.patterns())
    t_ps = median_time(lambda: ps.decode(ps_frames), reps)
    base = "slscan phase N=8 + Gray, both axes"
    rows.append(Row(group, base, t_ps, reps, note=f"{ps.frame_count} frames; target ≤ 0.3 s"))
    cols_only = PhaseShift(*rig.projector.size, steps=8, axes="columns")
    col_frames = ps_frames[: cols_only.frame_count]
    t_col = median_time(lambda: cols_only.decode(col_frames), reps)
    rows.append(Row(group, "slscan phase N=8 + Gray, columns only", t_col, reps, baseline=base))
    t_np = median_time(lambda: naive_phase(col_frames, cols_only), reps)
    rows.append(
        Row(
            group,
            "plain NumPy phase N=8 + Gray, columns only",
            t_np,
            reps,
            baseline="slscan phase N=8 + Gray, columns only",
        )
    )
    # OpenCV SinusoidalPattern: 3-step PSP with its own markers and spatial unwrapping.
    params = cv2.structured_light.SinusoidalPattern.Params()
    params.width, params.height = rig.projector.size
    params.nbrOfPeriods = rig.projector.width // 16
    params.methodId = cv2.structured_light.PSP
    params.horizontal = False
    params.setMarkers = False
    sp = cv2.structured_light.SinusoidalPattern.create(params)
    _ok, cv_patterns = sp.generate()
    cv_frames = vr.capture(
        [np.asarray(p)[..., 0] if np.asarray(p).ndim == 3 else np.asarray(p) for p in cv_patterns]
    )

    def opencv_psp() -> None:
        wrapped, shadow = sp.computePhaseMap(cv_frames)[:2]
        sp.unwrapPhaseMap(wrapped, (rig.camera.width, rig.camera.height), shadowMask=shadow)

    t_cvp = median_time(opencv_psp, 1 if quick else 3)
    rows.append(
        Row(
            group,
            "OpenCV SinusoidalPattern PSP (3 frames, spatial unwrap)",
            t_cvp,
            1 if quick else 3,
            baseline=base,
        )
    )
    three = PhaseShift(*rig.projector.size, steps=3, axes="columns")
    three_frames = VirtualRig(
        default_scene(), rig, RenderSettings(projector_filter="bilinear")
    ).capture(three.patterns())
    t3 = median_time(lambda: three.decode(three_frames), reps)
    rows.append(Row(group, "slscan phase N=3 + Gray, columns only", t3, reps, baseline=base))
    rows += _debruijn_rows(rig, reps)
    rows += _command_rows(reps)
    return rows


def _debruijn_rows(rig, reps: int) -> list[Row]:
    """One-shot De Bruijn decode of one colour frame: the compiled decoder against the NumPy
    decoder it replaced (the same result, tests/test_debruijn.py)."""
    from slscan.decode import DeBruijn
    from slscan.simulate import SensorModel

    group = "De Bruijn decode 1280×1024"
    codec = DeBruijn(*rig.projector.size)
    settings = RenderSettings(projector_filter="bilinear", sensor=SensorModel(color=True))
    frames = VirtualRig(default_scene(), rig, settings).capture(codec.patterns())
    codec.decode(frames)  # compile (or load the cached kernel)
    t_kernel = median_time(lambda: codec.decode(frames), reps)
    os.environ["SLSCAN_NO_NUMBA"] = "1"
    try:
        t_numpy = median_time(lambda: codec.decode(frames), reps)
    finally:
        del os.environ["SLSCAN_NO_NUMBA"]
    base = "slscan debruijn, one shot (compiled)"
    return [
        Row(group, base, t_kernel, reps, note="1 frame, simulated bunny; target ≤ 100 ms"),
        Row(group, "slscan debruijn, NumPy decoder (before)", t_numpy, reps, baseline=base),
    ]


def _command_rows(reps: int) -> list[Row]:
    """Start-up of the command line as a fresh process (what a user waits for first)."""
    import subprocess
    import sys
    import time

    def process(*args: str) -> float:
        times = []
        for _ in range(reps):
            t0 = time.perf_counter()
            subprocess.run([sys.executable, *args], check=True, capture_output=True)
            times.append(time.perf_counter() - t0)
        return sorted(times)[len(times) // 2]

    group = "command start-up"
    t_python = process("-c", "pass")
    t_import = process("-c", "import slscan")
    t_help = process("-m", "slscan.pipeline.cli", "--help")
    t_scipy = process("-c", "import scipy.stats")
    base = "python -c pass"
    return [
        Row(group, base, t_python, reps, note="the interpreter alone"),
        Row(group, "import slscan", t_import, reps, baseline=base, note="target ≤ 0.3 s"),
        Row(group, "slscan --help", t_help, reps, baseline=base, note="target ≤ 0.3 s"),
        Row(group, "import scipy.stats (once imported by slscan.decode)", t_scipy, reps),
    ]
