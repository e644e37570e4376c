# "PALM (no progress)", stage detours: configs/fruit-tiny-cnn-detours.yaml with the progress channel off,
# continuing the ablation's own chain (configs/fruit-tiny-cnn-no-progress.yaml is its first stage):
# the same data, steps, batch, lr and seed, the whole-task instruction and no progress target.
# Then: palm-train policy --config configs/fruit-tiny-cnn-detours-no-progress.yaml
extends: fruit-tiny-cnn-detours.yaml
out: runs/fruit-tiny-cnn-detours-no-progress
init_from: runs/fruit-tiny-cnn-hidden-xy-no-progress/ckpt
model:
  predict_progress: false
instruction_mode: task
