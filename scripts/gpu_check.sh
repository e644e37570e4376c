#!/usr/bin/env bash
# The GPU checks of issue 14 in one short run (never run yet: no GPU was lent when it was written;
# the README's GPU figures stay "unmeasured" until someone runs this and records the table):
#   1. the paper step in process (python -m palm.gpu_check): random init, bf16, torch.compile with
#      CUDA graphs (mode reduce-overhead, static shapes: one set of graphs per batch size) for the
#      ViT, the backbone and the ten DDIM sampling steps; batch 1, 8 and 32; per-stage p50/p99,
#      Acts/s, peak GPU memory. Targets: step p50 <= 25 ms at batch 1; batch 32 >= 8x batch 1's Acts/s.
#   2. a full Act round trip (client -> palm-serve on the GPU -> client, 2 x 224px RAW) over ZeroMQ
#      and gRPC with palm-bench: target <= 30 ms p50 (the paper reports ~70 ms).
# It writes out/gpu_check_step.json and out/gpu_check.json; record the GPU's name with the numbers.
#
#   bash scripts/gpu_check.sh                 # cuda:0
#   DEVICE=cuda:1 STEPS=100 bash scripts/gpu_check.sh
set -euo pipefail
cd "$(dirname "$0")/.."
DEVICE="${DEVICE:-cuda}"
STEPS="${STEPS:-50}"
PY="${PYTHON:-python}"
export HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1
if ! "$PY" -c "import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)" 2>/dev/null; then
  echo "gpu_check: no CUDA GPU is visible to torch here: nothing measured (run it on a machine with an NVIDIA GPU" \
       "and a CUDA build of torch)" >&2
  exit 3
fi
mkdir -p out
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
"$PY" -m palm.gpu_check --device "$DEVICE" --dtype bf16 --batches 1,8,32 --steps "$STEPS" --json out/gpu_check_step.json
# the served round trip at batch 1 (eager server: palm-serve does not compile), 4 CPU threads feed the GPU
"$PY" -m palm_client.bench.cli --preset paper --device "$DEVICE" --dtype bf16 --modes zmq,grpc --concurrency 1 \
  --steps "$STEPS" --warmup 10 --threads 4 --no-echo --json out/gpu_check.json
