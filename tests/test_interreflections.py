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

    def gross(codec):
        return score_correspondence(codec.decode(vr.capture(codec.patterns())), gt).gross

    plain = gross(GrayCode(*rig.projector.size, robust=False))
    robust = gross(GrayCode(*rig.projector.size))
    xor04 = gross(GrayCode(*rig.projector.size, code="xor04"))
    # Light from the opposite face flips the wide stripes of the plain decoder on a quarter of
    # the pixels; the robust rule rejects most of those, XOR-04 has no wide stripes at all.
    assert plain > 0.1
    assert robust < plain / 20
    assert xor04 < robust and xor04 < 0.002
