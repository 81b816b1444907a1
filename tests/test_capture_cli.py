"""Capture folders, the command line end to end, and clear errors for bad input."""

from __future__ import annotations

import json
import re
import shutil

import cv2
import numpy as np
import pytest
from conftest import roi_rig, small_rig, swap_frames
from slscan.acquisition import CaptureError, CaptureWriter, read_capture
from slscan.decode import Correspondence, GrayCode
from slscan.pipeline import jobs
from slscan.pipeline.cli import build_parser, main
from slscan.simulate import RenderSettings, plane_scene
from slscan.triangulate import Rig, read_ply

SCENE = {
    "ambient": 0.02,
    "objects": [
        {
            "shape": "plane",
            "point": [0, 0, 560],
            "normal": [0, 0, -1],
            "size": [800, 800],
            "albedo": 0.6,
        },
        {"shape": "sphere", "center": [0, 0, 500], "radius": 30, "albedo": 0.8},
    ],
}


def _simulate(root, codec: str):
    """A capture folder written by `slscan simulate` of SCENE with a small rig."""
    rig_path = root / "rig.yml"
    roi_rig(160, 128).save(rig_path)
    scene_path = root / "scene.json"
    scene_path.write_text(json.dumps(SCENE))
    out = root / "capture"
    args = ["simulate", "--scene", str(scene_path), "--rig", str(rig_path), "--codec", codec]
    assert main([*args, "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def cli_capture(tmp_path_factory):
    """A Gray-code capture folder written by `slscan simulate` with a small rig."""
    return _simulate(tmp_path_factory.mktemp("cli"), "gray")


@pytest.fixture(scope="module")
def xor_capture(tmp_path_factory):
    """The same scene and rig as cli_capture, under XOR-04 codes."""
    return _simulate(tmp_path_factory.mktemp("xor"), "xor04")


def _copy(capture, tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(capture, dst)
    return dst


def test_simulate_writes_a_capture_folder(cli_capture):
    manifest = json.loads((cli_capture / "capture.json").read_text())
    assert manifest["format"] == "slscan-capture" and manifest["format_version"] == 1
    assert manifest["codec"]["name"] == "gray"
    assert manifest["codec"]["params"]["width"] == 1280
    assert manifest["complete"] is True
    assert len(manifest["frames"]) == 44
    assert manifest["frames"][0]["pattern"] == "white"
    assert all(f["timestamp"] is not None for f in manifest["frames"])
    assert manifest["rig"] == "rig.yml" and manifest["ground_truth"] == "ground_truth.npz"
    capture = read_capture(cli_capture)
    assert capture.size == (160, 128) and capture.frames[0].dtype == np.uint8
    with np.load(cli_capture / "ground_truth.npz") as gt:
        for key in (
            "u",
            "v",
            "depth",
            "points",
            "world_points",
            "normals",
            "hit_mask",
            "lit_mask",
            "pose",
        ):
            assert key in gt
        assert gt["u"].shape == (128, 160)


def test_decode_and_reconstruct_from_the_command_line(cli_capture, tmp_path):
    corr_path = tmp_path / "corr.npz"
    assert main(["decode", str(cli_capture), "--out", str(corr_path), "--pictures"]) == 0
    corr = Correspondence.load(corr_path)
    assert corr.mask.mean() > 0.9
    assert (tmp_path / "corr_u.png").is_file() and (tmp_path / "corr_confidence.png").is_file()
    ply = tmp_path / "scan.ply"
    assert main(["reconstruct", str(cli_capture), "--out", str(ply)]) == 0
    cloud = read_ply(ply)
    # Every decoded pixel is a point, but for the few flying or isolated ones rejected.
    assert 0.99 * corr.mask.sum() <= len(cloud.points) <= corr.mask.sum()
    assert cloud.normals is not None and "confidence" in cloud.scalars
    mesh = tmp_path / "mesh.ply"
    assert (
        main(
            [
                "reconstruct",
                str(cli_capture),
                "--rig",
                str(cli_capture / "rig.yml"),
                "--out",
                str(mesh),
                "--mesh",
            ]
        )
        == 0
    )
    assert len(read_ply(mesh).faces) > len(cloud.points)


def test_patterns_command_writes_pngs(tmp_path):
    out = tmp_path / "pats"
    assert main(["patterns", "gray", "--projector", "64x32", "--out", str(out)]) == 0
    files = sorted(out.glob("*.png"))
    assert len(files) == GrayCode(64, 32).frame_count == 2 + 2 * (6 + 5)
    img = cv2.imread(str(files[2]), cv2.IMREAD_UNCHANGED)
    assert img.shape == (32, 64) and set(np.unique(img)) == {0, 255}


def test_the_command_line_starts_without_the_heavy_modules():
    """`slscan --help` and a bad option answer without importing SciPy, Numba, Mitsuba or
    OpenCV (the commands import what they use), and the names the parser offers are the
    library's own."""
    import subprocess
    import sys

    from slscan.acquisition.capture_folder import LAYOUTS
    from slscan.decode import CODECS
    from slscan.pipeline import cli

    assert cli.CODEC_NAMES == tuple(CODECS) and cli.LAYOUT_NAMES == LAYOUTS
    probe = (
        "import sys\n"
        "from slscan.pipeline.cli import main\n"
        "try:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
        "heavy = ('scipy', 'numba', 'mitsuba', 'cv2', 'pymeshlab', 'skimage', 'distributed')\n"
        "print(sorted({m.split('.')[0] for m in sys.modules} & set(heavy)))\n"
    )
    run = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip().splitlines()[-1] == "[]"


@pytest.mark.parametrize(
    "command", ["rig", "patterns", "simulate", "decode", "reconstruct", "demo"]
)
def test_every_subcommand_has_help(command, capsys):
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args([command, "--help"])
    assert exc.value.code == 0
    assert "usage: slscan" in capsys.readouterr().out


# ---------------------------------------------------------------------- bad input
def _error(capsys, argv) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("slscan: error: ") and "\n" not in err
    return err


def test_missing_frame(cli_capture, tmp_path, capsys):
    cap = _copy(cli_capture, tmp_path)
    (cap / "frame_017.png").unlink()
    err = _error(capsys, ["decode", str(cap), "--out", str(tmp_path / "c.npz")])
    assert "frame 17 (col_bit03_inv) is missing: frame_017.png" in err


def test_mixed_frame_sizes(cli_capture, tmp_path, capsys):
    cap = _copy(cli_capture, tmp_path)
    cv2.imwrite(str(cap / "frame_005.png"), np.zeros((10, 20), np.uint8))
    err = _error(capsys, ["decode", str(cap), "--out", str(tmp_path / "c.npz")])
    assert "frame 5 (col_bit09_inv) (frame_005.png) is 20x10 but frame 0 is 160x128" in err


@pytest.mark.parametrize(
    ("change", "said"),
    [
        (lambda f: f.astype(np.uint16) * 257, "is uint16 but frame 0 is uint8"),
        (lambda f: cv2.cvtColor(f, cv2.COLOR_GRAY2BGR), "is a colour image but frame 0 is grey"),
    ],
    ids=["bit depth", "channels"],
)
def test_frames_of_mixed_types(cli_capture, tmp_path, capsys, change, said):
    """The frames read into one stack: a frame of another bit depth or with colour channels
    among grey ones is refused naming it (not stacked, not decoded)."""
    cap = _copy(cli_capture, tmp_path)
    frame = cv2.imread(str(cap / "frame_005.png"), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(cap / "frame_005.png"), change(frame))
    err = _error(capsys, ["decode", str(cap), "--out", str(tmp_path / "c.npz")])
    assert f"frame 5 (col_bit09_inv) (frame_005.png) {said}" in err
    assert not (tmp_path / "c.npz").exists()


def test_unreadable_frame(cli_capture, tmp_path, capsys):
    cap = _copy(cli_capture, tmp_path)
    (cap / "frame_003.png").write_bytes(b"not a png")
    err = _error(capsys, ["decode", str(cap), "--out", str(tmp_path / "c.npz")])
    assert "frame 3 (col_bit10_inv) cannot be read as an image" in err


def test_all_black_capture(cli_capture, tmp_path, capsys):
    cap = _copy(cli_capture, tmp_path)
    for png in cap.glob("frame_*.png"):
        cv2.imwrite(str(png), np.zeros((128, 160), np.uint8))
    err = _error(capsys, ["reconstruct", str(cap), "--out", str(tmp_path / "s.ply")])
    assert "the capture is black" in err


def test_nothing_decoded_is_an_error_with_the_likely_cause(cli_capture, tmp_path, capsys):
    """White and black fine, but every inverse frame a copy of its pattern (a broken
    capture loop): no pixel decodes, and that is an error naming the capture and the likely
    cause (here the frame-order check's: every pair breaks pattern + inverse = white +
    black), with no file written (it used to write an empty correspondence, exit 0)."""
    cap = _copy(cli_capture, tmp_path)
    manifest = json.loads((cap / "capture.json").read_text())
    files = {f["pattern"]: f["file"] for f in manifest["frames"]}
    for pattern, name in files.items():
        if pattern.endswith("_inv"):
            shutil.copy(cap / files[pattern.removesuffix("_inv")], cap / name)
    out = tmp_path / "c.npz"
    err = _error(capsys, ["decode", str(cap), "--out", str(out)])
    assert "look out of order" in err and "pattern + inverse differs" in err
    assert not out.exists()
    err = _error(capsys, ["reconstruct", str(cap), "--out", str(tmp_path / "s.ply")])
    assert "look out of order" in err and not (tmp_path / "s.ply").exists()


def test_rig_resolution_mismatch(cli_capture, tmp_path, capsys):
    other = tmp_path / "other.yml"
    small_rig(0.25).save(other)
    err = _error(
        capsys,
        ["reconstruct", str(cli_capture), "--rig", str(other), "--out", str(tmp_path / "s.ply")],
    )
    assert "is for a 320x256 camera but the frames" in err and "are 160x128" in err


def test_unknown_codec_and_wrong_frame_count(cli_capture, tmp_path, capsys):
    cap = _copy(cli_capture, tmp_path)
    manifest = json.loads((cap / "capture.json").read_text())
    manifest["codec"]["name"] = "zebra"
    (cap / "capture.json").write_text(json.dumps(manifest))
    err = _error(capsys, ["decode", str(cap), "--out", str(tmp_path / "c.npz")])
    assert "unknown codec 'zebra'" in err
    manifest["codec"]["name"] = "gray"
    manifest["frames"] = manifest["frames"][:40]
    (cap / "capture.json").write_text(json.dumps(manifest))
    err = _error(capsys, ["decode", str(cap), "--out", str(tmp_path / "c.npz")])
    assert "expected 44 frames for this codec, got 40" in err


def test_not_a_capture_and_missing_rig(tmp_path, capsys):
    err = _error(capsys, ["decode", str(tmp_path), "--out", str(tmp_path / "c.npz")])
    assert "is not a capture folder: no capture.json" in err
    err = _error(
        capsys, ["simulate", "--scene", str(tmp_path / "none.json"), "--out", str(tmp_path / "x")]
    )
    assert "scene file not found" in err


# ---------------------------------------------------------------------- crash safety
def test_interrupted_capture_keeps_frames_and_resumes(tmp_path):
    rig = small_rig(0.125)
    codec = GrayCode(*rig.projector.size)
    settings = RenderSettings(seed=3)
    reference = jobs.simulate_capture(plane_scene(), rig, codec, tmp_path / "ref", settings)

    class Crash(RuntimeError):
        pass

    original = CaptureWriter.write_frame
    calls = {"n": 0}

    def crashing_write(self, index, image, timestamp=None, **kwargs):
        if calls["n"] == 20:
            raise Crash("power cut")
        calls["n"] += 1
        original(self, index, image, timestamp, **kwargs)

    out = tmp_path / "cap"
    CaptureWriter.write_frame = crashing_write
    try:
        with pytest.raises(Crash):
            jobs.simulate_capture(plane_scene(), rig, codec, out, settings)
    finally:
        CaptureWriter.write_frame = original
    manifest = json.loads((out / "capture.json").read_text())
    written = [f for f in manifest["frames"] if f["timestamp"] is not None]
    assert len(written) == 20 and manifest["complete"] is False
    assert all((out / f["file"]).is_file() for f in written)
    assert not list(out.glob(".*.part"))  # no half-written files left behind
    with pytest.raises(CaptureError, match=r"frame 20 \(col_bit01\) is missing.*resume"):
        read_capture(out)
    with pytest.raises(CaptureError, match="already holds a capture"):
        jobs.simulate_capture(plane_scene(), rig, codec, out, settings)
    # Resuming renders only the missing frames; the result equals an uninterrupted capture.
    before = (out / "frame_000.png").stat().st_mtime_ns
    jobs.simulate_capture(plane_scene(), rig, codec, out, settings, resume=True)
    assert (out / "frame_000.png").stat().st_mtime_ns == before
    a, b = read_capture(reference), read_capture(out)
    assert all(np.array_equal(x, y) for x, y in zip(a.frames, b.frames, strict=True))
    assert Rig.load(out / "rig.yml").camera.size == (160, 128)


def test_resume_must_continue_the_same_capture(tmp_path):
    """A half-done capture resumed with another seed, scene or rig is refused, naming what
    differs, and its files stay as they were; resuming a complete capture renders nothing;
    a stub that a run left before its first frame does not block the next run."""
    rig = small_rig(0.125)
    codec = GrayCode(*rig.projector.size)
    out = tmp_path / "cap"
    original = CaptureWriter.write_frame

    def stop_after_five(self, index, image, timestamp=None, **kwargs):
        if index == 5:
            raise KeyboardInterrupt
        original(self, index, image, timestamp, **kwargs)

    CaptureWriter.write_frame = stop_after_five
    try:
        with pytest.raises(KeyboardInterrupt):
            jobs.simulate_capture(plane_scene(), rig, codec, out, RenderSettings(seed=3))
    finally:
        CaptureWriter.write_frame = original
    manifest = (out / "capture.json").read_text()
    for kwargs, what in (
        ({"settings": RenderSettings(seed=4)}, "seed 3, now 4"),
        ({"scene": plane_scene(distance=450)}, "scene_sha256"),
        ({"rig": small_rig(0.125).with_camera(small_rig(0.25).camera)}, "rig_sha256"),
    ):
        args = {"scene": plane_scene(), "rig": rig, "settings": RenderSettings(seed=3)}
        args.update(kwargs)
        with pytest.raises(CaptureError, match=f"cannot resume .*{what}"):
            jobs.simulate_capture(
                args["scene"], args["rig"], codec, out, args["settings"], resume=True
            )
        assert (out / "capture.json").read_text() == manifest
    jobs.simulate_capture(plane_scene(), rig, codec, out, RenderSettings(seed=3), resume=True)
    stamp = (out / "ground_truth.npz").stat().st_mtime_ns
    jobs.simulate_capture(plane_scene(), rig, codec, out, RenderSettings(seed=3), resume=True)
    assert (out / "ground_truth.npz").stat().st_mtime_ns == stamp  # nothing re-rendered
    stub = tmp_path / "stub"
    CaptureWriter(stub, "gray", codec.params(), codec.pattern_names())  # a run that died here
    jobs.simulate_capture(plane_scene(), rig, codec, stub, RenderSettings(seed=3))
    assert read_capture(stub).manifest["complete"]


@pytest.mark.parametrize("layout", ["manifest", "plain folder"])
def test_every_camera_bit_depth_decodes_alike(tmp_path, layout):
    """Frames of a 10-, 12- or 14-bit camera stored in 16-bit PNGs decode like 8- and 16-bit
    ones: coverage within 1 % and column error RMS within 10 % of the 16-bit capture's. The
    depth comes from the manifest, or from the values for a plain folder of frames."""
    from slscan.acquisition.capture_folder import expand_bit_depth
    from slscan.pipeline.jobs import decode_capture, simulate_capture
    from slscan.simulate import plane_scene
    from slscan.simulate.ground_truth import GroundTruth
    from slscan.simulate.radiometry import SensorModel
    from slscan.simulate.renderer import RenderSettings

    rig = small_rig(0.25)
    codec = GrayCode(*rig.projector.size)
    scores = {}
    for bits in (8, 10, 12, 14, 16):
        out = tmp_path / f"bits{bits}"
        settings = RenderSettings(sensor=SensorModel(bits=bits), seed=1)
        simulate_capture(plane_scene(), rig, codec, out, settings)
        capture = read_capture(out)
        if layout == "plain folder":  # no recorded depth: inferred from the values
            files = [out / f["file"] for f in capture.manifest["frames"]]
            capture.frames = expand_bit_depth([cv2.imread(str(f), -1) for f in files])
        corr = decode_capture(capture)
        gt = GroundTruth.load(out / "ground_truth.npz")
        lit = gt.lit_mask
        ok = corr.mask & lit
        rms = float(np.sqrt(np.mean((corr.u[ok] - gt.u[ok]) ** 2)))
        scores[bits] = (ok.sum() / lit.sum(), rms)
    print(scores)
    coverage16, rms16 = scores[16]
    assert coverage16 > 0.86  # measured 0.878 (a quarter-resolution camera, lens blur)
    for bits, (coverage, rms) in scores.items():
        assert abs(coverage - coverage16) < 0.01, bits
        if bits > 8:  # 8 bits quantise more coarsely
            assert rms < 1.1 * rms16, bits


def test_pictures_are_written_whole_or_not_at_all(tmp_path):
    """A picture that cannot be encoded leaves the previous one as it was, and no stub."""
    from slscan.pipeline.pictures import write_png

    path = tmp_path / "map.png"
    write_png(path, np.full((4, 5, 3), 7, np.uint8))
    before = path.read_bytes()
    with pytest.raises((ValueError, cv2.error)):
        write_png(path, np.zeros((0, 0, 3), np.uint8))
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["map.png"]
    assert cv2.imread(str(path)).shape == (4, 5, 3)


def test_simulate_without_a_scene_and_absurd_sizes(tmp_path, capsys):
    """No --scene: the demo's scene, said so. Sizes and counts that cannot work are refused
    before any work, naming the option."""
    rig = tmp_path / "rig.yml"
    small_rig(0.125).save(rig)
    out = tmp_path / "cap"
    assert main(["simulate", "--rig", str(rig), "--out", str(out)]) == 0
    assert "built-in demo scene" in capsys.readouterr().out
    assert read_capture(out).manifest["complete"]
    err = _error(capsys, ["patterns", "gray", "--projector", "16000x16000", "--out", str(out)])
    assert "--projector 16000x16000" in err and "GiB" in err
    err = _error(capsys, ["simulate", "--board", "chess:9x7:12", "--poses", "0", "--out", str(out)])
    assert "--poses must be at least 1" in err
    with pytest.raises(SystemExit):
        main(["patterns", "gray", "--projector", "100000x100000", "--out", str(out)])
    assert "larger than any projector" in capsys.readouterr().err


def test_one_error_type_for_bad_input_and_bugs_keep_their_traceback(monkeypatch, capsys):
    """Every stage's bad-input error is a SlscanError (printed in one line, exit 2); any other
    exception is a bug and propagates with its traceback."""
    from slscan.acquisition.capture_folder import CaptureError
    from slscan.decode import CodecError, FrameError
    from slscan.errors import SlscanError
    from slscan.pipeline import cli
    from slscan.pipeline.dataset import DatasetError
    from slscan.pipeline.dataset_spec import DatasetSpecError
    from slscan.registration import RegistrationError
    from slscan.simulate import SceneError
    from slscan.triangulate import BoardError, CalibrationError, RigFileError
    from slscan.triangulate.ply import PlyError
    from slscan.triangulate.rangemap import RangeMapError
    from slscan.triangulate.triangulation import TriangulationError

    stage_errors = [
        CaptureError, CodecError, FrameError, DatasetError, DatasetSpecError, RegistrationError,
        SceneError, BoardError, CalibrationError, RigFileError, PlyError, RangeMapError,
        TriangulationError,
    ]  # fmt: skip
    assert all(issubclass(e, SlscanError) for e in stage_errors)

    def bad_input(args):
        raise RigFileError("rig x.yml: camera_matrix is not 3x3")

    monkeypatch.setattr(cli, "cmd_rig_default", bad_input)
    assert cli.main(["rig", "default"]) == 2
    assert capsys.readouterr().err == "slscan: error: rig x.yml: camera_matrix is not 3x3\n"

    def bug(args):
        raise ValueError("a bug, not bad input")

    monkeypatch.setattr(cli, "cmd_rig_default", bug)
    with pytest.raises(ValueError, match="a bug"):
        cli.main(["rig", "default"])


@pytest.mark.parametrize("code", ["gray", "xor04"])
@pytest.mark.parametrize(
    ("fault", "pairs", "named"),
    [
        # frames 2.. are the column bits, most significant first, pattern then inverse
        ("pattern and inverse of a column bit", [(10, 11)], ["10", "11"]),
        ("pattern and inverse of the finest column bit", [(22, 23)], ["22", "23"]),
        ("two column bit planes", [(14, 16), (15, 17)], ["14", "15", "16", "17"]),
        ("pattern and inverse of a row bit", [(30, 31)], ["30", "31"]),
        ("patterns of two bits", [(6, 12)], ["6", "7", "12", "13"]),
        # Neighbouring planes swapped move whole blocks, as a depth edge does: only undoing
        # the swap tells (passed as regular before the check tried swaps there).
        ("two neighbouring column bit planes", [(6, 8), (7, 9)], ["6", "7", "8", "9"]),
        ("two row bit planes", [(28, 30), (29, 31)], ["28", "29", "30", "31"]),
    ],
)
def test_frames_out_of_order_are_refused_naming_them(
    cli_capture, xor_capture, tmp_path, capsys, code, fault, pairs, named
):
    """A swapped pattern/inverse pair, two swapped bit planes or two swapped patterns decode
    to a confident wrong map; the capture is refused, naming the frames (the correct one
    decodes: test_decode_and_reconstruct_from_the_command_line)."""
    folder = _copy(cli_capture if code == "gray" else xor_capture, tmp_path)
    assert main(["decode", str(folder), "--out", str(tmp_path / "ok.npz")]) == 0
    for i, j in pairs:
        swap_frames(folder, i, j)
    out = tmp_path / "corr.npz"
    assert main(["decode", str(folder), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("slscan: error: capture "), err
    assert "out of order" in err[0]
    said = err[0].split("out of order", 1)[1]
    for frame in named:
        assert re.search(rf"(?<![\d_(]){frame}(?![\d%)])", said), (frame, said)
    assert not out.exists()


@pytest.mark.parametrize(
    ("edit", "field"),
    [
        (lambda m: m["frames"][3].pop("file"), "frames[3].file"),
        (lambda m: m["frames"][2].update(file=17), "frames[2].file"),
        (lambda m: m.update(frames={"a": 1}), "frames"),
        (lambda m: m.update(format_version="1"), "format_version"),
        (lambda m: m.update(codec="gray"), "codec"),
        (lambda m: m["codec"].update(params=[1]), "codec.params"),
        (lambda m: m.update(rig=3), "rig"),
        (lambda m: m.update(camera=[]), "camera"),
    ],
)
def test_malformed_manifest_names_the_field(cli_capture, tmp_path, capsys, edit, field):
    """A hand-edited manifest: one line naming the field, never a KeyError or TypeError."""
    folder = _copy(cli_capture, tmp_path)
    manifest = json.loads((folder / "capture.json").read_text())
    edit(manifest)
    (folder / "capture.json").write_text(json.dumps(manifest))
    assert main(["decode", str(folder), "--out", str(tmp_path / "c.npz")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("slscan: error: "), err
    assert f"'{field}'" in err[0]


def test_manifest_that_is_not_an_object(cli_capture, tmp_path, capsys):
    folder = _copy(cli_capture, tmp_path)
    (folder / "capture.json").write_text("[1, 2]")
    assert main(["decode", str(folder), "--out", str(tmp_path / "c.npz")]) == 2
    assert "must be a JSON object" in capsys.readouterr().err


def test_arguments_are_checked_before_any_work(cli_capture, tmp_path, capsys):
    """A negative seed, or an --out whose folder is missing or which is a folder: one line,
    before anything is rendered or decoded, and no stub left behind."""
    cases = [
        (["simulate", "--seed", "-1", "--samples", "1", "--out", str(tmp_path / "c")], "seed"),
        (["decode", str(cli_capture), "--out", str(tmp_path / "no" / "c.npz")], "existing folder"),
        (["decode", str(cli_capture), "--out", str(tmp_path)], "is a folder"),
        (["reconstruct", str(cli_capture), "--out", str(tmp_path / "no" / "s.ply")], "folder"),
    ]
    for argv, message in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("slscan: error: ") and message in err[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == []
