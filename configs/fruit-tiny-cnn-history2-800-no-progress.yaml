# "PALM (no progress)", stage 6: configs/fruit-tiny-cnn-history2-800.yaml with the progress channel
# off, from configs/fruit-tiny-cnn-history2-no-progress.yaml's last checkpoint: the same data, steps,
# batch, lr and seed, the whole-task instruction and no progress target.
# Then, after configs/fruit-tiny-cnn-history2-no-progress.yaml:
#   palm-train policy --config configs/fruit-tiny-cnn-history2-800-no-progress.yaml
extends: fruit-tiny-cnn-history2-800.yaml
data: data/fruit-dagger-mixed-no-progress
out: runs/fruit-tiny-cnn-history2-800-no-progress
init_from: runs/fruit-tiny-cnn-history2-no-progress/ckpt
model:
  predict_progress: false
instruction_mode: task
