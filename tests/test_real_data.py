"""Decoding real captures (kamino410/procam-calibration) against OpenCV's structured_light."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from conftest import SHARED_DATA
from slscan.acquisition.capture_folder import CaptureError, read_frame_folder
from slscan.decode import GrayCode

CAPTURE = SHARED_DATA / "procam-calibration-kamino410" / "sample_data" / "capture_0"
pytestmark = pytest.mark.skipif(not CAPTURE.is_dir(), reason="shared data not present")


def _opencv_decode(frames: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """OpenCV GrayCodePattern.getProjPixel at its default thresholds over every pixel, with
    its shadow mask (white − black > blackThreshold = 40)."""
    gp = cv2.structured_light.GrayCodePattern.create(1024, 768)
    patterns = frames[2:]
    white, black = frames[0].astype(int), frames[1].astype(int)
    lit = (white - black) > 40
    H, W = white.shape
    ok = np.zeros((H, W), bool)
    proj = np.zeros((H, W, 2), int)
    for y, x in zip(*np.nonzero(lit), strict=True):
        err, p = gp.getProjPixel(patterns, int(x), int(y))
        if not err:
            ok[y, x] = True
            proj[y, x] = p
    return lit, ok, proj


def test_gray_decoder_matches_opencv_on_real_capture():
    capture = read_frame_folder(CAPTURE, "opencv-graycode", (1024, 768))
    frames = capture.frames
    assert len(frames) == 42 and frames[0].shape == (1024, 1280)
    lit, cv_ok, cv_proj = _opencv_decode(frames)
    corr = GrayCode(1024, 768, subpixel=False).decode(frames)
    ours = corr.mask & lit
    # At least as many lit pixels decoded as OpenCV at its defaults ...
    assert ours.sum() >= cv_ok.sum()
    both = ours & cv_ok
    agree = (corr.u[both] == cv_proj[both][:, 0]) & (corr.v[both] == cv_proj[both][:, 1])
    print(
        f"\nlit {lit.sum()}, OpenCV decodes {cv_ok.sum()}, slscan {ours.sum()}, "
        f"both {both.sum()}, agree {agree.mean():.4%}"
    )
    # ... and the same projector pixel on >= 99.5 % of those both decode.
    assert agree.mean() >= 0.995
    # Sub-pixel decoding rounds to the same pixel almost everywhere.
    sub = GrayCode(1024, 768).decode(frames)
    same = np.abs(sub.u[both] - corr.u[both]) <= 1
    assert same.mean() >= 0.99


def test_layout_errors(tmp_path):
    with pytest.raises(
        CaptureError, match="needs 42 patterns \\+ white \\+ black = 44 images, found 42"
    ):
        read_frame_folder(CAPTURE, "opencv-graycode", (1280, 800))
    with pytest.raises(CaptureError, match="unknown layout"):
        read_frame_folder(CAPTURE, "zebra", (1024, 768))
