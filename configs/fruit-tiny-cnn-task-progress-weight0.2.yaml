# v7's stage 10 with the progress channel weighted 0.2 in the DiT's epsilon MSE (model.loss.progress; 1 is the paper's
# joint objective), to test whether a fresh progress channel costs v7's actions by taking most of the shared DiT's
# gradient while it is new (its error starts near 1 against the action channels' 0.04). It does not help: the actions
# are no better and the progress is learnt far slower. Same init, data, steps and seed as v7.
#   palm-train policy --config configs/fruit-tiny-cnn-task-progress-weight0.2.yaml
# Measured (2026-12-25, AMD EPYC with AVX-512 BF16, bf16 autocast, 2 threads, 17 min), held-out reach_cos / progress MAE
# at steps 100, 200, 300, 400: 0.817 / 0.413, 0.805 / 0.300, 0.812 / 0.205, 0.833 / 0.169 (v7: 0.799 / 0.344,
# 0.819 / 0.064, 0.834 / 0.046, 0.845 / 0.045; its ablation's reach_cos 0.860, 0.879, 0.889, 0.882). Not evaluated in
# the closed loop (below v7 on both open-loop figures). docs/fruit-tiny.md, "v7's progress channel".
extends: fruit-tiny-cnn-task-progress.yaml
out: runs/fruit-tiny-cnn-task-progress-weight0.2
model:
  loss:
    progress: 0.2
