#!/bin/bash
# The GPU check in one script, for a machine with a CUDA device (none is lent to this project's
# CPU machines): the GPU tests, then the offline and online benchmarks on the GPU.
#   bash benchmarks/gpu_check.sh          # from the repository root, in the project's venv
set -euo pipefail
cd "$(dirname "$0")/.."
python - <<'PY'
import torch
assert torch.cuda.is_available(), "no CUDA device: this script is for a GPU machine"
print("torch", torch.__version__, "on", torch.cuda.get_device_name(0))
PY
python -m pytest -q -m gpu tests/test_gpu.py
python -m pytest -q tests/test_cli_train.py -k device
python benchmarks/bench_offline.py --device cuda --seconds 3 --compile
python benchmarks/bench_online.py --device cuda --threads 4 --compile
