"""Training, offline evaluation and the per-stage benchmark of the detector (mmbev.model): everything that runs the
network without the services. It sits above the stages (it compensates sweeps as sync does) and the evaluation.

- data.py      training samples (from the world, or a small synthetic stand-in), the npz cache, the seed split
- realdata.py  samples from a nuScenes-format dataset (the official tables), its scene split
- train.py     the training loop (tqdm, resumable checkpoints); `mmbev train`
- evaluate.py  offline scoring on held-out seeds or a dataset: per-bucket recall, the devkit's mAP / NDS
- bench.py     the per-stage CPU latencies of the network (`mmbev bench`'s model part)
"""
