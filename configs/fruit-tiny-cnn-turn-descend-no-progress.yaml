# "PALM (no progress)" counterpart of stage 9 (fruit-tiny-cnn-turn-descend.yaml): the ablation's stage 8 trained the
# same 200 steps on the same mixture, no progress target, the whole-task instruction.
#   palm-train policy --config configs/fruit-tiny-cnn-turn-descend-no-progress.yaml
extends: fruit-tiny-cnn-turn-descend.yaml
out: runs/fruit-tiny-cnn-turn-descend-no-progress
init_from: runs/fruit-tiny-cnn-turn-within-repeat3-no-progress/ckpt
model:
  predict_progress: false
instruction_mode: task
