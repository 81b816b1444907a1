"""PNG pictures of captures and results: decoded maps, depth maps, error maps."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from ..errors import SlscanError
from ..whole_file import whole_file

_INVALID = (40, 40, 40)  # BGR grey for invalid pixels


def write_png(path: str | Path, image: np.ndarray) -> None:
    """Write a BGR (or grey) image as PNG, whole or not at all
    (:func:`~slscan.whole_file.whole_file`): an interrupted run leaves the previous picture,
    never half of one."""
    path = Path(path)
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise SlscanError(f"{path}: the picture could not be encoded as PNG")
    with whole_file(path) as tmp:
        tmp.write_bytes(buf.tobytes())


def _label(img: np.ndarray, text: str) -> np.ndarray:
    out = img.copy()
    scale = max(0.4, img.shape[1] / 1600)
    thick = max(1, round(scale * 2))
    cv2.putText(
        out,
        text,
        (8, int(24 * scale) + 6),
        cv2.FONT_HERSHEY_SIMPLEX,
        scale,
        (0, 0, 0),
        thick + 2,
        cv2.LINE_AA,
    )
    cv2.putText(
        out,
        text,
        (8, int(24 * scale) + 6),
        cv2.FONT_HERSHEY_SIMPLEX,
        scale,
        (255, 255, 255),
        thick,
        cv2.LINE_AA,
    )
    return out


def _colorbar(height: int, lo: float, hi: float, unit: str, cmap: int) -> np.ndarray:
    bar_w = 90
    ramp = np.linspace(255, 0, height).astype(np.uint8)[:, None].repeat(20, axis=1)
    bar = cv2.applyColorMap(ramp, cmap)
    canvas = np.full((height, bar_w, 3), 255, np.uint8)
    canvas[:, 4:24] = bar
    for frac, value in ((0.0, hi), (0.5, (lo + hi) / 2), (1.0, lo)):
        y = int(np.clip(frac * (height - 1), 12, height - 4))
        cv2.putText(
            canvas,
            f"{value:.3g}",
            (28, y),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.4,
            (0, 0, 0),
            1,
            cv2.LINE_AA,
        )
    cv2.putText(
        canvas,
        unit,
        (28, height // 2 + 18),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.4,
        (0, 0, 0),
        1,
        cv2.LINE_AA,
    )
    return canvas


def colorize(
    values: np.ndarray, mask: np.ndarray, lo: float, hi: float, cmap: int = cv2.COLORMAP_TURBO
) -> np.ndarray:
    """BGR image of ``values`` mapped from [lo, hi] through an OpenCV colour map."""
    scaled = np.clip((np.nan_to_num(values) - lo) / max(hi - lo, 1e-12), 0, 1)
    img = cv2.applyColorMap((scaled * 255).astype(np.uint8), cmap)
    img[~mask] = _INVALID
    return img


def save_map(
    path: str | Path,
    values: np.ndarray,
    mask: np.ndarray,
    title: str,
    unit: str,
    lo: float | None = None,
    hi: float | None = None,
    cmap: int = cv2.COLORMAP_TURBO,
) -> None:
    """Write a colour-mapped scalar map with a title and a colour bar as PNG."""
    valid = mask & np.isfinite(values)
    if lo is None or hi is None:
        data = values[valid]
        lo_, hi_ = np.percentile(data, [1, 99]) if data.size else (0.0, 1.0)
        lo = lo_ if lo is None else lo
        hi = hi_ if hi is None else hi
    img = _label(colorize(values, valid, lo, hi, cmap), title)
    bar = _colorbar(img.shape[0], lo, hi, unit, cmap)
    write_png(path, np.hstack([img, bar]))


def save_montage(
    path: str | Path,
    frames: Sequence[np.ndarray],
    names: Sequence[str],
    columns: int = 4,
    width: int = 320,
) -> None:
    """Write a grid of (downscaled, labelled) camera frames as PNG."""
    tiles = []
    for frame, name in zip(frames, names, strict=True):
        f = np.asarray(frame)
        if f.dtype == np.uint16:
            f = (f >> 8).astype(np.uint8)
        elif f.dtype != np.uint8:
            f = np.clip(f * 255, 0, 255).astype(np.uint8)
        if f.ndim == 2:
            f = cv2.cvtColor(f, cv2.COLOR_GRAY2BGR)
        h = round(f.shape[0] * width / f.shape[1])
        tiles.append(_label(cv2.resize(f, (width, h), interpolation=cv2.INTER_AREA), name))
    while len(tiles) % columns:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.hstack(tiles[i : i + columns]) for i in range(0, len(tiles), columns)]
    write_png(path, np.vstack(rows))


def save_row(path: str | Path, images: Sequence[str | Path], width: int = 420) -> None:
    """Write PNG files side by side, each scaled to ``width`` pixels wide (same height)."""
    tiles = []
    for p in images:
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        h = round(img.shape[0] * width / img.shape[1])
        tiles.append(cv2.resize(img, (width, h), interpolation=cv2.INTER_AREA))
    height = max(t.shape[0] for t in tiles)
    tiles = [
        cv2.copyMakeBorder(
            t, 0, height - t.shape[0], 0, 4, cv2.BORDER_CONSTANT, value=(255, 255, 255)
        )
        for t in tiles
    ]
    write_png(path, np.hstack(tiles))
