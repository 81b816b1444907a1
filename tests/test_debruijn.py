"""One-shot De Bruijn colour stripes decoded by multi-pass dynamic programming."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest
from conftest import roi_rig
from slscan.decode import DeBruijn
from slscan.decode.debruijn import de_bruijn
from slscan.decode.frames import FrameError
from slscan.pipeline.cli import main
from slscan.pipeline.evaluation import fit_sphere, score_correspondence
from slscan.simulate import RenderSettings, SensorModel, VirtualRig, plane_scene, sphere_scene
from slscan.triangulate import RangeMap

COLOR = RenderSettings(projector_filter="bilinear", sensor=SensorModel(color=True))


@pytest.mark.parametrize(("k", "n"), [(2, 3), (3, 2), (5, 3), (2, 8)])
def test_de_bruijn_sequence_has_every_window_once(k, n):
    seq = de_bruijn(k, n)
    assert len(seq) == k**n
    windows = {tuple((seq + seq[: n - 1])[i : i + n]) for i in range(len(seq))}
    assert len(windows) == k**n


def test_pattern_edges_are_unique_windows():
    codec = DeBruijn(1280, 800)
    edges = codec.edge_vectors()
    assert codec.stripe_width == 4 and len(edges) == 319
    assert np.all(np.abs(edges).sum(axis=1) > 0)  # every stripe boundary changes colour
    windows = {tuple(edges[i : i + 3].ravel()) for i in range(len(edges) - 2)}
    assert len(windows) == len(edges) - 2
    img = codec.patterns()[0]
    assert img.shape == (800, 1280, 3) and set(np.unique(img)) <= {0, 255}


@pytest.mark.parametrize("nir", [False, True])
def test_ideal_frame_decodes_exactly(nir):
    # Stripes of 4+ pixels: edges closer than 3 camera pixels are merged by the detector.
    codec = (
        DeBruijn(600, 80, k=2, n=8, channels=2, symbols=150, stripe=6)
        if nir
        else DeBruijn(600, 80, stripe=4)
    )
    frame = (codec.patterns()[0].astype(np.float32) * 0.7 + 20).astype(np.uint8)
    corr = codec.decode([frame])
    cols = np.broadcast_to(np.arange(600, dtype=float), (80, 600))
    assert corr.mask.mean() > 0.95
    assert np.nanmax(np.abs(corr.u - cols)[corr.mask]) < 1e-3
    assert np.all(np.isnan(corr.v))


def test_plane_and_sphere_with_a_colour_camera():
    plane_rig = roi_rig(256, 256)
    vr = VirtualRig(plane_scene(), plane_rig, COLOR)
    codec = DeBruijn(*plane_rig.projector.size)
    score = score_correspondence(codec.decode(vr.capture(codec.patterns())), vr.ground_truth())
    assert score.coverage > 0.9 and score.gross <= 0.005 and score.rms_u < 0.1
    rig = roi_rig(300, 300)
    vr = VirtualRig(sphere_scene(), rig, COLOR)
    corr = codec.decode(vr.capture(codec.patterns()))
    score = score_correspondence(corr, vr.ground_truth())
    assert score.coverage > 0.8 and score.gross <= 0.005
    rm = RangeMap.from_correspondence(rig, corr)
    sel = rm.mask & (np.linalg.norm(rm.points - [0, 0, 500], axis=-1) < 30)
    _, radius, res = fit_sphere(rm.points[sel])
    assert abs(radius - 25) <= 0.1 and np.sqrt(np.mean(res**2)) <= 0.3


@pytest.mark.parametrize("nir", [False, True])
def test_compiled_alignment_equals_the_numpy_version(nir, monkeypatch):
    """The compiled decoder (Numba DP alignment and per-row kernels) gives the NumPy
    decoder's result exactly, on a rendered sphere before a plane (both alignment passes,
    edges already taken in the second)."""
    import slscan.decode.debruijn as debruijn

    if debruijn._align_rows is None:
        pytest.skip("Numba is not installed")
    rig = roi_rig(240, 200)
    scene = sphere_scene()
    vr = VirtualRig(scene, rig, COLOR)
    codec = DeBruijn.nir(*rig.projector.size) if nir else DeBruijn(*rig.projector.size)
    frames = vr.capture(codec.patterns())
    compiled = codec.decode(frames)
    monkeypatch.setenv("SLSCAN_NO_NUMBA", "1")
    plain = codec.decode(frames)
    assert compiled.mask.sum() > 0.5 * compiled.mask.size
    assert np.array_equal(compiled.u, plain.u, equal_nan=True)
    assert np.array_equal(compiled.sigma_u, plain.sigma_u, equal_nan=True)


def test_compiled_alignment_on_ambiguous_edges():
    """The compiled alignment equals the NumPy one edge for edge where observed edges look
    like two symbols at once (the kernel merges those symbols' projected edges rather than
    scanning all of them), with rows of different lengths, edges already taken and both
    passes."""
    import slscan.decode.debruijn as debruijn

    if debruijn._align_rows is None:
        pytest.skip("Numba is not installed")
    codec = DeBruijn(640, 100)
    expected = codec.edge_vectors().astype(np.float32)
    expected /= np.linalg.norm(expected, axis=1, keepdims=True)
    rng = np.random.default_rng(3)
    R, m = 96, 60
    # Runs of the true sequence from random offsets, some edges blended with the next one.
    start = rng.integers(0, len(expected) - m, R)
    truth = start[:, None] + np.arange(m)
    blend = rng.uniform(0, 1, (R, m, 1)) < 0.3
    vecs = np.where(blend, expected[truth] + expected[truth + 1], expected[truth])
    vecs += rng.normal(0, 0.05, vecs.shape)
    vecs = (vecs / np.linalg.norm(vecs, axis=2, keepdims=True)).astype(np.float32)
    counts = rng.integers(m // 2, m + 1, R)
    distinct = np.unique(np.round(expected, 6), axis=0)
    cos = distinct @ distinct.T
    np.fill_diagonal(cos, -1.0)
    threshold = np.float32(0.5 * (1.0 + cos.max()))
    alike = ((vecs @ distinct.T.astype(np.float32)) > threshold).sum(axis=2)
    assert (alike >= 2).mean() > 0.02  # the case this test is for occurs
    taken = np.full((R, m), -1, np.int64)
    taken[::7, 5] = truth[::7, 5]  # matched before: kept, their projected edges used
    compiled = debruijn._align_rows(vecs, counts, expected, taken, threshold, np.float32(0.5), 2)
    plain = taken
    for _ in range(2):
        plain = codec._align(vecs, counts, expected, plain, threshold, np.float32(0.5))
    assert np.array_equal(compiled, plain)
    assert (compiled >= 0).sum() > 0.5 * counts.sum()


def test_nir_parameter_set_on_a_plane():
    rig = roi_rig(320, 200)
    vr = VirtualRig(plane_scene(), rig, COLOR)
    codec = DeBruijn.nir(*rig.projector.size)
    assert (codec.k, codec.n, codec.channels, codec.symbols) == (2, 8, 2, 150)
    score = score_correspondence(codec.decode(vr.capture(codec.patterns())), vr.ground_truth())
    assert score.coverage > 0.8 and score.gross <= 0.005


def test_bad_input():
    codec = DeBruijn(320, 100)
    with pytest.raises(FrameError, match="expected 1 frame"):
        codec.decode([np.zeros((10, 10, 3), np.uint8)] * 2)
    with pytest.raises(FrameError, match="need an RGB frame"):
        codec.decode([np.zeros((10, 10), np.uint8)])
    with pytest.raises(FrameError, match="no colour edges"):
        codec.decode([np.full((10, 40, 3), 128, np.uint8)])
    with pytest.raises(ValueError, match="cannot cover"):
        DeBruijn(1280, 800, k=2, n=3, stripe=4)


def test_cli_one_shot_capture(tmp_path, capsys):
    rig_path = tmp_path / "rig.yml"
    roi_rig(160, 120).save(rig_path)
    scene = tmp_path / "scene.json"
    scene.write_text(
        json.dumps(
            {
                "objects": [
                    {
                        "shape": "plane",
                        "point": [0, 0, 500],
                        "normal": [0, 0, -1],
                        "size": [900, 900],
                    }
                ]
            }
        )
    )
    cap = tmp_path / "cap"
    assert (
        main(
            [
                "simulate",
                "--scene",
                str(scene),
                "--rig",
                str(rig_path),
                "--codec",
                "debruijn",
                "--projector-filter",
                "bilinear",
                "--out",
                str(cap),
            ]
        )
        == 0
    )
    manifest = json.loads((cap / "capture.json").read_text())
    assert manifest["codec"]["name"] == "debruijn" and len(manifest["frames"]) == 1
    assert (
        main(["reconstruct", str(cap), "--out", str(tmp_path / "s.ply"), "--method", "ray-plane"])
        == 0
    )


def test_coloured_albedo():
    """A reddish sphere before a bluish board: each channel's edge step is scaled by the
    surface colour; the decoder normalises by each channel's local range."""
    from slscan.simulate import Scene

    scene = Scene.from_dict(
        {
            "ambient": 0.02,
            "objects": [
                {
                    "shape": "sphere",
                    "center": [0, 0, 500],
                    "radius": 25,
                    "albedo": [0.8, 0.35, 0.3],
                },
                {
                    "shape": "plane",
                    "point": [0, 0, 600],
                    "normal": [0, 0, -1],
                    "size": [2000, 2000],
                    "albedo": [0.25, 0.4, 0.75],
                },
            ],
        }
    )
    rig = roi_rig(300, 300)
    vr = VirtualRig(scene, rig, COLOR)
    codec = DeBruijn(*rig.projector.size)
    score = score_correspondence(codec.decode(vr.capture(codec.patterns())), vr.ground_truth())
    assert score.coverage > 0.7 and score.gross <= 0.005


def test_nir_sigma_is_honest_on_a_sphere():
    """The NIR preset on the accuracy table's sphere (300×300 window): RMS error over RMS
    predicted σ within ±25 % (1.86 before the curvature correction's own uncertainty entered
    σ; measured 1.01), and within 0.7–1.4 in each fifth of the pixels ranked by σ (measured
    0.94–1.10) — the σ ranks pixels, not only their average."""
    rig = roi_rig(300, 300)
    vr = VirtualRig(sphere_scene(), rig, COLOR)
    codec = DeBruijn.nir(*rig.projector.size)
    frames = vr.capture(codec.patterns())
    corr = codec.decode(frames)
    gt = vr.ground_truth()
    score = score_correspondence(corr, gt)
    assert 0.75 <= score.sigma_ratio_u <= 1.25
    err = corr.u - gt.u
    clean = corr.mask & gt.lit_mask & ~gt.mixed_mask & (np.abs(err) <= 1)
    e, s = err[clean], corr.sigma_u[clean]
    edges = np.quantile(s, np.linspace(0, 1, 6))
    ratios = []
    for lo, hi in itertools.pairwise(edges):
        part = (s >= lo) & (s <= hi)
        ratios.append(np.sqrt(np.mean(e[part] ** 2) / np.mean(s[part] ** 2)))
    print("actual/predicted σ by fifth of σ:", np.round(ratios, 2))
    assert 0.7 <= min(ratios) and max(ratios) <= 1.4
    # Runs matched 10 stripes off at the limb show in their σ: max_sigma (0.5 px) drops most
    # (gross 0.84 % → 0.35 % of the clean decoded pixels; coverage 71.1 → 70.7 %).
    loose = score_correspondence(
        DeBruijn.nir(*rig.projector.size, max_sigma=100.0).decode(frames), gt
    )
    assert score.gross <= 0.005 < loose.gross
    assert score.coverage >= loose.coverage - 0.006


@pytest.mark.parametrize("sigma", [0.3, 0.5, 0.7, 1.0, 1.5, 3.0])
def test_noise_of_quantised_frames(sigma):
    """The edge noise comes from neighbour differences of 8-bit frames, whole levels: their
    median is interpolated within its level, so a noise of 0.3–3 levels is read within 15 %
    of the RMS of the differences / √2 (the plain median reads 0.5 levels as 0 and 1.5 as
    1.05)."""
    from slscan.decode.debruijn import pixel_noise

    rng = np.random.default_rng(0)
    img = np.clip(np.rint(100 + rng.normal(0, sigma, (200, 300, 3))), 0, 255).astype(np.uint8)
    rgb = img.astype(np.float32) / 255
    lit = np.full_like(rgb, 0.5)
    truth = np.std(np.diff(rgb, axis=1)) / np.sqrt(2)
    assert pixel_noise(rgb, lit, 1 / 255) == pytest.approx(truth, rel=0.15)
    if sigma in (0.5, 1.5):
        assert abs(pixel_noise(rgb, lit, 0.0) / truth - 1) > 0.3  # the plain median


def test_dark_surface_sigma_is_honest(monkeypatch):
    """A dark surface (albedo 0.05, the accuracy table's row): no pixel's local range reaches
    the 10 % of full scale the noise samples need, so they follow the capture's own range;
    RGB preset within ±25 % (2.09 when the noise read 0; measured 0.98), NIR ≤ 1.4 (2.24;
    measured 1.32)."""
    rig = roi_rig(200, 200)
    vr = VirtualRig(plane_scene(albedo=0.05), rig, COLOR)
    gt = vr.ground_truth()
    for codec, top in (
        (DeBruijn(*rig.projector.size), 1.25),
        (DeBruijn.nir(*rig.projector.size), 1.4),
    ):
        score = score_correspondence(codec.decode(vr.capture(codec.patterns())), gt)
        assert score.coverage > 0.9
        assert 0.75 <= score.sigma_ratio_u <= top, (codec.k, score.sigma_ratio_u)
