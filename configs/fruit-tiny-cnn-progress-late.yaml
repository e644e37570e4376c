# Tried 2026-12-24: progress learned late. The "PALM (no progress)" chain's stage 8 (it picks the first fruit in 84% /
# 78% of seeds 0-99 / 100-199 against v5's 64% / 74%, trained on the same data) + 200 steps with the progress target
# and the subtask instruction on stage 8's mixture: the DiT gets a fresh progress channel, its input as a fresh init's,
# its output zero (palm.train.trainer.with_overrides), everything else as the ablation learned it.
#   palm-train policy --config configs/fruit-tiny-cnn-progress-late.yaml             (after the ablation's stage 8)
#   palm-train policy --config configs/fruit-tiny-cnn-progress-late.yaml steps=600   (how it ran: resumed at step 200)
# Measured (AMD EPYC AVX2, fp32, 2 threads; 13 min, then 38 min partly beside the test suite): held out progress_mae 0.24 at
# step 200, 0.040 at 600 (v5 0.027); reach_cos 0.780, reach_cos_start 0.779, reach_cos_first 0.795. Closed loop (exported as
# v5, `palm-eval --ckpt runs/fruit-tiny-cnn-progress-late/export --episodes 100 --workers 2 --seed 0`, 12 min):
# 1.60 (89 / 40 / 22 / 8 / 1 / 0%; Repeat 80%, Skip 20%, Premature Stop 5%), against v5's 2.32 (paired -0.72, SE 0.27) and the
# ablation's 2.14 (-0.54, SE 0.20); docs/results/fruit-tiny-cnn-progress-late. The first pick is the best of any model (89%,
# near the yaw flip 22/24), everything after it worse: 49 episodes stop after one, 4.8 closes per episode a median 4.3 cm from
# the fruit, 22% holding it (v5 2.8, 2.4 cm, 43%). The ablation chain's first pick survives the progress target and the
# subtask instruction; its later picks and places do not come back in 600 steps.
extends: fruit-tiny-cnn-turn-within-repeat3.yaml
out: runs/fruit-tiny-cnn-progress-late
init_from: runs/fruit-tiny-cnn-turn-within-repeat3-no-progress/ckpt
model:
  predict_progress: true  # the init checkpoint's is false: a model override, as history is
seed: 4
