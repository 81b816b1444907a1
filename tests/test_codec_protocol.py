"""One codec interface: every family implements the Codec protocol, its parameters are
described once (decode/parameters.py: the dataclasses' defaults, the command line's options),
and `slscan patterns FAMILY --help` lists only the options that change its patterns."""

from __future__ import annotations

import dataclasses
import json
import re

import numpy as np
import pytest
from slscan.decode import CODECS, Codec, make_codec
from slscan.decode.parameters import PARAMETERS, PRESETS
from slscan.pipeline.cli import CODEC_NAMES, PATTERN_FAMILIES, main


@pytest.mark.parametrize("family", sorted(CODECS))
def test_every_family_is_a_codec_with_its_parameters_described_once(family):
    codec = make_codec(family, width=640, height=400)
    assert isinstance(codec, Codec)
    assert codec.parameters is PARAMETERS[family]
    fields = {f.name: f for f in dataclasses.fields(codec)}
    for prm in codec.parameters:
        assert prm.name in fields, prm.name
        assert fields[prm.name].default == prm.default, prm.name  # the table is the default
        assert prm.help and prm.help[-1] != "."
    # The manifest's parameters rebuild the same codec, with the same patterns.
    again = make_codec(family, **codec.params())
    assert again == codec
    assert codec.frame_count == len(codec.pattern_names()) == len(codec.patterns())
    assert all(
        np.array_equal(a, b) for a, b in zip(codec.patterns(), again.patterns(), strict=True)
    )


def test_the_command_line_names_the_same_families():
    assert set(CODEC_NAMES) == set(CODECS)
    assert set(PATTERN_FAMILIES) == set(PARAMETERS)


def _help_options(capsys, argv) -> set[str]:
    with pytest.raises(SystemExit):
        main([*argv, "--help"])
    text = capsys.readouterr().out
    return set(re.findall(r"^\s+(--[a-z][a-z0-9-]*)", text, re.M))


@pytest.mark.parametrize("family", PATTERN_FAMILIES)
def test_patterns_help_lists_only_what_changes_the_patterns(capsys, family):
    options = _help_options(capsys, ["patterns", family])
    expected = {p.option for p in PARAMETERS[family] if p.patterns}
    expected |= {f"--{name}" for name in PRESETS.get(family, {})}
    if family in ("phase", "triangular"):
        expected.add("--response-from")
    assert options - {"--help", "--projector", "--out"} == expected
    decode_only = {p.option for p in PARAMETERS[family] if not p.patterns}
    assert not options & decode_only


def test_simulate_offers_every_parameter_of_every_family(capsys):
    options = _help_options(capsys, ["simulate"])
    for family in CODECS:
        assert {p.option for p in PARAMETERS[family]} <= options, family


def test_options_reach_the_codec_and_defaults_come_from_the_codec(tmp_path):
    """`slscan patterns` with options writes the patterns of the codec with those
    parameters; without them, the codec's own defaults."""
    import cv2
    from slscan.decode import PhaseShift, Triangular

    out = tmp_path / "tri"
    argv = ["patterns", "triangular", "--projector", "320x200", "--steps", "3", "--pitch", "20"]
    assert main([*argv, "--precompensate-gamma", "2.2", "--out", str(out)]) == 0
    codec = Triangular(320, 200, steps=3, pitch=20.0, gamma=2.2)
    files = sorted(out.glob("pattern_*.png"))
    assert [f.name.split("_", 2)[2][:-4] for f in files] == codec.pattern_names()
    for f, pattern in zip(files, codec.patterns(), strict=True):
        assert np.array_equal(cv2.imread(str(f), cv2.IMREAD_UNCHANGED), pattern)
    out = tmp_path / "phase"
    assert main(["patterns", "phase", "--projector", "320x200", "--out", str(out)]) == 0
    assert len(list(out.glob("pattern_*.png"))) == PhaseShift(320, 200).frame_count


def test_a_decode_option_is_recorded_in_the_manifest(tmp_path):
    """`simulate` stores the codec's parameters as the codec has them: options given, and
    the defaults of the rest (the manifest rebuilds the codec the capture was made with)."""
    from conftest import roi_rig

    rig = tmp_path / "rig.yml"
    roi_rig(64, 48).save(rig)
    out = tmp_path / "c"
    argv = ["simulate", "--rig", str(rig), "--codec", "xor04", "--edge-margin", "0.2"]
    assert main([*argv, "--integer", "--samples", "1", "--out", str(out)]) == 0
    params = json.loads((out / "capture.json").read_text())["codec"]["params"]
    codec = make_codec("xor04", **params)
    assert codec.code == "xor04" and codec.edge_margin == 0.2 and not codec.subpixel
    assert codec.min_contrast == 0.02  # the default, from the table


def test_an_option_of_another_family_is_refused(capsys):
    """A decode-only or another family's option given to `patterns`: one line."""
    with pytest.raises(SystemExit) as exc:
        main(["patterns", "gray", "--integer", "--out", "x"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("slscan: error:") and "--integer" in err[0]
    assert "slscan: error: slscan" not in err[0] and "(see slscan patterns --help)" in err[0]
