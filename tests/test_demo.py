"""The demo job end to end (at a reduced camera resolution)."""

from __future__ import annotations

import json

import pymeshlab
from slscan.pipeline.cli import main


def test_demo_writes_scan_pictures_and_summary(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--camera-scale", "0.25"]) == 0
    text = capsys.readouterr().out
    assert "decoded" in text and "depth error" in text
    for name in (
        "scan.ply",
        "scan_mesh.ply",
        "captures.png",
        "decoded_u.png",
        "decoded_v.png",
        "depth.png",
        "depth_error.png",
        "summary.json",
    ):
        assert (out / name).is_file(), name
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 44
    assert summary["decode"]["coverage"] > 0.8
    assert summary["depth_mm"]["median_abs"] < 1.0
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(out / "scan_mesh.ply"))
    assert ms.current_mesh().face_number() > 10000


def test_demo_with_calibration(tmp_path, capsys):
    """`slscan demo --calibrate`: the rig calibrated from rendered chessboard views first, the
    scan triangulated through it (camera at half resolution to keep the test short)."""
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--camera-scale", "0.5", "--calibrate"]) == 0
    assert "calibrated from 8 chess:9x7:12 views" in capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    cal = summary["calibration"]
    assert cal["stereo_rms_px"] < 0.2 and max(map(abs, cal["camera_c_error_px"])) < 1.0
    assert abs(cal["camera_f_error_pct"]) < 0.2 and cal["translation_error_mm"] < 0.3
    assert (out / "calibration" / "rig.yml").is_file()
    assert (out / "calibration" / "pictures" / "coverage_projector.png").is_file()
    assert summary["depth_mm"]["median_abs"] < 0.5
