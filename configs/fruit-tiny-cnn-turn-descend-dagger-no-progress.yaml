# "PALM (no progress)" beside stage (9d): configs/fruit-tiny-cnn-turn-descend-dagger.yaml with the progress channel off,
# from v5's ablation (configs/fruit-tiny-cnn-turn-within-repeat3-no-progress.yaml): the same mixture (its DAgger
# episodes are the ones v5 drove, labelled by the expert, so both arms see the same demonstrations), steps, batch, lr,
# turn_repeat and seed, the whole-task instruction and no progress target.
#   mkdir -p runs/fruit-tiny-cnn-turn-within-repeat3-no-progress && \
#       cp -r training/fruit-tiny-cnn-turn-within-repeat3-no-progress runs/fruit-tiny-cnn-turn-within-repeat3-no-progress/ckpt
#   palm-train policy --config configs/fruit-tiny-cnn-turn-descend-dagger-no-progress.yaml
extends: fruit-tiny-cnn-turn-descend-dagger.yaml
out: runs/fruit-tiny-cnn-turn-descend-dagger-no-progress
init_from: runs/fruit-tiny-cnn-turn-within-repeat3-no-progress/ckpt
model:
  predict_progress: false
instruction_mode: task
