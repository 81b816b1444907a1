"""Radiometric calibration: the projector response fitted to a simulated grey ramp, stored
in the rig, and used to pre-compensate phase-shift patterns."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from conftest import roi_rig
from slscan.decode import PhaseShift, Triangular
from slscan.decode.frames import FrameError
from slscan.decode.response import ResponseRamp, fit_response
from slscan.pipeline.cli import main
from slscan.pipeline.evaluation import score_correspondence
from slscan.simulate import RenderSettings, VirtualRig, plane_scene
from slscan.simulate.radiometry import ProjectorResponse, SensorModel
from slscan.triangulate import Rig
from slscan.triangulate.rig import RigFileError

LENS = {"projector_filter": "bilinear"}


def _true_lut(gamma: float) -> np.ndarray:
    return (np.arange(256) / 255.0) ** gamma


@pytest.mark.parametrize("gamma, black", [(2.2, 0.002), (1.8, 0.02)])
def test_response_fit_recovers_the_projector(gamma, black):
    rig = roi_rig(200, 160)
    settings = RenderSettings(projector=ProjectorResponse(gamma, black), **LENS)
    vr = VirtualRig(plane_scene(albedo=0.7), rig, settings)
    ramp = ResponseRamp(*rig.projector.size)
    curve = fit_response(vr.capture(ramp.patterns()), ramp.level_values())
    err = np.abs(curve.lut - _true_lut(gamma)).max()
    print(f"gamma {gamma}: fitted {curve.gamma:.4f}, LUT max error {err:.4f}")
    assert abs(curve.gamma / gamma - 1) < 0.01
    assert err < 0.003
    assert curve.pixels == rig.camera.width * rig.camera.height


def test_response_precompensation_removes_the_phase_error():
    """Three-step phase shift is the most gamma-sensitive: its error from a gamma-2.2
    projector falls by over 5x with patterns pre-compensated by the measured response. The
    triangular ratio's model check rejects most gamma-bent pixels; pre-compensated, it
    decodes them all."""
    rig = roi_rig(200, 160)
    vr = VirtualRig(plane_scene(), rig, RenderSettings(**LENS))
    ramp = ResponseRamp(*rig.projector.size)
    curve = fit_response(vr.capture(ramp.patterns()), ramp.level_values())
    gt = vr.ground_truth()
    errors = {}
    for name, codec in (
        ("plain", PhaseShift(*rig.projector.size, steps=3)),
        ("measured", PhaseShift(*rig.projector.size, steps=3, response=tuple(curve.lut))),
        ("triangular plain", Triangular(*rig.projector.size, steps=3)),
        ("triangular measured", Triangular(*rig.projector.size, steps=3, response=curve.lut)),
    ):
        corr = codec.decode(vr.capture(codec.patterns()))
        score = score_correspondence(corr, gt)
        errors[name] = (score.coverage, score.rms_u)
    print({k: (round(c, 4), round(e, 4)) for k, (c, e) in errors.items()})
    assert errors["measured"][1] < errors["plain"][1] / 5
    assert errors["measured"][0] >= errors["plain"][0] >= 0.99
    assert errors["triangular measured"][0] > 0.99 > 0.5 > errors["triangular plain"][0]
    assert errors["triangular measured"][1] < 0.1


def test_calibrate_response_command_and_rig_file(tmp_path, capsys):
    rig = roi_rig(120, 100)
    rig_path = tmp_path / "rig.yml"
    rig.save(rig_path)
    scene = tmp_path / "plane.json"
    scene.write_text(
        json.dumps(
            {
                "ambient": 0.02,
                "objects": [
                    {
                        "shape": "plane",
                        "point": [0, 0, 500],
                        "normal": [0, 0, -1],
                        "size": [2000, 2000],
                        "albedo": 0.8,
                    }
                ],
            }
        )
    )
    ramp = tmp_path / "ramp"
    args = ["simulate", "--scene", str(scene), "--rig", str(rig_path), "--codec", "ramp"]
    assert main([*args, "--levels", "17", "--out", str(ramp)]) == 0
    out = tmp_path / "calibrated.yml"
    assert main(["calibrate-response", str(ramp), "--out", str(out)]) == 0
    assert "gamma 2.2" in capsys.readouterr().out
    loaded = Rig.load(out)
    assert loaded.projector_gamma == pytest.approx(2.2, rel=0.01)
    assert np.abs(loaded.projector_response - _true_lut(2.2)).max() < 0.004
    np.testing.assert_allclose(loaded.camera.K, rig.camera.K)  # the geometry kept
    fs = cv2.FileStorage(str(out), cv2.FILE_STORAGE_READ)  # plain OpenCV reads it
    assert fs.getNode("projector_response").mat().shape == (1, 256)
    fs.release()
    # Patterns pre-compensated from the rig file.
    pats = tmp_path / "pats"
    assert (
        main(["patterns", "phase", "--steps", "3", "--response-from", str(out), "--out", str(pats)])
        == 0
    )
    # A ramp is not a scan; a scan is not a ramp; a rig without response cannot compensate.
    assert main(["decode", str(ramp), "--out", str(tmp_path / "c.npz")]) == 2
    assert "calibrate-response" in capsys.readouterr().err
    assert main(["patterns", "phase", "--response-from", str(rig_path), "--out", str(pats)]) == 2
    assert "has no projector response" in capsys.readouterr().err


def test_response_bad_input(tmp_path):
    rig = roi_rig(100, 80)
    ramp = ResponseRamp(*rig.projector.size, levels=9)
    bright = RenderSettings(sensor=SensorModel(exposure=4.0))
    frames = VirtualRig(plane_scene(), rig, bright).capture(ramp.patterns())
    with pytest.raises(FrameError, match="saturated: lower the exposure"):
        fit_response(frames, ramp.level_values())
    with pytest.raises(FrameError, match=r"9 frames|expected 9|needs 9"):
        fit_response(frames[:5], ramp.level_values())
    # A malformed response field in a rig file is named.
    path = tmp_path / "rig.yml"
    rig.save(path)
    text = (
        path.read_text() + "projector_response: !!opencv-matrix\n   rows: 1\n   cols: 3\n"
        "   dt: d\n   data: [ 0., 0.5, 1. ]\n"
    )
    path.write_text(text)
    with pytest.raises(RigFileError, match="projector_response"):
        Rig.load(path)
