"""The learned detector: a compact BEVFusion-style LiDAR + camera model in plain PyTorch (DESIGN section 4).

- bevfusion.py  the model, one class per pipeline stage (camera backbone, LSS view transform, pillar encoder,
                fuser, BEV backbone, CenterPoint head) and the assembled fusion / LiDAR-only detector
- sparse.py     the sparse ROI inputs: shared-shape camera crops with their image transforms, ROI-aware
                point sampling
- targets.py    CenterPoint targets, losses, top-k decoding and circle NMS, boxes out as Box3D (ego frame)
- data.py       training samples (from the world, or a small synthetic stand-in), the npz cache, the seed split
- train.py      the training loop (tqdm, resumable checkpoints); bench.py the per-stage CPU latencies

Torch is imported only by importing this package's modules, never by mmbev itself.
"""
