# "PALM (no progress)", stage hidden-xy: configs/fruit-tiny-cnn-hidden-xy.yaml with the progress channel off,
# continuing the ablation's own chain (configs/fruit-tiny-cnn-no-progress.yaml is its first stage):
# the same data, steps, batch, lr and seed, the whole-task instruction and no progress target.
# Then: palm-train policy --config configs/fruit-tiny-cnn-hidden-xy-no-progress.yaml
extends: fruit-tiny-cnn-hidden-xy.yaml
out: runs/fruit-tiny-cnn-hidden-xy-no-progress
init_from: runs/fruit-tiny-cnn-no-progress/best
model:
  predict_progress: false
instruction_mode: task
