"""Is a Gray-code capture in the right frame order? Checks of its internal consistency.

A capture whose frames were swapped still decodes: a pattern swapped with its inverse flips one
bit everywhere, which mirrors the decoded columns within every block of ``2^(b+1)``; two bit
planes swapped permute the code. Both leave a smooth-looking, confident and wrong map. Two
relations of a correct capture expose them without a rig:

- **pattern + inverse = white + black** at every lit pixel away from stripe edges (the two
  frames of a pair light complementary halves). A pair made of frames of two different bits
  breaks it wherever the bits differ.
- **decoded values run one way**: along a camera row the projector column increases (or, for a
  mirrored projector, decreases) from pixel to pixel, except at occlusions; likewise rows
  along a camera column. A flipped or displaced bit plane reverses the order inside every
  block it mirrors, so about half the steps run the wrong way.

When a check fails, the flips and swaps of bit planes are tried one by one, and the one that
restores the order names the frames to look at.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial
from typing import TYPE_CHECKING

import numpy as np

from ..compiled import kernel, use_compiled
from .frames import full_scale, to_float_stack

# the compiled first pass (the same masks and planes); NumPy where None
_order_planes = kernel("decode.frame_order_kernel", "order_planes")

if TYPE_CHECKING:
    from .gray import GrayCode

# Measured on correct captures (the simulated bunny, sphere, plane and V-groove scenes in
# direct and global light, the real kamino410 captures): backward steps ≤ 0.1 %, jumps ≤ 2.4 %
# (depth edges), complementarity violations ≤ 1 %.
MAX_BACKWARD = 0.12
MAX_JUMPS = 0.06
MAX_VIOLATIONS = 0.15
QUIETLY_IRREGULAR = 0.01  # above this, see whether a flipped bit explains the irregularity
MAX_OUTSIDE = 0.2  # decoded values beyond the projector: a flipped high bit moves them there
STRIDE = 6  # pixels between the two values of a step: several projector pixels, beyond noise
STEP_LIMIT = 64  # larger jumps are depth edges, not steps along a surface


@dataclass
class OrderReport:
    """The checks' numbers per axis and, when one fails, the suspect frames and why."""

    backward: dict[str, float] = field(default_factory=dict)
    jumps: dict[str, float] = field(default_factory=dict)
    violations: dict[str, float] = field(default_factory=dict)
    suspects: list[int] = field(default_factory=list)
    problem: str | None = None

    @property
    def ok(self) -> bool:
        return self.problem is None


def _flipped(code: np.ndarray, bits: int, plane: int) -> np.ndarray:
    """``code`` with bit plane ``plane`` (0: the most significant of ``bits``) inverted: the
    plane's pattern and inverse swapped."""
    return code ^ np.int32(1 << (bits - 1 - plane))


def _swapped(code: np.ndarray, bits: int, a: int, b: int) -> np.ndarray:
    """``code`` with bit planes ``a`` and ``b`` exchanged (most significant first): two
    pairs of frames swapped."""
    shift_a, shift_b = bits - 1 - a, bits - 1 - b
    differ = ((code >> shift_a) ^ (code >> shift_b)) & 1
    return code ^ ((differ << shift_a) | (differ << shift_b))


SCORE_BLOCK = 64  # lines per block of a score: its temporaries stay under a megabyte


def _score(codec, bits, size, usable, clean, along, direction, code) -> tuple[float, float, float]:
    """(backward, jumps, outside) of the observed codes ``code`` (h×w int32, bit planes most
    significant first): :func:`_irregularity` of their values, and the share of usable
    pixels whose value lies outside the projector (a flip of a high bit moves the view's
    values by half the code range; the right correction keeps them inside). Computed on
    blocks of :data:`SCORE_BLOCK` lines along ``along`` and the counts summed (the same
    shares to the last bit as the whole map at once, in a few MB less: the check runs beside
    the decode)."""
    from .gray import gray_decode

    counts = np.zeros((3, 3), np.int64)
    n_usable = n_outside = 0
    n_lines = code.shape[0] if along == 1 else code.shape[1]
    for start in range(0, n_lines, SCORE_BLOCK):
        block = slice(start, start + SCORE_BLOCK)
        lines = (block, slice(None)) if along == 1 else (slice(None), block)
        values = gray_decode(codec.undo_xor(code[lines], bits), bits)
        inside = values < size
        usable_here = usable[lines]
        counts += _step_counts(values, usable_here & inside, clean[lines] & inside, along)
        n_usable += int(np.count_nonzero(usable_here))
        n_outside += int(np.count_nonzero(usable_here & ~inside))
    back, jumps = _shares(counts, direction)
    return back, jumps, n_outside / n_usable if n_usable else 0.0


def _irregularity(
    values: np.ndarray, usable: np.ndarray, clean: np.ndarray, along: int, direction: int = 0
) -> tuple[float, float]:
    """(backward, jumps): over steps of 1, 2 and ``STRIDE`` pixels along image axis ``along``,
    the largest share of steps against ``direction`` (+1: values increase, −1: decrease; 0:
    whichever dominates), and the largest share of jumps beyond ``STEP_LIMIT`` px per
    ``STRIDE`` px. Short steps use only pixels with no stripe edge (exact values); the long
    one every pixel the decoder accepts."""
    return _shares(_step_counts(values, usable, clean, along), direction)


def _step_counts(
    values: np.ndarray, usable: np.ndarray, clean: np.ndarray, along: int
) -> np.ndarray:
    """Per step of 1, 2 and ``STRIDE`` pixels along ``along`` (rows of the result): how many
    valid steps move, how many of those jump, and how many of the rest go up (3×3 int64;
    counts, so those of blocks of lines add up)."""
    counts = np.zeros((3, 3), np.int64)
    for row, (d, valid) in enumerate(((1, clean), (2, clean), (STRIDE, usable))):
        if along == 1:
            a, b, ok = values[:, :-d], values[:, d:], valid[:, :-d] & valid[:, d:]
        else:
            a, b, ok = values[:-d], values[d:], valid[:-d] & valid[d:]
        step = b - a
        moved = ok & (step != 0)
        jump = moved & (np.abs(step) > STEP_LIMIT * d / STRIDE + 2)
        counts[row] = (
            np.count_nonzero(moved),
            np.count_nonzero(jump),
            np.count_nonzero(moved & ~jump & (step > 0)),
        )
    return counts


def _shares(counts: np.ndarray, direction: int) -> tuple[float, float]:
    """(backward, jumps) from :func:`_step_counts`' counts: the worst step length's shares,
    steps with under 50 moves left out."""
    worst_back, worst_jump = 0.0, 0.0
    for n_moved, n_jump, n_up in counts.tolist():
        if n_moved < 50:
            continue
        n_steps = n_moved - n_jump
        up = n_up / n_steps if n_steps else 0.5
        back = min(up, 1.0 - up) if direction == 0 else (1.0 - up if direction > 0 else up)
        worst_back = max(worst_back, back)
        worst_jump = max(worst_jump, n_jump / n_moved)
    return worst_back, worst_jump


def check_gray_order(
    codec: GrayCode,
    frames,
    names: list[str] | None = None,
    directions: dict[str, int] | None = None,
    firsts: tuple[int, int] | None = None,
) -> OrderReport:
    """Check a Gray / XOR capture's frame order (frames in :meth:`GrayCode.pattern_names`
    order); ``names`` (one per frame) only words the problem. ``directions`` says which way
    projector columns and rows run along camera rows and columns (``{"columns": 1, "rows":
    1}``, from the rig: :func:`expected_directions`); without it, either way passes as long
    as it is one way (a swap whose mirrored block covers the whole view then goes unseen).
    ``firsts``: where the Gray code is part of a larger capture (``frames``, white and black
    first; ``names`` then that capture's), the frame numbers of the columns' and the rows'
    first pattern (their pairs follow it); the report names the capture's frames."""
    names = names or codec.pattern_names()
    if firsts is None:
        if len(frames) != codec.frame_count:
            to_float_stack(frames, codec.frame_count)  # raises, saying what is wrong
        firsts = (2, 2 + 2 * codec.column_bits)
    report = OrderReport()
    for axis, bits, along, first in (
        ("columns", codec.column_bits, 1, firsts[0]),
        ("rows", codec.row_bits, 0, firsts[1]),
    ):
        if bits == 0:
            continue
        lit = clean = usable = code = score = None  # the last axis's maps go first: memory
        lit, clean, usable, code, off_counts, n_judged = _axis_relations(
            codec, frames, first, bits, along
        )
        if np.count_nonzero(lit) < 100:
            return report  # nothing to check; the decoder reports a dark capture itself
        n_judged = n_judged if n_judged >= 100 else 0
        per_pair = [int(c) / n_judged if n_judged else 0.0 for c in off_counts]
        worst = int(np.argmax(per_pair))
        report.violations[axis] = per_pair[worst]
        if per_pair[worst] > MAX_VIOLATIONS and report.problem is None:
            bad = [b for b in range(bits) if per_pair[b] > MAX_VIOLATIONS]
            report.suspects = [first + 2 * b + j for b in bad for j in (0, 1)]
            report.problem = (
                f"{axis}: pattern + inverse differs from white + black at "
                f"{per_pair[worst]:.0%} of the lit pixels for "
                + ", ".join(f"frames {first + 2 * b} and {first + 2 * b + 1}" for b in bad)
                + " (a correct pair: under 1 %): frames of different bits, or a stray frame"
            )
            continue
        size = codec.width if axis == "columns" else codec.height
        direction = (directions or {}).get(axis, 0)

        score = partial(_score, codec, bits, size, usable, clean, along, direction)
        backward, jumps, outside = score(code)
        report.backward[axis] = backward
        report.jumps[axis] = jumps
        regular = backward <= MAX_BACKWARD and jumps <= MAX_JUMPS and outside <= MAX_OUTSIDE
        if regular and backward + jumps > QUIETLY_IRREGULAR:
            # A flipped coarse bit mirrors whole blocks: every block runs the same (wrong) way
            # and only the block boundaries jump, a few % as at depth edges; two swapped bit
            # planes (neighbours above all) move blocks likewise. The difference: undoing the
            # mistake makes the map regular, which no flip or swap does for depth edges.
            regular = not _explained(codec, bits, size, usable, clean, along, direction, code)
        if regular or report.problem is not None:
            continue
        report.problem, report.suspects = _locate(
            code, bits, axis, list(range(first, first + 2 * bits)), names, score
        )
    return report


def _axis_relations(codec: GrayCode, frames, first: int, bits: int, along: int) -> tuple:
    """On every second line across the direction checked (the statistics need no more, and
    the check costs half a decode instead of a whole one), for the axis whose ``bits`` pairs
    start at frame ``first``: ``(lit, clean, usable, code, off_counts, n_judged)`` — the lit
    pixels (h×w bool); those with no stripe edge (for the pairs' relation); those the
    decoder accepts (at most one partial bit, for the order); the observed codes (h×w
    int32, the bit planes most significant first); per pair, how many of the judged pixels
    have a pattern + inverse far from white + black (``bits`` int64), and how many pixels
    that relation can judge (lit, white not saturated). The compiled kernel reads a stack of
    grey frames as it is; otherwise only those lines of the axis's frames are converted to
    float."""
    min_lit = max(codec.min_contrast, 0.02)
    if (
        use_compiled(_order_planes)
        and isinstance(frames, np.ndarray)
        and frames.ndim == 3
        and frames.dtype in (np.uint8, np.uint16, np.float32)
    ):
        stack = np.ascontiguousarray(frames)
        scale = np.float32(1.0 / full_scale(stack.dtype))
        return _order_planes(
            stack, scale, first, bits, along, np.float32(min_lit), np.float32(codec.edge_margin)
        )
    lines = (
        (slice(None, None, 2), slice(None)) if along == 1 else (slice(None), slice(None, None, 2))
    )
    picked = [0, 1, *range(first, first + 2 * bits)]
    stack = to_float_stack([np.asarray(frames[i])[lines] for i in picked], len(picked))
    white, black = stack[0], stack[1]
    contrast = white - black
    lit = contrast > min_lit
    pattern, inverse = stack[2::2], stack[3::2]
    diffs = pattern - inverse
    weak = np.abs(diffs) < codec.edge_margin * contrast
    clean = lit & ~weak.any(axis=0)
    usable = lit & (weak.sum(axis=0) <= 1)
    # Complementarity of each pair over every lit pixel. At a stripe edge both frames are
    # half lit, and a non-linear camera response makes their sum exceed white + black by up
    # to ~0.5 of the contrast; two frames of different bits that agree there sum to twice
    # white or twice black, a whole contrast off.
    off = np.abs(pattern + inverse - white - black) > 0.7 * contrast
    # Where white saturates, a half-lit edge pixel can too: the sum says nothing there.
    judged = lit & (white < 0.98)
    off_counts = np.count_nonzero(off & judged, axis=(1, 2)).astype(np.int64)
    code = np.zeros(lit.shape, np.int32)
    for diff in diffs:
        code = (code << 1) | (diff > 0)
    return lit, clean, usable, code, off_counts, int(np.count_nonzero(judged))


TRIAL_LINES = 128  # lines enough for a trial's statistics (a 1280×1024 view has 512)


def _explained(codec, bits, size, usable, clean, along, direction, code) -> bool:
    """Whether flipping one bit plane, or swapping two, brings backward + jumps + outside to
    under 0.3 of the map's backward + jumps (stopping at the first that does). The trials
    run on every few lines of the half-resolution grid (at least :data:`TRIAL_LINES`)."""
    n_lines = code.shape[0] if along == 1 else code.shape[1]
    step = max(1, n_lines // TRIAL_LINES)
    lines = (
        (slice(None, None, step), slice(None))
        if along == 1
        else (slice(None), slice(None, None, step))
    )
    code, usable, clean = code[lines], usable[lines], clean[lines]
    score = partial(_score, codec, bits, size, usable, clean, along, direction)
    backward, jumps, _ = score(code)
    limit = 0.3 * (backward + jumps)
    return any(sum(score(trial)) <= limit for _, trial in _corrections(code, bits))


def _corrections(code: np.ndarray, bits: int):
    """Each correction the check tries, as ``(planes, corrected code)``: every bit plane
    flipped (``planes`` = (b,)), then every two planes swapped ((a, b), a < b); made one at a
    time, so a caller may stop at the first that fits."""
    for b in range(bits):
        yield (b,), _flipped(code, bits, b)
    for a in range(bits):
        for b in range(a + 1, bits):
            yield (a, b), _swapped(code, bits, a, b)


def _locate(code, bits, axis, pair_frames, names, score) -> tuple[str, list[int]]:
    """The flips or swaps of bit planes that restore a regular map, and the frames they name
    (several when the view cannot tell them apart); ``pair_frames``: the capture's numbers
    of the planes' frames (pattern, inverse, most significant first)."""
    back, jumps, outside = score(code)
    if outside > MAX_OUTSIDE:
        said = f"{axis}: {outside:.0%} of the decoded values lie beyond the projector"
    elif back <= MAX_BACKWARD and jumps <= MAX_JUMPS:
        said = (
            f"{axis}: the decoded values jump in {jumps:.1%} of the steps along the image, as "
            "at the boundaries of mirrored blocks"
        )
    else:
        said = (
            f"{axis}: the decoded values run backwards in {back:.0%} of the steps along the "
            f"image and jump in {jumps:.0%} (a correct capture: a few %)"
        )
    trials = [
        (sum(score(trial)), [f for p in planes for f in pair_frames[2 * p : 2 * p + 2]])
        for planes, trial in _corrections(code, bits)
    ]
    best = min(t[0] for t in trials)
    if best > (MAX_BACKWARD + MAX_JUMPS) / 2 + outside or best > 0.5 * (back + jumps) + outside:
        return said + ": check the frame order", []

    def name(i: int) -> str:
        return f"{i} ({names[i]})"

    def words(frames: list[int]) -> str:
        if len(frames) == 2:
            return f"frames {name(frames[0])} and {name(frames[1])} swapped with each other"
        return (
            f"the pair {name(frames[0])}, {name(frames[1])} swapped with the pair "
            f"{name(frames[2])}, {name(frames[3])}"
        )

    found = [frames for total, frames in trials if total <= best + 0.01][:3]
    suspects = sorted({i for frames in found for i in frames})
    return said + ": " + " or ".join(words(f) for f in found) + " (swapping them back " + (
        f"leaves {best:.0%})"
    ), suspects


def expected_directions(rig, distance: float | None = None) -> dict[str, int]:
    """Which way projector columns and rows run along camera rows and columns for ``rig``
    (+1 increasing, −1 decreasing), seen at ``distance`` mm on the camera's axis (default
    500, the default rig's working distance)."""
    cam = rig.camera
    z = distance or 500.0
    out = {}
    for axis, (dx, dy), coord in (("columns", (8.0, 0.0), 0), ("rows", (0.0, 8.0), 1)):
        pixels = np.array([[cam.cx, cam.cy, 1.0], [cam.cx + dx, cam.cy + dy, 1.0]])
        rays = pixels @ np.linalg.inv(cam.K).T
        points = rays / rays[:, 2:3] * z
        proj = points @ rig.R.T + rig.t.reshape(1, 3)
        uv = proj @ rig.projector.K.T
        uv = uv[:, :2] / uv[:, 2:3]
        out[axis] = 1 if uv[1, coord] > uv[0, coord] else -1
    return out
