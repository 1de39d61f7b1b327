"""The learned detector and its inference: a compact BEVFusion-style LiDAR + camera model in plain PyTorch
(DESIGN section 4). What trains it, scores it and times it is `mmbev.training`, a layer above the stages.

- bevfusion.py  the model, one class per pipeline stage (camera backbone, LSS view transform, pillar encoder,
                fuser, BEV backbone, CenterPoint head) and the assembled fusion / LiDAR-only detector
- detector.py   inference as the services run it: the Detector (weights, threads, backend), windowed LiDAR
                features and the SparseDecoder (ROI windows of the BEV grid)
- sparse.py     the sparse ROI inputs: camera crops' image transforms, ROI-aware point sampling
- targets.py    CenterPoint targets, losses, top-k decoding and circle NMS, boxes out as Box3D (ego frame)
- backends.py   the inference backends (torch, onnxruntime); weights.py the shipped weights and their loading

Torch is imported only by importing this package's modules, never by mmbev itself.
"""
