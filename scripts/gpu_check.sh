#!/usr/bin/env bash
# The GPU checks of issue 6 in one short run (no GPU was available when palm-bench was written):
#   - `paper` step p50 on the GPU (inproc, bf16, cached): target <= 25 ms
#   - a full Act round trip (client -> palm-serve on the GPU -> client, 2 x 224px RAW) over
#     ZeroMQ and gRPC: target <= 30 ms p50 (the paper reports ~70 ms)
# It prints palm-bench's tables (the "targets" table has the verdicts) and writes
# out/gpu_check.json and out/gpu_check.png; record the device line and the command with the numbers.
#
#   bash scripts/gpu_check.sh                 # cuda:0
#   DEVICE=cuda:1 STEPS=100 bash scripts/gpu_check.sh
set -euo pipefail
cd "$(dirname "$0")/.."
DEVICE="${DEVICE:-cuda}"
STEPS="${STEPS:-50}"
mkdir -p out
export HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1
python - <<PY
import torch
assert torch.cuda.is_available(), "device: CUDA is not available to torch on this machine (torch " + torch.__version__ + ")"
print("gpu:", torch.cuda.get_device_name(torch.device("$DEVICE")), "| torch", torch.__version__, "| cuda", torch.version.cuda)
PY
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
# fp32 beside bf16 shows what autocast buys on this GPU; 4 threads feed the GPU from the CPU side
palm-bench --preset paper --device "$DEVICE" --dtype bf16 --inproc-variants bf16,fp32 \
  --modes inproc,zmq,grpc --concurrency 1,4 --steps "$STEPS" --warmup 10 --threads 4 \
  --json out/gpu_check.json --plot out/gpu_check.png
