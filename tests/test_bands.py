"""Captures too large for memory: frames in a frame file on disk, decoded in bands of rows,
equal to the decode of the whole capture array for array."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest
from conftest import roi_rig, swap_frames
from slscan.acquisition import frame_file
from slscan.acquisition.capture_folder import read_capture
from slscan.decode import GrayCode
from slscan.decode.bands import band_rows, decode_in_bands, decodes_in_bands
from slscan.decode.debruijn import DeBruijn
from slscan.decode.frames import FrameError
from slscan.decode.phase_shift import PhaseShift
from slscan.decode.triangular import Triangular
from slscan.errors import SlscanError
from slscan.pipeline import jobs
from slscan.pipeline.jobs import simulate_capture
from slscan.simulate import RenderSettings, VirtualRig, sphere_scene

FIELDS = ("u", "v", "mask", "confidence", "white", "black", "sigma_u", "sigma_v")
SLSCAN = [sys.executable, "-m", "slscan.pipeline.cli"]


def assert_same(whole, part, atol: float | None = None) -> None:
    """Equal array for array; the NumPy path (``SLSCAN_NO_NUMBA``) within ``atol`` px."""
    if atol is None:
        atol = 1e-4 if os.environ.get("SLSCAN_NO_NUMBA") else 0.0
    for name in FIELDS:
        a, b = getattr(whole, name), getattr(part, name)
        assert (a is None) == (b is None), name
        if a is not None:
            assert a.dtype == b.dtype and a.shape == b.shape, name
            if atol and a.dtype != bool:
                np.testing.assert_allclose(a, b, rtol=0, atol=atol, err_msg=name)
            else:
                np.testing.assert_array_equal(a, b, err_msg=name)


def on_disk(frames) -> np.memmap:
    stack = frame_file.frame_file((len(frames), *frames[0].shape), frames[0].dtype)
    for k, f in enumerate(frames):
        stack[k] = f
    return stack


def codecs(size: tuple[int, int]) -> dict:
    return {
        "gray": GrayCode(*size),
        "xor04": GrayCode(*size, code="xor04"),
        "phase": PhaseShift(*size, steps=4),
        "heterodyne": PhaseShift(*size, steps=5, unwrapping="heterodyne"),
        "triangular": Triangular(*size, steps=6, gamma=2.2),
        "triangular3": Triangular(*size, steps=3, gamma=2.2),
    }


@pytest.fixture(scope="module")
def sphere():
    """A 25 mm sphere through a 240×200 window: frames of each codec of :func:`codecs`."""
    rig = roi_rig(240, 200)
    vr = VirtualRig(sphere_scene(), rig, RenderSettings())
    captures = {name: vr.capture(c.patterns()) for name, c in codecs(rig.projector.size).items()}
    return rig, captures


@pytest.mark.parametrize(
    "code, subpixel, band",
    [("gray", True, 23), ("gray", True, 64), ("gray", False, 7), ("xor04", True, 19)],
)
def test_bands_equal_the_whole_decode(sphere, code, subpixel, band):
    rig, captures = sphere
    codec = GrayCode(*rig.projector.size, code=code, subpixel=subpixel)  # integer: halo 0
    frames = captures[code]
    whole = codec.decode(frames)
    assert whole.mask.mean() > 0.3
    assert decodes_in_bands(codec, np.stack(frames))
    # Bands shorter than the halo of sub-pixel rows (16) and longer; 200 rows is no multiple.
    assert_same(whole, decode_in_bands(codec, on_disk(frames), band))
    assert_same(whole, decode_in_bands(codec, np.stack(frames), band))  # frames in memory


@pytest.mark.parametrize("name", ["phase", "heterodyne", "triangular", "triangular3"])
@pytest.mark.parametrize("band", [1, 7, 64])
def test_periodic_codecs_in_bands(sphere, name, band):
    rig, captures = sphere
    codec = codecs(rig.projector.size)[name]
    whole = codec.decode(captures[name])
    assert whole.mask.mean() > 0.3 and codec.band_halo == 0
    assert_same(whole, decode_in_bands(codec, on_disk(captures[name]), band))
    frames = [f.copy() for f in captures[name]]
    for f in frames:
        f[50:120] = 3  # rows the projector does not reach
    assert_same(codec.decode(frames), decode_in_bands(codec, on_disk(frames), band))
    dark = [np.full_like(f, 3) for f in frames]
    with pytest.raises(FrameError) as whole_error:
        codec.decode(dark)
    with pytest.raises(FrameError) as band_error:
        decode_in_bands(codec, on_disk(dark), band)
    assert str(band_error.value) == str(whole_error.value)


@pytest.mark.parametrize("name", ["gray", "xor04", "phase", "triangular"])
def test_bands_of_the_numpy_path(sphere, name, monkeypatch):
    """The NumPy reference path holds camera rows' edge positions in float32 from the band's
    first row: its rows' coordinates differ from the whole decode's by float32 rounding."""
    monkeypatch.setenv("SLSCAN_NO_NUMBA", "1")
    rig, captures = sphere
    codec = codecs(rig.projector.size)[name]
    whole = codec.decode(captures[name])
    assert_same(whole, decode_in_bands(codec, on_disk(captures[name]), 19), atol=1e-4)


def test_unlit_bands_decode_to_nothing(sphere):
    rig, captures = sphere
    codec = GrayCode(*rig.projector.size)
    frames = [f.copy() for f in captures["gray"]]
    for f in frames:
        f[:90] = 3  # the projector reaches none of the top 90 rows
    whole = codec.decode(frames)
    part = decode_in_bands(codec, on_disk(frames), 30)
    assert_same(whole, part)
    assert not part.mask[:90].any() and part.mask[90:].mean() > 0.3
    dark = [np.full_like(f, 3) for f in frames]  # nowhere: the whole decode's error
    with pytest.raises(FrameError) as whole_error:
        codec.decode(dark)
    with pytest.raises(FrameError) as band_error:
        decode_in_bands(codec, on_disk(dark), 30)
    assert str(band_error.value) == str(whole_error.value)


def test_a_wrong_frame_count_is_the_whole_decode_error(sphere):
    rig, captures = sphere
    codec = GrayCode(*rig.projector.size)
    for frames in (captures["gray"][:1], captures["gray"][:43]):
        with pytest.raises(
            FrameError, match=f"expected 44 frames for this codec, got {len(frames)}"
        ):
            decode_in_bands(codec, on_disk(frames), 30)


def test_band_rows_keep_the_frames_in_budget():
    frames = np.zeros((44, 3000, 4096), np.uint8)[:, :, :1]  # shape only
    frames = np.lib.stride_tricks.as_strided(frames, (44, 3000, 4096), (0, 0, 0))
    rows = band_rows(frames, 16, budget=64 << 20)
    assert 44 * (rows + 32) * 4096 <= 64 << 20 and rows >= 64
    assert band_rows(frames, 16, budget=1) == 64  # at least four halos
    assert decodes_in_bands(PhaseShift(64, 32), frames)
    assert decodes_in_bands(PhaseShift(64, 32, unwrapping="heterodyne"), frames)
    assert not decodes_in_bands(DeBruijn(64, 32), frames[:1])


def test_frame_file_releases_its_pages():
    stack = frame_file.frame_file((8, 1000, 1000), np.uint8)
    stack[:] = 7
    frame_file.release(stack)
    band = frame_file.rows(stack, 100, 300)
    assert band.shape == (8, 200, 1000) and band.flags.c_contiguous and (band == 7).all()
    assert not frame_file.is_frame_file(band)
    small = frame_file.decimated(stack, 3)
    assert small.shape == (8, 334, 334) and (small == 7).all()


def test_no_room_for_a_frame_file_is_an_error(monkeypatch):
    def full(fd, offset, length):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "posix_fallocate", full)
    with pytest.raises(SlscanError, match=r"no room for a frame file .* set TMPDIR"):
        frame_file.frame_file((44, 100, 100), np.uint8)


def test_limit_from_the_environment(monkeypatch):
    monkeypatch.setenv(frame_file.FRAMES_IN_MEMORY_VARIABLE, "1.5")
    assert frame_file.frames_in_memory_limit() == int(1.5 * 2**20)
    monkeypatch.setenv(frame_file.FRAMES_IN_MEMORY_VARIABLE, "lots")  # a typo: the default
    assert frame_file.frames_in_memory_limit() == frame_file.FRAMES_IN_MEMORY << 20


@pytest.fixture(scope="module")
def capture_folder(tmp_path_factory):
    folder = tmp_path_factory.mktemp("bands") / "capture"
    rig = roi_rig(200, 160)
    return simulate_capture(sphere_scene(), rig, GrayCode(*rig.projector.size), folder)


def test_large_captures_are_read_into_a_frame_file(capture_folder, tmp_path, monkeypatch):
    in_memory = read_capture(capture_folder)
    monkeypatch.setenv(frame_file.FRAMES_IN_MEMORY_VARIABLE, "0")
    held = read_capture(capture_folder)
    assert frame_file.is_frame_file(held.frames) and not frame_file.is_frame_file(in_memory.frames)
    np.testing.assert_array_equal(held.frames, in_memory.frames)
    # A 10-bit camera's 16-bit frames are scaled up in the frame file as in memory.
    ten_bit = tmp_path / "ten_bit"
    ten_bit.mkdir()
    manifest = json.loads((capture_folder / "capture.json").read_text())
    manifest["camera"] = {"bit_depth": 10}
    for entry, frame in zip(manifest["frames"], in_memory.frames, strict=True):
        cv2.imwrite(str(ten_bit / entry["file"]), frame.astype(np.uint16) * 4)
    (ten_bit / "capture.json").write_text(json.dumps(manifest))
    held = read_capture(ten_bit)
    monkeypatch.delenv(frame_file.FRAMES_IN_MEMORY_VARIABLE)
    np.testing.assert_array_equal(held.frames, read_capture(ten_bit).frames)
    np.testing.assert_array_equal(held.frames, in_memory.frames.astype(np.uint16) << 8)


def test_decode_command_in_bands(capture_folder, tmp_path):
    outputs = {}
    for label, limit in (("memory", "256"), ("file", "0")):
        out = tmp_path / f"{label}.npz"
        run = subprocess.run(
            [*SLSCAN, "decode", str(capture_folder), "--out", str(out)],
            capture_output=True,
            text=True,
            env={**os.environ, frame_file.FRAMES_IN_MEMORY_VARIABLE: limit},
        )
        assert run.returncode == 0, run.stderr
        assert ("decoding rows" in run.stderr) == (label == "file")
        assert ("reading frames" in run.stderr) == (label == "file")
        outputs[label] = dict(np.load(out))
    assert outputs["memory"].keys() == outputs["file"].keys()
    for name, array in outputs["memory"].items():
        np.testing.assert_array_equal(array, outputs["file"][name], err_msg=name)


@pytest.mark.parametrize("sampled", [1e9, 1e4])  # every pixel, and every 2nd row and column
def test_frame_order_is_checked_on_a_frame_file(capture_folder, tmp_path, monkeypatch, sampled):
    import shutil

    monkeypatch.setenv(frame_file.FRAMES_IN_MEMORY_VARIABLE, "0")
    monkeypatch.setattr(jobs, "ORDER_CHECK_PIXELS", sampled)
    corr = jobs.decode_capture(read_capture(capture_folder))  # a correct capture passes
    assert corr.mask.mean() > 0.3
    swapped = tmp_path / "swapped"
    shutil.copytree(capture_folder, swapped)
    swap_frames(swapped, 10, 11)  # a pattern and its inverse
    with pytest.raises(SlscanError, match="out of order"):
        jobs.decode_capture(read_capture(swapped))
