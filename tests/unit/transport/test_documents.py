"""The results documents typed once (transport.documents): what the writers check before writing is what the
readers check before the devkit sees a file, and a malformed document is named where it is wrong."""
import numpy as np
import pytest
from pydantic import ValidationError

from mmbev.core.sensors import Box3D
from mmbev.mesh.results import results_documents
from mmbev.transport.documents import DetectionDocument, TrackingDocument, problem


def _car(x, y, track_id=3):
    return Box3D("car", np.array([x, y, 0.8]), np.array([1.9, 4.6, 1.7]), 0.1, np.array([1.0, 0.0]), score=0.7,
                 track_id=track_id)


def test_the_writers_documents_are_the_readers_models_and_a_bad_box_is_not_written():
    det, trk = results_documents({"s0": [_car(1, 2), _car(5, 6, track_id=4)], "s1": []}, use_camera=True)
    assert DetectionDocument.model_validate(det).meta.use_camera is True
    assert [b.tracking_id for b in TrackingDocument.model_validate(trk).results["s0"]] == ["3", "4"]
    with pytest.raises(ValidationError):  # a NaN position is never written as a result
        results_documents({"s0": [_car(float("nan"), 2)]}, use_camera=False)


@pytest.mark.parametrize("edit, where", [
    (lambda d: d["results"]["s0"][0].pop("size"), "results['s0'][0] lacks 'size'"),
    (lambda d: d["results"]["s0"][0].__setitem__("size", [1.0, -2.0, 1.0]), "results['s0'][0].size[1]"),
    (lambda d: d["results"]["s0"][0].__setitem__("rotation", [0.0, 0.0, 0.0, 0.0]), "zero norm"),
    (lambda d: d["results"]["s0"][0].__setitem__("detection_score", True), "results['s0'][0].detection_score"),
    (lambda d: d["meta"].__setitem__("use_lidar", "yes"), "meta.use_lidar"),
    (lambda d: d.__setitem__("results", []), "results: must map sample tokens"),
])
def test_a_malformed_document_is_named_where_it_is_wrong(edit, where):
    det, _ = results_documents({"s0": [_car(1, 2)]}, use_camera=False)
    edit(det)
    with pytest.raises(ValidationError) as err:
        DetectionDocument.model_validate(det)
    assert where in problem(err.value), problem(err.value)
