# "PALM (no progress)", stage 8c: configs/fruit-tiny-cnn-turn-within-repeat3.yaml with the progress channel off, from
# the no-progress stage 8 (configs/fruit-tiny-cnn-turn-within-no-progress.yaml): the same data, steps, batch, lr,
# turn_repeat and seed, the whole-task instruction and no progress target. (It extends stage 8c, not the no-progress
# stage 8: a chain of extends stops at 8 files.)
#   palm-train policy --config configs/fruit-tiny-cnn-turn-within-no-progress.yaml
#   palm-train policy --config configs/fruit-tiny-cnn-turn-within-repeat3-no-progress.yaml
extends: fruit-tiny-cnn-turn-within-repeat3.yaml
out: runs/fruit-tiny-cnn-turn-within-repeat3-no-progress
init_from: runs/fruit-tiny-cnn-turn-within-no-progress/ckpt
model:
  predict_progress: false
instruction_mode: task
