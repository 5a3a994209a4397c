#!/usr/bin/env bash
# For a machine with a CUDA GPU (the project's CI has none): the device tests, then the benchmark on
# the GPU, in well under 10 minutes. Install with a CUDA build of torch first, i.e. without the CPU
# constraints file:  python3 -m venv .venv && .venv/bin/pip install -e '.[test]'
# Writes docs/bench/gpu-<date>.json; render it with experiments/render_bench.py into docs/performance.md.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
"$PY" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 'no CUDA device: nothing to check')"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
timeout 300 "$PY" -m pytest -q -m "not ray" -k cuda tests/test_devices.py tests/test_online.py -rs
mkdir -p docs/bench
out="docs/bench/gpu-$(date +%F).json"
timeout 420 "$PY" -m mann_torch.runner.bench --device cuda --json --no-compile --repeats 2 --horizon 10 \
    --batches 1,1024,4096,16384 --threads 1 > "$out"
echo "bench written to $out"
