"""A poor decode says its likely cause in one line (a decode that fails says it in its error),
instead of a quiet low coverage: saturation, a codec that assumes a linear projector used
without gamma compensation. Measured on a plane through a 160×128 window of the default rig."""

from __future__ import annotations

import json

import pytest
from conftest import roi_rig
from slscan.pipeline.cli import main

PLANE = {
    "ambient": 0.02,
    "objects": [
        {"shape": "plane", "point": [0, 0, 500], "normal": [0, 0, -1], "size": [2000, 2000]}
    ],
}


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("diagnosis")
    roi_rig(160, 128).save(root / "rig.yml")
    (root / "plane.json").write_text(json.dumps(PLANE))
    return root


def _simulate(root, name, *argv):
    out = root / name
    base = ["simulate", "--rig", str(root / "rig.yml"), "--scene", str(root / "plane.json")]
    assert main([*base, *argv, "--out", str(out)]) == 0
    return out


def test_a_saturated_capture_is_decoded_with_a_warning(setup, capsys):
    """Exposure 40x: the white frame saturates everywhere; 32.8 % decode (measured)."""
    out = _simulate(setup, "saturated", "--codec", "gray", "--exposure", "40")
    capsys.readouterr()
    assert main(["decode", str(out), "--out", str(setup / "s.npz")]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    warning = [line for line in lines if line.startswith("warning:")]
    assert len(warning) == 1 and "saturated" in warning[0] and "lower the exposure" in warning[0]


def test_a_good_capture_has_no_warning(setup, capsys):
    out = _simulate(setup, "good", "--codec", "gray")
    capsys.readouterr()
    assert main(["decode", str(out), "--out", str(setup / "g.npz")]) == 0
    assert "warning" not in capsys.readouterr().out


def test_triangular_without_gamma_compensation_names_the_cause(setup, capsys):
    """The virtual projector's gamma 2.2 and triangles not pre-compensated for it: nothing
    decodes (the intensity ratio assumes a linear projector), and the error says so."""
    out = _simulate(setup, "gamma", "--codec", "triangular", "--precompensate-gamma", "1")
    capsys.readouterr()
    assert main(["reconstruct", str(out), "--out", str(setup / "t.ply")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("slscan: error: ")
    assert "assumes a linear projector" in err[0] and "--precompensate-gamma" in err[0]
    assert not (setup / "t.ply").exists()


def test_a_colour_frame_with_swapped_channels_is_refused(setup, capsys):
    """A De Bruijn frame saved with red and blue swapped (an RGB array written by OpenCV as
    if BGR) decodes a few pixels, all wrong (4 % of the accuracy table's sphere view, none of
    this plane's); it is refused with the reason, and the frame as captured decodes."""
    import cv2

    out = _simulate(setup, "debruijn", "--codec", "debruijn")
    assert main(["decode", str(out), "--out", str(setup / "d.npz")]) == 0
    frame = out / "frame_000.png"
    cv2.imwrite(str(frame), cv2.imread(str(frame), cv2.IMREAD_UNCHANGED)[..., ::-1])
    capsys.readouterr()
    assert main(["decode", str(out), "--out", str(setup / "swapped.npz")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "colour channels look swapped" in err[0], err
    assert not (setup / "swapped.npz").exists()
