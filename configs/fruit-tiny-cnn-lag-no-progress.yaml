# "PALM (no progress)", stage lag: configs/fruit-tiny-cnn-lag.yaml with the progress channel off,
# continuing the ablation's own chain (configs/fruit-tiny-cnn-no-progress.yaml is its first stage):
# the same data, steps, batch, lr and seed, the whole-task instruction and no progress target.
# Then: palm-train policy --config configs/fruit-tiny-cnn-lag-no-progress.yaml
extends: fruit-tiny-cnn-lag.yaml
out: runs/fruit-tiny-cnn-lag-no-progress
init_from: runs/fruit-tiny-cnn-dagger-no-progress/ckpt
model:
  predict_progress: false
instruction_mode: task
