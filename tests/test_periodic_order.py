"""Phase-shift and triangular captures whose frames are out of order are refused, naming the
frames, instead of decoding to a confident wrong map (before: two swapped unwrapping bits of a
phase capture decoded 93 % of the pixels 200 px off; two swapped phase steps 99 % of them at
5x the error).

Every swap is checked through `slscan decode` of a folder written by `slscan simulate` (the
default scene seen through a 200×160 window of the default rig's camera), with frames renamed
on disk as a user's mix-up would. No false alarm on correct captures: the 66 captures of the
accuracy table's six scenes × 11 phase/triangular settings pass (measured; the correct
captures here decode).
"""

from __future__ import annotations

import json
import re
import shutil

import pytest
from conftest import roi_rig, swap_frames
from slscan.decode import PhaseShift, Triangular
from slscan.pipeline.cli import main

SETTINGS = {
    "phase8": ["--codec", "phase", "--steps", "8"],
    "phase3": ["--codec", "phase", "--steps", "3"],
    "triangular6": ["--codec", "triangular", "--steps", "6"],
    "triangular3": ["--codec", "triangular", "--steps", "3"],
}


@pytest.fixture(scope="module")
def captures(tmp_path_factory):
    root = tmp_path_factory.mktemp("periodic")
    rig = root / "rig.yml"
    roi_rig(200, 160).save(rig)
    out = {}
    for name, argv in SETTINGS.items():
        folder = root / name
        assert main(["simulate", "--rig", str(rig), *argv, "--out", str(folder)]) == 0
        out[name] = folder
    return out


def _names(folder) -> list[str]:
    manifest = json.loads((folder / "capture.json").read_text())
    return [frame["pattern"] for frame in manifest["frames"]]


CASES = [
    # (capture, fault, frames swapped by name)
    (
        "phase8",
        "pattern and inverse of the coarsest unwrapping bit",
        [("col_gray07", "col_gray07_inv")],
    ),
    ("phase8", "pattern and inverse of a fine unwrapping bit", [("col_gray02", "col_gray02_inv")]),
    (
        "phase8",
        "two unwrapping bit planes",
        [("col_gray05", "col_gray04"), ("col_gray05_inv", "col_gray04_inv")],
    ),
    ("phase8", "a row unwrapping bit", [("row_gray03", "row_gray03_inv")]),
    ("phase8", "two neighbouring phase steps", [("col_phase0_step0", "col_phase0_step1")]),
    ("phase8", "two phase steps apart", [("row_phase0_step2", "row_phase0_step5")]),
    ("phase3", "two of three phase steps", [("col_phase0_step0", "col_phase0_step1")]),
    ("phase3", "a step and an unwrapping bit", [("col_phase0_step0", "col_gray01")]),
    ("triangular6", "two triangles", [("col_tri1", "col_tri2")]),
    ("triangular6", "a triangle bit pair", [("row_gray02", "row_gray02_inv")]),
    ("triangular3", "two of three triangles", [("row_tri0", "row_tri2")]),
]


@pytest.mark.parametrize(("capture", "fault", "swaps"), CASES, ids=[c[1] for c in CASES])
def test_swapped_frames_are_refused_naming_them(captures, tmp_path, capsys, capture, fault, swaps):
    folder = tmp_path / "copy"
    shutil.copytree(captures[capture], folder)
    out = tmp_path / "corr.npz"
    assert main(["decode", str(folder), "--out", str(out)]) == 0  # in order: decodes
    names = _names(folder)
    swapped = [k for a, b in swaps for k in (names.index(a), names.index(b))]
    for a, b in swaps:
        swap_frames(folder, names.index(a), names.index(b))
    out.unlink()
    assert main(["decode", str(folder), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("slscan: error: capture "), err
    assert "out of order" in err[0], err[0]
    said = err[0].split("out of order", 1)[1]
    print(fault, "->", said)
    named = {int(n) for n in re.findall(r"(?<![\d.])(\d+)(?![\d%])", said)}
    # A swapped frame is named (two pairs swapped may be named by either pair).
    assert set(swapped) & named, (swapped, said)
    assert not out.exists()


def test_the_check_reads_the_codecs_frame_layout():
    """The frame names the check relies on are the codecs' own."""
    phase = PhaseShift(1280, 800, steps=8).pattern_names()
    assert phase[2:4] == ["col_gray07", "col_gray07_inv"] and "col_phase0_step7" in phase
    tri = Triangular(1280, 800, steps=6).pattern_names()
    assert "row_tri5" in tri and "row_gray06_inv" in tri
