"""A real X server with two monitors for the projector-window tests: Xorg's dummy driver,
monitor 0 1920×1080 at +0+0 and monitor 1 1280×800 at +1920+0 (``shared/notes/acquisition.md``),
on a free display number; screenshots with ``xwd``."""

from __future__ import annotations

import os
import shutil
import struct
import subprocess
import time
from pathlib import Path

import numpy as np

XORG_CONF = """
Section "Device"
  Identifier "dummy"
  Driver "dummy"
  VideoRam 256000
EndSection
Section "Monitor"
  Identifier "monitor"
  HorizSync 5.0-1000.0
  VertRefresh 5.0-200.0
  Modeline "1920x1080" 148.50 1920 2008 2052 2200 1080 1084 1089 1125 +hsync +vsync
  Modeline "1280x800" 83.50 1280 1352 1480 1680 800 803 809 831 -hsync +vsync
EndSection
Section "Screen"
  Identifier "screen"
  Device "dummy"
  Monitor "monitor"
  DefaultDepth 24
  SubSection "Display"
    Depth 24
    Virtual 3200 1080
  EndSubSection
EndSection
"""
MODE_1280x800 = "83.50 1280 1352 1480 1680 800 803 809 831 -hsync +vsync".split()
TOOLS = ("Xorg", "xrandr", "xwd")


def missing_tools() -> list[str]:
    return [t for t in TOOLS if shutil.which(t) is None]


def free_display() -> int:
    for n in range(60, 200):
        if not Path(f"/tmp/.X11-unix/X{n}").exists() and not Path(f"/tmp/.X{n}-lock").exists():
            return n
    raise RuntimeError("no free X display number")


class XServer:
    """Xorg on ``:N`` with two monitors; ``start_window_manager`` adds openbox once."""

    def __init__(self, folder: Path) -> None:
        self.number = free_display()
        self.display = f":{self.number}"
        conf = folder / "xorg.conf"
        conf.write_text(XORG_CONF)
        self.log = folder / "xorg.log"
        self.proc = subprocess.Popen(
            [
                "Xorg",
                self.display,
                "-noreset",
                "-nolisten",
                "tcp",
                "-config",
                str(conf),
                "-logfile",
                str(self.log),
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        self.wm: subprocess.Popen | None = None
        end = time.monotonic() + 15
        while self._xrandr("--query").returncode != 0:
            if self.proc.poll() is not None or time.monotonic() > end:
                self.stop()
                raise RuntimeError(f"Xorg did not start (see {self.log})")
            time.sleep(0.1)
        steps = (
            ["--output", "DUMMY0", "--mode", "1920x1080"],
            ["--newmode", "slscan1280x800", *MODE_1280x800],
            ["--addmode", "DUMMY1", "slscan1280x800"],
            ["--output", "DUMMY1", "--mode", "slscan1280x800", "--right-of", "DUMMY0"],
        )
        for args in steps:
            done = self._xrandr(*args)
            if done.returncode != 0:
                self.stop()
                raise RuntimeError(f"xrandr {' '.join(args)} failed: {done.stderr.strip()}")
        # One more full query: SDL (which reads the lighter "current" resources) sees the
        # second monitor only after a client made the server probe its outputs again.
        self._xrandr("--query")

    def _xrandr(self, *args: str) -> subprocess.CompletedProcess:
        return subprocess.run(
            ["xrandr", "-display", self.display, *args], capture_output=True, text=True
        )

    def start_window_manager(self) -> bool:
        if self.wm is None:
            if shutil.which("openbox") is None:
                return False
            env = {**os.environ, "DISPLAY": self.display}
            self.wm = subprocess.Popen(
                ["openbox"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
            )
            time.sleep(1.0)  # until it manages the screen
        return True

    def screenshot(self) -> np.ndarray:
        """The whole desktop as ``H×W×3`` uint8 RGB (``xwd -root``)."""
        data = subprocess.run(
            ["xwd", "-root", "-silent", "-display", self.display],
            check=True,
            capture_output=True,
        ).stdout
        hdr = struct.unpack(">25I", data[:100])
        header_size, width, height = hdr[0], hdr[4], hdr[5]
        byte_order, bits, stride, colours = hdr[7], hdr[11], hdr[12], hdr[19]
        b = bits // 8
        px = np.frombuffer(data, np.uint8, count=stride * height, offset=header_size + 12 * colours)
        px = px.reshape(height, stride)[:, : width * b].reshape(height, width, b)
        return px[..., [2, 1, 0]] if byte_order == 0 else px[..., [b - 3, b - 2, b - 1]]

    def stop(self) -> None:
        for proc in (self.wm, self.proc):
            if proc is not None and proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(5)
                except subprocess.TimeoutExpired:
                    proc.kill()


class ScreenCamera:
    """A camera that sees one monitor as it is (a screenshot of it per frame, grey): the
    projector window's output checked through the whole capture session."""

    def __init__(self, server: XServer, x: int, y: int, width: int, height: int) -> None:
        self.server = server
        self.box = (x, y, width, height)
        self._seq = 0

    @property
    def size(self) -> tuple[int, int]:
        return self.box[2], self.box[3]

    @property
    def triggered(self) -> bool:
        return True

    @property
    def frame_period(self) -> float:
        return 0.05

    def configure(self, exposure=None, gain=None) -> dict:
        return {}

    def flush(self) -> None:
        pass

    def trigger(self) -> None:
        pass

    def read(self, timeout: float):
        from slscan.acquisition.devices import Frame

        x, y, w, h = self.box
        t = time.monotonic()
        shot = self.server.screenshot()[y : y + h, x : x + w]
        self._seq += 1
        return Frame(np.ascontiguousarray(shot[..., 1]), self._seq, t, None, time.monotonic())

    def close(self) -> None:
        pass
