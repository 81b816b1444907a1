"""Triangular-pattern phase shifting (intensity ratio) against ground truth."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import roi_rig
from slscan.decode import Triangular
from slscan.decode.triangular import region_models, triangle
from slscan.pipeline.cli import main
from slscan.pipeline.evaluation import fit_sphere, score_correspondence
from slscan.simulate import RenderSettings, VirtualRig, sphere_scene
from slscan.triangulate import RangeMap


@pytest.mark.parametrize("steps", [2, 3, 4, 6])
def test_region_models_reproduce_the_triangles(steps):
    a, b = region_models(steps)
    n_reg = 2 * steps
    for rho in range(n_reg):
        s = np.linspace(rho / n_reg, (rho + 1) / n_reg, 7)[1:-1]
        for i in range(steps):
            np.testing.assert_allclose(
                a[rho, i] + b[rho, i] * s, triangle(s - i / steps), atol=1e-12
            )


@pytest.mark.parametrize("steps", [2, 3, 4, 6])
def test_ideal_frames_decode_to_the_projector_pixel(steps):
    codec = Triangular(320, 200, steps=steps)
    frames = [p.astype(np.float32) / 255 * 0.8 + 0.1 for p in codec.patterns()]
    corr = codec.decode(frames)
    cols, rows = np.meshgrid(np.arange(320), np.arange(200))
    assert corr.mask.all()
    # 8-bit patterns: the triangle's levels are quantised to 1/255 of the pitch / 2.
    assert np.abs(corr.u - cols).max() < 0.04 and np.abs(corr.v - rows).max() < 0.04


@pytest.fixture(scope="module")
def sphere():
    rig = roi_rig(300, 300)
    return rig, VirtualRig(sphere_scene(), rig, RenderSettings(projector_filter="bilinear"))


def test_six_step_sphere_probing(sphere):
    """6-step triangles, pitch 16 px, pre-compensated for the projector's gamma 2.2."""
    rig, vr = sphere
    codec = Triangular(*rig.projector.size, steps=6, pitch=16, gamma=2.2)
    corr = codec.decode(vr.capture(codec.patterns()))
    score = score_correspondence(corr, vr.ground_truth())
    assert score.gross <= 0.0005 and score.coverage > 0.98
    rm = RangeMap.from_correspondence(rig, corr)
    sel = rm.mask & (np.linalg.norm(rm.points - [0, 0, 500], axis=-1) < 30)
    _, radius, res = fit_sphere(rm.points[sel])
    assert abs(radius - 25) <= 0.02
    assert np.sqrt(np.mean(res**2)) <= 0.05
    predicted = np.sqrt(np.nanmean(corr.sigma_u[corr.mask] ** 2))
    assert predicted == pytest.approx(score.rms_u, rel=0.3)


@pytest.mark.parametrize("steps", [2, 3, 4])
def test_fewer_steps_work_with_more_noise(sphere, steps):
    rig, vr = sphere
    codec = Triangular(*rig.projector.size, steps=steps, gamma=2.2)
    score = score_correspondence(codec.decode(vr.capture(codec.patterns())), vr.ground_truth())
    assert score.coverage > 0.95 and score.gross <= 0.0005 and score.rms_u < 0.2


def test_cli_simulate_and_reconstruct_triangular(tmp_path, capsys):
    rig_path = tmp_path / "rig.yml"
    roi_rig(96, 80).save(rig_path)
    scene = tmp_path / "scene.json"
    scene.write_text(
        '{"objects": [{"shape": "plane", "point": [0, 0, 500], '
        '"normal": [0, 0, -1], "size": [900, 900]}]}'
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
                "triangular",
                "--steps",
                "4",
                "--precompensate-gamma",
                "2.2",
                "--projector-filter",
                "bilinear",
                "--out",
                str(cap),
            ]
        )
        == 0
    )
    assert main(["reconstruct", str(cap), "--out", str(tmp_path / "s.ply")]) == 0
    assert "wrote point cloud" in capsys.readouterr().out
