# The progress ablation of configs/fruit-tiny-cnn-task-progress.yaml with the same budget: the same init (the "PALM (no
# progress)" chain's stage 9, v6's ablation), the same 400 steps on stage 9's mixture, the same seed and whole-task
# instruction, without the progress target. The two differ in the progress channel alone.
#   palm-train policy --config configs/fruit-tiny-cnn-task-no-progress.yaml
# Measured (2026-12-25, the same machine): 21 min; held out at step 400 reach_cos 0.882, reach_cos_start 0.774,
# reach_cos_first 0.803. Exported with --noise-scale 0.5 (weights with heads: training/fruit-tiny-cnn-task-no-progress),
# palm-eval --no-progress --episodes 100 --workers 2 --seed S [--noise-seed 1]: 3.00 (seeds 0-99), 3.32 (100-199), 2.88
# (0-99, noise seed 1): 3.07 over 300 against v7's 2.94 on the same (-0.22 per seed for v7, SE 0.18).
extends: fruit-tiny-cnn-task-progress.yaml
out: runs/fruit-tiny-cnn-task-no-progress
model:
  predict_progress: false
