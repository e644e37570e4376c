# "PALM (no progress)", stage 5: configs/fruit-tiny-cnn-history2.yaml with the progress channel off,
# continuing the ablation's own chain from its stage 4: the same window, steps, batch, lr and seed, the
# whole-task instruction and no progress target, on the ablation's DAgger mixture. (Measured 2026-12-22
# from training/fruit-tiny-cnn-dagger-no-progress, the committed copy of its stage 4, on the mixture the
# shipped stages 5 and 6 trained on too: the same DAgger200, which this chain's hidden-xy policy drove.)
# Then: palm-train policy --config configs/fruit-tiny-cnn-history2-no-progress.yaml
# Measured (2026-12-22, AMD EPYC AVX2, fp32, 2 threads; 400 steps x 256 in 30 min after a 10-min frame cache, part
# of it beside a CI run): held out at step 400 reach_cos 0.808, reach_cos_start 0.758, reach_cos_first 0.676 (with
# progress: 0.865 / 0.913 / 0.860). Closed loop on seeds 0-99 (palm-eval --ckpt
# runs/fruit-tiny-cnn-history2-no-progress/ckpt --no-progress --episodes 100 --workers 2 --seed 0): Avg. Len. 1.08
# against stage 5's 1.88 (paired -0.80, SE 0.22): Repeat 95% (49), Skip 60% (19), Premature Stop 15% (56)
# (docs/results/fruit-tiny-cnn-history2-no-progress).
extends: fruit-tiny-cnn-history2.yaml
data: data/fruit-dagger-mixed-no-progress
out: runs/fruit-tiny-cnn-history2-no-progress
init_from: runs/fruit-tiny-cnn-dagger-no-progress/ckpt
model:
  predict_progress: false
instruction_mode: task
