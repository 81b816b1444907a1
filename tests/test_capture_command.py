"""`slscan capture` end to end: the virtual rig with latency and a buffering camera gives the
ideal capture; a capture killed half way (SIGKILL) or interrupted (Ctrl-C) keeps its frames
and resumes to the same result; replayed frames (replay camera, OpenCV over an image
sequence) decode identically to their source; bad devices and a full disk end in one line."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import small_rig
from slscan.acquisition import read_capture
from slscan.decode import make_codec
from slscan.pipeline.cli import main
from test_capture_cli import SCENE  # a sphere before a wall

SLSCAN = [sys.executable, "-m", "slscan.pipeline.cli"]


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """A small rig, a scene, and the reference capture `slscan simulate` renders of them."""
    root = tmp_path_factory.mktemp("capture")
    rig, scene = root / "rig.yml", root / "scene.json"
    small_rig(0.125).save(rig)
    scene.write_text(json.dumps(SCENE))
    ref = root / "reference"
    sim = ["--rig", str(rig), "--scene", str(scene), "--seed", "2"]
    assert main(["simulate", *sim, "--out", str(ref)]) == 0
    return {"root": root, "rig": rig, "sim": sim, "ref": ref, "frames": read_capture(ref).frames}


def _same_frames(folder, frames) -> bool:
    got = read_capture(folder).frames
    return len(got) == len(frames) and all(
        np.array_equal(a, b) for a, b in zip(got, frames, strict=False)
    )


def _decode(folder):
    capture = read_capture(folder)
    return make_codec(capture.codec_name, **capture.codec_params).decode(capture.frames)


def test_virtual_rig_capture_equals_the_ideal_capture(setup, tmp_path):
    """80 ms display latency, 3 stale frames in the camera's buffer: the latency is measured
    first (within a frame period), every frame checked, and the frames are the simulator's
    ideal ones byte for byte; the ground truth and rig come along."""
    out = tmp_path / "cap"
    args = ["capture", "--projector", "sim", "--camera", "sim", *setup["sim"]]
    assert main([*args, "--latency", "80", "--buffered", "3", "--out", str(out)]) == 0
    assert _same_frames(out, setup["frames"])
    manifest = read_capture(out).manifest
    sync = manifest["sync"]
    assert abs(sync["latency_calibration"]["latency_ms"]["median"] - 80) < 33.4
    assert sync["settle_ms"] >= 80
    assert all(f["acquisition"]["check"]["ok"] for f in manifest["frames"])
    assert (out / "ground_truth.npz").is_file() and (out / "rig.yml").is_file()
    # resuming a complete capture does nothing
    stamp = (out / "capture.json").stat().st_mtime_ns
    assert main([*args, "--latency", "80", "--buffered", "3", "--out", str(out), "--resume"]) == 0
    assert (out / "capture.json").stat().st_mtime_ns == stamp


def _start(setup, out, *extra):
    cmd = [
        *SLSCAN,
        "capture",
        "--projector",
        "sim",
        "--camera",
        "sim",
        *setup["sim"],
        "--latency",
        "30",
        "--buffered",
        "1",
        "--settle",
        "60",
        "--out",
        str(out),
        *extra,
    ]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for_frames(out, n, proc, timeout=60.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            frames = json.loads((out / "capture.json").read_text())["frames"]
            if sum(f["timestamp"] is not None for f in frames) >= n:
                return
        except (FileNotFoundError, json.JSONDecodeError, KeyError):
            pass
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    raise AssertionError("the capture did not get going")


@pytest.mark.parametrize("how", ["SIGKILL", "Ctrl-C"])
def test_an_interrupted_capture_keeps_its_frames_and_resumes(setup, tmp_path, how):
    """On the wall clock (about 0.1 s per pattern), killed after 8 frames: every written
    frame is whole and right, no temporary file is left, and --resume completes a capture
    equal to the uninterrupted one. Ctrl-C says so in one line (exit 130)."""
    out = tmp_path / "cap"
    proc = _start(setup, out, "--realtime")
    _wait_for_frames(out, 8, proc)
    proc.send_signal(signal.SIGKILL if how == "SIGKILL" else signal.SIGINT)
    _, err = proc.communicate(timeout=30)
    if how == "Ctrl-C":
        assert proc.returncode == 130
        assert err.strip().splitlines()[-1] == "slscan: error: interrupted"
        assert "Traceback" not in err
    manifest = json.loads((out / "capture.json").read_text())
    written = [i for i, f in enumerate(manifest["frames"]) if f["timestamp"] is not None]
    assert 8 <= len(written) < 44 and not manifest["complete"]
    assert not [p for p in out.iterdir() if p.name.endswith(".part")]
    ref = setup["frames"]
    from slscan.acquisition.capture_folder import CaptureWriter  # reads back written frames

    writer = CaptureWriter(
        out,
        "gray",
        make_codec("gray", width=1280, height=800).params(),
        [f["pattern"] for f in manifest["frames"]],
        manifest["camera"],
        resume=True,
    )
    assert all(np.array_equal(writer.read_frame(i), ref[i]) for i in written)
    resumed = _start(setup, out, "--resume")
    assert resumed.wait(120) == 0, resumed.communicate()
    assert _same_frames(out, ref)
    a, b = _decode(out), _decode(setup["ref"])
    assert np.array_equal(a.mask, b.mask) and np.array_equal(a.u[a.mask], b.u[b.mask])


@pytest.mark.parametrize("camera", ["folder:{ref}", "opencv:{ref}/frame_%03d.png"])
def test_replayed_frames_decode_like_their_source(setup, tmp_path, camera):
    out = tmp_path / "replay"
    args = [
        "capture",
        "--projector",
        "none",
        "--projector-size",
        "1280x800",
        "--camera",
        camera.format(ref=setup["ref"]),
        "--rig",
        str(setup["rig"]),
        "--out",
        str(out),
    ]
    assert main(args) == 0
    assert _same_frames(out, setup["frames"])
    a, b = _decode(out), _decode(setup["ref"])
    assert np.array_equal(a.mask, b.mask)
    assert np.array_equal(a.u[a.mask], b.u[b.mask]) and np.array_equal(a.v[a.mask], b.v[b.mask])
    assert all(f["acquisition"]["check"]["ok"] for f in read_capture(out).manifest["frames"])


def _fails(capsys, args, *expected):
    assert main(args) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    err = [line for line in lines if " eta " not in line]  # progress bars aside
    assert len(err) == 1 and err[0].startswith("slscan: error: ") and lines[-1] == err[0], lines
    for text in expected:
        assert text in err[0], err[0]
    return err[0]


def test_bad_devices_are_one_line(setup, tmp_path, capsys, monkeypatch):
    out = tmp_path / "out"
    base = ["capture", "--out", str(out), "--projector-size", "1280x800"]
    _fails(capsys, [*base, "--projector", "none", "--camera", "opencv:7"], "no camera at index 7")
    _fails(
        capsys,
        [*base, "--projector", "beamer", "--camera", "opencv:0"],
        "unknown projector 'beamer'",
    )
    _fails(capsys, [*base, "--projector", "none", "--camera", "webcam"], "unknown camera 'webcam'")
    _fails(
        capsys,
        [*base, "--projector", "sim", "--camera", "opencv:0"],
        "the simulated camera sees only the simulated projector",
    )
    # frames of a 160×128 camera against a rig for a 320×256 one
    other = tmp_path / "other.yml"
    small_rig(0.25).save(other)
    _fails(
        capsys,
        [*base, "--projector", "none", "--camera", f"folder:{setup['ref']}", "--rig", str(other)],
        "the camera's frames are 160x128 but the rig's camera is 320x256",
    )
    # a replay with too few frames for the codec
    few = tmp_path / "few"
    few.mkdir()
    for name in ("frame_000.png", "frame_001.png"):
        (few / name).write_bytes((setup["ref"] / name).read_bytes())
    _fails(
        capsys,
        [
            *base,
            "--projector",
            "none",
            "--camera",
            f"folder:{few}",
            "--out",
            str(tmp_path / "few-out"),
        ],
        "the replayed folder has 2 frames but the gray patterns are 44",
    )
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setenv("SDL_VIDEODRIVER", "x11")
    _fails(
        capsys,
        [*base, "--projector", "screen:1", "--camera", "opencv:0"],
        "cannot open the display",
    )
    (tmp_path / "file").write_text("x")
    _fails(
        capsys,
        ["capture", "--projector", "sim", "--camera", "sim", "--out", str(tmp_path / "file")],
        "is a file",
    )
    assert not out.exists()


def test_a_full_disk_is_one_line_and_leaves_no_partial_file(setup, tmp_path, capsys, monkeypatch):
    """The disk fills up at the 6th frame: one line naming the cause, the frames written so
    far kept, no temporary file, and --resume (with space again) completes the capture."""
    calls = {"n": 0}
    real_fsync = os.fsync

    def full(fd):
        calls["n"] += 1
        if calls["n"] > 14:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real_fsync(fd)

    out = tmp_path / "cap"
    args = [
        "capture",
        "--projector",
        "sim",
        "--camera",
        "sim",
        *setup["sim"],
        "--settle",
        "40",
        "--out",
        str(out),
    ]
    monkeypatch.setattr(os, "fsync", full)
    _fails(capsys, args, "cap/capture.json: No space left on device")
    monkeypatch.setattr(os, "fsync", real_fsync)
    assert not [p for p in out.iterdir() if p.name.endswith(".part")]
    manifest = json.loads((out / "capture.json").read_text())
    assert 1 <= sum(f["timestamp"] is not None for f in manifest["frames"]) < 44
    assert main([*args, "--resume"]) == 0
    assert _same_frames(out, setup["frames"])
