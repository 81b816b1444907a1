"""Render speed of the virtual rig at 1280×1024: the light-transport renderer against full
Mitsuba renders, with the scene loaded once against reloading it for every pattern, in direct
light and with global illumination."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from harness import Row, median_time
from slscan.decode import GrayCode
from slscan.simulate import RenderSettings, VirtualRig, default_scene
from slscan.simulate.mitsuba_scene import pad_pattern, scene_dict, sensor_dict
from slscan.simulate.variant import mitsuba
from slscan.triangulate import default_rig

GROUP = "render 1280×1024"


def _reload_render(scene, rig, pattern: np.ndarray, spp: int, depth: int, jitter: bool) -> None:
    """The naive way: build and load the whole Mitsuba scene for each pattern."""
    mi = mitsuba()
    d = scene_dict(mi, scene, rig, 500.0**2)
    d["projector"]["irradiance"]["bitmap"] = mi.Bitmap(pad_pattern(pattern))
    s = mi.load_dict(d)
    img = mi.render(
        s,
        sensor=mi.load_dict(sensor_dict(mi, rig.camera, spp=spp, jitter=jitter)),
        integrator=mi.load_dict({"type": "path", "max_depth": depth}),
    )
    np.array(img)


def run(quick: bool = False) -> list[Row]:
    mi = mitsuba()
    rig = default_rig()
    scene = default_scene()
    codec = GrayCode(*rig.projector.size)
    patterns = codec.patterns()
    pattern = patterns[10]
    emitted = RenderSettings().projector.emitted(pattern)
    rows: list[Row] = []
    reps = 2 if quick else 3
    variant = mi.variant()

    # The light-transport renderer: one-off precompute, then a sparse product per frame.
    t0 = time.perf_counter()
    fast = VirtualRig(scene, rig)
    fast.precompute()
    setup = time.perf_counter() - t0
    rows.append(
        Row(
            GROUP,
            "transport: precompute (3×3 sample passes, ground truth, ambient)",
            setup,
            1,
            note=variant,
        )
    )
    per = median_time(lambda: fast.radiance(pattern), repeats=10)
    rows.append(
        Row(
            GROUP,
            "transport: direct, per pattern (scene loaded once)",
            per,
            10,
            note="exact for direct light",
        )
    )
    noise = median_time(lambda: fast.frame(pattern, 3), repeats=10)
    rows.append(Row(GROUP, "transport: direct + sensor noise, per frame", noise, 10))

    def full_capture() -> None:
        vr = VirtualRig(scene, rig)
        vr.capture(patterns)

    total = median_time(full_capture, repeats=1 if quick else 3, warmup=0)
    rows.append(
        Row(
            GROUP,
            "44-frame Gray capture, direct light (load + precompute + frames)",
            total,
            1 if quick else 3,
            note="target ≤ 2.5 s on 2 cores (issue 12)",
        )
    )

    # Full Mitsuba renders: loaded once (swap the texture) vs reloaded per pattern.
    full = VirtualRig(scene, rig, RenderSettings(method="mitsuba"))
    full.radiance(pattern)  # JIT warm-up
    once = median_time(lambda: full.radiance(pattern), repeats=reps, warmup=0)
    rows.append(
        Row(
            GROUP,
            "mitsuba direct (9 spp), per pattern, scene loaded once",
            once,
            reps,
            baseline="transport: direct, per pattern (scene loaded once)",
        )
    )
    reload_ = median_time(
        lambda: _reload_render(scene, rig, emitted, 9, 2, False), repeats=reps, warmup=0
    )
    rows.append(
        Row(
            GROUP,
            "mitsuba direct (9 spp), per pattern, scene reloaded",
            reload_,
            reps,
            baseline="mitsuba direct (9 spp), per pattern, scene loaded once",
        )
    )
    spp = 16 if quick else 64
    gi = VirtualRig(scene, rig, RenderSettings(light="global", global_spp=spp, max_depth=6))
    gi.radiance(pattern)
    gi_once = median_time(lambda: gi.radiance(pattern), repeats=reps, warmup=0)
    rows.append(
        Row(GROUP, f"mitsuba global ({spp} spp, depth 6), per pattern, loaded once", gi_once, reps)
    )
    gi_reload = median_time(
        lambda: _reload_render(scene, rig, emitted, spp, 6, True), repeats=reps, warmup=0
    )
    rows.append(
        Row(
            GROUP,
            f"mitsuba global ({spp} spp, depth 6), per pattern, reloaded",
            gi_reload,
            reps,
            baseline=f"mitsuba global ({spp} spp, depth 6), per pattern, loaded once",
        )
    )

    if not quick:
        root = Path(__file__).resolve().parents[1]
        slscan = Path(sys.executable).with_name("slscan")
        out = root / "benchmarks" / "out" / "demo"
        t0 = time.perf_counter()
        subprocess.run(
            [str(slscan), "demo", "--out", str(out)], check=True, cwd=root, capture_output=True
        )
        rows.append(
            Row(
                "end to end",
                "slscan demo (render, decode, triangulate, PLY, PNG)",
                time.perf_counter() - t0,
                1,
                note="fresh output folder",
            )
        )
    return rows
