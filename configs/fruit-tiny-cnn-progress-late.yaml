# Tried 2026-12-24: progress learned late. The "PALM (no progress)" chain's stage 8 (it picks the first fruit in 84% /
# 78% of seeds 0-99 / 100-199 against v5's 64% / 74%, trained on the same data) + 200 steps with the progress target
# and the subtask instruction on stage 8's mixture: the DiT's progress channel starts at zero in and out
# (palm.train.trainer.with_overrides), everything else as the ablation learned it.
#   palm-train policy --config configs/fruit-tiny-cnn-progress-late.yaml   (after the ablation's stage 8)
extends: fruit-tiny-cnn-turn-within-repeat3.yaml
out: runs/fruit-tiny-cnn-progress-late
init_from: runs/fruit-tiny-cnn-turn-within-repeat3-no-progress/ckpt
model:
  predict_progress: true  # the init checkpoint's is false: a model override, as history is
seed: 4
