"""The demo job end to end (at a reduced camera resolution)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pymeshlab
import pytest
from slscan.pipeline.cli import main


def test_single_view_demo_writes_scan_pictures_and_summary(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--single", "--out", str(out), "--camera-scale", "0.25"]) == 0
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
    # At a quarter of the resolution a camera pixel spans four projector columns, so the
    # finest stripes blur out: measured coverage 0.759, median depth error 0.260 mm, the
    # predicted σ honest (actual / predicted 1.00); margins 0.02, 10 %, ±25 %.
    assert summary["decode"]["coverage"] > 0.74
    assert summary["depth_mm"]["median_abs"] < 0.29
    assert 0.75 <= summary["uncertainty"]["actual_error_rms_over_predicted_rms"] <= 1.25
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(out / "scan_mesh.ply"))
    assert ms.current_mesh().face_number() > 10000
    # The summary tells the truth about the files it sits beside: the depth error worked out
    # here from scan.ply (read by pymeshlab), the camera matrix (read by OpenCV) and the
    # ground truth (read by NumPy), without slscan's code.
    ms.load_new_mesh(str(out / "scan.ply"))
    points = ms.current_mesh().vertex_matrix()
    rig = cv2.FileStorage(str(out / "capture" / "rig.yml"), cv2.FILE_STORAGE_READ)
    K = rig.getNode("camera_matrix").mat()
    truth = np.load(out / "capture" / "ground_truth.npz")
    x = np.rint(K[0, 0] * points[:, 0] / points[:, 2] + K[0, 2]).astype(int)
    y = np.rint(K[1, 1] * points[:, 1] / points[:, 2] + K[1, 2]).astype(int)
    error = points[:, 2] - truth["depth"][y, x]
    error = error[np.isfinite(error)]
    assert len(points) == summary["points"]
    assert np.median(np.abs(error)) == pytest.approx(summary["depth_mm"]["median_abs"], rel=0.01)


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


def test_demo_scans_a_turntable_into_one_model(tmp_path, capsys):
    """`slscan demo` (8 turntable views, camera at a quarter resolution): a model that meets
    the accuracy targets against the true mesh, the aligned scans as a MeshLab project, the
    pictures, and a report that states its own numbers."""
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--camera-scale", "0.25"]) == 0
    text = capsys.readouterr().out
    assert "meets the targets" in text
    summary = json.loads((out / "summary.json").read_text())
    a = summary["accuracy_mm"]
    assert a["mean"] <= 0.05 and a["p95"] <= 0.15 and a["coverage"] >= 0.95
    assert summary["registration"]["started_from"] == "turntable angles in the manifests"
    assert summary["registration"]["max_rotation_error_deg"] < 0.05
    for rel in summary["pictures"].values():
        assert (out / rel).is_file(), rel
    assert (out / "scans" / "scans.mlp").is_file() and (out / "model.ply").is_file()
    report = (out / "report.html").read_text()
    assert f"{a['mean']:.4f} mm" in report and "pictures/model_error.png" in report
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(out / "model.ply"))
    assert ms.current_mesh().face_number() > 10000


def test_demo_checks_its_options_before_rendering(tmp_path, capsys):
    for args in (["--views", "1"], ["--camera-scale", "0"]):
        assert main(["demo", "--out", str(tmp_path / "d"), *args]) == 2
        assert "slscan: error: --" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()
