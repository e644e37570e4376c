# PALM as the paper's real-robot task runs it: one high-level instruction for the whole task (the paper's "six
# consecutive subtasks, driven by a single high-level instruction"), the active subtask inferred by the model (its stage
# head), and the progress within that subtask decoded by the DiT beside the actions. The "PALM (no progress)" chain's
# stage 9 (v6's ablation) + 400 steps on stage 9's mixture with the progress target added: the DiT gets a fresh
# progress channel (palm.train.trainer.with_overrides), everything else as the ablation learned it. Served with the
# whole-task instruction: palm-serve counts the subtasks from the progress (Reset num_subtasks) and never switches the
# instruction. Its ablation with the same budget: configs/fruit-tiny-cnn-task-no-progress.yaml.
#   mkdir -p runs/fruit-tiny-cnn-turn-descend-dagger-no-progress && cp -r training/fruit-tiny-cnn-turn-descend-dagger-no-progress runs/fruit-tiny-cnn-turn-descend-dagger-no-progress/ckpt
#   palm-train policy --config configs/fruit-tiny-cnn-task-progress.yaml
extends: fruit-tiny-cnn-turn-descend-dagger.yaml
out: runs/fruit-tiny-cnn-task-progress
init_from: runs/fruit-tiny-cnn-turn-descend-dagger-no-progress/ckpt
model:
  predict_progress: true  # the init checkpoint's is false: a fresh progress channel
instruction_mode: task
steps: 400
seed: 6
