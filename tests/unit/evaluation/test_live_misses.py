"""Every live miss named (issue 25, part 4): evaluation.misses names each mandatory instance a run missed with its
cause, and times a threat's first lane observation to its first publication as mandatory. Built on a small
export of a threat scene (threat-stepout seed 0, 7 s: a pedestrian stepping out from behind a parked bus and one
from between parked cars, both safety-critical by 3.5 s) and publications made from its own ground truth, each
with one defect put in on purpose."""
from dataclasses import replace

import numpy as np
import pytest

from mmbev.config.schema import load_config
from mmbev.core.sensors import Box3D
from mmbev.evaluation.misses import live_misses
from mmbev.evaluation.dataset import EgoPoseIndex, load_nuscenes, load_velocity_sidecar, sample_objects
from mmbev.evaluation.publications import Publication
from mmbev.core.classes import detection_class

SEC = 1_000_000_000


@pytest.fixture(scope="module")
def export(tmp_path_factory):
    from mmbev.training.evaluate import export_for_eval
    return export_for_eval("threat-stepout", 0, 7.0, tmp_path_factory.mktemp("exports"))


@pytest.fixture(scope="module")
def nusc(export):
    return load_nuscenes(export)


def _truth_boxes(nusc, token, sidecar):
    out = []
    for a in nusc.get("sample", token)["anns"]:
        ann = nusc.get("sample_annotation", a)
        name = detection_class(ann["category_name"])
        if name is None:
            continue
        v = sidecar.get(a) if sidecar else None
        out.append(Box3D(name, np.array(ann["translation"]), np.array(ann["size"]), 0.0,
                         velocity=np.array(v if v is not None else [0.0, 0.0]), score=0.9,
                         instance_id=ann["instance_token"]))
    return out


def test_each_mandatory_miss_is_named_with_its_cause(export, nusc):
    cfg = load_config(environ={})
    sidecar = load_velocity_sidecar(export)
    samples = sorted(nusc.sample, key=lambda s: s["timestamp"])
    ego_index = EgoPoseIndex(nusc)
    keyframes, full, lane, defects = [], [], [], {}
    base_wall = 10**18
    for k, s in enumerate(samples):
        stamp = int(s["timestamp"]) * 1000
        instant = base_wall + stamp
        keyframes.append((s["token"], stamp, instant))
        if k == 0:
            continue  # nothing published by the first keyframe: start-up
        objs = sample_objects(nusc, s["token"], ego_index, sidecar)
        crit = objs.criticality(cfg.criticality)
        scored = (objs.ranges_m <= cfg.eval.max_range_m) & (objs.num_points > 0)
        boxes = _truth_boxes(nusc, s["token"], sidecar)
        mand = list(np.flatnonzero(scored & crit.mandatory))
        if mand and len(defects) < 3:  # one defect per keyframe: dropped, wrong class, 3.5 m off
            i = mand[0]
            kind = ("decoded_not_detected", "wrong_class", "too_far_off")[len(defects)]
            b = boxes[i]
            if kind == "decoded_not_detected":
                boxes = [x for j, x in enumerate(boxes) if j != i]
            elif kind == "wrong_class":
                boxes[i] = replace(b, class_name="bus" if b.class_name != "bus" else "car")
            else:
                boxes[i] = replace(b, center=np.asarray(b.center) + np.array([0.0, 3.5, 0.0]))
            defects[s["token"]] = kind
        pub = Publication(stamp, instant - SEC // 100, tuple(boxes))
        full.append(pub)
        lane.append(pub)
    assert len(defects) == 3, "the scene should hold three keyframes with a mandatory object"
    # the lane decoded everything (a region row as big as the grid), and saw each box first 0.1 s earlier
    from pyquaternion import Quaternion
    regions = {}
    for p in lane:
        e = ego_index.ego_motion(next(tok for tok, st, _ in keyframes if st == p.stamp_ns))
        q = [float(v) for v in Quaternion(matrix=e.rotation).elements]
        regions[p.stamp_ns] = {"t": list(e.translation), "q": q, "rows": [[0.0, 0.0, 200.0, 200.0, 0.0]],
                               "first_seen_ns": {b.instance_id: p.stamp_ns - SEC // 10 for b in p.boxes}}
    out = live_misses(nusc, keyframes, full, lane, cfg, regions, sidecar)
    named = {m["sample_token"]: m["cause"] for m in out["misses"]}
    for tok, kind in defects.items():
        assert named.get(tok) == kind, (tok, kind, [m for m in out["misses"] if m["sample_token"] == tok])
    first = samples[0]["token"]
    assert all(m["cause"] == "before_first_output" for m in out["misses"] if m["sample_token"] == first)
    # nothing else was missed: every other miss is a defect or the start-up keyframe
    assert {m["sample_token"] for m in out["misses"]} <= set(defects) | {first}
    m = next(m for m in out["misses"] if m["cause"] == "too_far_off")
    assert m["lane"]["nearest_same_class_m"] == pytest.approx(3.5, abs=0.3) and m["lane"]["age_s"] == 0.0
    assert out["by_cause"]["wrong_class"] == 1
    lat = out["threat_latency_s"]
    assert out["threats"] >= 1 and lat["published"] >= 1 and lat["median_s"] == pytest.approx(0.1)


def test_a_place_decoded_by_a_recent_band_is_not_outside_the_region(export, nusc):
    """The corridor's bands take turns (lane.corridor_revisit_steps): a miss the newest lane output did not decode
    but one of the outputs just before it did is decoded_not_detected; only a place none of the last
    revisit_steps outputs decoded is outside_decoded_region."""
    from pyquaternion import Quaternion
    sidecar = load_velocity_sidecar(export)
    ego_index = EgoPoseIndex(nusc)
    base = load_config(environ={})
    samples = sorted(nusc.sample, key=lambda s: s["timestamp"])
    tok, objs = None, None
    for s in samples[1:]:
        o = sample_objects(nusc, s["token"], ego_index, sidecar)
        scored = (o.ranges_m <= base.eval.max_range_m) & (o.num_points > 0)
        if (scored & o.criticality(base.criticality).mandatory).any():
            tok, objs = s, o
            break
    assert tok is not None
    stamp = int(tok["timestamp"]) * 1000
    instant = 10**18 + stamp
    e = ego_index.ego_motion(tok["token"])
    pose = {"t": list(e.translation), "q": [float(v) for v in Quaternion(matrix=e.rotation).elements]}
    everywhere, nowhere = [[0.0, 0.0, 200.0, 200.0, 0.0]], [[0.0, -90.0, 1.0, 1.0, 0.0]]
    # three lane outputs, 0.1 s apart, none holding a box; only the oldest decoded the whole grid
    lane = [Publication(stamp - k * SEC // 10, instant - SEC // 100 - k * SEC // 10, ()) for k in (2, 1, 0)]
    regions = {p.stamp_ns: dict(pose, rows=everywhere if p.stamp_ns == stamp - 2 * SEC // 10 else nowhere,
                                first_seen_ns={}) for p in lane}
    causes = {}
    for revisit in (3, 1):
        cfg = base.model_copy(deep=True)
        cfg.lane.corridor_revisit_steps = revisit
        out = live_misses(nusc, [(tok["token"], stamp, instant)], [], lane, cfg, regions, sidecar)
        assert out["misses"], "the keyframe's mandatory objects were published by nobody"
        causes[revisit] = {m["cause"] for m in out["misses"]}
    assert causes[3] == {"decoded_not_detected"}
    assert causes[1] == {"outside_decoded_region"}
