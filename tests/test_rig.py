"""The Rig model and its OpenCV FileStorage file format."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from slscan.pipeline.cli import main
from slscan.triangulate import Rig, RigFileError, default_rig
from slscan.triangulate.lens import pixels_to_normalized

# The author's own calibration of the kamino410 rig (MIT licence), kept beside the crop.
KAMINO_XML = Path(__file__).parent / "data" / "kamino410_capture0_crop" / "calibration_result.xml"


def test_default_rig_geometry():
    rig = default_rig()
    assert rig.camera.size == (1280, 1024)
    assert rig.projector.size == (1280, 800)
    # Vertical lens shift: the principal point sits at about the bottom edge of the image.
    assert 760 <= rig.projector.cy <= 820
    assert rig.baseline == pytest.approx(150.0)
    # The ray through the centre of the projector image crosses the camera axis at 500 mm.
    centre = [(rig.projector.width - 1) / 2, (rig.projector.height - 1) / 2]
    xy = pixels_to_normalized(np.array(centre), rig.projector)
    direction = rig.R.T @ np.array([xy[0], xy[1], 1.0])
    c = rig.projector_center
    s = -c[0] / direction[0]
    crossing = c + s * direction
    np.testing.assert_allclose(crossing, [0, 0, 500], atol=1e-6)


def test_yaml_round_trip_and_opencv_keys(tmp_path):
    rig = default_rig()
    path = tmp_path / "rig.yml"
    rig.save(path)
    back = Rig.load(path)
    np.testing.assert_allclose(back.camera.K, rig.camera.K)
    np.testing.assert_allclose(back.projector.K, rig.projector.K)
    np.testing.assert_allclose(back.R, rig.R)
    np.testing.assert_allclose(back.t, rig.t)
    assert back.camera.size == rig.camera.size and back.projector.size == rig.projector.size
    # Other tools read it with plain cv2.FileStorage and the documented keys.
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    assert fs.getNode("camera_matrix").mat().shape == (3, 3)
    assert fs.getNode("camera_distortion").mat().shape == (1, 5)
    assert fs.getNode("projector_matrix").mat().shape == (3, 3)
    assert fs.getNode("R").mat().shape == (3, 3)
    assert fs.getNode("T").mat().shape == (3, 1)
    assert list(fs.getNode("camera_size").mat().ravel()) == [1280, 1024]
    assert list(fs.getNode("projector_size").mat().ravel()) == [1280, 800]


def test_rig_written_by_plain_filestorage(tmp_path):
    path = tmp_path / "other.yml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    K = np.array([[1000.0, 0, 320], [0, 1000, 240], [0, 0, 1]])
    fs.write("camera_matrix", K)
    fs.write("camera_distortion", np.array([[0.1, 0, 0, 0, 0]]))
    fs.write("camera_size", np.array([[640, 480]]))
    fs.write("projector_matrix", K)
    fs.write("projector_size", np.array([[800, 600]]))
    fs.write("R", np.eye(3))
    fs.write("T", np.array([[100.0], [0], [0]]))
    fs.release()
    rig = Rig.load(path)
    assert rig.camera.dist[0] == pytest.approx(0.1)
    assert not rig.projector.has_distortion  # optional field defaults to zero
    assert rig.baseline == pytest.approx(100.0)


def test_import_kamino410_calibration():
    rig = Rig.load(KAMINO_XML, projector_size=(1024, 768))
    assert rig.camera.size == (1280, 1024)
    assert rig.camera.fx == pytest.approx(3452.39, abs=0.01)
    assert rig.projector.cy == pytest.approx(1357.83, abs=0.01)  # strongly off-axis lens
    assert rig.t[1] == pytest.approx(-630.457, abs=1e-3)
    assert rig.camera.dist[4] == pytest.approx(3.12546, abs=1e-5)
    with pytest.raises(RigFileError, match="projector resolution"):
        Rig.load(KAMINO_XML)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda s: s.replace("projector_matrix", "projector_matriks"), "'projector_matrix'"),
        (lambda s: s.replace("camera_size", "camera_sighs"), "'camera_size'"),
        (lambda s: s.replace("\nR: ", "\nRotation: "), "'R'"),
    ],
)
def test_missing_field_is_named(tmp_path, edit, message):
    path = tmp_path / "rig.yml"
    default_rig().save(path)
    broken = tmp_path / "broken.yml"
    broken.write_text(edit(path.read_text()))
    with pytest.raises(RigFileError, match=message):
        Rig.load(broken)


def test_malformed_matrix_shape(tmp_path):
    path = tmp_path / "bad.yml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    rig = default_rig()
    fs.write("camera_matrix", np.eye(2))
    fs.write("camera_size", np.array([[1280, 1024]]))
    fs.write("projector_matrix", rig.projector.K)
    fs.write("projector_size", np.array([[1280, 800]]))
    fs.write("R", rig.R)
    fs.write("T", rig.t.reshape(3, 1))
    fs.release()
    with pytest.raises(RigFileError, match="'camera_matrix' has shape"):
        Rig.load(path)


def test_missing_file_and_not_a_rotation(tmp_path):
    with pytest.raises(RigFileError, match="not found"):
        Rig.load(tmp_path / "nope.yml")
    rig = default_rig()
    with pytest.raises(ValueError, match="rotation"):
        Rig(rig.camera, rig.projector, 2 * np.eye(3), rig.t)


def test_cli_rig_default(tmp_path, capsys):
    out = tmp_path / "rig.yml"
    assert main(["rig", "default", "--out", str(out)]) == 0
    assert Rig.load(out).projector.size == (1280, 800)


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda r: r.camera.K.__setitem__((0, 0), 0.0), "camera's focal length must be positive"),
        (lambda r: r.projector.K.__setitem__((1, 1), -900.0), "projector's focal length"),
        (lambda r: r.t.__imul__(1e-3), "must be in millimetres"),
        (lambda r: r.R.__setitem__(slice(None), np.diag([1.0, -1.0, -1.0]) @ r.R), "looks away"),
    ],
)
def test_implausible_rig_files_are_refused(tmp_path, change, message):
    """A zero or negative focal length, T in metres, a projector facing away: the file is
    refused when loaded, naming it and the fault."""
    rig = default_rig()
    change(rig)
    path = tmp_path / "rig.yml"
    rig.save(path)
    with pytest.raises(RigFileError, match=message) as err:
        Rig.load(path)
    assert str(path) in str(err.value)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('{"camera_matrix": [1, 2]}', "field 'camera_matrix' cannot be read"),  # JSON
        ("[]\n", "not OpenCV FileStorage"),
        ("%YAML:1.0\n---\ncamera_matrix: [1, 2]\n", "field 'camera_matrix' cannot be read"),
        ("%YAML:1.0\n---\ncamera_matrix: seven\n", "field 'camera_matrix'"),
        ("", "not OpenCV FileStorage"),
    ],
)
def test_malformed_rig_files_give_one_line(tmp_path, capsys, text, message):
    """JSON, a list, a matrix written as a YAML list or a word, an empty file: one line
    naming the file (OpenCV 5 raises SystemError for some of them), never a traceback."""
    path = tmp_path / "rig.yml"
    path.write_text(text)
    with pytest.raises(RigFileError, match=message):
        Rig.load(path)
    assert main(["simulate", "--rig", str(path), "--out", str(tmp_path / "cap")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"slscan: error: rig file {path}"), err
    assert not (tmp_path / "cap").exists()


def test_unwritable_rig_file_is_one_line(tmp_path, capfd):
    """A rig saved where no file can be written: slscan's error, and not OpenCV's C++ warning
    for the same failure on the terminal before it."""
    with pytest.raises(RigFileError, match="cannot write rig file"):
        default_rig().save(tmp_path / "no such folder" / "rig.yml")
    assert "persistence" not in capfd.readouterr().err
