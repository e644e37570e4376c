# "PALM (no progress)", stage 8: configs/fruit-tiny-cnn-turn-within.yaml with the progress channel off, from the
# no-progress stage 6 (training/fruit-tiny-cnn-history2-800-no-progress): the same data, steps, batch, lr and seed,
# the whole-task instruction and no progress target.
#   palm-train policy --config configs/fruit-tiny-cnn-turn-within-no-progress.yaml
extends: fruit-tiny-cnn-turn-within.yaml
out: runs/fruit-tiny-cnn-turn-within-no-progress
# On 2026-12-24 it started from the committed copy (training/fruit-tiny-cnn-history2-800-no-progress, bf16).
init_from: runs/fruit-tiny-cnn-history2-800-no-progress/ckpt
model:
  predict_progress: false
instruction_mode: task
