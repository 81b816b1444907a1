"""Decoder accuracy against exact ground truth: one row per codec and scene.

The default rig at default noise, seen through windows of its full-resolution camera (the
real pixel footprint, fewer pixels), with the projector's lens blur modelled (bilinear
texels). Errors are in projector pixels against the continuous ground truth; gross outliers
(> 1 px) are counted over decoded lit pixels whose footprint does not straddle a depth
discontinuity, and separately over those mixed pixels. "σ honesty" is the RMS error of u over
the RMS of the decoder's predicted σ on the same (not gross) pixels: 1.00 is an honest σ,
above 1 an over-confident one.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from slscan.decode import DeBruijn, GrayCode, PhaseShift, Triangular
from slscan.pipeline.evaluation import fit_sphere, score_correspondence
from slscan.simulate import (
    RenderSettings,
    SensorModel,
    VirtualRig,
    plane_scene,
    sphere_scene,
)
from slscan.simulate.scene import default_scene, v_groove_scene
from slscan.triangulate import RangeMap, default_rig

V_GROOVE = v_groove_scene()


def _rig(width: int, height: int):
    rig = default_rig()
    cam = rig.camera
    return rig.with_camera(
        cam.cropped((cam.width - width) // 2, (cam.height - height) // 2, width, height)
    )


def scenes(quick: bool):
    lens = RenderSettings(projector_filter="bilinear")
    gi = RenderSettings(
        projector_filter="bilinear", light="global", global_spp=16 if quick else 64, max_depth=5
    )
    return [
        ("plane", plane_scene(), _rig(200, 200), lens),
        ("sphere r=25 mm", sphere_scene(), _rig(300, 300), lens),
        ("bunny", default_scene(), _rig(320, 256), lens),
        ("V-groove, interreflections", V_GROOVE, _rig(160, 160), gi),
        ("dark surface (albedo 0.05)", plane_scene(albedo=0.05), _rig(200, 200), lens),
        ("strong ambient (0.5)", plane_scene(ambient=0.5), _rig(200, 200), lens),
    ]


def codecs(width: int, height: int):
    return [
        ("gray, plain (no robust rule)", GrayCode(width, height, robust=False)),
        ("gray, integer", GrayCode(width, height, subpixel=False)),
        ("gray, sub-pixel", GrayCode(width, height)),
        ("XOR-04, sub-pixel", GrayCode(width, height, code="xor04")),
        ("XOR-02, sub-pixel", GrayCode(width, height, code="xor02")),
        ("phase N=8, Gray unwrap", PhaseShift(width, height, steps=8)),
        ("phase N=8, heterodyne", PhaseShift(width, height, steps=8, unwrapping="heterodyne")),
        ("phase N=4, no gamma comp.", PhaseShift(width, height, steps=4)),
        ("phase N=4, gamma comp.", PhaseShift(width, height, steps=4, gamma=2.2)),
        ("triangular N=6, gamma comp.", Triangular(width, height, steps=6, gamma=2.2)),
        ("triangular N=3, gamma comp.", Triangular(width, height, steps=3, gamma=2.2)),
        ("triangular N=2, gamma comp.", Triangular(width, height, steps=2, gamma=2.2)),
        ("De Bruijn k=7 n=3 (one shot, RGB camera)", DeBruijn(width, height)),
        ("De Bruijn NIR n=8 q=2 150 (one shot)", DeBruijn.nir(width, height)),
    ]


def run(quick: bool = False) -> list[str]:
    lines = [
        "## Decoder accuracy against ground truth",
        "",
        __doc__.strip().replace("\n", " "),
        "",
        "| scene | codec | frames | coverage | RMS u (px) | p99 u (px) | σ honesty | gross "
        "| gross, mixed pixels | sphere radius error (mm) | sphere form RMS (mm) |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for scene_name, scene, rig, settings in scenes(quick):
        vr = VirtualRig(scene, rig, settings)
        gt = vr.ground_truth()
        color_vr = None
        for codec_name, codec in codecs(*rig.projector.size):
            if isinstance(codec, DeBruijn):  # colour stripes need the RGB camera
                if color_vr is None:
                    color_vr = VirtualRig(
                        scene, rig, replace(settings, sensor=SensorModel(color=True))
                    )
                corr = codec.decode(color_vr.capture(codec.patterns()))
            else:
                corr = codec.decode(vr.capture(codec.patterns()))
            s = score_correspondence(corr, gt)
            radius = form = ""
            if scene_name.startswith("sphere"):
                rm = RangeMap.from_correspondence(rig, corr)
                sel = rm.mask & (np.linalg.norm(rm.points - [0, 0, 500], axis=-1) < 30)
                _, r, res = fit_sphere(rm.points[sel])
                radius, form = f"{r - 25:+.4f}", f"{np.sqrt(np.mean(res**2)):.4f}"
            lines.append(
                f"| {scene_name} | {codec_name} | {codec.frame_count} | {s.coverage:.2%} | "
                f"{s.rms_u:.4f} | {s.p99_u:.3f} | {s.sigma_ratio_u:.2f} | {s.gross:.3%} | "
                f"{s.gross_mixed:.1%} | "
                f"{radius} | {form} |"
            )
    return lines
