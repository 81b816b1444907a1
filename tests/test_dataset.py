"""Synthetic datasets on Dask: determinism across workers, fault tolerance, bad specs.

Every run makes the repository's ``examples/dataset-small.json`` (6 scans at 320×256, about
1.5 s each) and is compared file by file with one serial run made once per module.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from slscan.pipeline.cli import main
from slscan.pipeline.dataset import generate_dataset
from slscan.pipeline.dataset_scan import plan_scan
from slscan.pipeline.dataset_spec import DatasetSpec

REPO = Path(__file__).resolve().parents[1]
SPEC = REPO / "examples" / "dataset-small.json"
SLSCAN = [sys.executable, "-m", "slscan.pipeline.cli"]
BIN = Path(sys.executable).parent


def _bytes_of(folder: Path) -> dict[str, bytes]:
    """Frames and ground truth of every scan, by relative path."""
    files = sorted(folder.glob("scan_*/frame_*.png")) + sorted(
        folder.glob("scan_*/ground_truth.npz")
    )
    return {str(p.relative_to(folder)): p.read_bytes() for p in files}


def _rows(folder: Path) -> list[dict]:
    return [json.loads(line) for line in (folder / "index.jsonl").read_text().splitlines()]


def _assert_same(made: Path, reference: Path) -> None:
    a, b = _bytes_of(made), _bytes_of(reference)
    assert sorted(a) == sorted(b)
    assert len(a) > 6 * 40  # every scan's frames and its ground truth
    different = [name for name in a if a[name] != b[name]]
    assert not different, f"{len(different)} files differ, e.g. {different[:3]}"
    assert [r["status"] for r in _rows(made)] == ["ok"] * 6


@pytest.fixture(scope="module")
def serial(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("dataset") / "serial"
    summary = generate_dataset(DatasetSpec.load(SPEC), out, serial=True)
    assert summary["ok"] == 6 and summary["failed"] == 0
    return out


def test_serial_dataset_holds_every_scan_with_its_draws(serial):
    rows = _rows(serial)
    assert [r["id"] for r in rows] == list(range(6))
    spec = json.loads(SPEC.read_text())
    for r in rows:
        p = r["params"]
        assert 90 <= p["object"]["size_mm"] <= 140
        assert 480 <= p["object"]["distance_mm"] <= 520
        assert p["sensor"]["bits"] in (8, 12)
        assert p["codec"]["name"] in {c["name"] for c in spec["codecs"]}
        assert 2 <= p["sensor"]["read_noise"] <= 8
        folder = serial / r["folder"]
        for name in ("capture.json", "rig.yml", "ground_truth.npz", "correspondence.npz"):
            assert (folder / name).is_file()
        assert (folder / "rangemap.npz").is_file() and (folder / "scan.ply").is_file()
        # Each scan is a usable scan, measured against its own exact ground truth.
        assert r["coverage"] > 0.7, r
        assert r["point_error_mm_median"] < 0.25, r
        assert r["bytes"] > 1e6 and r["seconds"] > 0
    # The draws vary: more than one codec, object and size among six scans.
    assert len({r["params"]["codec"]["name"] for r in rows}) >= 2
    assert len({r["params"]["object"]["source"] for r in rows}) >= 2
    summary = json.loads((serial / "summary.json").read_text())
    assert summary["ok"] == 6 and summary["failed"] == 0


def test_a_scan_depends_only_on_the_seed_and_its_index():
    spec = DatasetSpec.load(SPEC)
    assert plan_scan(spec, 3) == plan_scan(spec, 3)
    assert plan_scan(spec, 3)["digest"] != plan_scan(spec, 4)["digest"]
    other = DatasetSpec.from_dict({**json.loads(SPEC.read_text()), "seed": 1}, SPEC.parent)
    assert plan_scan(other, 3)["digest"] != plan_scan(spec, 3)["digest"]
    # Adding scans leaves the first ones unchanged.
    more = DatasetSpec.from_dict({**json.loads(SPEC.read_text()), "scans": 60}, SPEC.parent)
    assert plan_scan(more, 5)["render_seed"] == plan_scan(spec, 5)["render_seed"]


def _wait_for(condition, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def _in_progress(out: Path) -> list[Path]:
    return [
        d
        for d in out.glob("scan_*")
        if (d / "capture.json").is_file()
        and any(d.glob("frame_*.png"))
        and not (d / "scan.json").is_file()
    ]


def test_a_killed_worker_loses_nothing_on_a_separate_scheduler(serial, tmp_path):
    """A scheduler and two workers started as separate processes (as on a cluster); one
    worker is killed by its PID while it renders: its scan is re-run on the other."""
    scheduler_file = tmp_path / "scheduler.json"
    env = {**os.environ, "DASK_DISTRIBUTED__WORKER__DAEMON": "False"}
    procs = [
        subprocess.Popen(
            [
                str(BIN / "dask"),
                "scheduler",
                "--scheduler-file",
                str(scheduler_file),
                "--port",
                "0",
                "--dashboard-address",
                ":0",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            env=env,
        )
    ]
    try:
        _wait_for(scheduler_file.is_file, 60, "the scheduler")
        workers = [
            subprocess.Popen(
                [
                    str(BIN / "dask"),
                    "worker",
                    "--scheduler-file",
                    str(scheduler_file),
                    "--nthreads",
                    "1",
                    "--no-nanny",
                    "--memory-limit",
                    "3GiB",
                ],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
                env=env,
            )
            for _ in range(2)
        ]
        procs += workers
        out = tmp_path / "cluster"
        driver = subprocess.Popen(
            [*SLSCAN, "dataset", str(SPEC), "--out", str(out), "--scheduler", str(scheduler_file)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        procs.append(driver)
        # Once one scan is finished and others are rendering, both workers are busy.
        _wait_for(lambda: any(out.glob("scan_*/scan.json")) and _in_progress(out), 200, "a scan")
        victim = workers[0]
        victim.send_signal(signal.SIGKILL)
        victim.wait(10)
        stdout, stderr = driver.communicate(timeout=300)
        assert driver.returncode == 0, stderr
        assert "6 of 6 scans ok" in stdout
        _assert_same(out, serial)
        survivors = {r["worker"] for r in _rows(out)}
        assert any(w.endswith(f":{workers[1].pid}") for w in survivors)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(10)


def test_a_killed_driver_resumes_to_the_same_dataset(serial, tmp_path):
    """A 2-worker local cluster (the default for 2 cores, as `--workers 2`), its driver and
    workers SIGKILLed after two scans; `--resume` on a fresh cluster makes the rest. Every
    frame and ground truth equals the serial run's, so the dataset does not depend on the
    number of workers or on which worker made a scan."""
    out = tmp_path / "killed"
    cmd = [*SLSCAN, "dataset", str(SPEC), "--out", str(out), "--workers", "2"]
    driver = subprocess.Popen(
        cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
    )
    try:
        _wait_for(lambda: len(list(out.glob("scan_*/scan.json"))) >= 2, 200, "two scans")
        os.killpg(driver.pid, signal.SIGKILL)  # the driver and its local workers
        driver.wait(10)
    finally:
        if driver.poll() is None:
            os.killpg(driver.pid, signal.SIGKILL)
    finished = {p.parent.name for p in out.glob("scan_*/scan.json")}
    assert 2 <= len(finished) < 6
    stamps = {name: (out / name / "scan.json").stat().st_mtime_ns for name in finished}
    again = subprocess.run([*cmd, "--resume"], capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr
    assert f"{len(finished)} of 6 scans already done" in again.stderr
    assert "Dask: 2 worker(s)" in again.stderr and "dashboard http://" in again.stderr
    assert "6 of 6 scans ok" in again.stdout
    rows = _rows(out)
    assert len({r["worker"] for r in rows}) >= 3  # two clusters, both workers used
    summary = json.loads((out / "summary.json").read_text())
    assert summary["peak_rss_mb"] < 1200  # per worker process (MB), measured 0.62–0.77 GB
    # Finished scans were not made again; the rest were, to the same bytes.
    assert all((out / n / "scan.json").stat().st_mtime_ns == t for n, t in stamps.items())
    _assert_same(out, serial)
    # A resume of a complete dataset makes nothing.
    idle = subprocess.run([*cmd, "--resume"], capture_output=True, text=True, timeout=300)
    assert idle.returncode == 0 and "6 of 6 scans already done" in idle.stderr


def _spec_error(tmp_path: Path, capsys, spec: dict, *extra: str) -> str:
    path = tmp_path / "spec.json"
    path.write_text(json.dumps(spec))
    out = tmp_path / "out"
    assert main(["dataset", str(path), "--out", str(out), "--serial", *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("slscan: error: "), err
    assert not out.exists()  # refused before any work
    return err[-1]


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"codecs": [{"name": "grey"}]}, "codecs[0].name"),
        ({"codecs": [{"name": "phase", "params": {"steps": 2}}]}, "codecs[0]"),
        ({"objects": ["meshes/none.ply"]}, "objects[0]"),
        ({"objects": ["missing_folder/"]}, "objects[0]"),
        ({"object": {"size_mm": [150, 90]}}, "object.size_mm"),
        ({"ambient": [0.05, 0.0]}, "ambient"),
        ({"scans": 0}, "scans"),
        ({"scans": "6"}, "scans"),
        ({"seed": -1}, "seed"),
        ({"sensor": {"bits": 11}}, "sensor.bits"),
        ({"keep": ["frames", "pointcloud"]}, "keep"),
        ({"materials": {}}, "materials"),
        ({"material": {"albedo": 1.5}}, "material.albedo"),
        ({"rigs": ["no_rig.yml"]}, "rigs[0]"),
    ],
)
def test_bad_specs_are_refused_naming_the_field(tmp_path, capsys, change, field):
    spec = {**json.loads(SPEC.read_text()), **change}
    assert f"'{field}'" in _spec_error(tmp_path, capsys, spec)


def test_bad_spec_files_and_folders(tmp_path, capsys):
    assert main(["dataset", str(tmp_path / "none.json"), "--out", str(tmp_path / "o")]) == 2
    assert "not found" in capsys.readouterr().err
    (tmp_path / "broken.json").write_text("{scans: 6")
    assert main(["dataset", str(tmp_path / "broken.json"), "--out", str(tmp_path / "o")]) == 2
    assert "not valid JSON" in capsys.readouterr().err
    (tmp_path / "list.json").write_text("[1, 2]")
    assert main(["dataset", str(tmp_path / "list.json"), "--out", str(tmp_path / "o")]) == 2
    assert "JSON object" in capsys.readouterr().err
    full = tmp_path / "full"
    full.mkdir()
    (full / "notes.txt").write_text("mine")
    assert main(["dataset", str(SPEC), "--out", str(full), "--serial"]) == 2
    assert "not empty" in capsys.readouterr().err
    assert main(["dataset", str(SPEC), "--out", str(full / "notes.txt"), "--serial"]) == 2
    assert "is a file" in capsys.readouterr().err
    assert main(["dataset", str(SPEC), "--out", str(tmp_path / "o"), "--workers", "0"]) == 2
    assert "--workers" in capsys.readouterr().err
    assert (full / "notes.txt").read_text() == "mine"


def test_resume_with_another_spec_is_refused(serial, tmp_path, capsys):
    copy = tmp_path / "copy"
    shutil.copytree(serial, copy)
    other = tmp_path / "other.json"
    other.write_text(json.dumps({**json.loads(SPEC.read_text()), "seed": 99}))
    assert main(["dataset", str(other), "--out", str(copy), "--serial", "--resume"]) == 2
    assert "another spec" in capsys.readouterr().err
    assert main(["dataset", str(SPEC), "--out", str(copy), "--serial"]) == 2
    assert "--resume" in capsys.readouterr().err


def test_a_scan_that_cannot_decode_is_recorded_as_failed_and_the_rest_go_on(tmp_path, capsys):
    """An object drawn far outside the view decodes nothing: that scan fails with the reason
    in the index, the others are made, and the command exits 2 naming the failures."""
    spec = {
        "scans": 3,
        "seed": 4,
        "camera_scale": 0.15,
        "objects": ["sphere"],
        "object": {"size_mm": 100, "distance_mm": 500, "offset_mm": {"choice": [0, 3000]}},
        "codecs": [{"name": "phase", "params": {"steps": 4}}],
        "background": {"probability": 0},
        "keep": ["ground_truth"],
    }
    parsed = DatasetSpec.from_dict(spec)
    outside = {i for i in range(3) if max(plan_scan(parsed, i)["object"]["offset_mm"]) > 0}
    assert 0 < len(outside) < 3  # the seed gives both kinds
    path = tmp_path / "spec.json"
    path.write_text(json.dumps(spec))
    out = tmp_path / "out"
    assert main(["dataset", str(path), "--out", str(out), "--serial"]) == 2
    err = capsys.readouterr().err
    assert f"{len(outside)} scans failed" in err and "index.jsonl" in err
    rows = _rows(out)
    assert {r["id"] for r in rows if r["status"] == "failed"} == outside
    for r in rows:
        folder = out / r["folder"]
        if r["id"] in outside:
            assert "capture is black" in r["error"] and r["attempts"] == 1
            continue
        assert r["status"] == "ok" and r["coverage"] > 0.9
        assert not list(folder.glob("frame_*.png"))  # keep: only the ground truth
        assert (folder / "ground_truth.npz").is_file()
        assert not (folder / "correspondence.npz").exists()
