"""Work done a few rows or lines at a time, to bound memory, gives what the whole image at
once gives: any block size, array for array and report for report."""

from __future__ import annotations

from dataclasses import asdict

import numpy as np
import pytest
from conftest import roi_rig
from slscan.decode import GrayCode, frame_order, periodic_order
from slscan.decode import gray as gray_module
from slscan.decode import phase_shift as phase_module
from slscan.decode.frame_order import check_gray_order, expected_directions
from slscan.decode.periodic_order import check_periodic_order
from slscan.decode.phase_shift import PhaseShift
from slscan.simulate import RenderSettings, VirtualRig, sphere_scene

WHOLE = 1 << 30  # a block larger than any image: the whole at once

FIELDS = ("u", "v", "mask", "confidence", "white", "black", "sigma_u", "sigma_v")


def assert_same(a, b) -> None:
    for name in FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            assert x.dtype == y.dtype and x.shape == y.shape, name
            np.testing.assert_array_equal(x, y, err_msg=name)


@pytest.fixture(scope="module")
def views():
    """A 25 mm sphere through a 240×200 window, in Gray, XOR-04, phase and heterodyne."""
    rig = roi_rig(240, 200)
    size = rig.projector.size
    vr = VirtualRig(sphere_scene(), rig, RenderSettings())
    codecs = {
        "gray": GrayCode(*size),
        "xor04": GrayCode(*size, code="xor04"),
        "phase": PhaseShift(*size, steps=8),
        "heterodyne": PhaseShift(*size, steps=5, unwrapping="heterodyne"),
    }
    frames = {name: np.stack(vr.capture(c.patterns())) for name, c in codecs.items()}
    return rig, codecs, frames


@pytest.mark.parametrize("rows", [1, 7, 64])
def test_heterodyne_in_rows(views, rows, monkeypatch):
    """The heterodyne decode, ``HETERODYNE_ROWS`` rows of float frames at a time (its noise
    model from the whole image's offsets), equals the decode of all rows at once."""
    _, codecs, frames = views
    codec = codecs["heterodyne"]
    monkeypatch.setattr(phase_module, "HETERODYNE_ROWS", WHOLE)
    whole = codec.decode(frames["heterodyne"])
    assert whole.mask.mean() > 0.3
    monkeypatch.setattr(phase_module, "HETERODYNE_ROWS", rows)
    assert_same(whole, codec.decode(frames["heterodyne"]))
    assert_same(whole, codec.decode(list(frames["heterodyne"])))


@pytest.mark.parametrize("numpy_path", [False, True])
def test_xor_bridging_in_lines(views, numpy_path, monkeypatch):
    """XOR codes' base-plane edges bridged ``BRIDGE_LINES`` lines at a time: the decode of
    all lines at once, compiled and in NumPy."""
    if numpy_path:
        monkeypatch.setenv("SLSCAN_NO_NUMBA", "1")
    _, codecs, frames = views
    codec = codecs["xor04"]
    monkeypatch.setattr(gray_module, "BRIDGE_LINES", WHOLE)
    whole = codec.decode(frames["xor04"])
    assert whole.mask.mean() > 0.3
    for lines in (1, 5):
        monkeypatch.setattr(gray_module, "BRIDGE_LINES", lines)
        assert_same(whole, codec.decode(frames["xor04"]))


def _swapped(frames: np.ndarray, i: int, j: int) -> np.ndarray:
    out = frames.copy()
    out[[i, j]] = out[[j, i]]
    return out


@pytest.mark.parametrize("name", ["gray", "xor04", "phase"])
def test_frame_order_scores_in_blocks(views, name, monkeypatch):
    """The frame-order checks score blocks of ``SCORE_BLOCK`` lines and find the lit pixels
    ``LIT_ROWS`` rows at a time: the reports (numbers, verdicts, suspects) of the whole
    image at once, for a capture in order and with frames swapped."""
    rig, codecs, frames = views
    codec, stack = codecs[name], frames[name]
    check = check_gray_order if isinstance(codec, GrayCode) else check_periodic_order
    directions = expected_directions(rig)
    variants = [stack, _swapped(stack, 4, 5), _swapped(stack, 2, 4)]
    if name == "phase":
        steps = [i for i, n in enumerate(codec.pattern_names()) if n.startswith("col_phase")]
        variants.append(_swapped(stack, steps[0], steps[1]))
    monkeypatch.setattr(frame_order, "SCORE_BLOCK", WHOLE)
    monkeypatch.setattr(periodic_order, "LIT_ROWS", WHOLE)
    reports = [asdict(check(codec, v, None, directions)) for v in variants]
    assert reports[0]["problem"] is None
    assert all(r["problem"] for r in reports[1:])
    for block in (1, 3):
        monkeypatch.setattr(frame_order, "SCORE_BLOCK", block)
        monkeypatch.setattr(periodic_order, "LIT_ROWS", block)
        assert [asdict(check(codec, v, None, directions)) for v in variants] == reports
