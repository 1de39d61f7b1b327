#!/bin/sh
# Install mm-bev into the image, in two phases so that a code change rebuilds one thin layer:
#   sh deploy/install.sh deps     every pinned dependency of mmbev[onnx] (read from pyproject.toml), into /opt/venv
#   sh deploy/install.sh project  mm-bev itself (a regular, non-editable install, no dependencies: configs,
#                                 scenarios, the rig and the weights are package data)
# The venv sees the base image's own packages (--system-site-packages), so an L4T base's CUDA torch stays visible.
# KEEP_BASE_TORCH=1 (Jetson L4T images): keep the base image's CUDA build of torch, install every other dependency;
# a PyPI torch wheel for aarch64 is a CPU build.
# ORT_INDEX (Jetson): a pip index with JetPack's onnxruntime-gpu (built with the TensorRT and CUDA execution
# providers: detector.backend tensorrt); empty: the CPU onnxruntime of mmbev[onnx] (detector.backend onnxruntime).
# TORCH_INDEX (x86_64): where torch comes from: an index URL (default in the Dockerfile: PyTorch's CPU builds),
# "pypi" (PyPI's default build, with CUDA), or empty (PyPI only; with the CPU wheel in deploy/wheels/).
# deploy/wheels/*.whl are preferred over any index; deploy/build-ca/*.crt, when there, is the CA bundle pip trusts.
set -eu
phase="${1:-deps}"
export PATH=/opt/venv/bin:$PATH
if [ "$phase" = project ]; then
    # no build isolation: the venv has setuptools (a dependency), and the build needs no index (nor its CA)
    python3 -m pip install --no-deps --no-build-isolation --no-compile .
    python3 -c "import torch; print('torch', torch.__version__, 'cuda build' if torch.version.cuda else 'cpu build')"
    exit 0
fi
python3 -m venv --system-site-packages /opt/venv
for ca in deploy/build-ca/*.crt; do [ -f "$ca" ] && export PIP_CERT="$PWD/$ca"; done
find_links=""
if ls deploy/wheels/*.whl >/dev/null 2>&1; then find_links="--find-links deploy/wheels"; fi
python3 -m pip install $find_links --upgrade pip
# the pinned dependencies as pip requirement lines (markers kept): mmbev[onnx]'s; with KEEP_BASE_TORCH=1 (argument
# 1) the base dependencies without torch (onnxruntime-gpu comes from ORT_INDEX there)
python3 - "${KEEP_BASE_TORCH:-0}" <<'PY' > /tmp/mmbev-requirements.txt
import re, sys
text = open("pyproject.toml").read()
deps = re.findall(r'"([^"]+)"', re.search(r"^dependencies = \[(.*?)^\]", text, re.S | re.M).group(1))
keep_base_torch = len(sys.argv) > 1 and sys.argv[1] == "1"
if not keep_base_torch:
    deps += re.findall(r'"([^"]+)"', re.search(r"^onnx = \[(.*?)^\]", text, re.S | re.M).group(1))
for name in deps:
    if not (keep_base_torch and re.match(r"torch(\W|$)", name)):
        print(name)
PY
if [ "${KEEP_BASE_TORCH:-0}" = "1" ]; then
    python3 -c "import torch; print('keeping the base image torch', torch.__version__, 'cuda', torch.cuda.is_available())"
    python3 -m pip install $find_links -r /tmp/mmbev-requirements.txt
    if [ -n "${ORT_INDEX:-}" ]; then
        python3 -m pip install onnx==1.23.2 ml-dtypes==0.5.4 && python3 -m pip install --index-url "$ORT_INDEX" onnxruntime-gpu
        python3 -c "import onnxruntime as o; print('onnxruntime', o.__version__, o.get_available_providers())"
    fi
else
    torch_index=""
    case "${TORCH_INDEX:-}" in
        ""|pypi) ;;
        *) torch_index="--extra-index-url $TORCH_INDEX" ;;
    esac
    python3 -m pip install $find_links $torch_index -r /tmp/mmbev-requirements.txt
fi
# what an image does not run: the tests and test data that wheels ship, bytecode caches (made again on first import)
site=$(python3 -c "import sysconfig; print(sysconfig.get_paths()['purelib'])")
find "$site" -depth \( -name tests -o -name test \) -type d -path '*/site-packages/*/*' -prune -exec rm -rf {} + 2>/dev/null || true
find "$site" -name __pycache__ -type d -prune -exec rm -rf {} + 2>/dev/null || true
