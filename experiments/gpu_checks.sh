#!/usr/bin/env bash
# For a machine with a CUDA GPU (the project's CI has none): the device tests, then the benchmark on
# the GPU, in well under 10 minutes. Install with a CUDA build of torch first, i.e. without the CPU
# constraints file:  python3 -m venv .venv && .venv/bin/pip install -e '.[test,bench]'
# Writes docs/bench/gpu-<date>.json (B = 1 .. 65,536 with the shared step; the peers, ours with a
# step per plant and torchode, at 4,096 and 65,536); render it with experiments/render_bench.py.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
"$PY" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 'no CUDA device: nothing to check')"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
timeout 240 "$PY" -m pytest -q -m "not ray" -k cuda tests/test_devices.py tests/test_online.py -rs
mkdir -p docs/bench
out="docs/bench/gpu-$(date +%F).json"
timeout 480 "$PY" -m mann_torch.runner.bench --device cuda --json --no-compile --repeats 1 --horizon 5 \
    --batches 1,1024,4096,65536 --peers fast,fast_per_plant,torchode --peer-batches 4096,65536 \
    --threads 1 > "$out"
echo "bench written to $out"
