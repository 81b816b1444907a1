"""The kernels compiled ahead of time (:mod:`slscan.compiled_ahead`, built by ``make``) give
Numba's results array for array, fall back to Numba for argument types they were not built
for and when their sources change, and spare the command line Numba's start-up."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
from conftest import roi_rig
from slscan import compiled, compiled_ahead
from slscan.decode import (
    GrayCode,
    PhaseShift,
    debruijn,
    frame_order,
    gray,
    noise,
    phase_shift,
    subpixel,
    triangular,
)
from slscan.decode.debruijn import DeBruijn
from slscan.decode.triangular import Triangular
from slscan.simulate import RenderSettings, SensorModel, VirtualRig, sphere_scene
from slscan.triangulate import RangeMap, outliers, triangulation

pytest.importorskip("numba")

if compiled_ahead.ahead_of_time_module("decode.gray_kernel") is None:
    if shutil.which("cc") or shutil.which("gcc"):
        # A C compiler is here, so `make` (which the test command runs) built them.
        raise AssertionError(
            "the kernels were not built ahead of time, or their build is stale: run "
            "`make kernels` (python -m slscan.build_kernels) and read its error"
        )
    pytest.skip("no C compiler: the kernels were not built ahead of time", allow_module_level=True)

# The decoders' and triangulation's references to their kernels: (module, attribute, kernel
# module, kernel name or None for the module's whole namespace).
KERNEL_REFERENCES = [
    (gray, "_kernels", "decode.gray_kernel", None),
    (subpixel, "_kernel", "decode.gray_kernel", "refine_lines"),
    (noise, "_binned_levels", "decode.noise_kernel", "binned_levels"),
    (noise, "_pair_samples", "decode.noise_kernel", "pair_samples"),
    (frame_order, "_order_planes", "decode.frame_order_kernel", "order_planes"),
    (phase_shift, "_kernels", "decode.phase_kernel", None),
    (phase_shift, "_kernel", "decode.phase_kernel", "gray_unwrapped_axis"),
    (triangular, "_kernel", "decode.triangular_kernel", "ratio_axis"),
    (debruijn, "_align_rows", "decode.debruijn_kernel", "align_rows"),
    (debruijn, "_interpolate_rows", "decode.debruijn_kernel", "interpolate_rows"),
    (debruijn, "_median_level", "decode.debruijn_kernel", "median_level"),
    (debruijn, "_row_edges", "decode.debruijn_kernel", "row_edges"),
    (triangulation, "_kernel", "triangulate.triangulation_kernel", "optimal_points"),
    (outliers, "_kernels", "triangulate.grid_kernel", None),
]


def _ahead_of_time(monkeypatch) -> None:
    """Point every reference at the builds made ahead of time (as the command line does),
    with Numba's fallback for unlisted types turned into an error: each call must be built."""
    monkeypatch.setattr(compiled, "_prefer_ahead", True)  # correspondence looks up per call

    def no_fallback(self, *args):
        key = tuple(compiled_ahead.argument_type(a) for a in args)
        assert key in self.builds, f"{self} not built for {key}"
        return self.builds[key](*args)

    monkeypatch.setattr(compiled_ahead.AheadOfTimeKernel, "__call__", no_fallback)
    for module, attribute, kernel_module, name in KERNEL_REFERENCES:
        ahead = compiled_ahead.ahead_of_time_module(kernel_module)
        monkeypatch.setattr(module, attribute, ahead if name is None else getattr(ahead, name))


@pytest.fixture(scope="module")
def sphere():
    rig = roi_rig(240, 200)
    return rig, VirtualRig(sphere_scene(), rig, RenderSettings())


def _assert_identical(a, b) -> None:
    for name in ("u", "v", "sigma_u", "sigma_v", "confidence", "mask", "white"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            np.testing.assert_array_equal(x, y, err_msg=name)


@pytest.mark.parametrize(
    "make_codec",
    [
        lambda w, h: GrayCode(w, h),
        lambda w, h: GrayCode(w, h, subpixel=False),
        lambda w, h: GrayCode(w, h, code="xor04"),
        lambda w, h: PhaseShift(w, h, steps=8),
        lambda w, h: Triangular(w, h, steps=6, gamma=2.2),
        lambda w, h: Triangular(w, h, steps=3, gamma=2.2),
    ],
    ids=["gray", "gray-integer", "xor04", "phase-8", "triangular-6", "triangular-3"],
)
@pytest.mark.parametrize("bits", [8, 16])
def test_decoders_match_numba(sphere, make_codec, bits, monkeypatch):
    rig, vr = sphere
    codec = make_codec(*rig.projector.size)
    frames = vr.capture(codec.patterns())
    if bits == 16:
        frames = [(f.astype(np.uint32) * 257).astype(np.uint16) for f in frames]
    numba_corr = codec.decode(frames)
    numba_map = RangeMap.from_correspondence(rig, numba_corr)
    _ahead_of_time(monkeypatch)
    ahead_corr = codec.decode(frames)
    ahead_map = RangeMap.from_correspondence(rig, ahead_corr)
    assert numba_corr.mask.mean() > 0.3  # a real decode
    _assert_identical(ahead_corr, numba_corr)
    for name in ("points", "sigma", "normals", "colors", "rejected"):
        np.testing.assert_array_equal(getattr(ahead_map, name), getattr(numba_map, name))
    # The frame-order check's planes (run by the commands after a Gray decode).
    if isinstance(codec, GrayCode):
        directions = frame_order.expected_directions(rig)
        report = frame_order.check_gray_order(codec, frames, directions=directions)
        monkeypatch.undo()
        assert report == frame_order.check_gray_order(codec, frames, directions=directions)
        assert report.ok


def test_debruijn_matches_numba(monkeypatch):
    rig = roi_rig(240, 200)
    settings = RenderSettings(projector_filter="bilinear", sensor=SensorModel(color=True))
    codec = DeBruijn(*rig.projector.size)
    frames = VirtualRig(sphere_scene(), rig, settings).capture(codec.patterns())
    numba_corr = codec.decode(frames)
    _ahead_of_time(monkeypatch)
    ahead_corr = codec.decode(frames)
    assert numba_corr.mask.mean() > 0.2
    _assert_identical(ahead_corr, numba_corr)


def test_unlisted_types_fall_back_to_numba():
    mask = np.zeros((5, 7), bool)
    mask[1:4, 2:6] = True
    right, down = mask.copy(), mask.copy()
    right[:, -1] = down[-1] = False
    from slscan.triangulate import grid_kernel

    expected = grid_kernel.component_sizes(mask, right, down)
    built = compiled_ahead.ahead_of_time_module("triangulate.grid_kernel").component_sizes
    np.testing.assert_array_equal(built(mask, right, down), expected)
    # Built for no types at all: every call goes to Numba's kernel, with the same result.
    unbuilt = compiled_ahead.AheadOfTimeKernel("triangulate.grid_kernel", "component_sizes", {})
    np.testing.assert_array_equal(unbuilt(mask, right, down), expected)


def test_a_changed_kernel_source_retires_the_build(monkeypatch):
    digests = compiled_ahead.source_digests()
    digests["decode.gray_kernel"] = "0" * 64  # as if gray_kernel.py had been edited
    monkeypatch.setattr(compiled_ahead, "source_digests", lambda: digests)
    compiled_ahead._modules.cache_clear()
    try:
        assert compiled_ahead.ahead_of_time_module("decode.gray_kernel") is None
        monkeypatch.setattr(compiled, "_prefer_ahead", True)
        from slscan.decode import gray_kernel  # Numba's module instead

        assert compiled.kernels("decode.gray_kernel") is gray_kernel
    finally:
        monkeypatch.undo()
        compiled_ahead._modules.cache_clear()
    assert compiled_ahead.ahead_of_time_module("decode.gray_kernel") is not None


def test_the_signature_list_covers_every_kernel():
    listed = json.loads((compiled_ahead.ROOT / "kernel_signatures.json").read_text())
    from slscan.build_kernels import entry_kernels

    for module in compiled.KERNEL_MODULES:
        kernels = entry_kernels(__import__(f"slscan.{module}", fromlist=["_"]))
        assert set(listed[module]) == set(kernels), module


SIMULATE = [sys.executable, "-m", "slscan.pipeline.cli", "simulate"]
COMMAND = """
import sys
from slscan.pipeline.cli import main
status = main(sys.argv[1:])
print("numba imported:", "numba" in sys.modules)
sys.exit(status)
"""


@pytest.mark.parametrize("codec", ["gray", "phase"])
def test_commands_run_without_numba(tmp_path, codec):
    rig_file = tmp_path / "rig.yml"
    roi_rig(160, 128).save(rig_file)
    capture = tmp_path / "capture"
    subprocess.run(
        [*SIMULATE, "--rig", str(rig_file), "--codec", codec, "--out", str(capture)],
        check=True,
        capture_output=True,
    )
    outputs = {}
    for label, env in (("ahead", {}), ("numba", {"SLSCAN_NO_AOT": "1"})):
        for command, out in (("decode", "corr.npz"), ("reconstruct", "scan.ply")):
            path = tmp_path / f"{label}_{out}"
            run = subprocess.run(
                [sys.executable, "-c", COMMAND, command, str(capture), "--out", str(path)],
                capture_output=True,
                text=True,
                env={**os.environ, **env},
            )
            assert run.returncode == 0, run.stderr
            assert f"numba imported: {label == 'numba'}" in run.stdout, (label, command)
            outputs[label, out] = path
    ahead, numba = (dict(np.load(outputs[label, "corr.npz"])) for label in ("ahead", "numba"))
    assert ahead.keys() == numba.keys()
    for name in ahead:
        np.testing.assert_array_equal(ahead[name], numba[name], err_msg=name)
    scans = [outputs[label, "scan.ply"].read_bytes() for label in ("ahead", "numba")]
    assert scans[0] == scans[1] and len(scans[0]) > 100_000
