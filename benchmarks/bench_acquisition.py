"""The capture session: time per pattern over the physical minimum, beside the fixed delays
peers use, and the session's own cost per frame (checks, writing).

The simulated rig (``acquisition.simulated``) stands in for a real one: display latency
80 ± 5 ms, a 30 fps camera exposing 30 ms whose driver buffers 4 stale frames, 60 Hz
display, Gray code (44 frames, 1280×800 projector). The physical minimum per pattern is
settle + exposure + one refresh (the vsync the swap waits for). Peers' loops are "show,
sleep a fixed delay, take the next frame": SLStudio's software mode sleeps 100 ms,
kamino410's procam-calibration capture about 0.6 s per pattern (here: 0.5 s + the frame).
Wrong frames are counted against the simulator's record of what each frame saw.

On the virtual clock the times are exact and the simulator's rendering costs nothing; on
the wall clock (a 320×256 camera, so rendering takes ~1 ms) they include everything the
session does. The per-frame cost is measured at 1280×1024.
"""

from __future__ import annotations

import shutil
import statistics
from dataclasses import replace
from pathlib import Path

import numpy as np
from slscan.acquisition.capture_folder import CaptureWriter
from slscan.acquisition.devices import MonotonicClock, VirtualClock
from slscan.acquisition.latency import calibrate_latency
from slscan.acquisition.session import NAIVE, CaptureSession, SyncPolicy
from slscan.acquisition.simulated import SimCamera, SimProjector
from slscan.decode import GrayCode
from slscan.simulate import VirtualRig, sphere_scene
from slscan.simulate.renderer import RenderSettings
from slscan.triangulate import default_rig

HERE = Path(__file__).resolve().parent
LATENCY, JITTER, FPS, EXPOSURE, BUFFERED = 0.08, 0.005, 30.0, 0.030, 4
REFRESH = 1 / 60
CALIBRATED = SyncPolicy()  # the settle time measured by calibrate_latency first


def _capture(virtual, policy, clock, out: Path, triggered=False, patterns=None, codec=None):
    shutil.rmtree(out, ignore_errors=True)
    projector = SimProjector(virtual.rig.projector.size, clock, latency=LATENCY, jitter=JITTER)
    camera = SimCamera(
        virtual,
        projector,
        clock,
        1 / FPS,
        exposure=EXPOSURE,
        triggered=triggered,
        buffered=BUFFERED,
        phase=0.0123,
    )
    if policy is CALIBRATED:
        policy = replace(policy, settle=calibrate_latency(projector, camera, clock).settle)
    writer = CaptureWriter(out, codec.name, codec.params(), codec.pattern_names())
    session = CaptureSession(projector, camera, clock, policy)
    t0 = clock.now()
    records = session.capture(patterns, writer)
    per = (clock.now() - t0) / len(records)
    wrong = sum(camera.records[r["sequence"]].pattern() != i for i, r in enumerate(records))
    return per, wrong, records, session


def _rig(scale: float):
    rig = default_rig()
    return rig.with_camera(rig.camera.scaled(scale))


def run(quick: bool = False) -> list[str]:
    out = HERE / "out" / "acquisition"
    codec = GrayCode(1280, 800)
    patterns = codec.patterns()
    lines = [
        "## Capture session (simulated rig: 80 ± 5 ms display latency, 30 fps camera with 4 "
        "buffered frames, 30 ms exposure, 60 Hz, Gray code 44 frames)",
        "",
    ]
    # --- virtual clock, full-size camera
    virtual = VirtualRig(sphere_scene(), _rig(1.0), RenderSettings(seed=1))
    virtual.precompute()
    calibrated = CALIBRATED
    loops = {
        "slscan session, free-running camera": (calibrated, False),
        "slscan session, software-triggered camera": (calibrated, True),
        "SLStudio software mode (show, sleep 100 ms, next frame)": (NAIVE, False),
        "kamino410-style (show, sleep 500 ms, next frame)": (replace(NAIVE, settle=0.5), False),
    }
    lines += [
        "Virtual clock, 1280×1024 camera:",
        "",
        "| loop | settle | per pattern | over the physical minimum | wrong frames |",
        "|---|---:|---:|---:|---:|",
    ]
    overhead = None
    for name, (policy, triggered) in loops.items():
        clock = VirtualClock()
        per, wrong, records, session = _capture(
            virtual, policy, clock, out / "virtual", triggered, patterns, codec
        )
        minimum = session.settle + EXPOSURE + REFRESH
        lines.append(
            f"| {name} | {session.settle * 1e3:.1f} ms | {per * 1e3:.1f} ms | "
            f"{per / minimum:.2f}× | {wrong} / {len(records)} |"
        )
        if name.startswith("slscan session, free"):
            overhead = records
    verify = [r["verify_ms"] for r in overhead]
    queue = [r["queue_ms"] for r in overhead]
    write = [r["write_ms"] for r in overhead]
    critical = np.add(verify, queue)
    lines += [
        "",
        "The physical minimum is the loop's own settle time + exposure + one refresh; the "
        "peers' fixed delays are that loop's settle. The free-running camera also waits for "
        "the next exposure to begin (half a frame period on average).",
        "",
        f"Session cost per frame at 1280×1024 (medians over {len(verify)} frames): on the "
        f"capture's critical path, checks {statistics.median(verify):.1f} ms + handing the "
        f"frame to the writer thread {statistics.median(queue):.2f} ms = "
        f"{statistics.median(critical):.1f} ms (95th percentile "
        f"{np.percentile(critical, 95):.1f} ms); the writer thread's PNG encoding, fsync and "
        f"manifest take {statistics.median(write):.1f} ms per frame, overlapping the next "
        "pattern's settle time.",
        "",
    ]
    # --- wall clock, small camera
    small = VirtualRig(sphere_scene(), _rig(0.25), RenderSettings(seed=1))
    small.precompute()
    lines += [
        "Wall clock, 320×256 camera (everything the session does, in real time):",
        "",
        "| loop | settle | per pattern | over the physical minimum | wrong frames |",
        "|---|---:|---:|---:|---:|",
    ]
    for name in (
        "slscan session, free-running camera",
        "slscan session, software-triggered camera",
    ):
        policy, triggered = loops[name]
        per, wrong, records, session = _capture(
            small, policy, MonotonicClock(), out / "wall", triggered, patterns, codec
        )
        minimum = session.settle + EXPOSURE + REFRESH
        lines.append(
            f"| {name} | {session.settle * 1e3:.1f} ms | {per * 1e3:.1f} ms | "
            f"{per / minimum:.2f}× | {wrong} / {len(records)} |"
        )
    return lines
