# "PALM (no progress)", stage 5: configs/fruit-tiny-cnn-history2.yaml with the progress channel off,
# continuing the ablation's own chain from its stage 4: the same window, steps, batch, lr and seed, the
# whole-task instruction and no progress target, on the ablation's DAgger mixture. (Measured 2026-12-22
# from training/fruit-tiny-cnn-dagger-no-progress, the committed copy of its stage 4, on the mixture the
# shipped stages 5 and 6 trained on too: the same DAgger200, which this chain's hidden-xy policy drove.)
# Then: palm-train policy --config configs/fruit-tiny-cnn-history2-no-progress.yaml
extends: fruit-tiny-cnn-history2.yaml
data: data/fruit-dagger-mixed-no-progress
out: runs/fruit-tiny-cnn-history2-no-progress
init_from: runs/fruit-tiny-cnn-dagger-no-progress/ckpt
model:
  predict_progress: false
instruction_mode: task
