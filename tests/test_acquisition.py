"""The capture session on the simulated rig: display latency, jitter, buffered stale frames,
torn frames, a settle time too short; the naive "show, sleep 100 ms, read" loop beside it;
latency calibration. A virtual clock makes each capture take no wall time, and the
simulator's record of what each frame saw is the yardstick (not the session's own checks).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from slscan.acquisition.capture_folder import CaptureError, CaptureWriter, read_capture
from slscan.acquisition.devices import VirtualClock
from slscan.acquisition.latency import calibrate_latency
from slscan.acquisition.session import NAIVE, CaptureSession, SyncPolicy
from slscan.acquisition.simulated import SimCamera, SimProjector
from slscan.decode import make_codec
from slscan.simulate import VirtualRig, sphere_scene
from slscan.simulate.renderer import RenderSettings
from slscan.triangulate import default_rig

LATENCIES = (0.0, 0.03, 0.08, 0.2)
JITTER = 0.005
CAMERA_PERIOD = 1 / 29.97  # a free-running camera (its clock drifts against the display's),
# exposing 90 % of each period
GAMMA = 2.2  # the virtual projector's response


@pytest.fixture(scope="module")
def virtual():
    """A sphere seen by a 128×102 camera through a 320×200 projector (few texels, so the
    20 latency × buffer combinations of two codecs render in seconds)."""
    rig = default_rig()
    rig = replace(rig.with_camera(rig.camera.scaled(0.1)), projector=rig.projector.scaled(0.25))
    vr = VirtualRig(sphere_scene(), rig, RenderSettings(seed=5))
    vr.precompute()
    return vr


def codecs(rig):
    w, h = rig.projector.size
    # Phase patterns pre-compensated for the projector's gamma, as the README advises.
    return {
        "gray": make_codec("gray", width=w, height=h),
        "phase": make_codec("phase", width=w, height=h, gamma=GAMMA),
    }


def run(virtual, codec, folder, policy, latency=0.0, buffered=0, seed=0, **camera):
    clock = VirtualClock()
    jitter = JITTER if latency else 0.0
    projector = SimProjector(
        virtual.rig.projector.size, clock, latency=latency, jitter=jitter, seed=seed
    )
    cam = SimCamera(
        virtual,
        projector,
        clock,
        CAMERA_PERIOD,
        buffered=buffered,
        phase=0.0123,
        seed=seed,
        **camera,
    )
    writer = CaptureWriter(folder, codec.name, codec.params(), codec.pattern_names())
    session = CaptureSession(projector, cam, clock, policy)
    t0 = clock.now()
    records = session.capture(codec.patterns(), writer)
    writer.finish()
    wrong = [i for i, r in enumerate(records) if cam.records[r["sequence"]].pattern() != i]
    return records, wrong, session, (clock.now() - t0) / len(records)


def test_every_frame_matches_its_pattern_at_any_latency_and_buffering(virtual, tmp_path):
    """Latency 0–200 ms (± 5 ms), 0–4 stale buffered frames: with the settle time the
    latency calibration gives, every frame saw its own pattern alone (the simulator's record)
    and equals the ideal capture's frame byte for byte, so it decodes identically. The naive
    loop through the same simulator gets frames wrong wherever a buffer holds old frames or
    the latency exceeds its 100 ms."""
    for name, codec in codecs(virtual.rig).items():
        patterns = codec.patterns()
        ideal = [virtual.frame(p, i) for i, p in enumerate(patterns)]
        decoded = codec.decode(ideal)
        for latency in LATENCIES:
            settle = latency + JITTER + 1 / 60  # what calibrate_latency gives (tested below)
            for buffered in range(5):
                out = tmp_path / f"{name}-{latency}-{buffered}"
                policy = SyncPolicy(settle=settle, gamma=GAMMA)
                records, wrong, session, per = run(virtual, codec, out, policy, latency, buffered)
                assert wrong == [], (name, latency, buffered)
                assert session.retakes == 0
                # per pattern: the vsync, the settle time, at most one frame period waiting
                # for the next exposure to begin, and the exposure
                assert per <= 1 / 60 + settle + CAMERA_PERIOD + 0.9 * CAMERA_PERIOD
                frames = read_capture(out).frames
                assert all(np.array_equal(a, b) for a, b in zip(frames, ideal, strict=True))
                assert all(r["check"]["ok"] for r in records)
                # every inverse and every later phase step by a relation, the rest against the
                # frame before
                kinds = [r["check"]["check"] for r in records]
                assert kinds.count("relation") >= 0.4 * len(kinds), kinds
                if buffered == 0 and latency == 0.2:
                    got = codec.decode(frames)
                    assert np.array_equal(got.mask, decoded.mask)
                    assert np.array_equal(got.u[got.mask], decoded.u[decoded.mask])
                if buffered not in (0, 3):
                    continue
                _, naive_wrong, _, _ = run(
                    virtual, codec, tmp_path / "naive", NAIVE, latency, buffered
                )
                (tmp_path / "naive" / "capture.json").unlink()
                # Between these two the outcome depends on the camera's phase (the next frame
                # after 100 ms may have begun before the light changed).
                if buffered or latency > NAIVE.settle:
                    assert len(naive_wrong) >= len(patterns) // 2, (name, latency, buffered)
                elif latency + JITTER < NAIVE.settle - 0.9 * CAMERA_PERIOD:
                    assert naive_wrong == []


def test_a_settle_time_too_short_is_caught_and_retried(virtual, tmp_path):
    """Settle 10 ms against an 80 ms latency: the checks see the stale frames, the session
    retakes them at a growing settle time, keeps the one that worked and only right frames
    (the record says how often); with no retries allowed it stops naming the frame instead
    of keeping it."""
    for name, codec in codecs(virtual.rig).items():
        policy = SyncPolicy(settle=0.01, gamma=GAMMA)
        records, wrong, session, _ = run(virtual, codec, tmp_path / name, policy, 0.08, 2)
        assert wrong == []
        assert 1 <= session.retakes <= 4  # the settle time that worked is kept
        assert sum(r["retries"] for r in records) == session.retakes
        assert session.settle > 0.03
        with pytest.raises(CaptureError, match=r"frame \d+ failed verification 1 times"):
            run(virtual, codec, tmp_path / f"{name}-strict", replace(policy, retries=0), 0.08, 2)


def test_torn_and_dropped_frames_are_never_kept(virtual, tmp_path):
    codec = codecs(virtual.rig)["gray"]
    policy = SyncPolicy(settle=0.08 + JITTER + 1 / 60, retries=8)
    _, wrong, session, _ = run(
        virtual, codec, tmp_path / "torn", policy, 0.08, 1, seed=3, torn_rate=0.2, drop_rate=0.1
    )
    assert wrong == []
    assert session.retakes >= 3  # about one frame in five was torn


def test_latency_calibration_recovers_the_latency(virtual):
    """Within one camera frame period of the simulated latency, whatever the buffering; the
    settle time covers the jitter."""
    for latency in LATENCIES:
        for buffered in (0, 4):
            clock = VirtualClock()
            jitter = JITTER if latency else 0.0
            projector = SimProjector(
                virtual.rig.projector.size, clock, latency=latency, jitter=jitter, seed=1
            )
            cam = SimCamera(
                virtual, projector, clock, CAMERA_PERIOD, buffered=buffered, phase=0.0123
            )
            cal = calibrate_latency(projector, cam, clock)
            assert abs(cal.median - latency) < CAMERA_PERIOD, (latency, cal.latencies)
            assert cal.settle >= latency + jitter * 0.8
            assert cal.settle <= latency + jitter + CAMERA_PERIOD + 1 / 60


def test_hdr_merges_exposures_linearly_and_masks_saturation():
    from slscan.acquisition.hdr import hdr_frame, merge_exposures

    rng = np.random.default_rng(0)
    rate = np.geomspace(50, 200000, 4096).astype(np.float32)  # DN per second
    exposures = (0.001, 0.004, 0.016)
    frames = [
        np.clip(np.rint(rate * e + rng.normal(0, 0.5, rate.shape)), 0, 255).astype(np.uint8)
        for e in exposures
    ]
    merged, saturated = merge_exposures(frames, exposures, 255)
    assert np.array_equal(saturated, rate * 0.001 >= 0.98 * 255 + 1)  # over in every exposure
    ok = ~saturated & (rate * 0.016 > 20)  # above the quantisation in the long exposure
    error = merged[ok] / rate[ok] - 1  # the noise of 0.5 DN + quantisation, at ≥ 20 DN
    assert np.sqrt(np.mean(error**2)) < 0.015 and np.abs(error).max() < 0.08
    out = hdr_frame(frames, exposures, 255)
    assert out.dtype == np.uint16 and np.all(out[saturated] == 65535)
    assert out[~saturated].max() < 65535


def test_hdr_capture_decodes_bright_and_dark_surfaces(tmp_path):
    """A white sphere before a 3 % grey wall: the short exposure sees the sphere and not the
    wall, the long one the wall with the sphere saturated; their HDR merge decodes the sphere
    as well as the short exposure and several times more of the wall (phase shift, its
    modulation threshold lowered by the exposure ratio as the README says)."""
    from slscan.simulate.scene import Scene

    scene = Scene.from_dict(
        {
            "ambient": 0.0,
            "objects": [
                {
                    "shape": "plane",
                    "point": [0, 0, 560],
                    "normal": [0, 0, -1],
                    "size": [800, 800],
                    "albedo": 0.03,
                },
                {"shape": "sphere", "center": [0, 0, 500], "radius": 40, "albedo": 1.0},
            ],
        }
    )
    rig = default_rig()
    rig = rig.with_camera(rig.camera.scaled(0.1))
    vr = VirtualRig(scene, rig, RenderSettings(seed=1))
    vr.precompute()
    gt = vr.ground_truth()
    codec = make_codec("phase", width=1280, height=800, gamma=GAMMA, min_modulation=0.0025)
    sphere, wall = gt.lit_mask & (gt.depth < 545), gt.lit_mask & (gt.depth > 545)
    scores = {}
    for name, hdr, exposure in (
        ("short", (), 0.008),
        ("long", (), 0.032),
        ("hdr", (0.008, 0.032), 0.008),
    ):
        clock = VirtualClock()
        projector = SimProjector(rig.projector.size, clock)
        cam = SimCamera(vr, projector, clock, triggered=True, exposure=0.008)
        cam.configure(exposure=exposure)
        writer = CaptureWriter(tmp_path / name, codec.name, codec.params(), codec.pattern_names())
        policy = SyncPolicy(settle=0.05, gamma=GAMMA, hdr=hdr)
        CaptureSession(projector, cam, clock, policy).capture(codec.patterns(), writer)
        corr = codec.decode(read_capture(tmp_path / name).frames)
        err = np.abs(corr.u - gt.u)
        scores[name] = (
            corr.mask[sphere].mean(),
            corr.mask[wall].mean(),
            np.median(err[corr.mask & sphere]),
        )
    short, long, hdr = scores["short"], scores["long"], scores["hdr"]
    assert long[0] < 0.3 and short[1] < 0.05  # each single exposure misses one surface
    assert hdr[0] >= short[0] - 0.01 and hdr[2] <= 1.1 * short[2]
    assert hdr[1] > 5 * short[1] + 0.2
