# v7 (configs/fruit-tiny-cnn-task-progress.yaml) with its progress decoded by a small head on the action-progress
# queries' outputs instead of by the DiT (model.progress_decoder: head): the DiT denoises the actions alone, as its
# ablation's does, and the progress target still shapes the backbone's action-progress queries. Same init, data,
# seed and budget as v7 and its ablation (stage 9's "PALM (no progress)" + 400 steps, whole-task instruction).
#   mkdir -p runs/fruit-tiny-cnn-turn-descend-dagger-no-progress && cp -r training/fruit-tiny-cnn-turn-descend-dagger-no-progress runs/fruit-tiny-cnn-turn-descend-dagger-no-progress/ckpt
#   palm-train policy --config configs/fruit-tiny-cnn-task-progress-head.yaml
# Measured (2026-12-25, AMD EPYC with AVX-512 BF16, bf16 autocast, 2 threads): 400 steps in 23 min; held out at
# steps 100 / 200 / 300 / 400 reach_cos 0.855 / 0.843 / 0.877 / 0.873 (v7 0.845 and its ablation 0.882 at 400),
# progress MAE 0.062 / 0.049 / 0.046 / 0.046 (v7 0.344 at 100, 0.045 at 400). Exported with v7's serving flags
# (python -m palm.checkpoint runs/fruit-tiny-cnn-task-progress-head/ckpt runs/fruit-tiny-cnn-task-progress-head/export
# --noise-scale 0.5 --progress-threshold 0.8 --progress-confirm-acts 2 --done-confirm-acts 2), palm-eval --episodes 100
# --workers 2 --seed S --noise-seed N on v7's 400 episodes: 2.81 (seeds 0-99), 2.99 (100-199), 3.26 (0-99, noise seed
# 1), 2.82 (100-199, noise seed 1): 2.97 against v7's 2.94 (+0.03 per seed, SE 0.14) and the ablation's 3.07. Not
# shipped (docs/fruit-tiny.md, "v7's progress channel").
extends: fruit-tiny-cnn-turn-descend-dagger.yaml
out: runs/fruit-tiny-cnn-task-progress-head
init_from: runs/fruit-tiny-cnn-turn-descend-dagger-no-progress/ckpt
model:
  predict_progress: true  # the init checkpoint's is false
  progress_decoder: head  # a fresh progress head; the DiT keeps the ablation's 7 channels
instruction_mode: task
steps: 400
seed: 6
