"""Sub-pixel decoders against ground truth: N-step phase shift (Gray-code and heterodyne
unwrapping) and sub-pixel Gray code, on a plane and on the 25 mm probing sphere."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import roi_rig
from slscan.decode import GrayCode, PhaseShift
from slscan.decode.frames import FrameError
from slscan.pipeline.evaluation import fit_sphere, score_correspondence
from slscan.simulate import RenderSettings, VirtualRig, plane_scene, sphere_scene
from slscan.triangulate import RangeMap

# A real projector's lens blends neighbouring pixels; phase shifting needs that (an ideal
# pixelated projector shows fringes as staircases).
LENS = RenderSettings(projector_filter="bilinear")


@pytest.fixture(scope="module")
def plane_rig():
    rig = roi_rig(256, 256)
    return rig, VirtualRig(plane_scene(), rig, LENS)


@pytest.fixture(scope="module")
def sphere_rig():
    rig = roi_rig(300, 300)
    return rig, VirtualRig(sphere_scene(), rig, LENS)


def _sphere_fit(rig, corr):
    rm = RangeMap.from_correspondence(rig, corr)
    sel = rm.mask & (np.linalg.norm(rm.points - [0, 0, 500], axis=-1) < 30)
    assert sel.sum() > 40000
    centre, radius, residuals = fit_sphere(rm.points[sel])
    centre_error = float(np.linalg.norm(centre - [0, 0, 500]))
    return radius - 25.0, float(np.sqrt(np.mean(residuals**2))), centre_error


def test_phase_shift_ideal_frames_all_unwrappings():
    cols, rows = np.meshgrid(np.arange(320), np.arange(200))
    for codec in (
        PhaseShift(320, 200, steps=4),
        PhaseShift(320, 200, steps=3, period=20),
        PhaseShift(320, 200, steps=5, unwrapping="heterodyne"),
    ):
        frames = [p.astype(np.float32) / 255 * 0.8 + 0.1 for p in codec.patterns()]
        corr = codec.decode(frames)
        assert corr.mask.all()
        # 8-bit pattern quantisation limits ideal frames to about 0.01 px.
        assert np.abs(corr.u - cols).max() < 0.02 and np.abs(corr.v - rows).max() < 0.02


def test_frame_counts_and_names():
    gray = PhaseShift(1280, 800, steps=8)
    # white, black; columns: 8 Gray bits (160 half periods) ×2 + 8; rows: 7 bits ×2 + 8.
    assert gray.frame_count == 2 + (16 + 8) + (14 + 8) == len(gray.patterns())
    het = PhaseShift(1280, 800, steps=8, unwrapping="heterodyne")
    assert het.frame_count == 2 + 2 * 24
    assert het.pattern_names()[2] == "col_phase0_step0"


# Measured RMS / theory: 0.92 for both unwrappings (theory 0.0232 px, RMS 0.0213 px); the
# bounds are that ± 0.07, from both sides (a decoder below the noise floor is as suspect).
RATIO_LOW, RATIO_HIGH = 0.85, 0.99


@pytest.mark.parametrize("unwrapping", ["gray", "heterodyne"])
def test_phase_shift_reaches_the_noise_floor_on_a_plane(plane_rig, unwrapping):
    """RMS error of u against σ_u = (P/2π)·√(2/N)·σ_I/B, with σ_I the simulated sensor noise
    at the pixel's mean level and B the noise-free fringe amplitude: within [0.85, 0.99]×."""
    rig, vr = plane_rig
    codec = PhaseShift(*rig.projector.size, steps=8, unwrapping=unwrapping)
    patterns = codec.patterns()
    corr = codec.decode(vr.capture(patterns))
    gt = vr.ground_truth()
    score = score_correspondence(corr, gt)
    assert score.coverage == 1.0 and score.gross == 0.0
    # Theory from the noise-free radiance of the first column fringe set.
    first = codec.pattern_names().index("col_phase0_step0")
    sensor = vr.settings.sensor
    dn = np.stack([sensor.electrons(vr.radiance(p)) for p in patterns[first : first + 8]])
    dn *= sensor.max_dn / sensor.full_well
    delta = 2 * np.pi * np.arange(8) / 8
    b = (2 / 8) * np.abs(np.tensordot(np.exp(1j * delta), dn, axes=1))
    # Noise in DN²: shot noise (electrons × gain², i.e. DN × gain), read noise (electrons ×
    # gain)², quantisation 1/12, with gain = DN per electron.
    gain = sensor.max_dn / sensor.full_well
    sigma_i = np.sqrt(dn.mean(0) * gain + (sensor.read_noise * gain) ** 2 + 1 / 12)
    theory = np.sqrt(np.mean(((16 / (2 * np.pi)) * np.sqrt(2 / 8) * sigma_i / b) ** 2))
    print(
        f"{unwrapping}: RMS u {score.rms_u:.4f} px, theory {theory:.4f} px, "
        f"ratio {score.rms_u / theory:.3f}"
    )
    assert RATIO_LOW * theory <= score.rms_u <= RATIO_HIGH * theory
    assert score.rms_u < 0.05
    # The decoder's own prediction (from the capture's noise) is honest to within 25 %.
    predicted = np.sqrt(np.nanmean(corr.sigma_u[corr.mask] ** 2))
    assert predicted == pytest.approx(score.rms_u, rel=0.25)


def test_gamma_needs_steps_or_precompensation(plane_rig):
    """A gamma-2.2 projector biases 3-step phase shifting (its 2nd harmonic aliases); the
    patterns pre-compensated for the gamma, or 8 steps, remove the bias."""
    rig, vr = plane_rig
    gt = vr.ground_truth()

    def rms(codec):
        return score_correspondence(codec.decode(vr.capture(codec.patterns())), gt).rms_u

    raw3 = rms(PhaseShift(*rig.projector.size, steps=3))
    comp3 = rms(PhaseShift(*rig.projector.size, steps=3, gamma=2.2))
    raw8 = rms(PhaseShift(*rig.projector.size, steps=8))
    assert raw3 > 0.3
    assert comp3 < 0.1 and raw8 < 0.05


@pytest.mark.parametrize("unwrapping", ["gray", "heterodyne"])
def test_phase_shift_sphere_probing(sphere_rig, unwrapping):
    rig, vr = sphere_rig
    codec = PhaseShift(*rig.projector.size, steps=8, unwrapping=unwrapping)
    corr = codec.decode(vr.capture(codec.patterns()))
    score = score_correspondence(corr, vr.ground_truth())
    assert score.gross <= 0.0005
    # Measured: radius +0.0005 mm, form RMS 0.016 mm, centre 0.0012 mm off (gray and
    # heterodyne alike); the centre catches a depth offset the radius alone would not.
    radius_error, form, centre_error = _sphere_fit(rig, corr)
    assert abs(radius_error) <= 0.002 and form <= 0.02 and centre_error <= 0.004


def test_subpixel_gray_sphere_probing(sphere_rig):
    rig, vr = sphere_rig
    codec = GrayCode(*rig.projector.size)
    corr = codec.decode(vr.capture(codec.patterns()))
    score = score_correspondence(corr, vr.ground_truth())
    assert score.gross <= 0.0005
    # Measured: RMS u 0.0889 px, radius +0.0048 mm, form 0.0369 mm, centre 0.0070 mm off.
    assert score.rms_u < 0.1
    radius_error, form, centre_error = _sphere_fit(rig, corr)
    assert abs(radius_error) <= 0.01 and form <= 0.045 and centre_error <= 0.012


def test_subpixel_gray_on_the_ideal_pixelated_projector():
    """With the default (nearest, sharp-edged) projector, sub-pixel Gray is 3× better than
    integer decoding on a plane."""
    rig = roi_rig(200, 160)
    vr = VirtualRig(plane_scene(), rig)
    gt = vr.ground_truth()
    frames = vr.capture(GrayCode(*rig.projector.size).patterns())
    sub = score_correspondence(GrayCode(*rig.projector.size).decode(frames), gt)
    whole = score_correspondence(GrayCode(*rig.projector.size, subpixel=False).decode(frames), gt)
    assert sub.rms_u < whole.rms_u / 3 and sub.gross == 0.0


def test_phase_shift_bad_input(plane_rig):
    rig, _ = plane_rig
    codec = PhaseShift(*rig.projector.size, steps=4)
    with pytest.raises(FrameError, match="expected"):
        codec.decode([np.zeros((8, 8), np.uint8)] * 3)
    flat = [np.full((16, 16), 120, np.uint8)] * codec.frame_count
    with pytest.raises(FrameError, match="no pixel has fringe modulation"):
        codec.decode(flat)
    saturated = [np.full((16, 16), 255, np.uint8)] * codec.frame_count
    with pytest.raises(FrameError, match="saturated"):
        codec.decode(saturated)
    with pytest.raises(ValueError, match="at least 3 steps"):
        PhaseShift(1280, 800, steps=2)
