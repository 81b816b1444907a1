"""The inputs a tired user gives, across the commands, in one place: each must end in exactly
one `slscan: error: …` line naming the file, frame, field or option, exit status 2, no
traceback, and no file changed or left behind. All cases run in one Python process (the
driver below) whose stderr is grepped for "Traceback" as a whole."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from conftest import small_rig

# (name, argv with {folder} placeholders, text the one error line must contain)
CASES = [
    # capture manifests
    (
        "manifest: a frame without file",
        ["decode", "{no_file}", "--out", "{out}/c.npz"],
        "frames[3].file",
    ),
    (
        "manifest: a list at the top level",
        ["decode", "{top_list}", "--out", "{out}/c.npz"],
        "capture.json",
    ),
    (
        "manifest: a string version",
        ["decode", "{str_version}", "--out", "{out}/c.npz"],
        "format_version",
    ),
    ("manifest: not JSON", ["decode", "{not_json}", "--out", "{out}/c.npz"], "not valid JSON"),
    ("not a capture folder", ["decode", "{out}", "--out", "{out}/c.npz"], "not a capture folder"),
    (
        "a missing frame",
        ["decode", "{missing_frame}", "--out", "{out}/c.npz"],
        "frame 5 (col_bit09_inv) is missing",
    ),
    (
        "a frame that is not an image",
        ["decode", "{bad_frame}", "--out", "{out}/c.npz"],
        "cannot be read as an image",
    ),
    ("an all-black capture", ["decode", "{black}", "--out", "{out}/c.npz"], "black"),
    # rig files
    (
        "rig: empty",
        ["reconstruct", "{capture}", "--rig", "{empty_rig}", "--out", "{out}/s.ply"],
        "empty.yml",
    ),
    (
        "rig: JSON instead of YAML",
        ["reconstruct", "{capture}", "--rig", "{json_rig}", "--out", "{out}/s.ply"],
        "rig.json",
    ),
    (
        "rig: T in metres",
        ["reconstruct", "{capture}", "--rig", "{metre_rig}", "--out", "{out}/s.ply"],
        "metres",
    ),
    (
        "rig: another camera",
        ["reconstruct", "{capture}", "--rig", "{other_rig}", "--out", "{out}/s.ply"],
        "is for a 320x256 camera but the frames",
    ),
    # scenes and meshes
    (
        "scene: a mesh that is not a mesh",
        ["simulate", "--scene", "{mesh_scene}", "--rig", "{rig}", "--out", "{out}/sim"],
        "mesh.ply is not a PLY mesh file",
    ),
    (
        "scene: a texture that is not an image",
        ["simulate", "--scene", "{texture_scene}", "--rig", "{rig}", "--out", "{out}/sim"],
        "texture.png is not an image",
    ),
    (  # refused by the renderer after the capture folder was begun: no stub stays
        "simulate: a rig with lens distortion",
        ["simulate", "--rig", "{distorted_rig}", "--out", "{out}/sim"],
        "distortion-free lenses",
    ),
    (
        "scene: missing",
        ["simulate", "--scene", "{out}/nope.json", "--out", "{out}/sim"],
        "scene file not found",
    ),
    # options
    (
        "--samples 0",
        ["simulate", "--samples", "0", "--rig", "{rig}", "--out", "{out}/sim"],
        "samples",
    ),
    (
        "--spp 0",
        ["simulate", "--light", "global", "--spp", "0", "--rig", "{rig}", "--out", "{out}/sim"],
        "spp",
    ),
    ("negative seed", ["simulate", "--seed", "-1", "--rig", "{rig}", "--out", "{out}/sim"], "seed"),
    (
        "--poses 0",
        [
            "simulate",
            "--board",
            "chess:9x7:12",
            "--poses",
            "0",
            "--rig",
            "{rig}",
            "--out",
            "{out}/sim",
        ],
        "--poses must be at least 1",
    ),
    (
        "absurd projector",
        ["patterns", "gray", "--projector", "100000x100000", "--out", "{out}/p"],
        "larger than any projector",
    ),
    (
        "--camera-scale 0",
        ["demo", "--single", "--camera-scale", "0", "--out", "{out}/demo"],
        "--camera-scale must be in (0, 4], got 0.0",
    ),
    # outputs
    ("--out a folder where a file goes", ["decode", "{capture}", "--out", "{out}"], "is a folder"),
    (
        "--out in a missing folder",
        ["decode", "{capture}", "--out", "{out}/no/such/c.npz"],
        "is not an existing folder",
    ),
    (
        "--out a file where a folder goes",
        ["simulate", "--rig", "{rig}", "--out", "{afile}"],
        "afile",
    ),
    (
        "--out an existing capture",
        ["simulate", "--rig", "{rig}", "--out", "{capture}"],
        "already holds a capture",
    ),
    # devices
    (
        "capture: no camera",
        [
            "capture",
            "--projector",
            "none",
            "--projector-size",
            "1280x800",
            "--camera",
            "opencv:9",
            "--out",
            "{out}/cap",
        ],
        "no camera at index 9",
    ),
    (
        "capture: camera vs rig",
        [
            "capture",
            "--projector",
            "none",
            "--projector-size",
            "1280x800",
            "--camera",
            "folder:{capture}",
            "--rig",
            "{other_rig}",
            "--out",
            "{out}/cap",
        ],
        "the camera's frames are 160x128",
    ),
    (
        "capture: bad HDR",
        ["capture", "--projector", "sim", "--camera", "sim", "--hdr", "8", "--out", "{out}/cap"],
        "--hdr takes two or more exposures",
    ),
    # other stages
    (
        "register: a missing scan",
        ["register", "{out}/a.npz", "{out}/b.npz", "--out", "{out}/p.json"],
        "a.npz",
    ),
    ("dataset: broken spec", ["dataset", "{broken_spec}", "--out", "{out}/ds"], "spec.json"),
    (
        "calibrate: no views",
        ["calibrate", "{out}", "--board", "chess:9x7:12", "--out", "{out}/rig.yml"],
        "no usable view",
    ),
]

DRIVER = textwrap.dedent(
    """
    import json, sys, traceback
    from slscan.pipeline.cli import main
    results = []
    for argv in json.loads(sys.argv[1]):
        print(f"=== {argv[0]}", file=sys.stderr, flush=True)
        try:
            status = main(argv)
        except SystemExit as exc:
            status = exc.code
        except BaseException:
            traceback.print_exc()
            status = "exception"
        results.append(status)
    print(json.dumps(results))
    """
)


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """A small capture and the broken things made from it."""
    from slscan.pipeline.cli import main as slscan

    root = tmp_path_factory.mktemp("bad")
    rig = root / "rig.yml"
    small_rig(0.125).save(rig)
    capture = root / "capture"
    assert (
        slscan(
            ["simulate", "--rig", str(rig), "--scene", str(_sphere(root)), "--out", str(capture)]
        )
        == 0
    )
    paths = {"rig": rig, "capture": capture}
    manifest = json.loads((capture / "capture.json").read_text())

    def broken(name, edit):
        folder = root / name
        subprocess.run(["cp", "-r", str(capture), str(folder)], check=True)
        m = json.loads(json.dumps(manifest))
        result = edit(m, folder)
        if result is not False:
            (folder / "capture.json").write_text(json.dumps(m if result is None else result))
        paths[name] = folder

    broken("no_file", lambda m, f: m["frames"][3].pop("file") and None)
    broken("top_list", lambda m, f: [m])
    broken("str_version", lambda m, f: m.update(format_version="one"))
    broken("not_json", lambda m, f: (f / "capture.json").write_text("{oops") and False)
    broken("missing_frame", lambda m, f: (f / "frame_005.png").unlink() or False)
    broken("bad_frame", lambda m, f: (f / "frame_007.png").write_text("not a png") and False)

    def black(m, f):
        import cv2
        import numpy as np

        for png in f.glob("frame_*.png"):
            img = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
            cv2.imwrite(str(png), np.zeros_like(img))
        return False

    broken("black", black)
    (root / "empty.yml").write_text("")
    paths["empty_rig"] = root / "empty.yml"
    (root / "rig.json").write_text(json.dumps({"camera_matrix": [1, 2, 3]}))
    paths["json_rig"] = root / "rig.json"
    from dataclasses import replace

    import numpy as np

    small = small_rig(0.125)
    replace(small, t=np.asarray(small.t) / 1000).save(root / "metre.yml")
    paths["metre_rig"] = root / "metre.yml"
    distorted = small.with_camera(replace(small.camera, dist=np.array([0.1, 0, 0, 0, 0.0])))
    distorted.save(root / "distorted.yml")
    paths["distorted_rig"] = root / "distorted.yml"
    small_rig(0.25).save(root / "other.yml")
    paths["other_rig"] = root / "other.yml"
    (root / "mesh.ply").write_text("this is not a mesh\n")
    scene = {"objects": [{"shape": "mesh", "path": "mesh.ply"}]}
    (root / "mesh_scene.json").write_text(json.dumps(scene))
    paths["mesh_scene"] = root / "mesh_scene.json"
    (root / "texture.png").write_text("not an image\n")
    plane = {
        "shape": "plane",
        "point": [0, 0, 560],
        "normal": [0, 0, -1],
        "size": [800, 800],
        "texture": "texture.png",
    }
    (root / "texture_scene.json").write_text(json.dumps({"objects": [plane]}))
    paths["texture_scene"] = root / "texture_scene.json"
    (root / "afile").write_text("x")
    paths["afile"] = root / "afile"
    (root / "spec.json").write_text("{not json")
    paths["broken_spec"] = root / "spec.json"
    out = root / "out"
    out.mkdir()
    paths["out"] = out
    return root, paths


def _sphere(root):
    path = root / "sphere.json"
    path.write_text(
        json.dumps(
            {
                "objects": [
                    {"shape": "sphere", "center": [0, 0, 500], "radius": 40, "albedo": 0.8},
                    {
                        "shape": "plane",
                        "point": [0, 0, 560],
                        "normal": [0, 0, -1],
                        "size": [800, 800],
                        "albedo": 0.5,
                    },
                ]
            }
        )
    )
    return path


def _snapshot(root):
    return {  # every file and folder (an empty folder left behind counts too)
        str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns) if p.is_file() else 0
        for p in root.rglob("*")
    }


def test_every_bad_input_is_one_line_and_changes_nothing(inputs):
    root, paths = inputs
    argvs = [[a.format(**paths) for a in argv] for _, argv, _ in CASES]
    before = _snapshot(root)
    run = subprocess.run(
        [sys.executable, "-c", DRIVER, json.dumps(argvs)],
        capture_output=True,
        text=True,
        env={**os.environ, "DISPLAY": ""},
        timeout=600,
    )
    if os.environ.get("SLSCAN_BAD_INPUT_LOG"):  # for debugging: the whole stderr
        Path(os.environ["SLSCAN_BAD_INPUT_LOG"]).write_text(run.stderr)
    assert "Traceback" not in run.stderr, run.stderr[-3000:]
    statuses = json.loads(run.stdout.strip().splitlines()[-1])
    blocks = run.stderr.split("=== ")[1:]
    assert len(blocks) == len(CASES)
    problems = []
    for (name, _, text), status, block in zip(CASES, statuses, blocks, strict=True):
        lines = [x for x in block.splitlines()[1:] if x.strip() and " eta " not in x]
        errors = [x for x in lines if x.startswith("slscan: error: ")]
        if status != 2 or len(errors) != 1 or text not in errors[0]:
            problems.append(f"{name}: status {status}, stderr {lines}")
    assert not problems, "\n".join(problems)
    assert _snapshot(root) == before  # nothing written, changed or left behind
