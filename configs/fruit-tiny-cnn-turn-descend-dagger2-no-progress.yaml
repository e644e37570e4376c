# "PALM (no progress)" beside stage (9e): configs/fruit-tiny-cnn-turn-descend-dagger2.yaml with the progress channel
# off, from stage (9d)'s ablation (configs/fruit-tiny-cnn-turn-descend-dagger-no-progress.yaml): the same mixture (both
# arms see the same demonstrations), steps, batch, lr, turn_repeat and seed, the whole-task instruction and no
# progress target.
#   palm-train policy --config configs/fruit-tiny-cnn-turn-descend-dagger2-no-progress.yaml   (after stage (9d)'s ablation)
extends: fruit-tiny-cnn-turn-descend-dagger2.yaml
out: runs/fruit-tiny-cnn-turn-descend-dagger2-no-progress
init_from: runs/fruit-tiny-cnn-turn-descend-dagger-no-progress/ckpt
model:
  predict_progress: false
instruction_mode: task
