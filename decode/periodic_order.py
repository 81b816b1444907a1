"""Is a phase-shift or triangular capture in the right frame order?

Such a capture has two kinds of frames that a swap can hide among:

- **the unwrapping Gray code** (pattern, inverse pairs of the half-period index): the same
  checks as a Gray-code capture (:func:`~slscan.decode.frame_order.check_gray_order`), on the
  half-period index instead of the projector column: a pair swapped with its inverse, or two
  bits swapped, mirror or permute it, and the decode shifts whole periods (hundreds of pixels)
  with full confidence.
- **the shifted patterns**: N samples of a known waveform (a sinusoid, a triangle wave) with
  known shifts. In the right order they fit it to the noise (and, without gamma compensation,
  its harmonics); two samples swapped fit it worse at almost every pixel — and swapping them
  back fits better. Every transposition of the axis's shifted frames is tried on a sample of
  the lit pixels; one that fits markedly better than the order as captured names the two
  frames. Three phase steps (or two triangles) fit any order exactly and cannot be checked.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations
from typing import TYPE_CHECKING

import numpy as np

from .frame_order import MAX_BACKWARD, OrderReport, _irregularity, check_gray_order
from .frames import full_scale, to_float_stack
from .phase_shift import PhaseShift, wrapped_phase
from .temporal import PeriodCode

if TYPE_CHECKING:
    from .triangular import Triangular

SAMPLE = 5000  # lit pixels whose shifted samples are checked
BETTER = 2.0  # a transposition that fits this many times better than the capture's order
MAX_CONTRADICTED = 0.2  # share of pixels whose position contradicts the unwrapping code
LINE_STEP = 8  # lines between those decoded for the direction check
MIN_CONTRAST = 0.1  # white − black (fraction of full scale) of a sampled pixel


@dataclass(frozen=True)
class _HalfPeriodCode:
    """A periodic codec's unwrapping Gray code seen as a Gray codec whose values are
    half-period indices (what :func:`check_gray_order` reads of a codec)."""

    width: int
    height: int
    column_bits: int
    row_bits: int
    min_contrast: float = 0.02
    edge_margin: float = 0.3

    @property
    def frame_count(self) -> int:
        return 2 + 2 * (self.column_bits + self.row_bits)

    def undo_xor(self, code: np.ndarray, bits: int) -> np.ndarray:
        return code  # a plain Gray code


def check_periodic_order(
    codec: PhaseShift | Triangular,
    frames,
    names: list[str] | None = None,
    directions: dict[str, int] | None = None,
) -> OrderReport:
    """Check a phase-shift or triangular capture's frame order (frames in the codec's
    :meth:`pattern_names` order); ``names`` only words the problem, ``directions`` as for
    :func:`check_gray_order`."""
    own = codec.pattern_names()
    names = names or own
    if len(frames) != len(own):
        to_float_stack(frames, len(own))  # raises, saying what is wrong
    period = _period(codec)
    gray = {p: [i for i, n in enumerate(own) if n.startswith(f"{p}_gray")] for p in ("col", "row")}
    if gray["col"] or gray["row"]:
        view = _HalfPeriodCode(
            width=int(np.ceil(2 * codec.width / period)),
            height=int(np.ceil(2 * codec.height / period)),
            column_bits=len(gray["col"]) // 2,
            row_bits=len(gray["row"]) // 2,
        )
        # The capture's own frames (a stack read as it is by the compiled first pass; a
        # list of the Gray frames was converted to float: 120 MB at 1.3 MP).
        firsts = (gray["col"][:1] or [0])[0], (gray["row"][:1] or [0])[0]
        report = check_gray_order(view, frames, names, directions, firsts)
        if not report.ok:
            return report
    else:
        report = OrderReport()
    _check_shifted(codec, frames, own, names, report)
    if report.ok:
        _check_direction(codec, frames, own, names, directions, report)
    return report


def _period(codec: PhaseShift | Triangular) -> float:
    """The fringe period (phase shift) or triangle pitch, projector px."""
    return float(codec.period if isinstance(codec, PhaseShift) else codec.pitch)


def _check_shifted(codec, frames, own: list[str], names: list[str], report: OrderReport) -> None:
    """The shifted frames of each axis: against their waveform, and against the unwrapping
    Gray code (sets ``report.problem`` and ``suspects``)."""
    pick = _sampled_lit_pixels(np.asarray(frames[0]), np.asarray(frames[1]))
    if pick is None:
        return
    w = np.asarray(frames[0]).reshape(-1)[pick].astype(np.float32)
    b = np.asarray(frames[1]).reshape(-1)[pick].astype(np.float32)

    def sampled(indices: list[int]) -> np.ndarray:
        y = np.stack([np.asarray(frames[i]).reshape(-1)[pick] for i in indices])
        return (y.astype(np.float32) - b) / (w - b)

    for prefix, axis, size in (("col", "columns", codec.width), ("row", "rows", codec.height)):
        ours = [(i, n) for i, n in enumerate(own) if n.startswith(prefix + "_")]
        shifted = [i for i, n in ours if "_gray" not in n]
        if not shifted:
            continue
        y = sampled(shifted)
        n = codec.steps
        groups = [np.arange(g, g + n) for g in range(0, len(shifted), n)]
        problem = _misordered_steps(codec, y, groups, axis, shifted, names)
        gray = [i for i, name in ours if "_gray" in name]
        if problem is None and gray:
            code = PeriodCode(size, _period(codec))
            half = code.decode((sampled(gray[0::2]) - sampled(gray[1::2]))[:, None, :])[0]
            problem = _contradicting_steps(codec, y, groups[0], half, code, axis, shifted, names)
        if problem is not None:
            report.problem, report.suspects = problem
            return


LIT_ROWS = 64  # rows of the white and black frames read at once to find the lit pixels


def _sampled_lit_pixels(white: np.ndarray, black: np.ndarray) -> np.ndarray | None:
    """Flat indices of about :data:`SAMPLE` lit pixels, every k-th of those whose white −
    black exceeds ``MIN_CONTRAST`` of full scale with white unsaturated (None where under
    100 are): ``flatnonzero(lit)[::k]``, found :data:`LIT_ROWS` rows at a time and kept as a
    mask (the whole frames' float copies and index list were 25 MB at 1.3 MP)."""
    scale = np.float32(full_scale(white.dtype))
    per_row = white[:1].size
    blocks = [slice(start, start + LIT_ROWS) for start in range(0, white.shape[0], LIT_ROWS)]

    def lit(rows: slice) -> np.ndarray:
        w = np.asarray(white[rows], np.float32).reshape(-1)
        b = np.asarray(black[rows], np.float32).reshape(-1)
        return ((w - b) / scale > MIN_CONTRAST) & (w < 0.98 * scale)

    lit_blocks = [lit(rows) for rows in blocks]  # (one byte a pixel)
    total = sum(int(np.count_nonzero(block)) for block in lit_blocks)
    if total < 100:
        return None
    step = max(1, total // SAMPLE)
    picked, rank = [], 0  # rank: lit pixels before the block
    for rows, block in zip(blocks, lit_blocks, strict=True):
        here = np.flatnonzero(block)
        first = (-rank) % step  # the block's first lit pixel whose rank is a multiple of step
        picked.append(here[first::step] + rows.start * per_row)
        rank += here.size
    return np.concatenate(picked)


def _misordered_steps(codec, y, groups, axis, shifted, names):
    """(problem, suspects) when a transposition of two shifted frames of one set fits the
    waveform ``BETTER`` times better than the order captured; None otherwise."""
    misfit = _misfit_function(codec)
    if misfit is None:
        return None
    per_group = [float(np.median(misfit(y[g]))) for g in groups]
    as_captured = sum(per_group)
    best = (np.inf, 0, 0)
    for k, g in enumerate(groups):
        for i, j in combinations(g, 2):
            order = g.copy()
            order[[i - g[0], j - g[0]]] = [j, i]
            total = as_captured - per_group[k] + float(np.median(misfit(y[order])))
            best = min(best, (total, int(i), int(j)))
    total, i, j = best
    if total * BETTER >= as_captured:
        return None
    fi, fj = shifted[i], shifted[j]
    return (
        f"{axis}: the shifted patterns fit their waveform {as_captured / total:.1f}x better "
        f"with frames {fi} ({names[fi]}) and {fj} ({names[fj]}) swapped back (a capture in "
        "order fits best as it is): check the frame order",
        [fi, fj],
    )


def _contradicting_steps(codec, y, group, half, code, axis, shifted, names):
    """(problem, suspects) when the position within the period, from the first set of shifted
    frames, contradicts the unwrapping code's half period at more than ``MAX_CONTRADICTED``
    of the pixels (the decoder rejects those: a reversed or permuted set of 3 steps fits its
    waveform, but runs the wrong way); None otherwise. Names the transposition that
    resolves it, where one does."""

    def contradicted(order: np.ndarray) -> float:
        samples = y[order][:, None, :]
        if isinstance(codec, PhaseShift):
            frac = wrapped_phase(samples).phase / (2 * np.pi)
        else:
            frac, _ = codec._ratio(samples, half[None, :])
        return 1.0 - float(np.mean(code.unwrap(frac, half[None, :])[1]))

    as_captured = contradicted(group)
    if as_captured <= MAX_CONTRADICTED or (not isinstance(codec, PhaseShift) and codec.steps == 2):
        return None
    trials = []
    for i, j in combinations(group, 2):
        order = group.copy()
        order[[i - group[0], j - group[0]]] = [j, i]
        trials.append((contradicted(order), int(i), int(j)))
    best, i, j = min(trials)
    said = (
        f"{axis}: the shifted patterns contradict the unwrapping Gray code at "
        f"{as_captured:.0%} of the lit pixels (a capture in order: under 5 %)"
    )
    if best > MAX_CONTRADICTED:
        return said + ": check the frame order and the codec's period and steps", []
    fi, fj = shifted[i], shifted[j]
    return (
        said + f": frames {fi} ({names[fi]}) and {fj} ({names[fj]}) swapped with each other "
        f"(swapping them back leaves {best:.0%})",
        [fi, fj],
    )


def _check_direction(codec, frames, own, names, directions, report: OrderReport) -> None:
    """The decoded coordinate must run one way along the image (as for Gray codes: see
    :func:`~slscan.decode.frame_order._irregularity`): a set of shifted frames that fits its
    waveform in a wrong order (two of three phase steps swapped, or the two opposite ones of
    four) runs backwards inside every half period, which the unwrapping code does not see.
    Decoded on every ``LINE_STEP``-th line; on failure the transpositions of the axis's first
    set of shifted frames are tried to name the two frames."""
    from .frames import FrameError

    for prefix, axis, along in (("col", "columns", 1), ("row", "rows", 0)):
        shifted = [i for i, n in enumerate(own) if n.startswith(prefix + "_") and "_gray" not in n]
        if not shifted:
            continue
        lines = (slice(None, None, LINE_STEP), slice(None))
        if along == 0:
            lines = lines[::-1]
        thin = [np.asarray(f)[lines] for f in frames]
        direction = (directions or {}).get(axis, 0)

        def backward(order: list[int], thin=thin, along=along, direction=direction):
            """(share of backward steps, − decoded share): a transposition of three steps
            can also leave them rotated, which runs the right way but contradicts the
            unwrapping code, so the decoder rejects most pixels."""
            try:
                corr = codec.decode([thin[i] for i in order])
            except FrameError:
                return 1.0, 0.0
            values = corr.u if along == 1 else corr.v
            # Steps of STRIDE pixels only: sub-pixel noise (large where a projector's gamma
            # was not compensated) reverses single-pixel steps of a correct decode.
            back = _irregularity(values, corr.mask, np.zeros_like(corr.mask), along, direction)[0]
            return round(back, 2), -float(corr.mask.mean())

        identity = list(range(len(frames)))
        as_captured = backward(identity)[0]
        if as_captured <= MAX_BACKWARD:
            continue
        said = (
            f"{axis}: the decoded positions run backwards in {as_captured:.0%} of the steps "
            "along the image (a correct capture: a few %)"
        )
        trials = []
        for i, j in combinations(shifted[: codec.steps], 2):
            order = identity.copy()
            order[i], order[j] = j, i
            trials.append((backward(order), i, j))
        (best, _), i, j = min(trials)
        if best > MAX_BACKWARD:
            report.problem = said + ": check the frame order"
            return
        report.suspects = [i, j]
        report.problem = (
            said + f": frames {i} ({names[i]}) and {j} ({names[j]}) swapped with each other "
            f"(swapping them back leaves {best:.0%})"
        )
        return


def _misfit_function(codec):
    """Per pixel RMS misfit of ``N × P`` normalised samples to the codec's waveform, or None
    where N samples fit any order (N ≤ 3 phase steps, N = 2 triangles). Phase steps are fitted
    with their second harmonic too from N = 6 (a projector's gamma puts it there)."""
    n = codec.steps
    if isinstance(codec, PhaseShift):
        if n < 4:
            return None
        delta = 2 * np.pi * np.arange(n) / n
        columns = [np.ones(n), np.cos(delta), np.sin(delta)]
        if n >= 6:
            columns += [np.cos(2 * delta), np.sin(2 * delta)]
        basis = np.stack(columns, axis=1)
        residual = (np.eye(n) - basis @ np.linalg.pinv(basis)).astype(np.float32)
        return lambda y: np.sqrt(np.mean((residual @ y) ** 2, axis=0))
    if n < 3:
        return None

    def triangles(y: np.ndarray) -> np.ndarray:
        half = np.zeros((1, y.shape[1]), np.int64)
        return codec._ratio(y[:, None, :], half)[1][0]

    return triangles
