"""Calibration targets: chessboards and ChArUco boards.

A board is named on the command line as

* ``chess:COLSxROWS:SQUARE`` — a chessboard with ``COLS×ROWS`` *inner* corners (OpenCV's
  ``patternSize``) and squares of ``SQUARE`` mm, found by OpenCV's sector-based detector
  (``findChessboardCornersSB``); the whole board must be seen.
* ``charuco:COLSxROWS:SQUARE:MARKER[:DICT]`` — a ChArUco board of ``COLS×ROWS`` *squares*
  (OpenCV's convention), squares of ``SQUARE`` mm with ArUco markers of ``MARKER`` mm from the
  dictionary ``DICT`` (default ``4X4_50``); partial views are allowed.

Object points lie in the board plane ``z = 0`` in mm, first inner corner at the origin.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import SlscanError


class BoardError(SlscanError):
    """A malformed board description."""


@dataclass(frozen=True)
class Detection:
    """Corners of a board found in one image.

    Attributes:
        ids: indices of the detected corners into :meth:`Board.object_points`, shape (N,).
        pixels: their sub-pixel image positions (x, y), shape (N, 2) float64.
    """

    ids: np.ndarray
    pixels: np.ndarray

    @property
    def count(self) -> int:
        return len(self.ids)


@dataclass(frozen=True)
class Board:
    """A planar calibration target.

    Attributes:
        kind: ``chess`` or ``charuco``.
        cols, rows: inner corners (chess) or squares (charuco) along x and y.
        square: square side, mm.
        marker: ArUco marker side, mm (charuco only).
        dictionary: ArUco dictionary name without the ``DICT_`` prefix (charuco only).
    """

    kind: str
    cols: int
    rows: int
    square: float
    marker: float = 0.0
    dictionary: str = "4X4_50"

    @classmethod
    def parse(cls, text: str) -> Board:
        """Read ``chess:9x7:25`` or ``charuco:11x8:15:11[:4X4_50]``."""
        parts = text.strip().split(":")
        kind = parts[0].lower()
        usage = "use chess:COLSxROWS:SQUARE_MM or charuco:COLSxROWS:SQUARE_MM:MARKER_MM[:DICT]"
        if kind not in ("chess", "charuco"):
            raise BoardError(f"unknown board type {parts[0]!r} in {text!r}: {usage}")
        expected = (3,) if kind == "chess" else (4, 5)
        if len(parts) not in expected:
            raise BoardError(f"malformed board {text!r}: {usage}")
        m = re.fullmatch(r"(\d+)[xX](\d+)", parts[1])
        if m is None:
            raise BoardError(f"malformed board size {parts[1]!r} in {text!r}: {usage}")
        cols, rows = int(m.group(1)), int(m.group(2))
        try:
            square = float(parts[2])
            marker = float(parts[3]) if kind == "charuco" else 0.0
        except ValueError:
            raise BoardError(f"malformed board dimensions in {text!r}: {usage}") from None
        dictionary = parts[4].upper() if len(parts) == 5 else "4X4_50"
        return cls(kind, cols, rows, square, marker, dictionary)

    def __post_init__(self) -> None:
        least = 2 if self.kind == "chess" else 3
        if self.cols < least or self.rows < least:
            raise BoardError(f"a {self.kind} board needs at least {least}x{least}, got {self}")
        if self.kind == "chess" and self.cols == self.rows:
            # A square chessboard's corner order is ambiguous by 90°: views would disagree.
            raise BoardError("a chessboard needs different corner counts along x and y")
        if self.square <= 0:
            raise BoardError("the square size must be > 0 mm")
        if self.kind == "charuco":
            if not 0 < self.marker < self.square:
                raise BoardError("the ArUco marker must be smaller than the square")
            if not hasattr(cv2.aruco, f"DICT_{self.dictionary}"):
                raise BoardError(f"unknown ArUco dictionary {self.dictionary!r} (e.g. 4X4_50)")
            if self._charuco().getChessboardCorners().shape[0] == 0:
                raise BoardError("the ChArUco board has no inner corners")

    def __str__(self) -> str:
        if self.kind == "chess":
            return f"chess:{self.cols}x{self.rows}:{self.square:g}"
        return f"charuco:{self.cols}x{self.rows}:{self.square:g}:{self.marker:g}:{self.dictionary}"

    # ------------------------------------------------------------------ geometry
    @property
    def squares(self) -> tuple[int, int]:
        """Number of squares along x and y."""
        if self.kind == "chess":
            return self.cols + 1, self.rows + 1
        return self.cols, self.rows

    @property
    def corner_grid(self) -> tuple[int, int]:
        """Inner corners along x and y."""
        sx, sy = self.squares
        return sx - 1, sy - 1

    @property
    def corner_count(self) -> int:
        nx, ny = self.corner_grid
        return nx * ny

    def object_points(self) -> np.ndarray:
        """Inner corners in the board frame, mm, shape (N, 3), row-major (x fastest)."""
        nx, ny = self.corner_grid
        xs, ys = np.meshgrid(np.arange(nx), np.arange(ny))
        pts = np.stack([xs.ravel(), ys.ravel(), np.zeros(nx * ny)], axis=-1)
        return pts * self.square

    @property
    def physical_size(self) -> tuple[float, float]:
        """Width and height of the printed squares, mm (without the white margin)."""
        sx, sy = self.squares
        return sx * self.square, sy * self.square

    def _charuco(self) -> cv2.aruco.CharucoBoard:
        dictionary = cv2.aruco.getPredefinedDictionary(
            getattr(cv2.aruco, f"DICT_{self.dictionary}")
        )
        return cv2.aruco.CharucoBoard((self.cols, self.rows), self.square, self.marker, dictionary)

    # ------------------------------------------------------------------ image of the board
    def image(
        self, pixels_per_square: int = 100, margin_squares: float = 1.0
    ) -> tuple[np.ndarray, float]:
        """The printable board: a uint8 image (black 0, white 255) with a white margin.

        Returns:
            the image (H×W), and the offset in mm from the image's top-left corner to the
            first inner corner along both axes (the board frame's origin).
        """
        sx, sy = self.squares
        margin = round(margin_squares * pixels_per_square)
        w, h = sx * pixels_per_square, sy * pixels_per_square
        if self.kind == "chess":
            iy, ix = np.mgrid[0:h, 0:w] // pixels_per_square
            squares = np.where((ix + iy) % 2 == 0, 0, 255).astype(np.uint8)
        else:
            squares = self._charuco().generateImage((w, h), marginSize=0, borderBits=1)
        img = np.full((h + 2 * margin, w + 2 * margin), 255, np.uint8)
        img[margin : margin + h, margin : margin + w] = squares
        origin_mm = (margin / pixels_per_square + 1.0) * self.square
        return img, origin_mm

    # ------------------------------------------------------------------ detection
    def detect(self, image: np.ndarray) -> Detection | None:
        """Find the board's inner corners in an 8-bit grey image; None when not found
        (or, for ChArUco, when fewer than 6 corners are seen)."""
        gray = np.asarray(image)
        if gray.ndim == 3:
            gray = cv2.cvtColor(gray, cv2.COLOR_RGB2GRAY)
        if gray.dtype != np.uint8:
            raise SlscanError("board detection needs an 8-bit image")
        if self.kind == "chess":
            flags = cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY | cv2.CALIB_CB_NORMALIZE_IMAGE
            found, corners = cv2.findChessboardCornersSB(gray, (self.cols, self.rows), flags=flags)
            if not found:
                return None
            pixels = corners.reshape(-1, 2).astype(np.float64)
            return Detection(np.arange(len(pixels)), pixels)
        detector = cv2.aruco.CharucoDetector(self._charuco())
        corners, ids, _, _ = detector.detectBoard(gray)
        if ids is None or len(ids) < 6:
            return None
        return Detection(ids.ravel().astype(np.int64), corners.reshape(-1, 2).astype(np.float64))
