"""The scanner core's speed at 1280×1024 on this machine: each compiled (Numba) kernel against
the NumPy code it replaced (kept as the tested reference, ``SLSCAN_NO_NUMBA=1``) in the same
run, with 1 and 2 threads; whole commands as processes against a plain NumPy script doing the
same I/O; peak resident memory of the decode and simulate commands.

Captures are simulated (the bunny scene through the default rig, 1280×800 projector).
"""

from __future__ import annotations

import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import cv2
import numba
import numpy as np
from bench_decode import naive_gray
from harness import Row, median_time
from slscan.acquisition.frame_file import FRAMES_IN_MEMORY_VARIABLE
from slscan.decode import DeBruijn, GrayCode, PhaseShift
from slscan.decode.triangular import Triangular
from slscan.simulate import RenderSettings, SensorModel, VirtualRig, default_scene
from slscan.simulate.renderer import FRAMES_IN_FLIGHT
from slscan.triangulate import RangeMap, default_rig
from slscan.triangulate.outliers import reject_outliers_with_continuity
from slscan.triangulate.rangemap import grid_normals

SLSCAN = [sys.executable, "-m", "slscan.pipeline.cli"]

# The plain NumPy integer Gray decoder as a user would write it: read the PNGs, decode,
# write an .npz (the same I/O as `slscan decode`).
PLAIN_SCRIPT = """
import sys, json, cv2, numpy as np
from pathlib import Path
folder, out = Path(sys.argv[1]), sys.argv[2]
m = json.loads((folder / "capture.json").read_text())
f = [cv2.imread(str(folder / e["file"]), cv2.IMREAD_UNCHANGED).astype(np.float32)
     for e in m["frames"]]
w, h = m["codec"]["params"]["width"], m["codec"]["params"]["height"]
mask = f[0] - f[1] > 12
out_maps, k = [], 2
for size in (w, h):
    bits = int(np.ceil(np.log2(size)))
    code = np.zeros(f[0].shape, np.int64)
    for b in range(bits - 1, -1, -1):
        code |= (f[k] > f[k + 1]).astype(np.int64) << b
        k += 2
    value = code.copy()
    for b in range(1, bits):
        value ^= code >> b
    out_maps.append(value.astype(np.float32))
np.savez(out, u=out_maps[0], v=out_maps[1], mask=mask)
"""


@contextmanager
def numpy_path():
    """The NumPy reference code instead of the compiled kernels (the code before them)."""
    os.environ["SLSCAN_NO_NUMBA"] = "1"
    try:
        yield
    finally:
        del os.environ["SLSCAN_NO_NUMBA"]


@contextmanager
def threads(n: int):
    before = numba.get_num_threads()
    numba.set_num_threads(n)
    try:
        yield
    finally:
        numba.set_num_threads(before)


def _compare(group: str, name: str, fn, reps: int, note: str = "") -> list[Row]:
    """Rows: compiled on 2 threads (the baseline), compiled on 1 thread, the NumPy path."""
    base = f"{name}: compiled, 2 threads"
    t2 = median_time(fn, reps)
    with threads(1):
        t1 = median_time(fn, reps)
    with numpy_path():
        tn = median_time(fn, max(2, reps // 2))
    return [
        Row(group, base, t2, reps, note=note),
        Row(group, f"{name}: compiled, 1 thread", t1, reps, baseline=base),
        Row(group, f"{name}: NumPy (before)", tn, max(2, reps // 2), baseline=base),
    ]


# Codecs whose decode commands are measured beside Gray's (simulate options).
OTHER_CODECS = {
    "phase N = 8 + Gray": ["--codec", "phase"],
    "phase N = 8 heterodyne": ["--codec", "phase", "--unwrapping", "heterodyne"],
    "triangular N = 6": ["--codec", "triangular"],
}


def _process(args: list[str], reps: int) -> tuple[float, float]:
    """Median wall time of a command as a fresh process, and its peak resident memory (GB)."""
    times, peak = [], 0.0
    for _ in range(reps):
        t0 = time.perf_counter()
        subprocess.run(args, check=True, capture_output=True)
        times.append(time.perf_counter() - t0)
        peak = max(peak, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1e6)
    return sorted(times)[len(times) // 2], peak


def _alternated(commands: dict[str, tuple[list[str], dict]], reps: int) -> dict[str, float]:
    """Median wall times of commands (arguments, extra environment) as fresh processes, run
    in turn ``reps`` times so that this machine's drifting speed affects each alike."""
    times: dict[str, list[float]] = {name: [] for name in commands}
    for _ in range(reps):
        for name, (args, env) in commands.items():
            t0 = time.perf_counter()
            subprocess.run(args, check=True, capture_output=True, env={**os.environ, **env})
            times[name].append(time.perf_counter() - t0)
    return {name: sorted(t)[len(t) // 2] for name, t in times.items()}


def _peak_of(args: list[str], env: dict | None = None) -> float:
    """Peak resident memory (GB) of one run of a command (with extra environment ``env``),
    measured by /usr/bin/time-like accounting of a child that runs it (RUSAGE_CHILDREN keeps
    the largest child so far)."""
    code = (
        "import resource, subprocess, sys; subprocess.run(sys.argv[1:], check=True, "
        "capture_output=True); print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, *args],
        check=True,
        capture_output=True,
        env={**os.environ, **(env or {})},
    )
    return int(out.stdout) / 1e6


def _copy_frames(capture: Path, out: Path, change) -> Path:
    """A copy of ``capture`` with ``change`` applied to every frame (no rig, no truth)."""
    import json

    out.mkdir()
    manifest = json.loads((capture / "capture.json").read_text())
    for entry in manifest["frames"]:
        img = cv2.imread(str(capture / entry["file"]), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(out / entry["file"]), change(img), [cv2.IMWRITE_PNG_COMPRESSION, 1])
    manifest.update(rig=None, ground_truth=None)
    (out / "capture.json").write_text(json.dumps(manifest))
    return out


def run(quick: bool = False) -> list[Row]:
    reps = 3 if quick else 7
    rig = default_rig()
    W, H = rig.projector.size
    vr = VirtualRig(default_scene(), rig, RenderSettings())
    rows: list[Row] = []

    gray = GrayCode(W, H)
    frames = vr.capture(gray.patterns())
    stack = np.stack(frames)
    group = "speed: Gray decode 1280×1024, 44 frames"
    rows += _compare(
        group, "sub-pixel (validity, σ, confidence)", lambda: gray.decode(frames), reps
    )
    rows += _compare(group, "integer", lambda: GrayCode(W, H, subpixel=False).decode(frames), reps)
    base = "sub-pixel (validity, σ, confidence): compiled, 2 threads"
    rows.append(
        Row(
            group,
            "sub-pixel, frames given as one N×H×W stack",
            median_time(lambda: gray.decode(stack), reps),
            reps,
            baseline=base,
        )
    )
    rows.append(
        Row(
            group,
            "plain NumPy integer decoder (no validity, sub-pixel, σ)",
            median_time(lambda: naive_gray(frames, W, H), reps),
            reps,
            baseline=base,
        )
    )

    from slscan.decode.frame_order import check_gray_order

    rows += _compare(
        "speed: Gray frame-order check 1280×1024",
        "frame-order check (44-frame stack)",
        lambda: check_gray_order(gray, stack),
        reps,
        note="run by slscan decode and reconstruct after every Gray decode",
    )

    phase = PhaseShift(W, H, steps=8)
    phase_frames = vr.capture(phase.patterns())
    rows += _compare(
        "speed: phase N=8 + Gray, both axes",
        "phase",
        lambda: phase.decode(phase_frames),
        reps,
        note=f"{phase.frame_count} frames",
    )
    tri = Triangular(W, H, steps=6)
    tri_frames = vr.capture(tri.patterns())
    rows += _compare(
        "speed: triangular N=6, both axes",
        "triangular",
        lambda: tri.decode(tri_frames),
        reps,
        note=f"{tri.frame_count} frames",
    )

    debruijn = DeBruijn(W, H)
    colour = VirtualRig(default_scene(), rig, RenderSettings(sensor=SensorModel(color=True)))
    debruijn_frames = colour.capture(debruijn.patterns())
    del colour
    rows += _compare(
        "speed: De Bruijn one shot 1280×1024",
        "De Bruijn k=7 n=3",
        lambda: debruijn.decode(debruijn_frames),
        reps,
        note="1 RGB frame",
    )

    corr = gray.decode(frames)
    group = "speed: triangulate 1280×1024"
    rows += _compare(
        group,
        "reprojection-optimal with σ",
        lambda: RangeMap.from_correspondence(rig, corr, reject=False),
        reps,
        note=f"{int(corr.mask.sum())} correspondences; includes normals",
    )
    rmap = RangeMap.from_correspondence(rig, corr)
    fx = rig.camera.fx

    def products() -> None:  # as RangeMap.from_correspondence runs them
        keep, edges = reject_outliers_with_continuity(rmap.points, rmap.mask, fx)
        grid_normals(rmap.points, keep, fx, edges=edges)

    rows += _compare(
        group, "range-map products (flying pixels, components, normals)", products, reps
    )
    with tempfile.TemporaryDirectory() as tmp:
        ply = Path(tmp) / "scan.ply"
        t_ply = median_time(lambda: rmap.save_ply(ply), reps)
        rows.append(
            Row(group, f"binary PLY, {rmap.count} points with normals, colour, σ", t_ply, reps)
        )
        t_mesh = median_time(lambda: rmap.save_ply(ply, mesh=True), max(2, reps // 2))
        rows.append(Row(group, "binary PLY with mesh faces", t_mesh, max(2, reps // 2)))

    group = "speed: decode + triangulate (one scan)"

    def scan() -> None:
        RangeMap.from_correspondence(rig, gray.decode(frames))

    rows += _compare(group, "Gray sub-pixel decode + triangulate + rejection", scan, reps)

    group = "speed: simulated capture 1280×1024"

    def precompute() -> None:
        VirtualRig(default_scene(), rig, RenderSettings()).precompute()

    t_pre = median_time(precompute, 1, warmup=0)
    with numpy_path():
        t_pre_np = median_time(precompute, 1, warmup=0)
    rows += [
        Row(group, "precompute (9 Mitsuba passes + transport assembly): compiled", t_pre, 1),
        Row(
            group,
            "precompute: NumPy + SciPy assembly (before)",
            t_pre_np,
            1,
            baseline="precompute (9 Mitsuba passes + transport assembly): compiled",
        ),
    ]
    pattern = gray.patterns()[5]
    t_frame = median_time(lambda: vr.frame(pattern, 5), 10)
    rows.append(Row(group, "one frame: transport product + sensor noise", t_frame, 10))
    patterns = gray.patterns()
    t_each = median_time(lambda: vr.capture(patterns), 3) / len(patterns)
    rows.append(
        Row(
            group,
            f"per frame of a {len(patterns)}-frame capture ({FRAMES_IN_FLIGHT} rendered at once)",
            t_each,
            3,
            baseline="one frame: transport product + sensor noise",
        )
    )

    group = "speed: whole commands (fresh processes)"
    with tempfile.TemporaryDirectory() as tmp:
        capture = Path(tmp) / "cap"
        t_sim, _ = _process([*SLSCAN, "simulate", "--out", str(capture), "--codec", "gray"], 1)
        sim_peak = _peak_of(
            [*SLSCAN, "simulate", "--out", str(Path(tmp) / "cap2"), "--codec", "gray"]
        )
        out = Path(tmp) / "corr.npz"
        script = Path(tmp) / "plain.py"
        script.write_text(PLAIN_SCRIPT)
        decode = [*SLSCAN, "decode", str(capture), "--out", str(out)]
        timed = _alternated(
            {
                "ahead": (decode, {}),
                "numba": (decode, {"SLSCAN_NO_AOT": "1"}),
                "plain": ([sys.executable, str(script), str(capture), str(out)], {}),
            },
            reps,
        )
        t_dec, t_plain = timed["ahead"], timed["plain"]
        dec_peak = _peak_of([*SLSCAN, "decode", str(capture), "--out", str(out)])
        plain_peak = _peak_of([sys.executable, str(script), str(capture), str(out)])
        # The process's own footprint (interpreter, libraries, compiled kernels): the peak
        # of decoding a 160×128 window of the capture (1/64 of its pixels).
        x0, y0 = (W - 160) // 2, (H - 128) // 2
        tiny = _copy_frames(capture, Path(tmp) / "tiny", lambda f: f[y0 : y0 + 128, x0 : x0 + 160])
        footprint = _peak_of([*SLSCAN, "decode", str(tiny), "--out", str(out)])
        # The other codecs' decode commands and reconstruct: time and peak memory against
        # their frames (uint8, as stored).
        others = {}
        for i, (name, options) in enumerate(OTHER_CODECS.items()):
            folder = Path(tmp) / f"codec{i}"
            _process([*SLSCAN, "simulate", "--out", str(folder), *options], 1)
            command = [*SLSCAN, "decode", str(folder), "--out", str(out)]
            n_frames = len(list(folder.glob("frame_*.png")))
            others[name] = _process(command, 3)[0], _peak_of(command), n_frames
            shutil.rmtree(folder)
        ply = Path(tmp) / "scan.ply"
        rebuild = [*SLSCAN, "reconstruct", str(capture), "--out", str(ply)]
        t_rec, rec_peak = _process(rebuild, 3)[0], _peak_of(rebuild)

        # 12 megapixels: the capture's frames scaled up to 4096×3000, at 8 and 16 bits: past
        # 256 MB of frames, read into a frame file on disk and decoded in bands of rows;
        # against the whole capture read into memory (the code before).
        def scaled(f: np.ndarray) -> np.ndarray:
            return cv2.resize(f, (4096, 3000), interpolation=cv2.INTER_LINEAR)

        whole = {FRAMES_IN_MEMORY_VARIABLE: str(1 << 20)}
        big = {}
        for bits, change in ((8, scaled), (16, lambda f: scaled(f).astype(np.uint16) * 257)):
            folder = _copy_frames(capture, Path(tmp) / f"big{bits}", change)
            command = [*SLSCAN, "decode", str(folder), "--out", str(out)]
            times = _alternated({"bands": (command, {}), "whole": (command, whole)}, 2)
            peaks = {"bands": _peak_of(command), "whole": _peak_of(command, whole)}
            big[bits] = times, peaks
            shutil.rmtree(folder)
    frames_gb = stack.nbytes / 1e9
    megapixels = stack[0].size / 1e6  # the camera's (the projector's size is W×H)
    base = "slscan decode (44-frame capture folder → .npz)"
    rows += [
        Row(
            group,
            "slscan simulate --codec gray (44 frames, direct light)",
            t_sim,
            1,
            note=f"peak memory {sim_peak:.2f} GB",
        ),
        Row(
            group,
            base,
            t_dec,
            reps,
            note=f"peak memory {dec_peak:.2f} GB = {dec_peak / frames_gb:.1f}× the frames "
            f"({frames_gb * 1000:.0f} MB as uint8), of it {footprint:.2f} GB the process "
            f"itself (a 160×128 decode): the data {(dec_peak - footprint) / frames_gb:.1f}× "
            "the frames; includes the frame-order check; kernels built ahead of time "
            "(slscan.compiled_ahead: no Numba start-up, one thread)",
        ),
        Row(
            group,
            "slscan decode with Numba's kernels (SLSCAN_NO_AOT=1)",
            timed["numba"],
            reps,
            baseline=base,
            note="Numba's start-up beside the frame reading; the kernels on 2 threads",
        ),
    ]
    for name, (t, peak, n_frames) in others.items():
        gb = frames_gb * n_frames / len(patterns)
        rows.append(
            Row(
                group,
                f"slscan decode, {name} ({n_frames} frames)",
                t,
                3,
                baseline=base,
                note=f"peak memory {peak:.2f} GB = {peak / gb:.1f}× the frames",
            )
        )
    rows.append(
        Row(
            group,
            "slscan reconstruct (decode, triangulate, rejection, normals, PLY)",
            t_rec,
            3,
            baseline=base,
            note=f"peak memory {rec_peak:.2f} GB = {rec_peak / frames_gb:.1f}× the frames",
        )
    )
    for bits, (times, peaks) in big.items():
        big_gb = frames_gb * 12.288 / megapixels * bits / 8
        name = f"slscan decode of a 4096×3000 44-frame capture, {bits}-bit"
        rows += [
            Row(
                group,
                f"{name}: frame file, bands of rows",
                times["bands"],
                2,
                note=f"{times['bands'] / 12.288:.3f} s per megapixel against "
                f"{t_dec / megapixels:.3f} for the 1280×1024 command; peak memory "
                f"{peaks['bands']:.2f} GB ({big_gb:.2f} GB of frames)",
            ),
            Row(
                group,
                f"{name}: frames in memory, decoded whole (before)",
                times["whole"],
                2,
                baseline=f"{name}: frame file, bands of rows",
                note=f"peak memory {peaks['whole']:.2f} GB",
            ),
        ]
    rows += [
        Row(
            group,
            "plain NumPy integer Gray script, same PNGs and .npz",
            t_plain,
            reps,
            baseline=base,
            note=f"peak memory {plain_peak:.2f} GB",
        ),
    ]
    return rows
