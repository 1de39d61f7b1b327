"""Health flows downstream: a stage's output is valid only when everything it was computed from was, and the
reasons travel with it, named by the stage that found them."""
from mmbev.core.health import MAX_REASONS, InputHealth


def test_valid_inputs_stamp_a_valid_record():
    h = InputHealth("fusion_head")
    assert h.upstream(True, {}) and h.require(True, "unused")
    meta = h.stamp({"invalid_inputs": ["stale"]})
    assert h.valid and meta == {"inputs_valid": True}


def test_an_own_check_names_the_stage_and_upstream_reasons_travel_unchanged():
    sync = InputHealth("camera_encoder")
    sync.require(False, "no image from CAM_BACK within the 0.09 s slop window")
    cam = sync.stamp({})
    fusion = InputHealth("fusion_head")
    fusion.upstream(True, {})
    fusion.upstream(False, cam, "the camera features")
    fusion.require(False, "no camera features within 0.25 s: LiDAR-only")
    out = fusion.stamp({})
    assert not fusion.valid and out["inputs_valid"] is False
    assert out["invalid_inputs"] == ["camera_encoder: no image from CAM_BACK within the 0.09 s slop window",
                                     "fusion_head: no camera features within 0.25 s: LiDAR-only"]
    coordinator = InputHealth("coordinator")
    coordinator.upstream(False, out)
    assert coordinator.stamp({})["invalid_inputs"] == out["invalid_inputs"]  # the root causes reach the planner


def test_an_invalid_input_without_reasons_is_still_named_and_the_list_is_bounded():
    h = InputHealth("coordinator")
    h.upstream(False, None, "the detections")
    h.upstream(False, {"invalid_inputs": "not a list"}, "the ego state")
    assert h.reasons == ["coordinator: the detections was marked invalid upstream",
                         "coordinator: the ego state was marked invalid upstream"]
    for k in range(3 * MAX_REASONS):
        h.require(False, f"reason {k}")
    h.require(False, "reason 0")  # duplicates are kept once
    assert len(h.reasons) == MAX_REASONS and h.summary().count(";") == MAX_REASONS - 1
