# PALM as the paper's real-robot task runs it: one high-level instruction for the whole task (the paper's "six
# consecutive subtasks, driven by a single high-level instruction"), the active subtask inferred by the model (its stage
# head), and the progress within that subtask decoded by the DiT beside the actions. The "PALM (no progress)" chain's
# stage 9 (v6's ablation) + 400 steps on stage 9's mixture with the progress target added: the DiT gets a fresh
# progress channel (palm.train.trainer.with_overrides), everything else as the ablation learned it. Served with the
# whole-task instruction: palm-serve counts the subtasks from the progress (Reset num_subtasks) and never switches the
# instruction. Its ablation with the same budget: configs/fruit-tiny-cnn-task-no-progress.yaml.
#   mkdir -p runs/fruit-tiny-cnn-turn-descend-dagger-no-progress && cp -r training/fruit-tiny-cnn-turn-descend-dagger-no-progress runs/fruit-tiny-cnn-turn-descend-dagger-no-progress/ckpt
#   palm-train policy --config configs/fruit-tiny-cnn-task-progress.yaml
# Measured (2026-12-25, AMD EPYC with AVX-512 BF16, bf16 autocast, 2 threads): 21 min at 3.2 s/step (the frame cache
# already there); held out at step 400 reach_cos 0.845, reach_cos_start 0.788, reach_cos_first 0.805, progress MAE 0.045
# (step 100: 0.344, 200: 0.064). Exported (python -m palm.checkpoint runs/fruit-tiny-cnn-task-progress/ckpt
# runs/fruit-tiny-cnn-task-progress/export --noise-scale 0.5 --progress-threshold 0.8 --progress-confirm-acts 2
# --done-confirm-acts 2), palm-eval --episodes 100 --workers 2 --seed S [--noise-seed 1]: 2.79 (seeds 0-99), 2.83
# (100-199), 3.21 (0-99, noise seed 1): 2.94 over 300 against v6's 2.41 on the same (+0.51, SE 0.18): shipped as v7
# (the same bf16 weights in palm/assets/checkpoints/fruit-tiny; with heads in training/fruit-tiny-cnn-task-progress).
# Its ablation: 3.07 over the same 300 (docs/fruit-tiny.md, "v7").
extends: fruit-tiny-cnn-turn-descend-dagger.yaml
out: runs/fruit-tiny-cnn-task-progress
init_from: runs/fruit-tiny-cnn-turn-descend-dagger-no-progress/ckpt
model:
  predict_progress: true  # the init checkpoint's is false: a fresh progress channel
instruction_mode: task
steps: 400
seed: 6
