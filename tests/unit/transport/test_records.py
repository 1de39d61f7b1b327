"""transport.records.FrameRecord: the one definition of the per-frame record, as the producer builds it, the stages
carry it and the decoders check it."""
import math

import pytest

import hostile_payloads as hp
from mmbev.mesh.decoders import check_frame_record
from mmbev.transport.records import frame_meta
from mmbev.transport.messages import DecodeError, Message
from mmbev.transport.records import FrameRecord, check


def _reason(meta) -> str:
    try:
        check(meta, "test record")
        return "ok"
    except DecodeError as err:
        return err.reason


def test_a_record_as_the_stages_carry_it_is_one():
    meta = hp.record()
    assert check(meta, "bundle record") is meta
    assert check_frame_record(Message("bundle", 1, "ego", meta=meta)).meta is meta


@pytest.mark.parametrize("field, value, reason", [
    ("frame", True, "garbage"),  # a bool is not a count
    ("frame", None, "garbage"),  # a frame id is never None
    ("sample_index", None, "ok"),  # ... a sample index may be
    ("frame", -1, "range"),
    ("frame", 2 ** 63, "range"),
    ("resolution", math.nan, "non_finite"),
    ("resolution", 1e12, "range"),
    ("t", [1.0, 2.0], "garbage"),  # the wrong shape is garbage, whatever the values
    ("q", [math.nan], "garbage"),
    ("q", [1.0, 2.0, 3.0], "garbage"),
    ("q", [0.1, 0.0, 0.0, 0.0], "range"),  # four numbers, but not a rotation's norm
    ("q", [1.0, 0.0, 0.0, math.inf], "non_finite"),
    ("cameras", {1: 2}, "garbage"),  # a camera is named by a str
    ("walls", {"sync": [1, 2]}, "garbage"),
    ("stage_s", {"sync": None}, "ok"),
    ("far_sweeps", "x", "garbage"),  # typed now: it was unchecked while the record was three lists
    ("a_stage_diagnostic", object(), "ok"),  # fields the record does not name pass through
])
def test_each_field_is_checked_with_its_reason(field, value, reason):
    meta = hp.record(plan=False)
    meta[field] = value
    assert _reason(meta) == reason


def test_the_plan_inside_a_record_is_checked_as_a_plan():
    meta = hp.record()
    meta["plan"] = dict(meta["plan"], sweeps=-3)
    with pytest.raises(DecodeError, match="plan"):
        check_frame_record(Message("bundle", 1, "ego", meta=meta))


def test_stages_carry_forward_exactly_the_carried_fields():
    src = dict(hp.record(), plan_id=4, lidar_only=True, e2e_latency_s=0.3, far_sweeps=10, junk=1)
    out = frame_meta(src)
    assert set(out) == set(FrameRecord.carried()) & set(src) | {"stage_s", "walls"}
    assert "plan_id" not in out and "junk" not in out and "far_sweeps" not in out
    assert {"frame", "t", "q", "plan", "walls", "stage_s", "exposure_wall_ns"} <= set(FrameRecord.carried())


def test_the_producer_gets_its_fields_back_as_given_or_an_error():
    fields = dict(frame=1, exposure_wall_ns=5, t=[0.0, 0.0, 0.0], q=[1.0, 0.0, 0.0, 0.0], sweeps=3)
    assert FrameRecord.build(**fields) == fields
    with pytest.raises(DecodeError, match="'sweeps'"):
        FrameRecord.build(**dict(fields, sweeps=-1))
