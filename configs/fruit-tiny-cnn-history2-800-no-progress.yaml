# "PALM (no progress)", stage 6: configs/fruit-tiny-cnn-history2-800.yaml with the progress channel
# off, from configs/fruit-tiny-cnn-history2-no-progress.yaml's last checkpoint: the same data, steps,
# batch, lr and seed, the whole-task instruction and no progress target.
# Then, after configs/fruit-tiny-cnn-history2-no-progress.yaml:
#   palm-train policy --config configs/fruit-tiny-cnn-history2-800-no-progress.yaml
# Trained 2026-12-22 (AMD EPYC AVX2, fp32, 2 threads; 400 steps in 41 min, beside an evaluation for half of it):
# held out at step 400 reach_cos 0.828, reach_cos_start 0.781, reach_cos_first 0.757 (with progress: 0.888 / 0.925 /
# 0.878). Weights with their heads in training/fruit-tiny-cnn-history2-800-no-progress. Closed loop on seeds 0-99
# (palm-eval --ckpt training/fruit-tiny-cnn-history2-800-no-progress --no-progress --episodes 100 --workers 2 --seed 0,
# 2026-12-23): Avg. Len. 1.33 against v4's 1.96 (paired -0.63, SE 0.24), docs/results/fruit-tiny-cnn-history2-800-no-progress;
# seeds 100-199 (--seed 100): 1.10 against 2.25 (paired -1.15, SE 0.22).
extends: fruit-tiny-cnn-history2-800.yaml
data: data/fruit-dagger-mixed-no-progress
out: runs/fruit-tiny-cnn-history2-800-no-progress
init_from: runs/fruit-tiny-cnn-history2-no-progress/ckpt
model:
  predict_progress: false
instruction_mode: task
