"""The projector as a full-screen window on a chosen monitor, through SDL2 (PySDL2).

Patterns are uploaded once as textures and drawn 1:1 in projector pixels with nearest
filtering; each is presented with vsync (``show`` returns after the buffer swap), the mouse
cursor hidden and the gamma ramp left as it is. SDL was chosen because it put an exact
full-screen window on a non-primary monitor with and without a window manager where pyglet
and GLFW landed on the primary one (``shared/notes/acquisition.md``).

Install with ``pip install 'slscan[rig]'`` (PySDL2 and its SDL2 binaries).
"""

from __future__ import annotations

import ctypes
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .devices import Clock, DeviceError, MonotonicClock, check_patterns


@dataclass(frozen=True)
class Monitor:
    """One monitor of the desktop: SDL's display ``index``, position and size in desktop
    pixels, refresh rate (Hz, 0 when unknown)."""

    index: int
    name: str
    x: int
    y: int
    width: int
    height: int
    refresh_hz: float

    def describe(self) -> str:
        rate = f"{self.refresh_hz:g} Hz" if self.refresh_hz else "refresh unknown"
        return f"{self.index}: {self.name} {self.width}x{self.height} at +{self.x}+{self.y}, {rate}"


def _sdl():
    try:
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "Using SDL2 binaries from pysdl2-dll"
            import sdl2
    except ImportError:
        raise DeviceError("the projector window needs PySDL2: pip install 'slscan[rig]'") from None
    return sdl2


def _init_video(sdl2) -> None:
    """Open SDL's video subsystem: a connection to the display named now (DISPLAY). SDL
    counts these; each call is balanced by ``SDL_QuitSubSystem``, so that no connection
    outlives its use: one left open to a display server that later goes away makes Xlib end
    the process at the next call (a fatal IO error), and a later DISPLAY would be ignored."""
    sdl2.SDL_SetHint(sdl2.SDL_HINT_VIDEO_MINIMIZE_ON_FOCUS_LOSS, b"0")
    sdl2.SDL_SetHint(sdl2.SDL_HINT_RENDER_SCALE_QUALITY, b"nearest")
    if sdl2.SDL_InitSubSystem(sdl2.SDL_INIT_VIDEO) != 0:
        reason = sdl2.SDL_GetError().decode(errors="replace")
        raise DeviceError(
            f"cannot open the display ({reason or 'no reason given'}): is a display server "
            "running, and DISPLAY (or WAYLAND_DISPLAY) set?"
        )


def list_monitors() -> list[Monitor]:
    """The monitors SDL sees, in its order (the index ``screen:N`` names)."""
    sdl2 = _sdl()
    _init_video(sdl2)
    try:
        return _monitors(sdl2)
    finally:
        sdl2.SDL_QuitSubSystem(sdl2.SDL_INIT_VIDEO)


def _monitors(sdl2) -> list[Monitor]:
    monitors = []
    for i in range(sdl2.SDL_GetNumVideoDisplays()):
        r = sdl2.SDL_Rect()
        sdl2.SDL_GetDisplayBounds(i, ctypes.byref(r))
        mode = sdl2.SDL_DisplayMode()
        rate = 0.0
        if sdl2.SDL_GetCurrentDisplayMode(i, ctypes.byref(mode)) == 0:
            rate = float(mode.refresh_rate)
        name = (sdl2.SDL_GetDisplayName(i) or b"?").decode(errors="replace")
        monitors.append(Monitor(i, name, r.x, r.y, r.w, r.h, rate))
    return monitors


class ScreenProjector:
    """A borderless full-screen window covering monitor ``monitor``.

    Args:
        monitor: SDL display index (see :func:`list_monitors`).
        size: the projector's resolution (width, height); default: the monitor's. A monitor
            smaller than it is refused; a larger one shows the patterns at its top-left
            corner, 1:1 (set the monitor's mode to the projector's native resolution).
        clock: the session's clock (``show`` returns its time after the swap).
        geometry_timeout: seconds to wait for the window to cover the monitor exactly (a
            window manager may move or resize it at first).

    Raises:
        DeviceError: no display, an unknown monitor, a monitor smaller than ``size``, or a
            window whose position or size never matches the monitor.
    """

    def __init__(
        self,
        monitor: int,
        size: tuple[int, int] | None = None,
        clock: Clock | None = None,
        geometry_timeout: float = 5.0,
    ) -> None:
        self._sdl2 = sdl2 = _sdl()
        _init_video(sdl2)  # held until close()
        try:
            self._open(monitor, size, clock, geometry_timeout)
        except BaseException:
            self.close()
            raise

    def _open(
        self,
        monitor: int,
        size: tuple[int, int] | None,
        clock: Clock | None,
        geometry_timeout: float,
    ) -> None:
        sdl2 = self._sdl2
        monitors = _monitors(sdl2)
        if not 0 <= monitor < len(monitors):
            known = "; ".join(m.describe() for m in monitors) or "none"
            raise DeviceError(f"no monitor {monitor}: the monitors are {known}")
        self.monitor = m = monitors[monitor]
        width, height = size if size is not None else (m.width, m.height)
        if m.width < width or m.height < height:
            raise DeviceError(
                f"monitor {monitor} is {m.width}x{m.height}, smaller than the projector's "
                f"{width}x{height}: patterns must be shown 1:1 (choose the projector's monitor, "
                "or set its mode to the projector's native resolution)"
            )
        self._size = (int(width), int(height))
        self._refresh = m.refresh_hz or 60.0
        self.clock = clock or MonotonicClock()
        flags = sdl2.SDL_WINDOW_BORDERLESS | sdl2.SDL_WINDOW_SHOWN
        self._window = sdl2.SDL_CreateWindow(
            b"slscan projector", m.x, m.y, m.width, m.height, flags
        )
        if not self._window:
            raise DeviceError(f"cannot open a window: {sdl2.SDL_GetError().decode()}")
        self._renderer = sdl2.SDL_CreateRenderer(
            self._window, -1, sdl2.SDL_RENDERER_ACCELERATED | sdl2.SDL_RENDERER_PRESENTVSYNC
        ) or sdl2.SDL_CreateRenderer(self._window, -1, sdl2.SDL_RENDERER_PRESENTVSYNC)
        if not self._renderer:
            raise DeviceError(f"cannot draw in the window: {sdl2.SDL_GetError().decode()}")
        sdl2.SDL_ShowCursor(sdl2.SDL_DISABLE)
        self._textures: list = []
        self._black()
        self._wait_for_geometry(geometry_timeout)

    # ------------------------------------------------------------------ Projector protocol
    @property
    def size(self) -> tuple[int, int]:
        return self._size

    @property
    def refresh_hz(self) -> float:
        return self._refresh

    def upload(self, patterns: Sequence[np.ndarray]) -> None:
        """Each pattern (``H×W`` grey or ``H×W×3`` RGB, uint8/uint16/float in [0, 1]) as
        one texture; exactly the projector's size."""
        check_patterns(patterns, self._size)
        sdl2 = self._sdl2
        self._free_textures()
        w, h = self._size
        for p in patterns:
            rgb = np.ascontiguousarray(_to_rgb8(p))
            tex = sdl2.SDL_CreateTexture(
                self._renderer, sdl2.SDL_PIXELFORMAT_RGB24, sdl2.SDL_TEXTUREACCESS_STATIC, w, h
            )
            if not tex:
                raise DeviceError(f"cannot upload a pattern: {sdl2.SDL_GetError().decode()}")
            sdl2.SDL_SetTextureBlendMode(tex, sdl2.SDL_BLENDMODE_NONE)
            sdl2.SDL_UpdateTexture(tex, None, rgb.ctypes.data_as(ctypes.c_void_p), w * 3)
            self._textures.append(tex)

    def show(self, index: int) -> float:
        sdl2 = self._sdl2
        if not 0 <= index < len(self._textures):
            raise DeviceError(f"no uploaded pattern {index}")
        w, h = self._size
        self._pump()
        sdl2.SDL_SetRenderDrawColor(self._renderer, 0, 0, 0, 255)
        sdl2.SDL_RenderClear(self._renderer)
        dst = sdl2.SDL_Rect(0, 0, w, h)
        sdl2.SDL_RenderCopy(self._renderer, self._textures[index], None, ctypes.byref(dst))
        sdl2.SDL_RenderPresent(self._renderer)  # returns after the swap (vsync)
        return self.clock.now()

    def close(self) -> None:
        """Close the window and this projector's connection to the display (once)."""
        sdl2 = self._sdl2
        if getattr(self, "_closed", False):
            return
        self._closed = True
        self._free_textures()
        if getattr(self, "_renderer", None):
            sdl2.SDL_DestroyRenderer(self._renderer)
            self._renderer = None
        if getattr(self, "_window", None):
            sdl2.SDL_DestroyWindow(self._window)
            self._window = None
        sdl2.SDL_ShowCursor(sdl2.SDL_ENABLE)
        sdl2.SDL_QuitSubSystem(sdl2.SDL_INIT_VIDEO)

    def __enter__(self) -> ScreenProjector:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ internals
    def geometry(self) -> tuple[int, int, int, int, int, int]:
        """The window's (x, y, width, height) and its drawable (width, height)."""
        sdl2 = self._sdl2
        x, y, w, h = ctypes.c_int(), ctypes.c_int(), ctypes.c_int(), ctypes.c_int()
        ow, oh = ctypes.c_int(), ctypes.c_int()
        sdl2.SDL_GetWindowPosition(self._window, ctypes.byref(x), ctypes.byref(y))
        sdl2.SDL_GetWindowSize(self._window, ctypes.byref(w), ctypes.byref(h))
        sdl2.SDL_GetRendererOutputSize(self._renderer, ctypes.byref(ow), ctypes.byref(oh))
        return x.value, y.value, w.value, h.value, ow.value, oh.value

    def _wait_for_geometry(self, timeout: float) -> None:
        """Until the window, and its drawable (HiDPI scaling would differ), cover the
        monitor exactly: right after creation a window manager reports passing geometry."""
        m = self.monitor
        want = (m.x, m.y, m.width, m.height, m.width, m.height)
        clock = MonotonicClock()
        end = clock.now() + timeout
        got = self.geometry()
        while got != want:
            if clock.now() > end:
                self.close()
                raise DeviceError(
                    f"the projector window never covered monitor {m.index} exactly (it is "
                    f"{got[2]}x{got[3]} at +{got[0]}+{got[1]}, drawable {got[4]}x{got[5]}; the "
                    f"monitor is {m.width}x{m.height} at +{m.x}+{m.y}): is the desktop scaled, "
                    "or a window manager keeping it elsewhere?"
                )
            self._pump()
            self._black()
            clock.sleep_until(clock.now() + 0.02)
            got = self.geometry()
        for _ in range(3):  # a few more presents, so the first pattern is not the first frame
            self._black()

    def _black(self) -> None:
        sdl2 = self._sdl2
        sdl2.SDL_SetRenderDrawColor(self._renderer, 0, 0, 0, 255)
        sdl2.SDL_RenderClear(self._renderer)
        sdl2.SDL_RenderPresent(self._renderer)

    def _pump(self) -> None:
        """Handle window events; SDL turns SIGINT/SIGTERM into a quit event."""
        sdl2 = self._sdl2
        event = sdl2.SDL_Event()
        while sdl2.SDL_PollEvent(ctypes.byref(event)):
            if event.type == sdl2.SDL_QUIT:
                raise KeyboardInterrupt

    def _free_textures(self) -> None:
        for tex in getattr(self, "_textures", []):
            self._sdl2.SDL_DestroyTexture(tex)
        self._textures = []


def _to_rgb8(pattern: np.ndarray) -> np.ndarray:
    """A pattern as ``H×W×3`` uint8 (a display takes 8 bits per channel)."""
    p = np.asarray(pattern)
    if p.dtype == np.uint16:
        p = (p >> 8).astype(np.uint8)
    elif p.dtype != np.uint8:
        p = np.clip(np.rint(np.asarray(p, np.float64) * 255), 0, 255).astype(np.uint8)
    if p.ndim == 2:
        p = np.repeat(p[..., None], 3, axis=-1)
    return p
