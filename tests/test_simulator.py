"""The virtual rig against exact ground truth: projector and camera models, the light-transport
renderer against full Mitsuba renders, global illumination, and the sensor model."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import roi_rig, small_rig
from slscan.decode.frames import frame_stack
from slscan.errors import SlscanError
from slscan.simulate import (
    ProjectorResponse,
    RenderSettings,
    Scene,
    SceneError,
    SensorModel,
    VirtualRig,
    plane_scene,
)
from slscan.simulate.direct_samples import direct_samples, mitsuba_sensor_samples
from slscan.simulate.mitsuba_scene import sensor_dict
from slscan.simulate.renderer import FRAMES_IN_FLIGHT
from slscan.simulate.scene import v_groove_scene
from slscan.simulate.variant import is_jit
from slscan.triangulate.lens import pixel_grid, project

NO_RESPONSE = ProjectorResponse(gamma=1.0, black_level=0.0)

BUNNY_GREY = Scene.from_dict(
    {
        "ambient": 0.0,
        "objects": [
            {
                "shape": "plane",
                "point": [0, 0, 580],
                "normal": [0, 0, -1],
                "size": [600, 500],
                "albedo": 0.6,
            },
            {
                "shape": "bunny",
                "height": 150,
                "albedo": 0.8,
                "pose": [[1, 0, 0, 10], [0, 1, 0, 75], [0, 0, 1, 500], [0, 0, 0, 1]],
            },
        ],
    }
)


def _coordinate_pattern(width: int, height: int) -> np.ndarray:
    """RGB pattern whose red/blue and green/blue ratios encode each texel's column and row."""
    cols, rows = np.meshgrid(np.arange(width), np.arange(height))
    return np.stack(
        [(cols + 1) / 2048, (rows + 1) / 2048, np.ones_like(cols, float)], axis=-1
    ).astype(np.float32)


@pytest.mark.parametrize("scene", [plane_scene(ambient=0.0), BUNNY_GREY], ids=["plane", "bunny"])
def test_projector_model_reads_back_ground_truth_texel(scene):
    """A full Mitsuba render, one sample at each pixel centre, of a pattern that encodes every
    projector pixel's own column and row reads back floor(u+0.5), floor(v+0.5) of the ground
    truth, through the default off-axis projector (cy = 795 of 800 rows)."""
    rig = small_rig(0.25)
    vr = VirtualRig(scene, rig, RenderSettings(samples_per_axis=1, projector=NO_RESPONSE))
    gt = vr.ground_truth()
    vr._set_emitted(_coordinate_pattern(*rig.projector.size))
    img = vr._render(sensor_dict(vr.mi, rig.camera), {"type": "path", "max_depth": 2})
    lit = gt.lit_mask
    assert lit.sum() > 0.5 * lit.size
    # The render is lit exactly where the ground truth says so.
    assert np.array_equal(img[..., 2] > 0, lit)
    with np.errstate(invalid="ignore", divide="ignore"):
        col = np.rint(img[..., 0] / img[..., 2] * 2048 - 1)
        row = np.rint(img[..., 1] / img[..., 2] * 2048 - 1)
    match = (col == np.floor(gt.u + 0.5)) & (row == np.floor(gt.v + 0.5))
    assert match[lit].mean() >= 0.999


def test_camera_model_reprojects_to_pixel_centres():
    """Mitsuba's own hit points project through the rig's K to their pixel centres."""
    rig = small_rig(0.25)
    vr = VirtualRig(BUNNY_GREY, rig, RenderSettings(samples_per_axis=1))
    raw = vr.mitsuba_hit_points().astype(np.float64)
    hit = vr.ground_truth().hit_mask
    err = np.linalg.norm(project(raw, rig.camera) - pixel_grid(*rig.camera.size), axis=-1)
    assert err[hit].max() <= 1e-3
    # The ground truth itself lies on the exact pixel rays.
    gt_err = project(vr.ground_truth().points, rig.camera) - pixel_grid(*rig.camera.size)
    assert np.abs(gt_err[hit]).max() < 1e-9


def test_a_plane_seen_by_hand():
    """An independent yardstick for the renderer and its ground truth: a fronto-parallel
    plane at 500 mm, every pixel's point, depth and projector coordinates worked out here
    from the rig's numbers (pinhole: pixel centres at integers, X_proj = R X_cam + t), not
    with slscan's projection code. Mitsuba's own hit points and the ground truth agree with it."""
    rig = small_rig(0.25)
    cam, proj = rig.camera, rig.projector
    assert not np.any(cam.dist) and not np.any(proj.dist)
    vr = VirtualRig(plane_scene(500.0), rig, RenderSettings(samples_per_axis=1))
    gt = vr.ground_truth()
    y, x = np.mgrid[0 : cam.height, 0 : cam.width].astype(np.float64)
    K = cam.K
    X = np.stack([(x - K[0, 2]) / K[0, 0] * 500.0, (y - K[1, 2]) / K[1, 1] * 500.0], axis=-1)
    X = np.concatenate([X, np.full((*x.shape, 1), 500.0)], axis=-1)
    assert gt.hit_mask.all()
    # The truth's depth comes from Mitsuba's float32 hit distance: 1.2e-4 mm at most.
    np.testing.assert_allclose(gt.points, X, atol=2e-4)
    np.testing.assert_allclose(gt.depth, 500.0, atol=2e-4)
    raw = vr.mitsuba_hit_points().astype(np.float64)
    assert np.abs(raw - X).max() < 2e-3  # float32 ray tracing at 500 mm
    P = X @ rig.R.T + rig.t.reshape(1, 1, 3)
    Kp = proj.K
    u = Kp[0, 0] * P[..., 0] / P[..., 2] + Kp[0, 2]
    v = Kp[1, 1] * P[..., 1] / P[..., 2] + Kp[1, 2]
    lit = gt.lit_mask
    inside = (u > -0.5) & (u < proj.width - 0.5) & (v > -0.5) & (v < proj.height - 0.5)
    # Lit = inside the projector's image (out to its pixels' outer edges). Measured: 15 of the
    # 81 920 pixels differ, all lit although up to 0.43 px beyond the image's top edge (Mitsuba's
    # projector frustum, float32): every difference must lie within half a pixel of an edge.
    beyond = np.maximum.reduce(
        [-0.5 - u, u - (proj.width - 0.5), -0.5 - v, v - (proj.height - 0.5)]
    )
    differ = lit != inside
    assert differ.sum() <= 20 and np.all(beyond[differ] < 0.5)
    np.testing.assert_allclose(gt.u[lit], u[lit], atol=1e-3)
    np.testing.assert_allclose(gt.v[lit], v[lit], atol=1e-3)


GLOSSY_BOX = Scene.from_dict(
    {
        "ambient": 0.0,
        "objects": [
            {"shape": "plane", "point": [0, 0, 600], "normal": [0, 0, -1], "size": [2000, 2000]},
            {
                "shape": "box",
                "center": [0, 0, 500],
                "size": [40, 40, 40],
                "albedo": [0.7, 0.5, 0.3],
                "roughness": 0.3,
                "specular": 0.4,
            },
        ],
    }
)


@pytest.mark.parametrize("scene", [BUNNY_GREY, GLOSSY_BOX], ids=["bunny", "glossy-box"])
def test_precompute_samples_equal_mitsuba_aov_renders(scene):
    """The precompute's film-less direct-light samples (one Dr.Jit kernel of Mitsuba's
    sensor rays, intersections, emitter sampling and BSDF evaluation) are bit for bit what
    Mitsuba's aov + path integrator renders with its film, at the pixel centre and off it."""
    rig = small_rig(0.25)
    vr = VirtualRig(scene, rig)
    if not is_jit(vr.mi):
        pytest.skip("the film-less samples need a JIT variant of Mitsuba")
    vr._set_emitted(np.ones(rig.projector.size[::-1], dtype=np.float32))
    for offset in [(0.0, 0.0), (1 / 3, -1 / 3), (-1 / 3, 0.0)]:
        fast = direct_samples(vr.mi, vr._mi_scene, rig.camera, offset)
        film = mitsuba_sensor_samples(vr._render, vr.mi, rig.camera, offset)
        assert (film[..., 0] > 0).mean() > 0.5  # most pixels lit: a real comparison
        np.testing.assert_array_equal(fast, film)


def test_ground_truth_depth_normals_and_shadow():
    rig = small_rig(0.25)
    scene = Scene.from_dict(
        {
            "objects": [
                {
                    "shape": "plane",
                    "point": [0, 0, 600],
                    "normal": [0, 0, -1],
                    "size": [2000, 2000],
                },
                {"shape": "box", "center": [0, 0, 500], "size": [40, 40, 40]},
            ]
        }
    )
    gt = VirtualRig(scene, rig).ground_truth()
    assert gt.hit_mask.all()
    # Box front face at z = 480 in the centre, background plane at 600 elsewhere.
    H, W = gt.shape
    assert gt.depth[H // 2, W // 2] == pytest.approx(480.0, abs=1e-3)
    assert gt.depth[5, 5] == pytest.approx(600.0, abs=1e-3)
    np.testing.assert_allclose(gt.normals[H // 2, W // 2], [0, 0, -1], atol=1e-5)
    # The projector sits to the right: the box casts a shadow on the plane (hit, not lit).
    shadow = gt.hit_mask & ~gt.lit_mask
    assert shadow.sum() > 200
    assert np.all(np.isnan(gt.u[shadow]))


@pytest.mark.parametrize("texel_filter", ["nearest", "bilinear"])
def test_transport_renderer_matches_full_mitsuba_renders(texel_filter):
    """The light-transport renderer equals a full Mitsuba render of the same frame with the
    same pixel samples (3×3, direct light), here with a glossy coating too."""
    rig = small_rig(0.25)
    scene = Scene.from_dict(
        {
            "ambient": 0.0,
            "objects": [
                {
                    "shape": "plane",
                    "point": [0, 0, 560],
                    "normal": [0, 0, -1],
                    "size": [2000, 2000],
                    "albedo": 0.5,
                },
                {
                    "shape": "sphere",
                    "center": [0, 0, 500],
                    "radius": 30,
                    "albedo": [0.7, 0.6, 0.5],
                    "roughness": 0.2,
                    "specular": 0.5,
                },
            ],
        }
    )
    from slscan.decode import GrayCode

    patterns = GrayCode(*rig.projector.size).patterns()
    fast = VirtualRig(scene, rig, RenderSettings(method="transport", projector_filter=texel_filter))
    full = VirtualRig(scene, rig, RenderSettings(method="mitsuba", projector_filter=texel_filter))
    # Mitsuba interpolates texels at float32 positions (~1e-4 px at u ≈ 1000): allow 2e-4 of
    # the pixel's full-white radiance.
    white = fast.radiance(patterns[0])
    for k in (0, 6, 21, 40):
        a = fast.radiance(patterns[k], k)
        b = full.radiance(patterns[k], k)
        close = np.abs(a - b) <= 2e-4 * white + 1e-7
        assert close.mean() >= 0.999, f"frame {k}: {close.mean():.5f} of pixels agree"
        # Where they differ, at most one of the 9 sub-samples saw the neighbouring texel
        # (two with scalar_rgb, whose ray arithmetic differs from the JIT variant's).
        flips = 1 if fast.mi.variant().startswith("llvm") else 2
        assert np.all(np.abs(a - b) <= flips * white / 9 + 1e-5)


@pytest.mark.parametrize("scene", ["groove", "glossy"])
def test_ambient_light_traced_in_the_passes_matches_mitsuba(scene):
    """The transport method traces the ambient light with its sample passes (BSDF-sampled
    rays from each hit); Mitsuba's own depth-2 render of it agrees: the image mean within
    0.6 % (measured 0.03–0.3 %), 16×16-pixel blocks within 2 % median and 8 % worst (noise
    at 64 and 256 rays per pixel: measured 0.9 % and 4.3 % in the groove, whose sides hide
    part of the sky, 0.1 % and 0.7 % on a glossy sphere). A Lambertian plane under an open
    sky reflects exactly albedo × ambient, with no noise at all."""
    if scene == "groove":
        scene = v_groove_scene()
    else:
        scene = Scene.from_dict(
            {
                "ambient": 0.02,
                "objects": [
                    {"shape": "plane", "point": [0, 0, 560], "normal": [0, 0, -1],
                     "size": [2000, 2000], "albedo": 0.5},
                    {"shape": "sphere", "center": [0, 0, 500], "radius": 30,
                     "albedo": [0.7, 0.6, 0.5], "roughness": 0.2, "specular": 0.5},
                ],
            }
        )  # fmt: skip
    rig = roi_rig(160, 128)
    traced = VirtualRig(scene, rig, RenderSettings(ambient_spp=64))
    if not traced._ambient_in_passes:
        pytest.skip("the ambient light is traced with the passes on a JIT variant only")
    a = traced._ambient_image().astype(np.float64)
    full = VirtualRig(scene, rig, RenderSettings(ambient_spp=256, method="mitsuba"))
    b = full._ambient_image().astype(np.float64)
    assert abs(a.mean() / b.mean() - 1) < 0.006
    blocks = [x.reshape(8, 16, 10, 16, 3).mean(axis=(1, 3)) for x in (a, b)]
    error = np.abs(blocks[0] / blocks[1] - 1)
    assert np.median(error) < 0.02 and error.max() < 0.08
    plane = VirtualRig(plane_scene(albedo=0.8, ambient=0.02), rig)._ambient_image()
    np.testing.assert_allclose(plane, 0.8 * 0.02, rtol=1e-5)


def test_global_illumination_adds_interreflections():
    """In a concave V-groove, global illumination is brighter than direct light alone."""
    rig = small_rig(0.125)
    groove = Scene.from_dict(
        {
            "objects": [
                {
                    "shape": "plane",
                    "point": [-40, 0, 520],
                    "normal": [0.7071, 0, -0.7071],
                    "size": [113, 300],
                    "albedo": 0.9,
                },
                {
                    "shape": "plane",
                    "point": [40, 0, 520],
                    "normal": [-0.7071, 0, -0.7071],
                    "size": [113, 300],
                    "albedo": 0.9,
                },
            ]
        }
    )
    white = np.full(rig.projector.size[::-1], 255, np.uint8)
    direct = VirtualRig(groove, rig, RenderSettings(light="direct"))
    gi = VirtualRig(groove, rig, RenderSettings(light="global", global_spp=32, max_depth=4))
    lit = direct.ground_truth().lit_mask
    ratio = gi.radiance(white)[lit].mean() / direct.radiance(white)[lit].mean()
    assert 1.05 < ratio < 2.0


def test_sensor_photon_transfer():
    """Flat-field mean and variance follow the EMVA model within 2 %."""
    sensor = SensorModel(exposure=0.5, full_well=10000, read_noise=5.0, bits=12)
    radiance = np.full((200, 200), 0.6, np.float32)
    img = sensor.capture(radiance, np.random.default_rng(1))
    assert img.dtype == np.uint16
    gain = sensor.max_dn / sensor.full_well
    mean_e = 0.6 * 0.5 * 10000
    assert img.mean() == pytest.approx(mean_e * gain, rel=0.005)
    assert img.std() == pytest.approx(sensor.noise_dn(0.6), rel=0.02)
    assert img.std() == pytest.approx(np.sqrt(mean_e + 25) * gain, rel=0.02)
    # Saturation: past the full well every pixel reads the ADC maximum.
    assert np.all(sensor.capture(radiance * 10, np.random.default_rng(2)) == sensor.max_dn)


def test_low_signal_uses_poisson_statistics():
    sensor = SensorModel(exposure=1.0, full_well=1000, read_noise=0.0, bits=16)
    e = 3.0
    img = sensor.capture(np.full((300, 300), e / 1000, np.float32), np.random.default_rng(3))
    electrons = img / (sensor.max_dn / sensor.full_well)
    assert electrons.min() >= 0
    assert electrons.mean() == pytest.approx(e, rel=0.02)
    assert electrons.var() == pytest.approx(e, rel=0.05)


def test_projector_response():
    response = ProjectorResponse(gamma=2.2, black_level=0.002)
    out = response.emitted(np.array([0, 128, 255], np.uint8))
    np.testing.assert_allclose(out, [0.002, 0.002 + 0.998 * (128 / 255) ** 2.2, 1.0], rtol=1e-6)


def test_capture_is_reproducible_and_noise_differs_per_frame():
    rig = small_rig(0.125)
    pat = [np.full(rig.projector.size[::-1], 200, np.uint8)] * 2
    a = VirtualRig(plane_scene(), rig, RenderSettings(seed=5)).capture(pat)
    b = VirtualRig(plane_scene(), rig, RenderSettings(seed=5)).capture(pat)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert not np.array_equal(a[0], a[1])


def test_frames_rendered_at_once_are_the_frames_rendered_one_by_one():
    """capture() renders several frames on worker threads at once: the same frames, in
    order, with progress reported once per frame."""
    rig = small_rig(0.125)
    vr = VirtualRig(BUNNY_GREY, rig, RenderSettings(seed=3))
    W, H = rig.projector.size
    patterns = [np.full((H, W), level, np.uint8) for level in range(0, 256, 23)]
    steps: list[tuple[int, int]] = []
    frames = vr.capture(patterns, progress=lambda i, n: steps.append((i, n)))
    one_by_one = [vr.frame(p, i) for i, p in enumerate(patterns)]
    assert len(frames) == len(patterns) > FRAMES_IN_FLIGHT
    assert all(np.array_equal(a, b) for a, b in zip(frames, one_by_one, strict=True))
    assert steps == [(i + 1, len(patterns)) for i in range(len(patterns))]
    with pytest.raises(SlscanError, match="pattern is"):  # a wrong pattern fails at once
        vr.frame_async(np.zeros((H + 1, W), np.uint8), 0)
    # The frames are the rows of one array, which a decoder takes as its stack uncopied;
    # frames reordered or replaced are copied into a stack of their own.
    stack, _ = frame_stack(frames, len(frames))
    assert np.shares_memory(stack, frames[0]) and np.array_equal(stack, np.stack(one_by_one))
    assert np.shares_memory(frame_stack(frames[2:6], 4)[0], frames[2])
    swapped = [frames[1], frames[0], *frames[2:]]
    assert not np.shares_memory(frame_stack(swapped, len(frames))[0], frames[0])
    replaced = [*frames[:-1], frames[-1].copy()]
    assert np.array_equal(frame_stack(replaced, len(frames))[0], stack)
    assert not np.shares_memory(frame_stack(replaced, len(frames))[0], frames[0])
    assert not np.shares_memory(frame_stack([f[:, :-1] for f in frames], len(frames))[0], stack)
    read_only = np.stack(frames)
    read_only.flags.writeable = False  # copied: the compiled kernels take writeable arrays
    assert frame_stack(list(read_only), len(frames))[0].flags.writeable


def test_renderer_rejects_distortion_and_wrong_pattern_size():
    rig = small_rig(0.125)
    from dataclasses import replace

    from slscan.triangulate import Device

    distorted = replace(rig, camera=Device(rig.camera.K, [0.1, 0, 0, 0, 0], rig.camera.size))
    with pytest.raises(SceneError, match="distortion"):
        VirtualRig(plane_scene(), distorted)
    vr = VirtualRig(plane_scene(), rig)
    with pytest.raises(ValueError, match="projector is 1280x800"):
        vr.radiance(np.zeros((10, 10), np.uint8))


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"objects": []}, "non-empty"),
        ({"objects": [{"shape": "cone"}]}, "shape must be one of"),
        ({"objects": [{"shape": "sphere", "center": [0, 0], "radius": 1}]}, "center"),
        ({"objects": [{"shape": "sphere", "center": [0, 0, 1], "radius": -1}]}, "radius"),
        ({"objects": [{"shape": "mesh", "path": "missing.ply"}]}, "not found"),
        ({"objects": [{"shape": "bunny", "albedo": 2}]}, "albedo"),
        ({"ambient": "bright", "objects": [{"shape": "bunny"}]}, "ambient"),
    ],
)
def test_scene_errors_name_the_field(data, message):
    with pytest.raises(SceneError, match=message):
        Scene.from_dict(data)


def test_mesh_shape_from_file(tmp_path):
    """A mesh given by path renders where its geometry says (a PLY quad at 450 mm)."""
    from slscan.triangulate import write_ply

    quad = np.array([[-100, -100, 450], [100, -100, 450], [100, 100, 450], [-100, 100, 450]])
    write_ply(tmp_path / "quad.ply", quad, faces=np.array([[0, 1, 2], [0, 2, 3]]))
    scene = Scene.from_dict(
        {"objects": [{"shape": "mesh", "path": "quad.ply", "scale": 1.0}]}, base_dir=tmp_path
    )
    rig = small_rig(0.125)
    gt = VirtualRig(scene, rig).ground_truth()
    # 200 mm wide at 450 mm: 200·fx/450 of the image width; taller than the view.
    expected = 200 * rig.camera.fx / 450 / rig.camera.width
    assert gt.hit_mask.mean() == pytest.approx(expected, abs=0.01)
    assert np.nanmax(np.abs(gt.depth - 450)) < 1e-3
