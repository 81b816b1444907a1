"""Sub-pixel projector coordinates from binary stripe edges.

Between two neighbouring camera pixels that decode to adjacent projector columns c and c+1,
the Gray code changes exactly one bit, and that bit's pattern − inverse difference changes
sign at the stripe edge, which lies at projector coordinate c + 0.5. Interpolating the zero
crossing locates the edge to a fraction of a camera pixel; each pixel then gets its projector
coordinate by linear interpolation between the edges on either side of it along the camera
row (for columns) or column (for rows).
"""

from __future__ import annotations

import numpy as np

from ..compiled import kernel
from .noise import NoiseModel

# its compiled version, which the Gray decoder runs where available (None: NumPy)
_kernel = kernel("decode.gray_kernel", "refine_lines")


def _trailing_zeros(x: np.ndarray, bits: int) -> np.ndarray:
    """Number of trailing zero bits of each value in [1, 2**bits) (by table lookup)."""
    values = np.arange(1 << bits)
    table = np.zeros(1 << bits, dtype=np.int16)
    for b in range(bits):  # ascending: the largest power of two dividing v wins
        table[(values >> b << b) == values] = b
    return table[np.clip(x, 0, (1 << bits) - 1)]


def refine_from_edges(
    value: np.ndarray,
    mask: np.ndarray,
    diffs: np.ndarray,
    bits: int,
    axis: int,
    noise: NoiseModel,
    levels: np.ndarray,
    max_span: float = 12.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sub-pixel coordinates along one projector axis, in NumPy (see
    :func:`refine_from_edges_numpy`): the reference of the compiled
    :func:`slscan.decode.gray_kernel.refine_lines`, which reads the differences from the
    frame stack itself."""
    return refine_from_edges_numpy(value, mask, diffs, bits, axis, noise, levels, max_span)


def refine_from_edges_numpy(
    value: np.ndarray,
    mask: np.ndarray,
    diffs: np.ndarray,
    bits: int,
    axis: int,
    noise: NoiseModel,
    levels: np.ndarray,
    max_span: float = 12.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sub-pixel coordinates along one projector axis.

    Args:
        value: ``H×W`` integer projector coordinate per pixel (any value where ``mask`` is off).
        mask: pixels with a valid integer decode.
        diffs: ``bits×H×W`` pattern − inverse differences, most significant bit first.
        axis: image axis along which the coordinate varies: 1 (along rows) for projector
            columns, 0 for rows.
        noise: camera noise model; levels: ``H×W`` mean intensity of a pattern/inverse pair.
        max_span: largest distance (camera pixels) between the two edges around a pixel.

    Returns:
        refined coordinate (``value`` where no refinement was possible), a mask of refined
        pixels, and the predicted standard deviation of the refined coordinate (projector px).
    """
    if axis == 0:
        out = refine_from_edges_numpy(
            value.T, mask.T, diffs.transpose(0, 2, 1), bits, 1, noise, levels.T, max_span
        )
        return tuple(a.T for a in out)  # type: ignore[return-value]
    H, W = value.shape
    val = value.astype(np.int32)
    a, b = val[:, :-1], val[:, 1:]
    pair = mask[:, :-1] & mask[:, 1:] & (np.abs(a - b) == 1)
    hi = np.maximum(a, b)
    # Gray code flips bit ctz(c + 1) between c and c + 1; diffs are stored MSB first.
    plane = bits - 1 - _trailing_zeros(np.where(pair, hi, 1), bits)
    pix = np.arange(H * W, dtype=np.int64).reshape(H, W)[:, :-1]
    flat = diffs.reshape(bits, -1)
    d0 = flat[plane, pix]
    d1 = flat[plane, pix + 1]
    pair &= d0 * d1 < 0
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = np.where(pair, d0 / (d0 - d1), np.float32(0.5))
    # Per edge: position (camera px), projector boundary value, and its noise (d0 and d1
    # each carry the noise of a pattern/inverse difference).
    var_d = 2.0 * noise.variance(levels)
    step = np.where(pair, np.abs(d0 - d1), np.float32(np.inf))
    edges = np.empty((3, H, W - 1), np.float32)
    edges[0] = np.arange(W - 1, dtype=np.float32) + frac
    edges[1] = hi - np.float32(0.5)
    edges[2] = np.sqrt(var_d[:, :-1] * (1 - frac) ** 2 + var_d[:, 1:] * frac**2) / step

    # Nearest valid edge left of each pixel (pair index ≤ x − 1) and right (pair index ≥ x).
    cols = np.arange(W - 1, dtype=np.int32)[None, :]
    left = np.full((H, W), -1, dtype=np.int32)
    left[:, 1:] = np.maximum.accumulate(np.where(pair, cols, -1), axis=1)
    big = W + 1
    right = np.full((H, W), big, dtype=np.int32)
    right[:, :-1] = np.minimum.accumulate(np.where(pair, cols, big)[:, ::-1], axis=1)[:, ::-1]
    ok = mask & (left >= 0) & (right < big)
    row0 = (np.arange(H, dtype=np.int64) * (W - 1))[:, None]
    flat_edges = edges.reshape(3, -1)
    xl, bl, sl = flat_edges[:, row0 + np.clip(left, 0, W - 2)]
    xr, br, sr = flat_edges[:, row0 + np.clip(right, 0, W - 2)]
    span = xr - xl
    ok &= (np.abs(br - bl) == 1) & (span > 0) & (span <= max_span)
    ok &= val == np.minimum(bl, br) + 0.5
    with np.errstate(divide="ignore", invalid="ignore"):
        w = (np.arange(W, dtype=np.float32)[None, :] - xl) / span
        refined = bl + w * (br - bl)
        sigma = np.sqrt(((1 - w) * sl) ** 2 + (w * sr) ** 2) / span
    refined = np.where(ok, refined, val).astype(np.float32)
    sigma = np.where(ok, sigma, np.float32(np.sqrt(1 / 12))).astype(np.float32)
    return refined, ok, sigma
