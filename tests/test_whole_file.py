"""Writers of pictures, pose files and MeshLab projects: interrupted, they leave the file as
it was and no temporary file beside it."""

from pathlib import Path

import numpy as np
import pytest
from slscan.pipeline.pictures import write_png
from slscan.registration.poses import load_poses, save_meshlab_project, save_poses


def _interrupt_writes(monkeypatch):
    """Every Path.write_text / write_bytes writes half its data, then Ctrl-C."""

    def half(self, data, *args, **kwargs):
        raw = data.encode() if isinstance(data, str) else bytes(data)
        with open(self, "wb") as handle:
            handle.write(raw[: len(raw) // 2])
        raise KeyboardInterrupt

    monkeypatch.setattr(Path, "write_text", half)
    monkeypatch.setattr(Path, "write_bytes", half)


def test_interrupted_writers_keep_the_previous_file(tmp_path, monkeypatch):
    png, poses, project = tmp_path / "map.png", tmp_path / "poses.json", tmp_path / "scans.mlp"
    write_png(png, np.full((8, 8, 3), 200, np.uint8))
    first = {"a.ply": np.eye(4), "b.ply": np.diag([1.0, -1.0, -1.0, 1.0])}
    save_poses(poses, first, "a.ply")
    save_meshlab_project(project, first)
    before = {p: p.read_bytes() for p in (png, poses, project)}

    _interrupt_writes(monkeypatch)
    second = {"a.ply": np.eye(4), "b.ply": np.eye(4)}
    for write in (
        lambda: write_png(png, np.zeros((8, 8, 3), np.uint8)),
        lambda: save_poses(poses, second, "a.ply"),
        lambda: save_meshlab_project(project, second),
    ):
        with pytest.raises(KeyboardInterrupt):
            write()
    monkeypatch.undo()

    assert {p: p.read_bytes() for p in (png, poses, project)} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map.png", "poses.json", "scans.mlp"]
    np.testing.assert_array_equal(load_poses(poses)["b.ply"], first["b.ply"])


def test_a_failed_write_names_the_file_asked_for(tmp_path):
    missing = tmp_path / "no-such-folder" / "poses.json"  # (as a full disk would fail it)
    with pytest.raises(OSError) as err:
        save_poses(missing, {"a.ply": np.eye(4)}, "a.ply")
    assert err.value.filename == str(missing)
