"""Gray-code structured light with inverse patterns.

Frame order (also the order of :meth:`GrayCode.pattern_names`): ``white``, ``black``, then for
each encoded axis (columns, then rows) and each bit from the most significant down, the
pattern followed by its inverse. A 1280×800 projector has 11 column and 10 row bits:
2 + 2·21 = 44 frames.

Decoding compares each pattern with its inverse, which cancels albedo, ambient light and any
monotonic camera or projector response. The margin of a bit is |pattern − inverse| over the
pixel's white − black contrast: about 1 for a clean bit, lower where a stripe edge crosses the
pixel. A pixel is valid when its contrast is at least ``min_contrast`` and, per axis, at most one
bit is *partial* (margin below ``edge_margin``), and that bit is the one that separates the
decoded value from a neighbouring value. A clean pixel, whose footprint (under one projector
pixel at the default rig) straddles at most one stripe edge per axis, passes. A mixed pixel at
a depth discontinuity, which sums two unrelated codes, fails on every bit where they differ and
is rejected instead of decoding to a value that belongs to neither surface.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..compiled import kernels, use_compiled
from ..errors import SlscanError
from .correspondence import SIGMA_REF, Correspondence, assemble
from .frames import frame_stack, to_float_stack, white_and_black
from .layout import lit_mask, lit_pixels
from .noise import NoiseModel, noise_from_frames, noise_from_pairs
from .parameters import GRAY, default
from .subpixel import refine_from_edges

# The compiled kernels (the same results, several times faster); NumPy where None.
_kernels = kernels("decode.gray_kernel")

AXES = ("both", "columns", "rows")
CODES = ("gray", "xor02", "xor04")
XOR_BASE_MARGIN = 0.3
MAX_EDGE_SPAN = 12.0  # camera px: stripe edges further apart bound no sub-pixel stretch


def n_bits(size: int) -> int:
    """Bits needed to code ``size`` distinct stripes."""
    return max(1, int(np.ceil(np.log2(size))))


def opencv_frame_order(width: int, height: int) -> list[int]:
    """Where each frame of slscan's Gray order (white, black, then every pattern and its
    inverse, columns then rows, most significant bit first) sits among the frames of OpenCV's
    ``structured_light.GrayCodePattern(width, height)``: its patterns in that same pattern
    order, then the all-white and the all-black frame."""
    n = 2 * (n_bits(width) + n_bits(height))
    return [n, n + 1, *range(n)]


def gray_encode(values: np.ndarray) -> np.ndarray:
    return values ^ (values >> 1)


def gray_decode(codes: np.ndarray, bits: int) -> np.ndarray:
    """Inverse of :func:`gray_encode` for ``bits``-bit codes (a prefix XOR, bit-parallel)."""
    values = codes.copy()
    shift = 1
    while shift < bits:
        values ^= values >> shift
        shift <<= 1
    return values


@dataclass(frozen=True)
class GrayCode:
    """Gray-code codec for a ``width×height`` projector.

    Attributes:
        width, height: projector resolution in pixels.
        axes: ``both`` (columns and rows), ``columns`` or ``rows``.
        min_contrast: minimum white−black difference, as a fraction of full scale, for a pixel
            to count as lit by the projector.
        edge_margin: a bit whose |pattern − inverse| is below this fraction of the pixel's
            white−black contrast is partial (a stripe edge inside the pixel, or mixed light).
        subpixel: interpolate sub-pixel coordinates between stripe edges (default), or
            return the integer projector pixel.
        robust: the partial-bit rule above (default); False is the plain decoder that takes
            every bit's sign at face value wherever the contrast suffices.
        code: ``gray``, or the XOR-02 / XOR-04 codes of Gupta et al. (CVPR 2011) for scenes
            with strong interreflections (no wide stripes; the command line names them
            ``xor02`` and ``xor04``).
    """

    width: int
    height: int
    axes: str = default("gray", "axes")
    min_contrast: float = default("gray", "min_contrast")
    edge_margin: float = default("gray", "edge_margin")
    subpixel: bool = default("gray", "subpixel")
    code: str = "gray"
    robust: bool = True

    name = "gray"
    parameters = GRAY

    def __post_init__(self) -> None:
        if self.width < 2 or self.height < 2:
            raise SlscanError(
                f"projector size must be at least 2x2, got {self.width}x{self.height}"
            )
        if self.axes not in AXES:
            raise SlscanError(f"axes must be one of {AXES}, got {self.axes!r}")
        if self.code not in CODES:
            raise SlscanError(f"code must be one of {CODES}, got {self.code!r}")
        if not 0 < self.min_contrast < 1 or not 0 <= self.edge_margin < 1:
            raise SlscanError("min_contrast must lie in (0, 1) and edge_margin in [0, 1)")

    # ------------------------------------------------------------------ parameters
    @property
    def column_bits(self) -> int:
        return n_bits(self.width) if self.axes in ("both", "columns") else 0

    @property
    def row_bits(self) -> int:
        return n_bits(self.height) if self.axes in ("both", "rows") else 0

    @property
    def frame_count(self) -> int:
        return 2 + 2 * (self.column_bits + self.row_bits)

    def params(self) -> dict:
        """Parameters as stored in a capture manifest (``GrayCode(**params)`` rebuilds it)."""
        return {
            "width": self.width,
            "height": self.height,
            "axes": self.axes,
            "min_contrast": self.min_contrast,
            "edge_margin": self.edge_margin,
            "subpixel": self.subpixel,
            "code": self.code,
            "robust": self.robust,
        }

    def pattern_names(self) -> list[str]:
        names = ["white", "black"]
        for axis, bits in (("col", self.column_bits), ("row", self.row_bits)):
            for b in range(bits - 1, -1, -1):
                names += [f"{axis}_bit{b:02d}", f"{axis}_bit{b:02d}_inv"]
        return names

    # ------------------------------------------------------------------ generator
    def _base_bit(self, bits: int) -> int | None:
        """The bit plane XOR codes combine with: stripes 2 px wide (XOR-02) or 4 px (XOR-04)."""
        base = {"gray": None, "xor02": 0, "xor04": 1}[self.code]
        return None if base is None or base >= bits - 1 else base

    def undo_xor(self, code: np.ndarray, bits: int) -> np.ndarray:
        """Observed codes (``bits`` planes, most significant first) → Gray codes: XOR codes
        have every plane but the base XORed with the base plane; Gray codes pass unchanged."""
        base = self._base_bit(bits)
        if base is None:
            return code
        others = ((1 << bits) - 1) & ~(1 << base)
        return code ^ ((code >> base) & 1) * others

    def _projected_codes(self, values: np.ndarray, bits: int) -> np.ndarray:
        """Bit planes as projected: Gray, or Gray with every plane but the base XORed with the
        base plane (Gupta et al. 2011), which turns the wide, interreflection-prone stripes
        into fine ones."""
        gray = gray_encode(values)
        base = self._base_bit(bits)
        if base is None:
            return gray
        others = ((1 << bits) - 1) & ~(1 << base)
        return gray ^ (((gray >> base) & 1) * others)

    def patterns(self) -> list[np.ndarray]:
        """The projector images, uint8 ``height×width``, in frame order."""
        out = [
            np.full((self.height, self.width), 255, np.uint8),
            np.zeros((self.height, self.width), np.uint8),
        ]
        for bits, size, along_x in (
            (self.column_bits, self.width, True),
            (self.row_bits, self.height, False),
        ):
            codes = self._projected_codes(np.arange(size), bits)
            for b in range(bits - 1, -1, -1):
                stripe = (((codes >> b) & 1) * 255).astype(np.uint8)
                img = (
                    np.broadcast_to(stripe[None, :], (self.height, self.width))
                    if along_x
                    else np.broadcast_to(stripe[:, None], (self.height, self.width))
                )
                out += [np.ascontiguousarray(img), 255 - img]
        return out

    # ------------------------------------------------------------------ decoder
    @property
    def band_halo(self) -> int:
        """Rows of context above and below a band of rows that its decode needs to equal the
        decode of the whole capture there (:mod:`slscan.decode.bands`): a pixel's sub-pixel
        row lies between stripe edges at most :data:`MAX_EDGE_SPAN` rows apart, found after
        the XOR codes' bridging, one row either way."""
        return math.ceil(MAX_EDGE_SPAN) + 4 if self.subpixel else 0

    def noise_model(self, frames: Sequence[np.ndarray] | np.ndarray) -> NoiseModel | None:
        """The camera noise :meth:`decode` estimates from a capture (None without
        ``subpixel``: the integer decode uses none), reading only the frames it comes from:
        to pass to :meth:`decode` of bands of the capture."""
        if not self.subpixel:
            return None
        return noise_from_frames(frames, 2, len(frames))

    def decode(
        self, frames: Sequence[np.ndarray] | np.ndarray, noise: NoiseModel | None = None
    ) -> Correspondence:
        """Decode a capture (frames in :meth:`pattern_names` order, uint8/uint16/float).

        With ``subpixel`` (the default), ``u``/``v`` are interpolated between stripe edges
        located by the pattern − inverse zero crossings (:mod:`slscan.decode.subpixel`);
        otherwise they are the integer centre of the decoded projector pixel. ``sigma_u`` and
        ``sigma_v`` predict their standard deviation (1/√12 px for integers); ``confidence``
        is :func:`~slscan.decode.correspondence.confidence_from_sigma` of them. ``noise``
        (default: estimated from ``frames``) is the camera noise behind σ, given where
        ``frames`` are a band of a larger capture (:meth:`noise_model` of the whole).

        Raises:
            FrameError: wrong frame count or sizes, or no pixel with projector contrast.
        """
        compiled = use_compiled(_kernels)
        if compiled:
            stack, scale = frame_stack(frames, self.frame_count)
            if not self.subpixel:
                return self._decode_integer_compiled(stack, scale)
        else:
            stack, scale = to_float_stack(frames, self.frame_count), np.float32(1.0)
        white, black = white_and_black(stack, scale)
        decoded, weak, refine_mask = self._integer_codes(stack, scale, compiled, white, black)
        if noise is None and self.subpixel:  # (as noise_model: the same frames)
            if compiled:
                noise = noise_from_pairs(stack[2:], white, black, scale)
            else:  # from the camera's values, not the float stack's (as the compiled path)
                noise = noise_from_frames(frames, 2, self.frame_count)
        # The integer codes go as their axis is refined (peak memory: 5 MB an array at 1.3 MP).
        results: list[np.ndarray | None] = []
        sigmas: list[np.ndarray | None] = []
        for axis in range(2):
            item, decoded[axis] = decoded[axis], None
            if item is None:
                results.append(None)
                sigmas.append(None)
                continue
            refined, sigma, done = self._refine_axis(
                item, axis, refine_mask, stack, scale, compiled, white, black, noise
            )
            del item
            if weak[axis] is not None and done is not None:
                refine_mask &= ~weak[axis] | done  # bridged pixels only where refined
            results.append(refined)
            sigmas.append(sigma)
        done = None  # before the confidence is allocated
        return assemble(refine_mask, *results, *sigmas, white=white, black=black)

    def _integer_codes(
        self,
        stack: np.ndarray,
        scale: np.float32,
        compiled: bool,
        white: np.ndarray,
        black: np.ndarray,
    ) -> tuple[list, list, np.ndarray]:
        """Per axis, the integer codes ``(values, first frame, bits)`` (None for an axis not
        encoded) and the pixels on an XOR base-plane edge (None for Gray codes, or without
        ``subpixel``), with the XOR edges bridged; and the pixels both axes decode. (A method
        of its own: its temporaries are gone before the refinement's outputs are made.)"""
        # Lit pixels: the compiled axes' validity includes them (and counts them, for the
        # same error where there are none); the NumPy path starts from them.
        mask = np.ones(white.shape, bool) if compiled else lit_mask(white, black, self.min_contrast)
        decoded = []
        weak: list[np.ndarray | None] = []  # per axis: pixels on an XOR base-plane edge
        k = 2
        for bits, size in ((self.column_bits, self.width), (self.row_bits, self.height)):
            if bits == 0:
                decoded.append(None)
                weak.append(None)
                continue
            axis_codes = self._axis_codes_compiled if compiled else self._axis_codes_numpy
            value, valid, on_edge = axis_codes(stack, scale, k, bits, size, white, black)
            base = self._base_bit(bits)
            if base is None:
                mask &= valid
                weak.append(None)
            elif self.subpixel:  # on-edge pixels wait for their neighbours (below)
                mask &= valid | on_edge
                weak.append(on_edge)
            else:
                mask &= valid & ~on_edge
                weak.append(None)
            decoded.append((value, k, bits))
            k += 2 * bits
        # A pixel on an XOR base-plane edge has no code of its own, but the edge is where the
        # base plane's pattern − inverse crosses zero: such a pixel between two decoded
        # neighbours one column (row) apart across that edge takes the value of the side its
        # base-plane sign agrees with, so the edge is located and both sides refine; it stays
        # decoded only where its own refinement succeeds.
        usable = []
        for axis, item in enumerate(decoded):
            if item is None or weak[axis] is None:
                usable.append(mask)
                continue
            value, first, bits = item
            base = self._base_bit(bits)
            filled, ok = _bridged_base_edges(
                value,
                stack,
                scale,
                first + 2 * (bits - 1 - base),
                mask & ~weak[axis],
                weak[axis],
                base,
                1 - axis,
            )
            decoded[axis] = (filled, first, bits)
            usable.append(mask & (~weak[axis] | ok))
        return decoded, weak, usable[0] & usable[1]

    def _refine_axis(
        self,
        item: tuple[np.ndarray, int, int],
        axis: int,
        refine_mask: np.ndarray,
        stack: np.ndarray,
        scale: np.float32,
        compiled: bool,
        white: np.ndarray,
        black: np.ndarray,
        noise: NoiseModel | None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """One axis's (coordinate, σ, refined mask) from its integer codes ``item`` (values,
        first frame, bits): refined between stripe edges with ``subpixel`` (by the compiled
        kernel or NumPy), else the integer centres (refined mask None)."""
        value, first, bits = item
        if not self.subpixel:
            sigma = np.full(white.shape, np.sqrt(1 / 12), np.float32)
            return value.astype(np.float32), sigma, None
        if compiled:
            refined, done, sigma = _kernels.refine_lines(
                value, refine_mask, stack, scale, first, bits, white, black, noise.a, noise.b,
                MAX_EDGE_SPAN, axis == 0,
            )  # fmt: skip
            return refined, sigma, done
        diffs = np.stack([_bit_diff(stack, scale, first + 2 * i) for i in range(bits)])
        levels = 0.5 * (white + black)
        refined, done, sigma = refine_from_edges(
            value, refine_mask, diffs, bits, 1 - axis, noise, levels, MAX_EDGE_SPAN
        )
        return refined, sigma, done

    def _decode_integer_compiled(self, stack: np.ndarray, scale: np.float32) -> Correspondence:
        """The integer decode by one compiled pass (:func:`gray_kernel.integer_decode`) instead
        of per-axis codes, masks and :func:`assemble` (the same result: the tests hold it to
        the NumPy path)."""
        axes = np.zeros((2, 4), np.int64)
        first = 2
        for axis, (bits, size) in enumerate(
            ((self.column_bits, self.width), (self.row_bits, self.height))
        ):
            base = self._base_bit(bits) if bits else None
            axes[axis] = (first, bits, size, -1 if base is None else base)
            first += 2 * bits
        u, v, su, sv, conf, mask, white, black, n_lit = _kernels.integer_decode(
            stack, scale, axes, np.float32(self.min_contrast), np.float32(self.edge_margin),
            np.float32(XOR_BASE_MARGIN), self.robust, SIGMA_REF,
        )  # fmt: skip
        if n_lit == 0:
            lit_mask(white, black, self.min_contrast)  # raises its FrameError
        return Correspondence(u, v, mask, conf, white=white, black=black, sigma_u=su, sigma_v=sv)

    def _axis_codes_compiled(
        self, stack, scale, first, bits, size, white, black
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Decoded value, validity and XOR on-edge flag of one axis, by the compiled kernel."""
        base = self._base_bit(bits)
        value, valid, on_edge, n_lit = _kernels.axis_codes(
            stack, scale, first, bits, size,
            np.float32(self.min_contrast), np.float32(self.edge_margin),
            -1 if base is None else base, np.float32(XOR_BASE_MARGIN), self.robust,
        )  # fmt: skip
        if n_lit == 0:
            lit_mask(white, black, self.min_contrast)  # raises its FrameError
        return value, valid, on_edge

    def _axis_codes_numpy(
        self, stack, scale, first, bits, size, white, black
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The same as :meth:`_axis_codes_compiled` in NumPy (the reference the tests hold the
        kernel to)."""
        contrast = white - black
        lit, inv_contrast = lit_pixels(white, black, self.min_contrast)
        threshold = self.edge_margin * contrast
        popcount = np.array([bin(i).count("1") for i in range(1 << bits)], dtype=np.int8)
        # Bits most significant first: shift in each bit's sign and whether it is partial.
        code = np.zeros(contrast.shape, dtype=np.int32)
        partial_bit = np.zeros(contrast.shape, dtype=np.int32)  # the partial bits' mask
        diffs = [_bit_diff(stack, scale, first + 2 * i) for i in range(bits)]
        for diff in diffs:
            code <<= 1
            code |= diff > 0
            partial_bit <<= 1
            partial_bit |= np.abs(diff) < threshold
        partial = popcount[partial_bit]
        code = self.undo_xor(code, bits)
        base = self._base_bit(bits)
        on_edge = np.zeros(contrast.shape, bool)
        if base is not None:
            # At a base-plane edge every XORed plane flips with it: one partial Gray bit
            # (the base). Right on that edge all planes are grey and carry no information,
            # so the base plane must keep a margin of XOR_BASE_MARGIN.
            on_edge = np.abs(diffs[bits - 1 - base]) * inv_contrast < XOR_BASE_MARGIN
            base_weak = ((partial_bit >> base) & 1) == 1
            partial_bit = np.where(base_weak, 1 << base, partial_bit)
            partial = np.where(base_weak, 1, partial).astype(np.int8)
        value = gray_decode(code, bits)
        # The partial bit must be the one Gray code flips between value and value ± 1.
        to_next = gray_encode(value + 1) ^ code
        to_prev = np.where(value > 0, gray_encode(np.maximum(value - 1, 0)) ^ code, 0)
        edge_ok = (partial == 0) | (
            (partial == 1) & ((partial_bit == to_next) | (partial_bit == to_prev))
        )
        valid = lit & (edge_ok if self.robust else True) & (value < size)
        return value, valid, on_edge


def _bit_diff(stack: np.ndarray, scale: np.float32, plane: int) -> np.ndarray:
    """Pattern − inverse of the bit plane at frame ``plane`` (float32, fraction of full scale)."""
    p = np.multiply(stack[plane], scale, dtype=np.float32)
    return p - np.multiply(stack[plane + 1], scale, dtype=np.float32)


BRIDGE_LINES = 64  # image lines bridged at once (their temporaries: under 3 MB)


def _bridged_base_edges(
    value: np.ndarray,
    stack: np.ndarray,
    scale: np.float32,
    plane: int,
    valid: np.ndarray,
    weak: np.ndarray,
    base: int,
    along: int,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_bridge_base_edges` with the base plane's difference (frames ``plane``,
    ``plane + 1`` of ``stack``), on blocks of :data:`BRIDGE_LINES` lines along ``along``
    (each line is bridged on its own: the same arrays as the whole image at once, without
    its ten full-size temporaries)."""
    out = np.empty_like(value)
    ok = np.empty_like(weak)
    n_lines = value.shape[1 - along]
    for start in range(0, n_lines, BRIDGE_LINES):
        block = slice(start, start + BRIDGE_LINES)
        lines = (block, slice(None)) if along == 1 else (slice(None), block)
        out[lines], ok[lines] = _bridge_base_edges(
            value[lines],
            _bit_diff(stack[(slice(None), *lines)], scale, plane),
            valid[lines],
            weak[lines],
            base,
            along,
        )
    return out, ok


def _bridge_base_edges(
    value: np.ndarray,
    base_diff: np.ndarray,
    valid: np.ndarray,
    weak: np.ndarray,
    base: int,
    along: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Values for pixels on an XOR base-plane edge (``weak``) from their two neighbours along
    image axis ``along``: where both are ``valid``, one projector pixel apart across a flip of
    the base plane (Gray code flips bit ``base`` between c and c + 1 when c + 1 is an odd
    multiple of 2^base), the pixel takes the value of the neighbour whose base-plane sign it
    shares. Returns the values and which weak pixels were bridged."""
    if along == 0:
        out, ok = _bridge_base_edges(value.T, base_diff.T, valid.T, weak.T, base, 1)
        return out.T, ok.T
    left, right = value[:, :-2], value[:, 2:]
    hi = np.maximum(left, right)
    across = valid[:, :-2] & valid[:, 2:] & weak[:, 1:-1] & (np.abs(left - right) == 1)
    across &= (hi & ((2 << base) - 1)) == (1 << base)
    with_left = np.sign(base_diff[:, 1:-1]) == np.sign(base_diff[:, :-2])
    out = value.copy()
    out[:, 1:-1] = np.where(across, np.where(with_left, left, right), value[:, 1:-1])
    ok = np.zeros_like(weak)
    ok[:, 1:-1] = across
    return out, ok
