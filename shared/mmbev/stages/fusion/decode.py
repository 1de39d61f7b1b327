"""The fusion head's decode of one frame by its plan: which windows of the BEV grid the learned decoder computes, in
which order, and which boxes pass. Pure: the decoder (model.detector.SparseDecoder) is handed in, so this module
imports no torch; the fusion head and the offline bench both decode through it."""
from __future__ import annotations

from mmbev.coordinator.coordination import mandatory_mask, plan_windows, windowed_frame


def decode_plan(dec, plan, pipeline, detector_cfg, criticality_cfg, on_mandatory=None) -> list:
    """Decode one frame the way its plan says; dec is a model.detector.SparseDecoder over the frame's features.
    With pipeline.mandatory_first, mandatory ROIs and an on_mandatory, their windows decode first and
    on_mandatory(boxes) gets that set before anything else runs; then an ROI frame with pipeline.sparse_decode adds the other ROIs' windows, and any other frame decodes
    the whole grid.
    Boxes pass detector_cfg.score_threshold, or the lower mandatory_score_threshold when they are mandatory
    (coordination.mandatory_mask: inside a mandatory ROI, or by criticality). Returns the frame's boxes (ego
    frame); dec.fraction tells how much of the grid was computed."""
    thr = detector_cfg.score_threshold
    low = min(detector_cfg.mandatory_score_threshold, thr)

    def passing(boxes):
        if low >= thr or all(b.score >= thr for b in boxes):
            return boxes
        mand = mandatory_mask(boxes, plan, criticality_cfg)
        return [b for b, m in zip(boxes, mand) if b.score >= thr or m]

    grid, ctx, top_k = dec.det.cfg.grid, dec.context_cells, detector_cfg.top_k
    # mandatory windows first only where this decode publishes the mandatory set (the lane off): with the lane on,
    # the lane has published it already, and a keyframe decoding its mandatory windows and then the whole grid paid
    # for them twice
    first = pipeline.mandatory_first and on_mandatory is not None
    mwin = plan_windows(plan, grid, ctx, "mandatory") if first else None
    if mwin:
        dec.add(mwin)
        if on_mandatory is not None:
            on_mandatory(passing(dec.boxes(low, top_k)))
    if pipeline.roi and pipeline.sparse_decode and windowed_frame(plan):
        # the mandatory windows are in already when they went first
        dec.add(plan_windows(plan, grid, ctx, "optional" if mwin else "all") or [])
    else:
        dec.add_dense()
    return passing(dec.boxes(low, top_k))
