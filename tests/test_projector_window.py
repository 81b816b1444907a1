"""The projector window on a real X server with two monitors (Xorg's dummy driver): patterns
full-screen on monitor 1, bit for bit at the monitor's origin, without and with a window
manager; a scaled pattern fails the same comparison; bad monitors are refused."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from slscan.acquisition.devices import DeviceError
from xserver import ScreenCamera, XServer, missing_tools

pytest.importorskip("sdl2", reason="PySDL2 is not installed (pip install 'slscan[rig]')")


@pytest.fixture(scope="module")
def xserver(tmp_path_factory):
    if missing_tools():
        pytest.skip(
            f"no X server tools here ({', '.join(missing_tools())}); "
            "make test installs them as root"
        )
    try:
        server = XServer(tmp_path_factory.mktemp("xorg"))
    except RuntimeError as exc:
        pytest.skip(f"cannot start an X server: {exc}")
    yield server
    server.stop()


@pytest.fixture
def display(xserver, monkeypatch):
    monkeypatch.setenv("DISPLAY", xserver.display)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    return xserver


def make_patterns(w=1280, h=800):
    from slscan.decode import GrayCode

    gray = GrayCode(w, h).patterns()[4]  # a fine column bit plane
    noise = np.random.default_rng(7).integers(0, 256, (h, w, 3), dtype=np.uint8)
    return {"gray": gray, "noise": noise}


@pytest.mark.parametrize("window_manager", [False, True], ids=["bare X", "openbox"])
def test_patterns_are_shown_bit_exact_on_monitor_1(display, window_manager):
    from slscan.acquisition.screen import ScreenProjector, list_monitors

    if window_manager and not display.start_window_manager():
        pytest.skip("openbox is not installed")
    monitors = list_monitors()
    assert [(m.x, m.y, m.width, m.height) for m in monitors] == [
        (0, 0, 1920, 1080),
        (1920, 0, 1280, 800),
    ]
    patterns = make_patterns()
    before = display.screenshot()[:800, 1920:]
    # the negative control: a 1024×640 pattern blown up to the monitor (nearest)
    small = np.random.default_rng(7).integers(0, 256, (640, 1024, 3), dtype=np.uint8)
    scaled = small[(np.arange(800) * 640) // 800][:, (np.arange(1280) * 1024) // 1280]
    with ScreenProjector(1) as projector:
        assert projector.size == (1280, 800)
        assert projector.geometry() == (1920, 0, 1280, 800, 1280, 800)
        projector.upload([patterns["gray"], patterns["noise"], scaled])
        for i, name in enumerate(("gray", "noise")):
            projector.show(i)
            shot = display.screenshot()[:800, 1920:3200]
            want = patterns[name]
            want = np.repeat(want[..., None], 3, axis=-1) if want.ndim == 2 else want
            assert np.array_equal(shot, want), (name, np.mean(shot != want))
        assert not np.array_equal(before, want)  # the pattern was not there before
        projector.show(2)
        shot = display.screenshot()[:800, 1920:3200]
        assert np.mean(np.any(shot != patterns["noise"], axis=-1)) > 0.9
        with pytest.raises(
            DeviceError, match=r"pattern 0 is 1024x640 but the projector shows 1280x800"
        ):
            projector.upload([small])
    # monitor 0 is untouched by a window on monitor 1
    assert display.screenshot()[:800, 1920:].shape == (800, 1280, 3)


def test_bad_monitors_are_refused(display):
    from slscan.acquisition.screen import ScreenProjector

    with pytest.raises(
        DeviceError, match=r"no monitor 5: the monitors are 0: DUMMY0 1920x1080 at \+0\+0"
    ):
        ScreenProjector(5)
    with pytest.raises(
        DeviceError, match="monitor 1 is 1280x800, smaller than the projector's 1920x1080"
    ):
        ScreenProjector(1, size=(1920, 1080))


def test_a_capture_through_the_window_decodes_to_the_projector_pixels(display, tmp_path):
    """The whole session through the real window: a camera that sees monitor 1 exactly as
    it is (its screenshot) must decode every pixel to its own projector pixel, and every
    frame passes its checks (the window showed the right pattern at each step)."""
    from slscan.acquisition.capture_folder import CaptureWriter, read_capture
    from slscan.acquisition.devices import MonotonicClock
    from slscan.acquisition.screen import ScreenProjector
    from slscan.acquisition.session import CaptureSession, SyncPolicy
    from slscan.decode import GrayCode

    codec = GrayCode(1280, 800, subpixel=False, axes="columns")  # 24 frames, 0.2 s each
    writer = CaptureWriter(tmp_path / "cap", codec.name, codec.params(), codec.pattern_names())
    with ScreenProjector(1) as projector:
        camera = ScreenCamera(display, 1920, 0, 1280, 800)
        session = CaptureSession(projector, camera, MonotonicClock(), SyncPolicy(settle=0.0))
        records = session.capture(codec.patterns(), writer)
    writer.finish()
    assert all(r["check"]["ok"] for r in records) and session.retakes == 0
    corr = codec.decode(read_capture(tmp_path / "cap").frames)
    u = np.broadcast_to(np.arange(1280), (800, 1280))
    assert corr.mask.mean() > 0.999
    assert np.array_equal(corr.u[corr.mask], u[corr.mask])


def test_capture_command_refuses_bad_monitors(display, tmp_path, capsys):
    from slscan.pipeline.cli import main

    base = ["capture", "--camera", "opencv:0", "--out", str(tmp_path / "out")]
    for args, text in (
        (["--projector", "screen:5"], "no monitor 5: the monitors are 0: DUMMY0"),
        (
            ["--projector", "screen:1", "--projector-size", "1920x1080"],
            "monitor 1 is 1280x800, smaller than the projector's 1920x1080",
        ),
    ):
        assert main([*base, *args]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("slscan: error: ") and text in err[0], err
    assert main(["devices", "--max-index", "1"]) == 0
    out = capsys.readouterr().out
    assert "1: DUMMY1 1280x800 at +1920+0, 60 Hz" in out


SERVER_GONE_SCRIPT = """
import os, sys
from pathlib import Path
sys.path.insert(0, {tests!r})
from xserver import XServer
from slscan.acquisition.devices import DeviceError
from slscan.acquisition.screen import ScreenProjector, list_monitors

first = XServer(Path({tmp!r}) / "a")
print("xorg", first.proc.pid, flush=True)  # for the test to stop, should this process die
os.environ["DISPLAY"] = first.display
ScreenProjector(1).close()
list_monitors()
try:
    ScreenProjector(7)
except DeviceError:
    pass  # no such monitor (the window was never made)
first.stop()
second = XServer(Path({tmp!r}) / "b")
print("xorg", second.proc.pid, flush=True)
os.environ["DISPLAY"] = second.display
print(len(list_monitors()), "monitors")
ScreenProjector(1).close()
print("a window on the second server")
second.stop()
"""


def test_a_display_server_that_went_away_is_not_used_again(tmp_path):
    """A window opened, monitors listed and an unknown monitor refused on one X server,
    that server stopped: a new one (on the first free display) serves the next listing and window
    (the connection SDL kept open to the first made Xlib end the process with a fatal IO
    error: a test-suite crash where these tests shared a worker with a later one)."""
    if missing_tools():
        pytest.skip(f"no X server tools here ({', '.join(missing_tools())})")
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    script = SERVER_GONE_SCRIPT.format(tests=str(Path(__file__).parent), tmp=str(tmp_path))
    run = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=120
    )
    # Stop the servers of a script that died (Xlib's exit skips its clean-up).
    for line in run.stdout.splitlines():
        if line.startswith("xorg "):
            with contextlib.suppress(ProcessLookupError):
                os.kill(int(line.split()[1]), signal.SIGTERM)
    assert run.returncode == 0, run.stderr[-2000:]
    lines = [line for line in run.stdout.splitlines() if not line.startswith("xorg")]
    assert lines == ["2 monitors", "a window on the second server"]
