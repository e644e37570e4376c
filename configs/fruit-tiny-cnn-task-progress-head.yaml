# v7 (configs/fruit-tiny-cnn-task-progress.yaml) with its progress decoded by a small head on the action-progress
# queries' outputs instead of by the DiT (model.progress_decoder: head): the DiT denoises the actions alone, as its
# ablation's does, and the progress target still shapes the backbone's action-progress queries. Same init, data,
# seed and budget as v7 and its ablation (stage 9's "PALM (no progress)" + 400 steps, whole-task instruction).
#   mkdir -p runs/fruit-tiny-cnn-turn-descend-dagger-no-progress && cp -r training/fruit-tiny-cnn-turn-descend-dagger-no-progress runs/fruit-tiny-cnn-turn-descend-dagger-no-progress/ckpt
#   palm-train policy --config configs/fruit-tiny-cnn-task-progress-head.yaml
extends: fruit-tiny-cnn-turn-descend-dagger.yaml
out: runs/fruit-tiny-cnn-task-progress-head
init_from: runs/fruit-tiny-cnn-turn-descend-dagger-no-progress/ckpt
model:
  predict_progress: true  # the init checkpoint's is false
  progress_decoder: head  # a fresh progress head; the DiT keeps the ablation's 7 channels
instruction_mode: task
steps: 400
seed: 6
