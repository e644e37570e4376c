# "PALM (no progress)", stage 8: configs/fruit-tiny-cnn-turn-within.yaml with the progress channel off, from the
# no-progress stage 6 (training/fruit-tiny-cnn-history2-800-no-progress): the same data, steps, batch, lr and seed,
# the whole-task instruction and no progress target.
#   palm-train policy --config configs/fruit-tiny-cnn-turn-within-no-progress.yaml
extends: fruit-tiny-cnn-turn-within.yaml
out: runs/fruit-tiny-cnn-turn-within-no-progress
init_from: training/fruit-tiny-cnn-history2-800-no-progress
model:
  predict_progress: false
instruction_mode: task
