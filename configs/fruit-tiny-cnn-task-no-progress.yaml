# The progress ablation of configs/fruit-tiny-cnn-task-progress.yaml with the same budget: the same init (the "PALM (no
# progress)" chain's stage 9, v6's ablation), the same 400 steps on stage 9's mixture, the same seed and whole-task
# instruction, without the progress target. The two differ in the progress channel alone.
#   palm-train policy --config configs/fruit-tiny-cnn-task-no-progress.yaml
extends: fruit-tiny-cnn-task-progress.yaml
out: runs/fruit-tiny-cnn-task-no-progress
model:
  predict_progress: false
