#!/bin/sh
# Install mm-bev into the image (a regular, non-editable install: configs, scenarios, the rig and the weights are
# package data).
# KEEP_BASE_TORCH=1 (Jetson L4T images): keep the base image's CUDA build of torch and install every other pinned
# dependency; a PyPI torch wheel for aarch64 is a CPU build.
# ORT_INDEX (Jetson): a pip index with JetPack's onnxruntime-gpu (built with the TensorRT and CUDA execution
# providers: detector.backend tensorrt); empty: the CPU onnxruntime of mmbev[onnx] (detector.backend onnxruntime).
set -eu
python3 -m pip install --upgrade pip
if [ "${KEEP_BASE_TORCH:-0}" = "1" ]; then
    python3 -c "import torch; print('keeping the base image torch', torch.__version__, 'cuda', torch.cuda.is_available())"
    python3 -m pip install --no-deps .
    python3 - <<'PY' > /tmp/mmbev-requirements.txt
import re
text = open("pyproject.toml").read()
deps = re.search(r"^dependencies = \[(.*?)^\]", text, re.S | re.M).group(1)
for name in re.findall(r'"([^"]+)"', deps):
    if not re.match(r"torch(\W|$)", name):
        print(name)
PY
    python3 -m pip install -r /tmp/mmbev-requirements.txt
    if [ -n "${ORT_INDEX:-}" ]; then
        python3 -m pip install onnx==1.23.2 ml-dtypes==0.5.4 && python3 -m pip install --index-url "$ORT_INDEX" onnxruntime-gpu
        python3 -c "import onnxruntime as o; print('onnxruntime', o.__version__, o.get_available_providers())"
    fi
else
    python3 -m pip install '.[onnx]'
fi
