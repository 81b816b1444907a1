"""Gray code under strong interreflections: the robust rule and the XOR codes against the
plain decoder, in a white 60° V-groove rendered with global illumination."""

from __future__ import annotations

from conftest import roi_rig
from slscan.decode import GrayCode
from slscan.pipeline.evaluation import score_correspondence
from slscan.simulate import RenderSettings, VirtualRig
from slscan.simulate.scene import v_groove_scene

V_GROOVE = v_groove_scene()


def test_robust_gray_and_xor_beat_plain_gray_in_a_v_groove():
    rig = roi_rig(120, 120)
    vr = VirtualRig(
        V_GROOVE,
        rig,
        RenderSettings(projector_filter="bilinear", light="global", global_spp=32, max_depth=5),
    )
    gt = vr.ground_truth()

    def score(codec):
        return score_correspondence(codec.decode(vr.capture(codec.patterns())), gt)

    plain = score(GrayCode(*rig.projector.size, robust=False))
    robust = score(GrayCode(*rig.projector.size))
    xor04 = score(GrayCode(*rig.projector.size, code="xor04"))
    for name, s in (("plain", plain), ("robust", robust), ("xor04", xor04)):
        print(f"{name}: gross {s.gross:.4%}, coverage {s.coverage:.2%}")
    # Light from the opposite face flips the wide stripes of the plain decoder on a quarter of
    # the pixels; the robust rule rejects most of those, XOR-04 has no wide stripes at all.
    assert plain.gross > 0.1
    assert robust.gross < plain.gross / 20
    assert xor04.gross < robust.gross and xor04.gross < 0.002
    # ... and they still decode (a decoder that decodes nothing has no gross errors either):
    # measured coverage 49.8 % and 29.4 % (the rest rejected where interreflected light
    # leaves a bit ambiguous); margins 3 points.
    assert plain.coverage > 0.99
    assert robust.coverage > 0.47
    assert xor04.coverage > 0.26
