"""One sample per camera pixel of direct projector light, traced by Mitsuba without a film.

The transport precompute needs, for every pixel and sub-pixel offset, the hit point, the
geometric normal and the radiance under a white projector. Mitsuba's ``aov`` integrator
around ``path`` (depth 2) gives them, but at 0.85–1.19 s per 1280×1024 pass on 2 cores
(``path`` also casts a BSDF-sampled ray that can only find the delta projector's zero, and
the film splats nine channels per sample). Here the same Mitsuba calls —
``Scene.ray_intersect``, ``Scene.sample_emitter_direction`` (with its shadow ray) and the
surface's ``BSDF.eval`` — run once per ray of Mitsuba's own perspective sensor, sampled at
each pixel's centre as its integrators sample it, in one Dr.Jit kernel: 0.27–0.31 s per
pass, and bit for bit the output of the ``aov`` render (checked on the bunny and on a box
scene: no value differs).

Only for Mitsuba's JIT variants (``llvm_*``, ``cuda_*``), and only for delta emitters (the
rig's projector), whose next-event estimation uses no random sample.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import ModuleType
from typing import Any

import numpy as np

from ..triangulate.rig import Device
from .mitsuba_scene import sensor_dict

CHANNELS = 9  # radiance RGB, hit point xyz (mm, camera frame), geometric normal xyz


def direct_samples(
    mi: ModuleType,
    scene: Any,
    camera: Device,
    offset: tuple[float, float] = (0.0, 0.0),
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Direct light at one ray per pixel, through image point ``(x + ox, y + oy)``: the
    rays of Mitsuba's perspective sensor, sampled at each pixel's centre as its integrators do.

    Args:
        mi: Mitsuba with a JIT variant set; scene: the loaded Mitsuba scene (one delta
            emitter); camera: the rig's camera (at the origin, no distortion).
        offset: sub-pixel offset of the rays, in pixels.
        out: optional ``H×W×9`` float32 buffer to fill (reused between passes).

    Returns:
        ``H×W×9`` float32: radiance RGB, hit point (mm), geometric normal (Mitsuba's, not
        oriented); all zero where the ray hits nothing — the layout of Mitsuba's ``aov``
        integrator with ``pos:position,nn:geo_normal`` around a depth-2 ``path``.
    """
    return interleave(direct_sample_planes(mi, scene, camera, offset)[0], out)


def interleave(planes: tuple[np.ndarray, ...], out: np.ndarray | None = None) -> np.ndarray:
    """The ``H×W`` planes of :func:`direct_sample_planes` as one ``H×W×9`` float32 image
    (into ``out`` where given)."""
    H, W = planes[0].shape
    if out is None:
        out = np.empty((H, W, len(planes)), np.float32)
    for i, plane in enumerate(planes):
        out[..., i] = plane
    return out


@dataclass(frozen=True)
class AmbientRays:
    """What :func:`direct_sample_planes` adds of the ambient light (a constant environment
    of ``radiance`` that the loaded scene does not hold, geometry only): ``rays`` BSDF-
    sampled rays from each hit, random numbers from ``seed``."""

    radiance: float
    rays: int
    seed: int


def direct_sample_planes(
    mi: ModuleType,
    scene: Any,
    camera: Device,
    offset: tuple[float, float] = (0.0, 0.0),
    ambient: AmbientRays | None = None,
) -> tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...] | None]:
    """:func:`direct_samples` as its nine channels apart: ``H×W`` float32 each, read-only
    views of Dr.Jit's buffers (no copy; interleaving them costs 25 ms at 1280×1024).

    With ``ambient``, also the ambient light reflected at each hit, summed over its rays
    (three ``H×W`` float32 planes, RGB; zero where the ray hits nothing): each ray samples
    the surface's BSDF and, where it escapes the scene, brings the BSDF weight (f·cos/pdf)
    times the environment's radiance — the estimate of Mitsuba's depth-2 ``path``
    integrator without its emitter sampling, from the camera ray already traced (the
    separate render cost 0.63 s at 4 samples per pixel, a ray here 25 ms per pass)."""
    import drjit as dr

    W, H = camera.size
    sensor = mi.load_dict(sensor_dict(mi, camera, offset))
    # Mitsuba's own camera rays, as its integrators sample them: pixel (x, y), the sample at
    # its centre (a 1-sample stratified grid), scaled to [0, 1)² film coordinates.
    index = dr.arange(mi.UInt32, W * H)
    pixel = mi.Vector2f(mi.Float(index % W), mi.Float(index // W))
    film_position = dr.fma(pixel + 0.5, mi.ScalarVector2f(1.0 / W, 1.0 / H), 0.0)
    ray, _ = sensor.sample_ray(0.0, 0.5, film_position, mi.Point2f(0.5, 0.5))
    si = scene.ray_intersect(ray, ray_flags=mi.RayFlags.All, coherent=True)
    hit = si.is_valid()
    # A delta emitter: the 2-D sample is unused, and with one emitter in the scene its
    # weight is exact (no random choice between emitters).
    ds, emitted = scene.sample_emitter_direction(si, mi.Point2f(0.5, 0.5), True, hit)
    lit = hit & (ds.pdf != 0)
    bsdf = si.bsdf(ray)
    reflected = bsdf.eval(mi.BSDFContext(), si, si.to_local(ds.d), lit)
    radiance = dr.select(lit, reflected * emitted, 0.0)
    point = dr.select(hit, si.p, 0.0)
    normal = dr.select(hit, si.n, 0.0)
    outputs = [radiance, point, normal]
    if ambient is not None:
        # The seed is opaque: a literal would compile a new kernel for every pass.
        rng = mi.PCG32(W * H, dr.opaque(mi.UInt64, ambient.seed), mi.UInt64(index))
        total = dr.zeros(mi.Color3f, W * H)
        for _ in range(ambient.rays):
            sample = mi.Point2f(rng.next_float32(), rng.next_float32())
            bs, weight = bsdf.sample(mi.BSDFContext(), si, rng.next_float32(), sample, hit)
            traced = hit & (dr.max(weight) > 0)
            escaped = traced & ~scene.ray_test(si.spawn_ray(si.to_world(bs.wo)), traced)
            total += dr.select(escaped, weight * ambient.radiance, 0.0)
        outputs.append(total)
    dr.eval(*outputs)
    planes = []
    for value in outputs:
        for c in range(3):
            plane = np.asarray(value[c]).reshape(H, W)  # keeps Dr.Jit's buffer alive
            plane.flags.writeable = False
            planes.append(plane)
    return tuple(planes[:CHANNELS]), tuple(planes[CHANNELS:]) if ambient is not None else None


def mitsuba_sensor_samples(
    render: Any, mi: ModuleType, camera: Device, offset: tuple[float, float] = (0.0, 0.0)
) -> np.ndarray:
    """:func:`direct_samples` by Mitsuba's ``aov`` integrator and film
    (``render(sensor, integrator)`` renders a pair of dictionaries): for Mitsuba's scalar
    variant, and for checking the fast path against it."""
    integrator = {
        "type": "aov",
        "aovs": "pos:position,nn:geo_normal",
        "img": {"type": "path", "max_depth": 2, "hide_emitters": True},
    }
    return render(sensor_dict(mi, camera, offset), integrator)
