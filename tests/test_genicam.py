"""GenICam through harvesters, against the simulated GenTL producer the `genicam` package
ships (viky.cti: three free-running 400×400 RGBa8 cameras without trigger or exposure
features)."""

from __future__ import annotations

import json
import os
import signal
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

genicam = pytest.importorskip("genicam", reason="pip install 'slscan[genicam]'")
pytest.importorskip("harvesters", reason="pip install 'slscan[genicam]'")
VIKY = Path(genicam.__file__).parent / "viky.cti"
if not VIKY.is_file():
    pytest.skip("this genicam wheel has no simulated producer", allow_module_level=True)


def test_genicam_camera_streams_fresh_frames():
    from slscan.acquisition.genicam import GenICamCamera, list_genicam

    assert len(list_genicam(str(VIKY))) == 3
    cam = GenICamCamera(0, str(VIKY))
    try:
        assert cam.size == (400, 400) and not cam.triggered
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            assert cam.configure(exposure=0.01) == {"exposure": None}
        assert "no ExposureTime" in str(caught[0].message)
        frames = [cam.read(2.0) for _ in range(3)]
        assert all(f.image.shape == (400, 400) and f.image.dtype == np.uint8 for f in frames)
        seq = [f.sequence for f in frames]
        assert seq == sorted(seq) and len(set(seq)) == 3
        cam.flush()
        after = cam.read(2.0)
        assert after.sequence > seq[-1] and after.received > frames[-1].received
    finally:
        cam.close()


def test_capture_command_with_a_genicam_camera(tmp_path, capsys):
    from slscan.pipeline.cli import main

    out = tmp_path / "cap"
    args = [
        "capture",
        "--projector",
        "none",
        "--projector-size",
        "320x200",
        "--codec",
        "gray",
        "--axes",
        "columns",
        "--no-verify",
        "--settle",
        "0",
        "--out",
        str(out),
    ]
    assert main([*args, "--camera", f"genicam:0@{VIKY}"]) == 0
    manifest = json.loads((out / "capture.json").read_text())
    assert manifest["complete"] and len(manifest["frames"]) == 20
    seqs = [f["acquisition"]["sequence"] for f in manifest["frames"]]
    assert seqs == sorted(seqs) and len(set(seqs)) == 20  # a new frame for every pattern
    capsys.readouterr()
    assert main([*args, "--camera", f"genicam:9@{VIKY}", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(
        "slscan: error: no GenICam camera 9: the producers see"
    )


def test_ctrl_c_still_interrupts_with_a_genicam_camera_open():
    """harvesters' image acquirer installs a SIGINT handler of its own (it destroys the
    acquirer and never gives Ctrl-C back); the camera keeps the process's handler, so Ctrl-C
    raises KeyboardInterrupt with the camera open and after it is closed."""
    from slscan.acquisition.genicam import GenICamCamera

    before = signal.getsignal(signal.SIGINT)
    cam = GenICamCamera(0, str(VIKY))
    try:
        assert signal.getsignal(signal.SIGINT) is before
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(500):  # (each pass lets Python run the handler)
                time.sleep(0.01)
        assert cam.read(2.0).image.shape == (400, 400)  # the camera is still there
    finally:
        cam.close()
    assert signal.getsignal(signal.SIGINT) is before
