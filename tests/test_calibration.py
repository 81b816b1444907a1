"""Projector-camera calibration against the virtual rig's exact parameters: eight views of a
chessboard under Gray code, the default rig and default noise (issue 4's numbers), then a
phase-shift scan of the 25 mm sphere through the calibrated rig."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace

import cv2
import numpy as np
import pytest
from conftest import roi_rig
from slscan.decode import PhaseShift
from slscan.pipeline.calibrate import (
    BOARD_POSE_FILE,
    calibrate_folders,
    evaluate_folders,
    observe_folders,
    simulate_board_views,
)
from slscan.pipeline.cli import main
from slscan.pipeline.evaluation import fit_sphere
from slscan.simulate import RenderSettings, VirtualRig, sphere_scene
from slscan.triangulate import RangeMap, default_rig
from slscan.triangulate.board import Board, BoardError
from slscan.triangulate.calibration import CalibrationError, calibrate, evaluate
from slscan.triangulate.lens import project

BOARD = Board.parse("chess:9x7:12")


@pytest.fixture(scope="module")
def board_views(tmp_path_factory):
    """Eight chessboard views through the default rig (about 45 s to render)."""
    out = tmp_path_factory.mktemp("board_views")
    folders = simulate_board_views(BOARD, default_rig(), 8, out, seed=3)
    return out, folders


@pytest.fixture(scope="module")
def calibrated(board_views, tmp_path_factory):
    out, _ = board_views
    rig_path = tmp_path_factory.mktemp("calibrated") / "rig.yml"
    pictures = rig_path.parent / "pictures"
    result = calibrate_folders([out], BOARD, rig_path, pictures=pictures)
    return result, rig_path, pictures


def _rotation_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(cv2.Rodrigues(R)[0])))


def test_board_corners_match_the_rendered_pose(board_views):
    """The renderer puts the printed board where its pose says: detected corners lie within
    0.1 px RMS of the true corners' projections."""
    _, folders = board_views
    observations, skipped, _, _ = observe_folders(folders[:2], BOARD)
    assert not skipped
    rig = default_rig()
    for obs, folder in zip(observations, folders[:2], strict=True):
        pose = np.array(json.loads((folder / BOARD_POSE_FILE).read_text())["pose"])
        board_points = obs.object_points
        truth = project(board_points @ pose[:3, :3].T + pose[:3, 3], rig.camera)
        if np.linalg.norm(obs.camera_points[0] - truth[0]) > 5:
            # A chessboard's corner order is defined up to a half turn: match it.
            board_points = board_points[::-1]
            truth = truth[::-1]
        rms = np.sqrt(np.mean(np.sum((obs.camera_points - truth) ** 2, axis=1)))
        assert rms < 0.1
        # The projector corners: within 0.1 px of the true corners seen by the projector.
        proj_truth = project(
            (board_points @ pose[:3, :3].T + pose[:3, 3]) @ rig.R.T + rig.t, rig.projector
        )
        ok = obs.projector_valid
        assert ok.mean() > 0.9
        err = obs.projector_points[ok] - proj_truth[ok]
        assert np.sqrt(np.mean(np.sum(err**2, axis=1))) < 0.1


def test_calibration_recovers_the_virtual_rig(calibrated):
    result, rig_path, _ = calibrated
    truth = default_rig()
    rig = result.rig
    print(
        f"camera fx {rig.camera.fx:.3f} fy {rig.camera.fy:.3f} cx {rig.camera.cx:.3f} "
        f"cy {rig.camera.cy:.3f}; projector fx {rig.projector.fx:.3f} fy {rig.projector.fy:.3f} "
        f"cx {rig.projector.cx:.3f} cy {rig.projector.cy:.3f}; stereo RMS {result.stereo_rms:.4f}"
    )
    for dev, true, f_tol, c_tol in (
        (rig.camera, truth.camera, 0.002, 1.0),
        (rig.projector, truth.projector, 0.003, 2.0),
    ):
        assert abs(dev.fx / true.fx - 1) <= f_tol
        assert abs(dev.fy / true.fy - 1) <= f_tol
        assert abs(dev.cx - true.cx) <= c_tol
        assert abs(dev.cy - true.cy) <= c_tol
    assert _rotation_deg(rig.R @ truth.R.T) <= 0.05
    assert np.linalg.norm(rig.t - truth.t) <= 0.3
    assert result.stereo_rms <= 0.2
    assert len(result.views) == 8 and not result.dropped
    # The reported uncertainties are honest: each principal-point error within 3 sigma, and
    # sigma itself under the tolerance (the views pin the parameters down).
    names = list(result.std["names"])
    for dev, true, key, limit in (
        (rig.camera, truth.camera, "camera", 1.0),
        (rig.projector, truth.projector, "projector", 2.0),
    ):
        sd = dict(zip(names, result.std[key], strict=True))
        print(key, {n: round(float(v), 3) for n, v in sd.items()})
        assert abs(dev.cx - true.cx) <= 3 * sd["cx"] and abs(dev.cy - true.cy) <= 3 * sd["cy"]
        assert max(sd["cx"], sd["cy"]) < limit
    assert all(e.stereo_rms < 0.2 and not e.flag for e in result.views)
    # The rig file and its summary are written and read back.
    loaded = type(rig).load(rig_path)
    np.testing.assert_allclose(loaded.projector.K, rig.projector.K)
    summary = json.loads(rig_path.with_suffix(".json").read_text())
    assert len(summary["views"]) == 8 and summary["stereo_rms_px"] == pytest.approx(
        result.stereo_rms
    )


def test_calibration_pictures(calibrated):
    _, _, pictures = calibrated
    names = sorted(p.name for p in pictures.iterdir())
    assert "coverage_camera.png" in names and "coverage_projector.png" in names
    assert "residuals.png" in names
    assert sum(n.startswith("corners_view_") for n in names) == 8
    img = cv2.imread(str(pictures / "corners_view_00.png"))
    assert img.shape == (1024, 1280, 3)


def test_sphere_through_the_calibrated_rig(calibrated):
    """Phase shift on the 25 mm sphere, rendered through the true rig, triangulated with the
    calibrated one (its estimated distortion included): measured radius +0.0001 mm (+0.0009
    with the board poses of an earlier placement), form RMS 0.0166 mm; asserted within
    0.005 and 0.02 mm."""
    result, _, _ = calibrated
    true_rig = roi_rig(300, 300)
    cam = result.rig.camera
    crop = (cam.width - 300) // 2, (cam.height - 300) // 2
    calibrated_rig = result.rig.with_camera(cam.cropped(*crop, 300, 300))
    vr = VirtualRig(sphere_scene(), true_rig, RenderSettings(projector_filter="bilinear"))
    codec = PhaseShift(*true_rig.projector.size, steps=8)
    corr = codec.decode(vr.capture(codec.patterns()))
    rm = RangeMap.from_correspondence(calibrated_rig, corr)
    sel = rm.mask & (np.linalg.norm(rm.points - [0, 0, 500], axis=-1) < 30)
    assert sel.sum() > 40000
    _, radius, residuals = fit_sphere(rm.points[sel])
    print(f"radius error {radius - 25:+.4f} mm, RMS {np.sqrt(np.mean(residuals**2)):.4f} mm")
    assert abs(radius - 25.0) <= 0.005
    assert np.sqrt(np.mean(residuals**2)) <= 0.02


def test_boards_are_placed_where_the_frustums_overlap():
    """`simulate --board` places the board where the camera and projector images overlap
    best, not at a fixed 500 mm: a 200 mm board (7×5 inner corners of 25 mm) that no pose at
    500 mm holds in the default rig's images is placed farther out (measured: about 600 mm),
    a small board on a rig whose axes cross at 300 mm near 300 mm, and a board too large for
    any distance gets one line."""
    from slscan.errors import SlscanError
    from slscan.simulate.boards import board_poses, draw_board_poses, working_distances
    from slscan.triangulate.rig import Rig, toed_in_extrinsics

    rig = default_rig()
    assert 420 < working_distances(rig)[0] < 520  # measured 468 mm
    large = Board.parse("chess:7x5:25")
    with pytest.raises(SlscanError, match="cannot place"):
        draw_board_poses(large, rig, 8, np.random.default_rng(0), 500.0)
    poses = board_poses(large, rig, 8, seed=0, candidates=1)
    assert 550 < np.mean([p[2, 3] for p in poses]) < 700
    near = Rig(rig.camera, rig.projector, *toed_in_extrinsics(rig.projector, 150.0, 300.0))
    assert 250 < working_distances(near)[0] < 330  # measured 277 mm
    poses = board_poses(Board.parse("chess:9x7:10"), near, 8, seed=0, candidates=1)
    assert 250 < np.mean([p[2, 3] for p in poses]) < 350
    with pytest.raises(SlscanError, match="at any distance where they overlap"):
        board_poses(Board.parse("chess:9x7:40"), near, 8, seed=0, candidates=1)


def test_evaluate_on_views_not_used(board_views, tmp_path):
    """Calibrate on six views, evaluate on the other two: their errors stay at the level of
    the calibration's own (the rig generalises), and the command line prints them."""
    _, folders = board_views
    rig_path = tmp_path / "rig6.yml"
    result = calibrate_folders(folders[:6], BOARD, rig_path)
    errors = evaluate_folders(rig_path, folders[6:], BOARD)
    assert [e.name for e in errors] == ["view_06", "view_07"]
    for e in errors:
        assert e.stereo_rms <= max(0.2, 2 * result.stereo_rms)
    # A wrong rig is caught by evaluation: 2 % off in projector focal length.
    wrong = replace(
        result.rig,
        projector=replace(result.rig.projector, K=result.rig.projector.K * [[1.02], [1.02], [1]]),
    )
    observations, *_ = observe_folders(folders[6:], BOARD)
    assert min(e.stereo_rms for e in evaluate(wrong, observations)) > 1.0


def test_bad_view_is_flagged_and_dropped(board_views):
    _, folders = board_views
    observations, *_ = observe_folders(folders[:5], BOARD)
    # A view whose projector corners are off (e.g. a board that moved during the capture).
    observations[2].projector_points += np.array([2.5, -1.5])
    rig = default_rig()
    sizes = rig.camera.size, rig.projector.size
    flagged = calibrate(observations, *sizes)
    assert "view_02" in [e.name for e in flagged.views if e.flag]
    assert max(flagged.views, key=lambda e: e.held_out_rms).name == "view_02"
    dropped = calibrate(observations, *sizes, drop_bad=True)
    assert [name for name, _ in dropped.dropped] == ["view_02"]
    assert len(dropped.views) == 4 and dropped.stereo_rms < 0.2


def test_a_view_with_swapped_frames_is_refused_and_the_rest_calibrate(
    board_views, tmp_path, capsys
):
    """The issue's case: four views, one with a pattern and its inverse swapped (it gave a
    rig with 26 px held-out error). The view is refused as out of order, named, and the rig
    comes from the other three at the error of good views."""
    _, folders = board_views
    views = []
    for f in folders[:4]:
        shutil.copytree(f, tmp_path / f.name)
        views.append(tmp_path / f.name)
    a, b = views[2] / "frame_012.png", views[2] / "frame_013.png"  # col_bit05 and its inverse
    data = a.read_bytes()
    a.write_bytes(b.read_bytes())
    b.write_bytes(data)
    out = tmp_path / "rig.yml"
    assert main(["calibrate", *map(str, views), "--board", "chess:9x7:12", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "not used: view_02" in text and "frames 12 (col_bit05) and 13" in text
    summary = json.loads(out.with_suffix(".json").read_text())
    assert summary["stereo_rms_px"] < 0.1, summary["stereo_rms_px"]


def test_a_rig_with_flagged_views_is_not_written(board_views, tmp_path, capsys, monkeypatch):
    """A view whose projector corners are off (a bump between views): the rig is not
    written, the view named; --keep-flagged writes it anyway, --drop-bad without the view."""
    import copy

    import slscan.pipeline.calibrate as calibrate_module

    observe, observed = calibrate_module.observe_folders, []

    def bumped(*args, **kwargs):  # decoded once, then the same observations for each run
        if not observed:
            observed.append(observe(*args, **kwargs))
            for obs in observed[0][0]:
                if obs.name == "view_02":
                    obs.projector_points += np.array([2.5, -1.5])
        return copy.deepcopy(observed[0])

    monkeypatch.setattr(calibrate_module, "observe_folders", bumped)
    _, folders = board_views
    out = tmp_path / "rig.yml"
    args = ["calibrate", *map(str, folders[:5]), "--board", "chess:9x7:12", "--out", str(out)]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("slscan: error: the rig was not written: view_02")
    assert not out.exists() and not out.with_suffix(".json").exists()
    assert main([*args, "--keep-flagged"]) == 0 and out.is_file()
    out.unlink()
    assert main([*args, "--drop-bad"]) == 0
    assert "not used: view_02" in capsys.readouterr().out
    assert json.loads(out.with_suffix(".json").read_text())["stereo_rms_px"] < 0.1


def test_cli_calibrate_and_evaluate(board_views, tmp_path, capsys):
    _, folders = board_views
    out = tmp_path / "rig.yml"
    assert (
        main(["calibrate", *map(str, folders[:4]), "--board", "chess:9x7:12", "--out", str(out)])
        == 0
    )
    text = capsys.readouterr().out
    assert "stereo" in text and "view_03" in text and out.is_file()
    assert "1-sigma camera: fx" in text
    assert "warning: 4 views" in text
    assert (
        main(["calibrate", str(folders[7]), "--board", "chess:9x7:12", "--evaluate", str(out)]) == 0
    )
    assert "view_07" in capsys.readouterr().out
    # A rig file with a missing field: the field is named.
    broken = tmp_path / "broken.yml"
    broken.write_text(out.read_text().replace("projector_matrix", "projector_matrx"))
    assert (
        main(["calibrate", str(folders[7]), "--board", "chess:9x7:12", "--evaluate", str(broken)])
        == 2
    )
    assert "missing field 'projector_matrix'" in capsys.readouterr().err


def test_bad_input(board_views, tmp_path, capsys):
    _, folders = board_views
    # A wrong board size: not found in any view, each view named.
    with pytest.raises(CalibrationError, match=r"no usable view.*view_00.*not found.*--board"):
        calibrate_folders(folders[:2], Board.parse("chess:8x6:12"))
    assert (
        main(
            [
                "calibrate",
                str(folders[0]),
                "--board",
                "chess:8x6:12",
                "--out",
                str(tmp_path / "r.yml"),
            ]
        )
        == 2
    )
    assert "view_00: board chess:8x6:12 not found" in capsys.readouterr().err
    # Too few views.
    with pytest.raises(CalibrationError, match="too few usable views: 2"):
        calibrate_folders(folders[:2], BOARD)
    # A view where the board is not found is skipped and said so; calibration proceeds.
    blank = tmp_path / "blank_view"
    shutil.copytree(folders[3], blank)
    white = cv2.imread(str(blank / "frame_000.png"), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(blank / "frame_000.png"), np.full_like(white, 200))  # board hidden
    messages: list[str] = []
    result = calibrate_folders([*folders[:3], blank], BOARD, log=messages.append)
    assert [n for n, _ in result.dropped] == ["blank_view"]
    assert any("blank_view" in m and "not found" in m for m in messages)
    # A view from another camera (half the size), listed first: the camera is the one most
    # views were taken with, and the odd view is skipped.
    small = tmp_path / "a_small_view"
    shutil.copytree(folders[0], small)
    for png in small.glob("frame_*.png"):
        img = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(png), img[::2, ::2])
    result = calibrate_folders([small, *folders[:3]], BOARD, log=messages.append)
    assert [n for n, _ in result.dropped] == ["a_small_view"]
    assert "640x512 but most views are 1280x1024" in result.dropped[0][1]
    # A capture without Gray-code frames.
    phase = tmp_path / "phase_view"
    shutil.copytree(folders[0], phase)
    manifest = json.loads((phase / "capture.json").read_text())
    manifest["codec"] = {"name": "phase", "params": {"width": 1280, "height": 800}}
    (phase / "capture.json").write_text(json.dumps(manifest))
    with pytest.raises(CalibrationError, match=r"phase_view.*needs Gray-code frames"):
        calibrate_folders([phase], BOARD)
    # Malformed board descriptions.
    for text, message in (
        ("chess:9x7", "malformed board"),
        ("chess:9by7:12", "malformed board size"),
        ("chess:7x7:12", "different corner counts"),
        ("dots:9x7:12", "unknown board type"),
        ("charuco:8x6:12:14", "marker must be smaller"),
    ):
        with pytest.raises(BoardError, match=message):
            Board.parse(text)


def test_charuco_partial_views(tmp_path):
    """ChArUco corners are identified, so views that show part of the board count: a
    board cut by the camera image still gives its visible corners with their ids."""
    board = Board.parse("charuco:10x8:12:9")
    img, _ = board.image(60)
    det = board.detect(cv2.GaussianBlur(img, (3, 3), 0))
    assert det is not None and det.count == board.corner_count
    cut = np.ascontiguousarray(cv2.GaussianBlur(img, (3, 3), 0)[:, : img.shape[1] // 2])
    part = board.detect(cut)
    assert part is not None and 10 <= part.count < board.corner_count
    # Each detected id sits where the board says (60 px per 12 mm square, 60 px margin).
    expected = board.object_points()[part.ids, :2] / 12 * 60 + 60 + 60 - 0.5
    np.testing.assert_allclose(part.pixels, expected, atol=0.5)


def test_charuco_partial_views_calibrate_from_the_command_line(tmp_path, capsys):
    """`slscan simulate --board charuco:... --partial` then `slscan calibrate`: every other
    view shows only part of the board, and the rig (camera at half resolution, to keep the
    test short) is still recovered within the issue's tolerances, in that camera's pixels."""
    truth = default_rig()
    rig = truth.with_camera(truth.camera.scaled(0.5))
    rig_path = tmp_path / "true.yml"
    rig.save(rig_path)
    views = tmp_path / "views"
    spec = "charuco:10x8:12:9"
    args = ["simulate", "--board", spec, "--poses", "8", "--partial", "--rig", str(rig_path)]
    assert main([*args, "--seed", "2", "--out", str(views)]) == 0
    out = tmp_path / "rig.yml"
    pictures = tmp_path / "pictures"
    assert (
        main(
            [
                "calibrate",
                str(views),
                "--board",
                spec,
                "--out",
                str(out),
                "--pictures",
                str(pictures),
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    print(text)
    summary = json.loads(out.with_suffix(".json").read_text())
    corners = [v["corners"] for v in summary["views"]]
    assert len(corners) == 8 and sum(c < 0.9 * Board.parse(spec).corner_count for c in corners) >= 3
    got = type(rig).load(out)
    for dev, true, f_tol, c_tol in (
        (got.camera, rig.camera, 0.002, 1.0),
        (got.projector, rig.projector, 0.003, 2.0),
    ):
        assert abs(dev.fx / true.fx - 1) <= f_tol and abs(dev.fy / true.fy - 1) <= f_tol
        assert abs(dev.cx - true.cx) <= c_tol and abs(dev.cy - true.cy) <= c_tol
    assert _rotation_deg(got.R @ rig.R.T) <= 0.05
    assert np.linalg.norm(got.t - rig.t) <= 0.3
    assert summary["stereo_rms_px"] <= 0.2
    assert (pictures / "coverage_camera.png").is_file()


def test_calibration_recovers_lens_distortion():
    """The renderer has distortion-free lenses, so distortion is checked on synthetic views:
    the board corners of ten poses projected through a rig with k1, k2 on both devices, with
    0.05 px noise on eight of them. Calibrated from those eight (k1k2 model), the rig
    reprojects the two noise-free held-out views within 0.1 px, and k1 is recovered."""
    from slscan.simulate.boards import board_poses
    from slscan.triangulate.calibration import ViewObservation
    from slscan.triangulate.rig import Device

    base = default_rig()
    rig = type(base)(
        Device(base.camera.K, [-0.15, 0.12, 0, 0, 0], base.camera.size),
        Device(base.projector.K, [0.06, -0.05, 0, 0, 0], base.projector.size),
        base.R,
        base.t,
    )
    rng = np.random.default_rng(11)
    observations = []
    for i, pose in enumerate(board_poses(BOARD, base, 10, seed=4)):
        obj = BOARD.object_points()
        X = obj @ pose[:3, :3].T + pose[:3, 3]
        noise = 0.05 if i < 8 else 0.0
        cam = project(X, rig.camera) + rng.normal(0, noise, (len(obj), 2))
        proj = project(X @ rig.R.T + rig.t, rig.projector) + rng.normal(0, noise, (len(obj), 2))
        white = np.zeros((8, 8), np.uint8)
        observations.append(ViewObservation(f"v{i}", obj, cam, proj, np.zeros(len(obj)), white, 10))
    result = calibrate(observations[:8], rig.camera.size, rig.projector.size, distortion="k1k2")
    got = result.rig
    print(f"camera k1 k2 {got.camera.dist[:2]}, projector k1 k2 {got.projector.dist[:2]}")
    assert abs(got.camera.dist[0] - rig.camera.dist[0]) < 0.01
    assert abs(got.projector.dist[0] - rig.projector.dist[0]) < 0.01
    held_out = evaluate(got, observations[8:])
    print("held-out stereo RMS", [round(e.stereo_rms, 4) for e in held_out])
    assert max(e.stereo_rms for e in held_out) < 0.1
    assert abs(got.camera.fx / rig.camera.fx - 1) < 0.002
    assert abs(got.projector.fx / rig.projector.fx - 1) < 0.003
    assert np.linalg.norm(got.t - rig.t) < 0.3 and result.stereo_rms < 0.08


def test_projector_principal_point_beyond_the_image():
    """Real projectors throw upwards: cy far below the image (kamino410's is 1.77 image
    heights). OpenCV refuses such a principal point as an initial guess; the DLT start and
    the bundle adjustment recover it (synthetic corners, 0.05 px noise)."""
    from slscan.simulate.boards import board_poses
    from slscan.triangulate.bundle import projector_from_dlt
    from slscan.triangulate.calibration import ViewObservation
    from slscan.triangulate.rig import Device, Rig, toed_in_extrinsics

    base = default_rig()
    projector = Device([[1900.0, 0, 511.5], [0, 1900.0, 1200.0], [0, 0, 1]], size=(1024, 768))
    R, t = toed_in_extrinsics(projector, baseline=150.0, crossing_distance=500.0)
    rig = Rig(base.camera, projector, R, t)
    # The DLT alone is exact on exact points.
    pts = np.random.default_rng(0).uniform([-60, -50, 420], [60, 50, 580], (40, 3))
    K, R_dlt, t_dlt = projector_from_dlt(pts, project(pts @ R.T + t, projector))
    np.testing.assert_allclose(K, projector.K, atol=1e-6)
    np.testing.assert_allclose(R_dlt, R, atol=1e-9)
    np.testing.assert_allclose(t_dlt, t, atol=1e-6)
    rng = np.random.default_rng(2)
    observations = []
    for i, pose in enumerate(board_poses(BOARD, rig, 8, seed=1)):
        obj = BOARD.object_points()
        X = obj @ pose[:3, :3].T + pose[:3, 3]
        cam = project(X, rig.camera) + rng.normal(0, 0.05, (len(obj), 2))
        proj = project(X @ R.T + t, projector) + rng.normal(0, 0.05, (len(obj), 2))
        observations.append(
            ViewObservation(
                f"v{i}", obj, cam, proj, np.zeros(len(obj)), np.zeros((2, 2), np.uint8), 10
            )
        )
    got = calibrate(observations, rig.camera.size, projector.size).rig.projector
    print(f"projector cx {got.cx:.2f} cy {got.cy:.2f} (true 511.5, 1200)")
    assert abs(got.cy - 1200.0) < 3.0 and abs(got.cx - 511.5) < 2.0
    assert abs(got.fx / 1900.0 - 1) < 0.003
